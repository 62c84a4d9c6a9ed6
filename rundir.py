"""The run directory's machinery, the layer below c2rl.py: what a run writes and how it resumes.

c2rl.py is the algorithm; this module keeps its record. Nothing here is learned and nothing
here imports c2rl.py (standard library, numpy, torch): the training loop hands its results to a
Bookkeeping, which writes them to a RunDir. What a checkpoint holds, how a run is restored from
one, and the Config are the algorithm's, so they stay in c2rl.py and come in as arguments.

    stops        BadInput / WriteFailed (one line, exit 2), Interrupted (STOP_SIGNALS, a
                 closed console: exit 130), interruptible (the signal handlers), signals_held
    files        atomic_write, save_episode / episode_files, read_checkpoint, covered_rows
    one writer   the .lock flock (lock_holder names the PID that holds it)
    RunDir       config.json, run.json, metrics.jsonl, episodes/, checkpoints/, videos/: every
                 check a start or a resume needs, before anything in the directory changes
    provenance   run.json: commit, versions, CPU, precision, one entry per start
    Bookkeeping  what the loop reports to: rows, episodes, checkpoints, console, progress, ETA
    a shared machine  cores, the busy-core warning

The guarantees (docs/run-directory.md) are pinned by test_rundir.py.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import platform
import re
import signal
import stat
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch


# --- stops: errors, signals and the console ---------------------------------------------------

class _QuietAbsl(logging.Filter):
    def filter(self, record):  # MuJoCo repeats this deprecation at every model compile
        return "settotalmass" not in record.getMessage()


logging.getLogger("absl").addFilter(_QuietAbsl())


class BadInput(ValueError):
    """Bad flags or input files: one line and exit 2, with nothing changed."""
    code = 2


class WriteFailed(Exception):
    """A write that failed (a full disk, a read-only or vanished directory): one line with the
    --resume that continues the run, exit 2; what was written before stays intact."""
    code = 2


class NonFiniteLoss(RuntimeError):
    """A loss became NaN or inf: the run stops (exit 3) at its last good checkpoint."""
    code = 3


def check_finite(stacked: torch.Tensor, names: list, env_steps: int):
    """stacked [updates, K] metrics: name the losses of the first update that went non-finite."""
    bad = ~torch.isfinite(stacked)
    if bad.any():
        first = int(bad.any(1).nonzero()[0])
        named = [n for n, b in zip(names, bad[first]) if b]
        # the cause, not the sum
        named = [n for n in named if n.startswith("loss_") and n != "loss_model"] or named
        value = stacked[first, names.index(named[0])].item()
        raise NonFiniteLoss(f"{', '.join(named)} became {value} at update {first + 1} of the phase "
                            f"ending at env step {env_steps}; stopping")


# what a user or a system sends to stop a process: Ctrl-C, kill, a closed terminal or ssh session
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, *([signal.SIGHUP] if hasattr(signal, "SIGHUP") else []))


class Interrupted(KeyboardInterrupt):
    """One of STOP_SIGNALS, named; a run stops at its last checkpoint and says how to continue it."""


class ConsoleClosed(Interrupted):
    """The reader of the console's pipe left (`c2rl.py | head`): the stop a SIGPIPE would be."""


SIGNALS_RECEIVED = []  # names, in order: a write that failed because a signal stopped a child


def _interrupt(signum, frame):
    """The first of STOP_SIGNALS raises Interrupted; a later one (a second Ctrl-C while the run
    stops) is only noted, so the stop finishes closing its files and renderers."""
    SIGNALS_RECEIVED.append(signal.Signals(signum).name)
    if len(SIGNALS_RECEIVED) == 1:
        raise Interrupted(SIGNALS_RECEIVED[0])


def stop_if_signalled():
    """Interrupted if a signal came but its Interrupted did not: a handler that runs inside a
    __del__ (numpy's zip writer and subprocess.Popen have one) raises where CPython can only drop
    the exception, so the loop asks again before each checkpoint."""
    if SIGNALS_RECEIVED:
        raise Interrupted(SIGNALS_RECEIVED[0])


@contextlib.contextmanager
def interruptible():
    """The one place signal handlers are installed: inside, STOP_SIGNALS raise Interrupted
    (the first one), and an Interrupted that a __del__ dropped prints no traceback (the stop comes
    at the next checkpoint); the handlers found are restored after, and the signals forgotten."""
    SIGNALS_RECEIVED.clear()
    previous = {sig: signal.signal(sig, _interrupt) for sig in STOP_SIGNALS}
    hook = sys.unraisablehook
    sys.unraisablehook = lambda u: None if isinstance(u.exc_value, Interrupted) else hook(u)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sys.unraisablehook = hook
        SIGNALS_RECEIVED.clear()


@contextlib.contextmanager
def signals_held():
    """STOP_SIGNALS held back while MuJoCo builds a native object, then raised again: a stop
    inside a constructor would leave a half-built object whose __del__ fails at exit. (Python's
    handlers, not the thread's signal mask: MuJoCo renders on a thread of its own.)"""
    held = []
    try:
        before = {sig: signal.signal(sig, lambda sig, frame: held.append(sig))
                  for sig in STOP_SIGNALS}
    except ValueError:  # not the main thread: no handlers to swap
        yield
        return
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        for sig in held:
            signal.raise_signal(sig)


def closed_consoles() -> list[str]:
    """"stdout"/"stderr" for each whose pipe has lost its reader (poll reports POLLERR), each then
    pointed at /dev/null so that no later write or flush fails again."""
    import select
    closed = []
    for name in ("stdout", "stderr"):
        try:
            fd = getattr(sys, name).fileno()
            poll = select.poll()
            poll.register(fd, select.POLLOUT)
            if any(events & select.POLLERR for _, events in poll.poll(0)):
                null = os.open(os.devnull, os.O_WRONLY)
                os.dup2(null, fd)
                os.close(null)
                closed.append(name)
        except (AttributeError, OSError, ValueError):  # no file descriptor (a test's capture)
            pass
    return closed


def say(text: str, file=None):
    """print, to a console that may have closed (then the words are dropped)."""
    try:
        print(text, file=file or sys.stdout, flush=True)
    except BrokenPipeError:
        closed_consoles()


# --- files written whole, episodes, the checkpoint file ---------------------------------------

