"""The correctness spec of c2rl.py: every equation against a slow float64 oracle, the structure
the paper requires of the model, and small real runs of the loop.

Tests are named after the equation they check (test_eq10_..., test_eq12_...) and stand in the
order of c2rl.py: config, one section per equation, networks, world model, behaviour,
optimisation, replay, environment, the loop, CLI; then runs and resume, natural backgrounds,
experiments.py and bench_c2rl.py."""
import dataclasses
import gc
import importlib.metadata
import json
import math
import os
import pickle
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import bench_c2rl
import c2rl
import experiments
import natural_bg
import rundir

# The tests send this process SIGINT: Python's own handler, even where the suite was started with
# SIGINT ignored (a shell's background job).
signal.signal(signal.SIGINT, signal.default_int_handler)
settings.register_profile("ci", derandomize=True, max_examples=40, deadline=None, print_blob=True)
settings.register_profile("dev", max_examples=300, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
torch.set_num_threads(2)

HERE = Path(__file__).parent
floats = st.floats(-10, 10, allow_nan=False, width=32)


# --- the environment the spec runs in -------------------------------------------------------------

def lock_mismatches(lock_text: str, installed) -> list[str]:
    """requirements.txt's `name==version` pins against installed(name) -> 'name: installed X,
    lock Y' for each pin that differs (None: not installed)."""
    out = []
    for line in lock_text.splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" not in line:
            continue
        name, want = (part.strip() for part in line.split("==", 1))
        have = installed(name)
        if have != want:
            out.append(f"{name}: installed {have or 'nothing'}, lock {want}")
    return out


def installed_or_none(name: str):
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def test_lock_reader_names_each_pin_that_differs_and_only_those():
    lock = "# header\nfoo==1.0\n    # via bar\nbar==2.0+cpu\nbaz==3\n"
    versions = {"foo": "1.0", "bar": "2.0"}
    assert lock_mismatches(lock, versions.get) == ["bar: installed 2.0, lock 2.0+cpu",
                                                   "baz: installed nothing, lock 3"]


def test_installed_packages_are_the_lock():
    """Every distribution requirements.txt pins is installed at its pinned version."""
    lock = (HERE / "requirements.txt").read_text()
    assert sum("==" in line for line in lock.splitlines()) > 30  # the whole closure, not a short list
    bad = lock_mismatches(lock, installed_or_none)
    assert not bad, f"installed packages differ from requirements.txt ({'; '.join(bad)}): run pip install -r requirements.txt"


def test_ci_runs_exactly_the_readmes_test_command():
    readme = [line.split("#")[0].strip() for line in (HERE / "README.md").read_text().splitlines()]
    command = [line for line in readme if line.startswith("python -m pytest")]
    assert len(command) == 1 and "-n 2" in command[0]  # two workers, one per core of a 2-core machine
    ci = [line.strip() for line in (HERE / ".ci" / "run").read_text().splitlines() if line.strip()]
    assert ci[-1] == command[0]


def readme_commands() -> list[list[str]]:
    """Every `python c2rl.py | experiments.py | bench_c2rl.py ...` command the README shows, in its
    bash blocks and inline, as [program, *argv]."""
    text = (HERE / "README.md").read_text()
    lines = [line for block in re.findall(r"```bash\n(.*?)```", text, re.S)
             for line in block.replace("\\\n", " ").splitlines()]
    lines += [" ".join(m.split()) for m in re.findall(r"`(python \w+\.py[^`]*)`", text)]
    argvs = [shlex.split(line, comments=True) for line in lines]
    return [argv[1:] for argv in argvs
            if argv[:1] == ["python"] and argv[1:2] in (["c2rl.py"], ["experiments.py"], ["bench_c2rl.py"])]


def test_every_command_the_readme_shows_takes_the_codes_own_flags():
    """Each README command parses with its program's own parser (a sweep's flags for c2rl.py through
    c2rl's parser and validation too), so a flag renamed in the code and not in the README fails
    here; commands with a placeholder "..." or --help are only counted."""
    commands = readme_commands()
    count = {p: sum(c[0] == p for c in commands) for p in ("c2rl.py", "experiments.py", "bench_c2rl.py")}
    assert count["c2rl.py"] >= 5 and count["experiments.py"] >= 20 and count["bench_c2rl.py"] >= 4, count
    for program, *argv in commands:
        if "..." in argv or "--help" in argv:
            continue
        shown = f"README: python {program} {' '.join(argv)}"
        try:
            if program == "c2rl.py":
                parser, flags = c2rl.parse_flags(argv)
                if "resume" not in flags:  # a placeholder run directory: the flags alone
                    c2rl.parse_config(flags=(parser, flags))
            elif program == "experiments.py":
                args, passthrough = experiments.build_parser().parse_known_args(argv)
                if args.command == "sweep":
                    experiments.check_grid(args.tasks, args.methods, args.betas, args.seeds, passthrough)
                else:
                    assert not passthrough, f"{shown}: {passthrough} unknown"
            else:
                bench_c2rl.build_parser().parse_args(argv)
        except (SystemExit, ValueError) as e:
            pytest.fail(f"{shown}: {type(e).__name__} {e} (the parser's message: captured stderr)")


# --- helpers and float64 oracles, written out by hand ---------------------------------------------

def tensor(values, dtype=torch.float64):
    return torch.tensor(values, dtype=dtype)


def config(preset: str = "tiny", task: str = "reacher_easy", **kw) -> c2rl.Config:
    """The one config builder of the tests: a preset's values, then the test's own."""
    return c2rl.Config(**{**c2rl.presets(preset, task), "preset": preset, "task": task, **kw})


def tiny_cfg(tmp_path, **kw) -> c2rl.Config:
    """A tiny run on two threads (train() writes it to tmp_path/run)."""
    return config("tiny", **{"threads": 2, **kw})


def train(cfg: c2rl.Config, logdir, resume: bool = False, **flags) -> dict:
    """c2rl.train, quietly, of cfg in the run directory logdir (resume: continue the run there)."""
    where = c2rl.RunDirFlags(**{"resume" if resume else "logdir": str(logdir), **flags})
    return c2rl.train(cfg, where, quiet=True)


def read_metrics(logdir) -> list[dict]:
    return [json.loads(line) for line in (Path(logdir) / "metrics.jsonl").read_text().splitlines()]


def small_agent(seed=0, method="c2rl", **kw):
    cfg = config("tiny", method=method, **{"precision": "fp32", **kw})
    torch.manual_seed(seed)
    return c2rl.Agent(cfg, action_dim=2), cfg


def small_batch(cfg, seed=0):
    torch.manual_seed(seed)
    return c2rl.synthetic_batch(cfg, 2, torch.device("cpu"))


def o_elu(x):
    return torch.where(x > 0, x, torch.exp(x) - 1)


def o_softplus(x):
    return torch.log(1 + torch.exp(x))


def o_linear(layer, x):
    y = x @ layer.weight.T
    return y + layer.bias if layer.bias is not None else y


def o_mlp(seq, x):
    for m in seq:
        x = o_linear(m, x) if isinstance(m, torch.nn.Linear) else o_elu(x)
    return x


def o_gru(cell, x, h):
    """PyTorch's (and Keras' reset_after) GRU: r, z gates; n = tanh(W_n x + r ⊙ (U_n h + b))."""
    wr, wz, wn = cell.weight_ih.chunk(3, 0)
    ur, uz, un = cell.weight_hh.chunk(3, 0)
    br, bz, bn = cell.bias_ih.chunk(3)
    cr, cz, cn = cell.bias_hh.chunk(3)
    r = torch.sigmoid(x @ wr.T + br + h @ ur.T + cr)
    z = torch.sigmoid(x @ wz.T + bz + h @ uz.T + cz)
    n = torch.tanh(x @ wn.T + bn + r * (h @ un.T + cn))
    return (1 - z) * n + z * h


def o_prior(rssm, h):
    stats = o_mlp(rssm.prior_net, h)
    return stats[:, :rssm.stoch], o_softplus(stats[:, rssm.stoch:]) + 0.1


def o_img_step(rssm, h, s, a, eps):
    """Eq. 1 imagined: h' = GRU(elu(W [s, a]), h), s' = μ(h') + σ(h') ε."""
    h = o_gru(rssm.gru, o_elu(o_linear(rssm.img_in, torch.cat([s, a], -1))), h)
    mean, std = o_prior(rssm, h)
    return h, mean + std * eps


def o_posterior(rssm, h, e):
    stats = o_linear(rssm.post_out, o_elu(o_linear(rssm.post_deter, h) + e @ rssm.post_embed.weight.T))
    return stats[:, :rssm.stoch], o_softplus(stats[:, rssm.stoch:]) + 0.1


def o_actor(actor, z):
    """Eq. 11 with Dreamer's scaling: μ = 5 tanh(μ'/5), σ = softplus(σ' + softplus⁻¹(5)) + 1e-4."""
    out = o_mlp(actor.net, z)
    A = out.shape[-1] // 2
    return 5 * torch.tanh(out[:, :A] / 5), o_softplus(out[:, A:] + math.log(math.exp(5) - 1)) + 1e-4


def o_lambda_returns(r, v, gamma, lam):
    """Eq. 12 literally, as the weighted sum of n-step returns: V_λ(s_τ) = (1-λ) Σ_{n=1}^{K-1}
    λ^{n-1} V^n + λ^{K-1} V^K, K = H - τ; r [H, ...] (r[τ] of τ -> τ+1), v [H+1, ...] (v[H] the
    bootstrap)."""
    H = r.shape[0]

    def G(t, n):
        return sum(gamma ** k * r[t + k] for k in range(n)) + gamma ** n * v[t + n]
    return torch.stack([(1 - lam) * sum(lam ** (n - 1) * G(t, n) for n in range(1, H - t))
                        + lam ** (H - t - 1) * G(t, H - t) for t in range(H)])


class RecordNoise:
    """Records every torch.randn_like draw in order, so that an oracle can replay them."""

    def __init__(self, monkeypatch):
        self.draws, real = [], torch.randn_like

        def randn_like(x, *a, **k):
            out = real(x, *a, **k)
            self.draws.append(out.clone())
            return out
        monkeypatch.setattr(torch, "randn_like", randn_like)


def o_behaviour(agent, h, s, draws, cfg, detach_actor_input=True):
    """Eq. 11-14 literally: H imagined steps from (h, s), one actor action and one prior sample
    per step (in the order they are drawn), rewards of τ -> τ+1, γ^τ weights, stop-gradient targets."""
    z, draws, actor = [torch.cat([s, h], -1)], list(draws), {"mean": [], "std": [], "noise": []}
    for t in range(cfg.horizon):
        eps_a, eps_s = draws[2 * t], draws[2 * t + 1]
        assert eps_a.shape == (h.shape[0], agent.action_dim) and eps_s.shape == s.shape
        mean, std = o_actor(agent.actor, z[-1].detach() if detach_actor_input else z[-1])
        h, s = o_img_step(agent.wm.rssm, h, s, torch.tanh(mean + std * eps_a), eps_s)
        z.append(torch.cat([s, h], -1))
        actor["mean"].append(mean.detach()); actor["std"].append(std.detach()); actor["noise"].append(eps_a)
    r = torch.stack([o_mlp(agent.wm.reward, z[t + 1])[:, 0] for t in range(cfg.horizon)])  # [H, N]
    v = torch.stack([o_mlp(agent.value, z[t])[:, 0] for t in range(cfg.horizon + 1)])  # [H+1, N]
    R = o_lambda_returns(r, v, cfg.discount, cfg.lam)
    w = torch.tensor([cfg.discount ** t for t in range(cfg.horizon)], dtype=R.dtype)[:, None]
    extras = {"R": R.detach(), "v": v.detach(), **{k: torch.stack(x) for k, x in actor.items()}}  # [H, N, ...]
    return -(w * R).mean(), (w * 0.5 * (v[:-1] - R.detach()) ** 2).mean(), torch.stack(z), extras


def double_agent(seed=0, **kw):
    agent, cfg = small_agent(seed, **kw)
    return agent.double(), cfg


def start_states(cfg, T=2, B=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"deter": torch.randn(T, B, cfg.deter_size, generator=g, dtype=torch.float64),
            "stoch": torch.randn(T, B, cfg.stoch_size, generator=g, dtype=torch.float64)}


# --- config ---------------------------------------------------------------------------------------

def test_presets_override_and_explicit_flags_win():
    cfg = c2rl.parse_config(["--preset", "tiny", "--batch-size", "5"])[0]
    assert cfg.batch_size == 5 and cfg.seq_len == c2rl.presets("tiny", "reacher_easy")["seq_len"]
    assert c2rl.parse_config(["--preset", "paper"])[0].batch_size == 50
    assert c2rl.parse_config(["--preset", "paper", "--task", "ball_in_cup_catch"])[0].return_window == 60  # Sec. 4.1
    assert c2rl.parse_config(["--preset", "paper", "--task", "walker_walk"])[0].return_window == 10
    assert c2rl.parse_config(["--preset", "cpu", "--task", "cartpole_swingup"])[0].action_repeat == 8


@pytest.mark.parametrize("cuda", [False, True])
def test_preset_auto_is_paper_on_a_cuda_device_and_cpu_elsewhere(cuda, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    cfg = c2rl.parse_config([])[0]
    assert cfg.preset == ("paper" if cuda else "cpu")
    assert cfg.batch_size == (50 if cuda else c2rl.presets("cpu", "reacher_easy")["batch_size"])
    assert c2rl.parse_config(["--device", "cpu"])[0].preset == "cpu"  # the device asked for decides


# --- Eq. 10: limited returns and their bins -------------------------------------------------------

@given(st.lists(floats, min_size=1, max_size=40), st.integers(1, 50))
def test_eq10_limited_returns_is_the_windowed_sum(rewards, M):
    out = c2rl.limited_returns(tensor(rewards), M)
    oracle = [sum(rewards[max(0, t - M + 1): t + 1]) for t in range(len(rewards))]
    np.testing.assert_allclose(out.numpy(), oracle, atol=1e-9)


@given(st.lists(floats, min_size=1, max_size=20))
def test_eq10_window_of_one_is_the_reward_itself(rewards):
    r = tensor(rewards)
    assert torch.equal(c2rl.limited_returns(r, 1), r)
    # so M = 1 bins the plain rewards
    assert torch.equal(c2rl.discretize_returns(c2rl.limited_returns(r, 1), -10, 10, 7),
                       c2rl.discretize_returns(r, -10, 10, 7))


@given(st.integers(1, 4), st.integers(1, 12), st.integers(1, 20), st.integers(0, 2**31 - 1))
def test_eq10_limited_returns_acts_on_the_last_axis_only(B, T, M, seed):
    r = torch.randn(B, 3, T, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    out = c2rl.limited_returns(r, M)
    for b in range(B):
        for k in range(3):
            torch.testing.assert_close(out[b, k], c2rl.limited_returns(r[b, k], M))


@given(st.lists(floats, min_size=2, max_size=30), floats, st.floats(0, 20), st.integers(1, 100))
def test_eq10_bins_are_monotone_in_the_limited_return(values, r_min, width, n_bins):
    limited = torch.sort(tensor(values)).values
    bins = c2rl.discretize_returns(limited, r_min, r_min + width, n_bins)
    assert bins.dtype == torch.int64
    assert (bins[1:] >= bins[:-1]).all()


@given(st.lists(floats, min_size=1, max_size=30), floats, st.integers(1, 100))
def test_eq10_bins_are_finite_when_r_max_equals_r_min(values, r, n_bins):
    bins = c2rl.discretize_returns(tensor(values), r, r, n_bins)
    expected = [round(v / 1e-6) for v in values]  # δ alone is the denominator
    assert bins.tolist() == expected


@given(st.lists(floats, min_size=1, max_size=30), floats, st.floats(0.01, 20), st.integers(1, 100))
def test_eq10_bins_follow_the_formula_as_written(values, r_min, width, n_bins):
    r_max = r_min + width
    bins = c2rl.discretize_returns(tensor(values), r_min, r_max, n_bins)
    expected = [round(v / (1e-6 + (r_max - r_min) / n_bins)) for v in values]  # no -R_min
    assert bins.tolist() == expected


def test_eq10_replay_sums_over_the_whole_episode_so_M_may_exceed_the_chunk():
    rng = np.random.default_rng(0)
    replay = c2rl.Replay(rng, return_window=60)
    reward = np.arange(200, dtype=np.float32)
    replay.add({"obs": np.zeros((200, 64, 64, 3), np.uint8), "action": np.zeros((200, 2), np.float32),
                "reward": reward})
    sample = replay.sample(8, 50)
    for seq_reward, seq_limited in zip(sample["reward"], sample["limited"]):
        t0 = int(seq_reward[0])  # the reward is the step index here
        expected = [reward[max(0, t - 59): t + 1].sum() for t in range(t0, t0 + 50)]
        np.testing.assert_allclose(seq_limited, expected)


def test_eq10_return_range_is_the_running_extreme_of_every_sample_seen():
    rr = c2rl.ReturnRange()
    rr.update(np.array([1.0, 3.0]))
    rr.update(np.array([2.0, -1.0]))
    rr.update(np.array([0.5]))
    assert (rr.low, rr.high) == (-1.0, 3.0)


# --- Eq. 12: TD(λ) returns ------------------------------------------------------------------------

@st.composite
def trajectories(draw):
    H = draw(st.integers(1, 12))
    reward = draw(st.lists(floats, min_size=H, max_size=H))
    value = draw(st.lists(floats, min_size=H, max_size=H))
    return reward, value, draw(floats)


@given(trajectories(), st.floats(0.5, 1.0), st.floats(0.0, 1.0))
def test_eq12_lambda_return_equals_the_weighted_sum_of_n_step_returns(traj, gamma, lam):
    reward, value, boot = traj
    out = c2rl.lambda_return(tensor(reward)[:, None], tensor(value)[:, None], tensor([boot]), gamma, lam)
    want = o_lambda_returns(tensor(reward), tensor(value + [boot]), gamma, lam)
    np.testing.assert_allclose(out[:, 0].numpy(), want.numpy(),
                               rtol=1e-9, atol=1e-7)


@given(trajectories(), st.floats(0.5, 1.0))
def test_eq12_lambda_one_is_the_discounted_monte_carlo_return_plus_bootstrap(traj, gamma):
    reward, value, boot = traj
    H = len(reward)
    out = c2rl.lambda_return(tensor(reward)[:, None], tensor(value)[:, None], tensor([boot]), gamma, 1.0)
    mc = [sum(gamma ** (k - t) * reward[k] for k in range(t, H)) + gamma ** (H - t) * boot for t in range(H)]
    np.testing.assert_allclose(out[:, 0].numpy(), mc, rtol=1e-9, atol=1e-7)


@given(trajectories(), st.floats(0.5, 1.0))
def test_eq12_lambda_zero_is_the_one_step_td_target(traj, gamma):
    reward, value, boot = traj
    out = c2rl.lambda_return(tensor(reward)[:, None], tensor(value)[:, None], tensor([boot]), gamma, 0.0)
    next_v = value[1:] + [boot]
    np.testing.assert_allclose(out[:, 0].numpy(), [r + gamma * v for r, v in zip(reward, next_v)],
                               rtol=1e-9, atol=1e-7)


@given(st.integers(1, 10), st.integers(1, 5), st.floats(0.5, 1.0), st.floats(0, 1), st.integers(0, 2**31 - 1))
def test_eq12_a_discount_tensor_matches_the_float_and_each_column_is_independent(H, B, gamma, lam, seed):
    g = torch.Generator().manual_seed(seed)
    reward, value = torch.randn(H, B, generator=g, dtype=torch.float64), torch.randn(H, B, generator=g, dtype=torch.float64)
    boot = torch.randn(B, generator=g, dtype=torch.float64)
    out = c2rl.lambda_return(reward, value, boot, gamma, lam)
    torch.testing.assert_close(out, c2rl.lambda_return(reward, value, boot, torch.full((H, B), gamma, dtype=torch.float64), lam))
    for b in range(B):
        torch.testing.assert_close(out[:, b], c2rl.lambda_return(reward[:, b:b + 1], value[:, b:b + 1], boot[b:b + 1], gamma, lam)[:, 0])


# --- Eq. 4 / 9: SSCL ------------------------------------------------------------------------------

@st.composite
def sequence_logits(draw):
    B, T = draw(st.integers(1, 4)), draw(st.integers(1, 8))
    seed = draw(st.integers(0, 2**31 - 1))
    scale = draw(st.floats(0.1, 20))
    return scale * torch.randn(B, T, T, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def sscl_oracle(logits):
    B, T, _ = logits.shape
    total = 0.0
    for b in range(B):
        for i in range(T):
            row = logits[b, i].tolist()
            total += -(row[i] - math.log(sum(math.exp(x) for x in row)))
    return total / (B * T)


@given(sequence_logits())
def test_eq9_sscl_is_the_mean_negative_log_softmax_of_the_own_observation(logits):
    assert c2rl.sscl_loss(logits).item() == pytest.approx(sscl_oracle(logits), rel=1e-9, abs=1e-9)
    assert c2rl.sscl_loss(logits).item() >= 0


@given(st.integers(1, 4), st.integers(1, 10), floats)
def test_eq9_sscl_of_equal_logits_is_log_T(B, T, c):
    assert c2rl.sscl_loss(torch.full((B, T, T), c, dtype=torch.float64)).item() == pytest.approx(math.log(T), abs=1e-9)


@given(sequence_logits(), st.integers(0, 2**31 - 1))
def test_eq9_sscl_ignores_a_constant_added_to_a_row(logits, seed):
    shift = 50 * torch.randn(*logits.shape[:2], 1, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    assert c2rl.sscl_loss(logits + shift).item() == pytest.approx(c2rl.sscl_loss(logits).item(), rel=1e-9, abs=1e-9)


@given(sequence_logits(), st.integers(0, 2**31 - 1))
def test_eq9_sscl_of_one_sequence_ignores_every_other_sequence(logits, seed):
    B = logits.shape[0]
    per_seq = [c2rl.sscl_loss(logits[b:b + 1]).item() for b in range(B)]
    assert c2rl.sscl_loss(logits).item() == pytest.approx(sum(per_seq) / B, rel=1e-9)
    other = logits.clone()
    other[1:] = torch.randn(*other[1:].shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    # the batch loss of the changed batch, less the other sequences' own losses, is sequence 0's loss
    rest = sum(c2rl.sscl_loss(other[b:b + 1]).item() for b in range(1, B))
    assert B * c2rl.sscl_loss(other).item() - rest == pytest.approx(per_seq[0], rel=1e-9, abs=1e-9)


def test_eq9_sscl_logits_pair_latents_and_embeddings_inside_each_sequence():
    torch.manual_seed(0)
    f = c2rl.Compatibility(5, 7, 3, 6).double()
    feat, embed = torch.randn(4, 2, 5, dtype=torch.float64), torch.randn(4, 2, 7, dtype=torch.float64)  # [T, B, .]
    logits = c2rl.sequence_logits(f, feat, embed)
    assert logits.shape == (2, 4, 4)
    for b in range(2):
        for i in range(4):
            for j in range(4):
                assert logits[b, i, j].item() == pytest.approx((f.g(feat[i, b]) @ f.k(embed[j, b])).item())
    flat = c2rl.batch_logits(f, feat, embed)  # [N, N] over N = T·B, time-major flattening
    assert flat.shape == (8, 8)
    assert flat[1 * 2 + 0, 3 * 2 + 1].item() == pytest.approx((f.g(feat[1, 0]) @ f.k(embed[3, 1])).item())


# --- Eq. 5 / 9: DSCL and CVRL's InfoNCE -----------------------------------------------------------

@st.composite
def batch_logits_and_bins(draw):
    N = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    scale = draw(st.floats(0.1, 20))
    bins = draw(st.lists(st.integers(-3, 3), min_size=N, max_size=N))
    logits = scale * torch.randn(N, N, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return logits, torch.tensor(bins)


def dscl_oracle(logits, bins):
    N = len(bins)
    total = 0.0
    for i in range(N):
        row = logits[i].tolist()
        every = math.log(sum(math.exp(x) for x in row))
        pos = math.log(sum(math.exp(row[j]) for j in range(N) if bins[j] == bins[i]))
        total += every - pos
    return total / N


@given(batch_logits_and_bins())
def test_eq9_dscl_matches_the_multi_positive_infonce_oracle_and_is_non_negative(lb):
    logits, bins = lb
    loss = c2rl.dscl_loss(logits, bins).item()
    assert loss == pytest.approx(dscl_oracle(logits, bins.tolist()), rel=1e-9, abs=1e-9)
    assert loss >= -1e-12


@given(batch_logits_and_bins(), st.integers(-5, 5))
def test_eq9_dscl_is_zero_with_one_bin(lb, b):
    logits, bins = lb
    assert c2rl.dscl_loss(logits, torch.full_like(bins, b)).item() == pytest.approx(0.0, abs=1e-12)


@given(batch_logits_and_bins())
def test_eq9_dscl_with_distinct_bins_is_plain_infonce(lb):
    logits, _ = lb
    N = logits.shape[0]
    infonce = torch.nn.functional.cross_entropy(logits, torch.arange(N))
    assert c2rl.dscl_loss(logits, torch.arange(N) * 7 - 3).item() == pytest.approx(infonce.item(), rel=1e-9, abs=1e-9)
    assert c2rl.cvrl_loss(logits).item() == pytest.approx(infonce.item(), rel=1e-9, abs=1e-9)


@given(batch_logits_and_bins(), st.permutations(list(range(-3, 4))))
def test_eq9_dscl_ignores_a_relabelling_of_bins(lb, perm):
    logits, bins = lb
    relabelled = torch.tensor([perm[b + 3] * 10 for b in bins.tolist()])
    assert c2rl.dscl_loss(logits, relabelled).item() == pytest.approx(c2rl.dscl_loss(logits, bins).item(), rel=1e-12, abs=1e-12)


@given(batch_logits_and_bins(), st.data())
def test_eq9_dscl_never_increases_when_a_negative_becomes_a_positive(lb, data):
    logits, bins = lb
    labels = sorted(set(bins.tolist()))
    a, b = data.draw(st.sampled_from(labels)), data.draw(st.sampled_from(labels))  # a = b with one label
    merged = torch.where(bins == b, torch.tensor(a), bins)  # every b-b negative pair now a positive
    assert c2rl.dscl_loss(logits, merged).item() <= c2rl.dscl_loss(logits, bins).item() + 1e-12


def test_eq9_dscl_stays_finite_for_extreme_logits_since_the_anchor_is_its_own_positive():
    logits = torch.tensor([[-1e4, 1e4], [1e4, -1e4]])
    loss = c2rl.dscl_loss(logits, torch.tensor([0, 1]))
    assert torch.isfinite(loss) and loss.item() == pytest.approx(2e4)


# --- Eq. 9: the KL term ---------------------------------------------------------------------------

@given(st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_eq9_kl_normal_is_kl_of_q_from_p_summed_over_dimensions(D, seed):
    g = torch.Generator().manual_seed(seed)
    mq, mp = torch.randn(3, D, generator=g, dtype=torch.float64), torch.randn(3, D, generator=g, dtype=torch.float64)
    sq, sp = torch.rand(3, D, generator=g, dtype=torch.float64) + 0.1, torch.rand(3, D, generator=g, dtype=torch.float64) + 0.1
    want = torch.distributions.kl_divergence(torch.distributions.Normal(mq, sq), torch.distributions.Normal(mp, sp)).sum(-1)
    torch.testing.assert_close(c2rl.kl_normal(mq, sq, mp, sp), want)
    # closed form, KL(q || p) = log σp/σq + (σq² + (μq - μp)²) / 2σp² - 1/2
    closed = (torch.log(sp / sq) + (sq ** 2 + (mq - mp) ** 2) / (2 * sp ** 2) - 0.5).sum(-1)
    torch.testing.assert_close(c2rl.kl_normal(mq, sq, mp, sp), closed)


def test_eq9_kl_normal_is_not_symmetric_so_the_order_is_pinned():
    mq, sq, mp, sp = tensor([[0.0]]), tensor([[0.2]]), tensor([[1.0]]), tensor([[2.0]])
    qp = c2rl.kl_normal(mq, sq, mp, sp).item()
    assert qp == pytest.approx(math.log(2.0 / 0.2) + (0.04 + 1) / 8 - 0.5)
    assert qp != pytest.approx(c2rl.kl_normal(mp, sp, mq, sq).item())


def test_eq9_kl_below_free_nats_gives_no_gradient():
    agent, cfg = small_agent(free_nats=1e6)
    batch = small_batch(cfg)
    _, m, _ = c2rl.world_model_loss(agent.wm, batch["obs"], batch["action"], batch["reward"], batch["bins"], cfg)
    prior_params = list(agent.wm.rssm.prior_net.parameters())
    grads = torch.autograd.grad(m["loss_kl"], prior_params, allow_unused=True)
    assert all(g is None or g.abs().max() == 0 for g in grads)


# --- networks -------------------------------------------------------------------------------------

def test_eq1_encoder_maps_64x64_frames_to_1024_at_paper_size():
    enc = c2rl.Encoder(32)
    assert enc(torch.zeros(2, 3, 64, 64, 3, dtype=torch.uint8)).shape == (2, 3, 1024)


def test_initialisation_is_keras_glorot_uniform_zero_biases_and_an_orthogonal_recurrent_kernel():
    cfg = config("paper")
    torch.manual_seed(0)
    agent = c2rl.Agent(cfg, 6)
    layers = [m for m in agent.modules() if isinstance(m, (torch.nn.Linear, torch.nn.Conv2d))]
    assert len(layers) > 20
    for m in layers:
        w = m.weight.detach()
        area = w[0, 0].numel() if w.dim() == 4 else 1
        limit = math.sqrt(6 / (w.shape[1] * area + w.shape[0] * area))  # Glorot: U(-limit, limit)
        assert w.abs().max() <= limit
        if w.numel() >= 20_000:  # enough draws for the statistics of U(-limit, limit)
            assert w.std().item() == pytest.approx(limit / math.sqrt(3), rel=0.03)
            assert abs(w.mean().item()) < 0.02 * limit
        assert m.bias is None or torch.all(m.bias == 0)
    gru = agent.wm.rssm.gru
    hh = gru.weight_hh.detach().double()  # [3·deter, deter]
    torch.testing.assert_close(hh.T @ hh, torch.eye(cfg.deter_size, dtype=torch.float64), atol=1e-5, rtol=0)
    limit = math.sqrt(6 / (gru.weight_ih.shape[0] + gru.weight_ih.shape[1]))
    assert gru.weight_ih.abs().max() <= limit and gru.weight_ih.std().item() == pytest.approx(limit / math.sqrt(3), rel=0.03)
    assert torch.all(gru.bias_ih == 0) and torch.all(gru.bias_hh == 0)


# --- Eq. 1: the RSSM ------------------------------------------------------------------------------

def test_eq1_posterior_at_t_depends_on_no_observation_after_t():
    agent, cfg = small_agent()
    T = 6
    embed = torch.randn(T, 3, agent.wm.encoder.out_size, requires_grad=True)
    action = torch.randn(T, 3, 2)
    post, _ = agent.wm.rssm.observe(embed, action)
    for t in range(T):
        (grad,) = torch.autograd.grad(post["mean"][t].sum() + post["stoch"][t].sum(), embed, retain_graph=True)
        assert grad[t + 1:].abs().max().item() == 0 if t + 1 < T else True
        assert grad[: t + 1].abs().sum(dim=(1, 2)).min().item() > 0  # and on every step up to t


def test_eq1_rssm_prior_posterior_and_img_step_match_the_hand_written_oracle(monkeypatch):
    agent, cfg = double_agent()
    rssm, N = agent.wm.rssm, 5
    g = torch.Generator().manual_seed(2)
    h, s = torch.randn(N, cfg.deter_size, generator=g, dtype=torch.float64), torch.randn(N, cfg.stoch_size, generator=g, dtype=torch.float64)
    a, e = torch.rand(N, 2, generator=g, dtype=torch.float64) * 2 - 1, torch.randn(N, agent.wm.encoder.out_size, generator=g, dtype=torch.float64)
    for got, want in zip(rssm.prior(h), o_prior(rssm, h)):
        torch.testing.assert_close(got, want)
    for got, want in zip(rssm.posterior(h, rssm.post_embed(e)), o_posterior(rssm, h, e)):
        torch.testing.assert_close(got, want)
    noise = RecordNoise(monkeypatch)
    h1, s1 = rssm.img_step(h, s, a)
    (eps,) = noise.draws
    oh, os_ = o_img_step(rssm, h, s, a, eps)
    torch.testing.assert_close(h1, oh)
    torch.testing.assert_close(s1, os_)
    assert not torch.allclose(h1, h)  # the deterministic state moves


def test_eq1_observe_chains_deter_step_and_the_posterior_from_a_zero_state(monkeypatch):
    agent, cfg = double_agent()
    rssm, T, B = agent.wm.rssm, 4, 2
    g = torch.Generator().manual_seed(3)
    embed = torch.randn(T, B, agent.wm.encoder.out_size, generator=g, dtype=torch.float64)
    action = torch.rand(T, B, 2, generator=g, dtype=torch.float64) * 2 - 1
    noise = RecordNoise(monkeypatch)
    post, prior = rssm.observe(embed, action)
    h, s = torch.zeros(B, cfg.deter_size, dtype=torch.float64), torch.zeros(B, cfg.stoch_size, dtype=torch.float64)
    for t in range(T):
        h = o_gru(rssm.gru, o_elu(o_linear(rssm.img_in, torch.cat([s, action[t]], -1))), h)
        mean, std = o_posterior(rssm, h, embed[t])
        s = mean + std * noise.draws[t]
        torch.testing.assert_close(post["deter"][t], h)
        torch.testing.assert_close(post["stoch"][t], s)
        for got, want in zip((prior["mean"][t], prior["std"][t]), o_prior(rssm, h)):
            torch.testing.assert_close(got, want)


# --- Eq. 9: the world-model loss and the compatibility networks -----------------------------------

def test_eq9_world_model_loss_is_sscl_plus_reward_nll_plus_clamped_kl_plus_beta_dscl():
    agent, cfg = small_agent(beta=0.7)
    batch = small_batch(cfg)
    agent.double()
    batch["action"], batch["reward"] = batch["action"].double(), batch["reward"].double()
    torch.manual_seed(1)
    loss, m, post = c2rl.world_model_loss(agent.wm, batch["obs"], batch["action"], batch["reward"], batch["bins"], cfg)
    # the oracle, from the posterior states and the embeddings alone
    T, B = batch["reward"].shape
    e = agent.wm.encoder(batch["obs"]).detach()  # [T, B, E]
    z = torch.cat([post["stoch"], post["deter"]], -1).detach()  # [T, B, F]
    g1, k1 = o_mlp(agent.wm.f1.g, z), o_mlp(agent.wm.f1.k, e)  # [T, B, D]
    seq = torch.stack([torch.stack([torch.stack([g1[i, b] @ k1[j, b] for j in range(T)]) for i in range(T)])
                       for b in range(B)])  # [B, T, T]
    g2, k2 = o_mlp(agent.wm.f2.g, z).reshape(T * B, -1), o_mlp(agent.wm.f2.k, e).reshape(T * B, -1)
    sscl, dscl = sscl_oracle(seq), dscl_oracle(g2 @ k2.T, batch["bins"].reshape(-1).tolist())
    nll = -torch.distributions.Normal(o_mlp(agent.wm.reward, z)[..., 0], 1.0).log_prob(batch["reward"]).mean().item()
    prior = o_prior(agent.wm.rssm, post["deter"].detach().reshape(T * B, -1))  # p(s_t | h_t) of the same h_t
    q = [post[k].detach().reshape(T * B, -1) for k in ("mean", "std")]
    kl = torch.distributions.kl_divergence(torch.distributions.Normal(*q),
                                           torch.distributions.Normal(*prior)).sum(-1).mean().item()
    for name, want in (("loss_sscl", sscl), ("loss_dscl", dscl), ("loss_reward", nll), ("kl", kl)):
        assert m[name].item() == pytest.approx(want, rel=1e-9), name
    assert loss.item() == pytest.approx(sscl + nll + max(kl, cfg.free_nats) + 0.7 * dscl, rel=1e-9)


def test_eq9_f_theta1_and_f_theta2_share_no_parameters():
    agent, _ = small_agent()
    p1 = {p.data_ptr() for p in agent.wm.f1.parameters()}
    p2 = {p.data_ptr() for p in agent.wm.f2.parameters()}
    assert p1 and p2 and not p1 & p2


def test_eq9_dscl_gradient_reaches_theta2_and_the_encoder_but_not_theta1():
    agent, cfg = small_agent()
    batch = small_batch(cfg)
    _, m, _ = c2rl.world_model_loss(agent.wm, batch["obs"], batch["action"], batch["reward"],
                                    torch.randint(0, 3, batch["bins"].shape), cfg)
    params = {"f2": list(agent.wm.f2.parameters()), "encoder": list(agent.wm.encoder.parameters()),
              "f1": list(agent.wm.f1.parameters())}
    grads = {k: torch.autograd.grad(m["loss_dscl"], v, retain_graph=True, allow_unused=True) for k, v in params.items()}
    assert all(g is not None and g.abs().sum() > 0 for g in grads["f2"])
    assert all(g is not None and g.abs().sum() > 0 for g in grads["encoder"])
    assert all(g is None for g in grads["f1"])


def test_eq9_cvrl_uses_one_infonce_over_the_whole_batch_with_theta1():
    agent, cfg = small_agent(method="cvrl")
    batch = small_batch(cfg)
    torch.manual_seed(3)
    loss, m, post = c2rl.world_model_loss(agent.wm, batch["obs"], batch["action"], batch["reward"], batch["bins"], cfg)
    assert "loss_dscl" not in m and "loss_sscl" not in m
    embed = agent.wm.encoder(batch["obs"])
    logits = c2rl.batch_logits(agent.wm.f1, c2rl.features(post["stoch"], post["deter"]), embed)
    N = logits.shape[0]
    torch.testing.assert_close(m["loss_cvrl"], c2rl.dscl_loss(logits, torch.arange(N)))
    torch.testing.assert_close(loss, m["loss_cvrl"] + m["loss_reward"] + m["loss_kl"])


def test_eq9_compatibility_networks_have_cvrls_layers_and_end_in_elu():
    cfg = config("paper")
    f = c2rl.WorldModel(cfg, 2).f2
    F_, E = cfg.stoch_size + cfg.deter_size, 1024
    widths = lambda seq: [(m.in_features, m.out_features) for m in seq if isinstance(m, torch.nn.Linear)]
    assert widths(f.g) == [(F_, 200), (200, 200)] and widths(f.k) == [(E, 400), (400, 200)]
    assert isinstance(f.g[-1], torch.nn.ELU) and isinstance(f.k[-1], torch.nn.ELU)
    g, k = f.branches(100 * torch.randn(7, F_), 100 * torch.randn(7, E))
    assert g.min() >= -1 and k.min() >= -1  # ELU outputs
    small = c2rl.WorldModel(config("paper", compat_size=30, compat_obs_size=50), 2).f1
    assert widths(small.g)[-1] == (30, 30) and widths(small.k) == [(1024, 50), (50, 30)]


# --- Eq. 11: the actor and its diagnostics --------------------------------------------------------

def test_eq11_actor_samples_lie_in_the_action_box_and_the_mode_is_tanh_of_the_mean():
    agent, cfg = small_agent()
    feat = 3 * torch.randn(100, cfg.stoch_size + cfg.deter_size)
    a = agent.actor.sample(feat)
    assert a.shape == (100, 2) and (a.abs() <= 1).all()
    torch.testing.assert_close(agent.actor.mode(feat),
                               torch.tanh(o_actor(agent.actor, feat)[0]))


def test_eq11_actor_matches_the_oracle_its_mean_is_bounded_and_its_initial_std_is_5():
    agent, cfg = double_agent()
    z = 30 * torch.randn(50, cfg.stoch_size + cfg.deter_size, dtype=torch.float64)
    mean, std = agent.actor(z)
    for got, want in zip((mean, std), o_actor(agent.actor, z)):
        torch.testing.assert_close(got, want)
    assert mean.abs().max() <= 5 and mean.abs().max() > 1  # 5·tanh(μ/5): bounded, not squashed to 1
    last = agent.actor.net[-1]
    torch.nn.init.zeros_(last.weight), torch.nn.init.zeros_(last.bias)
    mean, std = agent.actor(z)
    assert torch.all(mean == 0)
    torch.testing.assert_close(std, torch.full_like(std, 5 + 1e-4))


def test_eq11_evaluation_acts_with_tanh_of_the_mean_and_collection_samples(monkeypatch):
    agent, cfg = double_agent(plan_lr=0.0)
    obs = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    state = tuple(x.double() for x in agent.initial_state("cpu"))
    noise = RecordNoise(monkeypatch)
    action, _ = agent.policy(obs, state, explore=False, noise=0.0)
    h = o_gru(agent.wm.rssm.gru, o_elu(o_linear(agent.wm.rssm.img_in, torch.cat([state[1], state[2]], -1))), state[0])
    mean, std = o_posterior(agent.wm.rssm, h, agent.wm.encoder(obs[None]))
    s = mean + std * noise.draws[0]
    torch.testing.assert_close(action, torch.tanh(o_actor(agent.actor, torch.cat([s, h], -1))[0])[0])
    assert len(noise.draws) == 1  # the posterior sample only: the evaluation action draws nothing
    sampled, _ = agent.policy(obs, state, explore=True, noise=0.0)
    assert not torch.allclose(sampled, action)


def test_eq1_acting_feeds_each_step_the_action_taken_before_it():
    agent, cfg = double_agent()  # the plan step on: the refined action, noise added, is the one taken
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8, generator=g)
    state = tuple(x.double() for x in agent.initial_state("cpu"))
    action, state = agent.policy(obs[0], state, explore=True, noise=0.3)
    assert torch.equal(state[2], action[None]) and action.abs().sum() > 0
    _, after = agent.policy(obs[1], state, explore=False, noise=0.0)
    torch.testing.assert_close(after[0], agent.wm.rssm.deter_step(state[0], state[1], action[None]))


def test_an_evaluation_step_takes_the_noise_drawn_for_its_episode_and_step():
    cfg = config("tiny")
    noise = c2rl.evaluation_noise(cfg, 2, episodes=3, steps=4)
    rows = torch.tensor([2, 0])
    for t in range(4):
        draws = c2rl.step_draws(noise, rows, t)
        assert torch.equal(draws["post"], noise["post"][rows, t])
        for k in ("stoch", "action"):  # imagine's layout: [H, N, ...]
            for i, row in enumerate(rows):
                assert torch.equal(draws["plan"][k][:, i], noise[k][row, t])


def tanh_gaussian_entropy(mu, sigma):
    """Differential entropy of a = tanh(u), u ~ N(μ, σ²), by quadrature over u in float64:
    H(a) = H(u) + E[log(1 - tanh²u)] = ½ log(2πeσ²) - 2 E[log cosh u]."""
    u = np.linspace(mu - 12 * sigma, mu + 12 * sigma, 400_001)
    density = np.exp(-0.5 * ((u - mu) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi))
    log_cosh = np.logaddexp(u, -u) - np.log(2)
    return 0.5 * np.log(2 * np.pi * np.e * sigma ** 2) - 2 * np.trapezoid(density * log_cosh, u)


@pytest.mark.parametrize("mu,sigma", [(0.0, 0.5), (1.5, 1.0), (0.0, 5.0), (-3.0, 0.2)])
def test_actor_entropy_is_a_monte_carlo_estimate_of_the_tanh_gaussians_entropy(mu, sigma):
    g = torch.Generator().manual_seed(0)
    n, A = 200_000, 2
    mean, std = torch.full((n, A), mu, dtype=torch.float64), torch.full((n, A), sigma, dtype=torch.float64)
    noise = torch.randn(n, A, generator=g, dtype=torch.float64)
    draws = {"mean": mean, "std": std, "noise": noise, "action": torch.tanh(mean + std * noise)}
    d = c2rl.actor_diagnostics(draws)
    assert d["actor_entropy"].item() == pytest.approx(A * tanh_gaussian_entropy(mu, sigma), abs=0.03)
    assert d["actor_std"].item() == pytest.approx(sigma)
    assert d["actor_abs_mode"].item() == pytest.approx(abs(math.tanh(mu)))
    want = 1 - torch.distributions.Normal(mu, sigma).cdf(torch.tensor(math.atanh(0.99))) \
        + torch.distributions.Normal(mu, sigma).cdf(torch.tensor(-math.atanh(0.99)))
    assert d["actor_saturated"].item() == pytest.approx(want.item(), abs=0.005)


def test_diagnostics_against_hand_computed_values_on_inputs_that_tell_them_apart():
    mean = torch.tensor([[0.5, -2.0], [3.0, 0.0]], dtype=torch.float64)
    std = torch.tensor([[1.0, 2.0], [0.5, 1.0]], dtype=torch.float64)
    noise = torch.tensor([[0.3, -1.0], [2.0, 0.1]], dtype=torch.float64)
    # the actions as given: 0.95 and exactly 0.99 are not saturated (|a| > 0.99 is), -0.995 and 1 are
    action = torch.tensor([[0.95, -0.995], [0.99, 1.0]], dtype=torch.float64)
    d = c2rl.actor_diagnostics({"mean": mean, "std": std, "noise": noise, "action": action})
    assert d["actor_saturated"].item() == 0.5
    assert d["actor_std"].item() == pytest.approx(1.125)
    # mean |tanh μ| = (0.4621 + 0.9640 + 0.9951 + 0) / 4: not mean |μ| (1.375), not |mean tanh μ| (0.1233)
    assert d["actor_abs_mode"].item() == pytest.approx((math.tanh(0.5) + math.tanh(2.0) + math.tanh(3.0)) / 4)
    u = (mean + std * noise).numpy()
    log_pi = (-0.5 * noise.numpy() ** 2 - np.log(std.numpy()) - 0.5 * np.log(2 * np.pi)
              - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    assert d["actor_entropy"].item() == pytest.approx(-log_pi.mean(), rel=1e-9)
    stats = rundir.action_stats(action.numpy().astype(np.float32))
    assert stats["action_saturated"] == 0.5
    assert stats["action_mean"] == pytest.approx((0.95 - 0.995 + 0.99 + 1.0) / 4, abs=1e-7)


def test_provenance_says_whether_a_tracked_file_has_local_changes(tmp_path, monkeypatch):
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), "-c", "user.email=t@t", "-c", "user.name=t", *a],
                                    check=True, capture_output=True)
    shutil.copy(HERE / "c2rl.py", tmp_path / "c2rl.py")
    git("init", "-q")
    git("add", "c2rl.py")
    git("commit", "-qm", "c2rl")
    monkeypatch.setattr(rundir, "__file__", str(tmp_path / "rundir.py"))
    clean = rundir.provenance(torch.device("cpu"), "fp32")
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert clean["commit"] == head and clean["local_changes"] is False
    (tmp_path / "notes.txt").write_text("untracked")  # an untracked file is not a change to the code
    assert rundir.provenance(torch.device("cpu"), "fp32")["local_changes"] is False
    with open(tmp_path / "c2rl.py", "a") as f:
        f.write("# edited\n")
    assert rundir.provenance(torch.device("cpu"), "fp32")["local_changes"] is True
    for name, dist in (("mujoco", "mujoco"), ("dm_control", "dm-control"), ("numpy", "numpy")):
        assert clean[name] == importlib.metadata.version(dist)


def test_cpu_identity_names_family_and_model_which_a_model_name_alone_does_not():
    # two VMs both read "AMD EPYC" (Zen 1: family 23, Zen 3: family 25) at a 2.5x different update speed
    text = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
            "model name\t: AMD EPYC\nflags\t\t: fpu avx2 fma\n\nprocessor\t: 1\ncpu family\t: 25\n")
    cpu = rundir.cpu_identity(text)
    assert cpu["cpu"] == "AMD EPYC (family 25, model 1)"
    assert cpu["cpu_flags"] == {"amx_bf16": False, "avx512_bf16": False, "avx512f": False, "avx2": True}
    arm = rundir.cpu_identity("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd\n")
    assert arm["cpu"] == (platform.processor() or platform.machine())  # no x86 fields: what platform says
    assert not any(arm["cpu_flags"].values())


def test_actor_diagnostics_are_finite_where_the_actions_round_to_the_box_edge():
    mean = torch.tensor([[5.0, -5.0]])  # float32: tanh(u) rounds to ±1 for |u| > 9
    draws = {"mean": mean, "std": torch.full((1, 2), 4.0), "noise": torch.tensor([[3.0, -4.0]])}
    draws["action"] = torch.tanh(draws["mean"] + draws["std"] * draws["noise"])
    assert draws["action"].abs().min() == 1
    d = c2rl.actor_diagnostics(draws)
    assert all(torch.isfinite(v) for v in d.values()) and d["actor_saturated"] == 1
    u = (draws["mean"] + draws["std"] * draws["noise"]).double()
    log_gauss = (-0.5 * draws["noise"].double() ** 2 - torch.log(4.0 * torch.tensor(2 * math.pi).sqrt())).sum()
    assert d["actor_entropy"].item() == pytest.approx(-(log_gauss + 2 * torch.log(torch.cosh(u)).sum()).item(), rel=1e-5)


# --- Eq. 13-14: imagination and the behaviour losses ----------------------------------------------

def test_eq13_actor_loss_leaves_world_model_gradients_and_weights_untouched():
    agent, cfg = small_agent()
    opts = c2rl.make_optimizers(agent, cfg)
    _, post, _ = c2rl.world_model_gradients(agent, small_batch(cfg), cfg)
    before = {k: v.clone() for k, v in agent.wm.state_dict().items()}
    actor_before = [p.clone() for p in agent.actor.parameters()]
    _, grads = c2rl.behaviour_gradients(agent, post, cfg)
    assert set(grads) == {"actor", "value"}
    assert [g.shape for g in grads["actor"]] == [p.shape for p in agent.actor.parameters()]
    c2rl.apply_gradients(agent, opts, grads, cfg)
    assert all(p.grad is None for p in agent.wm.parameters())
    assert all(torch.equal(v, agent.wm.state_dict()[k]) for k, v in before.items())
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, agent.actor.parameters()))


def test_eq13_actor_gradient_flows_through_the_learned_dynamics():
    agent, cfg = small_agent()
    batch = small_batch(cfg)
    _, _, post = c2rl.world_model_loss(agent.wm, batch["obs"], batch["action"], batch["reward"], batch["bins"], cfg)
    actor_loss, value_loss, _ = c2rl.behaviour_loss(agent.wm, agent.actor, agent.value, post, cfg)
    grads = torch.autograd.grad(actor_loss, list(agent.actor.parameters()), retain_graph=True)
    assert sum(g.abs().sum() for g in grads) > 0
    # Eq. 14 regresses stop-gradient targets: nothing of the value loss reaches the reward head
    grads = torch.autograd.grad(value_loss, list(agent.wm.reward.parameters()), allow_unused=True)
    assert all(g is None for g in grads)


def test_eq13_behaviour_loss_matches_the_float64_oracle_with_stop_gradient_actor_inputs(monkeypatch):
    agent, cfg = double_agent()
    post = start_states(cfg)
    noise = RecordNoise(monkeypatch)
    actor_loss, value_loss, diagnostics = c2rl.behaviour_loss(agent.wm, agent.actor, agent.value, post, cfg)
    h, s = post["deter"].reshape(-1, cfg.deter_size), post["stoch"].reshape(-1, cfg.stoch_size)
    assert len(noise.draws) == 2 * cfg.horizon  # one actor action and one prior sample per step
    o_actor_loss, o_value_loss, _, o = o_behaviour(agent, h, s, noise.draws, cfg)
    torch.testing.assert_close(actor_loss, o_actor_loss)
    torch.testing.assert_close(value_loss, o_value_loss)
    # the diagnostics are the means of the imagined λ-returns, of v(s_τ) for τ < H, and of the actor's draws
    torch.testing.assert_close(diagnostics["imagined_return"], o["R"].mean())
    torch.testing.assert_close(diagnostics["imagined_value"], o["v"][:-1].mean())
    torch.testing.assert_close(diagnostics["actor_std"], o["std"].mean())
    u = o["mean"] + o["std"] * o["noise"]  # [H, N, A], the pre-tanh sample
    torch.testing.assert_close(diagnostics["actor_abs_mode"], torch.tanh(o["mean"]).abs().mean())
    torch.testing.assert_close(diagnostics["actor_saturated"], (torch.tanh(u).abs() > 0.99).double().mean())
    log_gauss = (-0.5 * ((u - o["mean"]) / o["std"]) ** 2 - torch.log(o["std"] * math.sqrt(2 * math.pi))).sum(-1)
    log_pi = log_gauss + 2 * torch.log(torch.cosh(u)).sum(-1)  # density of tanh(u): / (1 - tanh²u) = · cosh²u
    torch.testing.assert_close(diagnostics["actor_entropy"], -log_pi.mean())
    params = list(agent.actor.parameters())
    got = torch.autograd.grad(actor_loss, params)
    want = torch.autograd.grad(o_actor_loss, params)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)
    # the case discriminates: with the actor's inputs left differentiable the gradient differs
    through_inputs = torch.autograd.grad(o_behaviour(agent, h, s, noise.draws, cfg, detach_actor_input=False)[0], params)
    assert any(not torch.allclose(a, b) for a, b in zip(got, through_inputs))


def test_eq13_imagine_advances_h_by_deter_step_with_one_actor_action_per_step(monkeypatch):
    agent, cfg = double_agent()
    post = start_states(cfg)
    h, s = post["deter"].reshape(-1, cfg.deter_size), post["stoch"].reshape(-1, cfg.stoch_size)
    noise = RecordNoise(monkeypatch)
    feat, draws = c2rl.imagine(agent.wm, agent.actor, h, s, cfg.horizon)
    assert feat.shape == (cfg.horizon + 1, 6, cfg.stoch_size + cfg.deter_size)
    _, _, z, o = o_behaviour(agent, h, s, noise.draws, cfg)
    torch.testing.assert_close(feat, z)
    assert set(draws) == {"action", "mean", "std", "noise"} and draws["action"].shape == (cfg.horizon, 6, 2)
    torch.testing.assert_close(draws["action"], torch.tanh(o["mean"] + o["std"] * o["noise"]))
    assert all(not torch.allclose(feat[t, :, cfg.stoch_size:], feat[t + 1, :, cfg.stoch_size:]) for t in range(cfg.horizon))


@pytest.mark.parametrize("model,loss", [("actor", 0), ("value", 1)])
def test_eq13_14_each_step_is_one_clipped_adam_step_on_its_own_oracle_loss(model, loss, monkeypatch):
    """The actor's step on Eq. 13 alone, the value's on Eq. 14 alone (the actor loss depends on the
    value's weights through the bootstrap, so a value step on both would differ)."""
    agent, cfg = double_agent()
    post = start_states(cfg)
    twin = c2rl.copy.deepcopy(agent)
    noise = RecordNoise(monkeypatch)
    c2rl.apply_gradients(agent, c2rl.make_optimizers(agent, cfg), c2rl.behaviour_gradients(agent, post, cfg)[1], cfg)
    h, s = post["deter"].reshape(-1, cfg.deter_size), post["stoch"].reshape(-1, cfg.stoch_size)
    o_loss = o_behaviour(twin, h, s, noise.draws, cfg)[loss]
    params = list(getattr(twin, model).parameters())
    grads = torch.autograd.grad(o_loss, params)
    norm = torch.sqrt(sum((g ** 2).sum() for g in grads))
    scale = min(1.0, cfg.grad_clip / (norm.item() + 1e-6))
    lr, eps = getattr(cfg, f"{model}_lr"), 1e-7  # TF's Adam ε, as Dreamer v1 and CVRL run it
    for p, g, new in zip(params, grads, getattr(agent, model).parameters()):
        g = g * scale
        m, v = 0.1 * g, 0.001 * g ** 2  # Adam's first step, bias-corrected: m̂ = g, v̂ = g²
        step = (m / 0.1) / (torch.sqrt(v / 0.001) + eps)
        torch.testing.assert_close(new, p - lr * step)


@pytest.mark.parametrize("method", ["c2rl", "cvrl"])
def test_an_update_takes_all_three_gradients_from_the_same_weights_then_steps(method):
    """Dreamer v1's order (dreamer.py, _train): Eq. 9, 13 and 14 and their gradients all from the
    weights before the update, then one clipped step each. With SGD at lr 1 each model moves by
    its clipped gradient, so a behaviour gradient taken after the model's (or the value's) step
    would show. The clip, 0.3, cuts the model's and the value's gradients and not the actor's."""
    agent, cfg = small_agent(method=method, grad_clip=0.3)
    twin = c2rl.copy.deepcopy(agent)
    batch = small_batch(cfg)
    modules = {"model": "wm", "actor": "actor", "value": "value"}
    opts = {k: torch.optim.SGD(getattr(agent, m).parameters(), lr=1.0) for k, m in modules.items()}
    torch.manual_seed(2)
    metrics = c2rl.update(agent, opts, batch, cfg)
    torch.manual_seed(2)
    loss, _, post = c2rl.world_model_loss(twin.wm, batch["obs"], batch["action"], batch["reward"], batch["bins"], cfg)
    actor_loss, value_loss, _ = c2rl.behaviour_loss(twin.wm, twin.actor, twin.value, post, cfg)
    scales = {}
    for name, o_loss in (("model", loss), ("actor", actor_loss), ("value", value_loss)):
        params = list(getattr(twin, modules[name]).parameters())
        grads = torch.autograd.grad(o_loss, params, retain_graph=True)
        norm = torch.sqrt(sum((g ** 2).sum() for g in grads))
        scales[name] = min(1.0, cfg.grad_clip / (norm.item() + 1e-6))
        for p, g, new in zip(params, grads, getattr(agent, modules[name]).parameters()):
            torch.testing.assert_close(new, p - scales[name] * g)
        torch.testing.assert_close(metrics[f"grad_norm_{name}"], norm)  # logged before clipping
    assert scales["model"] < 1 and scales["value"] < 1 and scales["actor"] == 1  # each clipped by its own norm


def test_timing_an_update_leaves_the_agent_and_the_random_stream_as_they_were():
    """The run times one update on a synthetic batch before it trains (the ETA): training must
    start from the same weights and the same random stream as an untimed run."""
    agent, cfg = small_agent()
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    torch.manual_seed(3)
    rng = torch.get_rng_state()
    wm_s, beh_s = c2rl.time_update(agent, cfg, torch.device("cpu"), repeats=2, warmup=1)
    assert wm_s > 0 and beh_s > 0
    assert all(torch.equal(v, agent.state_dict()[k]) for k, v in before.items())
    assert torch.equal(torch.get_rng_state(), rng)


# --- Sec. 3: the plan step ------------------------------------------------------------------------

def imagined_first_return(agent, h, s, a0, cfg, seed, later=None):
    """Each row's λ-return of taking a0 first; `later`: the actor's later actions to replay (the
    same noise is still drawn), else they are recorded into a new list."""
    torch.manual_seed(seed)
    real, record = agent.actor.draw, later is None
    later = [] if record else list(later)
    agent.actor.draw = lambda z: (later.append(real(z)) or later[-1]) if record else (real(z), later.pop(0))[1]
    try:
        feat, _ = c2rl.imagine(agent.wm, agent.actor, h, s, cfg.horizon, first_action=a0)
        return c2rl.imagined_returns(agent.wm, agent.value, feat, cfg)[0][0], later  # [N]
    finally:
        del agent.actor.draw


def test_plan_lr_zero_acts_with_the_actor_alone():
    agent, cfg = small_agent(plan_lr=0.0)
    obs = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    state = agent.initial_state("cpu")
    torch.manual_seed(4)
    action, (h, s, _) = agent.policy(obs, state, explore=False, noise=0.0)
    torch.testing.assert_close(action, agent.actor.mode(torch.cat([s, h], -1))[0])


def test_sec3_plan_step_moves_the_action_along_the_gradient_of_the_imagined_return():
    agent, cfg = double_agent(plan_lr=1e-3)
    g = torch.Generator().manual_seed(0)
    h, s = torch.randn(3, cfg.deter_size, generator=g, dtype=torch.float64), torch.randn(3, cfg.stoch_size, generator=g, dtype=torch.float64)
    a0 = torch.rand(3, 2, generator=g, dtype=torch.float64) - 0.5
    torch.manual_seed(7)
    refined = c2rl.plan_action(agent, h, s, a0, cfg)
    # central differences of each row's return with the same imagined noise and, as the actor's
    # inputs are stop-gradient (CVRL), the actor's later actions held fixed
    _, later = imagined_first_return(agent, h, s, a0, cfg, 7)
    eps, fd = 1e-6, torch.zeros_like(a0)
    for i in range(2):
        d = torch.zeros_like(a0)
        d[:, i] = eps
        fd[:, i] = (imagined_first_return(agent, h, s, a0 + d, cfg, 7, later)[0]
                    - imagined_first_return(agent, h, s, a0 - d, cfg, 7, later)[0]) / (2 * eps)
    assert fd.abs().min() > 1e-4  # a case where the step is visible
    torch.testing.assert_close((refined - a0) / cfg.plan_lr, fd, rtol=1e-5, atol=1e-6)
    big = c2rl.plan_action(agent, h, s, a0, dataclasses.replace(cfg, plan_lr=1e6))
    assert big.abs().max() == 1  # clamped to the action box


def test_sec3_acting_refines_the_actor_action_and_then_adds_the_exploration_noise(monkeypatch):
    agent, cfg = small_agent(plan_lr=0.01)
    obs = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    seen = []
    real = c2rl.plan_action
    monkeypatch.setattr(c2rl, "plan_action", lambda *a: seen.append(a[3]) or real(*a))
    torch.manual_seed(1)
    evaluation, (h, s, _) = agent.policy(obs, agent.initial_state("cpu"), explore=False, noise=0.0)
    torch.testing.assert_close(seen[0], agent.actor.mode(torch.cat([s, h], -1)))  # the plan starts at the mode
    assert not torch.allclose(evaluation, seen[0][0])
    planned = []
    monkeypatch.setattr(c2rl, "plan_action", lambda *a: seen.append(a[3]) or planned.append(real(*a)) or planned[-1])
    noise = RecordNoise(monkeypatch)  # draws: the posterior, the actor, the plan's imagination, the exploration
    torch.manual_seed(2)
    explored, (h, s, _) = agent.policy(obs, agent.initial_state("cpu"), explore=True, noise=0.5)
    mean, std = agent.actor(torch.cat([s, h], -1))
    torch.testing.assert_close(seen[-1], torch.tanh(mean + std * noise.draws[1]))  # the plan refines the sample
    torch.testing.assert_close(explored, (planned[-1] + 0.5 * noise.draws[-1]).clamp(-1, 1)[0])  # then the noise


# --- optimisation: mixed precision, no host reads -------------------------------------------------

def bf16_pair():
    """One cpu-preset-width agent (small batch) and its fixed batch, for fp32 vs bf16."""
    cfg = config("cpu", batch_size=4, seq_len=16, precision="fp32")
    torch.manual_seed(0)
    agent = c2rl.Agent(cfg, 2)
    torch.manual_seed(1)
    return agent, cfg, c2rl.synthetic_batch(cfg, 2, torch.device("cpu"))


def wm_losses_and_grad(agent, cfg, batch):
    torch.manual_seed(2)
    with c2rl.autocast(cfg.precision, "cpu"):
        loss, metrics, post = c2rl.world_model_loss(agent.wm, batch["obs"], batch["action"], batch["reward"], batch["bins"], cfg)
    grads = torch.autograd.grad(loss, list(agent.wm.parameters()))
    torch.manual_seed(3)
    with c2rl.autocast(cfg.precision, "cpu"):
        actor_loss, value_loss, _ = c2rl.behaviour_loss(agent.wm, agent.actor, agent.value, post, cfg)
    metrics.update(loss_actor=actor_loss, loss_value=value_loss)
    torch.manual_seed(3)
    h, s = post["deter"].detach().flatten(0, 1), post["stoch"].detach().flatten(0, 1)
    returns, _ = c2rl.imagined_returns(agent.wm, agent.value, c2rl.imagine(agent.wm, agent.actor, h, s, cfg.horizon)[0], cfg)
    metrics["mean_abs_return"] = returns.abs().mean()
    return {k: v.item() for k, v in metrics.items()}, torch.cat([g.flatten() for g in grads])


def test_bf16_losses_are_within_one_percent_of_fp32_and_the_world_model_gradient_agrees():
    agent, cfg, batch = bf16_pair()
    full, g32 = wm_losses_and_grad(agent, cfg, batch)
    half, g16 = wm_losses_and_grad(agent, dataclasses.replace(cfg, precision="bf16"), batch)
    for k in full:
        if k != "loss_actor":
            assert half[k] == pytest.approx(full[k], rel=0.01), k
    # the actor's loss is a mean of returns of both signs, near 0 at initialisation: within 1% of their scale
    assert abs(half["loss_actor"] - full["loss_actor"]) < 0.01 * full["mean_abs_return"]
    assert torch.nn.functional.cosine_similarity(g32, g16, dim=0).item() > 0.99
    assert not torch.equal(g32, g16)  # bf16 really ran


def test_bf16_runs_the_layers_in_bf16_and_the_scores_and_heads_in_float32():
    agent, cfg, batch = bf16_pair()
    cfg = dataclasses.replace(cfg, precision="bf16")
    with c2rl.autocast(cfg.precision, "cpu"):
        embed = agent.wm.encoder(batch["obs"])
        post, _ = agent.wm.rssm.observe(embed, batch["action"])
        feat = c2rl.features(post["stoch"], post["deter"])
        logits = c2rl.batch_logits(agent.wm.f2, feat, embed)
        mean, std = agent.actor(feat)
    assert embed.dtype == torch.bfloat16  # convolutions in bf16
    assert logits.dtype == post["mean"].dtype == post["deter"].dtype == mean.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in agent.parameters())  # fp32 master weights


