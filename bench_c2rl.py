"""Where the time goes in c2rl: seconds per update, acting, collection, memory and FLOPs.

Seconds per update (world model / behaviour and the three optimizer steps) in fp32 and in bf16, the
acting step, collection rate vs the bare environment, replay bytes per frame, peak RSS, and the
update's FLOPs against the machine's measured fp32 and bf16 matmul rates. Medians over several
repetitions after a warm-up.

    python bench_c2rl.py            # a table
    python bench_c2rl.py --json     # one JSON object
"""
import argparse
import dataclasses
import json
import os
import resource
import signal
import sys
import time

if __name__ == "__main__":  # Ctrl-C while torch and dm_control load: one line, no traceback
    signal.signal(signal.SIGINT, lambda *_: (sys.stderr.write("bench_c2rl: interrupted while starting\n"),
                                             os._exit(130)))

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import c2rl
import rundir


def median_time(fn, repeats: int, device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        c2rl.sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def acting_ms(cfg: c2rl.Config, device, repeats: int, steps: int = 50) -> float:
    """Median milliseconds of one batch-1 acting step (encoder, posterior, actor, plan step if any)."""
    agent = c2rl.Agent(cfg, 2).to(device)
    obs = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8, device=device)

    def episode():
        state = agent.initial_state(device)
        for _ in range(steps):
            _, state = agent.policy(obs, state, True, 0.3)
    return 1000 * median_time(episode, repeats, device) / steps


def update_fn(cfg: c2rl.Config, device):
    """A function doing one world-model + behaviour update of a fresh agent on a synthetic batch."""
    agent = c2rl.Agent(cfg, 2).to(device)
    opts = c2rl.make_optimizers(agent, cfg)
    batch = c2rl.synthetic_batch(cfg, 2, device)

    def update():
        c2rl.update(agent, opts, batch, cfg)
        c2rl.sync(device)
    return update


def profile_update(preset: str, precision: str, device, warmup: int, rows: int = 12) -> str:
    """torch.profiler's table of one update's operators by self time, after `warmup` updates."""
    from torch.profiler import ProfilerActivity, profile
    update = update_fn(c2rl.Config(**{**c2rl.presets(preset, "reacher_easy"), "preset": preset,
                                      "precision": precision}), device)
    for _ in range(warmup):
        update()
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        update()
    key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    return prof.key_averages().table(sort_by=key, row_limit=rows)