def not_a_file(path: Path) -> str:
    """What `path` is where it exists and is not a regular file ("a FIFO (named pipe)", "a
    directory", ...), "" otherwise: opening a FIFO or a device blocks or never ends, so every file
    a run reads is checked first. A symbolic link is what it points to."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return ""
    kinds = ((stat.S_ISREG, ""), (stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
             (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"))
    return next((kind for test, kind in kinds if test(mode)), "not a regular file")


def check_regular(path: Path, where: str):
    """BadInput naming what `path` is when it exists and is not a regular file."""
    if kind := not_a_file(path):
        raise BadInput(f"{where}: {path} is {kind}, not a regular file; move it aside")


def run_directory_of(path: Path) -> Path | None:
    """The run directory (one that holds run.json or a checkpoint) that `path` would be written
    in, or None: no tool writes its output among a run's own files."""
    for d in [Path(path).resolve().parent, *Path(path).resolve().parent.parents]:
        if (d / "run.json").exists() or (d / "checkpoints" / "latest.pt").exists():
            return d
    return None


def check_outside_runs(path: Path, what: str):
    """BadInput when `path` would be written in a run directory (run_directory_of)."""
    if (run := run_directory_of(path)) is not None:
        raise BadInput(f"{what} lies in the run directory {run}, whose files no tool writes; give a "
                       f"path outside it")


def check_out(out, flag: str = "--out") -> Path:
    """An output file of a tool must be one this process can write, outside every run directory,
    proved before any work starts by creating (and removing) a file beside it: BadInput with one
    line if its directory is missing, it is a directory, it lies in a run directory, or the
    directory refuses a new file (read-only, full, /proc)."""
    path = Path(out)
    parent = path.resolve().parent
    if not parent.is_dir():
        raise BadInput(f"{flag} {out}: the directory {parent} does not exist")
    if path.is_dir():
        raise BadInput(f"{flag} {out} is a directory, not a file; give a file name")
    check_outside_runs(path, f"{flag} {out}")
    try:
        prove_writable(parent)
    except OSError as e:
        raise BadInput(f"{flag} {out} cannot be written ({e.strerror or type(e).__name__})") from None
    return path


OUTPUT_KINDS = {"png": ("a PNG", lambda head: head.startswith(b"\x89PNG\r\n\x1a\n")),
                "summary": ("a summary", lambda head: not head.strip() or head.lstrip().startswith(b"|"))}


def check_kind(out, flag: str, kind: str, overwrite: bool = False):
    """An existing file at `out` is replaced only when it is the tool's own kind of output (a PNG;
    a summary's markdown tables), or with --overwrite: BadInput with one line otherwise."""
    path = Path(out)
    if overwrite or not path.is_file():
        return
    name, ours = OUTPUT_KINDS[kind]
    with open(path, "rb") as f:
        head = f.read(64)
    if not ours(head):
        raise BadInput(f"{flag} {out} exists and is not {name} this command writes; choose another "
                       f"name, or add --overwrite to replace it")


def dm_control_suite():
    """dm_control's suite, imported; an unknown MUJOCO_GL, which dm_control refuses on import, is
    BadInput with one line."""
    try:
        from dm_control import suite
    except RuntimeError:
        raise BadInput(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} is not a renderer dm_control "
                       f"knows; use egl (headless, the default), osmesa or glfw") from None
    return suite


def prove_writable(directory: Path):
    """Create and remove a 4 KiB file in `directory`, OSError if it cannot take one: bytes, not an
    empty file, so a full disk fails this too; the file is gone however it ends."""
    with tempfile.NamedTemporaryFile(dir=directory, prefix=".write_test.") as f:
        f.write(b"0" * 4096)
        f.flush()


