"""Audit of bad input and users' files through the command line (issue "Nothing lost").

Two parts, each case in a scratch folder:

* ``cases``: the cases the issue lists (a user's folder as --out with and without
  --force, a bad argument with --force, --out ., a folder without search.json, export
  onto a user's file, the hangs, the tracebacks), each with the files it must not touch
  hashed before and after;
* ``fuzz``: ``nan``, ``abc``, ``-1`` and ``1e308`` on every value-taking option of every
  command (in process, each cut after 6 s of work once its value was accepted).

A case behaves when it ends with the expected exit status (2 for bad input, 1 for the
environment), at most one line on stderr, no traceback, and its guarded files unchanged;
a fuzz run behaves when it raises nothing out of ``main``.

    python benchmarks/audit_cli.py [--json FILE] [--skip-fuzz]
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path


def _penndyn(*argv: str, timeout: float = 300) -> tuple[object, str]:
    try:
        p = subprocess.run([sys.executable, "-m", "penndyn", *argv], capture_output=True,
                           text=True, timeout=timeout)
        return p.returncode, p.stderr
    except subprocess.TimeoutExpired:
        return "timeout", ""


def _hashes(path: Path) -> dict[str, str]:
    if path.is_file():
        return {path.name: hashlib.sha256(path.read_bytes()).hexdigest()}
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _user_folder(path: Path, names=("notes.txt", "config.json", "metrics.json",
                                    "train_log.jsonl", "data.npz", "report.md")) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for name in names:
        (path / name).write_text(f"the user's {name}\n")
    return path


def _edited_model(src: Path, dst: Path, **model) -> Path:
    shutil.copytree(src, dst)
    config = json.loads((dst / "config.json").read_text())
    config["model"].update(model)
    (dst / "config.json").write_text(json.dumps(config))
    return dst


def cases(root: Path) -> list[dict]:
    """The issue's cases; ``root`` holds the fixtures (a data set, a model)."""
    rows = []

    def case(name, argv, want, guard=(), timeout=300):
        before = {str(g): _hashes(Path(g)) for g in guard}
        code, err = _penndyn(*argv, timeout=timeout)
        after = {str(g): _hashes(Path(g)) if Path(g).exists() else None for g in guard}
        lines = [x for x in err.strip().splitlines() if x.strip() and "%|" not in x]
        ok = (code == want and "Traceback" not in err and len(lines) <= 1
              and before == after)
        rows.append({"case": name, "exit": code, "expected": want, "files_unchanged":
                     before == after, "stderr": lines[-1][:200] if lines else "", "ok": ok})
        print(("ok   " if ok else "BAD  ") + name + (f": {lines[-1][:120]}" if lines else ""))

    os.chdir(root)
    tiny = ["--seconds", "2", "--trajectories", "3", "--rate", "50"]
    _penndyn("simulate", "--robot", "robot-a", "--kind", "sinusoid", *tiny, "--out",
             "moving.npz")
    case("run --out a user's folder", ["run", *tiny[:4], "--epochs", "1", "--eval-seconds",
         "1", "--out", "runout"], 2, [_user_folder(root / "runout")])
    case("train --force onto a user's folder", ["train", "d.npz", "--model", "penn",
         "--epochs", "1", "--force", "--out", "trainforce"], 2,
         [_user_folder(root / "trainforce")])
    case("train --force --alpha abc onto a model", ["train", "d.npz", "--model", "penn",
         "--epochs", "1", "--force", "--alpha", "abc", "--out", "m"], 2, [root / "m"])
    case("train --force: data TS-PENN refuses", ["train", "moving.npz", "--model", "tspenn",
         "--epochs", "1", "--force", "--out", "m"], 2, [root / "m"])
    here = _user_folder(root / "cwd")
    os.chdir(here)
    case("train --out . in a user's folder", ["train", str(root / "d.npz"), "--model",
         "penn", "--epochs", "1", "--force", "--out", "."], 2, [here])
    os.chdir(root)
    case("train --out a folder without weights", ["train", "d.npz", "--model", "penn",
         "--epochs", "1", "--out", "noweights"], 2,
         [_user_folder(root / "noweights", ("config.json", "metrics.json",
                                             "train_log.jsonl"))])
    s = root / "searchout"
    (s / "children").mkdir(parents=True)
    (s / "children" / "mine.txt").write_text("x")
    case("search --out a folder without search.json", ["search", "d.npz", "--trials", "1",
         "--epochs", "1", "--out", str(s)], 2, [s])
    (root / "c.txt").write_text("the user's file\n")
    (root / ".c.txt.old").mkdir()
    (root / ".c.txt.old" / "keep").write_text("keep")
    case("export --force onto a user's file", ["export", "m", "--target", "host", "--out",
         "c.txt", "--force"], 2, [root / "c.txt", root / ".c.txt.old"])
    case("simulate --kp nan", ["simulate", "--kp", "nan", "--out", "x.npz"], 2, timeout=60)
    case("simulate --friction 1e6 (a stiff loop)", ["simulate", *tiny[:4], "--friction",
         "1e6", "--out", "x.npz"], 2, timeout=120)
    big = _edited_model(root / "m", root / "bigcfg", hidden=[16384, 16384])
    case("evaluate: 16384-wide config beside small weights", ["evaluate", str(big), "d.npz"],
         2, [big])
    (root / "afile").write_text("f")
    case("train --out a file", ["train", "d.npz", "--model", "penn", "--out", "afile"], 2,
         [root / "afile"])
    case("--out whose parent is a file", ["simulate", *tiny[:4], "--out", "afile/x.npz"], 1,
         [root / "afile"])
    (root / "jdir").mkdir()
    case("--json onto a folder", ["simulate", *tiny[:4], "--out", "y.npz", "--json",
         "jdir"], 2)
    for flag in ("--seconds", "--hold", "--via-step"):
        for value in ("nan", "inf"):
            case(f"simulate {flag} {value}", ["simulate", flag, value, "--out", "z.npz"], 2)
    for argv in (["search", "--lam", "nan"], ["simulate", "--rate", "1e12", "--out", "z.npz"],
                 ["train", "d.npz", "--model", "penn", "--threads", "0", "--out", "m3"],
                 ["latency", "m", "--reps", "0"]):
        case(" ".join(argv[:3]), argv, 2)
    (root / "bad.csv").write_bytes(b"t,q1,tau1\n\xff\xfe,1,0\n")
    case("a CSV that is not UTF-8", ["data", "import", "bad.csv", "--robot-dof", "1",
         "--out", "bad.npz"], 2)
    (root / "ok.csv").write_text("t,q1,tau1\n0,0,0\n0.01,0,0\n")
    case("--map 'q=pos_{j}'", ["data", "import", "ok.csv", "--robot-dof", "1", "--map",
         "q=pos_{j}", "--out", "ok.npz"], 2)
    case("--savgol-window -5", ["data", "import", "ok.csv", "--robot-dof", "1",
         "--savgol-window", "-5", "--out", "ok.npz"], 2)
    typed = _edited_model(root / "m", root / "typed", alpha="big")
    case("config.json value of the wrong type", ["evaluate", str(typed), "d.npz"], 2, [typed])
    bad = root / "badsearch"
    bad.mkdir()
    (bad / "search.json").write_text("{not json")
    case("search --resume of a broken search.json", ["search", "--resume", str(bad)], 2, [bad])
    (root / "table.json").write_text('{"rows": 3}')
    case("nas-bench compare of a bad table", ["nas-bench", "compare", "--table",
         "table.json"], 2)
    case("nas-bench build --out a user's file", ["nas-bench", "build", "--out", "c.txt"], 2,
         [root / "c.txt"])
    huge = _edited_model(root / "m", root / "huge", alpha=1e300)
    case("export: constants float32 cannot hold", ["export", str(huge), "--target", "host",
         "--out", "hugec"], 2, [huge])
    p = subprocess.run(f"{sys.executable} -m penndyn robots | head -1", shell=True,
                       capture_output=True, text=True)
    ok = not p.stderr.strip()
    rows.append({"case": "penndyn robots | head -1", "exit": p.returncode, "expected": 0,
                 "files_unchanged": True, "stderr": p.stderr.strip()[:200], "ok": ok})
    print(("ok   " if ok else "BAD  ") + "penndyn robots | head -1")
    return rows


