"""The paper's experiments as commands, around c2rl.py (which this file imports and never re-implements).

    python experiments.py plot RUN_DIR... [--out curves.png] [--metric NAME...] [--random]
        evaluation return (or any logged column) vs env steps, mean ± std over seeds, one line
        per task/method/β (Fig. 3-5); random actions on the same episodes beside them
    python experiments.py analyze RUN_DIR... [--played 10] [--table eq15.md]
        Eq. 15: cosine similarity of posterior latent states for DSCL positive pairs (same
        discretized limited return, different episodes) and negative pairs (Fig. 5a), on a run's
        stored episodes and on episodes its final agent plays on the held-out and training videos;
        a PNG per run, the positive − negative gap per arm over seeds and against CVRL
    python experiments.py similarity [--task walker_walk --episodes 20 --updates 300]
        offline Fig. 5a: one fixed dataset, the world model alone trained with C2RL and with CVRL
        from the same seed, both similarity pairs side by side
    python experiments.py baseline RUN_DIR [--action -1 -1]
        uniform random actions or a constant action on the run's own evaluation episodes (same seeds, same initial
        states), beside the run's evaluations: is a flat run a constant action?
    python experiments.py summary RUN_DIR... [--out summary.md] [--horizons 100000 ...] [--profile P.png] [--random]
                                  [--response beta.png]
        the tables a sweep writes, for any run directories: score (mean of the last three
        evaluations) mean ± std and 95% interval over seeds, C2RL − CVRL, one row per run; over
        two or more tasks the interquartile mean of normalised scores with a stratified-bootstrap
        interval and the performance profile; each method as it stood at each horizon; random
        actions on the runs' own episodes and published 100k scores beside them; each β against
        CVRL and against β = 0; the score against β at each horizon (Fig. 5c); what each run's
        actor and reward head did between the horizons, from its training rows
    python experiments.py publish RUN_DIR... --to ROOT
        a run's record for docs/: config.json, run.json and the rows of metrics.jsonl that its
        latest checkpoint covers (rows a resume never writes again) in ROOT/<run>/, never episodes
        or checkpoints; a record there is lengthened, never replaced
    python experiments.py keep RUN_DIR... --at 100000 --to ROOT [--watch 20]
        a copy of each run as it stands at a horizon (checkpoint and rows copied, episodes
        hard-linked), so analyze can measure it there after a longer sweep carries it on
    python experiments.py sweep --tasks T... --methods c2rl cvrl --betas 0 0.5 1.5 3 --seeds 0 1 2
                                [--parallel N | --ray ADDRESS|local] [--logdir ROOT] [c2rl.py flags]
        the grid, one run directory each; finished runs are skipped, interrupted ones resumed;
        then a summary table (final and best eval return, mean ± std over seeds) and the curves
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

if __name__ == "__main__":  # a stop while torch and dm_control load: one line, no traceback
    for _sig in {signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", signal.SIGTERM)}:
        signal.signal(_sig, lambda *_: (sys.stderr.write("experiments: interrupted while starting\n"),
                                        os._exit(130)))

import numpy as np
import torch

import c2rl
import rundir

HERE = Path(__file__).resolve().parent


# --- reading run directories --------------------------------------------------------------------

def read_run(run_dir: Path, metrics=()) -> dict:
    """config and evaluation curve of one run directory, and under "curves" {name: (env steps,
    values)} for eval_return and each of `metrics` (any logged column: the rows that carry it)."""
    run_dir = Path(run_dir)
    config_path, metrics_path = run_dir / "config.json", run_dir / "metrics.jsonl"
    if not config_path.exists() or not metrics_path.exists():
        raise ValueError(f"{run_dir} is not a c2rl run directory (no config.json / metrics.jsonl)")
    for path in (config_path, metrics_path):  # a FIFO would block the read
        rundir.check_regular(path, str(run_dir))
    try:
        config = json.loads(config_path.read_text())
        config["task"], config["method"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{config_path} is not a c2rl config ({type(e).__name__}: {e})") from None
    text = metrics_path.read_text()
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines.pop()  # a row still being written (or cut by a stop): not a row yet
    rows = []
    for number, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            raise ValueError(f"{metrics_path} line {number} is not a JSON row: {line[:60]!r}") from None
        bad = ("not a JSON object" if not isinstance(row, dict) else "no env_steps" if "env_steps" not in row
               else next((f"{k} is {v!r}, not a number" for k, v in row.items()
                          if k in ("env_steps", "eval_return", "eval_return_train", "wall_s")
                          and (isinstance(v, bool) or not isinstance(v, (int, float)))), ""))
        if bad:
            raise ValueError(f"{metrics_path} line {number}: {bad}")
        rows.append(row)
    evals = [r for r in rows if "eval_return" in r]
    steps = np.array([r["env_steps"] for r in evals], float)
    returns = np.array([r["eval_return"] for r in evals], float)
    train_videos = np.array([r.get("eval_return_train", np.nan) for r in evals], float)
    curves = {name: (np.array([r["env_steps"] for r in rows if name in r], float),
                     np.array([r[name] for r in rows if name in r], float)) for name in ("eval_return", *metrics)}
    last = max((r["env_steps"] for r in rows), default=0)
    return {"dir": run_dir, "config": config, "steps": steps, "returns": returns, "returns_train": train_videos,
            "curves": curves, "rows": rows, "env_steps": last, "wall_s": max((r.get("wall_s", 0.0) for r in rows), default=0.0),
            "finished": last >= config.get("steps", 0) and
            bool(len(steps)) and steps[-1] >= last}


def group_key(config: dict) -> tuple:
    """(task, method, β; None for CVRL); a config.json without β has the default's."""
    beta = config.get("beta", c2rl.Config.beta) if config["method"] == "c2rl" else None
    return config["task"], config["method"], beta


def label(key: tuple) -> str:
    task, method, beta = key
    return f"{task} {method}" + (f" β={beta:g}" if beta is not None else "")