def atomic_write(path: Path, write):
    """write(tmp) then os.replace(tmp, path): path is the old file or the new one, never half of
    one; a failed write leaves no temp file behind."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_episode(directory: Path, index: int, episode: dict):
    """episodes/{index:06d}-{steps}.npz, compressed uint8 frames; temp file + os.replace."""
    name = f"{index:06d}-{len(episode['reward']) - 1}.npz"

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez_compressed(f, obs=episode["obs"], action=episode["action"],
                                reward=episode["reward"])
    atomic_write(directory / name, write)


def episode_mismatch(episode: dict, frame=None, action_dim=None) -> str:
    """Why a stored episode is not one this run wrote ("" when it is): uint8 frames [L, *frame],
    float32 actions [L, action_dim], float32 rewards [L], L >= 2 (frame, action_dim: None, unchecked)."""
    obs, action, reward = episode["obs"], episode["action"], episode["reward"]
    L = len(reward)
    shape = lambda a: "x".join(map(str, a.shape))
    if obs.dtype != np.uint8 or obs.ndim != 4 or (frame is not None and obs.shape[1:] != tuple(frame)):
        want = "x".join(map(str, frame)) if frame is not None else "HxWx3"
        return f"frames {shape(obs)} {obs.dtype}, the run's are Lx{want} uint8"
    if action.ndim != 2 or (action_dim is not None and action.shape[1] != action_dim):
        return f"actions {shape(action)}, the run's have {action_dim} dimensions"
    if reward.ndim != 1 or L < 2 or len(obs) != L or len(action) != L:
        return f"frames, actions and rewards of {len(obs)}, {len(action)} and {L} steps"
    if not (np.issubdtype(action.dtype, np.floating) and np.issubdtype(reward.dtype, np.floating)):
        return f"actions {action.dtype} and rewards {reward.dtype}, not floats"
    return ""


EPISODE_NAME = re.compile(r"(\d{6,})-(\d+)\.npz")  # save_episode's {index:06d}-{steps}.npz


def episode_files(directory: Path) -> list[tuple[int, Path]]:
    """(index, path) of the stored episodes, by index; other files (a stray 0x-1.npz) are not."""
    return sorted((int(m.group(1)), p) for p in directory.glob("*.npz")
                  if (m := EPISODE_NAME.fullmatch(p.name)))


def read_checkpoint(run_dir: Path, prefix: str = "--resume ", settings=None) -> dict:
    """checkpoints/latest.pt of a run directory (a weights_only load: tensors and plain data, no
    code), or BadInput with one line (prefix + run_dir: why). settings: the names a config may
    hold (c2rl's Config); one it does not know is another version's checkpoint, and the run
    directory's own flags, which older checkpoints held in their config, are dropped."""
    path = Path(run_dir) / "checkpoints" / "latest.pt"
    where = f"{prefix}{run_dir}"
    if not path.exists():
        has_config = (Path(run_dir) / "config.json").exists()
        what = "no checkpoint" if has_config else "not a c2rl run directory"
        raise BadInput(f"{where}: {what} (no {path})")
    check_regular(path, where)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        ckpt["config"], ckpt["agent"], ckpt["counters"]
    except Exception as e:
        raise BadInput(f"{where}: checkpoint {path} is unreadable ({type(e).__name__})") from None
    if settings is not None:
        unknown = sorted(set(ckpt["config"]) - set(settings) - set(RUN_DIR_FLAGS))
        if unknown:
            raise BadInput(f"{where}: the checkpoint was written by another version of c2rl "
                           f"(unknown settings: {', '.join(unknown)})")
        ckpt["config"] = {k: v for k, v in ckpt["config"].items() if k in settings}
    return ckpt


def rows_and_last(data: bytes) -> tuple[int, str]:
    """metrics.jsonl's bytes -> (rows, its last whole row as text; "" when it has none)."""
    end = data.rfind(b"\n")
    if end < 0:
        return 0, ""
    return data.count(b"\n"), data[data.rfind(b"\n", 0, end) + 1:end].decode("utf-8", "replace")


def covered_rows(data: bytes, counters: dict) -> tuple[bytes, str]:
    """metrics.jsonl's bytes and a checkpoint's counters -> (the rows the checkpoint covers, "" or
    why they are not the rows it wrote): the file is at least as long as the checkpoint's byte
    count, which falls on a row boundary, and (checkpoints that record them) the row count and the
    last covered row match. A hand edit before the cut, or another run's checkpoint, is caught."""
    cut = counters.get("metrics_bytes", 0)
    covered = data[:cut]
    rows, last = rows_and_last(covered)
    why = (f"it has {len(data)} bytes, fewer than the {cut} the checkpoint covers" if len(data) < cut
           else "the checkpoint's cut falls inside a row" if cut and not covered.endswith(b"\n") else
           f"it holds {rows} rows there, the checkpoint wrote {counters['metrics_rows']}"
           if counters.get("metrics_rows") and rows != counters["metrics_rows"] else
           f"row {rows} differs from the one the checkpoint covers"
           if counters.get("metrics_last") and last != counters["metrics_last"] else "")
    return covered, why


# --- one writer: the lock ---------------------------------------------------------------------

LOCK = ".lock"  # in every run directory: held (flock) by the one process writing it


def in_use(path, pid: int) -> BadInput:
    return BadInput(f"{path} is in use by another c2rl process (PID {pid}); one process writes a "
                    f"run directory at a time")


def held_pid(lock_file, wait_s: float = 2.0) -> str:
    """The PID written in a lock file another process holds. The holder takes the lock, then
    writes its PID: an empty file is read again for up to wait_s -> '' if it stays empty."""
    deadline = time.monotonic() + wait_s
    while True:
        lock_file.seek(0)
        pid = lock_file.read().strip()
        if pid or time.monotonic() > deadline:
            return pid
        time.sleep(0.01)


def lock_holder(path: Path) -> int | None:
    """The PID holding a run directory's lock (0 where it never wrote one), or None when no process
    holds it (read-only: a directory without a lock file is left without one)."""
    if not_a_file(Path(path) / LOCK):  # a FIFO would block the open: RunDir names what it is
        return None
    try:
        import fcntl
        with open(Path(path) / LOCK) as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return int(held_pid(f) or 0)
            fcntl.flock(f, fcntl.LOCK_UN)
    except (ImportError, OSError, ValueError):
        pass
    return None


def _holds_files(path: Path) -> bool:
    """Whether `path` holds anything but sub-directories and a lock (a FIFO counts)."""
    return path.exists() and (not path.is_dir() or any(not p.is_dir() and p.name != LOCK
                                                       for p in path.rglob("*")))


# --- the run directory's flags, and what a resume may change ---------------------------------------

def flag(name: str) -> str:
    """A setting's command-line flag: beta -> --beta, batch_size -> --batch-size."""
    return "--" + name.replace("_", "-")


def option(default, help: str):
    """A RunDirFlags field: its default and its --help line (c2rl.build_parser reads both)."""
    return field(default=default, metadata={"help": help, "choices": ()})


@dataclass
class RunDirFlags:
    """Where a run is written and how a resume treats its files: bookkeeping, not learning (the
    "run directory" group of --help; config.json and the checkpoint do not hold them)."""
    logdir: str = option("", "run directory (empty: runs/{task}__{method}__seed{seed}__{time})")
    resume: str = option("", "continue the run in this directory from its checkpoints/latest.pt")
    allow_missing_episodes: bool = option(False, "--resume: go on when stored episodes are "
                                                 "missing or unreadable, with a smaller replay")
    allow_short_metrics: bool = option(False, "--resume: go on when metrics.jsonl is shorter than "
                                              "its checkpoint says (its partial last row set aside)")


RUN_DIR_FLAGS = tuple(f.name for f in dataclasses.fields(RunDirFlags))


# may differ from the checkpoint's config on --resume
RESUMABLE_CHANGES = ("steps", "device", "threads")


def resumed_settings(given: dict, where: RunDirFlags, load_checkpoint=read_checkpoint) -> dict:
    """--resume RUN: the run's own config (its checkpoint's, as load_checkpoint reads it) under the
    flags given explicitly ({name: value}), which may not contradict it but for RESUMABLE_CHANGES
    and --precision auto (which means what the run resolved it to) -> the settings, as a dict."""
    if not where.resume:
        raise BadInput("--resume needs a run directory")
    if (pid := lock_holder(Path(where.resume))) is not None:  # a run still starting has no checkpoint
        raise in_use(where.resume, pid)
    ckpt = load_checkpoint(Path(where.resume))
    saved = ckpt["config"]
    if where.logdir and Path(where.logdir).resolve() != Path(where.resume).resolve():
        raise BadInput(f"--resume {where.resume} continues the run in its own directory; "
                       f"drop --logdir {where.logdir}")
    given = {k: v for k, v in given.items() if not (k == "precision" and v == "auto")}
    clash = [f"{flag(k)} {v} (the run has {saved.get(k)})" for k, v in given.items()
             if k not in RESUMABLE_CHANGES and saved.get(k) != v]
    if clash:
        may = ", ".join(flag(k) for k in RESUMABLE_CHANGES)
        raise BadInput(f"--resume {where.resume}: {', '.join(clash)}; only {may} may change")
    done = ckpt["counters"].get("env_steps", 0)
    if "steps" in given and isinstance(given["steps"], int) and given["steps"] < done:
        raise BadInput(f"--resume {where.resume}: --steps {given['steps']} is below the {done} "
                       f"env steps the run has done; give --steps {done} or more")
    return {**saved, **given}


# --- the run directory ------------------------------------------------------------------------

def default_logdir(cfg) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.task}__{cfg.method}__seed{cfg.seed}__{stamp}"


