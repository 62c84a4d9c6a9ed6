"""The project itself: the installed packages are the lock, CI runs the README's test command,
and every command the README and docs/ show parses with the program's own parser."""

import importlib.metadata
import re
import shlex

import pytest

import bench_c2rl
import c2rl
import experiments

from test_c2rl import HERE


# --- the environment the suite runs in, and the README and docs/ it is read with ------------------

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


DOCS = ["README.md", *sorted(str(p.relative_to(HERE)) for p in (HERE / "docs").rglob("*.md"))]


def readme_commands() -> list[list[str]]:
    """Every `python c2rl.py | experiments.py | bench_c2rl.py ...` command the README and the pages
    of docs/ show, in their bash blocks and inline, as [program, *argv]."""
    text = "\n".join((HERE / page).read_text() for page in DOCS)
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


def test_every_test_the_readme_names_is_in_the_suite():
    names = set(re.findall(r"`(test_\w+?)(\*?)`", "\n".join((HERE / page).read_text() for page in DOCS)))
    tests = [name for path in HERE.glob("test_*.py") for name in re.findall(r"^def (test_\w+)", path.read_text(), re.M)]
    assert names, "the README names no tests"
    missing = [n + star for n, star in names if not any(t == n or (star and t.startswith(n)) for t in tests)]
    assert not missing, missing