def mean_std_curve(runs: list[dict], metric: str = "eval_return") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds evaluated at different steps are interpolated onto the steps all of them cover."""
    curves = [r["curves"][metric] for r in runs]
    end = min(steps.max() for steps, _ in curves)
    grid = np.unique(np.concatenate([steps[steps <= end] for steps, _ in curves]))
    values = np.stack([np.interp(grid, steps, v) for steps, v in curves])  # [seeds, points]
    return grid, values.mean(0), values.std(0)


def save_figure(fig, out: Path):
    """The PNG through a temp file: an existing figure is the old one or the new one, never half."""
    rundir.atomic_write(Path(out), lambda tmp: fig.savefig(tmp, dpi=120, format="png"))


def run_groups(run_dirs: list[str], names: list[str] | None = None, metrics=("eval_return",)) -> dict:
    """{(task, curve name): [runs]}: one curve per task and method/β, where runs that did not reach
    their --steps are a curve of their own, named "... unfinished"; or one per name when `names`
    gives one per run directory: runs that share a name are seeds of one curve, finished or not
    (mean_std_curve draws it to the last step all of them reach). A run joins when it has a row of
    one of `metrics`."""
    if names is not None and len(names) != len(run_dirs):
        raise ValueError(f"--names gives {len(names)} names for {len(run_dirs)} run directories")
    groups = defaultdict(list)
    for i, d in enumerate(run_dirs):
        run = read_run(Path(d), metrics)
        if any(len(run["curves"][m][0]) for m in metrics):
            key = group_key(run["config"])
            if names is None:
                name = label(key)[len(key[0]) + 1:]
                name = name if run["finished"] else f"{name} unfinished"
            else:
                name = names[i]
            groups[(key[0], name)].append(run)
    if not groups:
        raise ValueError(f"no rows of {', '.join(metrics)} in the given run directories")
    return dict(groups)


def plot(run_dirs: list[str], out: str, title: str = "", names: list[str] | None = None,
         metrics=("eval_return",), random: bool = False) -> Path:
    """One panel per task, one curve per run_groups entry and metric (a line style each): mean ±
    std over seeds; with `random`, random actions on the same held-out episodes in grey."""
    rundir.check_out(out)
    if names is None:  # a run given twice is one seed, not two
        run_dirs = unique_runs(run_dirs)[0]
    groups = run_groups(run_dirs, names, metrics)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    tasks = sorted({k[0] for k in groups})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for key in sorted((k for k in groups if k[0] == task), key=str):
            color = None
            for metric, style in zip(metrics, ("-", "--", ":", "-.") * len(metrics)):
                runs = [r for r in groups[key] if len(r["curves"][metric][0])]
                if not runs:
                    continue
                steps, mean, std = mean_std_curve(runs, metric)
                n, what = len(runs), f" {metric}" if len(metrics) > 1 else ""
                line, = ax.plot(steps, mean, style, color=color, label=f"{key[1]}{what} ({n} seed{'s' * (n > 1)})")
                color = line.get_color()
                ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2)
        if random:
            chance = random_beside([r for k in groups if k[0] == task for r in groups[k]])
            steps, mean, std = mean_std_curve(chance, "random")
            ax.plot(steps, mean, color="0.5", lw=1, label=f"random actions, same episodes ({len(chance)} "
                                                          f"seed{'s' * (len(chance) > 1)})")
            ax.fill_between(steps, mean - std, mean + std, color="0.5", alpha=0.15)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))
        ax.set_ylabel("evaluation return" if metrics == ("eval_return",) else ", ".join(metrics))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:  # wrapped to the figure's width: about 55 characters a 5-inch panel at 10 pt
        fig.suptitle(textwrap.fill(title, 55 * len(tasks)), fontsize=10)
    fig.tight_layout()
    save_figure(fig, out)
    plt.close(fig)
    return Path(out)


# --- publishing a run's record --------------------------------------------------------------------

RECORD = ("config.json", "run.json")  # with the rows a checkpoint covers: what docs/ keeps of a run


def started(run_dir: Path) -> bool:
    """Whether c2rl.py has begun writing `run_dir`: a sweep makes the directory before the run
    inside it writes its config.json and first rows."""
    return (Path(run_dir) / "config.json").exists() and (Path(run_dir) / "metrics.jsonl").exists()


def settled_rows(run_dir: Path) -> bytes:
    """The rows of a run's metrics.jsonl that its latest checkpoint covers: the ones a resume keeps.
    Rows written after that checkpoint are provisional: a stop sets them aside and the resumed run
    writes them again (the same learning, its own timings). ValueError with one line when the run
    has no checkpoint, or its rows there are not the ones the checkpoint wrote (rundir.covered_rows)."""
    counters = c2rl.load_checkpoint(run_dir, prefix="")["counters"]  # before the rows: they only grow
    data, why = rundir.covered_rows((Path(run_dir) / "metrics.jsonl").read_bytes(), counters)
    if why:
        raise ValueError(f"{run_dir}: metrics.jsonl is not what its checkpoint covers ({why}; edited "
                         f"by hand, or the checkpoint is another run's)")
    return data


def publish(run_dirs: list[Path], root: Path) -> tuple[list[dict], list[str]]:
    """Copy each run's record to root/<run name>/: config.json, run.json and the rows of
    metrics.jsonl its latest checkpoint covers (settled_rows: a published row is one the run can
    never write again); never its episodes, checkpoints or videos -> ([{"dir", "rows",
    "env_steps"}], a line for each run set aside because a sweep has only just begun it: not
    started, or no row checkpointed yet; ValueError when every run is). Every run is checked before
    anything is written: a record already there whose rows are not a prefix of the run's (a run of
    that name started anew, or rows the run no longer has) is refused, so a copy can lengthen a
    record, never replace it."""
    rundir.check_outside_runs(Path(root) / "record", f"--to {root}")
    plans, waiting = [], []
    for d in map(Path, run_dirs):
        if d.is_dir() and not started(d):
            waiting.append(f"{d.name}: not started yet (no config.json / metrics.jsonl)")
            continue
        read_run(d)  # a c2rl run directory with valid rows
        if not (d / "checkpoints" / "latest.pt").exists():
            waiting.append(f"{d.name}: no checkpoint yet, so no row is settled")
            continue
        out = Path(root) / d.name
        if out.resolve() == d.resolve():
            raise ValueError(f"{d}: --to {root} is the run's own directory; give another ROOT")
        if any(out == o for _, o, _ in plans):
            raise ValueError(f"{d}: two of the runs given are named {d.name}")
        data = settled_rows(d)
        if not data:
            waiting.append(f"{d.name}: its checkpoint covers no row yet")
            continue
        old = out / "metrics.jsonl"
        if old.exists() and not data.startswith(old.read_bytes()):
            raise ValueError(f"{old} is not a prefix of {d}'s rows (a run of that name started anew, "
                             f"or rows it no longer has): refused, nothing was written")
        plans.append((d, out, data))
    if not plans:
        raise ValueError(f"nothing to publish yet: {'; '.join(waiting)}")
    if Path(root).exists() and not Path(root).is_dir():
        raise ValueError(f"--to {root} is a file, not a directory")
    try:
        Path(root).mkdir(parents=True, exist_ok=True)
        rundir.prove_writable(Path(root))
    except OSError as e:
        raise ValueError(f"--to {root} cannot be written ({e.strerror or type(e).__name__})") from None
    done = []
    for d, out, data in plans:
        out.mkdir(exist_ok=True)
        for name in (n for n in RECORD if (d / n).exists()):
            rundir.atomic_write(out / name, lambda tmp, src=d / name: tmp.write_bytes(src.read_bytes()))
        rundir.atomic_write(out / "metrics.jsonl", lambda tmp, data=data: tmp.write_bytes(data))
        last = json.loads(rundir.rows_and_last(data)[1])["env_steps"]
        done.append({"dir": out, "rows": data.count(b"\n"), "env_steps": last})
    return done, waiting


def keep(run_dir: Path, at: int, root: Path) -> str:
    """A copy of a run as it stands at `at` env steps, in root/<run name>: its checkpoint,
    config.json, run.json and rows copied, its episodes hard-linked (written once, never changed;
    copied where a link cannot be made) — for analyze at `at` after the run has been carried on.
    Made only while the run's last row is its evaluation at `at` (a run finished there), checked
    again on the copy's checkpoint; one already there is left as it is -> what was done, a line
    ("...: not at" while it may still get there)."""
    run_dir, out = Path(run_dir), Path(root) / Path(run_dir).name
    if out.exists():
        return f"{run_dir.name}: kept already"
    if not started(run_dir):
        return f"{run_dir.name}: not at {at} env steps (not started)"
    run = read_run(run_dir)
    last = run["rows"][-1] if run["rows"] else {}
    if run["env_steps"] > at:
        return f"{run_dir.name}: moved past {at} env steps before it could be kept"
    if last.get("env_steps") != at or "eval_return" not in last:
        return f"{run_dir.name}: not at {at} env steps (its last row is at {run['env_steps']})"
    tmp = Path(root) / f".{run_dir.name}.keeping"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "episodes").mkdir(parents=True)
    (tmp / "checkpoints").mkdir()
    for name in ("checkpoints/latest.pt", *RECORD, "metrics.jsonl"):
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, tmp / name)
    for _, episode in rundir.episode_files(run_dir / "episodes"):
        try:
            os.link(episode, tmp / "episodes" / episode.name)
        except OSError:  # another file system
            shutil.copy2(episode, tmp / "episodes" / episode.name)
    steps = c2rl.load_checkpoint(tmp, prefix="")["counters"]["env_steps"]
    if steps != at or read_run(tmp)["env_steps"] != at:  # the run moved on while it was copied
        shutil.rmtree(tmp)
        return f"{run_dir.name}: moved past {at} env steps while it was copied; not kept"
    tmp.rename(out)
    return f"{run_dir.name}: kept as it stood at {at} env steps, in {out}"


def keep_all(run_dirs: list[Path], at: int, root: Path, watch: float = 0.0, say=print):
    """keep() of each run, the root checked first; with `watch` > 0, again every `watch` seconds
    until each run is kept or has moved past `at` (a run not started yet is waited for)."""
    rundir.check_outside_runs(Path(root) / "copy", f"--to {root}")
    for d in run_dirs:
        if not watch or started(d):
            read_run(d)
    Path(root).mkdir(parents=True, exist_ok=True)
    pending = list(map(Path, run_dirs))
    while pending:
        for d in list(pending):
            said = keep(d, at, root)
            if not said.startswith(f"{d.name}: not at") or not watch:  # without watch, once each
                pending.remove(d)
                say(said)
        if pending:
            time.sleep(watch)


# --- whether a run repeated another -----------------------------------------------------------

CLOCK = ("wall_s", "fps", "collect_s", "train_s", "eval_s")  # a row's clock readings: never the same twice


def agreement(a: Path, b: Path) -> dict:
    """How far two records of one run agree: rows compared in order, the shorter record's count; a
    row agrees where every value but its clock readings (CLOCK) is equal, a value one row lacks
    being a difference. -> {"compared", "agree": rows agreeing from the first on, "env_steps": the
    last of those (None when none), "first_difference": None or {"row": its 1-based number,
    "env_steps", "fields": {name: (a's value, b's; None where absent)}}}."""
    rows_a, rows_b = read_run(a)["rows"], read_run(b)["rows"]
    compared = min(len(rows_a), len(rows_b))
    for i, (x, y) in enumerate(zip(rows_a, rows_b)):
        fields = {k: (x.get(k), y.get(k)) for k in sorted((set(x) | set(y)) - set(CLOCK)) if x.get(k) != y.get(k)}
        if fields:
            return {"compared": compared, "agree": i, "env_steps": rows_a[i - 1]["env_steps"] if i else None,
                    "first_difference": {"row": i + 1, "env_steps": x["env_steps"], "fields": fields}}
    return {"compared": compared, "agree": compared,
            "env_steps": rows_a[compared - 1]["env_steps"] if compared else None, "first_difference": None}


def agreement_text(a: Path, b: Path, r: dict, shown: int = 4) -> str:
    head = f"{a} and {b}"
    if r["first_difference"] is None:
        return f"{head} agree in all {r['compared']} rows compared (to {r['env_steps']} env steps), timings aside"
    d = r["first_difference"]
    agree = (f"agree in rows 1-{r['agree']} (to {r['env_steps']} env steps), timings aside" if r["agree"]
             else "agree in no row")
    values = [f"{k} {x} vs {y}" for k, (x, y) in d["fields"].items()]
    more = f" and {len(values) - shown} more" if len(values) > shown else ""
    return (f"{head} {agree}; row {d['row']} ({d['env_steps']} env steps) of {r['compared']} compared differs: "
            f"{', '.join(values[:shown])}{more}")


# --- reference policies on a run's own evaluation episodes ------------------------------------

class ConstantPolicy:
    """One fixed action in [-1, 1]^A at every step (a collapsed actor's evaluation action)."""

    def __init__(self, action: np.ndarray):
        self.action = np.asarray(action, np.float32)

    def reset(self):
        pass

    def __call__(self, obs) -> np.ndarray:
        return self.action


def reference_policy(action, action_dim: int, seed: int = 0):
    """None: uniform random actions (as the prefill); else one action per dimension in [-1, 1]."""
    if action is None:
        return c2rl.RandomPolicy(np.random.default_rng(seed), action_dim)
    action = np.asarray(action, float)
    if action.shape != (action_dim,) or not np.all(np.abs(action) <= 1):  # NaN is not in the box
        raise ValueError(f"--action {' '.join(f'{a:g}' for a in action.ravel())}: give {action_dim} "
                         f"actions in [-1, 1], e.g. --action {' '.join(['-1'] * action_dim)}")
    return ConstantPolicy(action)


def baseline(run_dir: Path, action=None, seed: int = 0, names=tuple(c2rl.EVAL_SEED_OFFSETS)) -> dict:
    """A constant action (or, action None, uniform random actions) on a run's own evaluation
    episodes -> {row name: (env steps, the run's evaluation returns, the policy's)}: the same
    environments (cfg.seed + c2rl.EVAL_SEED_OFFSETS), cfg.eval_episodes episodes per evaluation,
    so the same initial states (targets, poses) one by one; physics only, no frames (a background
    changes the pixels, never the physics); of the rows among `names` the run has."""
    if not 0 <= seed < 2 ** 31:
        raise ValueError(f"--seed must be in [0, 2^31), got {seed}")
    run = read_run(run_dir)
    if not len(run["returns"]):
        raise ValueError(f"{run_dir} has no evaluation yet: nothing to set a baseline beside")
    fields = {f.name for f in c2rl.dataclasses.fields(c2rl.Config)}
    cfg = c2rl.Config(**{k: v for k, v in run["config"].items() if k in fields})
    rows = {"eval_return": run["returns"], "eval_return_train": run["returns_train"]}
    curves = {}
    for name, offset in c2rl.EVAL_SEED_OFFSETS.items():
        if name not in names or not np.any(np.isfinite(rows[name])):
            continue  # not evaluated on the training videos
        env = c2rl.DMCEnv.from_config(cfg, None, offset)
        act = reference_policy(action, env.action_dim, seed)
        returns = [np.mean([c2rl.run_episode(env, act, render=False)["reward"].sum()
                            for _ in range(cfg.eval_episodes)]) for _ in rows[name]]
        curves[name] = (run["steps"], rows[name], np.array(returns))
    return curves


def baseline_table(curves: dict, action=None) -> str:
    policy = "random actions" if action is None else "--action " + " ".join(f"{a:g}" for a in action)
    lines = []
    for name, (steps, run_returns, policy_returns) in curves.items():
        lines += [f"{name}: the run beside {policy} on the same episodes", "",
                  "| env steps | run | policy | run − policy |", "|-|-|-|-|"]
        lines += [f"| {int(s)} | {a:.1f} | {b:.1f} | {a - b:.1f} |" for s, a, b in zip(steps, run_returns, policy_returns)]
        lines += ["", f"score (last 3): run {score(run_returns):.1f}, policy {score(policy_returns):.1f}; "
                      f"mean |run − policy| {np.mean(np.abs(run_returns - policy_returns)):.1f}", ""]
    return "\n".join(lines).rstrip()


def same_episodes(run: dict) -> tuple:
    """What fixes a run's held-out evaluation episodes: runs equal in it (of either method, on any
    background: the background changes pixels, not physics) play the same episodes, evaluation
    after evaluation, so a shorter one's are a prefix of a longer one's."""
    return (run["config"]["task"], *(run["config"].get(k) for k in ("seed", "eval_episodes", "action_repeat", "time_limit")))


def longest_per_episodes(runs: list[dict]) -> dict:
    """{same_episodes: the run of those episodes with the most evaluations} of the evaluated runs."""
    longest = {}
    for r in (r for r in runs if len(r["returns"])):
        if len(r["returns"]) > len(longest.get(same_episodes(r), {"returns": ()})["returns"]):
            longest[same_episodes(r)] = r
    return longest


def random_curves(run_dirs: list[Path], seed: int = 0) -> dict:
    """{run directory: the return of uniform random actions on each of its held-out evaluations'
    own episodes} (baseline(), physics only), played once per set of same_episodes; a run not
    evaluated yet is left out."""
    runs = [r for r in map(read_run, run_dirs) if len(r["returns"])]
    played = {k: baseline(r["dir"], None, seed, ("eval_return",))["eval_return"][2]
              for k, r in longest_per_episodes(runs).items()}
    return {r["dir"]: played[same_episodes(r)][:len(r["returns"])] for r in runs}


def random_beside(runs: list[dict]) -> list[dict]:
    """Random actions on the held-out evaluation episodes of `runs`, as runs of one curve named
    "random": one per set of same_episodes (the methods of one seed play the same ones), so a seed
    is counted once, over its longest run's evaluations."""
    curves = random_curves([r["dir"] for r in runs])
    return [{"curves": {"random": (r["steps"], curves[r["dir"]])}} for r in longest_per_episodes(runs).values()]


# --- Eq. 15: similarity of latent states ------------------------------------------------------

def encode_episodes(agent, cfg, episodes: list[dict], r_low: float, r_high: float):
    """Posterior latent states of whole episodes -> z [N, F], DSCL bins [N], episode ids [N].

    z_t = [E q(s_t | h_t, e_t), h_t]: the posterior mean rather than a sample; h_t follows the
    sampled states, as in training, so z depends on torch's generator (analyze seeds it)."""
    feats, bins, ids = [], [], []
    with torch.no_grad():
        for i, ep in enumerate(episodes):
            obs = torch.from_numpy(ep["obs"])[:, None]  # [L, 1, H, W, 3]
            post, _ = agent.wm.rssm.observe(agent.wm.encoder(obs), torch.from_numpy(ep["action"])[:, None])
            feats.append(torch.cat([post["mean"], post["deter"]], -1)[:, 0])  # [L, F]
            limited = c2rl.limited_returns(torch.from_numpy(ep["reward"]), cfg.return_window)
            bins.append(c2rl.discretize_returns(limited, r_low, r_high, cfg.return_bins))
            ids.append(torch.full((len(limited),), i))
    return torch.cat(feats).numpy(), torch.cat(bins).numpy(), torch.cat(ids).numpy()


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Eq. 15: S(s_i, s_j) = s_iᵀ s_j / (|s_i| |s_j|), row by row."""
    return (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-12)


def pair_similarities(z, bins, ids, rng: np.random.Generator, pairs: int = 20000) -> dict:
    """Cosine similarities of DSCL positive pairs (equal bin, different episodes) and negative pairs
    (different bins), from uniformly drawn sample pairs."""
    i, j = rng.integers(len(z), size=(2, 20 * pairs))
    positive = (bins[i] == bins[j]) & (ids[i] != ids[j])
    negative = bins[i] != bins[j]
    out = {}
    for name, keep in (("positive", positive), ("negative", negative)):
        sel = np.flatnonzero(keep)[:pairs]
        out[name] = cosine(z[i[sel]], z[j[sel]])
    return out


def summarize(sims: dict) -> dict:
    return {k: {"mean": float(v.mean()) if len(v) else float("nan"),
                "std": float(v.std()) if len(v) else float("nan"), "pairs": int(len(v))}
            for k, v in sims.items()}


def load_agent(run_dir: Path):
    ckpt = c2rl.load_checkpoint(run_dir, prefix="")
    cfg = c2rl.Config(**ckpt["config"])
    agent = c2rl.Agent(cfg, ckpt["action_dim"])
    agent.load_state_dict(ckpt["agent"])
    return agent.eval(), cfg, ckpt


def stored_episodes(run_dir: Path, max_episodes: int) -> list[dict]:
    """The run's last `max_episodes` stored (training) episodes: obs, action, reward."""
    files = rundir.episode_files(Path(run_dir) / "episodes")[-max_episodes:]
    if len(files) < 2:
        raise ValueError(f"{run_dir}: analyze needs at least two stored episodes")
    episodes = []
    for _, path in files:
        rundir.check_regular(path, str(run_dir))
        try:
            with np.load(path) as ep:
                episodes.append({k: ep[k] for k in ("obs", "action", "reward")})
        except Exception as e:
            raise ValueError(f"{run_dir}: episode {path.name} is unreadable ({type(e).__name__})") from None
    return episodes


def played_episodes(ckpt: dict, episodes: int) -> dict:
    """The checkpoint's agent playing at least `episodes` episodes of its evaluation environments
    with the evaluation action tanh(μ) (c2rl.evaluate, on the CPU, on the run's own seeds and
    threads) -> {row name: [episodes]}: "eval_return" on the held-out videos and, for the natural
    background, "eval_return_train" on the training videos: the same policy on both, so a gap
    between them is the videos', not the policy's."""
    cfg = c2rl.Config(**ckpt["config"])
    cfg = c2rl.dataclasses.replace(cfg, device="cpu", eval_train_videos=cfg.background == "natural")
    run = c2rl.make_run(cfg, quiet=True)
    run.agent.load_state_dict(ckpt["agent"])
    run.agent.eval()
    played = defaultdict(list)
    while min(map(len, played.values()), default=0) < episodes:
        for name, eps in c2rl.evaluate(run, run.cfg)["episodes"].items():
            played[name] += eps
    return {name: eps[:episodes] for name, eps in played.items()}


# the episodes Eq. 15 is measured on: a run's stored ones, then those its final agent plays
EPISODE_SETS = {"stored": "stored (training videos, as collected)", "eval_return": "held-out videos, final policy",
                "eval_return_train": "training videos, final policy"}


def check_analysis_counts(max_episodes: int, played: int):
    if max_episodes < 2 or played < 0 or played == 1:
        raise ValueError(f"--episodes must be >= 2 and --played 0 or >= 2 (pairs come from different "
                         f"episodes), got {max_episodes} and {played}")


def analyze(run_dir: Path, out: Path | None = None, max_episodes: int = 100, seed: int = 0,
            played: int = 0) -> dict:
    """Eq. 15 on a run's latent states, with its latest world model and its own DSCL bins (the
    checkpoint's R_min / R_max) -> {"run", "config", "sets": {EPISODE_SETS name: {"episodes",
    "bins", "positive", "negative" (summarize), "gap": positive − negative mean}}}: its last
    `max_episodes` stored episodes and, `played` > 0, that many episodes its agent plays on the
    held-out (and training) videos (played_episodes). `out`: the histograms as a PNG."""
    check_analysis_counts(max_episodes, played)
    if out is not None:
        rundir.check_out(out)
    agent, cfg, ckpt = load_agent(run_dir)
    sets = {"stored": stored_episodes(run_dir, max_episodes)}
    if played:
        sets.update(played_episodes(ckpt, played))
    low, high = ckpt["return_range"]
    if not np.isfinite(low):  # never trained: the range of the stored episodes
        replay, return_range = c2rl.Replay(np.random.default_rng(seed), cfg.return_window), c2rl.ReturnRange()
        for ep in sets["stored"]:
            replay.add(ep)
            return_range.update(replay.episodes[-1]["limited"])
        low, high = return_range.low, return_range.high
    result, sims_by_set = {"run": str(run_dir), "config": ckpt["config"], "sets": {}}, {}
    for name, episodes in sets.items():
        with torch.random.fork_rng(devices=[]):  # h_t follows the sampled s_t: each set's draws from `seed`
            torch.manual_seed(seed)
            z, bins, ids = encode_episodes(agent, cfg, episodes, low, high)
        sims_by_set[name] = pair_similarities(z, bins, ids, np.random.default_rng(seed))
        summary = summarize(sims_by_set[name])
        result["sets"][name] = {"episodes": len(episodes), "bins": int(len(np.unique(bins))), **summary,
                                "gap": summary["positive"]["mean"] - summary["negative"]["mean"]}
    if out is not None:
        histogram({EPISODE_SETS[name]: sims for name, sims in sims_by_set.items()}, out,
                  f"{Path(run_dir).resolve().name} ({label(group_key(ckpt['config']))}): Eq. 15 cosine similarity")
        result["png"] = str(out)
    return result


def analysis_table(results: list[dict]) -> str:
    """analyze() of several runs as markdown: one row per run and episode set, then per task and set
    over seeds each arm's positive − negative gap (mean ± std, 95% t-interval), then each C2RL arm's
    gap against CVRL's and each β ≠ 0 against β = 0's (95% Welch): does DSCL draw same-return states
    closer than other states, more than CVRL does and more with β, on the videos it trained on and
    on the held-out ones?"""
    lines = ["| run | set | episodes | bins | positive | negative | positive − negative |", "|-|-|-|-|-|-|-|"]
    gaps = defaultdict(list)  # (task, background, set, method, β) -> gaps over seeds
    for r in results:
        cfg = r["config"]
        for name, s in r["sets"].items():
            lines.append(f"| {Path(r['run']).name} | {EPISODE_SETS[name]} | {s['episodes']} | {s['bins']} | "
                         f"{s['positive']['mean']:.3f} ± {s['positive']['std']:.3f} | "
                         f"{s['negative']['mean']:.3f} ± {s['negative']['std']:.3f} | {s['gap']:.3f} |")
            if np.isfinite(s["gap"]):
                task, method, beta = group_key(cfg)
                gaps[(task, cfg.get("background", "standard"), name, method, beta)].append(s["gap"])
    arm = lambda key: "cvrl" if key[3] == "cvrl" else f"c2rl β={key[4]:g}"
    order = lambda k: (k[0], k[1], list(EPISODE_SETS).index(k[2]), k[3] != "cvrl", k[4] or 0.0)
    lines += ["", "| task | background | set | arm | seeds | positive − negative, mean ± std | 95% CI |",
              "|-|-|-|-|-|-|-|"]
    for key in sorted(gaps, key=order):
        x = gaps[key]
        lines.append(f"| {key[0]} | {key[1]} | {EPISODE_SETS[key[2]]} | {arm(key)} | {len(x)} | {mean_std(x, 3)} | "
                     f"{ci_cell(x, 3)} |")
    for reference, name in ((("cvrl", None), "CVRL"), (("c2rl", 0.0), "β = 0")):  # against CVRL, against DSCL off
        lines += ["", f"| task | background | set | arm | seeds (arm, {name}) | its gap − {name}'s | 95% CI | reading |",
                  "|-|-|-|-|-|-|-|-|"]
        for key in sorted(gaps, key=order):
            other = gaps.get((*key[:3], *reference), [])
            if key[3] == "c2rl" and key[3:] != reference and len(gaps[key]) > 1 and len(other) > 1:
                names = (arm(key), arm((*key[:3], *reference)))
                lines.append(f"| {key[0]} | {key[1]} | {EPISODE_SETS[key[2]]} | {arm(key)} | {len(gaps[key])}, "
                             f"{len(other)} | {difference_cells(gaps[key], other, names, 3)} |")
    return without_empty_tables("\n".join(lines))


def analysis_figures(run_dirs: list[Path], out: str | None, figures: str) -> list[Path]:
    """Where analyze draws each run's histograms: `out` for one run, else similarity_RUNNAME.png in
    `figures` (beside the others, never in a run); checked before any work starts."""
    if out is not None and len(run_dirs) > 1:
        raise ValueError(f"--out names one PNG, for one run; {len(run_dirs)} runs draw theirs into --figures")
    names = [Path(d).resolve().name for d in run_dirs]
    clash = next((n for n in names if names.count(n) > 1), None)
    if clash is not None:
        raise ValueError(f"two runs are named {clash}: their figures would share one name; analyze them apart")
    pngs = [Path(out)] if out is not None else [Path(figures) / f"similarity_{n}.png" for n in names]
    for png in pngs:
        rundir.check_out(png, "--out" if out is not None else "--figures")
    return pngs


def histogram(panels: dict, out: Path, title: str):
    """One panel per entry of `panels` ({name: {"positive": sims, "negative": sims}}), the two
    kinds of pairs overlaid with their means in the legend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False, sharey=True)
    for ax, (name, sims) in zip(axes[0], panels.items()):
        for kind, values in sims.items():
            if len(values):
                ax.hist(values, bins=50, range=(-1, 1), alpha=0.5, density=True,
                        label=f"{kind} ({values.mean():.3f})")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("cosine similarity S(s_i, s_j)")
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("density")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, out)
    plt.close(fig)


def similarity_experiment(task: str, episodes: int, updates: int, seed: int, preset: str,
                          out: Path | None = None, quiet: bool = False) -> dict:
    """Offline Fig. 5a: a fixed random-policy dataset, the world model alone trained for `updates`
    steps with C2RL and with CVRL from the same seed, then Eq. 15 on the same dataset for both."""
    if updates < 1 or episodes < 2:
        raise ValueError(f"--updates must be >= 1 and --episodes >= 2 (pairs come from different episodes), "
                         f"got {updates} and {episodes}")
    if not 0 <= seed < 2 ** 31:
        raise ValueError(f"--seed must be in [0, 2^31), got {seed}")
    if out is not None:  # before the experiment, not after it
        rundir.check_out(out)
    if preset == "auto":  # as c2rl.py's --preset auto on this machine: the experiment runs on the CPU
        preset = c2rl.auto_preset("cpu")[0]
    c2rl.keep_freed_memory()
    precision = c2rl.resolve_precision("auto", torch.device("cpu"))[0]
    base = {**c2rl.presets(preset, task), "task": task, "preset": preset, "seed": seed, "precision": precision}
    cfg0 = c2rl.Config(**base)
    frames = episodes * (cfg0.time_limit // cfg0.action_repeat + 1) * cfg0.image_size ** 2 * 3
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") if hasattr(os, "sysconf") else 0
    if memory and frames > memory:  # the dataset is held in memory: refused now, not after hours
        raise ValueError(f"--episodes {episodes}: their frames need {frames / 2 ** 30:.0f} GiB, more than "
                         f"this machine's {memory / 2 ** 30:.0f} GiB")
    env = c2rl.DMCEnv.from_config(cfg0)
    policy = c2rl.RandomPolicy(np.random.default_rng(seed), env.action_dim)
    data = [c2rl.run_episode(env, policy) for _ in range(episodes)]
    results, sims_by_method = {}, {}
    for method in ("c2rl", "cvrl"):
        cfg = c2rl.Config(**{**base, "method": method})
        c2rl.seed_everything(seed, False)
        agent = c2rl.Agent(cfg, env.action_dim)
        opts = c2rl.make_optimizers(agent, cfg)
        replay, return_range = c2rl.Replay(np.random.default_rng(seed), cfg.return_window), c2rl.ReturnRange()
        for ep in data:
            replay.add(ep)
        for k in range(updates):
            batch = c2rl.sample_batch(replay, return_range, cfg, torch.device("cpu"))
            metrics, _, grads = c2rl.world_model_gradients(agent, batch, cfg)
            c2rl.apply_gradients(agent, opts, grads, cfg)
        if not quiet:
            print(f"similarity: {method}: {updates} world-model updates, last loss "
                  f"{metrics['loss_model'].item():.3f}", flush=True)
        z, bins, ids = encode_episodes(agent.eval(), cfg, data, return_range.low, return_range.high)
        sims_by_method[method] = pair_similarities(z, bins, ids, np.random.default_rng(seed))
        results[method] = summarize(sims_by_method[method])
    if out is not None:
        histogram(sims_by_method, out, f"{task}: {episodes} episodes, {updates} world-model updates, seed {seed}")
    return results


def similarity_table(results: dict) -> str:
    lines = ["| pairs | C2RL mean ± std | CVRL mean ± std | pairs drawn |", "|-|-|-|-|"]
    for kind in ("positive", "negative"):
        a, b = results["c2rl"][kind], results["cvrl"][kind]
        lines.append(f"| {kind} | {a['mean']:.3f} ± {a['std']:.3f} | {b['mean']:.3f} ± {b['std']:.3f} | {a['pairs']} |")
    return "\n".join(lines)


# --- sweeps -------------------------------------------------------------------------------------

def grid(tasks, methods, betas, seeds, seed_first: bool = False) -> list[dict]:
    """One spec per run; CVRL has no DSCL, so β does not multiply its runs. seed_first orders the
    runs seed by seed (every method of seed 0, then of seed 1, ...), so that runs side by side
    under --parallel are the methods of one seed and their wall times compare."""
    specs = []  # each value once: a run named twice is one run, not two launched on one directory
    tasks, methods, betas, seeds = (list(dict.fromkeys(v)) for v in (tasks, methods, betas, seeds))
    for task in tasks:
        for method in methods:
            for beta in (betas if method == "c2rl" else [None]):
                for seed in seeds:
                    name = f"{task}__{method}" + (f"__beta{beta:g}" if beta is not None else "") + f"__seed{seed}"
                    args = ["--task", task, "--method", method, "--seed", str(seed)]
                    specs.append({"name": name, "seed": seed,
                                  "args": args + (["--beta", str(beta)] if beta is not None else [])})
    return sorted(specs, key=lambda spec: seeds.index(spec["seed"])) if seed_first else specs


def run_status(run_dir: Path, steps: int | None = None) -> str:
    """'running' (another process holds its lock), 'finished', 'interrupted' (a checkpoint to
    resume) or 'new'. A run that finished short of `steps` env steps (a sweep given a larger
    --steps) is 'interrupted': --resume carries it on from its last checkpoint."""
    if Path(run_dir).is_dir() and rundir.lock_holder(run_dir) is not None:
        return "running"
    try:
        counters = c2rl.load_checkpoint(run_dir)["counters"]
    except ValueError:
        return "new"
    short = steps is not None and counters.get("env_steps", 0) < steps
    return "finished" if counters["finished"] and not short else "interrupted"


def asked_steps(passthrough: list[str]) -> int | None:
    """The --steps a sweep passes to its runs, or None where it passes none."""
    parsed, _ = c2rl.build_parser().parse_known_args(passthrough)
    return vars(parsed).get("steps")


def command(spec: dict, root: Path, passthrough: list[str]) -> tuple[list[str], str]:
    run_dir = root / spec["name"]
    status = run_status(run_dir, asked_steps(passthrough))
    where = ["--resume", str(run_dir)] if status == "interrupted" else ["--logdir", str(run_dir)]
    return [sys.executable, str(HERE / "c2rl.py"), *spec["args"], *passthrough, *where], status


def launch(spec: dict, root: Path, passthrough: list[str], log_path: str,
           children: "Children | None" = None) -> int | str:
    """Run one grid point as its status is when its turn comes (another sweep over the same root
    may have run or be running it meanwhile) -> c2rl.py's exit status, or "finished" / "running"
    when there was nothing to do, or "stopped" when the sweep was interrupted before its turn."""
    cmd, status = command(spec, root, passthrough)
    if status in ("finished", "running"):
        return status
    code = run_one(cmd, log_path, children)
    if code == 2:  # refused because another process took the run first: its run, not a failure
        after = run_status(root / spec["name"])
        return after if after in ("finished", "running") else code
    return code


class Children:
    """The c2rl.py processes a local sweep has running: stop() sends each SIGINT (each stops at
    its last checkpoint, and the same sweep resumes it) and lets no more start."""

    def __init__(self):
        self.procs, self.stopping, self.lock = set(), False, threading.Lock()

    def stop(self) -> int:
        """-> how many runs were stopped."""
        with self.lock:
            self.stopping, procs = True, [p for p in self.procs if p.poll() is None]
        for proc in procs:
            proc.send_signal(signal.SIGINT)
        for proc in procs:
            proc.wait()
        return len(procs)


def run_one(cmd: list[str], log_path: str, children: Children | None = None) -> int | str:
    """Run one c2rl.py command, its console output to log_path -> its exit status ("stopped" when
    `children` is stopping and it never started)."""
    children = children or Children()
    with open(log_path, "ab") as log:
        with children.lock:
            if children.stopping:
                return "stopped"
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=HERE)
            children.procs.add(proc)
        try:
            return proc.wait()
        finally:
            with children.lock:
                children.procs.discard(proc)


def check_grid(tasks, methods, betas, seeds, passthrough: list[str]):
    """Every run's flags through c2rl.py's own parser and validation, before anything is written:
    ValueError with one line for the first bad one."""
    parser = c2rl.build_parser()
    parser.error = lambda message: (_ for _ in ()).throw(ValueError(message))  # raise, don't exit
    if owned := [a for a in ("--logdir", "--resume") if a in passthrough]:
        raise ValueError(f"{owned[0]} is set by the sweep (one directory per run under its --logdir)")
    for spec in grid(tasks, methods, betas, seeds):
        try:
            c2rl.parse_config(flags=(parser, vars(parser.parse_args([*spec["args"], *passthrough]))))
        except ValueError as e:
            raise ValueError(f"run {spec['name']}: {e}") from None


class SweepInterrupted(KeyboardInterrupt):
    pass


def check_root(root: Path):
    """A sweep's --logdir must take its run directories, logs/, summary.md and curves.png: proved
    before any run starts or anything is created (ValueError with one line)."""
    if root.exists() and not root.is_dir():
        raise ValueError(f"--logdir {root} is a file; give a directory (one run directory per run under it)")
    for name, kind in (("logs", "a directory"), ("summary.md", "a file"), ("curves.png", "a file")):
        path = root / name
        if path.exists() and path.is_dir() != (name == "logs"):
            raise ValueError(f"--logdir {root}: {path} must be {kind}, the sweep writes there; move it aside")
    try:
        root.mkdir(parents=True, exist_ok=True)
        (root / "logs").mkdir(exist_ok=True)
    except OSError as e:
        raise ValueError(f"--logdir {root} cannot be created ({e.strerror or type(e).__name__})") from None
    rundir.check_out(root / "logs" / "run.log", "--logdir")
    rundir.check_out(root / "summary.md", "--logdir")
    rundir.check_kind(root / "summary.md", "--logdir", "summary")
    rundir.check_kind(root / "curves.png", "--logdir", "png")


HORIZON = 100_000  # a sweep of runs longer than this tabulates them at each multiple of it


def start_ray(address: str):
    """Ray connected to the cluster at `address`, or to a local instance ("local") started with its
    workers at this process's priority, as --parallel's runs are (at Ray's default, nice 15, a
    sweep's runs give way to every other busy process)."""
    import ray
    local = {"_system_config": {"worker_niceness": 0}} if address == "local" else {}
    ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False,
             ignore_reinit_error=True, **local)
    return ray


def sweep(tasks, methods, betas, seeds, root: Path, passthrough: list[str], parallel: int = 1,
          ray_address: str | None = None, quiet: bool = False, seed_first: bool = False) -> dict:
    if parallel < 1:
        raise ValueError(f"--parallel must be >= 1 (runs at a time), got {parallel}")
    check_grid(tasks, methods, betas, seeds, passthrough)
    check_root(root)
    if "--threads" not in passthrough:  # share the cores between concurrent runs
        passthrough = [*passthrough, "--threads", str(max(1, rundir.cpu_cores() // max(1, parallel)))]
    jobs, skipped = [], []
    for spec in grid(tasks, methods, betas, seeds, seed_first):
        cmd, status = command(spec, root, passthrough)
        if status in ("finished", "running"):
            skipped.append((spec["name"], status))
        else:
            jobs.append((spec["name"], cmd, str(root / "logs" / f"{spec['name']}.log"), status, spec))
    say = (lambda *a: None) if quiet else print
    running = sum(status == "running" for _, status in skipped)
    say(f"sweep: {len(jobs)} runs to do ({sum(j[3] == 'interrupted' for j in jobs)} resumed), "
        f"{len(skipped) - running} finished already, {running} running in another process, "
        f"under {root}")
    if ray_address:
        ray = start_ray(ray_address)
        threads = int(passthrough[passthrough.index("--threads") + 1])
        remote = ray.remote(num_cpus=threads)(run_one)  # the run directories must be on shared storage
        codes = ray.get([remote.remote(cmd, log) for _, cmd, log, *_ in jobs])
        if ray_address == "local":
            ray.shutdown()
    else:
        children, pool = Children(), ThreadPoolExecutor(max_workers=max(1, parallel))
        try:
            futures = [pool.submit(launch, job[4], root, passthrough, job[2], children) for job in jobs]
            codes = [f.result() for f in futures]
        except KeyboardInterrupt as e:  # no run starts after it; the running ones stop at their checkpoints
            # a second signal waits for them
            previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in rundir.STOP_SIGNALS}
            try:
                stopped = children.stop()
                pool.shutdown(wait=True, cancel_futures=True)
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
            raise SweepInterrupted(f"sweep interrupted by {e or 'SIGINT'}: {stopped} running run(s) stopped "
                                   f"at their last checkpoint, none started after; the same command resumes "
                                   f"them") from None
        pool.shutdown()
    for (name, *_), code in zip(jobs, codes):
        if code in ("finished", "running"):
            say(f"sweep: {name} was {code} by another process when its turn came; left to it")
    failed = [name for (name, *_), code in zip(jobs, codes) if code not in (0, "finished", "running")]
    for name in failed:
        say(f"sweep: {name} failed; see {root / 'logs' / (name + '.log')}")
    dirs = [root / spec["name"] for spec in grid(tasks, methods, betas, seeds)
            if (root / spec["name"] / "metrics.jsonl").exists()]
    longest = max((read_run(d)["config"].get("steps", 0) for d in dirs), default=0)
    horizons = range(HORIZON, longest + 1, HORIZON) if longest > HORIZON else ()
    table = summary_text(dirs, horizons)
    rundir.atomic_write(root / "summary.md", lambda tmp: tmp.write_text(table + "\n"))
    say(table)
    if dirs:
        shown = ("eval_return", "eval_return_train") if "--eval-train-videos" in passthrough else ("eval_return",)
        plot([str(d) for d in dirs], str(root / "curves.png"), metrics=shown)
    if any(len(tasks) > 1 for tasks in normalised_scores(dirs).values()):
        profile_figure(dirs, root / "profile.png")
    return {"ran": [j[0] for j in jobs], "skipped": [name for name, _ in skipped], "failed": failed, "summary": table}


def score(returns: np.ndarray, last: int = 3) -> float:
    """A run's score: the mean of its last `last` evaluations (one evaluation is too noisy)."""
    return float(np.mean(returns[-last:]))


def welch_ci(a, b, level: float = 0.95) -> tuple[float, float, float]:
    """mean(a) - mean(b) and its Welch-t confidence interval (unequal variances; needs 2+ each)."""
    from scipy import stats
    a, b = np.asarray(a, float), np.asarray(b, float)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    diff, se = a.mean() - b.mean(), np.sqrt(va + vb)
    if se == 0:
        return float(diff), float(diff), float(diff)
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = stats.t.ppf(0.5 + level / 2, df) * se
    return float(diff), float(diff - half), float(diff + half)


def summary_groups(run_dirs: list[Path]) -> dict:
    """{(task, background, method, β): [finished runs with at least one evaluation]}."""
    groups = defaultdict(list)
    for d in run_dirs:
        run = read_run(d)
        if len(run["returns"]) and run["finished"]:
            task, method, beta = group_key(run["config"])
            groups[(task, run["config"].get("background", "standard"), method, beta)].append(run)
    return groups


def mean_ci(x, level: float = 0.95) -> tuple[float, float]:
    """The t-interval of the mean over seeds (sample std, n - 1 degrees of freedom; needs 2+)."""
    from scipy import stats
    x = np.asarray(x, float)
    half = stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
    return float(x.mean() - half), float(x.mean() + half)


def mean_std(x, digits: int = 1) -> str:
    """Values over seeds as "mean ± std" (ddof 0); one value alone, with no spread to give ("± 0.0"
    would read as seeds that agree); "-" where any is missing."""
    x = np.asarray(x, float)
    if not len(x) or not np.all(np.isfinite(x)):
        return "-"
    return f"{x[0]:.{digits}f}" if len(x) == 1 else f"{x.mean():.{digits}f} ± {x.std():.{digits}f}"


def ci_cell(x, digits: int = 1) -> str:
    """The 95% t-interval of the mean over seeds as "[low, high]"; "-" for fewer than two."""
    return "[{0:.{2}f}, {1:.{2}f}]".format(*mean_ci(x), digits) if len(x) > 1 else "-"


def summary_table(run_dirs: list[Path]) -> str:
    """Per task, background, method and β over seeds (mean ± std, std with ddof 0): the score (mean
    of the last three evaluations) and the 95% t-interval of its mean, the best and the final
    evaluation; on training videos too where they were run. Runs that did not reach their --steps
    are left out of it and named below it."""
    groups = summary_groups(run_dirs)
    lines = ["| task | background | method | β | seeds | env steps | score (last 3) | 95% CI | best | final | "
             "score, training videos |", "|-|-|-|-|-|-|-|-|-|-|-|"]
    for key in sorted(groups, key=str):
        runs = groups[key]
        scores = [score(r["returns"]) for r in runs]
        ci = ci_cell(scores)
        train = [score(r["returns_train"]) for r in runs]
        steps = min(int(r["steps"][-1]) for r in runs)
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {'-' if key[3] is None else f'{key[3]:g}'} | {len(runs)} | "
                     f"{steps} | {mean_std(scores)} | {ci} | {mean_std([r['returns'].max() for r in runs])} | "
                     f"{mean_std([r['returns'][-1] for r in runs])} | {mean_std(train)} |")
    unfinished = [r for r in map(read_run, run_dirs) if not r["finished"]]
    if unfinished:
        lines.append("\nLeft out, unfinished: " + ", ".join(
            f"{r['dir'].name} ({r['env_steps']} of {r['config'].get('steps')} env steps"
            + (", no evaluation yet)" if not len(r["returns"]) else ")") for r in unfinished) + ".")
    return "\n".join(lines)


def unique_runs(run_dirs: list[Path]) -> tuple[list[Path], list[str]]:
    """Each run once: a directory given twice, or two copies of one run (the same run id in their
    run.json), count as the first given -> (the runs, a line naming each left out)."""
    kept, seen, notes = [], {}, []
    for d in map(Path, run_dirs):
        try:
            run_id = json.loads((d / "run.json").read_text()).get("run_id") or None
        except (OSError, ValueError, AttributeError):
            run_id = None
        keys = [("dir", d.resolve())] + ([("id", run_id)] if run_id else [])
        first = next((seen[k] for k in keys if k in seen), None)
        if first is not None:
            why = "given twice" if d.resolve() == first.resolve() else f"a copy of it (run id {run_id})"
            notes.append(f"{d}: counted once, as {first} ({why})")
            continue
        seen.update({k: d for k in keys})
        kept.append(d)
    return kept, notes


def machine(run_dir: Path) -> str:
    """What a run ran on, from its run.json (one entry per start): the CPU models, threads and
    precisions of its starts, each value once, in order; "-" without a run.json."""
    try:
        starts = json.loads((Path(run_dir) / "run.json").read_text())["runs"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        return "-"
    once = lambda name: list(dict.fromkeys(str(s.get(name, "?")) for s in starts))
    threads = once("threads")
    return (f"{', '.join(once('cpu'))}; {', '.join(threads)} thread{'' if threads == ['1'] else 's'}; "
            f"{', '.join(once('precision'))}")


def random_score(random: dict | None, run: dict) -> float:
    """The score of random actions on `run`'s own evaluation episodes (`random`: random_curves);
    nan where they were not played."""
    return score(random[run["dir"]]) if random and run["dir"] in random else float("nan")


def runs_table(run_dirs: list[Path], random: dict | None = None) -> str:
    """One row per finished run: its score, best evaluation and score on the training videos, the
    score of random actions on its own episodes (where `random` (random_curves) holds them), its
    wall time (the run's own compute time, summed over its starts: the largest wall_s logged) and
    machine."""
    groups = summary_groups(run_dirs)
    lines = ["| task | background | method | β | seed | env steps | score (last 3) | best | "
             "score, training videos | random actions, same episodes | wall time (min) | machine |",
             "|-|-|-|-|-|-|-|-|-|-|-|-|"]
    for key in sorted(groups, key=str):
        for r in sorted(groups[key], key=lambda r: r["config"].get("seed", 0)):
            train = score(r["returns_train"])
            chance = random_score(random, r)
            lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {'-' if key[3] is None else f'{key[3]:g}'} | "
                         f"{r['config'].get('seed', '-')} | {int(r['steps'][-1])} | {score(r['returns']):.1f} | "
                         f"{r['returns'].max():.1f} | {f'{train:.1f}' if np.isfinite(train) else '-'} | "
                         f"{f'{chance:.1f}' if np.isfinite(chance) else '-'} | "
                         f"{r['wall_s'] / 60:.1f} | {machine(r['dir'])} |")
    return "\n".join(lines)


def costs(run_dir: Path, per: int = 5000) -> dict:
    """Where a run's time went, from the phase timings of its rows (collect_s, train_s with
    updates, eval_s): seconds per `per` env steps of training, evaluation and collection, the
    updates and acting steps they hold, and the run's wall time; and the median over training phases
    of seconds per update, the update's speed whatever pauses or busy neighbours some phases held.
    Rows without timings (runs from before they were logged) count for nothing; {} when none has
    them."""
    run = read_run(Path(run_dir))
    rows = run["rows"]
    if not any("train_s" in r or "collect_s" in r for r in rows):
        return {}
    total = lambda key: float(sum(r.get(key, 0.0) for r in rows))
    steps, repeat = max(run["env_steps"], 1), run["config"].get("action_repeat", 1)
    scale = per / steps
    collected = sum(1 for r in rows if "collect_s" in r)
    per_update = [r["train_s"] / r["updates"] for r in rows if r.get("updates")]
    return {"env_steps": run["env_steps"], "per": per, "train_s": total("train_s") * scale,
            "updates": total("updates") * scale, "eval_s": total("eval_s") * scale,
            "evals": sum(1 for r in rows if "eval_s" in r) * scale,
            "collect_s": total("collect_s") * scale, "acting_steps": per / repeat if collected else 0.0,
            "update_median_s": float(np.median(per_update)) if per_update else float("nan"),
            "wall_s": run["wall_s"]}


def costs_table(run_dirs: list[Path], per: int = 5000) -> str:
    """costs() of each run as a table: per `per` env steps, seconds and share of each part."""
    lines = [f"| run | env steps | training (s per {per // 1000}k) | evaluation | collection | share: train / eval / "
             "collect | s per update | s per update, median phase | wall time (min) |", "|-|-|-|-|-|-|-|-|-|"]
    for d in run_dirs:
        c = costs(d, per)
        if not c:
            lines.append(f"| {Path(d).name} | - | no phase timings in its rows | | | | | | |")
            continue
        parts = c["train_s"] + c["eval_s"] + c["collect_s"]
        share = " / ".join(f"{100 * c[k] / parts:.0f}%" for k in ("train_s", "eval_s", "collect_s")) if parts else "-"
        per_update = f"{c['train_s'] / c['updates']:.3f}" if c["updates"] else "-"
        lines.append(f"| {Path(d).name} | {c['env_steps']} | {c['train_s']:.1f} ({c['updates']:.0f} updates) | "
                     f"{c['eval_s']:.1f} ({c['evals']:.2f} evaluations) | {c['collect_s']:.1f} ({c['acting_steps']:.0f} acting "
                     f"steps) | {share} | {per_update} | {c['update_median_s']:.3f} | {c['wall_s'] / 60:.1f} |")
    return "\n".join(lines)


RECORDED_VERSIONS = ("python", "torch", *rundir.PHYSICS_PACKAGES)


def versions_note(run_dirs: list[Path]) -> str:
    """One line per recorded version (run.json: Python, torch, rundir.PHYSICS_PACKAGES) that differs
    between the starts of the runs tabulated, naming the runs of each value; "" when none differs
    (a start that did not record a version is left out of that version's comparison)."""
    seen = {name: defaultdict(list) for name in RECORDED_VERSIONS}
    for d in run_dirs:
        try:
            starts = json.loads((Path(d) / "run.json").read_text())["runs"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError):
            continue
        for start in starts if isinstance(starts, list) else []:
            for name in RECORDED_VERSIONS:
                value = start.get(name) if isinstance(start, dict) else None
                if value is not None and Path(d).name not in seen[name][value]:
                    seen[name][value].append(Path(d).name)
    lines = [f"- {name}: " + "; ".join(f"{v} ({', '.join(runs)})" for v, runs in values.items())
             for name, values in seen.items() if len(values) > 1]
    return ("The runs tabulated differ in recorded versions (these change rendering, physics or "
            "numerics, so results may differ with them):\n" + "\n".join(lines)) if lines else ""


def summary_text(run_dirs: list[Path], horizons=(), random: dict | None = None) -> str:
    """summary.md: the table over seeds, C2RL − CVRL, the aggregate over tasks, the tables at each
    of `horizons` env steps, the table of runs, what each run did between the horizons
    (behaviour_table), and where the runs' recorded versions differ; with
    `random` (random_curves), the table of evidence beside random actions and the anchors first.
    A table with no row yet (no finished run, no pair of methods) is left out. A run given twice
    counts once (unique_runs), and the table says so."""
    run_dirs, twice = unique_runs(run_dirs)
    parts = (evidence_table(run_dirs, random) if random is not None else "", summary_table(run_dirs),
             comparison_table(run_dirs), aggregate_table(run_dirs),
             horizon_table(run_dirs, horizons, random) if horizons else "", runs_table(run_dirs, random),
             behaviour_table(run_dirs, horizons, random), versions_note(run_dirs))
    blocks = [b for part in parts for b in part.split("\n\n")] + ["\n".join(twice)]
    return "\n\n".join(b for b in blocks if b.strip() and not is_empty_table(b))


def without_empty_tables(text: str) -> str:
    """Markdown blocks, those that are a table with no row left out."""
    return "\n\n".join(b for b in text.split("\n\n") if not is_empty_table(b))


def is_empty_table(block: str) -> bool:
    """A markdown table with its header and no row (nothing of its kind to show yet)."""
    lines = block.strip().splitlines()
    return len(lines) == 2 and lines[0].startswith("|") and set(lines[1]) <= set("|-")


def difference_cells(a, b, names=("C2RL", "CVRL"), digits: int = 1) -> str:
    """"diff | [low, high] | reading" of values `a` against values `b` over seeds (Welch, 95%), the
    reading naming the one ahead (`names`) where the interval excludes 0."""
    diff, low, high = welch_ci(a, b)
    reading = f"{names[0]} ahead" if low > 0 else f"{names[1]} ahead" if high < 0 else "not distinguishable"
    return f"{diff:.{digits}f} | [{low:.{digits}f}, {high:.{digits}f}] | {reading}"


def comparison_table(run_dirs: list[Path]) -> str:
    """C2RL − CVRL score per task, background and C2RL's β with its 95% Welch-t interval over
    seeds: each β against CVRL on its own, never β's pooled."""
    groups = summary_groups(run_dirs)
    lines = ["| task | background | C2RL's β | seeds (C2RL, CVRL) | C2RL − CVRL score | 95% CI | reading |",
             "|-|-|-|-|-|-|-|"]
    for task, bg, beta in sorted({(k[0], k[1], k[3]) for k in groups if k[2] == "c2rl"}):
        c2rl_runs, cvrl_runs = groups.get((task, bg, "c2rl", beta), []), groups.get((task, bg, "cvrl", None), [])
        if len(c2rl_runs) < 2 or len(cvrl_runs) < 2:
            continue
        cells = difference_cells([score(r["returns"]) for r in c2rl_runs], [score(r["returns"]) for r in cvrl_runs])
        lines.append(f"| {task} | {bg} | {beta:g} | {len(c2rl_runs)}, {len(cvrl_runs)} | {cells} |")
    return "\n".join(lines)


# Published scores at 100k env steps on the standard background, beside which the six-task table is
# read (context, not a ranking: other code, other budgets): Dreamer v1's own per-seed score file
# (5 seeds, mean ± std over seeds) and the Dreamer column of CURL's Table 1 (Laskin et al., 2020).
ANCHORS_100K = {"cartpole_swingup": ((139, 74), 326), "reacher_easy": ((125, 39), 314),
                "walker_walk": ((137, 58), 277), "cheetah_run": ((128, 51), 235),
                "finger_spin": ((8, 8), 341), "ball_in_cup_catch": ((73, 91), 246)}


def evidence_table(run_dirs: list[Path], random: dict | None = None) -> str:
    """Per task, background and method over finished runs: the score as mean ± std with its 95%
    t-interval, each seed's score, the mean wall time; the random policy's score on the same
    episodes (the mean over the runs of its score, where `random` (random_curves) holds them); the
    anchors at 100k env steps."""
    groups = summary_groups(run_dirs)
    lines = ["| task | background | method | seeds | score (last 3) | 95% CI | per seed | wall time (min) | "
             "random actions, same episodes | Dreamer v1, 5 seeds | CURL's Dreamer |", "|-|-|-|-|-|-|-|-|-|-|-|"]
    for key in sorted(groups, key=str):
        runs = sorted(groups[key], key=lambda r: r["config"].get("seed", 0))
        scores = [score(r["returns"]) for r in runs]
        ci = ci_cell(scores)
        chance = [x for x in (random_score(random, r) for r in runs) if np.isfinite(x)]
        (dreamer, dreamer_std), curl = ANCHORS_100K.get(key[0], ((None, None), None))
        anchors = (f"{dreamer} ± {dreamer_std} | {curl}" if key[1] == "standard" and dreamer is not None else "- | -")
        name = key[2] + ("" if key[3] is None else f" β={key[3]:g}")
        lines.append(f"| {key[0]} | {key[1]} | {name} | {len(runs)} | {mean_std(scores)} | {ci} | "
                     f"{', '.join(f'{x:.1f}' for x in scores)} | {np.mean([r['wall_s'] for r in runs]) / 60:.1f} | "
                     f"{f'{np.mean(chance):.1f}' if chance else '-'} | {anchors} |")
    return "\n".join(lines)


# --- a study at several horizons: how far each run had come at 100k, 200k, ... env steps ----------

def at_horizon(run: dict, horizon: int, random=None) -> dict | None:
    """A run as it stood at `horizon` env steps: its score (mean of the last three evaluations at
    or before it), its data efficiency (the area under its held-out curve up to it, as the mean of
    those evaluations, which are evenly spaced), the same score on the training videos and, given
    `random` (its random_curves entry), random actions' score on the same episodes; None when its
    evaluations have not reached `horizon` yet."""
    if not len(run["steps"]) or run["steps"][-1] < horizon:
        return None
    upto = run["steps"] <= horizon
    return {"score": score(run["returns"][upto]), "efficiency": float(run["returns"][upto].mean()),
            "score_train": score(run["returns_train"][upto]),
            "score_random": np.nan if random is None else score(np.asarray(random)[upto])}


def horizon_groups(run_dirs: list[Path], horizons, random: dict | None = None) -> dict:
    """{(task, background, method, β, horizon): [at_horizon of each run that reached it]}, finished
    or not (a 500k run counts at 100k once it has been evaluated there)."""
    groups = defaultdict(list)
    for run in map(read_run, run_dirs):
        task, method, beta = group_key(run["config"])
        for h in horizons:
            point = at_horizon(run, h, (random or {}).get(run["dir"]))
            if point is not None:
                groups[(task, run["config"].get("background", "standard"), method, beta, h)].append(point)
    return groups


def horizon_table(run_dirs: list[Path], horizons, random: dict | None = None) -> str:
    """Per task, background, env-step horizon and method, over the seeds that reached it: the score
    and the data efficiency (mean ± std, ddof 0, and the 95% t-interval of the mean), the gap of the
    training videos' score over the held-out one and, given `random` (random_curves), the score of
    random actions on the same episodes; then C2RL − CVRL of both with Welch intervals, one row per
    C2RL β, and each β ≠ 0 against β = 0 (DSCL off: the paper's ablation) the same way."""
    groups = horizon_groups(run_dirs, horizons, random)
    lines = ["| task | background | env steps | method | seeds | score (last 3) | 95% CI | data efficiency (mean of "
             "evaluations) | 95% CI | training videos − held-out score | random actions, same episodes |",
             "|-|-|-|-|-|-|-|-|-|-|-|"]
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[4], k[2], str(k[3]))):
        points = groups[key]
        values = {name: [p[name] for p in points] for name in ("score", "efficiency")}
        gaps = [p["score_train"] - p["score"] for p in points]
        beta = "" if key[3] is None else f" β={key[3]:g}"
        lines.append(f"| {key[0]} | {key[1]} | {key[4]} | {key[2]}{beta} | {len(points)} | {mean_std(values['score'])} | "
                     f"{ci_cell(values['score'])} | {mean_std(values['efficiency'])} | {ci_cell(values['efficiency'])} | "
                     f"{mean_std(gaps)} | {mean_std([p['score_random'] for p in points])} |")
    lines += ["", "| task | background | env steps | C2RL's β | seeds (C2RL, CVRL) | C2RL − CVRL score | 95% CI | "
              "reading | C2RL − CVRL data efficiency | 95% CI | reading |", "|-|-|-|-|-|-|-|-|-|-|-|"]
    for task, bg, h, beta in sorted({(k[0], k[1], k[4], k[3]) for k in groups if k[2] == "c2rl"}):
        a, b = groups.get((task, bg, "c2rl", beta, h), []), groups.get((task, bg, "cvrl", None, h), [])
        if len(a) > 1 and len(b) > 1:  # each β against CVRL on its own
            cells = [difference_cells([p[n] for p in a], [p[n] for p in b]) for n in ("score", "efficiency")]
            lines.append(f"| {task} | {bg} | {h} | {beta:g} | {len(a)}, {len(b)} | {cells[0]} | {cells[1]} |")
    lines += ["", "| task | background | env steps | C2RL's β | seeds (β, β = 0) | β − (β = 0) score | 95% CI | reading | "
              "β − (β = 0) data efficiency | 95% CI | reading |", "|-|-|-|-|-|-|-|-|-|-|-|"]
    for task, bg, h, beta in sorted({(k[0], k[1], k[4], k[3]) for k in groups if k[2] == "c2rl" and k[3] != 0}):
        a, b = groups.get((task, bg, "c2rl", beta, h), []), groups.get((task, bg, "c2rl", 0.0, h), [])
        if len(a) > 1 and len(b) > 1:  # the paper's ablation: DSCL on at β against DSCL off
            names = (f"β={beta:g}", "β=0")
            cells = [difference_cells([p[n] for p in a], [p[n] for p in b], names) for n in ("score", "efficiency")]
            lines.append(f"| {task} | {bg} | {h} | {beta:g} | {len(a)}, {len(b)} | {cells[0]} | {cells[1]} |")
    return without_empty_tables("\n".join(lines))