class RunDir:
    """A run directory: config.json, run.json (provenance), metrics.jsonl, episodes/,
    checkpoints/latest.pt, videos/, and .lock.

    One writer: the process that runs in it holds an exclusive flock on .lock for the run's life
    (the kernel drops it when the process dies, so a kill -9 leaves no stale lock); another gets
    one line naming that PID. A checkpoint is written only where the run is consistent (the top of
    the training loop: after an episode and its training phase, or an evaluation), so any stop —
    SIGKILL, SIGINT, SIGTERM, a full disk — resumes exactly from the last one; rows and episodes
    written after it are set aside on resume. Everything a start or a resume needs is checked
    before anything in the directory changes."""

    def __init__(self, cfg, where, load_checkpoint=read_checkpoint):
        """The checks that need no lock and write nothing; acquire() takes the lock. cfg: the run's
        config (c2rl.Config); where: its c2rl.RunDirFlags; load_checkpoint: run directory ->
        checkpoint dict, ValueError if it is not one (c2rl's checks what the checkpoint holds).
        `record` is what the checkpoint keeps for the directory beside the run's counters: the
        run's id, the bytes, rows and last row of metrics.jsonl it covers, the wall time, whether
        it finished."""
        self.load_checkpoint, self.cfg = load_checkpoint, cfg
        self.path = Path(where.resume or where.logdir or default_logdir(cfg))
        self.episodes, self.metrics = self.path / "episodes", self.path / "metrics.jsonl"
        self.resume, self.where, self.lock = bool(where.resume), where, None
        self.newline_lost = False
        self.record = {"run_id": os.urandom(8).hex(), "metrics_bytes": 0, "metrics_rows": 0,
                       "metrics_last": "", "wall_s": 0.0, "finished": False}
        self.flag = f"{'--resume' if self.resume else '--logdir'} {self.path}"
        if self.path.is_dir():
            check_regular(self.path / LOCK, self.flag)
        if self.path.is_dir() and (pid := lock_holder(self.path)) is not None:
            raise in_use(self.path, pid)
        self.ckpt = None
        if self.resume:
            self._read_checkpoint()
            self.check_identity()
        if not self.resume:
            self._refuse_files()  # before the lock file exists: a foreign directory stays as it was

    def acquire(self):
        """Take the lock (ValueError naming the holder's PID if another process has it), then
        check again under it: another writer may have written between the first checks and now."""
        self._lock()
        try:
            if self.resume:
                self._read_checkpoint()
            else:
                self._refuse_files()
        except ValueError:
            self.release()
            raise

    def _read_checkpoint(self):
        self.ckpt = self.load_checkpoint(self.path)
        self.record.update({k: v for k, v in self.ckpt["counters"].items() if k in self.record})

    def _refuse_files(self):
        if self.path.is_symlink() and not self.path.exists():
            raise BadInput(f"--logdir {self.path} is a symbolic link to {os.readlink(self.path)}, "
                           f"which does not exist; create it or choose another directory")
        if self.path.exists() and not self.path.is_dir():
            raise BadInput(f"--logdir {self.path} is a file, not a directory; choose a directory")
        if _holds_files(self.path):
            if (self.path / "checkpoints" / "latest.pt").exists():
                raise BadInput(f"--logdir {self.path} already holds a run; continue it with "
                                 f"--resume {self.path}, or choose a new directory")
            raise BadInput(f"--logdir {self.path} is not empty; choose a new directory")

    def _lock(self):
        try:
            import fcntl
        except ImportError:  # no flock on this platform: one writer is up to the user
            return
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            if (self.path / LOCK).is_symlink():  # the lock is the run's own file, never a link's target
                raise BadInput(f"{self.path / LOCK} is a symbolic link, not the run's lock file; "
                                 f"remove it and start again")
            fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0),
                         0o644)
            self.lock = os.fdopen(fd, "r+")
        except OSError as e:
            why = e.strerror or type(e).__name__
            where = self.path / LOCK if self.path.is_dir() else self.path
            raise WriteFailed(f"{'--resume' if self.resume else '--logdir'} {self.path} is not "
                             f"writable: cannot write {where} ({why})") from None
        try:
            fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = held_pid(self.lock) or "?"
            self.release()
            raise in_use(self.path, pid) from None
        self.lock.seek(0)
        self.lock.truncate()
        self.lock.write(str(os.getpid()))
        self.lock.flush()

    def release(self):
        if self.lock is not None:
            self.lock.close()  # closing the file drops the flock
            self.lock = None

    def prepare(self):
        """Create the sub-directories and prove each writable (ValueError with one line if not)."""
        try:
            for sub in ("episodes", "checkpoints", "videos"):
                (self.path / sub).mkdir(parents=True, exist_ok=True)
                prove_writable(self.path / sub)
            if self.metrics.exists() and not os.access(self.metrics, os.W_OK):
                raise PermissionError(13, "metrics.jsonl is read-only")
        except OSError as e:
            why = (e.strerror or type(e).__name__) + (f": {e.filename}" if e.filename else "")
            raise WriteFailed(f"--logdir {self.path} is not writable ({why})") from None

    def check_identity(self):
        """The checkpoint must be this directory's own: its run id is run.json's, and every setting
        but RESUMABLE_CHANGES is config.json's, so a checkpoint of another architecture or run is
        refused (either file may be absent; a checkpoint from before run ids carries none)."""
        ckpt, where = self.ckpt, f"--resume {self.path}"
        for name in ("config.json", "run.json", "run.json.tmp", "config.json.tmp", "metrics.jsonl"):
            if (self.path / name).is_dir():  # each is written as a file on resume: found now, not after
                raise BadInput(f"{where}: {self.path / name} is a directory, not a file; move it "
                                 f"aside to resume")
            check_regular(self.path / name, where)  # a FIFO would block the resume's read
        if not (self.path / "metrics.after_checkpoint.jsonl").is_dir():  # that, the write reports
            check_regular(self.path / "metrics.after_checkpoint.jsonl", where)
        for name in ("episodes", "checkpoints", "videos"):
            if (self.path / name).exists() and not (self.path / name).is_dir():
                raise BadInput(f"{where} is not writable: {self.path / name} is a file, not a "
                                 f"directory; move it aside to resume")
        recorded, path = None, self.path / "run.json"
        if path.exists() or path.is_symlink():  # it is rewritten on resume: its shape is checked now
            try:
                record = json.loads(path.read_text())
                if not isinstance(record, dict) or not isinstance(record.get("runs"), list):
                    raise ValueError("not {\"runs\": [...]}")
                recorded = record.get("run_id")
            except (OSError, ValueError) as e:
                why = e.strerror if isinstance(e, OSError) and e.strerror else str(e).splitlines()[0][:80]
                raise BadInput(f"{where}: {path} is unreadable ({why}); move it aside to resume "
                                 f"(it is rewritten with this start)") from None
        own = ckpt["counters"].get("run_id")
        if recorded and own and recorded != own:
            raise BadInput(f"{where}: checkpoints/latest.pt belongs to another run (run id {own}, "
                             f"this directory's run.json says {recorded}); nothing was changed")
        try:
            config = json.loads((self.path / "config.json").read_text())
            config = config if isinstance(config, dict) else {}
        except (OSError, ValueError):
            config = {}
        clash = [f"{k} {ckpt['config'].get(k)!r} (config.json: {config[k]!r})" for k in config
                 if k in ckpt["config"] and k not in RESUMABLE_CHANGES and config[k] != ckpt["config"][k]]
        if clash:
            raise BadInput(f"{where}: checkpoints/latest.pt is another run's: {', '.join(clash)}; "
                             f"nothing was changed")

    def check_metrics(self):
        """metrics.jsonl must hold at least the bytes its checkpoint covers; --allow-short-metrics
        goes on from a shorter file: the checkpoint then covers its whole rows, and
        set_aside_after moves a partial last row out."""
        counters = self.record
        size = self.metrics.stat().st_size if self.metrics.exists() else 0
        if size >= counters["metrics_bytes"]:
            self.check_covered_rows(counters)
            return
        if not self.where.allow_short_metrics:
            raise BadInput(f"--resume {self.path}: metrics.jsonl has {size} bytes, fewer than "
                             f"the {counters['metrics_bytes']} its checkpoint covers (rows were "
                             f"lost); --allow-short-metrics continues from the rows that are left")
        data = self.metrics.read_bytes() if size else b""
        whole = data.rfind(b"\n") + 1
        last = data[whole:].decode("utf-8", "replace")
        if (last and len(data) + 1 == counters["metrics_bytes"] and last == counters["metrics_last"]
                and not covered_rows(data + b"\n", counters)[1]):
            self.newline_lost = True  # the checkpoint's last row, whole but for its newline: kept
            return
        counters["metrics_bytes"] = whole  # whole rows only

    def check_covered_rows(self, counters: dict):
        """The rows the checkpoint covers must be the rows it wrote (covered_rows), so a hand edit
        before that point or another run's checkpoint is refused, not cut mid-row."""
        if not counters["metrics_bytes"]:
            return
        why = covered_rows(self.metrics.read_bytes(), counters)[1]
        if why:
            raise BadInput(f"--resume {self.path}: metrics.jsonl is not what its checkpoint "
                             f"covers ({why}; edited by hand, or the checkpoint is another run's); "
                             f"nothing was changed")

    def set_aside_after(self, episodes: int):
        """Rows and episodes (from index `episodes` on) written after the checkpoint go to
        *.after_checkpoint, out of the run. The rows are copied (flushed and fsynced) before
        metrics.jsonl is cut, so no stop and no full disk can lose them."""
        size = self.record["metrics_bytes"]
        if self.newline_lost:  # given back, now that the resume has all it needs
            with open(self.metrics, "ab") as f:
                f.write(b"\n")
        if self.metrics.exists() and self.metrics.stat().st_size > size:
            with open(self.metrics, "rb") as f:
                f.seek(size)
                tail = f.read()
            try:
                with open(self.path / "metrics.after_checkpoint.jsonl", "ab") as f:
                    f.write(tail if tail.endswith(b"\n") else tail + b"\n")
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as e:
                why = e.strerror or type(e).__name__
                raise WriteFailed(f"--resume {self.path}: cannot set aside the rows written after "
                                 f"the checkpoint ({why}); nothing was changed") from None
            with open(self.metrics, "r+b") as f:
                f.truncate(size)
        for index, path in episode_files(self.episodes):
            if index >= episodes:
                aside = self.episodes / "after_checkpoint"
                aside.mkdir(exist_ok=True)
                target, k = aside / path.name, 1
                while target.exists():  # set aside by an earlier stop: never replaced
                    target, k = aside / f"{path.stem}.{k}{path.suffix}", k + 1
                os.replace(path, target)

    def reopen(self, episodes: int) -> list[dict]:
        """A resume's files, once its checkpoint is restored: metrics.jsonl checked against it, the
        `episodes` stored episodes read, the sub-directories proved writable, and only then, with
        all that the resume needs in hand, what was written after the checkpoint set aside -> the
        stored episodes, for the replay."""
        self.check_metrics()
        size = self.cfg.image_size
        stored = self.stored_episodes(episodes, (size, size, 3), self.ckpt.get("action_dim"))
        self.prepare()
        self.set_aside_after(episodes)
        self.record["finished"] = False
        return stored

    def write_records(self, config: dict, env_steps: int, run_info: dict):
        """config.json (the run's settings) and this start's entry in run.json (provenance)."""
        try:
            (self.path / "config.json").write_text(json.dumps(config, indent=1))
            record_provenance(self.path / "run.json", env_steps, run_info, self.record["run_id"])
        except OSError as e:
            raise WriteFailed(f"cannot write to {self.path} ({e.strerror or type(e).__name__}); "
                              f"continue with --resume {self.path}") from None

    def stored_episodes(self, count: int, frame=None, action_dim=None) -> list[dict]:
        """The episodes 0..count-1 the checkpoint's replay held, all read before anything is
        changed, each checked to be what this run stores (uint8 frames of shape `frame`, actions
        [L, action_dim], rewards [L], L >= 2); --allow-missing-episodes goes on without the missing
        and the unreadable ones."""
        files = dict(episode_files(self.episodes))
        episodes, missing, unreadable = [], [i for i in range(count) if i not in files], []
        for index in range(count):
            if index in files:
                try:
                    if kind := not_a_file(files[index]):
                        raise ValueError(f"{kind}, not a regular file")
                    with np.load(files[index]) as ep:
                        episode = {k: ep[k] for k in ("obs", "action", "reward")}
                    if why := episode_mismatch(episode, frame, action_dim):
                        raise ValueError(why)
                    episodes.append(episode)
                except Exception as e:
                    why = str(e).splitlines()[0] if isinstance(e, ValueError) and str(e) else ""
                    unreadable.append(f"{files[index].name} ({why or type(e).__name__})")
        if (missing or unreadable) and not self.where.allow_missing_episodes:
            what = [f"{len(missing)} of the checkpoint's {count} episodes are missing from "
                    f"{self.episodes} (first: {missing[0]:06d})"] if missing else []
            if unreadable:
                more = f" (and {len(unreadable) - 1} more)" if len(unreadable) > 1 else ""
                what.append(f"episode {unreadable[0]} is unreadable{more}")
            raise BadInput(f"--resume {self.path}: {'; '.join(what)}; --allow-missing-episodes "
                             f"continues with a smaller replay")
        return episodes

    def checkpoint(self, state: dict, log: "Logger | None", wall_s: float):
        """checkpoints/latest.pt: the run's state (c2rl.checkpoint_state), its counters beside
        this directory's record."""
        data = self.metrics.read_bytes() if self.metrics.exists() else b""
        self.record["metrics_bytes"], self.record["wall_s"] = len(data), wall_s
        self.record["metrics_rows"], self.record["metrics_last"] = rows_and_last(data)
        state["counters"] = {**state["counters"], **self.record}
        try:  # the previous checkpoint stays whole until the new one has been written in full
            atomic_write(self.path / "checkpoints" / "latest.pt", lambda p: torch.save(state, p))
        except (OSError, RuntimeError) as e:
            why = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise WriteFailed(f"cannot write a checkpoint to {self.path / 'checkpoints'} ({why}); "
                             f"the last one is intact: continue with --resume {self.path}"
                             ) from None
        if log is not None:
            log.flush_tensorboard()  # events reach TensorBoard only once a checkpoint covers them


