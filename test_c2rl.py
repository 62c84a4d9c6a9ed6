"""The correctness spec of c2rl.py: every equation against a slow float64 oracle, the structure
the paper requires of the model, the determinism of a run and one tiny real run.

Tests are named after the equation they check (test_eq10_..., test_eq12_...) and stand in the
order of c2rl.py: config, one section per equation, networks, world model, behaviour,
optimisation, replay, environment, the loop, the CLI. `python -m pytest -q test_c2rl.py` runs
the spec alone; the run directory's guarantees are test_rundir.py's, the natural backgrounds'
test_natural_bg.py's, the tools' test_experiments.py's, the project's own test_project.py's."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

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
# one core per pytest-xdist worker: two workers on two threads each would oversubscribe the two
# cores, and a tiny run then takes five times as long
THREADS = max(1, c2rl.cpu_cores() // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
torch.set_num_threads(THREADS)

HERE = Path(__file__).parent
floats = st.floats(-10, 10, allow_nan=False, width=32)


# --- helpers and float64 oracles, written out by hand ---------------------------------------------

def tensor(values, dtype=torch.float64):
    return torch.tensor(values, dtype=dtype)


def config(preset: str = "tiny", task: str = "reacher_easy", **kw) -> c2rl.Config:
    """The one config builder of the tests: a preset's values, then the test's own."""
    return c2rl.Config(**{**c2rl.presets(preset, task), "preset": preset, "task": task, **kw})


def tiny_cfg(tmp_path, **kw) -> c2rl.Config:
    """A tiny run on THREADS threads (train() writes it to tmp_path/run)."""
    return config("tiny", **{"threads": THREADS, **kw})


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


WALL = experiments.CLOCK  # timings: never the same twice


def rows_without_wall(logdir):
    return [{k: v for k, v in r.items() if k not in WALL} for r in read_metrics(logdir)]


def dir_snapshot(d: Path) -> dict:
    """Every file's bytes but the lock's, which names the last process that opened the run."""
    return {p: p.read_bytes() for p in sorted(Path(d).rglob("*")) if p.is_file() and p.name != rundir.LOCK}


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


def test_actor_diagnostics_and_action_stats_equal_their_hand_computed_values():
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


def test_tiny_cvrl_run_logs_a_finite_infonce_loss_and_no_dscl(tmp_path):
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


# --- measured costs: timing an update changes nothing -----------------------------------------------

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


# --- performance: the same numbers, faster --------------------------------------------------------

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


# --- CLI ------------------------------------------------------------------------------------------

def test_every_field_is_documented_in_help(capsys):
    with pytest.raises(SystemExit):
        c2rl.parse_config(["--help"])[0]
    out = capsys.readouterr().out
    for f in [*c2rl.dataclasses.fields(c2rl.Config), *c2rl.dataclasses.fields(c2rl.RunDirFlags)]:
        assert "--" + f.name.replace("_", "-") in out
    assert "run directory:" in out  # bookkeeping flags apart from the hyperparameters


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


def test_a_renderer_dm_control_does_not_know_is_one_line_and_writes_no_run(tmp_path):
    r = subprocess.run([sys.executable, str(HERE / "c2rl.py"), "--preset", "tiny", "--logdir", str(tmp_path / "run")],
                       capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": "nosuch"}, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "c2rl.py: error: MUJOCO_GL='nosuch' is not a renderer dm_control knows; use egl (headless, the default), "
        "osmesa or glfw (see --help)"], r.stderr
    assert not (tmp_path / "run").exists()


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
