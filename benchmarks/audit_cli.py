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

* ``cases_two``: part two's cases (damaged bags of every storage, a joint named twice,
  NaN and inf in bags, URDFs the parser half reads, exports with ``--force`` onto a
  user's file or an edited export, ``--out FILE/sub``, a full disk on a 2 MiB tmpfs
  where the audit may mount one, a 3-row data set);
* ``bag_fuzz`` and ``urdf_fuzz``: damage at many places of a bag of each storage, and
  odd values in every numeric attribute of a URDF.

    python benchmarks/audit_cli.py [--json FILE] [--skip-fuzz] [--part-two]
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
    from penndyn.cli import main
    from penndyn.cli._commands import build_parser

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


def _tests_helpers():
    """The tests' bag writer (rosbags' writers) and CRC re-encoder (the mcap library)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_bags import with_crcs, write_bag

    return write_bag, with_crcs


def _arm_urdf() -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from conftest import arm_urdf

    return arm_urdf("arm", (0.3, 0.25, 0.2), (1.2, 0.9, 0.5), 0.03, "zyy", (-3, -2, -2),
                    (3, 2, 2), (0.4, 0.3, 0.2))


def _bag_storages(root: Path, data) -> dict[str, Path]:
    """One bag of ``data`` per storage (and an MCAP with CRCs) under ``root``."""
    write_bag, with_crcs = _tests_helpers()
    names = ["joint1", "joint2", "joint3"]
    out = {}
    for storage in ("ros2-mcap", "ros2-mcap-crc", "ros2-sqlite3", "ros1"):
        kind = storage.removesuffix("-crc")
        path = root / (f"{storage}.bag" if kind == "ros1" else storage)
        write_bag(path, kind, data, names)
        if storage.endswith("-crc"):
            with_crcs(path)
        out[storage] = path
    return out


def _copy(source: Path, target: Path) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    if source.is_dir():
        shutil.copytree(source, target)
    else:
        shutil.copy(source, target)
    return target


def _bag_file(path: Path) -> Path:
    return path if path.is_file() else next(p for p in path.iterdir()
                                            if p.suffix in (".mcap", ".db3"))


def cases_two(root: Path) -> list[dict]:
    """Part two's cases (issue "Nothing lost, part two"): bags, URDFs, exports, a full
    disk, paths through a file, data too small to learn from."""
    import numpy as np

    from penndyn import robots as robots_mod
    from penndyn import sim

    rows = []
    os.chdir(root)

    def case(name, argv, want, guard=(), expect_in=None, warnings=0):
        before = {str(g): _hashes(Path(g)) for g in guard}
        code, err = _penndyn(*argv)
        after = {str(g): _hashes(Path(g)) if Path(g).exists() else None for g in guard}
        lines = [x for x in err.strip().splitlines() if x.strip() and "%|" not in x]
        warned = [x for x in lines if x.startswith("penndyn: warning: ")]
        errors = [x for x in lines if not x.startswith("penndyn: warning: ")]
        ok = (code == want and "Traceback" not in err and len(errors) <= 1
              and len(warned) >= warnings and before == after
              and (expect_in is None or expect_in in err))
        rows.append({"case": name, "exit": code, "expected": want, "files_unchanged":
                     before == after, "stderr": lines[-1][:200] if lines else "", "ok": ok})
        shown = (errors or warned or [""])[-1][:140]
        print(("ok   " if ok else "BAD  ") + name + (f": {shown}" if shown else ""))

    arm = robots_mod.load("robot-a")
    refs = sim.random_trajectories(arm, 1, 3.0, "mixed", seed=4)
    data = sim.simulate(arm, refs, 3.0, rate=100.0, seed=4)
    bags = _bag_storages(root / "bags", data)
    imp = ["--topic", "/joint_states", "--joints", "joint1,joint2,joint3"]
    for storage, path in bags.items():
        target = _bag_file(path)
        raw = bytearray(target.read_bytes())
        middle = len(raw) // 2
        raw[middle:middle + 500] = np.random.default_rng(0).integers(0, 256, 500,
                                                                      np.uint8).tobytes()
        damaged = _copy(path, root / "damaged" / path.name)
        _bag_file(damaged).write_bytes(bytes(raw))
        case(f"{storage}: 500 bytes overwritten mid-bag", ["data", "import", str(damaged),
             *imp, "--out", "dmg.npz"], 2, [damaged], "damaged")
    write_bag, _ = _tests_helpers()
    twice = write_bag(root / "twice", "ros2-mcap", data, ["joint1", "joint2", "joint3"],
                      extra_joint="joint2")
    case("a JointState naming a joint twice", ["data", "import", str(twice), *imp, "--out",
         "twice.npz"], 2, [twice], "twice")
    for storage in ("ros2-mcap", "ros2-sqlite3", "ros1"):
        for field, value in (("position", float("nan")), ("effort", float("inf"))):
            path = root / "nonfinite" / (f"{storage}-{field}.bag" if storage == "ros1"
                                         else f"{storage}-{field}")
            write_bag(path, storage, data, ["joint1", "joint2", "joint3"],
                      overrides={(40, field, 1): value})
            case(f"{storage}: {value} in {field}", ["data", "import", str(path), *imp,
                 "--out", "nf.npz"], 2, [path], "joint joint2")
            case(f"{storage}: {value} in {field}, --drop-nonfinite", ["data", "import",
                 str(path), *imp, "--drop-nonfinite", "--out", f"nf-{storage}-{field}.npz"],
                 0, [path])
    urdf = _arm_urdf()
    (root / "latin.urdf").write_bytes(urdf.replace('name="arm"', 'name="bras-m\u00e9canique"'
                                                   ).encode("latin-1"))
    (root / "nanmass.urdf").write_text(urdf.replace('<mass value="1.2"/>',
                                                    '<mass value="nan"/>'))
    for name, message in (("latin.urdf", "not UTF-8"), ("nanmass.urdf", "mass [nan]")):
        case(f"URDF {name}", ["train", "d.npz", "--model", "penn", "--mass-model", "chain",
             "--robot", name, "--epochs", "1", "--out", f"u-{name}"], 2, [root / name],
             message)
    # exports: a user's file and a penndyn folder the user edited, --force or not
    (root / "user.onnx").write_bytes(b"the user's network\n")
    case("export --format onnx --force onto a user's .onnx", ["export", "m", "--format",
         "onnx", "--out", "user.onnx", "--force"], 2, [root / "user.onnx"], "penndyn wrote")
    _penndyn("export", "m", "--format", "arduino", "--target", "arduino-mega", "--out", "ard")
    listed = json.loads((root / "ard" / "penndyn.json").read_text())["files"]
    edited = root / "ard" / sorted(listed)[0]
    edited.write_bytes(edited.read_bytes() + b"// the user's change\n")
    board = ["--format", "arduino", "--target", "arduino-mega"]
    case("export --format arduino --force onto an edited export", ["export", "m", *board,
         "--out", "ard", "--force"], 2, [root / "ard"], "changed since")
    case("export --format arduino onto a new folder", ["export", "m", *board, "--out",
         "ard2"], 0)
    case("export --force onto its own unchanged folder", ["export", "m", *board, "--out",
         "ard2", "--force"], 0)
    (root / "plain").write_text("a file\n")
    case("--out FILE/sub", ["train", "d.npz", "--model", "penn", "--epochs", "1", "--out",
         "plain/sub"], 1, [root / "plain"], "it is a file")
    (root / "tiny.csv").write_text("q1,qd1,qdd1,tau1\n" + "".join(
        f"{0.1 * i},0.2,0,{1 + i}\n" for i in range(3)))
    _penndyn("data", "import", "tiny.csv", "--robot-dof", "1", "--rate", "100", "--out",
             "tiny.npz")
    case("a 3-row CSV trained", ["train", "tiny.npz", "--model", "penn", "--epochs", "1",
         "--out", "tinym"], 0, warnings=1)
    disk = _full_disk(root)
    if disk is not None:
        case("a full disk (2 MiB tmpfs)", ["simulate", "--robot", "robot-a", "--seconds",
             "20", "--trajectories", "10", "--out", str(disk / "x.npz")], 1, [],
             f"cannot use {disk / 'x.npz'}")
        subprocess.run(["umount", str(disk)], capture_output=True)
    else:
        print("skip a full disk: mounting a tmpfs needs root")
    return rows


def _full_disk(root: Path) -> Path | None:
    disk = root / "tmpfs"
    disk.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)],
                       capture_output=True)
    return disk if p.returncode == 0 else None


def bag_fuzz(root: Path, trials: int = 12) -> list[dict]:
    """Damage at ``trials`` places of each bag (500 random bytes, 4 random bytes, one
    flipped bit), imported in process: a traceback, or exit 0 with data other than the
    clean bag's, is what this looks for. Where the storage has no checksum over message
    data (ROS 1, sqlite3, MCAP without CRCs), a change inside a value cannot be seen by
    any reader: those are counted apart as ``undetectable``."""
    import numpy as np

    from penndyn import robots as robots_mod
    from penndyn import sim
    from penndyn.cli import main as cli
    from penndyn.data import Dataset

    arm = robots_mod.load("robot-a")
    refs = sim.random_trajectories(arm, 1, 3.0, "mixed", seed=4)
    data = sim.simulate(arm, refs, 3.0, rate=100.0, seed=4)
    imp = ["--topic", "/joint_states", "--joints", "joint1,joint2,joint3"]

    def run(path, out):
        try:
            with contextlib.redirect_stderr(io.StringIO()), \
                    contextlib.redirect_stdout(io.StringIO()):
                code = cli(["data", "import", str(path), *imp, "--out", str(out)])
        except BaseException as exc:  # noqa: BLE001 (what the fuzz looks for)
            return "traceback: " + type(exc).__name__, None
        return code, Dataset.load(out) if code == 0 else None

    rows = []
    for storage, clean in _bag_storages(root / "fuzzbags", data).items():
        _, reference = run(clean, root / "fuzz-ref.npz")
        for kind, width in (("500 bytes", 500), ("4 bytes", 4), ("1 bit", 0)):
            for trial in range(trials):
                work = root / "fuzzwork"
                shutil.rmtree(work, ignore_errors=True)
                work.mkdir()
                path = _copy(clean, work / clean.name)
                target = _bag_file(path)
                raw = bytearray(target.read_bytes())
                rng = np.random.default_rng(trial)
                at = int(len(raw) * (0.05 + 0.9 * trial / max(trials - 1, 1)))
                if width:
                    raw[at:at + width] = rng.integers(0, 256, len(raw[at:at + width]),
                                                      np.uint8).tobytes()
                else:
                    raw[at] ^= 1 << int(rng.integers(8))
                target.write_bytes(bytes(raw))
                (root / "fuzz.npz").unlink(missing_ok=True)
                code, got = run(path, root / "fuzz.npz")
                if got is not None:
                    same = (len(got) == len(reference) and np.array_equal(got.q, reference.q)
                            and np.array_equal(got.tau_m, reference.tau_m))
                    verdict = ("same" if same else "silently wrong" if storage ==
                               "ros2-mcap-crc" else "undetectable")
                else:
                    verdict = code if isinstance(code, str) else f"exit {code}"
                rows.append({"storage": storage, "damage": kind, "at": at,
                             "result": verdict})
    return rows


def _sane(model) -> bool:
    """A robot that could exist: inertias finite, masses >= 0, inertia matrices
    positive semidefinite, friction >= 0, lower limits <= upper, nothing over 1e9."""
    import numpy as np

    for j in range(1, model.njoints):
        i = model.inertias[j]
        values = np.array([i.mass, *i.lever, *np.ravel(i.inertia)])
        if (not np.all(np.isfinite(values)) or i.mass < 0 or np.abs(values).max() > 1e9
                or np.linalg.eigvalsh(i.inertia)[0] < -1e-9):
            return False
    friction = np.concatenate([model.damping, model.friction])
    lo, hi = np.asarray(model.lowerPositionLimit), np.asarray(model.upperPositionLimit)
    return bool(np.all(np.isfinite(friction)) and friction.min() >= 0
                and friction.max() <= 1e9 and np.all(lo <= hi)
                and np.abs(np.concatenate([lo, hi])).max() <= 1e9)


def urdf_fuzz(root: Path) -> list[dict]:
    """Every numeric attribute of a 3-link URDF set to nan, inf, -1, 1e308, abc and
    empty, loaded in process: a traceback, or a robot loaded that could not exist
    (``_sane``), is what this looks for."""
    import re

    from penndyn import robots as robots_mod
    from penndyn.errors import PenndynError

    text = _arm_urdf()
    spots = [m for m in re.finditer(r'(\w+)="([-0-9. e]+)"', text)]
    rows = []
    for k, spot in enumerate(spots):
        for value in ("nan", "inf", "-1", "1e308", "abc", ""):
            path = root / "fuzz.urdf"
            path.write_text(text[:spot.start(2)] + value + text[spot.end(2):])
            try:
                with contextlib.redirect_stderr(io.StringIO()):
                    robot = robots_mod.from_urdf(path)
                result = "loaded" if _sane(robot.model) else "silently wrong"
            except PenndynError:
                result = "refused"
            except BaseException as exc:  # noqa: BLE001 (what the fuzz looks for)
                result = "traceback: " + type(exc).__name__
            rows.append({"attribute": spot.group(1), "at": k, "value": value,
                         "result": result})
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--skip-fuzz", action="store_true")
    parser.add_argument("--part-two", action="store_true",
                        help="only part two's cases and the bag and URDF fuzz")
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
        listed = ([] if args.part_two else cases(root)) + cases_two(root)
        fuzzed = [] if args.skip_fuzz or args.part_two else fuzz(root)
        bags = [] if args.skip_fuzz else bag_fuzz(root)
        urdfs = [] if args.skip_fuzz else urdf_fuzz(root)
    good = sum(r["ok"] for r in listed)
    tracebacks = sum(str(r["result"]).startswith("traceback") for r in fuzzed + bags + urdfs)
    wrong = sum(r["result"] == "silently wrong" for r in bags + urdfs)
    print(f"cases: {good} of {len(listed)} behave")
    if fuzzed or bags:
        print(f"fuzz: {len(fuzzed) + len(bags) + len(urdfs)} runs, {tracebacks} tracebacks")
        for storage in sorted({r["storage"] for r in bags}):
            mine = [r["result"] for r in bags if r["storage"] == storage]
            tally = {v: mine.count(v) for v in sorted(set(mine))}
            print(f"bag fuzz {storage}: {len(mine)} damaged bags: {tally}")
        tally = {v: [r["result"] for r in urdfs].count(v)
                 for v in sorted({r["result"] for r in urdfs})}
        print(f"URDF fuzz: {len(urdfs)} URDFs: {tally}")
        print(f"silently wrong: {wrong}")
    for r in bags + urdfs:
        if r["result"] == "silently wrong" or str(r["result"]).startswith("traceback"):
            print("BAD  " + json.dumps(r))
    print(f"{time.time() - started:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"cases": listed, "fuzz": fuzzed, "bags": bags,
                                         "urdfs": urdfs}, indent=1) + "\n")
    return 0 if good == len(listed) and tracebacks == 0 and wrong == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
