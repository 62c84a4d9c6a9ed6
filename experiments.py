"""The paper's figures as commands, around c2rl.py (which this file imports and never re-implements).

    python experiments.py plot RUN_DIR... [--out curves.png]
        evaluation return vs env steps, mean ± std over seeds, one line per task/method/β (Fig. 3-5)
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


# --- reading run directories --------------------------------------------------------------------

def read_run(run_dir: Path) -> dict:
    """config and evaluation curve of one run directory."""
    run_dir = Path(run_dir)
    config_path, metrics_path = run_dir / "config.json", run_dir / "metrics.jsonl"
    if not config_path.exists() or not metrics_path.exists():
        raise ValueError(f"{run_dir} is not a c2rl run directory (no config.json / metrics.jsonl)")
    config = json.loads(config_path.read_text())
    evals = [json.loads(line) for line in metrics_path.read_text().splitlines() if '"eval_return"' in line]
    steps = np.array([r["env_steps"] for r in evals], float)
    returns = np.array([r["eval_return"] for r in evals], float)
    return {"dir": run_dir, "config": config, "steps": steps, "returns": returns}


def group_key(config: dict) -> tuple:
    return config["task"], config["method"], config["beta"] if config["method"] == "c2rl" else None


def label(key: tuple) -> str:
    task, method, beta = key
    return f"{task} {method}" + (f" β={beta:g}" if beta is not None else "")


def mean_std_curve(runs: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds evaluated at different steps are interpolated onto the steps all of them cover."""
    end = min(r["steps"].max() for r in runs)
    grid = np.unique(np.concatenate([r["steps"][r["steps"] <= end] for r in runs]))
    values = np.stack([np.interp(grid, r["steps"], r["returns"]) for r in runs])  # [seeds, points]
    return grid, values.mean(0), values.std(0)


def plot(run_dirs: list[str], out: str, title: str = "") -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = defaultdict(list)
    for d in run_dirs:
        run = read_run(Path(d))
        if len(run["steps"]):
            groups[group_key(run["config"])].append(run)
    if not groups:
        raise ValueError("no evaluation rows in the given run directories")
    tasks = sorted({k[0] for k in groups})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for key in sorted((k for k in groups if k[0] == task), key=str):
            steps, mean, std = mean_std_curve(groups[key])
            n = len(groups[key])
            line, = ax.plot(steps, mean, label=f"{label(key)[len(task) + 1:]} ({n} seed{'s' * (n > 1)})")
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return Path(out)


# --- CLI ----------------------------------------------------------------------------------------

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plot", help="evaluation curves of run directories, mean ± std over seeds")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", default="curves.png", help="PNG to write")
    p.add_argument("--title", default="", help="figure title")
    args = parser.parse_args(argv)
    try:
        if args.command == "plot":
            print(f"wrote {plot(args.runs, args.out, args.title)}")
    except ValueError as e:
        print(f"experiments: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