EDGE = 0.95  # |tanh μ| at or above it: the actor's mode sits at the action box's edge (README: Reading a flat run)


def response_points(groups: dict, task: str, background: str, horizon: int) -> dict:
    """Fig. 5c's numbers at one horizon, from horizon_groups: {"betas", "scores" (per β, over
    seeds), "means", "half" (half-widths of the 95% t-intervals; 0 for one seed), "cvrl" (mean,
    low, high; low = high = mean for one seed; None without CVRL), "random" (random actions'
    mean score over the runs, nan where not played)}."""
    at = {k[2:4]: v for k, v in groups.items() if k[:2] == (task, background) and k[4] == horizon}
    betas = sorted(b for m, b in at if m == "c2rl")
    scores = [np.array([p["score"] for p in at[("c2rl", b)]]) for b in betas]
    half = lambda x: x.mean() - mean_ci(x)[0] if len(x) > 1 else 0.0
    cvrl = np.array([p["score"] for p in at.get(("cvrl", None), [])])
    chance = [p["score_random"] for ps in at.values() for p in ps]
    return {"betas": betas, "scores": scores, "means": [x.mean() for x in scores], "half": [half(x) for x in scores],
            "cvrl": None if not len(cvrl) else (cvrl.mean(), *(mean_ci(cvrl) if len(cvrl) > 1 else (cvrl.mean(),) * 2)),
            "random": float(np.nanmean(chance)) if np.isfinite(chance).any() else float("nan")}