# --- provenance: run.json ---------------------------------------------------------------------

# their versions change rendering and physics, so they change results: run.json records them
PHYSICS_PACKAGES = ("mujoco", "dm_control", "numpy")


def installed_version(name: str) -> str | None:
    """The installed distribution's version (None when it is not installed)."""
    from importlib import metadata
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def cpu_identity(cpuinfo: str | None = None) -> dict:
    """/proc/cpuinfo's first processor (or the text given) -> {"cpu": its model name with the x86
    family and model, which tell apart VMs that share a name ("AMD EPYC" is Zen 1 at family 23 and
    Zen 3 at family 25), "cpu_flags": the flags that decide bf16 and fp32 speed}."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields = {}
    for line in cpuinfo.split("\n\n")[0].splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine()
    if fields.get("cpu family") and fields.get("model"):
        name += f" (family {fields['cpu family']}, model {fields['model']})"
    flags = set(fields.get("flags", "").split())
    return {"cpu": name, "cpu_flags": {f: f in flags for f in ("amx_bf16", "avx512_bf16", "avx512f", "avx2")}}


def provenance(device: torch.device, precision: str) -> dict:
    """What produced a run: the code's git commit and whether its tracked files had local changes
    (None outside a git checkout), torch, Python, PHYSICS_PACKAGES' versions, the CPU model and
    the flags that decide bf16 (AMX, AVX-512 BF16) and fp32 speed (AVX-512F, AVX2), torch's thread
    count, the precision."""
    here = Path(__file__).resolve().parent

    def git(*args):
        try:
            out = subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True,
                                 timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None
    commit = git("rev-parse", "HEAD")
    changes = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"commit": commit, "local_changes": None if changes is None else bool(changes),
            "torch": torch.__version__, "python": platform.python_version(),
            **{name: installed_version(name) for name in PHYSICS_PACKAGES}, **cpu_identity(),
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
            "device": str(device), "threads": torch.get_num_threads(), "precision": precision}


def record_provenance(path: Path, env_steps: int, run_info: dict, run_id: str = ""):
    """run.json: the run's id and one entry per start or resume of the run ({"env_steps": where
    it began, "started": UTC time, **provenance}), so a run continued on another machine or commit
    says so."""
    runs = json.loads(path.read_text())["runs"] if path.exists() else []
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    entry = {"env_steps": env_steps, "started": started, **run_info}
    record = {"run_id": run_id, "runs": runs + [entry]} if run_id else {"runs": runs + [entry]}
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(record, indent=1)))


# --- the loop's bookkeeping: episodes, rows, checkpoints, console -----------------------------

def open_run_dir(run, where, quiet: bool, what_ran: str, *, load_checkpoint, checkpoint_state,
                 restore, measure) -> "Bookkeeping":
    """The run directory of `run` (a c2rl.Run) before its loop: checked (nothing written yet), its
    costs measured (measure() -> seconds per update and per acting step, before any state is
    restored or saved), locked, then restored from its checkpoint on --resume (restore(run, ckpt))
    or given its first one (checkpoint_state(run)), and config.json and run.json written -> the
    Bookkeeping the loop reports to. A resumed run that had already finished comes back with
    book.done set and its directory unchanged."""
    cfg, device = run.cfg, run.device
    rundir = RunDir(cfg, where, load_checkpoint)  # checks only: a bad directory stays as it was
    try:  # the lock is released however this ends (acquire() takes it below)
        warning = "" if quiet or device.type != "cpu" else threads_warning(torch.get_num_threads())
        update_s, step_s = measure()
        rundir.acquire()  # the first write: the lock file
        book = Bookkeeping(run, rundir, quiet, checkpoint_state)
        if rundir.ckpt is not None:
            try:
                restore(run, rundir.ckpt)
            except (RuntimeError, KeyError, ValueError) as e:
                raise BadInput(f"--resume {rundir.path}: the checkpoint does not fit this "
                               f"version's model ({str(e).splitlines()[0][:120]})") from None
            if rundir.record["finished"] and run.counters["env_steps"] >= cfg.steps:
                rundir.release()
                book.done = True
                return book  # nothing to do, nothing changed
            for ep in rundir.reopen(run.counters["episodes"]):
                run.replay.add(ep)
        else:
            rundir.prepare()
            rundir.checkpoint(checkpoint_state(run), None, 0.0)  # from now on, the directory resumes
        rundir.write_records(dataclasses.asdict(cfg), run.counters["env_steps"],
                             provenance(device, cfg.precision))
        book.start(update_s, step_s, what_ran, warning)
    except BaseException:
        rundir.release()
        raise
    return book


class Bookkeeping:
    """What the loop hands its results to: the run directory (episodes, checkpoints, videos),
    metrics.jsonl and TensorBoard, the console line and the progress bar with its ETA. Each hook
    is told what its phase did; the phase's duration is the time since the previous hook. As a
    context manager it gives an Interrupted and any failed write the --resume that continues the
    run, and closes the logs however it ends."""

    def __init__(self, run, rundir: RunDir, quiet: bool, checkpoint_state):
        """run: the c2rl.Run the loop trains; checkpoint_state: run -> the checkpoint's dict."""
        self.run, self.rundir, self.quiet, self.state = run, rundir, quiet, checkpoint_state
        self.resumed, self.done = rundir.ckpt is not None, False
        self.eval_return, self.progress, self.log = float("nan"), None, None

    def start(self, update_s: float, step_s: float, what_ran: str, warning: str = ""):
        run, cfg, counters = self.run, self.run.cfg, self.run.counters
        self.log = Logger(self.rundir.path, self.quiet, cfg)
        eta = eta_seconds(cfg, counters["env_steps"], counters["evals"], update_s, step_s)
        resuming = f"resuming at {counters['env_steps']} of " if self.resumed else ""
        self.progress = Progress(cfg, counters["env_steps"], update_s, step_s, self.quiet)
        if not self.quiet:
            self.progress.write(
                f"c2rl: task {cfg.task} | method {cfg.method} | device {run.device} | "
                f"{what_ran} | {resuming}{cfg.steps} env steps | update {update_s:.2f} s | "
                f"acting step {1000 * step_s:.1f} ms | ETA {eta / 3600:.1f} h | "
                f"logdir {self.rundir.path}" + (f" | {warning}" if warning else ""))

    def __enter__(self):
        self.wall0, self.t0 = self.rundir.record["wall_s"], time.perf_counter()
        self.done0, self.mark = self.run.counters["env_steps"], self.t0
        return self

    def __exit__(self, kind, error, tb):
        self.progress.close()
        self.log.close()
        self.rundir.release()
        where = (f"at env step {self.run.counters['env_steps']}; continue with --resume "
                 f"{self.rundir.path}")
        if isinstance(error, KeyboardInterrupt):  # Interrupted, or Ctrl-C without main's handlers
            # no checkpoint of a half-done phase: the last one is consistent, a resume redoes it
            raise Interrupted(f"{error or 'SIGINT'} {where} (from its last checkpoint)") from None
        if isinstance(error, OSError):  # a full disk, a vanished directory: the checkpoint survives
            raise WriteFailed(f"cannot write to {self.rundir.path} "
                             f"({error.strerror or type(error).__name__}) {where}") from None
        return False

    def wall(self) -> float:
        return self.wall0 + time.perf_counter() - self.t0  # carried over resumes

    def _elapsed(self) -> float:
        now = time.perf_counter()
        elapsed, self.mark = now - self.mark, now
        return elapsed

    def evaluated(self, result: dict):
        counters, cfg = self.run.counters, self.run.cfg
        steps = sum(len(ep["reward"]) - 1 for eps in result["episodes"].values() for ep in eps)
        seconds = self._elapsed()
        self.progress.measured(step_s=seconds / steps)
        if cfg.video_every and counters["evals"] % cfg.video_every == 0:
            write_video(self.rundir.path / "videos" / f"eval_{counters['env_steps']:08d}.mp4",
                        result["episodes"]["eval_return"][0]["obs"])
        counters["evals"] += 1
        self.eval_return = result["mean_returns"]["eval_return"]
        self.log.write({"env_steps": counters["env_steps"], **result["mean_returns"],
                        "eval_s": seconds, "wall_s": self.wall()}, self.progress.write)
        self._elapsed()

    def collected(self, result: dict):
        counters, episode = self.run.counters, result["episode"]
        elapsed = self._elapsed()
        if not result["random"]:
            self.progress.measured(step_s=elapsed / (len(episode["reward"]) - 1))
        save_episode(self.rundir.episodes, counters["episodes"] - 1, episode)
        self.log.write({"env_steps": counters["env_steps"],
                        "train_return": float(episode["reward"].sum()),
                        **action_stats(episode["action"][1:]), "collect_s": elapsed})
        self.progress.show((len(episode["reward"]) - 1) * self.run.cfg.action_repeat,
                           counters["env_steps"], counters["evals"], float(episode["reward"].sum()))
        self._elapsed()

    def trained(self, row: dict, updates: int):
        counters, return_range = self.run.counters, self.run.return_range
        seconds = self._elapsed()
        self.progress.measured(update_s=seconds / updates)
        fps = (counters["env_steps"] - self.done0) / (time.perf_counter() - self.t0)
        self.log.write({"env_steps": counters["env_steps"], **row, "r_min": return_range.low,
                        "r_max": return_range.high, "fps": fps, "updates": updates,
                        "train_s": seconds})
        self._elapsed()

    def checkpoint(self):
        stop_if_signalled()  # a stop whose Interrupted was lost never passes a checkpoint
        self.rundir.checkpoint(self.state(self.run), self.log, self.wall())
        self._elapsed()

    def finished(self):
        self.rundir.record["finished"] = True
        self.checkpoint()

    def summary(self) -> dict:
        counters, path = self.run.counters, str(self.rundir.path)
        if self.done:  # a finished run, resumed: nothing ran
            return {"eval_return": float("nan"), "env_steps": counters["env_steps"], "logdir": path,
                    "seconds": 0.0, "already_finished": True}
        return {"eval_return": self.eval_return, "env_steps": counters["env_steps"], "logdir": path,
                "seconds": time.perf_counter() - self.t0, "wall_s": self.wall()}