def count_flops(fn) -> int:
    """FLOPs of fn() in matmuls and convolutions (2 per multiply-add), forward and backward."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def update_flops(cfg: c2rl.Config, device) -> float:
    """FLOPs of one world-model + behaviour update (matmuls and convolutions, forward and backward)."""
    return float(count_flops(update_fn(cfg, device)))


def matmul_rate(device, dtype=torch.float32, n: int = 2048, repeats: int = 5) -> float:
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    return 2 * n ** 3 / median_time(lambda: a @ b, repeats, device)


def collection_rates(task: str, fast_render: bool, device, repeats: int, steps: int = 200) -> tuple[float, float]:
    """Agent steps/s of the collection loop (policy + environment) and of the bare environment
    (step + render, random actions): medians over `repeats` interleaved episodes of each."""
    cfg = c2rl.Config(task=task, fast_render=fast_render, plan_lr=0.0, precision="fp32")  # the plain actor
    env = c2rl.DMCEnv.from_config(dataclasses.replace(cfg, time_limit=steps * cfg.action_repeat))
    agent = c2rl.Agent(cfg, env.action_dim).to(device)
    rng = np.random.default_rng(0)
    policy = c2rl.AgentPolicy(agent, device, explore=True, noise=0.3)
    c2rl.run_episode(env, policy)  # warm-up: GL context, first kernels
    collect, bare = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ep = c2rl.run_episode(env, policy)
        collect.append((len(ep["reward"]) - 1) / (time.perf_counter() - t0))
        env.reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, env.action_dim))
        bare.append(steps / (time.perf_counter() - t0))
    return float(np.median(collect)), float(np.median(bare))


def replay_bytes_per_frame() -> float:
    env = c2rl.DMCEnv("reacher_easy", seed=0, action_repeat=2, time_limit=200, fast_render=True)
    replay = c2rl.Replay(np.random.default_rng(0), 10)
    replay.add(c2rl.run_episode(env, c2rl.RandomPolicy(np.random.default_rng(0), env.action_dim)))
    frames = sum(len(e["obs"]) for e in replay.episodes)
    return replay.nbytes() / frames


def timed_precisions(device, asked_bf16: bool) -> tuple[tuple, str]:
    """fp32 always; bf16 where the device has bf16 units or when asked -> (precisions, why not bf16)."""
    if c2rl.resolve_precision("auto", device)[0] == "bf16" or asked_bf16:
        return ("fp32", "bf16"), ""
    return ("fp32",), ("bf16 not timed: this device has no bf16 units, so torch emulates it many "
                       "times slower (--bf16 times it anyway)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="cpu | cuda")
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions per figure")
    p.add_argument("--warmup", type=int, default=8,
                   help="untimed updates first (the heap stops growing after ~7 paper-size updates)")
    p.add_argument("--task", default="reacher_easy", help="task of the collection figures")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: one per core)")
    p.add_argument("--bf16", action="store_true",
                   help="time bf16 also where the device has no bf16 units (emulated there: many times slower)")
    p.add_argument("--profile", default=None, metavar="PRESET:PRECISION",
                   help="only print the per-operator profile of one update, e.g. paper:bf16")
    return p


def main():
    p = build_parser()
    args = p.parse_args()
    if args.repeats < 1 or args.warmup < 0 or not 0 <= args.threads <= 4096:
        p.error("--repeats must be >= 1, --warmup >= 0 and --threads in [0, 4096]")
    try:  # everything checked before minutes of timing
        device = c2rl.resolve_device(args.device)
        c2rl.task_parts(args.task)
    except ValueError as e:
        p.error(str(e))
    c2rl.keep_freed_memory()
    threads = args.threads or rundir.cpu_cores()
    torch.set_num_threads(threads)
    torch.manual_seed(0)

    busy = rundir.busy_cores()
    if busy is not None and busy >= 0.5:  # a shared machine reads like a slow one: say which it is
        print(f"warning: {busy:.1f} of {os.cpu_count()} cores busy with other processes at the start: "
              f"the figures below measure a shared machine, not this one idle", file=sys.stderr, flush=True)
    if args.profile:
        preset, _, precision = args.profile.partition(":")
        if preset not in ("paper", "cpu") or precision not in ("fp32", "bf16"):
            p.error(f"--profile must be paper|cpu:fp32|bf16, not {args.profile!r}")
        print(profile_update(preset, precision, device, args.warmup))
        return
    r = {"machine": f"{rundir.cpu_identity()['cpu']}, {threads} CPU threads"
                    + (f", {torch.cuda.get_device_name()}" if device.type == "cuda" else ""),
         "device": str(device), "busy_cores_at_start": busy}
    auto, why = c2rl.resolve_precision("auto", device)
    r["precision_auto"] = f"{auto} ({why})"
    precisions, note = timed_precisions(device, args.bf16)
    say = (lambda *a: None) if args.json else (lambda text: print(text, flush=True))
    show = lambda name, value, detail="": say(f"  {name:<40} {value:>16}   {detail}")
    say(f"c2rl benchmark on {r['machine']} ({device}), medians of {args.repeats} after {args.warmup} "
        f"warm-up updates; --precision auto: {r['precision_auto']}")
    if note:
        say(f"  {note}")
    for preset in ("paper", "cpu"):
        for precision in precisions:
            cfg = c2rl.Config(**{**c2rl.presets(preset, "reacher_easy"), "preset": preset, "precision": precision})
            agent = c2rl.Agent(cfg, 2).to(device)
            wm, beh = c2rl.time_update(agent, cfg, device, repeats=args.repeats, warmup=args.warmup)
            key = f"{preset}_{precision}"
            r[f"world_model_s_{key}"], r[f"behaviour_s_{key}"], r[f"update_s_{key}"] = wm, beh, wm + beh
            show(f"update, {preset} {precision}", f"{wm + beh:.3f} s",
                 f"world model {wm:.3f} s + behaviour and steps {beh:.3f} s")
            del agent
        for k in ("world_model_s", "behaviour_s", "update_s"):  # what --precision auto runs
            r[f"{k}_{preset}"] = r[f"{k}_{preset}_{auto}"]
        r[f"update_gflop_{preset}"] = update_flops(cfg, device) / 1e9
        if "bf16" in precisions:
            r[f"bf16_speedup_{preset}"] = r[f"update_s_{preset}_fp32"] / r[f"update_s_{preset}_bf16"]
            show(f"bf16 speed-up, {preset}", f"{r[f'bf16_speedup_{preset}']:.2f}x")
    r["matmul_gflops"] = r["matmul_gflops_fp32"] = matmul_rate(device) / 1e9
    if "bf16" in precisions:
        r["matmul_gflops_bf16"] = matmul_rate(device, torch.bfloat16) / 1e9
    for precision in precisions:
        rate = r["update_gflop_paper"] / r[f"update_s_paper_{precision}"]
        r[f"update_gflops_paper_{precision}"] = rate
        r[f"update_share_of_fp32_peak_paper_{precision}"] = rate / r["matmul_gflops_fp32"]
        if "bf16" in precisions:
            r[f"update_share_of_bf16_peak_paper_{precision}"] = rate / r["matmul_gflops_bf16"]
        show(f"update FLOP rate, paper {precision}", f"{rate:.0f} GFLOP/s",
             f"{r['update_gflop_paper']:.0f} GFLOP an update; {100 * rate / r['matmul_gflops_fp32']:.0f}% of the "
             f"{r['matmul_gflops_fp32']:.0f} GFLOP/s fp32 matmul rate"
             + (f", {100 * rate / r['matmul_gflops_bf16']:.0f}% of the {r['matmul_gflops_bf16']:.0f} GFLOP/s bf16 rate"
                if "bf16" in precisions else ""))
    r["update_share_of_matmul_rate_paper"] = r["update_gflop_paper"] / r["update_s_paper"] / r[f"matmul_gflops_{auto}"]
    cpu = c2rl.presets("cpu", "reacher_easy")
    acting = [("fp32", {"precision": "fp32", "plan_lr": 0.0})]
    acting += [("bf16", {"precision": "bf16", "plan_lr": 0.0})] if "bf16" in precisions else []
    acting += [("fp32_plan", {"precision": "fp32", "plan_lr": 0.003})]
    for name, kw in acting:
        cfg = c2rl.Config(**{**cpu, **kw})
        with c2rl.autocast(cfg.precision, device.type):
            r[f"acting_ms_cpu_{name}"] = acting_ms(cfg, device, args.repeats)
        show(f"acting step, cpu preset {name.replace('_plan', ' + plan step')}", f"{r[f'acting_ms_cpu_{name}']:.2f} ms")
    for fast in (False, True):
        collect, bare = collection_rates(args.task, fast, device, args.repeats)
        suffix = "_fast_render" if fast else ""
        r[f"collect_steps_per_s{suffix}"], r[f"env_steps_per_s{suffix}"] = collect, bare
        r[f"collect_over_env{suffix}"] = collect / bare
        show(f"collection, {'--fast-render' if fast else 'standard render'}", f"{collect:.1f} steps/s",
             f"bare env step+render {bare:.1f}/s, ratio {collect / bare:.2f}")
    r["replay_bytes_per_frame"] = replay_bytes_per_frame()
    r["replay_over_raw_uint8"] = r["replay_bytes_per_frame"] / (64 * 64 * 3)
    show("replay", f"{r['replay_bytes_per_frame']:.0f} B/frame", f"{r['replay_over_raw_uint8']:.4f} x raw uint8 64x64x3")
    r["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    show("peak RSS", f"{r['peak_rss_gb']:.2f} GiB")
    if device.type == "cuda":
        r["peak_cuda_gb"] = torch.cuda.max_memory_allocated() / 2 ** 30
        show("peak CUDA memory", f"{r['peak_cuda_gb']:.2f} GiB")
    if args.json:
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}))


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.default_int_handler)  # loaded: Ctrl-C is KeyboardInterrupt again
    try:
        main()
    except KeyboardInterrupt:
        print("bench_c2rl: interrupted", file=sys.stderr)
        sys.exit(130)
