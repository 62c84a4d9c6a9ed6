"""The tools: experiments.py (plots, Eq. 15, summaries and their statistics, publish, agree,
sweeps) and bench_c2rl.py."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import bench_c2rl
import c2rl
import experiments
import natural_bg
import rundir

from test_c2rl import HERE, read_metrics, rows_without_wall, tiny_cfg, train
from test_rundir import INTERRUPT_FLAGS, INTERRUPT_RUN
from test_rundir import interrupted_once, interrupted_run, uninterrupted  # noqa: F401 (fixtures)


# --- the paper's experiments (experiments.py) -----------------------------------------------------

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


def finished_runs(root: Path, seeds=(0, 1)) -> list[Path]:
    """Tiny finished records with run.json and a checkpoint file, as run directories hold them."""
    dirs = []
    for seed in seeds:
        d = root / f"run{seed}"
        write_run(d, {"task": "reacher_easy", "method": "c2rl", "beta": 1.5, "seed": seed, "steps": 100},
                  [{"env_steps": s, "eval_return": 10.0 + seed} for s in (0, 50, 100)])
        (d / "run.json").write_text(json.dumps({"run_id": f"id{seed}", "runs": []}))
        for name in ("checkpoints/latest.pt", "episodes/000000-50.npz"):
            (d / name).parent.mkdir()
            (d / name).write_bytes(b"the run's own")
        dirs.append(d)
    return dirs


def test_no_command_writes_over_a_runs_own_files_or_a_file_of_another_kind(tmp_path, capsys):
    run, other = finished_runs(tmp_path)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    for argv in (["summary", run, "--out", run / "metrics.jsonl"], ["plot", run, "--out", run / "checkpoints" / "latest.pt"],
                 ["plot", run, "--out", run / "config.json"], ["summary", run, other, "--profile", run / "new.png"],
                 ["analyze", run, "--out", run / "episodes" / "000000-50.npz"],
                 ["similarity", "--out", run / "episodes" / "x.png", "--episodes", "2", "--updates", "1"],
                 ["publish", other, "--to", run / "records"]):
        assert experiments.main([str(a) for a in argv]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert f"lies in the run directory {run}" in err and len(err.splitlines()) == 1, err
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    for argv in (["plot", run, "--out", notes], ["summary", run, "--out", notes]):
        assert experiments.main([str(a) for a in argv]) == 2
        assert "exists and is not" in capsys.readouterr().err and notes.read_text() == "mine"
    assert experiments.main(["plot", str(run), "--out", str(notes), "--overwrite"]) == 0  # said so: replaced
    assert notes.read_bytes()[:4] == b"\x89PNG"
    assert experiments.main(["plot", str(run), "--out", str(notes)]) == 0  # its own kind: replaced
    summary = tmp_path / "summary.md"
    assert experiments.main(["summary", str(run), "--out", str(summary)]) == 0
    assert experiments.main(["summary", str(run), str(other), "--out", str(summary)]) == 0  # replaces its own


def test_a_run_given_twice_or_copied_counts_once_and_is_named(tmp_path, capsys):
    run, other = finished_runs(tmp_path)
    copy = Path(shutil.copytree(run, tmp_path / "copy"))  # one run id: the same run
    text = experiments.summary_text([run, run, copy, other])
    row = [line for line in text.splitlines() if line.startswith("| reacher_easy | standard | c2rl")][0]
    assert "| 2 |" in row and "10.5 ± 0.5" in row  # two seeds, not four
    assert f"{run}: counted once, as {run} (given twice)" in text
    assert f"{copy}: counted once, as {run} (a copy of it (run id id0))" in text
    assert experiments.main(["summary", str(run), str(run)]) == 0
    assert "given twice" in capsys.readouterr().out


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


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_sweep_stopped_by_a_signal_stops_its_running_run_at_a_checkpoint_and_starts_no_other(sig, tmp_path):
    argv = [sys.executable, str(HERE / "experiments.py"), "sweep", "--tasks", "reacher_easy", "--seeds", "0", "1",
            "--logdir", str(tmp_path), "--preset", "tiny", "--steps", "100000", "--threads", "1"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # the signal reaches the sweep alone, not its runs
    first, second = tmp_path / "reacher_easy__c2rl__beta1.5__seed0", tmp_path / "reacher_easy__c2rl__beta1.5__seed1"
    try:
        deadline = time.time() + 120
        while not (first / "metrics.jsonl").exists() and time.time() < deadline:
            time.sleep(0.2)
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=120)
    finally:  # a sweep that did not stop takes its runs with it
        if proc.poll() is None:
            subprocess.run(["pkill", "-KILL", "-f", str(tmp_path)])
    assert proc.returncode == 130 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"sweep interrupted by {sig}: 1 running run(s) stopped" in err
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

    # a sweep's runs as they stand: one just begun (no checkpoint yet), one whose directory the sweep
    # has made but whose run has written nothing: both set aside, the others published
    fresh = tmp_path / "fresh" / "cartpole_swingup__c2rl__beta0__seed0"
    fresh.mkdir()
    capsys.readouterr()
    assert experiments.main(["publish", str(run), str(fresh), str(restarted), "--to", str(tmp_path / "sweep")]) == 0
    said = capsys.readouterr().out
    assert f"set aside {run.name}: no checkpoint yet" in said and f"set aside {fresh.name}: not started" in said
    assert sorted(p.name for p in (tmp_path / "sweep").iterdir()) == [restarted.name]
    assert experiments.main(["publish", str(run), str(fresh), "--to", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "nothing to publish yet" in err
    assert not (tmp_path / "none").exists()
    assert experiments.main(["publish", str(tmp_path / "no-such-run"), "--to", str(docs)]) == 2  # a typo is no run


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
    r = experiments.analyze(Path(logdir), tmp_path / "sim.png")["sets"]["stored"]
    for kind in ("positive", "negative"):
        assert r[kind]["pairs"] > 0 and math.isfinite(r[kind]["mean"]) and math.isfinite(r[kind]["std"])
    assert r["gap"] == r["positive"]["mean"] - r["negative"]["mean"]
    assert (tmp_path / "sim.png").exists()
    ckpt = c2rl.load_checkpoint(logdir)  # the episodes it plays are its trained agent's, every time alike
    actions = lambda c: np.concatenate([ep["action"] for ep in experiments.played_episodes(c, 1)["eval_return"]])
    trained = actions(ckpt)
    np.testing.assert_array_equal(actions(ckpt), trained)
    torch.manual_seed(123)
    other = c2rl.Agent(c2rl.Config(**ckpt["config"]), ckpt["action_dim"]).state_dict()
    assert not np.allclose(actions({**ckpt, "agent": other}), trained)


def test_analyze_plays_the_final_agent_on_the_runs_own_evaluation_episodes_of_both_videos(tmp_path):
    """An agent never trained (the prefill outlasts the run) is the one every evaluation of the run
    used, so the episodes analyze has it play are those evaluations' own, one by one: the same
    held-out and training-video seeds, videos, noise and policy."""
    cfg = tiny_cfg(tmp_path, task="cartpole_swingup", steps=300, prefill=1000, background="natural",
                   eval_train_videos=True)
    train(cfg, tmp_path / "run")
    rows = [r for r in read_metrics(tmp_path / "run") if "eval_return" in r]
    assert len(rows) == 3
    played = experiments.played_episodes(c2rl.load_checkpoint(tmp_path / "run"), len(rows) * cfg.eval_episodes)
    for name in ("eval_return", "eval_return_train"):
        returns = np.array([ep["reward"].sum() for ep in played[name]]).reshape(len(rows), cfg.eval_episodes)
        np.testing.assert_allclose(returns.mean(1), [r[name] for r in rows], rtol=1e-5)
    r = experiments.analyze(tmp_path / "run", None, played=2)
    assert list(r["sets"]) == list(experiments.EPISODE_SETS)
    assert r["sets"]["stored"] == experiments.analyze(tmp_path / "run", None)["sets"]["stored"]  # a set alone
    assert [r["sets"][k]["episodes"] for k in ("eval_return", "eval_return_train")] == [2, 2]


def analysis_result(name: str, method: str, beta, seed: int, gaps: dict) -> dict:
    """What analyze returns, its positive − negative gap per set given: {set: gap}."""
    config = {"task": "walker_walk", "background": "natural", "method": method, "seed": seed,
              **({"beta": beta} if beta is not None else {})}
    sets = {k: {"episodes": 10, "bins": 5, "positive": {"mean": 0.5 + g, "std": 0.1, "pairs": 100},
                "negative": {"mean": 0.5, "std": 0.1, "pairs": 100}, "gap": g} for k, g in gaps.items()}
    return {"run": f"/x/{name}", "config": config, "sets": sets}


def test_eq15_gap_per_arm_over_seeds_and_each_c2rl_arm_against_cvrl():
    gaps = {("c2rl", 1.5): [0.10, 0.12, 0.14], ("c2rl", 0.0): [0.01, 0.02, 0.06], ("cvrl", None): [0.0, 0.01, 0.02]}
    results = [analysis_result(f"{m}{b}_{seed}", m, b, seed, {"stored": g, "eval_return": g / 2})
               for (m, b), values in gaps.items() for seed, g in enumerate(values)]
    lines = experiments.analysis_table(results).splitlines()
    assert sum(l.startswith("| c2rl1.5_0 |") for l in lines) == 2  # one row per run and set
    held_out = experiments.EPISODE_SETS["eval_return"]
    arm_rows = [l for l in lines if l.startswith(f"| walker_walk | natural | {held_out} |") and "| 3 |" in l]
    assert [l.split(" | ")[3] for l in arm_rows] == ["cvrl", "c2rl β=0", "c2rl β=1.5"]  # CVRL, then β in order
    x = np.array(gaps[("c2rl", 1.5)]) / 2
    assert arm_rows[2].endswith(f"| {x.mean():.3f} ± {x.std():.3f} | " + "[{:.3f}, {:.3f}] |".format(*experiments.mean_ci(x)))
    stored = experiments.EPISODE_SETS["stored"]
    against = next(l for l in lines if l.startswith(f"| walker_walk | natural | {stored} | c2rl β=1.5 | 3, 3 |"))
    assert against.endswith(experiments.difference_cells(gaps[("c2rl", 1.5)], gaps[("cvrl", None)],
                                                         ("c2rl β=1.5", "cvrl"), 3) + " |")
    assert "c2rl β=1.5 ahead" in against  # 0.12 ± 0.02 against 0.01 ± 0.01
    ablation = lines[next(i for i, l in enumerate(lines) if "its gap − β = 0's" in l) + 2:]  # against DSCL off
    assert [l.split(" | ")[3] for l in ablation] == ["c2rl β=1.5", "c2rl β=1.5"]  # never β = 0 against itself
    assert ablation[0].startswith(f"| walker_walk | natural | {stored} | c2rl β=1.5 | 3, 3 |")
    assert ablation[0].endswith(experiments.difference_cells(gaps[("c2rl", 1.5)], gaps[("c2rl", 0.0)],
                                                             ("c2rl β=1.5", "c2rl β=0"), 3) + " |")
    one_seed = experiments.analysis_table(results[:1])  # nothing to compare: no table of differences
    assert "gap − CVRL's" not in one_seed and "gap − β = 0's" not in one_seed and "| c2rl β=1.5 | 1 | 0.100 | - |" in one_seed


def test_analyze_of_several_runs_refuses_one_out_and_runs_of_one_name(tmp_path, capsys):
    runs = finished_runs(tmp_path)
    twin = tmp_path / "other" / "run0"
    twin.parent.mkdir()
    shutil.copytree(runs[0], twin)
    (twin / "run.json").write_text(json.dumps({"run_id": "another", "runs": []}))
    for argv, says in (([*runs, "--out", tmp_path / "a.png"], "--out names one PNG, for one run; 2 runs"),
                       ([runs[0], twin], "two runs are named run0"),
                       ([runs[0], "--played", "1"], "--played 0 or >= 2")):
        assert experiments.main(["analyze", *map(str, argv)]) == 2
        err = capsys.readouterr().err.strip()
        assert says in err and len(err.splitlines()) == 1, err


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
                          (experiments.horizon_table(dirs, [200]).split("\n\n")[1], "| walker_walk | standard | 200 |")):
        rows = [l for l in table.splitlines() if l.startswith(prefix) and "3, 3" in l]
        assert len(rows) == 2, table
        for beta in (0.0, 1.5):
            row = next(l for l in rows if l.startswith(f"{prefix} {beta:g} | 3, 3 |"))
            assert experiments.difference_cells(runs[("c2rl", beta)], cvrl) in row
    ablation = experiments.horizon_table(dirs, [200]).split("\n\n")[-1].splitlines()  # β ≠ 0 against β = 0
    assert "β − (β = 0) score" in ablation[0] and len(ablation) == 3, ablation
    assert ablation[2].startswith("| walker_walk | standard | 200 | 1.5 | 3, 3 |")
    assert experiments.difference_cells(runs[("c2rl", 1.5)], runs[("c2rl", 0.0)], ("β=1.5", "β=0")) in ablation[2]
    assert "β=1.5 ahead" in ablation[2]


def test_beta_response_is_the_score_against_beta_with_cvrl_as_a_band(tmp_path, capsys):
    """Fig. 5c's numbers: per β the mean score over seeds and its 95% t-interval; CVRL's mean and
    interval; the PNG through summary --response, which needs --horizons."""
    runs = {("c2rl", 0.0): [0.0, 1.0, 2.0], ("c2rl", 3.0): [10.0, 30.0, 20.0], ("c2rl", 1.5): [100.0, 101.0, 103.0],
            ("cvrl", None): [50.0, 52.0, 53.0]}
    for (method, beta), values in runs.items():
        for seed, v in enumerate(values):
            cfg = {"task": "walker_walk", "method": method, "seed": seed, "steps": 200, "background": "natural",
                   **({"beta": beta} if beta is not None else {})}
            write_run(tmp_path / f"{method}{beta}_{seed}", cfg, [{"env_steps": s, "eval_return": v} for s in (0, 100, 200)])
    dirs = sorted(tmp_path.iterdir())
    r = experiments.response_points(experiments.horizon_groups(dirs, [200]), "walker_walk", "natural", 200)
    assert r["betas"] == [0.0, 1.5, 3.0]
    assert r["means"] == pytest.approx([1.0, 101 + 1 / 3, 20.0])
    ci = experiments.mean_ci(runs[("c2rl", 3.0)])
    assert r["half"][2] == pytest.approx(20.0 - ci[0]) and r["half"][2] == pytest.approx(ci[1] - 20.0)
    assert r["cvrl"] == pytest.approx((155 / 3, *experiments.mean_ci(runs[("cvrl", None)])))
    assert math.isnan(r["random"])
    out = tmp_path.parent / f"{tmp_path.name}-beta.png"
    assert experiments.main(["summary", *map(str, dirs), "--horizons", "100", "200", "--response", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    out.unlink()
    assert experiments.main(["summary", *map(str, dirs), "--response", str(out)]) == 2
    assert "give --horizons" in capsys.readouterr().err and not out.exists()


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
    sigmas = [5.0, 3.0, 0.5, 8.0, 30.0, 12.0]  # the actor's σ
    held_out = [10.0, 20, 30, 40, 50, 60, 70]
    ahead = [0.0, 5, -5, 10, 10, 10, 10]  # the training videos' lead over the held-out video
    collected = [30.0, 40, 50, 90, 70, 80]  # the episodes collected after each training phase
    rows = [{"env_steps": 25, "train_return": 1000.0}]  # a seed episode, before the first update: not the agent's
    for i, v in enumerate(held_out):
        rows.append({"env_steps": 100 * i, "eval_return": v, "eval_return_train": v + ahead[i]})
        if i < len(modes):
            rows.append({"env_steps": 100 * i + 50, "actor_abs_mode": modes[i], "actor_std": sigmas[i],
                         "actor_saturated": modes[i] / 2,
                         "loss_reward": half_log_2pi + errors[i] / 2, "action_saturated": 0.1 * i})
            rows.append({"env_steps": 100 * i + 75, "train_return": collected[i]})  # an episode after the update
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
    assert first[2:6] == ["0.50–0.99", "2 of 3", "5 → 0.5", "0.25"]  # |tanh μ| range, at the edge, σ, least saturated
    assert first[6] == f"{np.mean([0.0, 0.1, 0.2]):.2f}"  # collected actions beyond |a| > 0.99
    assert first[7] == f"{np.mean(errors[:3]):.3f}"  # 2 (loss_reward − ½ log 2π): the reward head's squared error
    assert first[8:10] == ["+9.5 (1 of 4 below)", "+2.5 (1 of 4 behind)"]  # evaluations at 0, 100, 200, 300
    # samples − mode, both after the first update (50): the seed episode and the evaluation at 0 are out
    assert first[10] == f"{np.mean(collected[:3]) - np.mean([25, 25, 50]):+.1f}"
    assert second[2:5] == ["0.40–0.96", "1 of 3", "8 → 12"] and second[7] == "0.100"
    assert second[8:] == ["+41.0 (0 of 3 below)", "+10.0 (0 of 3 behind)", "+10.0"]  # 400, 500, 600 only
    assert "- left: at the edge (|tanh μ| ≥ 0.95) from 150 env steps; left it at 450 env steps and stayed below it to the last row (550)" in text
    assert cells("stays", "300–450 (so far)")[2:4] == ["0.70–0.95", "1 of 2"]  # a row at 300 is 0–300's
    assert cells("stays", "0–300")[4] == "-"  # no σ logged
    assert cells("stays", "0–300")[8:] == ["-", "-", "-"]  # no random actions, no training videos, no episodes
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


def test_iqm_cuts_a_quarter_each_end_its_bootstrap_resamples_within_tasks_and_scores_are_per_episode_length(tmp_path):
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
    r = experiments.analyze(Path(logdir), None)["sets"]["stored"]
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


def test_keep_holds_a_run_as_it_stood_at_a_horizon_after_the_run_is_carried_on(tmp_path, capsys):
    """A run finished at 400 env steps is kept; carried on to 600, the copy still holds the 400
    checkpoint, rows and episodes, and analyze measures the same on it as on the run at 400."""
    cfg = tiny_cfg(tmp_path, **{**INTERRUPT_RUN, "steps": 400})
    run, kept = tmp_path / "runs" / "run", tmp_path / "at400"
    train(cfg, run)
    before = experiments.analyze(run, None, max_episodes=3)["sets"]
    assert experiments.main(["keep", str(run), "--at", "600", "--to", str(kept)]) == 0  # not there
    assert "not at 600 env steps" in capsys.readouterr().out and not (kept / "run").exists()
    assert experiments.main(["keep", str(run), "--at", "400", "--to", str(kept)]) == 0
    assert "kept as it stood at 400" in capsys.readouterr().out
    episodes = sorted(p.name for p in (kept / "run" / "episodes").iterdir())
    train(c2rl.dataclasses.replace(cfg, steps=600), run, resume=True)
    assert c2rl.load_checkpoint(run)["counters"]["env_steps"] == 600
    assert c2rl.load_checkpoint(kept / "run")["counters"]["env_steps"] == 400
    assert experiments.read_run(kept / "run")["env_steps"] == 400
    assert sorted(p.name for p in (kept / "run" / "episodes").iterdir()) == episodes
    assert experiments.analyze(kept / "run", None, max_episodes=3)["sets"] == {**before}
    assert experiments.main(["keep", str(run), "--at", "400", "--to", str(kept)]) == 0  # never replaced
    assert "kept already" in capsys.readouterr().out
    assert c2rl.load_checkpoint(kept / "run")["counters"]["env_steps"] == 400
    said, later = [], tmp_path / "runs" / "later"
    starts = iter([lambda: later.mkdir(),  # a run that starts later: first the sweep's empty directory,
                   lambda: shutil.copy2(kept / "run" / "config.json", later),  # then its config, no rows yet,
                   lambda: shutil.copytree(kept / "run", later, dirs_exist_ok=True)])  # then its rows to 400
    with pytest.MonkeyPatch.context() as m:
        m.setattr(experiments.time, "sleep", lambda seconds: next(starts)())
        experiments.keep_all([run, later], 400, tmp_path / "late", watch=1, say=said.append)  # watching
    assert said == ["run: moved past 400 env steps before it could be kept",
                    f"later: kept as it stood at 400 env steps, in {tmp_path / 'late' / 'later'}"]
    assert experiments.main(["keep", str(run), "--at", "400", "--to", str(run / "kept")]) == 2
    assert "lies in the run directory" in capsys.readouterr().err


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