def test_bf16_dscl_and_sscl_stay_finite_for_extreme_logits():
    agent, cfg, batch = bf16_pair()
    cfg = dataclasses.replace(cfg, precision="bf16")
    with torch.no_grad():
        for f in (agent.wm.f1, agent.wm.f2):
            f.g[-2].weight.mul_(1e3), f.k[-2].weight.mul_(1e3)  # scores of order 1e6 and more
    metrics, grad = wm_losses_and_grad(agent, cfg, batch)
    assert max(abs(metrics["loss_dscl"]), abs(metrics["loss_sscl"])) > 100
    assert all(math.isfinite(v) for v in metrics.values()) and torch.isfinite(grad).all()


@pytest.mark.parametrize("units", [False, True])
def test_precision_auto_picks_bf16_only_where_the_cpu_has_bf16_units(units, monkeypatch):
    monkeypatch.setattr(c2rl, "cpu_has_bf16_units", lambda: units)
    assert c2rl.resolve_precision("auto", torch.device("cpu"))[0] == ("bf16" if units else "fp32")
    assert c2rl.resolve_precision("fp32", torch.device("cpu"))[0] == "fp32"
    assert c2rl.resolve_precision("bf16", torch.device("cpu"))[0] == "bf16"
    with c2rl.autocast(c2rl.resolve_precision("auto", torch.device("cpu"))[0], "cpu"):
        assert torch.is_autocast_enabled("cpu") == units
    with pytest.raises(ValueError, match="resolved precision"):  # make_run resolves it, once
        c2rl.autocast("auto", "cpu")


