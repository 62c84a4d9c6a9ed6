"""The run directory's guarantees (rundir.py, docs/run-directory.md): what a run writes, that
every stop resumes to the rows of an uninterrupted run, one writer, provenance, and bad input as
one line with nothing changed. Helpers and the tiny config come from test_c2rl.py."""

import dataclasses
import gc
import importlib.metadata
import json
import os
import platform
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

import c2rl
import experiments
import natural_bg
import rundir

from test_c2rl import (HERE, config, dir_snapshot, main_fails, read_metrics, rows_without_wall,
                       tiny_cfg, train)


# --- stops: signals and the console ---------------------------------------------------------------

def test_a_non_finite_loss_stops_the_run_naming_the_loss(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(c2rl, "dscl_loss", lambda logits, bins: logits.sum() * float("nan"))
    argv = ["--preset", "tiny", "--logdir", str(tmp_path / "nan"), "--threads", "2"]
    assert c2rl.main(argv) == 3  # the documented exit status of a non-finite loss
    err = capsys.readouterr().err
    assert "error: loss_dscl" in err and "nan at update 1 " in err  # named first: the cause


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


# --- provenance: run.json records what produced a run ---------------------------------------------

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


def test_run_json_records_the_code_the_machine_and_every_start_of_the_run(tmp_path):
    cfg = tiny_cfg(tmp_path, steps=200, eval_every=1000, threads=2)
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


# --- a shared machine -----------------------------------------------------------------------------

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
    assert rundir.threads_warning(64).startswith("warning: 64 torch threads on 2 cores")  # far beyond the cores


def test_the_first_line_carries_the_threads_warning(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rundir, "cpu_cores", lambda: 2)
    monkeypatch.setattr(rundir, "busy_cores", lambda: 1.6)
    assert c2rl.main(["--preset", "tiny", "--steps", "100", "--threads", "2", "--logdir", str(tmp_path / "run")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("c2rl: task reacher_easy") and first.endswith(
        "| warning: 2 torch threads but only 0 of 2 cores idle (1.6 busy with other processes): timings will read slow")


# --- the loop's bookkeeping: rows and the ETA -----------------------------------------------------

def test_action_stats_of_an_episode_name_a_constant_edge_action():
    stuck = rundir.action_stats(np.ones((50, 1), np.float32))
    assert stuck == {"action_mean": 1.0, "action_std": 0.0, "action_saturated": 1.0}
    mixed = rundir.action_stats(np.array([[-1.0, 0.5], [0.995, -0.25]], np.float32))
    assert mixed["action_mean"] == pytest.approx(0.06125)
    assert mixed["action_std"] == pytest.approx(np.std([-1.0, 0.5, 0.995, -0.25]))
    assert mixed["action_saturated"] == 0.5


def test_eta_counts_the_updates_and_acting_steps_still_to_come():
    cfg = config("cpu", steps=20_000, prefill=5000)
    # 15 phases of 70 updates, 20k env steps + 5 evaluations x 5 episodes x 1000 env steps, / repeat 4
    assert rundir.eta_seconds(cfg, 0, 0, 0.5, 0.01) == pytest.approx(15 * 70 * 0.5 + (20_000 + 25_000) / 4 * 0.01)
    assert rundir.eta_seconds(cfg, 20_000, 5, 0.5, 0.01) == 0


# --- runs that survive: run directory, checkpoints, resume ---------------------------------------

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


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])  # kill PID; a closed terminal or ssh session
def test_run_sigterm_writes_a_checkpoint_and_the_run_resumes(sig, tmp_path):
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
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and f"interrupted by {sig}" in err and f"--resume {run}" in err, (
        f"exit {proc.returncode}, {sig} sent at checkpoint {sent}; stderr ends: {err[-1500:]}")
    assert "Traceback" not in err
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


@pytest.mark.parametrize("flag,value", [("--stoch-size", 100_000_000), ("--deter-size", 10_000_000),
                                        ("--cnn-depth", 100_000), ("--batch-size", 10_000_000)])
def test_sizes_that_cannot_fit_are_refused_naming_the_flag_before_anything_is_built(flag, value, tmp_path, capsys,
                                                                                    monkeypatch):
    built = []
    monkeypatch.setattr(c2rl, "Run", lambda *a, **k: built.append(a))
    main_fails(["--preset", "tiny", flag, value, "--logdir", tmp_path / "run"], capsys,
               f"for {flag} {value}; a smaller {flag} fits")
    assert not built and not (tmp_path / "run").exists()


def test_the_memory_estimate_counts_the_real_weights_and_grows_with_every_size():
    cfg = config("tiny")
    weights = sum(p.numel() for p in c2rl.Agent(cfg, 6).parameters())
    assert c2rl.update_bytes(cfg) > 16 * weights  # weights, gradients and Adam's two moments, fp32
    for name in c2rl.SIZES:
        assert c2rl.update_bytes(dataclasses.replace(cfg, **{name: 2 * getattr(cfg, name)})) > c2rl.update_bytes(cfg), name
    paper = c2rl.update_bytes(c2rl.new_config({"preset": "paper"}))
    assert 2 * 2 ** 30 < paper < 4 * 2 ** 30  # the paper preset's update peaked at 3.76 GiB of RSS (docs/performance.md)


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


def test_run_resume_with_a_corrupt_episode_exits_2_before_changing_anything(interrupted_run, capsys):
    first = rundir.episode_files(interrupted_run / "episodes")[0][1]
    first.write_bytes(b"not a zip")
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "unreadable")
    assert dir_snapshot(interrupted_run) == before