def action_stats(actions: np.ndarray) -> dict:
    """An episode's actions [L, A] -> their mean and std over every step and dimension, and the
    fraction at the action box's edge (|a| > 0.99): a constant ±1 action is a collapsed actor."""
    return {"action_mean": float(actions.mean()), "action_std": float(actions.std()),
            "action_saturated": float((np.abs(actions) > 0.99).mean())}


# --- logging, videos, progress and the ETA ----------------------------------------------------

class Logger:
    """metrics.jsonl rows (every row carries env_steps), a one-line console summary, and TensorBoard
    events (charts/..., losses/...) when tensorboard is installed."""

    def __init__(self, logdir: Path, quiet: bool = False, cfg=None):
        self.path, self.quiet, self.tb, self.pending = logdir / "metrics.jsonl", quiet, None, []
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(logdir))
            if cfg is not None:
                table = "\n".join(f"|{k}|{v}|" for k, v in vars(cfg).items())
                self.tb.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        except ImportError:
            pass

    def write(self, row: dict, echo=None):
        row = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        self.pending.append(row)
        if echo and not self.quiet:
            echo(" | ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                            for k, v in row.items()))

    def flush_tensorboard(self):
        """Hand the rows written since the last checkpoint to TensorBoard: rows that a resume sets
        aside never reach it, so each step appears once."""
        if self.tb is not None:
            for row in self.pending:
                for k, v in row.items():
                    if k != "env_steps" and isinstance(v, (int, float)):
                        tag = f"losses/{k[5:]}" if k.startswith("loss_") else f"charts/{k}"
                        self.tb.add_scalar(tag, v, row["env_steps"])
            self.tb.flush()
        self.pending = []

    def close(self):
        if self.tb is not None:
            self.tb.close()


def write_video(path: Path, frames: np.ndarray, fps: int = 25):
    """uint8 [T, H, W, 3] -> mp4 (imageio-ffmpeg), shown at 4x size; written under a temporary
    name and renamed when whole, so a stopped or failed write leaves no truncated mp4. Ctrl-C to
    the process group stops ffmpeg too, and imageio-ffmpeg reports that as an OSError: after a
    signal it is the Interrupted it is."""
    import imageio_ffmpeg
    frames = frames.repeat(4, 1).repeat(4, 2)
    tmp, signals = path.with_name(path.stem + ".part.mp4"), len(SIGNALS_RECEIVED)
    writer = None
    try:
        writer = imageio_ffmpeg.write_frames(str(tmp), frames.shape[2:0:-1], fps=fps, quality=7)
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
        os.replace(tmp, path)
    except BaseException as e:
        if writer is not None:
            try:
                writer.close()  # ends ffmpeg
            except BaseException:
                pass
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError) and len(SIGNALS_RECEIVED) > signals:
            raise Interrupted(SIGNALS_RECEIVED[-1]) from None
        raise