@pytest.mark.parametrize("supported", [False, True])
def test_precision_auto_on_cuda_asks_the_gpu(supported, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: supported)
    assert c2rl.resolve_precision("auto", torch.device("cuda"))[0] == ("bf16" if supported else "fp32")


def test_precision_fp32_runs_nothing_in_bf16():
    agent, cfg, batch = bf16_pair()
    with c2rl.autocast(cfg.precision, "cpu"):
        assert not torch.is_autocast_enabled("cpu")
        assert agent.wm.encoder(batch["obs"]).dtype == torch.float32


HOST_READS = ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__")


@pytest.mark.parametrize("method", ["c2rl", "cvrl"])
def test_the_update_never_reads_a_tensor_back_to_the_host(method, monkeypatch):
    """On CUDA each of these waits for the device; the update leaves its metrics as tensors."""
    agent, cfg = small_agent(method=method)
    opts = c2rl.make_optimizers(agent, cfg)
    batch = small_batch(cfg)
    for name in HOST_READS:
        def guarded(self, *args, _orig=getattr(torch.Tensor, name), _name=name, **kwargs):
            if sys._getframe(1).f_code.co_filename == c2rl.__file__:
                raise AssertionError(f"c2rl.py reads a tensor back with {_name} inside the update")
            return _orig(self, *args, **kwargs)
        monkeypatch.setattr(torch.Tensor, name, guarded)
    metrics = c2rl.update(agent, opts, batch, cfg)
    monkeypatch.undo()
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and torch.isfinite(v) for v in metrics.values())


# --- replay ---------------------------------------------------------------------------------------

def test_replay_sequences_come_from_one_episode_and_frames_stay_uint8():
    replay = c2rl.Replay(np.random.default_rng(0), 3)
    for e in range(3):
        L = 30 + e
        replay.add({"obs": np.full((L, 64, 64, 3), e, np.uint8), "action": np.zeros((L, 1), np.float32),
                    "reward": (np.arange(L) + 1000 * e).astype(np.float32)})
    s = replay.sample(16, 10)
    assert s["obs"].dtype == np.uint8 and s["obs"].shape == (16, 10, 64, 64, 3)
    for obs, reward in zip(s["obs"], s["reward"]):
        episode = obs[0, 0, 0, 0]
        assert (obs == episode).all() and (np.diff(reward) == 1).all() and reward[0] // 1000 == episode
    raw = sum(e["obs"].nbytes for e in replay.episodes)
    assert replay.nbytes() <= 1.05 * raw
    short = c2rl.Replay(np.random.default_rng(0), 3)
    short.add({"obs": np.zeros((12, 64, 64, 3), np.uint8), "action": np.zeros((12, 1), np.float32),
               "reward": np.arange(12, dtype=np.float32)})
    assert set(short.sample(200, 10)["reward"][:, 0]) == {0, 1, 2}  # every start, the last one too
    assert (short.sample(4, 12)["reward"] == np.arange(12)).all()  # one exactly a sequence long: usable


def test_replay_draws_are_reproducible_from_its_generator():
    def draw(seed):
        replay = c2rl.Replay(np.random.default_rng(seed), 3)
        replay.add({"obs": np.zeros((40, 64, 64, 3), np.uint8), "action": np.zeros((40, 1), np.float32),
                    "reward": np.arange(40, dtype=np.float32)})
        return replay.sample(5, 8)["reward"]
    assert np.array_equal(draw(1), draw(1)) and not np.array_equal(draw(1), draw(2))


def test_to_device_makes_numpy_batches_time_major():
    rng = np.random.default_rng(0)
    sample = {"obs": rng.integers(0, 256, (3, 5, 64, 64, 3), dtype=np.uint8), "reward": rng.random((3, 5)).astype(np.float32)}
    out = c2rl.to_device(sample, torch.device("cpu"))
    assert out["obs"].shape == (5, 3, 64, 64, 3) and out["obs"].dtype == torch.uint8
    for b in range(3):
        for t in range(5):
            assert np.array_equal(out["obs"][t, b].numpy(), sample["obs"][b, t])
            assert out["reward"][t, b].item() == sample["reward"][b, t]


# --- environment ----------------------------------------------------------------------------------

class FakeSuite:
    """A dm_control environment stand-in that records the actions it is stepped with."""

    def __init__(self, rewards, last_at=None):
        self.rewards, self.last_at, self.actions = rewards, last_at, []

    def reset(self):
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action))
        n = len(self.actions)
        last = self.last_at is not None and n >= self.last_at
        return type("TimeStep", (), {"reward": self.rewards[n - 1], "last": lambda self: last})()


def fake_env(rewards, repeat, time_limit, last_at=None):
    env = c2rl.DMCEnv("reacher_easy", seed=0, action_repeat=repeat, time_limit=time_limit, fast_render=True)
    env.env, env.low, env.high = FakeSuite(rewards, last_at), np.array([-2.0, 0.0]), np.array([2.0, 4.0])
    env.render = lambda: np.zeros((64, 64, 3), np.uint8)
    return env


def test_env_rescales_actions_to_the_spec_sums_rewards_over_the_repeat_and_keeps_the_time_limit():
    env = fake_env([1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0], repeat=3, time_limit=9)
    _, reward, done = env.step(np.array([0.5, -1.0]))
    assert reward == 7.0 and not done  # 1 + 2 + 4: the rewards of the three repeated steps
    assert all(np.array_equal(a, [1.0, 0.0]) for a in env.env.actions) and len(env.env.actions) == 3  # low + (a+1)/2 (high-low)
    env.step(np.array([1.0, 1.0]))
    assert np.array_equal(env.env.actions[-1], [2.0, 4.0])
    _, reward, done = env.step(np.array([-1.0, 0.0]))
    assert reward == 64.0 + 128.0 + 256.0 and done  # 9 env steps = 3 agent steps: the time limit
    early = fake_env([1.0] * 9, repeat=3, time_limit=9, last_at=2)
    _, reward, done = early.step(np.zeros(2))
    assert reward == 2.0 and done and len(early.env.actions) == 2  # the episode ended inside the repeat
    ep = c2rl.run_episode(fake_env([0.5] * 30, repeat=2, time_limit=20), c2rl.RandomPolicy(np.random.default_rng(0), 2))
    assert len(ep["reward"]) == 11 and ep["reward"][0] == 0 and np.all(ep["reward"][1:] == 1.0)  # o_0, then 10 steps


def natural_run(tmp_path, **kw):
    cfg = tiny_cfg(tmp_path, background="natural", eval_train_videos=True, eval_episodes=3, **kw)
    backgrounds = {split: natural_bg.load_source(None, 64, split, quiet=True) for split in ("train", "test")}
    torch.manual_seed(0)
    return c2rl.Run(cfg, torch.device("cpu"), backgrounds), cfg


def test_an_evaluation_plays_the_episodes_one_environment_would_play_one_after_another(tmp_path):
    run, cfg = natural_run(tmp_path)
    for name, env in run.eval_envs.items():  # a twin of the evaluation environment, reset in turn
        twin = c2rl.DMCEnv.from_config(cfg, env.background.fork(), c2rl.EVAL_SEED_OFFSETS[name])
        for _ in range(2):  # two evaluations
            c2rl.start_episodes(env, run.eval_players[name])
            for player in run.eval_players[name]:
                assert np.array_equal(player.reset(), twin.reset())  # the same initial state and video frame
                for _ in range(3):
                    action = np.full(env.action_dim, 0.3)
                    assert np.array_equal(player.step(action)[0], twin.step(action)[0])
        assert env.env.task.random.get_state()[2] == twin.env.task.random.get_state()[2]  # left where the twin is
        assert env.bg_rng.bit_generator.state == twin.bg_rng.bit_generator.state


def test_evaluation_environments_never_start_where_training_or_each_other_does(tmp_path):
    run, _ = natural_run(tmp_path)
    starts = {}  # each environment's first initial physics states, from its own task generator
    for name, env in {"train": run.env, **run.eval_envs}.items():
        starts[name] = []
        for _ in range(3):
            env.reset(render=False)
            starts[name].append(env.env.physics.get_state().copy())
    names = list(starts)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not any(np.allclose(x, y) for x in starts[a] for y in starts[b]), (a, b)