def response_figure(run_dirs: list[Path], horizons, out: Path, random: dict | None = None) -> Path:
    """Fig. 5c's shape: per task and background (a row) and horizon (a column), C2RL's score
    against β — the mean over seeds with its 95% t-interval, each seed a dot — and CVRL's mean with
    its interval as a band; random actions on the same episodes dashed, given `random`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups = horizon_groups(run_dirs, horizons, random)  # each run once: the caller's unique_runs
    panels = sorted({(k[0], k[1]) for k in groups if k[2] == "c2rl"})
    if not panels:
        raise ValueError("--response: no C2RL run has been evaluated at a horizon of --horizons yet")
    fig, axes = plt.subplots(len(panels), len(horizons), figsize=(4 * len(horizons), 3.2 * len(panels)),
                             squeeze=False)
    for row, (task, bg) in enumerate(panels):
        for col, h in enumerate(horizons):
            ax, r = axes[row][col], response_points(groups, task, bg, h)
            for b, x in zip(r["betas"], r["scores"]):
                ax.plot(np.full(len(x), b), x, ".", color="C0", alpha=0.4)
            if r["betas"]:
                ax.errorbar(r["betas"], r["means"], yerr=r["half"], color="C0", marker="o", capsize=3,
                            label="C2RL, 95% CI")
            if r["cvrl"] is not None:
                ax.axhline(r["cvrl"][0], color="C1", label="CVRL, 95% CI")
                ax.axhspan(r["cvrl"][1], r["cvrl"][2], color="C1", alpha=0.2)
            if np.isfinite(r["random"]):
                ax.axhline(r["random"], color="grey", ls="--", label="random actions")
            ax.set_title(f"{task} ({bg}), {steps_label(h)} env steps", fontsize=9)
            ax.set_xlabel("β (DSCL weight, Eq. 9)")
            ax.set_ylabel("score (last 3 held-out evaluations)")
            ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out)
    plt.close(fig)
    return Path(out)


def steps_label(steps: float) -> str:
    """100000 -> "100k"; a count of env steps that is not whole thousands as it is."""
    steps = int(steps)
    return f"{steps // 1000}k" if steps and steps % 1000 == 0 else str(steps)


def edge_note(run: dict) -> str:
    """When the run's actor reached the edge of the action box (its first training row with
    actor_abs_mode >= EDGE) and whether it left it: the first row of a last stretch below EDGE
    that lasts to the run's last row; "" without actor rows."""
    steps, modes = run["curves"]["actor_abs_mode"]
    name = run["dir"].name
    if not len(modes):
        return ""
    at = modes >= EDGE
    if not at.any():
        return f"- {name}: never at the edge (|tanh μ| ≥ {EDGE}; at most {modes.max():.2f})"
    text = f"- {name}: at the edge (|tanh μ| ≥ {EDGE}) from {steps[at.argmax()]:.0f} env steps; "
    if at[-1]:
        return text + f"on it at the last row ({steps[-1]:.0f} env steps: {modes[-1]:.2f})"
    left = len(at) - np.flatnonzero(at[::-1])[0]  # the first row after the last one at the edge
    return text + f"left it at {steps[left]:.0f} env steps and stayed below it to the last row ({steps[-1]:.0f})"