class _Cut(BaseException):
    pass


def fuzz(root: Path, values=("nan", "abc", "-1", "1e308"), seconds: int = 6) -> list[dict]:
    """Odd values on every option, in process; a run that outlives ``seconds`` accepted
    its value and was working (cut by SIGALRM)."""
    from penndyn.cli import main  # noqa: PLC0415
    from penndyn.cli._commands import build_parser  # noqa: PLC0415

    base = {"train": ["d.npz", "--model", "penn", "--epochs", "1", "--out", "OUT"],
            "evaluate": ["m", "d.npz"], "control": ["m", "--robot", "robot-a"],
            "export": ["m", "--out", "OUT"], "latency": ["m"],
            "search": ["d.npz", "--trials", "1", "--epochs", "1", "--out", "OUT"],
            "baseline": ["d.npz", "--out", "OUT"], "data info": ["d.npz"],
            "data import": ["d.npz", "--out", "OUT.npz"],
            "simulate": ["--seconds", "1", "--trajectories", "1", "--out", "OUT.npz"],
            "run": ["--seconds", "1", "--trajectories", "3", "--epochs", "1",
                    "--eval-seconds", "1", "--out", "OUT"],
            "reproduce": ["table1", "--quick", "--out", "OUT"],
            "nas-bench compare": ["--seeds", "1"], "nas-bench build": ["--out", "OUT"]}

    def commands(parser, prefix):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        for action in subs:
            for name, sub in action.choices.items():
                yield from commands(sub, [*prefix, name])
        if not subs:
            yield prefix, [a for a in parser._actions if a.option_strings and a.nargs != 0
                           and not isinstance(a, argparse._HelpAction)]

    def cut(*_):
        raise _Cut

    signal.signal(signal.SIGALRM, cut)
    os.chdir(root)
    rows, n = [], 0
    for prefix, actions in commands(build_parser(), []):
        for action in actions:
            flag = action.option_strings[-1]
            for value in values:
                n += 1
                argv = [*prefix, *(x.replace("OUT", f"f{n}") for x in base.get(
                    " ".join(prefix), []))]
                if flag in argv:
                    i = argv.index(flag)
                    del argv[i:i + 2]
                argv += [flag, value]
                signal.alarm(seconds)
                try:
                    with contextlib.redirect_stderr(io.StringIO()), \
                            contextlib.redirect_stdout(io.StringIO()):
                        result = main(argv)
                except _Cut:
                    result = "working"
                except BaseException as exc:  # noqa: BLE001 (what the audit looks for)
                    result = "traceback: " + "".join(
                        traceback.format_exception_only(exc)).strip()[:200]
                finally:
                    signal.alarm(0)
                rows.append({"argv": argv, "result": result})
    bad = [r for r in rows if str(r["result"]).startswith("traceback")]
    for r in bad:
        print("BAD  " + " ".join(r["argv"]) + ": " + r["result"])
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--skip-fuzz", action="store_true")
    args = parser.parse_args()
    if args.json:
        args.json = args.json.resolve()  # the audit runs in a scratch folder
    started = time.time()
    with tempfile.TemporaryDirectory(prefix="penndyn-audit-") as tmp:
        root = Path(tmp)
        os.chdir(root)
        _penndyn("simulate", "--robot", "robot-a", "--seconds", "4", "--trajectories", "4",
                 "--rate", "50", "--out", "d.npz")
        _penndyn("train", "d.npz", "--model", "penn", "--hidden", "8,8", "--epochs", "2",
                 "--out", "m")
        listed = cases(root)
        fuzzed = [] if args.skip_fuzz else fuzz(root)
    good = sum(r["ok"] for r in listed)
    tracebacks = sum(str(r["result"]).startswith("traceback") for r in fuzzed)
    print(f"cases: {good} of {len(listed)} behave")
    if fuzzed:
        print(f"fuzz: {len(fuzzed)} runs, {tracebacks} tracebacks")
    print(f"{time.time() - started:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"cases": listed, "fuzz": fuzzed}, indent=1) + "\n")
    return 0 if good == len(listed) and tracebacks == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