def test_lockstep_evaluation_returns_each_episodes_one_at_a_time_return(tmp_path):
    side_by_side, cfg = natural_run(tmp_path / "a", time_limit=48)
    alone, _ = natural_run(tmp_path / "b", time_limit=48)
    alone.agent.load_state_dict(side_by_side.agent.state_dict())
    generator = torch.get_rng_state()
    a = c2rl.evaluate(side_by_side, cfg)
    assert torch.equal(torch.get_rng_state(), generator)  # drawn from a fork: training draws as if it had not run
    b = c2rl.evaluate(alone, cfg, lockstep=False)
    for name in ("eval_return", "eval_return_train"):
        assert len(a["episodes"][name]) == 3
        for x, y in zip(a["episodes"][name], b["episodes"][name]):
            assert np.array_equal(x["obs"][0], y["obs"][0])
            np.testing.assert_allclose(x["action"], y["action"], atol=1e-4)
            assert x["reward"].sum() == pytest.approx(y["reward"].sum(), rel=1e-4, abs=1e-4)
        assert a["mean_returns"][name] == pytest.approx(b["mean_returns"][name], rel=1e-4, abs=1e-4)
    firsts = [ep["action"][1] for ep in a["episodes"]["eval_return"]]
    assert not np.allclose(firsts[0], firsts[1])  # the episodes differ: not one episode played three times


def test_lockstep_episodes_that_end_early_leave_the_batch_and_the_rest_go_on():
    agent, cfg = small_agent(plan_lr=0.01)
    envs = [fake_env([1.0] * 40, repeat=2, time_limit=20, last_at=last) for last in (None, 7, None)]
    noise = c2rl.evaluation_noise(cfg, 2, 3, 10)
    together = c2rl.evaluation_episodes(agent, envs, noise, "cpu")
    assert [len(ep["reward"]) for ep in together] == [11, 5, 11]  # 7 env steps: the 4th agent step ends it
    for i, env in enumerate(envs):
        alone = c2rl.evaluation_episodes(agent, [env], {k: v[i:i + 1] for k, v in noise.items()}, "cpu")[0]
        np.testing.assert_allclose(together[i]["action"], alone["action"], atol=1e-5)


def test_training_rows_are_the_same_with_lockstep_or_one_at_a_time_evaluation(tmp_path, monkeypatch):
    """And so two --deterministic runs of one seed on two threads write the same rows (on one
    thread, in two processes: the SIGKILL resume test)."""
    kw = dict(steps=300, eval_every=200, eval_episodes=2, deterministic=True, threads=2)  # reproducible on 2 too
    train(tiny_cfg(tmp_path / "a", **kw), tmp_path / "a" / "run")
    real = c2rl.evaluate
    monkeypatch.setattr(c2rl, "evaluate", lambda run, cfg: real(run, cfg, lockstep=False))
    train(tiny_cfg(tmp_path / "b", **kw), tmp_path / "b" / "run")
    rows_a, rows_b = rows_without_wall(tmp_path / "a" / "run"), rows_without_wall(tmp_path / "b" / "run")
    assert [r for r in rows_a if "eval_return" not in r] == [r for r in rows_b if "eval_return" not in r]
    assert any("loss_dscl" in r for r in rows_a)  # rows of training, not of prefill alone
    evals = [(r["eval_return"], q["eval_return"]) for r, q in zip(rows_a, rows_b) if "eval_return" in r]
    assert len(evals) == 3 and all(x == pytest.approx(y, rel=1e-4, abs=1e-4) for x, y in evals)


def test_busy_cores_sees_another_process_and_the_run_warns_when_its_threads_exceed_the_idle_cores(monkeypatch):
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        assert rundir.busy_cores() >= 0.7  # one core spinning in another process
    finally:
        spinner.kill()
        spinner.wait()
    monkeypatch.setattr(rundir, "cpu_cores", lambda: 2)
    monkeypatch.setattr(rundir, "busy_cores", lambda: 1.2)
    assert rundir.threads_warning(1) == ""  # one thread on the one idle core
    assert rundir.threads_warning(2).startswith("warning: 2 torch threads but only 1 of 2 cores idle (1.2 busy")
    monkeypatch.setattr(rundir, "busy_cores", lambda: 0.2)
    assert rundir.threads_warning(2) == ""


