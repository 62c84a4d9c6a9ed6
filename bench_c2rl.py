"""Where the time goes in c2rl: seconds per update (world model / behaviour), collection rate vs the
bare environment, replay bytes per frame, peak RSS, and the update's FLOPs against the machine's
measured fp32 matmul rate. Medians over several repetitions after a warm-up.

    python bench_c2rl.py            # a table
    python bench_c2rl.py --json     # one JSON object
"""
import argparse
import json
import platform
import resource
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import c2rl


def median_time(fn, repeats: int, device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        c2rl.sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def update_flops(cfg: c2rl.Config, device) -> float:
    """FLOPs of one world-model + behaviour update (matmuls and convolutions, forward and backward)."""
    agent = c2rl.Agent(cfg, 2).to(device)
    opts = c2rl.make_optimizers(agent, cfg)
    batch = c2rl.synthetic_batch(cfg, 2, device)
    with FlopCounterMode(display=False) as counter:
        _, post = c2rl.update_world_model(agent, opts, batch, cfg)
        c2rl.update_behaviour(agent, opts, post, cfg)
    return float(counter.get_total_flops())


def matmul_rate(device, n: int = 2048, repeats: int = 5) -> float:
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    return 2 * n ** 3 / median_time(lambda: a @ b, repeats, device)


def collection_rates(task: str, fast_render: bool, device, repeats: int, steps: int = 200) -> tuple[float, float]:
    """Agent steps/s of the collection loop (policy + environment) and of the bare environment
    (step + render, random actions): medians over `repeats` interleaved episodes of each."""
    cfg = c2rl.Config(task=task, fast_render=fast_render)
    env = c2rl.DMCEnv(task, 0, cfg.action_repeat, steps * cfg.action_repeat, 64, 0, fast_render)
    agent = c2rl.Agent(cfg, env.action_dim).to(device)
    rng = np.random.default_rng(0)
    c2rl.run_episode(env, agent, device, True, 0.3)  # warm-up: GL context, first kernels
    collect, bare = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ep = c2rl.run_episode(env, agent, device, True, 0.3)
        collect.append((len(ep["reward"]) - 1) / (time.perf_counter() - t0))
        env.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, env.action_dim))
        bare.append(steps / (time.perf_counter() - t0))
    return float(np.median(collect)), float(np.median(bare))


def replay_bytes_per_frame() -> float:
    env = c2rl.DMCEnv("reacher_easy", 0, 2, 200, 64, 0, True)
    replay = c2rl.Replay(np.random.default_rng(0), 10)
    replay.add(c2rl.run_episode(env, None, None, True, 0, rng=np.random.default_rng(0)))
    frames = sum(len(e["obs"]) for e in replay.episodes)
    return replay.nbytes() / frames


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="cpu | cuda")
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions per figure")
    p.add_argument("--warmup", type=int, default=8,
                   help="untimed updates first (the heap stops growing after ~7 paper-size updates)")
    p.add_argument("--task", default="reacher_easy", help="task of the collection figures")
    args = p.parse_args()
    if args.repeats < 1 or args.warmup < 0:
        p.error("--repeats must be >= 1 and --warmup >= 0")
    try:
        device = c2rl.resolve_device(args.device)
    except ValueError as e:
        p.error(str(e))
    c2rl.keep_freed_memory()
    threads = c2rl.cpu_cores()
    torch.set_num_threads(threads)
    torch.manual_seed(0)

    r = {"machine": f"{platform.processor() or platform.machine()}, {threads} CPU threads"
                    + (f", {torch.cuda.get_device_name()}" if device.type == "cuda" else ""),
         "device": str(device)}
    for preset in ("paper", "cpu"):
        cfg = c2rl.Config(**{**c2rl.presets(preset, "reacher_easy"), "preset": preset})
        agent = c2rl.Agent(cfg, 2).to(device)
        wm, beh = c2rl.time_update(agent, cfg, device, repeats=args.repeats, warmup=args.warmup)
        r[f"world_model_s_{preset}"], r[f"behaviour_s_{preset}"], r[f"update_s_{preset}"] = wm, beh, wm + beh
        r[f"update_gflop_{preset}"] = update_flops(cfg, device) / 1e9
    r["matmul_gflops"] = matmul_rate(device) / 1e9
    r["update_share_of_matmul_rate_paper"] = r["update_gflop_paper"] / r["update_s_paper"] / r["matmul_gflops"]
    for fast in (False, True):
        collect, bare = collection_rates(args.task, fast, device, args.repeats)
        suffix = "_fast_render" if fast else ""
        r[f"collect_steps_per_s{suffix}"], r[f"env_steps_per_s{suffix}"] = collect, bare
        r[f"collect_over_env{suffix}"] = collect / bare
    r["replay_bytes_per_frame"] = replay_bytes_per_frame()
    r["replay_over_raw_uint8"] = r["replay_bytes_per_frame"] / (64 * 64 * 3)
    r["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    if device.type == "cuda":
        r["peak_cuda_gb"] = torch.cuda.max_memory_allocated() / 2 ** 30

    if args.json:
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}))
        return
    print(f"c2rl benchmark on {r['machine']} ({device}), medians of {args.repeats} after {args.warmup} warm-up updates")
    rows = [("update, paper (50 x 50)", f"{r['update_s_paper']:.2f} s",
             f"world model {r['world_model_s_paper']:.2f} s + behaviour {r['behaviour_s_paper']:.2f} s"),
            ("update, cpu preset", f"{r['update_s_cpu']:.2f} s",
             f"world model {r['world_model_s_cpu']:.2f} s + behaviour {r['behaviour_s_cpu']:.2f} s"),
            ("update FLOPs, paper", f"{r['update_gflop_paper']:.0f} GFLOP",
             f"{r['update_gflop_paper'] / r['update_s_paper']:.0f} GFLOP/s = "
             f"{100 * r['update_share_of_matmul_rate_paper']:.0f}% of the {r['matmul_gflops']:.0f} GFLOP/s fp32 matmul rate"),
            ("collection, standard render", f"{r['collect_steps_per_s']:.1f} steps/s",
             f"bare env step+render {r['env_steps_per_s']:.1f}/s, ratio {r['collect_over_env']:.2f}"),
            ("collection, --fast-render", f"{r['collect_steps_per_s_fast_render']:.1f} steps/s",
             f"bare env step+render {r['env_steps_per_s_fast_render']:.1f}/s, ratio {r['collect_over_env_fast_render']:.2f}"),
            ("replay", f"{r['replay_bytes_per_frame']:.0f} B/frame",
             f"{r['replay_over_raw_uint8']:.4f} x raw uint8 64x64x3"),
            ("peak RSS", f"{r['peak_rss_gb']:.2f} GiB", "")]
    for name, value, detail in rows:
        print(f"  {name:<34} {value:>16}   {detail}")


if __name__ == "__main__":
    main()