def behaviour_table(run_dirs: list[Path], horizons=(), random: dict | None = None) -> str:
    """What each run did between successive `horizons` (without them, from 0 to its --steps), from
    its training rows: its actor's |tanh μ| (actor_abs_mode: range, rows at the edge), its σ (the
    window's first and last row: shrinking as the actor settles, or growing until its samples are
    random signs), the least share of imagined actions beyond |a| > 0.99, the share of collected
    actions beyond it, the reward head's squared error on the training batches (2 (loss_reward −
    ½ log 2π): the loss is the unit-variance Gaussian's negative log-likelihood), and of its
    evaluations in the window the held-out score's lead over random actions on the same episodes
    (given `random`, random_curves), the training videos' lead over the held-out video, and the lead
    of the episodes it collected after its first update (the actor's samples plus exploration noise,
    on training videos) over its training-video evaluations after that update (its mode tanh(μ)): a
    mode far below its samples is a policy the evaluations do not show. A window not yet reached
    ends at the run's last row, marked "so far". Then, per run, edge_note. Runs without training
    rows are left out."""
    lines = [f"| run | env steps | actor \\|tanh μ\\| (range) | rows at the edge (≥ {EDGE}) | actor σ (first → last) | "
             "imagined actions beyond \\|a\\| > 0.99 (least) | collected actions beyond \\|a\\| > 0.99 | "
             "reward head's squared error | "
             "held-out − random actions (mean over evaluations) | training videos − held-out | "
             "collected − training videos (samples with noise − mode, means) |",
             "|-|-|-|-|-|-|-|-|-|-|-|"]
    notes = []
    column = lambda run, name, low, high: (lambda s, v: v[(s > low) & (s <= high)])(*run["curves"][name])
    for run in (read_run(d, ("actor_abs_mode", "actor_std", "actor_saturated", "action_saturated", "loss_reward",
                             "train_return")) for d in run_dirs):
        if not len(run["curves"]["actor_abs_mode"][1]):
            continue
        first_update = run["curves"]["actor_abs_mode"][0][0]  # the episodes up to it are the seed episodes
        ends = sorted(horizons) or [run["config"].get("steps", run["env_steps"])]
        chance = None if random is None or run["dir"] not in random else np.asarray(random[run["dir"]], float)
        for low, high in zip([-1, *ends], ends):
            if run["env_steps"] <= max(low, 0):
                break
            end = min(high, run["env_steps"])
            modes, least = column(run, "actor_abs_mode", low, high), column(run, "actor_saturated", low, high)
            sigmas = column(run, "actor_std", low, high)
            collected, reward = column(run, "action_saturated", low, high), column(run, "loss_reward", low, high)
            evals = (run["steps"] > low) & (run["steps"] <= high)
            held, train = run["returns"][evals], run["returns_train"][evals]
            lead = lambda x, word: f"{x.mean():+.1f} ({int((x < 0).sum())} of {len(x)} {word})" if len(x) and np.all(np.isfinite(x)) else "-"
            rand = chance[evals[:len(chance)]] if chance is not None else np.array([])  # random_curves: a prefix
            collected_returns = column(run, "train_return", max(low, first_update), high)
            trained_mode = run["returns_train"][evals & (run["steps"] >= first_update)]  # evaluated after an update
            sampled_lead = (f"{collected_returns.mean() - trained_mode.mean():+.1f}" if len(collected_returns)
                            and len(trained_mode) and np.all(np.isfinite(trained_mode)) else "-")
            cells = [f"{modes.min():.2f}–{modes.max():.2f}" if len(modes) else "-",
                     f"{int((modes >= EDGE).sum())} of {len(modes)}" if len(modes) else "-",
                     f"{sigmas[0]:.2g} → {sigmas[-1]:.2g}" if len(sigmas) else "-",
                     f"{least.min():.2f}" if len(least) else "-", f"{collected.mean():.2f}" if len(collected) else "-",
                     f"{2 * (reward - 0.5 * math.log(2 * math.pi)).mean():.3f}" if len(reward) else "-",
                     lead(held - rand, "below") if len(rand) == len(held) else "-", lead(train - held, "behind"),
                     sampled_lead]
            window = f"{steps_label(max(low, 0))}–{steps_label(end)}" + (" (so far)" if end < high else "")
            lines.append(f"| {run['dir'].name} | {window} | " + " | ".join(cells) + " |")
        notes.append(edge_note(run))
    return "\n".join(lines) + ("\n\n" + "\n".join(notes) if notes else "")