@pytest.fixture
def no_hang():
    """A test that blocks for 60 s fails (SIGALRM raises) instead of hanging the suite."""
    class Blocked(Exception):  # not an OSError, which the code under test may catch
        pass

    def alarm(signum, frame):
        raise Blocked("blocked for 60 s")
    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("name", [".lock", "checkpoints/latest.pt", "metrics.jsonl", "config.json", "run.json",
                                  "episode"])
def test_a_fifo_in_place_of_a_run_file_is_named_and_nothing_blocks(name, interrupted_run, capsys, no_hang):
    path = rundir.episode_files(interrupted_run / "episodes")[0][1] if name == "episode" else interrupted_run / name
    path.unlink()
    os.mkfifo(path)
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, "a FIFO (named pipe), not a regular file")
    assert dir_snapshot(interrupted_run) == before and path.is_fifo()
    assert experiments.run_status(interrupted_run) in ("new", "interrupted")  # read without blocking
    if name in ("metrics.jsonl", "config.json"):
        with pytest.raises(ValueError, match="FIFO"):
            experiments.read_run(interrupted_run)


def test_a_fifo_in_a_new_run_directory_is_never_opened(tmp_path, capsys, no_hang):
    for name in (rundir.LOCK, "metrics.jsonl"):
        d = tmp_path / name.strip(".")
        d.mkdir()
        os.mkfifo(d / name)
        main_fails(["--preset", "tiny", "--logdir", d], capsys,
                   "is a FIFO (named pipe), not a regular file" if name == rundir.LOCK else "is not empty")
        assert [p.name for p in d.iterdir()] == [name]


@pytest.mark.parametrize("change", ["frames", "actions", "dtype", "lengths"])
def test_an_episode_of_another_shape_or_dtype_is_refused_before_anything_changes(change, interrupted_run, capsys):
    path = rundir.episode_files(interrupted_run / "episodes")[0][1]
    with np.load(path) as z:
        ep = {k: z[k] for k in z.files}
    ep = {"frames": lambda: {**ep, "obs": ep["obs"][:, :32, :32]},
          "actions": lambda: {**ep, "action": np.concatenate([ep["action"], ep["action"]], 1)},
          "dtype": lambda: {**ep, "obs": ep["obs"].astype(np.float32)},
          "lengths": lambda: {**ep, "reward": ep["reward"][:-1]}}[change]()
    with open(path, "wb") as f:
        np.savez_compressed(f, **ep)
    before = dir_snapshot(interrupted_run)
    main_fails(["--resume", interrupted_run], capsys, f"episode {path.name} (")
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


def test_allow_short_metrics_keeps_a_checkpointed_row_that_lost_only_its_newline(interrupted_run, capsys,
                                                                                   uninterrupted):
    metrics = interrupted_run / "metrics.jsonl"
    covered = c2rl.load_checkpoint(interrupted_run)["counters"]["metrics_bytes"]
    with open(metrics, "r+b") as f:
        f.truncate(covered - 1)  # every covered row whole, the last one's newline lost
    main_fails(["--resume", interrupted_run], capsys, "fewer than")
    assert c2rl.main(["--resume", str(interrupted_run), "--allow-short-metrics"]) == 0
    assert rows_without_wall(interrupted_run) == uninterrupted  # no whole row moved aside, none written twice
    assert not (interrupted_run / "metrics.after_checkpoint.jsonl").exists()


def test_a_checkpoint_of_another_architecture_with_this_runs_identity_is_refused(interrupted_run, capsys):
    config = json.loads((interrupted_run / "config.json").read_text())
    (interrupted_run / "config.json").write_text(json.dumps({**config, "deter_size": 2 * config["deter_size"]}))
    before = dir_snapshot(interrupted_run)  # what config.json says differs from the checkpoint in one size
    main_fails(["--resume", interrupted_run], capsys, f"deter_size {config['deter_size']} (config.json: "
                                                      f"{2 * config['deter_size']})")
    assert dir_snapshot(interrupted_run) == before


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
    first = subprocess.Popen([sys.executable, str(HERE / "c2rl.py"), "--preset", "tiny", "--steps", "100000",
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