def eta_seconds(cfg, env_steps: int, evals_done: int, update_s: float,
                step_s: float) -> float:
    """Seconds left: the updates, collection and evaluation episodes still to come, at the measured
    seconds per update and per acting step."""
    todo = max(0, cfg.steps - env_steps)
    trained = todo if env_steps >= cfg.prefill else max(0, cfg.steps - cfg.prefill)
    phases = trained // cfg.train_every
    evals = max(0, cfg.steps // cfg.eval_every + 1 - evals_done)
    acting = (todo + evals * cfg.eval_episodes * cfg.time_limit) / cfg.action_repeat
    return phases * cfg.train_steps * update_s + acting * step_s


class Progress:
    """The console: printed lines and a tqdm bar over env steps whose ETA comes from measured
    costs, seconds per update and per acting step (first the startup measurement, then the run's
    own running averages). A console whose reader left stops the run (ConsoleClosed)."""

    def __init__(self, cfg, done: int, update_s: float, step_s: float, quiet: bool):
        from tqdm import tqdm
        self.cfg, self.update_s, self.step_s = cfg, update_s, step_s
        self.bar = self._console(
            tqdm, total=cfg.steps, initial=done, unit="step", disable=quiet, dynamic_ncols=True,
            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")

    @staticmethod
    def _console(write, *args, **kw):
        try:
            return write(*args, **kw)
        except BrokenPipeError:
            raise ConsoleClosed(f"a closed {' and '.join(closed_consoles()) or 'console'} "
                                f"(Broken pipe)") from None

    def eta(self, env_steps: int, evals_done: int) -> float:
        return eta_seconds(self.cfg, env_steps, evals_done, self.update_s, self.step_s)

    def measured(self, update_s: float | None = None, step_s: float | None = None):
        if update_s is not None:
            self.update_s = 0.8 * self.update_s + 0.2 * update_s
        if step_s is not None:
            self.step_s = 0.8 * self.step_s + 0.2 * step_s

    def show(self, n: int, env_steps: int, evals_done: int, ret: float):
        left = self.eta(env_steps, evals_done)
        hms = f"{int(left // 3600)}:{int(left % 3600 // 60):02d}:{int(left % 60):02d}"
        self._console(self.bar.update, n)
        self._console(self.bar.set_postfix_str, f"ETA {hms}, ret {ret:.1f}")

    def write(self, text: str):
        self._console(self.bar.write, text)
        self._console(sys.stdout.flush)  # a closed pipe shows here, not at some later write

    def close(self):
        try:
            self.bar.close()
        except BrokenPipeError:  # already stopping; the closed console was noted
            closed_consoles()


# --- a shared machine -------------------------------------------------------------------------

def cpu_cores() -> int:
    """Cores this process may run on (a container's share, not the host's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def memory_available() -> int | None:
    """Bytes of memory free for a new allocation (/proc/meminfo's MemAvailable; the physical memory
    where that cannot be read), None where neither can."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def busy_cores(sample_s: float = 0.3) -> float | None:
    """Cores kept busy by other processes: the machine's non-idle share of CPU time over
    `sample_s` seconds of this process sleeping (/proc/stat), times its core count; None where
    /proc/stat cannot be read."""
    def totals():
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        return sum(fields), fields[3] + (fields[4] if len(fields) > 4 else 0)  # all, idle + iowait
    try:
        all0, idle0 = totals()
        time.sleep(sample_s)
        all1, idle1 = totals()
        cores = sum(line.startswith("cpu") for line in Path("/proc/stat").read_text().splitlines()) - 1
    except (OSError, ValueError, IndexError):
        return None
    return max(cores, 1) * (1 - (idle1 - idle0) / max(all1 - all0, 1))


def threads_warning(threads: int) -> str:
    """A one-line warning when `threads` exceeds the machine's cores, or the cores other processes
    leave idle ("" else): timed updates and the ETA then read slow because threads contend for
    cores, not because the machine is slow."""
    if threads > cpu_cores():
        return (f"warning: {threads} torch threads on {cpu_cores()} cores: they take turns on the "
                f"cores, and timings will read slow; --threads {cpu_cores()} or fewer")
    busy = busy_cores()
    if busy is None or busy < 0.5:
        return ""
    idle = max(cpu_cores() - round(busy), 0)
    if threads <= idle:
        return ""
    return (f"warning: {threads} torch thread{'s' if threads > 1 else ''} but only {idle} of "
            f"{cpu_cores()} cores idle ({busy:.1f} busy with other processes): timings will read "
            f"slow")