# --- aggregates over tasks: interquartile mean and performance profile (Agarwal et al., 2021) ----

def iqm(x, axis=None):
    """The interquartile mean (of all values, or along `axis`): the mean of the middle half, a
    quarter of the values cut from each end (scipy's trim_mean, as rliable computes it)."""
    from scipy import stats
    return stats.trim_mean(np.asarray(x, float), 0.25, axis=axis)


def stratified_bootstrap(by_task: list, statistic, level: float = 0.95, resamples: int = 10000, seed: int = 0):
    """The percentile interval (low, high) of statistic(all runs, axis) when each task's seeds are
    resampled with replacement within that task (scipy's bootstrap over one sample per task); a
    task of one seed contributes its one run to every resample (scipy resamples only samples of
    two or more, so those runs join each resample as constants). A statistic of several values
    (the profile's) puts them first and gets an interval for each."""
    import warnings
    from scipy import stats
    tasks = [np.asarray(x, float).ravel() for x in by_task]
    samples = [x for x in tasks if len(x) > 1]
    fixed = np.concatenate([x for x in tasks if len(x) == 1] + [np.empty(0)])
    if not samples:  # every task one seed: every resample is the runs themselves
        point = statistic(fixed, axis=-1)
        return point, point
    stat = lambda *xs, axis=-1: statistic(np.concatenate(
        [*xs, np.broadcast_to(fixed, xs[0].shape[:-1] + fixed.shape)], axis=-1), axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)  # all seeds of every task equal: the point
        r = stats.bootstrap(samples, stat, n_resamples=resamples, confidence_level=level, method="percentile",
                            rng=np.random.default_rng(seed))
    return r.confidence_interval.low, r.confidence_interval.high