def test_the_first_line_carries_the_threads_warning(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rundir, "cpu_cores", lambda: 2)
    monkeypatch.setattr(rundir, "busy_cores", lambda: 1.6)
    assert c2rl.main(["--preset", "tiny", "--steps", "100", "--threads", "2", "--logdir", str(tmp_path / "run")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("c2rl: task reacher_easy") and first.endswith(
        "| warning: 2 torch threads but only 0 of 2 cores idle (1.6 busy with other processes): timings will read slow")


def test_action_stats_of_an_episode_name_a_constant_edge_action():
    stuck = rundir.action_stats(np.ones((50, 1), np.float32))
    assert stuck == {"action_mean": 1.0, "action_std": 0.0, "action_saturated": 1.0}
    mixed = rundir.action_stats(np.array([[-1.0, 0.5], [0.995, -0.25]], np.float32))
    assert mixed["action_mean"] == pytest.approx(0.06125)
    assert mixed["action_std"] == pytest.approx(np.std([-1.0, 0.5, 0.995, -0.25]))
    assert mixed["action_saturated"] == 0.5


# --- the training loop: small real runs -----------------------------------------------------------

def test_intervals_count_the_due_ones():
    intervals = c2rl.Intervals(500)
    assert [intervals.due(s) for s in (0, 400, 1000, 1200, 2600)] == [1, 0, 2, 0, 3]


def test_tiny_training_run_on_dm_control_logs_finite_losses_and_an_evaluation(tmp_path):
    cfg = tiny_cfg(tmp_path)
    logdir = str(tmp_path / "run")
    summary = train(cfg, logdir)
    rows = read_metrics(logdir)
    assert all("env_steps" in r for r in rows)
    losses = [r for r in rows if "loss_sscl" in r]
    assert losses, "no training row"
    for r in losses:
        for k in ("loss_sscl", "loss_dscl", "loss_kl", "loss_reward", "loss_actor", "loss_value", "actor_std",
                  "actor_entropy", "actor_abs_mode", "actor_saturated", "imagined_return", "imagined_value"):
            assert math.isfinite(r[k]), k
        assert r["actor_std"] > 0 and 0 <= r["actor_abs_mode"] <= 1 and 0 <= r["actor_saturated"] <= 1
    episodes = [r for r in rows if "train_return" in r]
    assert episodes and all(-1 <= r["action_mean"] <= 1 and r["action_std"] > 0 and 0 <= r["action_saturated"] <= 1
                            for r in episodes)
    evals = [r for r in rows if "eval_return" in r]
    assert evals and math.isfinite(evals[-1]["eval_return"])
    assert summary["env_steps"] >= cfg.steps
    assert (Path(logdir) / "checkpoints" / "latest.pt").exists()


def test_tiny_run_trains_every_loss_row_names_its_losses_cvrl(tmp_path):
    cfg = tiny_cfg(tmp_path, method="cvrl", task="cartpole_swingup", steps=200)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    rows = [r for r in read_metrics(logdir) if "loss_cvrl" in r]
    assert rows and all(math.isfinite(r["loss_cvrl"]) and "loss_dscl" not in r for r in rows)


def test_evaluation_episodes_use_the_evaluation_action(tmp_path, monkeypatch):
    real_run, real_episode, runs, episodes = c2rl.Run, c2rl.run_episode, [], []
    real_act, acts = c2rl.Agent.act, []
    monkeypatch.setattr(c2rl, "Run", lambda *a, **k: runs.append(real_run(*a, **k)) or runs[-1])
    monkeypatch.setattr(c2rl, "run_episode", lambda env, policy: episodes.append((env, policy)) or real_episode(env, policy))
    monkeypatch.setattr(c2rl.Agent, "act", lambda self, obs, state, explore, noise, draws=None: acts.append(
        (len(obs), explore, noise, draws is not None)) or real_act(self, obs, state, explore, noise, draws))
    train(tiny_cfg(tmp_path, steps=300, eval_every=200, eval_episodes=2), tmp_path / "run")
    evals = [a for a in acts if a[3]]  # the acting steps with an evaluation's pre-drawn noise
    assert len(evals) == 3 * 50 and all(a == (2, False, 0.0, True) for a in evals)  # 3 evaluations (0, 200, the end), 2 episodes side by side
    assert not any(env is runs[0].eval_envs["eval_return"] for env, _ in episodes)
    assert all(a[:3] == (1, True, runs[0].cfg.expl_noise) for a in acts if not a[3])  # collection: one env, sampled
    trains = [p for env, p in episodes if env is runs[0].env]
    assert trains and all(isinstance(p, c2rl.RandomPolicy) or p.explore is True for p in trains)
    assert any(isinstance(p, c2rl.RandomPolicy) for p in trains) and any(isinstance(p, c2rl.AgentPolicy) for p in trains)


def test_a_non_finite_loss_stops_the_run_naming_the_loss(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(c2rl, "dscl_loss", lambda logits, bins: logits.sum() * float("nan"))
    argv = ["--preset", "tiny", "--logdir", str(tmp_path / "nan"), "--threads", "2"]
    assert c2rl.main(argv) == 3  # the documented exit status of a non-finite loss
    err = capsys.readouterr().err
    assert "error: loss_dscl" in err and "nan at update 1 " in err  # named first: the cause


# --- CLI ------------------------------------------------------------------------------------------

def test_every_field_is_documented_in_help(capsys):
    with pytest.raises(SystemExit):
        c2rl.parse_config(["--help"])[0]
    out = capsys.readouterr().out
    for f in [*c2rl.dataclasses.fields(c2rl.Config), *c2rl.dataclasses.fields(c2rl.RunDirFlags)]:
        assert "--" + f.name.replace("_", "-") in out
    assert "run directory:" in out  # bookkeeping flags apart from the hyperparameters


def test_every_test_the_readme_names_is_in_the_suite():
    names = set(re.findall(r"`(test_\w+?)(\*?)`", (Path(__file__).parent / "README.md").read_text()))
    tests = [n for n in globals() if n.startswith("test_")]
    assert names, "the README names no tests"
    missing = [n + star for n, star in names if not any(t == n or (star and t.startswith(n)) for t in tests)]
    assert not missing, missing


@pytest.mark.parametrize("argv", [["--task", "nonexistent"], ["--beta", "-1"], ["--return-window", "0"],
                                  ["--return-bins", "0"], ["--batch-size", "0"], ["--preset", "huge"],
                                  ["--deter-size", "-3"], ["--device", "tpu"], ["--action-repeat", "0"],
                                  ["--seed", "-1"], ["--resume", ""]])
def test_bad_input_exits_2_with_one_line(argv, capsys):
    with pytest.raises(SystemExit) as e:
        c2rl.parse_config(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err
    assert argv[0] in err  # the message names the flag


def test_config_of_the_wrong_type_is_one_line_naming_the_flag():
    with pytest.raises(ValueError, match="--batch-size must be int, got '3'"):
        c2rl.validate(config("tiny", batch_size="3"))
    with pytest.raises(ValueError, match="--beta must be float, got True"):
        c2rl.validate(config("tiny", beta=True))
    c2rl.validate(config("tiny", beta=2))  # an int where a float is asked for is a float


def test_ctrl_c_while_starting_is_one_line_and_exit_130(tmp_path):
    proc = subprocess.Popen([sys.executable, str(HERE / "c2rl.py"), "--preset", "tiny", "--logdir", str(tmp_path / "r")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60  # until torch's libraries are mapped: c2rl.py imports torch after its handler
    while time.time() < deadline and "libtorch" not in Path(f"/proc/{proc.pid}/maps").read_text():
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)  # torch and dm_control are still loading
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err and "interrupted" in err


def test_a_second_ctrl_c_while_the_run_stops_lets_the_stop_finish(tmp_path, monkeypatch, capsys):
    cfg = tiny_cfg(tmp_path, **INTERRUPT_RUN)
    logdir = str(tmp_path / "run")
    sigint_on_call(monkeypatch, "train_batch", 2 * INTERRUPT_RUN["train_steps"] + 7)
    real_close = rundir.Logger.close

    def close_after_a_second_ctrl_c(self):  # the second Ctrl-C lands while the logs close
        os.kill(os.getpid(), signal.SIGINT)
        real_close(self)
    monkeypatch.setattr(rundir.Logger, "close", close_after_a_second_ctrl_c)
    main_fails(["--preset", "tiny", "--logdir", logdir, *INTERRUPT_FLAGS], capsys, f"--resume {logdir}", code=130)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # pytest's handler is back
    assert 0 < c2rl.load_checkpoint(Path(logdir))["counters"]["env_steps"] < 600  # resumable


def test_a_signal_while_mujoco_builds_its_render_context_waits_until_it_is_built(tmp_path, monkeypatch, capsys):
    from dm_control.mujoco.wrapper import core
    real, half_built = core.MjrContext.__init__, []

    def sigterm_then_build(self, *a, **k):  # the signal lands as the native context is made
        os.kill(os.getpid(), signal.SIGTERM)
        real(self, *a, **k)
        half_built.append(not hasattr(self, "_ptr"))
    monkeypatch.setattr(core.MjrContext, "__init__", sigterm_then_build)
    monkeypatch.setattr(sys, "unraisablehook", lambda u: half_built.append(u))  # a failed __del__
    assert c2rl.main(["--preset", "tiny", "--threads", "1", "--logdir", str(tmp_path / "run")]) == 130
    gc.collect()
    assert half_built == [False] * len(half_built) and half_built  # each context whole, no __del__ failed
    assert "SIGTERM" in capsys.readouterr().err


def test_cli_unknown_task_names_valid_tasks_without_traceback():
    r = subprocess.run([sys.executable, str(HERE / "c2rl.py"), "--task", "nonexistent"], capture_output=True, text=True)
    assert r.returncode == 2
    assert "reacher_easy" in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_the_first_line_names_the_auto_preset_the_precision_and_why(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(c2rl, "cpu_has_bf16_units", lambda: False)
    argv = ["--task", "cartpole_swingup", "--steps", "80", "--prefill", "80", "--time-limit", "80",
            "--eval-episodes", "1", "--batch-size", "2", "--seq-len", "8", "--train-steps", "1",
            "--threads", "2", "--logdir", str(tmp_path / "run")]  # the cpu preset's model, briefly
    assert c2rl.main(argv) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "preset cpu (auto: no CUDA device; --preset paper for the paper's sizes)" in first
    assert "precision fp32 (the CPU has no bf16 units)" in first and "ETA" in first
    assert json.loads((tmp_path / "run" / "config.json").read_text())["precision"] == "fp32"  # what ran


# --- runs that survive: run directory, checkpoints, resume, determinism ---------------------------

WALL = experiments.CLOCK  # timings: never the same twice


def rows_without_wall(logdir):
    return [{k: v for k, v in r.items() if k not in WALL} for r in read_metrics(logdir)]


def dir_snapshot(d: Path) -> dict:
    """Every file's bytes but the lock's, which names the last process that opened the run."""
    return {p: p.read_bytes() for p in sorted(Path(d).rglob("*")) if p.is_file() and p.name != rundir.LOCK}


def test_run_directory_holds_config_metrics_episodes_checkpoint_and_videos(tmp_path):
    cfg = tiny_cfg(tmp_path, video_every=1)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    d = Path(logdir)
    assert json.loads((d / "config.json").read_text())["beta"] == cfg.beta
    episodes = rundir.episode_files(d / "episodes")
    assert [i for i, _ in episodes] == list(range(len(episodes))) and episodes
    with np.load(episodes[0][1]) as ep:
        assert ep["obs"].dtype == np.uint8 and ep["obs"].shape[1:] == (64, 64, 3)
        assert len(ep["obs"]) == len(ep["reward"]) == len(ep["action"])
    ckpt = c2rl.load_checkpoint(d)
    assert ckpt["counters"]["env_steps"] == cfg.steps and ckpt["counters"]["finished"]
    videos = sorted((d / "videos").glob("*.mp4"))
    assert videos and natural_bg.decode_video(videos[0], 64, 5).shape[0] > 0
    assert list(d.glob("events.out.tfevents.*")), "TensorBoard events"


def test_run_json_records_the_code_the_machine_and_every_start_of_the_run(tmp_path):
    cfg = tiny_cfg(tmp_path, steps=200, eval_every=1000)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    train(dataclasses.replace(cfg, steps=300, threads=1), logdir, resume=True)
    runs = json.loads((Path(logdir) / "run.json").read_text())["runs"]
    assert [r["env_steps"] for r in runs] == [0, 200] and [r["threads"] for r in runs] == [2, 1]
    git = subprocess.run(["git", "-C", str(HERE), "rev-parse", "HEAD"], capture_output=True, text=True)
    for r in runs:
        assert r["commit"] == (git.stdout.strip() if git.returncode == 0 else None)
        assert isinstance(r["local_changes"], bool) or r["commit"] is None
        assert r["torch"] == torch.__version__ and r["device"] == "cpu" and r["cpu"]
        assert [r[name] for name in ("mujoco", "dm_control", "numpy")] == [
            importlib.metadata.version(name) for name in ("mujoco", "dm-control", "numpy")]
        assert r["precision"] == json.loads((Path(logdir) / "config.json").read_text())["precision"]
        assert (r["cpu_flags"]["amx_bf16"] or r["cpu_flags"]["avx512_bf16"]) == c2rl.cpu_has_bf16_units()
    train(dataclasses.replace(cfg, steps=300), logdir, resume=True)  # finished: nothing changes
    assert len(json.loads((Path(logdir) / "run.json").read_text())["runs"]) == 2


def test_provenance_outside_a_git_checkout_says_so(monkeypatch):
    real = subprocess.run
    monkeypatch.setattr(rundir.subprocess, "run", lambda cmd, **kw: real(["false"], **kw))
    info = rundir.provenance(torch.device("cpu"), "fp32")
    assert info["commit"] is None and info["local_changes"] is None and info["precision"] == "fp32"


def test_run_killed_with_sigkill_resumes_to_the_same_metrics_as_an_uninterrupted_run(tmp_path, uninterrupted):
    run = tmp_path / "run"
    argv = ["--preset", "tiny", "--logdir", run, *INTERRUPT_FLAGS]  # in a process of its own
    proc = subprocess.Popen([sys.executable, str(HERE / "c2rl.py"), *map(str, argv)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:  # kill once it is past its fourth checkpoint, mid-run
        rows = read_metrics(run) if (run / "metrics.jsonl").exists() else []
        if any(r.get("env_steps", 0) >= 500 for r in rows):
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL  # killed, not finished
    assert c2rl.load_checkpoint(run)["counters"]["env_steps"] < 600
    assert c2rl.main(["--resume", str(run)]) == 0
    rows = rows_without_wall(run)
    assert rows == uninterrupted  # nothing duplicated, nothing missing, the same numbers as in this process
    assert max(r["env_steps"] for r in rows) == 600
    for _, path in rundir.episode_files(run / "episodes"):
        with np.load(path) as ep:
            assert ep["obs"].shape[0] == ep["reward"].shape[0]


def test_a_console_closed_by_its_reader_stops_the_run_at_its_checkpoint_naming_the_console(tmp_path):
    run = tmp_path / "run"  # `python c2rl.py ... | head -1`: the reader leaves after the first line
    proc = subprocess.Popen([sys.executable, str(HERE / "c2rl.py"), "--preset", "tiny", "--threads", "1",
                             "--logdir", str(run)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("c2rl: task reacher_easy")
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 130 and "Traceback" not in err and "Exception ignored" not in err, err
    message = [line for line in err.splitlines() if line.startswith("c2rl:")]
    assert message == [f"c2rl: interrupted by a closed stdout (Broken pipe) at env step 0; continue with "
                       f"--resume {run} (from its last checkpoint)"]
    assert c2rl.load_checkpoint(run)["counters"]["env_steps"] == 0  # its checkpoint: --resume goes on from it


def test_run_sigterm_writes_a_checkpoint_and_the_run_resumes(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(HERE / "c2rl.py"), "--preset", "tiny", "--steps", "3000",
                             "--threads", "1", "--logdir", str(run)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    def checkpointed_steps():  # the checkpoint is replaced atomically, so it can be read meanwhile
        try:
            return c2rl.load_checkpoint(run)["counters"]["env_steps"]
        except ValueError:
            return 0
    deadline = time.time() + 120
    while time.time() < deadline and not ((run / "metrics.jsonl").exists() and checkpointed_steps() > 0 and
                                          any("loss_sscl" in r for r in read_metrics(run))):
        time.sleep(0.05)
    sent = checkpointed_steps()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "SIGTERM" in err and "Traceback" not in err, (
        f"exit {proc.returncode}, SIGTERM sent at checkpoint {sent}; stderr ends: {err[-1500:]}")
    steps = c2rl.load_checkpoint(run)["counters"]["env_steps"]
    assert steps > 0
    assert c2rl.main(["--resume", str(run), "--threads", "1", "--steps", str(steps + 200)]) == 0
    assert c2rl.load_checkpoint(run)["counters"]["env_steps"] == steps + 200


def test_run_finished_run_resumed_again_changes_nothing(tmp_path):
    cfg = tiny_cfg(tmp_path, steps=200)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    before = dir_snapshot(logdir)
    assert c2rl.main(["--resume", logdir]) == 0
    assert dir_snapshot(logdir) == before


def test_run_non_finite_loss_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(c2rl, "dscl_loss", lambda logits, bins: logits.sum() * float("nan"))
    cfg = tiny_cfg(tmp_path)
    logdir = str(tmp_path / "run")
    with pytest.raises(c2rl.NonFiniteLoss):
        train(cfg, logdir)
    ckpt = c2rl.load_checkpoint(logdir)
    assert all(torch.isfinite(v).all() for v in ckpt["agent"].values() if v.is_floating_point())


def test_run_bad_resume_inputs_exit_2_and_overwrite_nothing(tmp_path, capsys):
    main_fails(["--resume", tmp_path / "nothing"], capsys, "nothing")
    cfg = tiny_cfg(tmp_path, steps=200)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    d = Path(logdir)
    before = dir_snapshot(d)
    main_fails(["--resume", d, "--beta", 0.5], capsys, "beta")  # disagrees with the checkpoint
    main_fails(["--preset", "tiny", "--logdir", d], capsys, "already holds a run")  # would overwrite
    assert dir_snapshot(d) == before
    (d / "checkpoints" / "latest.pt").write_bytes(b"corrupt")
    main_fails(["--resume", d], capsys, "unreadable")
    assert (d / "checkpoints" / "latest.pt").read_bytes() == b"corrupt"


def test_run_unwritable_logdir_exits_2(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    main_fails(["--preset", "tiny", "--logdir", tmp_path / "file" / "run"], capsys, "not writable")


def sigint_on_call(monkeypatch, name, when, only=lambda *a, **k: True):
    """c2rl.<name> sends this process SIGINT at its `when`-th call that `only` accepts (1-based)."""
    real, count = getattr(c2rl, name), [0]

    def wrapper(*a, **k):
        if only(*a, **k):
            count[0] += 1
            if count[0] == when:
                os.kill(os.getpid(), signal.SIGINT)  # the handler raises at the next bytecode
        return real(*a, **k)
    monkeypatch.setattr(c2rl, name, wrapper)


def tb_steps(logdir) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(logdir))
    acc.Reload()
    return {tag: [e.step for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


INTERRUPT_RUN = dict(steps=600, train_steps=10, eval_every=200, deterministic=True, threads=1)
INTERRUPT_FLAGS = [a for k, v in INTERRUPT_RUN.items()  # the same run from the command line
                   for a in ([c2rl.flag(k)] if v is True else [c2rl.flag(k), str(v)])]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("ref") / "run"
    train(tiny_cfg(logdir.parent, **INTERRUPT_RUN), logdir)
    return rows_without_wall(logdir)


@pytest.mark.parametrize("where", ["training phase", "evaluation"])
def test_run_sigint_resumes_to_the_same_metrics_as_an_uninterrupted_run(where, tmp_path, monkeypatch, uninterrupted,
                                                                        request):
    cfg = tiny_cfg(tmp_path, **INTERRUPT_RUN)
    logdir = str(tmp_path / "run")
    if where == "training phase":  # in the middle of the last phase
        request.getfixturevalue("interrupted_run")
    else:  # during the final evaluation, after the last checkpoint (at 600; 50 acting steps an evaluation)
        sigint_on_call(monkeypatch, "step_draws", 3 * 50 + 7)
        with pytest.raises(rundir.Interrupted):
            train(cfg, logdir)
        monkeypatch.undo()
    wall_before = max(r.get("wall_s", 0) for r in read_metrics(logdir))
    train(cfg, logdir, resume=True)
    assert rows_without_wall(logdir) == uninterrupted  # nothing lost, nothing twice, same numbers
    walls = [r["wall_s"] for r in read_metrics(logdir) if "wall_s" in r]
    assert walls == sorted(walls) and walls[-1] > wall_before  # wall time carries on over the resume
    steps = tb_steps(logdir)
    assert steps["charts/eval_return"] == [r["env_steps"] for r in uninterrupted if "eval_return" in r]
    assert steps["losses/sscl"] == [r["env_steps"] for r in uninterrupted if "loss_sscl" in r]  # each step once


def test_run_a_signal_whose_interrupt_a_finalizer_swallowed_stops_the_run_at_its_next_checkpoint(
        tmp_path, monkeypatch):
    """A handler that runs inside a __del__ (numpy's zip writers and subprocess.Popen have one)
    raises where CPython can only drop it: the run must still stop, before it checkpoints again,
    and print no traceback for the dropped exception."""
    class SignalWhenCollected:
        def __del__(self):
            signal.raise_signal(signal.SIGTERM)
    real, calls = rundir.save_episode, []

    def save_episode(*a, **k):
        real(*a, **k)
        calls.append(a[1])
        if len(calls) == 3:  # the third episode (env steps 200-300) is saved, then the signal
            SignalWhenCollected()
    monkeypatch.setattr(rundir, "save_episode", save_episode)
    dropped = []  # what CPython would print as "Exception ignored in ... Traceback"
    monkeypatch.setattr(sys, "unraisablehook", dropped.append)
    cfg, logdir = tiny_cfg(tmp_path, **INTERRUPT_RUN), tmp_path / "run"
    with rundir.interruptible(), pytest.raises(rundir.Interrupted, match="SIGTERM at env step 300"):
        train(cfg, logdir)
    assert dropped == [] and sys.unraisablehook == dropped.append
    assert c2rl.load_checkpoint(logdir)["counters"]["env_steps"] == 200  # none written after it


@pytest.fixture(scope="module")
def interrupted_once(tmp_path_factory):
    """A tiny run stopped by SIGINT in the middle of its last training phase (the one after env
    step 600), made once: it has rows and an episode after its checkpoint (at 500), and a resume
    has one phase to redo. Nothing in a run directory names the directory: a copy is the run."""
    d = tmp_path_factory.mktemp("interrupted") / "run"
    with pytest.MonkeyPatch.context() as mp:
        sigint_on_call(mp, "train_batch", 5 * INTERRUPT_RUN["train_steps"] + 7)  # in the last phase's
        with pytest.raises(rundir.Interrupted):
            train(tiny_cfg(d.parent, **INTERRUPT_RUN), d)
    assert d.joinpath("metrics.jsonl").stat().st_size > c2rl.load_checkpoint(d)["counters"]["metrics_bytes"]
    return d


@pytest.fixture
def interrupted_run(tmp_path, interrupted_once):
    """A test's own copy of the interrupted run, at tmp_path/run."""
    return Path(shutil.copytree(interrupted_once, tmp_path / "run", symlinks=True))


def test_publish_before_and_after_a_resume_lengthens_the_record_to_the_resumed_runs_rows(interrupted_run, tmp_path):
    """The rows after the checkpoint are written again by the resume, with their own timings: a
    record published before the stop holds none of them, so publishing after the resume lengthens
    it to exactly the finished run's rows."""
    docs = tmp_path / "docs"
    assert experiments.main(["publish", str(interrupted_run), "--to", str(docs)]) == 0
    record = docs / interrupted_run.name / "metrics.jsonl"
    cut = c2rl.load_checkpoint(interrupted_run)["counters"]["metrics_bytes"]
    assert record.read_bytes() == (interrupted_run / "metrics.jsonl").read_bytes()[:cut]
    train(tiny_cfg(tmp_path, **INTERRUPT_RUN), interrupted_run, resume=True)
    assert experiments.main(["publish", str(interrupted_run), "--to", str(docs)]) == 0
    assert record.read_bytes() == (interrupted_run / "metrics.jsonl").read_bytes()


def run_files(d: Path) -> dict:
    """{relative path: bytes} of a run directory's rows and episodes."""
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and (p.suffix == ".npz" or p.name.endswith(".jsonl"))}


def episode_index(name: str) -> int:
    return int(Path(name).name.split("-")[0])


@pytest.mark.parametrize("where", ["episode boundary", "training phase", "evaluation"])
def test_a_resume_sets_aside_exactly_what_was_written_after_the_checkpoint(where, tmp_path, monkeypatch, request):
    cfg = tiny_cfg(tmp_path, **INTERRUPT_RUN)
    logdir = str(tmp_path / "run")
    if where == "training phase":
        request.getfixturevalue("interrupted_run")
    elif where == "episode boundary":  # the last (6th) episode's file is written, its row and checkpoint are not
        real, saved = rundir.save_episode, []

        def save_then_stop(directory, index, episode):
            real(directory, index, episode)
            saved.append(index)
            if len(saved) == 6:
                os.kill(os.getpid(), signal.SIGINT)
        monkeypatch.setattr(rundir, "save_episode", save_then_stop)
    elif where == "evaluation":  # mid-way through the third evaluation (50 acting steps each)
        sigint_on_call(monkeypatch, "step_draws", 2 * 50 + 7)
    if where != "training phase":
        with pytest.raises(rundir.Interrupted):
            train(cfg, logdir)
        monkeypatch.undo()
    d = Path(logdir)
    counters = c2rl.load_checkpoint(d)["counters"]
    before, cut = run_files(d), counters["metrics_bytes"]
    episodes = {n: b for n, b in before.items() if n.startswith("episodes/")}
    after = {Path(n).name: b for n, b in episodes.items() if episode_index(n) >= counters["episodes"]}
    if where != "evaluation":  # an evaluation begins right after a checkpoint: nothing to set aside
        assert after or len(before["metrics.jsonl"]) > cut
    train(cfg, logdir, resume=True)
    now = run_files(d)
    assert now.get("metrics.after_checkpoint.jsonl", b"") == before["metrics.jsonl"][cut:]  # exactly the rows after it
    assert now["metrics.jsonl"][:cut] == before["metrics.jsonl"][:cut]  # nothing before it moved
    aside = {Path(n).name: b for n, b in now.items() if n.startswith("episodes/after_checkpoint/")}
    assert aside == after  # exactly the episodes after it, byte for byte
    assert all(now[n] == b for n, b in episodes.items() if episode_index(n) < counters["episodes"])


def other_last_digit(line: bytes) -> bytes:
    """The row with the last digit of its last value changed: the same length, still a JSON row."""
    i = max(i for i, c in enumerate(line) if chr(c).isdigit())
    return line[:i] + (b"1" if line[i:i + 1] != b"1" else b"2") + line[i + 1:]


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.integers(0, 10**6), min_size=1, max_size=8, unique=True), data=st.data())
def test_covered_rows_are_the_rows_a_checkpoint_wrote_and_every_edit_before_its_cut_is_named(values, data):
    """rundir.covered_rows, the one check a resume and experiments.py publish share: with the counters
    a checkpoint records after k rows, the file's first k rows come back whatever was written
    after them; a shorter file, a cut inside a row, a row added or changed before the cut each
    give a reason; a checkpoint that records the byte count alone is checked on that alone."""
    lines = [json.dumps({"env_steps": v, "loss": v / 7}).encode() + b"\n" for v in values]
    k = data.draw(st.integers(1, len(lines)))
    covered = b"".join(lines[:k])
    rows, last = rundir.rows_and_last(covered)
    counters = {"metrics_bytes": len(covered), "metrics_rows": rows, "metrics_last": last}
    full = b"".join(lines) + data.draw(st.sampled_from([b"", b'{"env_steps": 9']))  # a row being written
    assert rundir.covered_rows(full, counters) == (covered, "")
    assert rundir.covered_rows(full, {"metrics_bytes": len(covered)}) == (covered, "")
    assert rundir.covered_rows(b"", {"metrics_bytes": 0}) == (b"", "")
    edits = {"shorter": covered[:-1],
             "cut inside a row": b"x" + full,
             "a row added before the cut": b'{"env_steps": -1}\n' + full,  # rows differ: the count or the last shows it
             "the last covered row changed": b"".join(lines[:k - 1]) + other_last_digit(lines[k - 1]) + full[len(covered):]}
    if k > 1:  # the same bytes and the same last row, other rows: only the count shows it
        edits["blank lines for the rows before the last"] = b"\n" * len(b"".join(lines[:k - 1])) + full[len(covered) - len(lines[k - 1]):]
    for edit, edited in edits.items():
        assert rundir.covered_rows(edited, counters)[1], edit
    for edited in (b"x" + full, b"".join(lines[:k - 1])):  # the byte count alone: a cut inside a row, fewer rows
        assert rundir.covered_rows(edited, {"metrics_bytes": len(covered)})[1]


@pytest.mark.parametrize("edit", ["a duplicated row", "a blank line", "CRLF line endings", "a changed row"])
def test_rows_changed_before_the_checkpoints_cut_are_refused_not_cut_mid_row(edit, interrupted_run, capsys):
    path = interrupted_run / "metrics.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    edited = {"a duplicated row": lambda: lines[:1] + lines,
              "a blank line": lambda: [b"\n"] + lines,
              "CRLF line endings": lambda: [line.replace(b"\n", b"\r\n") for line in lines],
              "a changed row": lambda: [line if i != covered - 1 else other_last_digit(line)
                                        for i, line in enumerate(lines)]}  # the last covered row, same length
    covered = c2rl.load_checkpoint(interrupted_run)["counters"]["metrics_rows"]
    edited = edited[edit]()
    path.write_bytes(b"".join(edited))
    before = run_files(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "metrics.jsonl is not what its checkpoint covers")
    assert run_files(interrupted_run) == before and not (interrupted_run / "metrics.after_checkpoint.jsonl").exists()


def test_a_checkpoint_of_another_run_is_refused(interrupted_run, tmp_path, capsys):
    other = tiny_cfg(tmp_path / "other", seed=1, steps=200, threads=1)
    other_logdir = str(tmp_path / "other" / "run")
    train(other, other_logdir)
    before = run_files(interrupted_run)
    shutil.copy(interrupted_run / "checkpoints" / "latest.pt", tmp_path / "own.pt")
    shutil.copy(Path(other_logdir) / "checkpoints" / "latest.pt", interrupted_run / "checkpoints" / "latest.pt")
    main_fails(["--resume", interrupted_run], capsys, "belongs to another run")
    assert run_files(interrupted_run) == before
    assert json.loads((interrupted_run / "config.json").read_text())["seed"] == 0
    (interrupted_run / "run.json").unlink()  # no run id to compare: config.json still tells them apart
    main_fails(["--resume", interrupted_run], capsys, "is another run's: seed 1 (config.json: 0)")
    assert run_files(interrupted_run) == before
    shutil.copy(tmp_path / "own.pt", interrupted_run / "checkpoints" / "latest.pt")
    assert c2rl.main(["--resume", str(interrupted_run)]) == 0  # its own checkpoint resumes


@pytest.mark.parametrize("damage,message", [
    (lambda d: (d / "run.json").write_text("[]"), "run.json is unreadable"),
    (lambda d: (d / "run.json").write_text("{not json"), "run.json is unreadable"),
    (lambda d: ((d / "run.json").unlink(), (d / "run.json").mkdir()), "run.json is a directory"),
    (lambda d: ((d / "config.json").unlink(), (d / "config.json").mkdir()), "config.json is a directory"),
    (lambda d: (d / "run.json.tmp").mkdir(), "run.json.tmp is a directory"),
    (lambda d: (shutil.rmtree(d / "videos"), (d / "videos").write_text("")), "videos is a file"),
])
def test_what_a_resume_writes_is_checked_before_anything_changes(damage, message, interrupted_run, capsys):
    damage(interrupted_run)
    before = run_files(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, message)
    assert run_files(interrupted_run) == before and not (interrupted_run / "metrics.after_checkpoint.jsonl").exists()


def test_resume_steps_below_the_steps_done_and_huge_threads_are_one_line(interrupted_run, capsys):
    done = c2rl.load_checkpoint(interrupted_run)["counters"]["env_steps"]
    main_fails(["--resume", interrupted_run, "--steps", done - 100], capsys, f"is below the {done} env steps")
    main_fails(["--preset", "tiny", "--threads", 2 ** 40, "--logdir", interrupted_run.parent / "new"], capsys,
               "--threads must be in [0, 4096]")


def test_a_stray_file_among_the_episodes_is_not_an_episode(tmp_path):
    for name in ("000000-50.npz", "000012-50.npz", "0x-1.npz", "12-x.npz", "000001-50.npz.tmp"):
        (tmp_path / name).write_bytes(b"")
    assert [(i, p.name) for i, p in rundir.episode_files(tmp_path)] == [(0, "000000-50.npz"), (12, "000012-50.npz")]


def test_an_allocation_too_large_for_the_machine_is_one_line_and_writes_no_run(tmp_path):
    r = subprocess.run([sys.executable, str(HERE / "c2rl.py"), "--preset", "tiny", "--batch-size", "10000000",
                        "--threads", "1", "--logdir", str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("c2rl: error: out of memory")
    assert not (tmp_path / "run").exists()


def test_a_checkpoint_whose_config_holds_the_run_directory_flags_resumes(interrupted_run):
    path = interrupted_run / "checkpoints" / "latest.pt"
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"].update(logdir=str(interrupted_run), resume="", allow_missing_episodes=False,
                          allow_short_metrics=False)  # as versions before RunDirFlags wrote it
    torch.save(ckpt, path)
    assert c2rl.main(["--resume", str(interrupted_run), "--threads", "1"]) == 0
    assert not set(c2rl.RUN_DIR_FLAGS) & set(json.loads((interrupted_run / "config.json").read_text()))


def test_an_episode_set_aside_by_an_earlier_stop_is_never_replaced(interrupted_run):
    counters = c2rl.load_checkpoint(interrupted_run)["counters"]
    late = [p for i, p in rundir.episode_files(interrupted_run / "episodes") if i >= counters["episodes"]]
    assert late
    first = {p.name: p.read_bytes() for p in late}
    cfg = c2rl.Config(**c2rl.load_checkpoint(interrupted_run)["config"])
    where = c2rl.RunDirFlags(resume=str(interrupted_run))
    rundir.RunDir(cfg, where).set_aside_after(counters["episodes"])
    for p in late:  # a later stop leaves episodes of the same names after the same checkpoint
        p.write_bytes(b"the second stop's " + p.name.encode())
    rundir.RunDir(cfg, where).set_aside_after(counters["episodes"])
    aside = {p.name: p.read_bytes() for p in (interrupted_run / "episodes" / "after_checkpoint").iterdir()}
    assert len(aside) == 2 * len(late)
    assert all(aside[name] == b for name, b in first.items())  # the first stop's, untouched
    assert sorted(b for b in aside.values() if b.startswith(b"the second")) == sorted(
        b"the second stop's " + p.name.encode() for p in late)


def test_a_lock_file_that_is_a_symlink_is_refused_and_its_target_left_alone(tmp_path, capsys):
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").symlink_to(target)
    main_fails(["--preset", "tiny", "--logdir", run, "--threads", 1], capsys, "is a symbolic link")
    assert target.read_text() == "keep me" and sorted(p.name for p in run.iterdir()) == [".lock"]


def test_one_video_cannot_be_both_the_training_and_the_held_out_split(tmp_path):
    clip = natural_bg.default_clip_paths()[0]
    (tmp_path / "videos").mkdir()
    shutil.copy(clip, tmp_path / "videos" / clip.name)
    with pytest.raises(natural_bg.VideoSourceError, match="holds one video"):
        natural_bg.load_source(tmp_path / "videos", 64, "test", quiet=True)


def main_fails(argv, capsys, message, code=2):
    try:
        got = c2rl.main([str(a) for a in argv])
    except SystemExit as e:  # a usage error, raised by the parser
        got = e.code
    assert got == code
    err = "\n".join(line for line in capsys.readouterr().err.strip().splitlines()
                     if "%|" not in line and line.strip())  # the progress bar's lines are not messages
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_run_resume_with_a_corrupt_episode_exits_2_before_changing_anything(interrupted_run, capsys):
    first = rundir.episode_files(interrupted_run / "episodes")[0][1]
    first.write_bytes(b"not a zip")
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "unreadable")
    assert dir_snapshot(interrupted_run) == before


def test_run_resume_with_missing_episodes_exits_2_unless_allowed(interrupted_run, capsys):
    rundir.episode_files(interrupted_run / "episodes")[1][1].unlink()
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "missing")
    assert dir_snapshot(interrupted_run) == before
    assert c2rl.main(["--resume", str(interrupted_run), "--allow-missing-episodes"]) == 0
    assert c2rl.load_checkpoint(interrupted_run)["counters"]["finished"]


def test_run_resume_skips_unreadable_episodes_when_allowed(interrupted_run, capsys):
    rundir.episode_files(interrupted_run / "episodes")[0][1].write_bytes(b"not a zip")
    assert c2rl.main(["--resume", str(interrupted_run), "--allow-missing-episodes"]) == 0
    assert c2rl.load_checkpoint(interrupted_run)["counters"]["finished"]


def test_run_metrics_shorter_than_the_checkpoint_says_exit_2_unless_allowed(interrupted_run, capsys):
    metrics = interrupted_run / "metrics.jsonl"
    covered = c2rl.load_checkpoint(interrupted_run)["counters"]["metrics_bytes"]
    with open(metrics, "r+b") as f:
        f.truncate(covered - 30)  # the last covered row loses its end
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "fewer than")
    assert dir_snapshot(interrupted_run) == before
    assert c2rl.main(["--resume", str(interrupted_run), "--allow-short-metrics"]) == 0
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]  # every row whole
    assert rows[-1]["env_steps"] == INTERRUPT_RUN["steps"] and "eval_return" in rows[-1]
    aside = (interrupted_run / "metrics.after_checkpoint.jsonl").read_bytes()
    assert before[metrics][before[metrics].rfind(b"\n") + 1:] in aside  # the partial row, set aside


def test_run_resume_keeps_the_rows_it_sets_aside_when_it_cannot_write_them(interrupted_run, capsys):
    (interrupted_run / "metrics.after_checkpoint.jsonl").mkdir()  # any write there fails
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "cannot set aside")
    assert dir_snapshot(interrupted_run) == before  # metrics.jsonl not cut


def test_run_checkpoint_whose_config_has_a_wrong_type_exits_2(interrupted_run, capsys):
    path = interrupted_run / "checkpoints" / "latest.pt"
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["batch_size"] = "3"
    torch.save(ckpt, path)
    main_fails(["--resume", interrupted_run], capsys, "--batch-size must be int")


def test_run_resume_with_precision_auto_takes_the_runs_precision(interrupted_run):
    assert c2rl.main(["--resume", str(interrupted_run), "--precision", "auto"]) == 0


def test_run_logdir_that_is_a_dangling_symlink_says_so(tmp_path, capsys):
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    main_fails(["--preset", "tiny", "--logdir", tmp_path / "link"], capsys, f"symbolic link to {tmp_path / 'gone'}")
    assert not (tmp_path / "gone").exists()


def test_run_logdir_that_is_a_file_says_so_and_advises_no_resume(tmp_path, capsys):
    (tmp_path / "file").write_text("mine")
    err = main_fails(["--preset", "tiny", "--logdir", tmp_path / "file"], capsys, "is a file, not a directory")
    assert "--resume" not in err and (tmp_path / "file").read_text() == "mine"


def test_run_directory_has_one_writer_and_names_the_pid_that_holds_it(tmp_path, capsys):
    run = tmp_path / "run"
    first = subprocess.Popen([sys.executable, str(HERE / "c2rl.py"), "--preset", "tiny", "--steps", "1500",
                              "--threads", "1", "--logdir", str(run)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and rundir.lock_holder(run) is None:
        time.sleep(0.05)
    assert rundir.lock_holder(run) == first.pid
    assert experiments.run_status(run) == "running"
    for argv in (["--resume", run], ["--preset", "tiny", "--logdir", run]):
        main_fails([*argv, "--threads", 1], capsys, f"PID {first.pid}")
    while time.time() < deadline and not (run / "metrics.jsonl").exists():
        time.sleep(0.05)
    assert first.poll() is None  # still running: it held the lock throughout
    first.send_signal(signal.SIGTERM)  # after its first rows
    _, err = first.communicate(timeout=120)
    assert first.returncode == 130 and "SIGTERM" in err and "Traceback" not in err, err
    assert rundir.lock_holder(run) is None  # the kernel drops the lock with the process
    steps = [(r["env_steps"], tuple(sorted(r))) for r in read_metrics(run)]
    assert len(steps) == len(set(steps))  # no row written twice
    assert len(list(run.glob("events.out.tfevents.*"))) == 1


def test_resuming_a_run_still_starting_names_the_pid_that_holds_it(tmp_path, capsys):
    run = tmp_path / "run"  # locked by a process that has not yet written its first checkpoint
    run.mkdir()
    (run / rundir.LOCK).write_text("4242")
    import fcntl
    with open(run / rundir.LOCK) as holder:
        fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another open file: this process sees it held
        main_fails(["--resume", run], capsys, "in use by another c2rl process (PID 4242)")
    assert sorted(p.name for p in run.iterdir()) == [rundir.LOCK]


def test_a_lock_taken_before_its_pid_is_written_is_read_when_the_pid_comes(tmp_path, capsys):
    """A process takes a run's lock, then writes its PID into it: a reader in between finds the
    lock held and the file empty. It reads again until the PID is there (a moment later), so the
    holder is named, never PID 0 or '?'."""
    import fcntl
    import threading
    run = tmp_path / "run"
    run.mkdir()
    for check in (lambda: rundir.lock_holder(run) == 4242,
                  lambda: main_fails(["--resume", run], capsys, "in use by another c2rl process (PID 4242)")):
        with open(run / rundir.LOCK, "w") as holder:
            fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held, its PID not yet written
            later = threading.Timer(0.3, lambda: (holder.write("4242"), holder.flush()))
            later.start()
            try:
                assert check()
            finally:
                later.join()
    assert sorted(p.name for p in run.iterdir()) == [rundir.LOCK]


def test_run_a_full_disk_is_one_line_and_the_run_resumes_to_the_same_metrics(tmp_path, monkeypatch, capsys, uninterrupted):
    cfg = tiny_cfg(tmp_path, **INTERRUPT_RUN)
    logdir = str(tmp_path / "run")
    real, calls = np.savez_compressed, [0]

    def full_disk(*a, **k):  # the sixth, last, episode finds no space left
        calls[0] += 1
        if calls[0] == 6:
            raise OSError(28, "No space left on device")
        return real(*a, **k)
    monkeypatch.setattr(np, "savez_compressed", full_disk)
    argv = ["--preset", "tiny", "--logdir", logdir, *INTERRUPT_FLAGS]
    main_fails(argv, capsys, "No space left on device")
    monkeypatch.undo()
    assert not list(Path(logdir, "episodes").glob("*.tmp"))  # no half-written episode left
    assert c2rl.main(["--resume", logdir]) == 0
    assert rows_without_wall(logdir) == uninterrupted


def test_run_signal_while_a_video_is_written_is_exit_130_and_leaves_no_partial_mp4(tmp_path, monkeypatch, capsys):
    def writer(path, size, **kw):  # imageio-ffmpeg's writer, as it behaves when Ctrl-C reaches ffmpeg too
        yield
        for i in range(1000):
            if i == 3:
                try:
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(1)
                except rundir.Interrupted:
                    raise OSError(32, "Broken pipe: ffmpeg stopped") from None
            Path(path).write_bytes(b"part")
            yield
    monkeypatch.setattr(imageio_ffmpeg, "write_frames", writer)
    run = tmp_path / "run"
    got = c2rl.main(["--preset", "tiny", "--logdir", str(run), "--video-every", "1", "--threads", "1"])
    assert got == 130
    err = capsys.readouterr().err
    assert "SIGTERM" in err and f"--resume {run}" in err
    assert not list((run / "videos").iterdir())  # neither the mp4 nor its temporary file
    monkeypatch.undo()
    assert c2rl.main(["--resume", str(run)]) == 0
    assert [p.suffix for p in (run / "videos").iterdir()] == [".mp4"] * 3  # at 0, 200 and 300, whole


def test_run_checkpoint_from_another_version_exits_2(interrupted_run, capsys):
    path = interrupted_run / "checkpoints" / "latest.pt"
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["flux_capacitor"] = 1
    torch.save(ckpt, path)
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "another version")
    assert dir_snapshot(interrupted_run) == before


def test_run_checkpoint_of_another_model_exits_2_before_changing_anything(interrupted_run, capsys):
    path = interrupted_run / "checkpoints" / "latest.pt"
    ckpt = torch.load(path, weights_only=True)
    ckpt["agent"] = {k: (v[:1] if k.endswith("f1.k.0.weight") else v) for k, v in ckpt["agent"].items()}
    torch.save(ckpt, path)
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "does not fit this version's model")
    assert dir_snapshot(interrupted_run) == before


def test_run_resume_refuses_another_logdir_and_names_what_may_change(interrupted_run, tmp_path, capsys):
    main_fails(["--resume", interrupted_run, "--logdir", tmp_path / "elsewhere"], capsys, "drop --logdir")
    assert not (tmp_path / "elsewhere").exists()
    err = main_fails(["--resume", interrupted_run, "--beta", "0.5"], capsys, "beta")
    assert "--steps, --device, --threads" in err and "--logdir" not in err


def test_run_a_directory_with_files_but_no_checkpoint_is_never_overwritten(tmp_path, capsys):
    d = tmp_path / "old"
    (d / "episodes").mkdir(parents=True)
    (d / "metrics.jsonl").write_text('{"env_steps": 0, "eval_return": 1.0}\n')
    (d / "episodes" / "000000-10.npz").write_bytes(b"x")
    before = dir_snapshot(d)
    main_fails(["--preset", "tiny", "--logdir", d], capsys, "is not empty")
    assert dir_snapshot(d) == before
    (tmp_path / "empty" / "episodes").mkdir(parents=True)  # a run stopped before writing anything
    assert c2rl.main(["--preset", "tiny", "--steps", "100", "--logdir", str(tmp_path / "empty")]) == 0


def test_run_unusable_run_subdirectory_exits_2_before_changing_anything(interrupted_run, capsys):
    shutil.rmtree(interrupted_run / "videos")
    (interrupted_run / "videos").write_text("")  # a file where a directory must be
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "not writable")
    assert dir_snapshot(interrupted_run) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through permission bits")
def test_run_read_only_checkpoints_exits_2_and_keeps_the_checkpoint(interrupted_run, capsys):
    (interrupted_run / "checkpoints").chmod(0o500)
    try:
        main_fails(["--resume", interrupted_run], capsys, "not writable")
    finally:
        (interrupted_run / "checkpoints").chmod(0o700)


def test_run_a_checkpoint_that_cannot_be_written_is_one_line_and_the_last_one_survives(interrupted_run, capsys, monkeypatch):
    before = (interrupted_run / "checkpoints" / "latest.pt").read_bytes()
    monkeypatch.setattr(torch, "save", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("disk full\nmore")))
    main_fails(["--resume", interrupted_run], capsys, "cannot write a checkpoint")
    assert (interrupted_run / "checkpoints" / "latest.pt").read_bytes() == before


def test_eta_counts_the_updates_and_acting_steps_still_to_come():
    cfg = config("cpu", steps=20_000, prefill=5000)
    # 15 phases of 70 updates, 20k env steps + 5 evaluations x 5 episodes x 1000 env steps, / repeat 4
    assert rundir.eta_seconds(cfg, 0, 0, 0.5, 0.01) == pytest.approx(15 * 70 * 0.5 + (20_000 + 25_000) / 4 * 0.01)
    assert rundir.eta_seconds(cfg, 20_000, 5, 0.5, 0.01) == 0


_RSS_AFTER_FREE = """
import os, sys, torch
sys.path.insert(0, sys.argv[1])
import c2rl
if sys.argv[2] == "keep":
    c2rl.keep_freed_memory()
def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
before = rss_mb()
x = torch.ones(64 * 2 ** 18)  # 64 MB, as one activation of an update
del x
print(rss_mb() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_kept_heap_holds_a_freed_64mb_activation_for_the_next_update():
    def kept_mb(mode):
        r = subprocess.run([sys.executable, "-c", _RSS_AFTER_FREE, str(HERE), mode], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return float(r.stdout)
    assert kept_mb("default") < 16  # glibc unmaps it at once: the next update faults it in again
    assert kept_mb("keep") > 60


# --- natural backgrounds (natural_bg.py) ----------------------------------------------------------

def write_clip(path, colours, size=64):
    writer = imageio_ffmpeg.write_frames(str(path), (size, size), fps=10, macro_block_size=1, quality=10)
    writer.send(None)
    for c in colours:
        writer.send(np.full((size, size, 3), c, np.uint8).tobytes())
    writer.close()


@given(st.integers(0, 2**31 - 1), st.floats(0, 1))
def test_natural_composite_changes_exactly_the_mask_pixels(seed, p):
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    background = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    mask = rng.random((16, 16)) < p
    before = frame.copy()
    out = natural_bg.composite(frame, mask, background)
    assert out.dtype == np.uint8 and np.array_equal(frame, before)  # pure
    assert np.array_equal(out[~mask], frame[~mask])  # agent pixels byte-identical
    assert np.array_equal(out[mask], background[mask])


@pytest.mark.parametrize("task,fraction", [("reacher_easy", 0.966), ("walker_walk", 0.927)])
def test_natural_mask_covers_the_measured_background_fraction(task, fraction):
    env = c2rl.DMCEnv(task, seed=0, action_repeat=2, time_limit=1000)
    env.reset()
    mask = natural_bg.background_mask(env.env.physics, 64, 64)
    assert mask.dtype == bool and mask.shape == (64, 64)
    assert abs(mask.mean() - fraction) < 0.02


@pytest.mark.parametrize("task", ["reacher_easy", "walker_walk"])
def test_natural_mask_rendered_with_the_envs_own_camera_is_the_one_physics_render_gives(task):
    from dm_control.mujoco.engine import Camera
    env, rng = c2rl.DMCEnv(task, seed=0, action_repeat=2, time_limit=1000, fast_render=True), np.random.default_rng(0)
    env.reset(render=False)
    env.render()  # makes the env's camera
    for _ in range(4):
        env.step(rng.uniform(-1, 1, env.action_dim), render=False)
        mask = natural_bg.background_mask(env.env.physics, 64, 64, 0, env._camera)
        assert np.array_equal(mask, natural_bg.background_mask(env.env.physics, 64, 64))
        assert 0.5 < mask.mean() < 1
        # and its colour frame after a segmentation render is a fresh camera's
        assert np.array_equal(env._camera.render(), Camera(env.env.physics, 64, 64, camera_id=0).render())


def test_natural_default_clips_are_real_video_and_the_same_seed_gives_the_same_frames():
    source = natural_bg.load_source(None, 64, "train", max_frames=50, quiet=True)
    assert len(source.videos) >= 2 and all(v.dtype == np.uint8 and v.shape[1:] == (64, 64, 3) for v in source.videos)
    assert np.diff(source.videos[0].astype(np.int16), axis=0).std() > 1  # moving footage, not a still

    def frames(seed):
        source.reset(np.random.default_rng(seed))
        return np.stack([source.next() for _ in range(5)])
    assert np.array_equal(frames(3), frames(3))
    test = natural_bg.load_source(None, 64, "test", max_frames=5, quiet=True)
    assert not any(np.array_equal(t[0], v[0]) for t in test.videos for v in source.videos)  # held out


def test_natural_playback_advances_one_frame_per_step_and_loops():
    frames = np.arange(3, dtype=np.uint8)[:, None, None, None] * np.ones((1, 4, 4, 3), np.uint8)
    source = natural_bg.VideoSource([frames])
    source.reset(np.random.default_rng(0))
    start = source.t
    seen = [int(source.next()[0, 0, 0]) for _ in range(7)]
    assert seen == [(start + k) % 3 for k in range(7)]
    two = natural_bg.VideoSource([frames, 10 + frames[:2]])  # 3 and 2 frames
    rng, starts = np.random.default_rng(0), set()
    for _ in range(200):
        two.reset(rng)  # each episode: a video and a start frame drawn from the generator it is given
        starts.add(int(two.next()[0, 0, 0]))
    assert starts == {0, 1, 2, 10, 11}


def test_natural_decoding_a_written_clip_round_trips(tmp_path):
    colours = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (220, 220, 40)]
    write_clip(tmp_path / "clip.mp4", colours, size=96)
    frames = natural_bg.decode_video(tmp_path / "clip.mp4", 64, 100)
    assert frames.shape == (4, 64, 64, 3) and frames.dtype == np.uint8  # scaled 96 -> 64 by ffmpeg
    for frame, c in zip(frames, colours):
        assert np.abs(frame.reshape(-1, 3).mean(0) - c).max() < 12


def test_natural_reads_cvrl_arrays_and_uses_the_train_test_split(tmp_path):
    (tmp_path / "train").mkdir(); (tmp_path / "test").mkdir()
    arr = np.random.default_rng(0).integers(0, 256, (2, 5, 3, 32, 32), dtype=np.uint8)  # (V, F, C, H, W)
    np.save(tmp_path / "train" / "a.npy", arr)
    np.savez(tmp_path / "test" / "b.npz", arr[:1])
    train = natural_bg.load_source(tmp_path, 64, "train", quiet=True)
    test = natural_bg.load_source(tmp_path, 64, "test", quiet=True)
    assert len(train.videos) == 2 and len(test.videos) == 1
    assert train.videos[0].shape == (5, 64, 64, 3)
    assert np.array_equal(train.videos[0][0, ::2, ::2], np.moveaxis(arr[0, 0], 0, -1))


def test_natural_split_of_plain_files_is_deterministic_and_disjoint(tmp_path):
    files = [tmp_path / f"v{i}.mp4" for i in range(7)]
    train, test = natural_bg.split_files(files, "train"), natural_bg.split_files(files, "test")
    assert test == [tmp_path / "v4.mp4"] and sorted(train + test) == sorted(files)
    assert natural_bg.split_files(files[::-1], "test") == test


def test_natural_bad_inputs_are_one_clear_error(tmp_path):
    with pytest.raises(natural_bg.VideoSourceError, match="no video"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)  # empty
    with open(tmp_path / "natural_train.pkl", "wb") as f:
        pickle.dump(np.zeros((4, 64, 64)), f)
    with pytest.raises(natural_bg.VideoSourceError, match="videos, frames, C, H, W"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)
    (tmp_path / "natural_train.pkl").unlink()
    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    write_clip(tmp_path / "z.mp4", [(10, 20, 30)] * 3)  # the held-out split: broken.mp4 is the training one
    with pytest.warns(UserWarning, match="broken.mp4"), pytest.raises(natural_bg.VideoSourceError, match="broken.mp4"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)
    for split in ("train", "test"):
        (tmp_path / split).mkdir()
        write_clip(tmp_path / split / "good.mp4", [(10, 20, 30)] * 3)
    (tmp_path / "broken.mp4").rename(tmp_path / "train" / "broken.mp4")
    with pytest.warns(UserWarning, match="broken.mp4"):
        assert len(natural_bg.load_source(tmp_path, 64, "train", quiet=True).videos) == 1


def test_natural_a_video_dir_with_one_split_says_which_is_missing(tmp_path):
    (tmp_path / "train").mkdir()
    write_clip(tmp_path / "train" / "a.mp4", [0, 128, 255])
    with pytest.raises(natural_bg.VideoSourceError, match="has train/ but no test/"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)


@pytest.mark.parametrize("setup", ["missing", "empty", "corrupt"])
def test_cli_bad_video_dir_exits_2_and_writes_no_run(tmp_path, setup, capsys):
    d = tmp_path / "videos"
    if setup != "missing":
        d.mkdir()
    if setup == "corrupt":
        (d / "x.mp4").write_bytes(b"\x00" * 100)
    run = tmp_path / "run"
    err = main_fails(["--preset", "tiny", "--background", "natural", "--video-dir", d, "--logdir", run], capsys,
                     "error: ")
    assert str(d) in err  # the directory named, whether the parser or the video loader refused it
    assert not run.exists()


def test_tiny_natural_run_evaluates_on_training_videos_too_without_changing_training(tmp_path):
    kw = dict(background="natural", steps=200, eval_every=200, deterministic=True, threads=1)
    plain, both = tiny_cfg(tmp_path / "a", **kw), tiny_cfg(tmp_path / "b", eval_train_videos=True, **kw)
    plain_logdir, both_logdir = tmp_path / "a" / "run", tmp_path / "b" / "run"
    summary = train(plain, plain_logdir)
    assert summary["env_steps"] >= 200 and math.isfinite(summary["eval_return"])
    train(both, both_logdir)
    rows_a, rows_b = rows_without_wall(plain_logdir), rows_without_wall(both_logdir)
    evals = [r for r in rows_b if "eval_return" in r]
    assert len(evals) == 2 and all(math.isfinite(r["eval_return_train"]) for r in evals)
    assert any("loss_sscl" in r for r in rows_a)  # training rows between them
    # the extra evaluation has its own environment and playback: training is exactly the same
    strip = lambda rows: [{k: v for k, v in r.items() if k != "eval_return_train"} for r in rows]
    assert strip(rows_b) == rows_a


def test_natural_grayscale_float_arrays_one_channel_and_the_size_limits(tmp_path):
    rng = np.random.default_rng(0)
    floats = rng.random((3, 6, 1, 64, 64)).astype(np.float32)  # (V, F, C=1, H, W) in [0, 1]
    np.save(tmp_path / "f.npy", floats)
    videos = natural_bg.load_arrays(tmp_path / "f.npy", 64, max_videos=2, max_frames=4)
    assert len(videos) == 2 and videos[0].shape == (4, 64, 64, 3) and videos[0].dtype == np.uint8
    want = np.clip(floats[0, :4, 0] * 255, 0, 255).astype(np.uint8)  # x 255, one channel -> three
    for c in range(3):
        assert np.array_equal(videos[0][..., c], want)
    colour = rng.integers(0, 256, (1, 2, 8, 8, 3), dtype=np.uint8)
    gray = natural_bg.VideoSource([colour[0]], grayscale=True).videos[0]
    lum = (colour[0] @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)
    assert all(np.array_equal(gray[..., c], lum) for c in range(3))
    np.save(tmp_path / "g.npy", floats)  # a second file: the held-out split
    source = natural_bg.load_source(tmp_path, 64, "train", max_videos=1, max_frames=2, quiet=True)
    assert len(source.videos) == 1 and len(source.videos[0]) == 2


def test_natural_uses_cvrls_file_names_for_the_two_splits(tmp_path):
    arr = lambda v: np.full((1, 2, 3, 64, 64), v, np.uint8)
    for name, value in (("natural_train.pkl", 10), ("natural_valid.pkl", 200), ("other.npy", 99)):
        if name.endswith(".pkl"):
            (tmp_path / name).write_bytes(pickle.dumps(arr(value)))
        else:
            np.save(tmp_path / name, arr(value))
    assert natural_bg.load_source(tmp_path, 64, "train", quiet=True).videos[0].max() == 10
    assert natural_bg.load_source(tmp_path, 64, "test", quiet=True).videos[0].max() == 200


def test_natural_rendered_frames_hold_the_video_pixels_behind_the_agent():
    magenta = np.zeros((3, 64, 64, 3), np.uint8)
    magenta[..., 0], magenta[..., 2] = 255, 255  # a colour no dm_control scene has
    env = c2rl.DMCEnv("walker_walk", seed=0, action_repeat=2, time_limit=100, fast_render=True,
                      background=natural_bg.VideoSource([magenta]))
    frame = env.reset()
    is_video = np.all(frame == magenta[0], -1)
    mask = natural_bg.background_mask(env.env.physics, 64, 64)
    assert np.array_equal(is_video, mask)  # video exactly where the background is
    assert 0.3 < is_video.mean() < 0.99  # and the walker in front of it
    plain = c2rl.DMCEnv("walker_walk", seed=0, action_repeat=2, time_limit=100, fast_render=True).reset()
    assert not np.all(plain == magenta[0], -1).any()


# --- the paper's experiments (experiments.py) -----------------------------------------------------

def test_messages_of_the_other_tools_explain_the_bad_input(tmp_path, capsys):
    assert experiments.main(["plot", str(tmp_path), "--out", str(tmp_path / "no" / "c.png")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert experiments.main(["analyze", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not a c2rl run directory" in err and "--resume" not in err
    assert experiments.main(["analyze", str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err
    assert natural_bg.main(["--steps", "0"]) == 2
    assert "--steps must be >= 1" in capsys.readouterr().err
    assert natural_bg.main(["--out", str(tmp_path / "no" / "p.png")]) == 2
    assert "does not exist" in capsys.readouterr().err
    np.save(tmp_path / "empty.npy", np.zeros((1, 0, 3, 64, 64), np.uint8))
    with pytest.raises(natural_bg.VideoSourceError, match="holds no frames"):
        natural_bg.load_arrays(tmp_path / "empty.npy", 64, 10, 10)


def write_run(d: Path, config: dict, rows: list, tail: str = ""):
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(config))
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)


def test_experiments_bad_files_and_arguments_are_one_line_naming_the_file(tmp_path, capsys):
    cfg = {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": 0}
    write_run(tmp_path / "ok", cfg, [{"env_steps": 0, "eval_return": 1.0}])
    assert experiments.main(["plot", str(tmp_path / "ok"), "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    write_run(tmp_path / "broken", cfg, [{"env_steps": 0, "eval_return": 1.0}], tail='{"env_steps": 1}\n{"env_st\n')
    assert experiments.main(["plot", str(tmp_path / "broken"), "--out", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err
    assert "broken/metrics.jsonl line 3" in err and len(err.strip().splitlines()) == 1
    write_run(tmp_path / "writing", cfg, [{"env_steps": 0, "eval_return": 1.0}], tail='{"env_st')  # being written
    assert len(experiments.read_run(tmp_path / "writing")["returns"]) == 1
    (tmp_path / "ok" / "config.json").write_text("{not json")
    assert experiments.main(["plot", str(tmp_path / "ok"), "--out", str(tmp_path / "c.png")]) == 2
    assert "ok/config.json is not a c2rl config" in capsys.readouterr().err
    assert experiments.main(["similarity", "--updates", "0"]) == 2
    assert "--updates must be >= 1" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert experiments.main(["sweep", "--tasks", "reacher_easy", "--logdir", str(tmp_path / "file"), "--preset", "tiny"]) == 2
    assert "is a file" in capsys.readouterr().err


def test_analyze_a_truncated_episode_is_one_line(tmp_path, capsys):
    cfg = tiny_cfg(tmp_path, steps=300, prefill=1000)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    episode = rundir.episode_files(Path(logdir) / "episodes")[-1][1]
    episode.write_bytes(episode.read_bytes()[:100])
    assert experiments.main(["analyze", logdir]) == 2
    err = capsys.readouterr().err
    assert f"episode {episode.name} is unreadable" in err and len(err.strip().splitlines()) == 1


def test_summary_and_curves_leave_out_unfinished_runs_and_say_so(tmp_path):
    for seed, last in ((0, 2000), (1, 2000), (2, 600)):
        write_run(tmp_path / f"s{seed}", {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": seed, "steps": 2000},
                  [{"env_steps": s, "eval_return": float(seed)} for s in range(0, last + 1, 200)])
    dirs = sorted(tmp_path.iterdir())
    table = experiments.summary_table(dirs)
    assert "| reacher_easy | standard | c2rl | 1.5 | 2 | 2000 |" in table  # the two finished seeds
    assert "unfinished: s2 (600 of 2000 env steps)" in table
    assert sorted(experiments.run_groups([str(d) for d in dirs])) == [("reacher_easy", "c2rl β=1.5"),
                                                                      ("reacher_easy", "c2rl β=1.5 unfinished")]


def test_curves_named_by_hand_pool_their_seeds_finished_or_not_to_where_all_reach(tmp_path):
    """--names is the reader's own grouping: runs that share a name are seeds of one curve even when
    one has not finished (a lost run's record beside finished seeds), drawn to the last step all have."""
    for seed, last in ((0, 2000), (1, 2000), (2, 600)):
        write_run(tmp_path / f"s{seed}", {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": seed, "steps": 2000},
                  [{"env_steps": s, "eval_return": float(seed)} for s in range(0, last + 1, 200)])
    dirs = [str(d) for d in sorted(tmp_path.iterdir())]
    groups = experiments.run_groups(dirs, names=["C2RL"] * 3)
    assert list(groups) == [("reacher_easy", "C2RL")] and len(groups[("reacher_easy", "C2RL")]) == 3
    steps, mean, _ = experiments.mean_std_curve(groups[("reacher_easy", "C2RL")])
    assert steps[-1] == 600 and np.allclose(mean, 1.0)


def test_sweep_with_a_bad_seed_exits_2_and_writes_nothing(tmp_path, capsys):
    assert experiments.main(["sweep", "--tasks", "reacher_easy", "--seeds", "0", "-1",
                             "--logdir", str(tmp_path / "root"), "--preset", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "--seed must be" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "root").exists()


UNWRITABLE = "/proc/c2rl-test-out"  # /proc refuses a new file, even to root


def test_every_output_path_is_proved_writable_before_the_work_starts(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    write_run(run, {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": 0, "steps": 200},
              [{"env_steps": s, "eval_return": 1.0} for s in (0, 200)])

    def never(*a, **k):
        raise AssertionError("the work started before its output was checked")
    monkeypatch.setattr(experiments, "encode_episodes", never)
    monkeypatch.setattr(c2rl.DMCEnv, "from_config", never)
    monkeypatch.setattr(experiments, "summary_text", never)
    for argv in (["plot", str(run), "--out", f"{UNWRITABLE}.png"],
                 ["summary", str(run), "--out", f"{UNWRITABLE}.md"],
                 ["analyze", str(run), "--out", f"{UNWRITABLE}.png"],
                 ["similarity", "--preset", "tiny", "--out", f"{UNWRITABLE}.png"],
                 ["similarity", "--preset", "tiny", "--out", str(tmp_path / "missing" / "s.png")]):
        assert experiments.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and argv[-1] in err and "Traceback" not in err, err
    monkeypatch.setattr(natural_bg, "load_source", never)  # the background preview's strip
    for out in (f"{UNWRITABLE}.png", str(tmp_path)):
        assert natural_bg.main(["--task", "reacher_easy", "--out", out]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and out in err, err
    (tmp_path / "root" / "summary.md").mkdir(parents=True)  # a sweep's outputs: before any run starts
    for root in (tmp_path / "root", Path(UNWRITABLE)):
        assert experiments.main(["sweep", "--tasks", "reacher_easy", "--logdir", str(root), "--preset", "tiny"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"--logdir {root}" in err, err
    assert sorted(p.name for p in (tmp_path / "root").iterdir()) == ["summary.md"]  # nothing created


def test_experiment_numbers_out_of_range_are_one_line_naming_the_flag(tmp_path, capsys):
    run = tmp_path / "run"
    write_run(run, {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": 0, "steps": 200},
              [{"env_steps": s, "eval_return": 1.0} for s in (0, 200)])
    for argv, flag in ((["baseline", str(run), "--seed", "-1"], "--seed"),
                       (["similarity", "--preset", "tiny", "--seed", "-1"], "--seed"),
                       (["similarity", "--preset", "tiny", "--episodes", str(10 ** 12)], "--episodes"),
                       (["sweep", "--tasks", "reacher_easy", "--parallel", "0", "--logdir", str(tmp_path / "s")],
                        "--parallel")):
        assert experiments.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and flag in err, err
    assert not (tmp_path / "s").exists()


def test_sweep_ctrl_c_stops_its_running_run_at_a_checkpoint_and_starts_no_other(tmp_path):
    argv = [sys.executable, str(HERE / "experiments.py"), "sweep", "--tasks", "reacher_easy", "--seeds", "0", "1",
            "--logdir", str(tmp_path), "--preset", "tiny", "--steps", "100000", "--threads", "1"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # SIGINT reaches the sweep alone, not its runs
    first, second = tmp_path / "reacher_easy__c2rl__beta1.5__seed0", tmp_path / "reacher_easy__c2rl__beta1.5__seed1"
    try:
        deadline = time.time() + 120
        while not (first / "metrics.jsonl").exists() and time.time() < deadline:
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:  # a sweep that did not stop takes its runs with it
        if proc.poll() is None:
            subprocess.run(["pkill", "-KILL", "-f", str(tmp_path)])
    assert proc.returncode == 130 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "1 running run(s) stopped" in err
    assert experiments.run_status(first) == "interrupted" and not second.exists()
    assert "c2rl: interrupted by SIGINT" in (tmp_path / "logs" / f"{first.name}.log").read_text()


def test_offline_similarity_with_preset_auto_is_the_cpu_preset():
    r = experiments.similarity_experiment("cartpole_swingup", episodes=2, updates=1, seed=0, preset="auto", quiet=True)
    assert math.isfinite(r["c2rl"]["positive"]["mean"])


@pytest.mark.parametrize("bad", [["--tasks", "nosuch_task"], ["--tasks", "reacher_easy", "--bta", "1"],
                                 ["--tasks", "reacher_easy", "--batch-size", "0"]])
def test_sweep_with_bad_input_exits_2_and_writes_nothing(bad, tmp_path, capsys):
    assert experiments.main(["sweep", *bad, "--logdir", str(tmp_path / "root"), "--preset", "tiny"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "experiments: error" in err
    assert not (tmp_path / "root").exists()


def test_publish_copies_the_rows_a_checkpoint_covers_and_never_shortens_a_record(tmp_path, capsys):
    """experiments.py publish: config.json, run.json and the rows of metrics.jsonl that the run's
    latest checkpoint covers, nothing else of the run. Rows written after it are left out: a stop
    sets them aside and the resumed run writes them again (the same learning, other timings), so a
    published row is one the run can never rewrite. A published record that is not a prefix of the
    run's covered rows (a restarted run of the same name) is refused with nothing written."""
    def lines(rows):
        return "".join(json.dumps(r) + "\n" for r in rows)

    def checkpoint(d, covered):  # the counters RunDir.checkpoint records beside the run's state
        data = lines(covered).encode()
        rows, last = rundir.rows_and_last(data)
        counters = {"env_steps": 0, "metrics_bytes": len(data), "metrics_rows": rows, "metrics_last": last}
        torch.save({"config": {"task": "cartpole_swingup"}, "agent": {}, "counters": counters},
                   d / "checkpoints" / "latest.pt")

    def make_run(root, rows, covered, partial=""):
        d = root / "cartpole_swingup__c2rl__beta1.5__seed0"
        for sub in ("checkpoints", "episodes", "videos"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        (d / "episodes" / "000000-500.npz").write_bytes(b"frames")
        (d / "metrics.after_checkpoint.jsonl").write_text('{"env_steps": 9}\n')
        (d / "config.json").write_text(json.dumps({"task": "cartpole_swingup", "method": "c2rl", "steps": 500000}))
        (d / "run.json").write_text(json.dumps({"runs": [{"env_steps": 0, "commit": "e116968"}]}))
        (d / "metrics.jsonl").write_text(lines(rows) + partial)
        checkpoint(d, covered)
        return d
    rows = [{"env_steps": 0, "eval_return": 50.0}, {"env_steps": 1000, "train_return": 60.0, "collect_s": 5.7}]
    run, docs = make_run(tmp_path / "study", rows, rows, '{"env_steps": 2000, "eval_ret'), tmp_path / "docs"
    assert experiments.main(["publish", str(run), "--to", str(docs)]) == 0
    out = docs / run.name
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "metrics.jsonl", "run.json"]
    assert (out / "config.json").read_bytes() == (run / "config.json").read_bytes()
    assert (out / "run.json").read_bytes() == (run / "run.json").read_bytes()
    assert (out / "metrics.jsonl").read_text() == lines(rows)  # the row being written is left out
    assert "2 rows" in capsys.readouterr().out

    # the run goes on: its row ends and another is written, which no checkpoint covers yet
    after = {"env_steps": 3000, "train_return": 70.0, "collect_s": 9.1}
    with open(run / "metrics.jsonl", "a") as f:
        f.write('urn": 70.0}\n' + lines([after]))
    covered = rows + [{"env_steps": 2000, "eval_return": 70.0}]
    checkpoint(run, covered)
    assert experiments.main(["publish", str(run), "--to", str(docs)]) == 0
    assert (out / "metrics.jsonl").read_text() == lines(covered)

    # stopped before the next checkpoint, resumed: the row is written again with its own timing
    redone = [{**after, "collect_s": 9.4}, {"env_steps": 4000, "train_return": 72.0}]
    (run / "metrics.jsonl").write_text(lines(covered + redone))
    checkpoint(run, covered + redone)
    assert experiments.main(["publish", str(run), "--to", str(docs)]) == 0
    assert (out / "metrics.jsonl").read_text() == lines(covered + redone)
    published = {p.name: p.read_bytes() for p in out.iterdir()}

    # a run of the same name started anew elsewhere: its rows would replace a longer record
    restarted = make_run(tmp_path / "fresh", rows[:1], rows[:1])
    other = make_run(tmp_path / "other" / "x", rows, rows).rename(tmp_path / "other" / "reacher_easy__c2rl__beta1.5__seed0")
    capsys.readouterr()
    assert experiments.main(["publish", str(other), str(restarted), "--to", str(docs)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("experiments: error:") and len(err.strip().splitlines()) == 1 and "prefix" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == published
    assert not (docs / other.name).exists()  # checked before anything is written
    assert experiments.main(["publish", str(run), "--to", str(run.parent)]) == 2  # onto itself

    # a checkpoint of an older version records the byte count alone
    ckpt = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    ckpt["counters"] = {"env_steps": 0, "metrics_bytes": ckpt["counters"]["metrics_bytes"]}
    torch.save(ckpt, run / "checkpoints" / "latest.pt")
    assert experiments.main(["publish", str(run), "--to", str(docs)]) == 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == published

    # rows that are not the ones the checkpoint covers (edited, or another run's checkpoint)
    (run / "metrics.jsonl").write_text(lines(covered + [{"env_steps": 3000}] + redone[1:]))
    assert experiments.main(["publish", str(run), "--to", str(docs)]) == 2
    assert "checkpoint" in capsys.readouterr().err
    (run / "checkpoints" / "latest.pt").unlink()  # no checkpoint: no row is settled yet
    assert experiments.main(["publish", str(run), "--to", str(docs)]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == published


def test_experiments_plot_groups_seeds_into_mean_and_std(tmp_path):
    for seed, offset in ((0, 0.0), (1, 10.0)):
        d = tmp_path / f"s{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": seed}))
        (d / "metrics.jsonl").write_text("".join(json.dumps({"env_steps": s, "eval_return": s / 100 + offset}) + "\n"
                                                 for s in (0, 1000, 2000)))
    runs = [experiments.read_run(tmp_path / "s0"), experiments.read_run(tmp_path / "s1")]
    steps, mean, std = experiments.mean_std_curve(runs)
    np.testing.assert_allclose(steps, [0, 1000, 2000])
    np.testing.assert_allclose(mean, [5, 15, 25])
    np.testing.assert_allclose(std, [5, 5, 5])  # the population std of (0, 10) and its shifts
    out = tmp_path / "curves.png"
    assert experiments.main(["plot", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_experiments_plot_draws_any_logged_metric(tmp_path, capsys):
    for seed in (0, 1):
        d = tmp_path / f"s{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": seed}))
        rows = [{"env_steps": 0, "eval_return": 1.0}] + [{"env_steps": s, "loss_actor": 0.0, "actor_abs_mode": seed + s / 1000}
                                                         for s in (1000, 2000)]
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    runs = [experiments.read_run(tmp_path / f"s{s}", ["actor_abs_mode"]) for s in (0, 1)]
    steps, mean, std = experiments.mean_std_curve(runs, "actor_abs_mode")
    np.testing.assert_allclose(steps, [1000, 2000])  # the training rows, not the evaluations
    np.testing.assert_allclose(mean, [1.5, 2.5])
    np.testing.assert_allclose(std, [0.5, 0.5])
    out = tmp_path / "actor.png"
    argv = ["plot", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(out)]
    assert experiments.main([*argv, "--metric", "actor_abs_mode", "eval_return"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    assert experiments.main([*argv, "--metric", "no_such_column"]) == 2
    assert "no rows of no_such_column" in capsys.readouterr().err


def test_experiments_names_group_runs_into_curves(tmp_path):
    dirs = []
    for i, seed in enumerate((0, 1, 0)):
        d = tmp_path / f"r{i}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": seed}))
        (d / "metrics.jsonl").write_text(json.dumps({"env_steps": 0, "eval_return": float(i)}) + "\n")
        dirs.append(str(d))
    assert {k: len(v) for k, v in experiments.run_groups(dirs).items()} == {("reacher_easy", "c2rl β=1.5"): 3}
    named = experiments.run_groups(dirs, ["new", "new", "old"])
    assert {k: len(v) for k, v in named.items()} == {("reacher_easy", "new"): 2, ("reacher_easy", "old"): 1}
    with pytest.raises(ValueError, match="3 run directories"):
        experiments.run_groups(dirs, ["one"])


@given(st.integers(0, 2**31 - 1), st.floats(0.01, 100))
def test_eq15_cosine_similarity_matches_the_formula_and_ignores_scale(seed, scale):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(5, 7)), rng.normal(size=(5, 7))
    s = experiments.cosine(a, b)
    oracle = [float(x @ y / (np.linalg.norm(x) * np.linalg.norm(y))) for x, y in zip(a, b)]
    np.testing.assert_allclose(s, oracle, rtol=1e-9)
    np.testing.assert_allclose(experiments.cosine(scale * a, b), s, rtol=1e-7)
    assert (np.abs(s) <= 1 + 1e-12).all()
    np.testing.assert_allclose(experiments.cosine(a, a), 1.0)


def test_eq15_pairs_are_drawn_by_the_dscl_division():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(60, 4))
    bins, ids = rng.integers(0, 3, 60), np.repeat(np.arange(6), 10)
    z[:, 0] = bins * 100.0 + ids  # the first coordinate encodes (bin, episode)
    sims = experiments.pair_similarities(z, bins, ids, np.random.default_rng(1), pairs=500)
    assert len(sims["positive"]) == len(sims["negative"]) == 500
    i, j = np.random.default_rng(1).integers(60, size=(2, 10000))
    keep = np.flatnonzero((bins[i] == bins[j]) & (ids[i] != ids[j]))[:500]
    np.testing.assert_allclose(sims["positive"], experiments.cosine(z[i[keep]], z[j[keep]]))


def test_analyze_a_tiny_run_gives_finite_similarities_for_both_pair_kinds(tmp_path):
    cfg = tiny_cfg(tmp_path, task="cartpole_swingup")  # dense rewards: many bins
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    r = experiments.analyze(Path(logdir), tmp_path / "sim.png")
    for kind in ("positive", "negative"):
        assert r[kind]["pairs"] > 0 and math.isfinite(r[kind]["mean"]) and math.isfinite(r[kind]["std"])
    assert (tmp_path / "sim.png").exists()


def test_experiments_curve_of_seeds_evaluated_at_different_steps_and_the_summary_table(tmp_path):
    rows = {0: [(0, 0.0), (1000, 10.0), (2000, 20.0), (3000, 30.0)], 1: [(0, 10.0), (1500, 40.0), (2500, 10.0)]}
    for seed, evals in rows.items():
        d = tmp_path / f"s{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"task": "cartpole_swingup", "method": "c2rl", "beta": 1.5, "seed": seed}))
        (d / "metrics.jsonl").write_text("".join(json.dumps({"env_steps": s, "eval_return": r}) + "\n" for s, r in evals))
    runs = [experiments.read_run(tmp_path / f"s{s}") for s in (0, 1)]
    steps, mean, std = experiments.mean_std_curve(runs)
    np.testing.assert_allclose(steps, [0, 1000, 1500, 2000, 2500])  # up to the shorter run's end
    seed1_at_1000 = 10 + 30 * 1000 / 1500  # linear interpolation between (0, 10) and (1500, 40)
    np.testing.assert_allclose(mean[1], (10 + seed1_at_1000) / 2)
    np.testing.assert_allclose(std[1], abs(10 - seed1_at_1000) / 2)
    table = experiments.summary_table([tmp_path / "s0", tmp_path / "s1"])
    row = [line for line in table.splitlines() if "cartpole_swingup" in line][0]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[4:6] == ["2", "2500"]
    assert cells[6] == "20.0 ± 0.0"  # score, the mean of the last three: (10+20+30)/3 and (10+40+10)/3
    assert cells[7] == "[20.0, 20.0]"  # its 95% t-interval: the seeds agree
    assert cells[8] == "35.0 ± 5.0"  # best: 30 and 40
    assert cells[9] == "20.0 ± 10.0"  # final: 30 and 10


def test_a_group_of_one_seed_shows_its_value_alone_never_a_spread_of_zero(tmp_path):
    """One seed has no spread over seeds: its cells give the value alone ("± 0.0" would read as
    seeds that agree), in the summary, the evidence and the horizon tables."""
    d = tmp_path / "cartpole_swingup__c2rl__beta1.5__seed0"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"task": "cartpole_swingup", "method": "c2rl", "beta": 1.5,
                                               "seed": 0, "steps": 2000}))
    (d / "metrics.jsonl").write_text("".join(json.dumps({"env_steps": s, "eval_return": r}) + "\n"
                                             for s, r in ((0, 10.0), (1000, 20.0), (2000, 60.0))))
    tables = [experiments.summary_table([d]), experiments.evidence_table([d]),
              experiments.horizon_table([d], [2000])]
    for table in tables:
        row = [c.strip() for c in [line for line in table.splitlines() if "cartpole_swingup" in line][0].split("|")]
        assert "30.0" in row and not any(c.endswith("± 0.0") for c in row), row  # score: (10 + 20 + 60) / 3


def test_baseline_plays_the_runs_own_evaluation_episodes(tmp_path, monkeypatch, capsys):
    # an agent that evaluates with a constant action: the baseline of that action must reproduce its
    # evaluation returns, evaluation by evaluation (same seeds, same episodes, same initial states)
    real = c2rl.Agent.act
    monkeypatch.setattr(c2rl.Agent, "act", lambda self, obs, state, explore, noise, draws=None: (
        torch.tensor([[-1.0, 0.5]]).expand(len(obs), 2), state) if draws is not None else real(self, obs, state, explore, noise))
    cfg = tiny_cfg(tmp_path, task="reacher_easy", steps=300, eval_every=100, prefill=1000, eval_episodes=2)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    evals = [r["eval_return"] for r in read_metrics(logdir) if "eval_return" in r]
    steps, run_returns, policy_returns = experiments.baseline(Path(logdir), [-1, 0.5])["eval_return"]
    assert len(evals) == 4 and len(set(evals)) > 1  # the targets differ from evaluation to evaluation
    np.testing.assert_allclose(run_returns, evals)
    np.testing.assert_allclose(policy_returns, evals, rtol=1e-5)
    assert not np.allclose(experiments.baseline(Path(logdir), [1, 1])["eval_return"][2], evals)
    random = experiments.baseline(Path(logdir))["eval_return"][2]
    assert random.shape == (4,) and np.all(np.isfinite(random))
    np.testing.assert_array_equal(experiments.random_curves([Path(logdir)])[Path(logdir)], random)
    assert experiments.main(["baseline", logdir, "--action", "-1", "0.5"]) == 0
    assert "beside --action -1 0.5 on the same episodes" in capsys.readouterr().out
    for bad in (["-1"], ["2", "0"], ["nan", "nan"]):
        assert experiments.main(["baseline", logdir, "--action", *bad]) == 2
        err = capsys.readouterr().err
        assert "--action" in err and len(err.strip().splitlines()) == 1


def test_summary_and_baseline_on_odd_runs_say_what_is_wrong_in_one_line(tmp_path, capsys):
    write_run(tmp_path / "nobeta", {"task": "reacher_easy", "method": "c2rl", "seed": 0, "steps": 100},
              [{"env_steps": s, "eval_return": 1.0} for s in (0, 100)])
    assert experiments.group_key(experiments.read_run(tmp_path / "nobeta")["config"]) == ("reacher_easy", "c2rl", 1.5)
    write_run(tmp_path / "noeval", {"task": "reacher_easy", "method": "c2rl", "seed": 0, "steps": 300},
              [{"env_steps": 300, "train_return": 1.0}])
    assert "noeval (300 of 300 env steps, no evaluation yet)" in experiments.summary_table(
        [tmp_path / "nobeta", tmp_path / "noeval"])
    assert experiments.main(["baseline", str(tmp_path / "noeval")]) == 2
    assert "has no evaluation yet" in capsys.readouterr().err
    for name, row, says in (("nosteps", {"eval_return": 1.0}, "line 2: no env_steps"),
                            ("text", {"env_steps": 5, "eval_return": "high"}, "line 2: eval_return is 'high', not a number"),
                            ("list", [1, 2], "line 2: not a JSON object")):
        write_run(tmp_path / name, {"task": "reacher_easy", "method": "cvrl", "seed": 0}, [{"env_steps": 0, "eval_return": 1.0}, row])
        assert experiments.main(["summary", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip()
        assert says in err and str(tmp_path / name / "metrics.jsonl") in err and len(err.splitlines()) == 1
    for flags, says in ((["--horizons", "0"], "--horizons must be env steps >= 1"),
                        (["--profile", str(tmp_path / "p.png")], "needs finished runs of two or more tasks"),
                        (["--profile", str(tmp_path / "no" / "p.png"), "--out", str(tmp_path / "s.md")], "does not exist")):
        assert experiments.main(["summary", str(tmp_path / "nobeta"), *flags]) == 2
        err = capsys.readouterr().err.strip()
        assert says in err and len(err.splitlines()) == 1 and not (tmp_path / "s.md").exists()


def test_costs_are_the_phase_timings_of_a_runs_rows_per_5k_env_steps(tmp_path, capsys):
    rows = [{"env_steps": 0, "eval_return": 1.0, "eval_s": 30.0, "wall_s": 30.0},
            *[{"env_steps": s, "train_return": 0.0, "collect_s": 4.0} for s in (1000, 2000, 3000, 4000, 5000)],
            *[{"env_steps": s, "loss_model": 1.0, "updates": 70, "train_s": 35.0} for s in (5000, 6000)],
            {"env_steps": 10000, "eval_return": 2.0, "eval_s": 10.0, "wall_s": 200.0}]
    write_run(tmp_path / "r", {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": 0, "steps": 10000,
                               "action_repeat": 4}, rows)
    c = experiments.costs(tmp_path / "r")
    assert c["train_s"] == pytest.approx(35.0) and c["updates"] == pytest.approx(70)  # 70 s over 10k env steps
    assert c["eval_s"] == pytest.approx(20.0) and c["collect_s"] == pytest.approx(10.0)
    assert c["acting_steps"] == 1250 and c["wall_s"] == 200.0
    table = experiments.costs_table([tmp_path / "r"])
    assert "| r | 10000 | 35.0 (70 updates) | 20.0 (1.00 evaluations) | 10.0 (1250 acting steps) | 54% / 31% / 15% | 0.500 | 0.500 | 3.3 |" in table
    # a phase that held a pause (a stopped process): the run's seconds per update count it, the median phase does not
    paused = [*rows[:-1], {"env_steps": 7000, "loss_model": 1.0, "updates": 70, "train_s": 350.0}, rows[-1]]
    write_run(tmp_path / "paused", {"task": "reacher_easy", "method": "c2rl", "seed": 0, "steps": 10000}, paused)
    assert experiments.costs(tmp_path / "paused")["update_median_s"] == pytest.approx(0.5)
    assert "| 2.000 | 0.500 |" in experiments.costs_table([tmp_path / "paused"])
    write_run(tmp_path / "old", {"task": "reacher_easy", "method": "c2rl", "seed": 0}, [{"env_steps": 0, "eval_return": 1.0}])
    assert experiments.costs(tmp_path / "old") == {} and "no phase timings" in experiments.costs_table([tmp_path / "old"])
    assert experiments.main(["costs", str(tmp_path / "r")]) == 0 and table in capsys.readouterr().out


def test_agree_tells_a_run_repeated_exactly_from_one_that_parts_and_names_where(tmp_path, capsys):
    """experiments.py agree A B: two records of one run agree in a row where every value but the
    clock readings (experiments.CLOCK) is equal; it counts the rows that agree from the first on,
    names the first that does not and the values that differ there, and exits 0 when every row
    compared agrees, 1 when one does not (as cmp does). Rows past the shorter record are not
    compared: a run repeated exactly and still running agrees with the longer record it repeats."""
    config = {"task": "cartpole_swingup", "method": "cvrl", "seed": 2, "steps": 500000}
    rows = [{"env_steps": 0, "eval_return": 41.249092, "eval_return_train": 59.037781, "eval_s": 9.75, "wall_s": 10.67},
            {"env_steps": 1000, "train_return": 152.307083, "action_std": 0.545003, "collect_s": 0.38},
            {"env_steps": 5000, "loss_model": 10.709564, "kl": 1.651006, "fps": 71.97, "updates": 70, "train_s": 56.71}]
    write_run(tmp_path / "lost", config, rows)
    other_clock = [{k: v * 1.5 if k in experiments.CLOCK else v for k, v in r.items()} for r in rows]
    write_run(tmp_path / "anew", config, other_clock[:2])  # shorter, every timing another
    assert experiments.agreement(tmp_path / "lost", tmp_path / "anew") == {
        "compared": 2, "agree": 2, "env_steps": 1000, "first_difference": None}
    assert experiments.main(["agree", str(tmp_path / "lost"), str(tmp_path / "anew")]) == 0
    assert "agree in all 2 rows compared (to 1000 env steps)" in capsys.readouterr().out

    parted = [*other_clock[:2], {**other_clock[2], "loss_model": 10.709565, "kl": 1.651006}]
    write_run(tmp_path / "elsewhere", config, parted)  # the seventh significant figure of one loss
    assert experiments.agreement(tmp_path / "lost", tmp_path / "elsewhere") == {
        "compared": 3, "agree": 2, "env_steps": 1000,
        "first_difference": {"row": 3, "env_steps": 5000, "fields": {"loss_model": (10.709564, 10.709565)}}}
    assert experiments.main(["agree", str(tmp_path / "lost"), str(tmp_path / "elsewhere")]) == 1
    out = capsys.readouterr().out
    assert "agree in rows 1-2 (to 1000 env steps)" in out and "row 3 (5000 env steps)" in out
    assert "loss_model 10.709564 vs 10.709565" in out

    missing = [{k: v for k, v in rows[0].items() if k != "eval_return_train"}]  # a value one of them lacks
    write_run(tmp_path / "older", config, missing)
    first = experiments.agreement(tmp_path / "lost", tmp_path / "older")["first_difference"]
    assert first == {"row": 1, "env_steps": 0, "fields": {"eval_return_train": (59.037781, None)}}
    assert experiments.main(["agree", str(tmp_path / "lost"), str(tmp_path / "older")]) == 1
    assert "agree in no row" in capsys.readouterr().out

    assert experiments.main(["agree", str(tmp_path / "lost"), str(tmp_path / "nosuch")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a c2rl run directory" in err


def test_a_runs_rows_carry_each_phases_seconds(tmp_path):
    cfg = tiny_cfg(tmp_path, steps=300)
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    rows = read_metrics(logdir)
    assert all(r["collect_s"] > 0 for r in rows if "train_return" in r)
    assert all(r["train_s"] > 0 and r["updates"] == cfg.train_steps for r in rows if "loss_model" in r)
    assert all(r["eval_s"] > 0 for r in rows if "eval_return" in r)
    c = experiments.costs(Path(logdir))
    assert c["updates"] == pytest.approx(sum(r.get("updates", 0) for r in rows) * 5000 / 300)


def test_summary_interval_of_the_mean_score_and_the_table_of_runs(tmp_path, capsys):
    from scipy import stats
    scores = [10.0, 13.0, 22.0]
    for seed, v in enumerate(scores):
        rows = [{"env_steps": s, "eval_return": v, "wall_s": 60.0 * (seed + 1) * s / 2000} for s in (0, 1000, 2000)]
        write_run(tmp_path / f"s{seed}", {"task": "reacher_easy", "method": "cvrl", "beta": 1.5, "seed": seed,
                                          "steps": 2000}, rows)
        starts = [{"env_steps": 0, "cpu": "CPU A", "threads": 1, "precision": "bf16"},
                  {"env_steps": 1000, "cpu": "CPU A" if seed else "CPU B", "threads": 1, "precision": "bf16"}]
        (tmp_path / f"s{seed}" / "run.json").write_text(json.dumps({"runs": starts}))
    dirs = sorted(tmp_path.iterdir())
    low, high = stats.t.interval(0.95, len(scores) - 1, np.mean(scores), stats.sem(scores))
    row = [line for line in experiments.summary_table(dirs).splitlines() if "reacher_easy" in line][0]
    assert f"| 15.0 ± {np.std(scores):.1f} | [{low:.1f}, {high:.1f}] |" in row
    runs = experiments.runs_table(dirs).splitlines()
    assert runs[2] == "| reacher_easy | standard | cvrl | - | 0 | 2000 | 10.0 | 10.0 | - | - | 1.0 | CPU A, CPU B; 1 thread; bf16 |"  # in the order of its starts
    assert runs[3].endswith("| 2.0 | CPU A; 1 thread; bf16 |")  # wall time in minutes, from the last row
    assert experiments.main(["summary", *map(str, dirs), "--out", str(tmp_path / "summary.md")]) == 0
    text = (tmp_path / "summary.md").read_text()
    assert experiments.summary_table(dirs) in text and experiments.runs_table(dirs) in text
    assert text.strip() in capsys.readouterr().out


def test_a_sweep_names_each_run_once_and_a_run_taken_by_another_process_is_not_a_failure(tmp_path, monkeypatch):
    names = [spec["name"] for spec in experiments.grid(["reacher_easy", "reacher_easy"], ["c2rl"], [1.5, 1.5], [0, 0, 1])]
    assert names == ["reacher_easy__c2rl__beta1.5__seed0", "reacher_easy__c2rl__beta1.5__seed1"]
    import fcntl
    spec = experiments.grid(["reacher_easy"], ["c2rl"], [1.5], [0])[0]
    run = tmp_path / spec["name"]
    run.mkdir()
    held = open(run / ".lock", "a+")  # another process's run: it took the lock first
    monkeypatch.setattr(experiments, "run_status", lambda d, steps=None: "new")  # free when this launch looked ...

    def refused(cmd, log, children=None):  # ... taken before this launch's c2rl.py started: it is refused
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        monkeypatch.undo()
        return 2
    monkeypatch.setattr(experiments, "run_one", refused)
    assert experiments.launch(spec, tmp_path, [], str(tmp_path / "log")) == "running"
    held.close()
    monkeypatch.setattr(experiments, "run_one", lambda cmd, log, children=None: 2)  # refused for a reason of its own
    assert experiments.launch(spec, tmp_path, [], str(tmp_path / "log")) == 2


def test_summary_says_where_the_runs_recorded_versions_differ(tmp_path, capsys):
    versions = {"a": [{"mujoco": "4.0.1", "numpy": "2.4.6"}], "b": [{"mujoco": "4.0.1", "numpy": "2.4.6"}],
                "c": [{"mujoco": "4.0.1", "numpy": "2.4.6"}, {"mujoco": "4.1.0", "numpy": "2.4.6"}],
                "old": [{"numpy": "2.4.6"}]}  # an older run.json: no mujoco recorded, left out of that comparison
    for name, starts in versions.items():
        write_run(tmp_path / name, {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": 0, "steps": 1000},
                  [{"env_steps": s, "eval_return": 1.0} for s in (0, 1000)])
        (tmp_path / name / "run.json").write_text(json.dumps({"runs": [{"env_steps": 0, **v} for v in starts]}))
    dirs = sorted(tmp_path.iterdir())
    note = experiments.versions_note(dirs)
    assert note.splitlines()[1:] == ["- mujoco: 4.0.1 (a, b, c); 4.1.0 (c)"]  # numpy is the same everywhere
    assert experiments.versions_note(dirs[:2]) == "" and experiments.versions_note([dirs[0], dirs[3]]) == ""
    assert experiments.main(["summary", *map(str, dirs), "--out", str(tmp_path / "summary.md")]) == 0
    assert note in (tmp_path / "summary.md").read_text()


def test_experiments_welch_interval_and_the_comparison_reading(tmp_path):
    from scipy import stats
    a, b = [10.0, 12.0, 14.0], [1.0, 2.0, 6.0]
    diff, low, high = experiments.welch_ci(a, b)
    t = stats.ttest_ind(a, b, equal_var=False)  # the same test, from its own implementation
    assert diff == pytest.approx(9.0)
    ci = t.confidence_interval(0.95)
    assert (low, high) == pytest.approx((ci.low, ci.high))
    for method, values in (("c2rl", a), ("cvrl", b)):
        for seed, v in enumerate(values):
            d = tmp_path / f"{method}{seed}"
            d.mkdir()
            (d / "config.json").write_text(json.dumps({"task": "reacher_easy", "method": method, "beta": 1.5,
                                                       "seed": seed, "background": "natural"}))
            (d / "metrics.jsonl").write_text("".join(json.dumps({"env_steps": s, "eval_return": v}) + "\n" for s in (0, 1, 2)))
    table = experiments.comparison_table(sorted(tmp_path.iterdir()))
    assert "| reacher_easy | natural | 1.5 | 3, 3 | 9.0 |" in table and ("C2RL ahead" if low > 0 else "not distinguishable") in table


def test_c2rl_minus_cvrl_is_one_row_per_beta_never_betas_pooled(tmp_path):
    """A β sweep beside CVRL (the README's sweep command): each β is compared with CVRL on its own,
    in the final table and at each horizon; pooling β = 0 (≈ 0) with β = 1.5 (≈ 100) would read
    about 0 against CVRL's 50."""
    runs = {("c2rl", 0.0): [0.0, 1.0, 2.0], ("c2rl", 1.5): [100.0, 101.0, 103.0], ("cvrl", None): [50.0, 52.0, 53.0]}
    for (method, beta), values in runs.items():
        for seed, v in enumerate(values):
            cfg = {"task": "walker_walk", "method": method, "seed": seed, "steps": 200, **({"beta": beta} if beta is not None else {})}
            write_run(tmp_path / f"{method}{beta}_{seed}", cfg, [{"env_steps": s, "eval_return": v} for s in (0, 100, 200)])
    dirs = sorted(tmp_path.iterdir())
    cvrl = runs[("cvrl", None)]
    for table, prefix in ((experiments.comparison_table(dirs), "| walker_walk | standard |"),
                          (experiments.horizon_table(dirs, [200]), "| walker_walk | standard | 200 |")):
        rows = [l for l in table.splitlines() if l.startswith(prefix) and "3, 3" in l]
        assert len(rows) == 2, table
        for beta in (0.0, 1.5):
            row = next(l for l in rows if l.startswith(f"{prefix} {beta:g} | 3, 3 |"))
            assert experiments.difference_cells(runs[("c2rl", beta)], cvrl) in row


def test_horizon_table_takes_each_run_as_it_stood_at_each_horizon(tmp_path):
    # evaluations every 100 env steps; C2RL seed 2 is still running at 250 (it has no evaluation at 300)
    curves = {("c2rl", 0): [0, 10, 20, 30], ("c2rl", 1): [0, 20, 40, 50], ("c2rl", 2): [5, 15, 25],
              ("cvrl", 0): [0, 5, 10, 15], ("cvrl", 1): [0, 10, 15, 20]}
    for (method, seed), returns in curves.items():
        rows = [{"env_steps": 100 * i, "eval_return": v, "eval_return_train": v + 3 * seed} for i, v in enumerate(returns)]
        write_run(tmp_path / f"{method}{seed}", {"task": "cartpole_swingup", "method": method, "beta": 1.5, "seed": seed,
                                                 "steps": 500, "background": "natural"}, rows + [{"env_steps": 100 * len(returns) - 50}])
    dirs = sorted(tmp_path.iterdir())
    lines = experiments.horizon_table(dirs, [200, 300]).splitlines()
    row = lambda h, method: [c.strip() for c in next(l for l in lines if f"| {h} | {method}" in l).strip("|").split("|")]
    at200 = [np.mean(c[:3]) for c in (curves[("c2rl", s)] for s in (0, 1, 2))]  # the last three up to 200
    eff200 = at200  # three evaluations up to 200: their mean is the score too
    assert row(200, "c2rl β=1.5")[4:6] == ["3", f"{np.mean(at200):.1f} ± {np.std(at200):.1f}"]
    assert row(200, "c2rl β=1.5")[7] == f"{np.mean(eff200):.1f} ± {np.std(eff200):.1f}"
    assert row(200, "c2rl β=1.5")[9] == f"3.0 ± {np.std([0, 3, 6]):.1f}"  # training videos up to 200 too
    at300 = [np.mean(curves[("c2rl", s)][1:]) for s in (0, 1)]  # seed 2 has not reached 300: left out
    eff300 = [np.mean(curves[("c2rl", s)]) for s in (0, 1)]  # data efficiency: every evaluation up to 300
    assert row(300, "c2rl β=1.5")[4:8] == ["2", f"{np.mean(at300):.1f} ± {np.std(at300):.1f}",
                                           "[{:.1f}, {:.1f}]".format(*experiments.mean_ci(at300)),
                                           f"{np.mean(eff300):.1f} ± {np.std(eff300):.1f}"]
    assert row(300, "c2rl β=1.5")[9] == "1.5 ± 1.5"  # training videos above held-out by 3 × seed
    cvrl300 = [np.mean(curves[("cvrl", s)][1:]) for s in (0, 1)]
    diff = next(l for l in lines if l.startswith("| cartpole_swingup | natural | 300 | 1.5 | 2, 2 |"))
    assert experiments.difference_cells(at300, cvrl300) in diff
    assert experiments.difference_cells(eff300, [np.mean(curves[("cvrl", s)]) for s in (0, 1)]) in diff
    assert not any("| 400 |" in l for l in experiments.horizon_table(dirs, [400]).splitlines())  # nobody there yet
    text = experiments.summary_text(dirs, [200, 300])  # no run finished: only the horizons' tables and the note
    assert experiments.horizon_table(dirs, [200, 300]) in text and "Left out, unfinished: c2rl0 (350 of 500" in text
    assert "score (last 3) | 95% CI | best |" not in text and text.count("| task |") == 2


def test_behaviour_table_says_what_each_run_did_window_by_window(tmp_path):
    # evaluations every 100 env steps to 600, a training phase's row between each two
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    modes, errors = [0.5, 0.97, 0.99, 0.96, 0.6, 0.4], [0.4, 0.2, 0.2, 0.1, 0.1, 0.1]
    held_out = [10.0, 20, 30, 40, 50, 60, 70]
    ahead = [0.0, 5, -5, 10, 10, 10, 10]  # the training videos' lead over the held-out video
    rows = []
    for i, v in enumerate(held_out):
        rows.append({"env_steps": 100 * i, "eval_return": v, "eval_return_train": v + ahead[i]})
        if i < len(modes):
            rows.append({"env_steps": 100 * i + 50, "actor_abs_mode": modes[i], "actor_saturated": modes[i] / 2,
                         "loss_reward": half_log_2pi + errors[i] / 2, "action_saturated": 0.1 * i})
    cfg = {"task": "cartpole_swingup", "method": "c2rl", "beta": 1.5, "seed": 0, "steps": 600, "background": "natural"}
    write_run(tmp_path / "left", cfg, rows)
    write_run(tmp_path / "stays", {**cfg, "seed": 1}, [{"env_steps": 0, "eval_return": 5.0},
              {"env_steps": 50, "actor_abs_mode": 0.9}, {"env_steps": 150, "actor_abs_mode": 0.99},
              {"env_steps": 300, "actor_abs_mode": 0.98}, {"env_steps": 350, "actor_abs_mode": 0.7},
              {"env_steps": 450, "actor_abs_mode": 0.95}])  # still running, at the edge again at its last row
    dirs = sorted(tmp_path.iterdir())
    random = {tmp_path / "left": 14.0 + np.arange(len(held_out))}  # evaluation by evaluation
    text = experiments.behaviour_table(dirs, [300, 600], random)
    cells = lambda run, window, text=text: [c.strip() for c in next(l for l in text.splitlines()
                                                                    if l.startswith(f"| {run} | {window} |")).strip("|").split("|")]
    first, second = cells("left", "0–300"), cells("left", "300–600")
    assert first[2:5] == ["0.50–0.99", "2 of 3", "0.25"]  # |tanh μ| range, rows at the edge, least saturated
    assert first[5] == f"{np.mean([0.0, 0.1, 0.2]):.2f}"  # collected actions beyond |a| > 0.99
    assert first[6] == f"{np.mean(errors[:3]):.3f}"  # 2 (loss_reward − ½ log 2π): the reward head's squared error
    assert first[7:] == ["+9.5 (1 of 4 below)", "+2.5 (1 of 4 behind)"]  # evaluations at 0, 100, 200, 300
    assert second[2:4] == ["0.40–0.96", "1 of 3"] and second[6] == "0.100"
    assert second[7:] == ["+41.0 (0 of 3 below)", "+10.0 (0 of 3 behind)"]  # 400, 500, 600 only
    assert "- left: at the edge (|tanh μ| ≥ 0.95) from 150 env steps; left it at 450 env steps and stayed below it to the last row (550)" in text
    assert cells("stays", "300–450 (so far)")[2:4] == ["0.70–0.95", "1 of 2"]  # a row at 300 is 0–300's
    assert cells("stays", "0–300")[7:] == ["-", "-"]  # no random actions played, no training videos evaluated
    assert "- stays: at the edge (|tanh μ| ≥ 0.95) from 150 env steps; on it at the last row (450 env steps: 0.95)" in text
    whole = experiments.behaviour_table(dirs, [], random)  # no horizons: the whole run (to its --steps) is one window
    assert cells("left", "0–600", whole)[3] == "3 of 6" and cells("stays", "0–450 (so far)", whole)[3] == "3 of 5"
    assert whole == experiments.behaviour_table(dirs, [600], random)
    write_run(tmp_path / "old", {**cfg, "seed": 2}, [{"env_steps": 0, "eval_return": 1.0}])
    assert "old" not in experiments.behaviour_table(sorted(tmp_path.iterdir()), [300])  # no training rows: no row
    assert experiments.behaviour_table(dirs, [300], random) in experiments.summary_text(dirs, [300], random)

def test_evidence_table_beside_random_actions_and_the_published_anchors(tmp_path, monkeypatch, capsys):
    for task, background in (("walker_walk", "standard"), ("reacher_easy", "natural")):
        for seed in (1, 0, 2):
            rows = [{"env_steps": s, "eval_return": 10.0 * seed + s / 100, "wall_s": 60.0 * (seed + 1) * s / 200}
                    for s in (0, 100, 200)]
            write_run(tmp_path / f"{task}{seed}", {"task": task, "method": "c2rl", "beta": 1.5, "seed": seed,
                                                   "steps": 200, "background": background}, rows)
    dirs = sorted(tmp_path.iterdir())

    played = []

    def fake_baseline(run_dir, action, seed, names):  # random actions: 1, 2, 4 + the run's seed on its 3 evaluations
        played.append(Path(run_dir).name)
        run_seed = json.loads((Path(run_dir) / "config.json").read_text())["seed"]
        return {"eval_return": (np.array([0, 100, 200]), None, np.array([1.0, 2, 4]) + run_seed)}
    monkeypatch.setattr(experiments, "baseline", fake_baseline)
    write_run(tmp_path / "later", {"task": "walker_walk", "method": "c2rl", "seed": 3, "steps": 200}, [{"env_steps": 0}])
    random = experiments.random_curves([*dirs, tmp_path / "later"])
    assert list(random) == dirs  # a run not evaluated yet is left out
    np.testing.assert_allclose(random[tmp_path / "walker_walk2"], [3.0, 4.0, 6.0])
    horizon = next(l for l in experiments.horizon_table(dirs, [100], random).splitlines() if l.startswith("| walker_walk"))
    assert horizon.endswith(f"| 2.5 ± {np.std([1.5, 2.5, 3.5]):.1f} |")  # random actions up to 100: (1+2)/2 + seed
    per_run = [l for l in experiments.runs_table(dirs, random).splitlines() if l.startswith("| walker_walk")]
    assert [l.split("|")[10].strip() for l in per_run] == [f"{(1 + 2 + 4) / 3 + s:.1f}" for s in (0, 1, 2)]  # each seed's own
    assert experiments.runs_table(dirs, random) in experiments.summary_text(dirs, [], random)
    lines = experiments.evidence_table(dirs, random).splitlines()
    walker = [c.strip() for c in next(l for l in lines if l.startswith("| walker_walk")).strip("|").split("|")]
    scores = [1.0, 11.0, 21.0]  # seeds 0, 1, 2: the mean of 10·seed + 0, 1, 2
    assert walker[3:5] == ["3", f"11.0 ± {np.std(scores):.1f}"]
    assert walker[6:] == ["1.0, 11.0, 21.0", "2.0", f"{7 / 3 + 1:.1f}", "137 ± 58", "277"]  # wall: 1, 2, 3 min
    assert next(l for l in lines if l.startswith("| reacher_easy")).endswith("| - | - |")  # anchors are standard-only
    assert experiments.main(["summary", *map(str, dirs), "--random"]) == 0
    assert "\n".join(lines) in capsys.readouterr().out
    write_run(tmp_path / "cvrl0", {"task": "walker_walk", "method": "cvrl", "seed": 0, "steps": 200},
              [{"env_steps": s, "eval_return": 5.0} for s in (0, 100)])  # seed 0's episodes, one evaluation fewer
    played.clear()
    both = experiments.random_curves([tmp_path / "cvrl0", tmp_path / "walker_walk0"])
    assert played == ["walker_walk0"]  # played once, on the longer run's evaluations ...
    np.testing.assert_array_equal(both[tmp_path / "cvrl0"], [1.0, 2.0])  # ... the shorter run's are their prefix
    walkers = [experiments.read_run(d) for d in [*dirs, tmp_path / "cvrl0"] if d.name.startswith(("walker", "cvrl"))]
    chance = experiments.random_beside(walkers)  # seed 0's episodes are the same for both methods: counted once
    assert sorted(c["curves"]["random"][1][0] for c in chance) == [1.0, 2.0, 3.0]
    assert experiments.main(["plot", *map(str, dirs), str(tmp_path / "cvrl0"), "--random", "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"


def test_iqm_and_its_stratified_bootstrap_interval(tmp_path):
    x = np.arange(18.0) ** 2
    assert experiments.iqm(x) == pytest.approx(np.sort(x)[4:14].mean())  # 18 runs: 4 cut from each end
    same_seeds = [np.full(3, v) for v in (0.1, 0.4, 0.9, 0.2, 0.6, 0.3)]  # seeds agree within every task ...
    low, high = experiments.stratified_bootstrap(same_seeds, experiments.iqm, resamples=500)
    assert low == high == pytest.approx(experiments.iqm(np.concatenate(same_seeds)))  # ... so resampling within tasks cannot move it
    spread = [np.array([0.1, 0.2, 0.3]) + 0.1 * t for t in range(6)]
    low, high = experiments.stratified_bootstrap(spread, experiments.iqm, resamples=2000)
    assert low < experiments.iqm(np.concatenate(spread)) < high
    assert (low, high) == experiments.stratified_bootstrap(spread, experiments.iqm, resamples=2000)  # seeded
    np.testing.assert_allclose(experiments.fraction_above([0.1, 0.5, 0.5, 0.9], [0.0, 0.5, 0.95]), [1.0, 0.25, 0.0])
    taus = np.linspace(0, 1, 11)
    low, high = experiments.stratified_bootstrap(spread, lambda v, axis: experiments.fraction_above(v, taus, axis),
                                                 resamples=500)  # the whole profile's band at once ...
    for i in (3, 5):  # ... the same as each point's own
        one = experiments.stratified_bootstrap(spread, lambda v, axis: (v > taus[i]).mean(axis=axis), resamples=500)
        assert (low[i], high[i]) == pytest.approx(one)
    one_seed = [np.array([v]) for v in (0.1, 0.4, 0.9)]  # each task one seed so far: nothing to resample
    point = experiments.iqm(np.concatenate(one_seed))
    assert experiments.stratified_bootstrap(one_seed, experiments.iqm, resamples=200) == pytest.approx((point, point))
    mean_low, mean_high = experiments.stratified_bootstrap(spread, np.mean, resamples=2000)
    low, high = experiments.stratified_bootstrap([np.array([0.5]), *spread], np.mean, resamples=2000)
    assert (low, high) == pytest.approx(((0.5 + 18 * mean_low) / 19, (0.5 + 18 * mean_high) / 19))  # in every resample
    for t, task in enumerate(("cartpole_swingup", "reacher_easy", "walker_walk")):
        for seed in (0, 1):
            write_run(tmp_path / f"{task}{seed}", {"task": task, "method": "c2rl", "beta": 1.5, "seed": seed, "steps": 200},
                      [{"env_steps": s, "eval_return": 100.0 * (t + 1) ** 2 + 50 * seed} for s in (0, 100, 200)])
    dirs = sorted(tmp_path.iterdir())
    normalised = experiments.normalised_scores(dirs)[("standard", "c2rl", 1.5)]
    assert normalised["walker_walk"] == [0.9, 0.95]  # return / 1000, the default episode's most
    row = experiments.aggregate_table(dirs).splitlines()[2]
    all_runs = np.concatenate(list(normalised.values()))
    assert experiments.iqm(all_runs) == pytest.approx((0.15 + 0.4 + 0.45 + 0.9) / 4)  # not the mean, 0.492
    assert row.startswith("| standard | c2rl β=1.5 | 3 | 6 | 0.475 | [") and "| 0.492 | [" in row
    assert experiments.aggregate_table(dirs[:2]) == ""  # one task: nothing to aggregate
    first_seeds = [d for d in dirs if d.name.endswith("0")]  # one seed of each task, as a sweep with --seed-first has early
    assert experiments.aggregate_table(first_seeds).splitlines()[2].startswith("| standard | c2rl β=1.5 | 3 | 3 | 0.467 | [0.467, 0.467] |")  # 3 runs: none cut
    assert experiments.main(["summary", *map(str, first_seeds), "--profile", str(tmp_path / "p1.png")]) == 0
    assert experiments.main(["summary", *map(str, dirs), "--profile", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    (tmp_path / "walker_walk1" / "config.json").write_text(json.dumps(
        {"task": "walker_walk", "method": "c2rl", "beta": 1.5, "seed": 1, "steps": 200, "time_limit": 500}))
    assert experiments.normalised_scores(dirs)[("standard", "c2rl", 1.5)]["walker_walk"] == [0.9, 1.9]  # episodes of 500 env steps


def test_analyze_a_run_that_never_trained_uses_the_range_of_its_episodes(tmp_path):
    cfg = tiny_cfg(tmp_path, task="cartpole_swingup", steps=300, prefill=1000)  # random actions only
    logdir = str(tmp_path / "run")
    train(cfg, logdir)
    assert not math.isfinite(c2rl.load_checkpoint(logdir)["return_range"][0])  # no batch was sampled
    r = experiments.analyze(Path(logdir), None)
    assert r["episodes"] >= 2 and r["bins"] > 1 and r["positive"]["pairs"] > 0


def test_offline_similarity_experiment_trains_both_world_models_on_one_dataset():
    r = experiments.similarity_experiment("cartpole_swingup", episodes=3, updates=2, seed=0, preset="tiny", quiet=True)
    for method in ("c2rl", "cvrl"):
        for kind in ("positive", "negative"):
            assert math.isfinite(r[method][kind]["mean"])
    assert r["c2rl"] != r["cvrl"]
    assert "C2RL" in experiments.similarity_table(r)


def test_sweep_grid_gives_cvrl_no_beta_axis_and_resumes_only_interrupted_runs(tmp_path):
    specs = experiments.grid(["reacher_easy"], ["c2rl", "cvrl"], [0.0, 1.5], [0, 1])
    assert len(specs) == 2 * 2 + 2 and len({s["name"] for s in specs}) == 6
    spec = specs[0]
    cmd, status = experiments.command(spec, tmp_path, ["--preset", "tiny"])
    assert status == "new" and cmd[-2:] == ["--logdir", str(tmp_path / spec["name"])]
    (tmp_path / spec["name"] / "checkpoints").mkdir(parents=True)
    torch.save({"config": {}, "agent": {}, "counters": {"finished": False}},
               tmp_path / spec["name"] / "checkpoints" / "latest.pt")
    cmd, status = experiments.command(spec, tmp_path, [])
    assert status == "interrupted" and cmd[-2:] == ["--resume", str(tmp_path / spec["name"])]


def test_sweep_seed_first_puts_the_methods_of_one_seed_side_by_side():
    names = lambda specs: [s["name"] for s in specs]
    plain = experiments.grid(["cartpole_swingup"], ["c2rl", "cvrl"], [1.5], [0, 1, 2])
    first = experiments.grid(["cartpole_swingup"], ["c2rl", "cvrl"], [1.5], [0, 1, 2], seed_first=True)
    assert sorted(names(plain)) == sorted(names(first))
    assert [s["name"].split("__")[1] for s in plain[:3]] == ["c2rl"] * 3  # method by method
    assert names(first)[:2] == ["cartpole_swingup__c2rl__beta1.5__seed0", "cartpole_swingup__cvrl__seed0"]
    assert [s["seed"] for s in first] == [0, 0, 1, 1, 2, 2]


def test_sweep_of_two_tiny_runs_locally_then_skips_them(tmp_path, monkeypatch):
    argv = ["sweep", "--tasks", "cartpole_swingup", "--methods", "c2rl", "cvrl", "--seeds", "0",
            "--logdir", str(tmp_path), "--parallel", "2", "--preset", "tiny", "--steps", "100"]
    assert experiments.main(argv) == 0
    names = ["cartpole_swingup__c2rl__beta1.5__seed0", "cartpole_swingup__cvrl__seed0"]
    for name in names:
        assert experiments.run_status(tmp_path / name) == "finished"
    summary = (tmp_path / "summary.md").read_text()
    assert "| cartpole_swingup | standard | c2rl | 1.5 | 1 | 100 |" in summary
    assert "| cartpole_swingup | standard | cvrl | - | 1 | 100 |" in summary
    assert (tmp_path / "curves.png").exists() and "| env steps | method |" not in summary
    monkeypatch.setattr(experiments, "HORIZON", 50)  # runs longer than a horizon: tabulated at each multiple of it
    r = experiments.sweep(["cartpole_swingup"], ["c2rl", "cvrl"], [1.5], [0], tmp_path, ["--preset", "tiny"], quiet=True)
    assert r["ran"] == [] and sorted(r["skipped"]) == sorted(names)
    assert "| cartpole_swingup | standard | 100 | cvrl | 1 |" in (tmp_path / "summary.md").read_text()


def test_a_sweep_given_more_steps_carries_its_finished_runs_on_to_the_rows_of_one_straight_run(tmp_path, uninterrupted):
    flags = ["--preset", "tiny", *INTERRUPT_FLAGS]  # the uninterrupted run's 600 env steps ...
    short = [*flags[:flags.index("--steps")], "--steps", "400", *flags[flags.index("--steps") + 2:]]
    r = experiments.sweep(["reacher_easy"], ["c2rl"], [1.5], [0], tmp_path, short, quiet=True)  # ... in two passes
    run = tmp_path / r["ran"][0]
    assert r["failed"] == [] and experiments.run_status(run) == "finished"
    assert experiments.run_status(run, steps=600) == "interrupted" and experiments.run_status(run, steps=400) == "finished"
    r = experiments.sweep(["reacher_easy"], ["c2rl"], [1.5], [0], tmp_path, flags, quiet=True)
    assert r["ran"] == [run.name] and r["failed"] == []
    assert c2rl.load_checkpoint(run)["counters"]["env_steps"] == 600 and rows_without_wall(run) == uninterrupted
    assert experiments.sweep(["reacher_easy"], ["c2rl"], [1.5], [0], tmp_path, flags, quiet=True)["ran"] == []


def test_sweep_through_a_real_local_ray_instance(tmp_path):
    ray = pytest.importorskip("ray")
    experiments.start_ray("local")  # the sweep below finds it started, and shuts it down
    try:  # its runs give way to no other process: a worker runs at the sweep's own priority (Ray's default: nice 15)
        assert ray.get(ray.remote(lambda: os.nice(0)).remote()) == os.nice(0)
    except BaseException:
        ray.shutdown()
        raise
    r = experiments.sweep(["reacher_easy"], ["c2rl"], [1.5], [0], tmp_path,
                          ["--preset", "tiny", "--steps", "100", "--threads", "1"], ray_address="local", quiet=True)
    assert r["failed"] == [] and len(r["ran"]) == 1
    for name in r["ran"]:
        assert experiments.run_status(tmp_path / name) == "finished"


# --- the benchmark (bench_c2rl.py) ----------------------------------------------------------------

def test_bench_unknown_task_is_a_usage_error_before_any_timing():
    t0 = time.time()
    r = subprocess.run([sys.executable, str(HERE / "bench_c2rl.py"), "--task", "nosuch"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown task" in r.stderr and "Traceback" not in r.stderr
    assert time.time() - t0 < 60


@pytest.mark.parametrize("units", [False, True])
def test_bench_times_bf16_only_where_the_cpu_has_bf16_units_or_when_asked(units, monkeypatch):
    monkeypatch.setattr(c2rl, "cpu_has_bf16_units", lambda: units)
    precisions, note = bench_c2rl.timed_precisions(torch.device("cpu"), asked_bf16=False)
    assert precisions == (("fp32", "bf16") if units else ("fp32",)) and ("no bf16 units" in note) != units
    assert bench_c2rl.timed_precisions(torch.device("cpu"), asked_bf16=True) == (("fp32", "bf16"), "")


def test_bench_counts_a_convolution_and_a_linear_layer_as_by_hand():
    conv, x = torch.nn.Conv2d(3, 8, 4, 2), torch.randn(5, 3, 64, 64)
    out_hw = (64 - 4) // 2 + 1
    forward = 2 * 5 * 8 * out_hw * out_hw * 3 * 4 * 4  # a multiply and an add per weight per output
    assert bench_c2rl.count_flops(lambda: conv(x)) == forward
    assert bench_c2rl.count_flops(lambda: conv(x).sum().backward()) == 2 * forward  # weight grad only: x needs none
    lin, y = torch.nn.Linear(40, 30), torch.randn(7, 40, requires_grad=True)
    assert bench_c2rl.count_flops(lambda: lin(y).sum().backward()) == 3 * 2 * 7 * 40 * 30  # forward, grad x, grad W