def normalised_scores(run_dirs: list[Path]) -> dict:
    """{(background, method, β): {task: [the score of each finished run / its episode's most]}}: a
    DMC reward is in [0, 1] per env step, so an episode's most is its time_limit (1000)."""
    out = defaultdict(dict)
    most = lambda r: r["config"].get("time_limit", c2rl.Config.time_limit)
    for (task, bg, method, beta), runs in summary_groups(run_dirs).items():
        out[(bg, method, beta)][task] = [score(r["returns"]) / most(r) for r in runs]
    return out


def aggregate_table(run_dirs: list[Path]) -> str:
    """Per background and method over two or more tasks: the IQM and the mean of the normalised
    scores of all runs, each with its stratified-bootstrap 95% interval; "" with fewer tasks."""
    lines = ["| background | method | tasks | runs | IQM normalised score | 95% CI (stratified bootstrap) | "
             "mean normalised score | 95% CI |", "|-|-|-|-|-|-|-|-|"]
    for (bg, method, beta), tasks in sorted(normalised_scores(run_dirs).items(), key=str):
        if len(tasks) < 2:
            continue
        by_task = [tasks[t] for t in sorted(tasks)]
        runs = np.concatenate(by_task)
        cells = []
        for point, statistic in ((iqm(runs), iqm), (runs.mean(), np.mean)):
            cells.append(f"{point:.3f} | [{{:.3f}}, {{:.3f}}]".format(*stratified_bootstrap(by_task, statistic)))
        name = method + ("" if beta is None else f" β={beta:g}")
        lines.append(f"| {bg} | {name} | {len(tasks)} | {len(runs)} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def fraction_above(scores, taus, axis: int = -1) -> np.ndarray:
    """The performance profile: for each τ the fraction of runs (along `axis`) whose normalised
    score exceeds τ -> [len(taus), the other axes of scores]."""
    x = np.moveaxis(np.asarray(scores, float), axis, -1)
    return np.moveaxis((x[..., None, :] > np.asarray(taus, float)[:, None]).mean(-1), -1, 0)


def profile_figure(run_dirs: list[Path], out: Path) -> Path:
    """The performance profile of each background and method over its tasks, with the
    stratified-bootstrap 95% band of each point."""
    rundir.check_out(out, "--profile")
    groups = {k: v for k, v in normalised_scores(run_dirs).items() if len(v) > 1}
    if not groups:
        raise ValueError("a performance profile needs finished runs of two or more tasks")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = np.linspace(0, 1, 101)
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for (bg, method, beta), tasks in sorted(groups.items(), key=str):
        by_task = [tasks[t] for t in sorted(tasks)]
        runs = np.concatenate(by_task)
        low, high = stratified_bootstrap(by_task, lambda x, axis: fraction_above(x, taus, axis))
        name = f"{method}{'' if beta is None else f' β={beta:g}'}, {bg} ({len(tasks)} tasks, {len(runs)} runs)"
        line, = ax.plot(taus, fraction_above(runs, taus), label=name)
        ax.fill_between(taus, low, high, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("normalised score τ (return / episode length)")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out)
    plt.close(fig)
    return Path(out)


# --- CLI ----------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plot", help="evaluation curves of run directories, mean ± std over seeds")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", default="curves.png", help="PNG to write")
    p.add_argument("--title", default="", help="figure title")
    p.add_argument("--names", nargs="+", default=None,
                   help="a curve name per run directory (equal names: seeds of one curve, finished or not)")
    p.add_argument("--metric", nargs="+", default=["eval_return"], metavar="NAME",
                   help="logged columns to draw, a line style each (e.g. actor_abs_mode actor_std; "
                        "eval_return eval_return_train)")
    p.add_argument("--random", action="store_true",
                   help="also random actions on the runs' own held-out evaluation episodes (physics only, minutes)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that is not this command's own kind of file")
    p = sub.add_parser("analyze", help="Eq. 15 similarities of runs' latent states, per run and per arm over seeds")
    p.add_argument("runs", nargs="+", metavar="run", help="run directories")
    p.add_argument("--out", default=None, help="one run's histogram PNG (default: similarity_RUNNAME.png in --figures)")
    p.add_argument("--figures", default=".", metavar="DIR", help="directory of each run's similarity_RUNNAME.png")
    p.add_argument("--table", default=None, metavar="MD", help="markdown file of the tables (default: print only)")
    p.add_argument("--episodes", type=int, default=100, help="most recent stored episodes to encode")
    p.add_argument("--played", type=int, default=0, metavar="N",
                   help="also N episodes the final agent plays on the held-out (and training) videos")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that is not this command's own kind of file")
    p = sub.add_parser("similarity", help="offline Fig. 5a: C2RL vs CVRL world models on one dataset")
    p.add_argument("--task", default="walker_walk")
    p.add_argument("--episodes", type=int, default=20, help="random-policy episodes in the dataset")
    p.add_argument("--updates", type=int, default=300, help="world-model updates per method")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="cpu", help="c2rl.py preset of the model and batch sizes")
    p.add_argument("--out", default="similarity.png", help="histogram PNG")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that is not this command's own kind of file")
    p = sub.add_parser("baseline", help="a constant or random policy on a run's own evaluation episodes")
    p.add_argument("run", help="run directory (config.json and metrics.jsonl are enough)")
    p.add_argument("--action", nargs="+", type=float, default=None, metavar="A",
                   help="a constant action, one value per dimension in [-1, 1] (default: uniform random actions)")
    p.add_argument("--seed", type=int, default=0, help="generator of the random actions")
    p = sub.add_parser("costs", help="where run directories' time went: seconds per 5k env steps of each part")
    p.add_argument("runs", nargs="+", help="run directories")
    p = sub.add_parser("summary", help="summary.md of run directories: over seeds, C2RL − CVRL, per run")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", default=None, help="markdown file to write (default: print only)")
    p.add_argument("--horizons", nargs="+", type=int, default=(), metavar="STEPS",
                   help="also each method's score, data efficiency and C2RL − CVRL as they stood at these env steps")
    p.add_argument("--profile", default=None, metavar="PNG",
                   help="also the performance profile over tasks (fraction of runs above each normalised score)")
    p.add_argument("--response", default=None, metavar="PNG",
                   help="Fig. 5c: C2RL's score against β at each of --horizons, CVRL as a band")
    p.add_argument("--random", action="store_true",
                   help="also per task the score of random actions on the runs' own evaluation episodes (physics "
                        "only, minutes), beside the published 100k anchors")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out that is not this command's own kind of file")
    p = sub.add_parser("publish", help="copy runs' config.json, run.json and the metrics rows their checkpoints cover "
                                       "to ROOT/<run>/ (never episodes or checkpoints; a record is lengthened, "
                                       "never replaced)")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--to", required=True, metavar="ROOT", help="directory of the published records, e.g. docs/results/X")
    p = sub.add_parser("keep", help="a copy of each run as it stands at --at env steps (its checkpoint, rows, "
                                    "episodes linked), for analyze there after the run is carried on")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--at", type=int, required=True, metavar="STEPS", help="the env steps a run must stand at")
    p.add_argument("--to", required=True, metavar="ROOT", help="directory of the copies, outside every run")
    p.add_argument("--watch", type=float, default=0.0, metavar="SECONDS",
                   help="look again every SECONDS until each run is kept or has moved past --at")
    p = sub.add_parser("agree", help="how far two records of one run agree, row by row, timings aside: "
                                     "exit 0 when every row compared does, 1 naming the first that does not")
    p.add_argument("runs", nargs=2, metavar="RUN", help="two run directories (or published records)")
    p = sub.add_parser("sweep", help="a grid of runs, locally or on Ray; unknown flags go to c2rl.py")
    p.add_argument("--tasks", nargs="+", required=True)
    p.add_argument("--methods", nargs="+", default=["c2rl"], choices=["c2rl", "cvrl"])
    p.add_argument("--betas", nargs="+", type=float, default=[1.5])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--logdir", default="runs/sweep", help="ROOT: one run directory per run under it")
    p.add_argument("--parallel", type=int, default=1, help="local runs at a time")
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="run each as a Ray task ('local' starts one)")
    p.add_argument("--seed-first", action="store_true",
                   help="order the runs seed by seed (all methods of one seed side by side under --parallel)")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args, passthrough = parser.parse_known_args(argv)
    if passthrough and args.command != "sweep":
        parser.error(f"unrecognized arguments: {' '.join(passthrough)}")
    try:
        outs = {"plot": [("out", "png")], "analyze": [("out", "png"), ("table", "summary")], "similarity": [("out", "png")],
                "summary": [("out", "summary"), ("profile", "png"), ("response", "png")]}.get(args.command, [])
        if args.command == "analyze":
            check_analysis_counts(args.episodes, args.played)
            args.runs, twice = unique_runs([Path(d) for d in args.runs])
            figures = analysis_figures(args.runs, args.out, args.figures)
        for name, kind in outs:  # an existing file of another kind is kept, unless --overwrite
            if getattr(args, name) is not None:
                rundir.check_out(getattr(args, name), f"--{name}")
                rundir.check_kind(getattr(args, name), f"--{name}", kind, args.overwrite)
        if args.command == "plot":
            print(f"wrote {plot(args.runs, args.out, args.title, args.names, tuple(args.metric), args.random)}")
        elif args.command == "analyze":
            for d, png in zip(args.runs, figures):  # every run readable before the first is analyzed
                rundir.check_kind(png, "--figures", "png", args.overwrite)
                c2rl.load_checkpoint(d, prefix="")
            results = []
            for d, png in zip(args.runs, figures):
                results.append(analyze(d, png, args.episodes, played=args.played))
                print(f"wrote {png}", flush=True)
            text = "\n\n".join([analysis_table(results), *(["\n".join(twice)] if twice else [])])
            print(text)
            if args.table is not None:
                rundir.atomic_write(Path(args.table), lambda tmp: tmp.write_text(text + "\n"))
                print(f"wrote {args.table}")
        elif args.command == "baseline":
            print(baseline_table(baseline(Path(args.run), args.action, args.seed), args.action))
        elif args.command == "costs":
            print(costs_table([Path(d) for d in args.runs]))
        elif args.command == "summary":
            out = None if args.out is None else rundir.check_out(args.out)
            profile = None if args.profile is None else rundir.check_out(args.profile, "--profile")
            if any(h < 1 for h in args.horizons):
                raise ValueError("--horizons must be env steps >= 1")
            if args.response is not None and not args.horizons:
                raise ValueError("--response draws the score at each of --horizons: give --horizons")
            given = [Path(d) for d in args.runs]  # summary_text names a run given twice
            dirs = unique_runs(given)[0]
            random = random_curves(dirs) if args.random else None
            text = summary_text(given, args.horizons, random)
            print(text)
            if out is not None:
                rundir.atomic_write(out, lambda tmp: tmp.write_text(text + "\n"))
                print(f"wrote {out}")
            if profile is not None:
                print(f"wrote {profile_figure(dirs, profile)}")
            if args.response is not None:
                print(f"wrote {response_figure(dirs, args.horizons, Path(args.response), random)}")
        elif args.command == "publish":
            done, waiting = publish([Path(d) for d in args.runs], Path(args.to))
            for r in done:
                print(f"published {r['dir']}: {r['rows']} rows, to {r['env_steps']} env steps")
            for line in waiting:
                print(f"set aside {line}")
        elif args.command == "keep":
            if args.at < 1 or args.watch < 0:
                raise ValueError("--at must be env steps >= 1 and --watch seconds >= 0")
            keep_all([Path(d) for d in args.runs], args.at, Path(args.to), args.watch,
                     lambda line: print(line, flush=True))
        elif args.command == "agree":
            a, b = map(Path, args.runs)
            r = agreement(a, b)
            print(agreement_text(a, b, r))
            return 0 if r["first_difference"] is None else 1
        elif args.command == "similarity":
            r = similarity_experiment(args.task, args.episodes, args.updates, args.seed, args.preset, Path(args.out))
            print(similarity_table(r))
            print(f"wrote {args.out}")
        else:
            r = sweep(args.tasks, args.methods, args.betas, args.seeds, Path(args.logdir), passthrough,
                      args.parallel, args.ray, seed_first=args.seed_first)
            return 1 if r["failed"] else 0
    except ValueError as e:
        print(f"experiments: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # a sweep's runs stop at their own checkpoints; started again, it resumes them
        print(f"experiments: {e}" if isinstance(e, SweepInterrupted) else
              f"experiments: interrupted by {e or 'SIGINT'}", file=sys.stderr)
        return 130
    return 0


def _stop(signum, frame):
    """Every stop signal (Ctrl-C, kill, a closed terminal) as Ctrl-C is: a sweep stops its runs."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


if __name__ == "__main__":
    for sig in rundir.STOP_SIGNALS:  # loaded: each stop signal is a KeyboardInterrupt naming it
        signal.signal(sig, _stop)
    sys.exit(main())
