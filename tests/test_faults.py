"""Fault injection: a kill at every write step of a training run, then what a user does
next (resume, or load what is there), must end in the weights of an uninterrupted run."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch

from penndyn import sim, train
from penndyn.models import ModelConfig, ModelConfigError
from penndyn.train import _folder

CONFIG = ModelConfig("tspenn", 3, hidden=(8, 8), gravity_hidden=(8,))
_REAL_REPLACE = os.replace
FAST = train.TrainConfig(epochs=4, static_epochs=2, refine_epochs=2, batch_size=512,
                         checkpoint_every=2)


class Killed(BaseException):
    """Stands for SIGKILL: not an Exception, so nothing in penndyn catches it."""


@pytest.fixture(scope="module")
def data(friction_robot):
    refs = sim.random_trajectories(friction_robot, 4, 4.0, "mixed", seed=5)
    return sim.simulate(friction_robot, refs, 4.0, rate=40.0)


@pytest.fixture(scope="module")
def whole(data, tmp_path_factory):
    return train.train(data, CONFIG, FAST, out=tmp_path_factory.mktemp("whole") / "m")


def _counting_replace(monkeypatch, fail_at: int | None, after: bool):
    """Patch os.replace: count calls; the ``fail_at``-th raises Killed (before the rename,
    or just after it with ``after``)."""
    real = os.replace
    calls = {"n": 0}

    def replace(src, dst, *a, **kw):
        calls["n"] += 1
        if calls["n"] == fail_at and not after:
            raise Killed
        real(src, dst, *a, **kw)
        if calls["n"] == fail_at and after:
            raise Killed

    monkeypatch.setattr(os, "replace", replace)
    return calls


def _state(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_a_kill_at_every_rename_then_resume_gives_the_same_weights(data, whole, tmp_path,
                                                                      monkeypatch):
    calls = _counting_replace(monkeypatch, None, False)
    train.train(data, CONFIG, FAST, out=tmp_path / "count")
    renames = calls["n"]
    assert renames >= 8  # checkpoints, weights, metrics, manifests
    expected = _state(whole.model)
    for after in (False, True):
        for k in range(1, renames + 1):
            out = tmp_path / f"k{k}{'a' if after else 'b'}"
            _counting_replace(monkeypatch, k, after)
            with pytest.raises(Killed):
                train.train(data, CONFIG, FAST, out=out)
            monkeypatch.setattr(os, "replace", _REAL_REPLACE)
            if (out / _folder.CHECKPOINT).exists():
                model = train.train(data, CONFIG, FAST, out=out, resume=True).model
            elif (out / _folder.WEIGHTS).exists():
                model = _folder.load_model(out)
            else:
                model = train.train(data, CONFIG, FAST, out=out).model
            got = _state(model)
            assert all(torch.equal(expected[n], got[n]) for n in expected), (k, after)
            leftovers = [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
            assert not leftovers, (k, after, leftovers)


def test_a_damaged_checkpoint_is_refused_in_one_line(data, tmp_path, monkeypatch):
    out = tmp_path / "m"
    real_append = train._state.append_log

    def stop(out_dir, record):
        real_append(out_dir, record)
        if record["phase"] == "dynamics" and record["epoch"] == 2:
            raise Killed

    monkeypatch.setattr(train._state, "append_log", stop)
    with pytest.raises(Killed):
        train.train(data, CONFIG, FAST, out=out)
    monkeypatch.setattr(train._state, "append_log", real_append)
    path = out / _folder.CHECKPOINT
    raw = bytearray(path.read_bytes())
    raw[-3] ^= 0xFF  # one flipped bit in a tensor
    path.write_bytes(bytes(raw))
    with pytest.raises(ModelConfigError, match="SHA-256"):
        train.train(data, CONFIG, FAST, out=out, resume=True)
    path.write_bytes(_folder.tensors_to_bytes({"x": torch.zeros(2)}))  # an older checkpoint
    with pytest.raises(ModelConfigError, match="not a checkpoint of this penndyn"):
        train.train(data, CONFIG, FAST, out=out, resume=True)
    path.write_bytes(b"\xff" * 8 + b"{}")
    with pytest.raises(ModelConfigError, match="corrupt or not safetensors"):
        train.train(data, CONFIG, FAST, out=out, resume=True)


def test_weights_that_do_not_fit_the_config_are_refused_before_allocation(data, whole,
                                                                           tmp_path):
    folder = tmp_path / "m"
    shutil.copytree(whole.folder, folder)
    meta = json.loads((folder / "config.json").read_text())
    meta["model"]["hidden"] = [16384, 16384]  # 1 GB of float32 if it were built
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ModelConfigError, match="has shape"):
        _folder.load_model(folder)


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--seconds", "nan", "--out", "d.npz"], "--seconds: must be finite"),
    (["simulate", "--hold", "inf", "--out", "d.npz"], "--hold: must be finite"),
    (["simulate", "--rate", "1e12", "--out", "d.npz"], "--rate: must be <= 1e+06"),
    (["simulate", "--via-step", "nan", "--out", "d.npz"], "--via-step: must be finite"),
    (["simulate", "--trajectories", "2.5", "--out", "d.npz"], "an integer is needed"),
    (["simulate", "--rate", "1e5", "--seconds", "1e4", "--out", "d.npz"], "1e+09 samples"),
    (["train", "d.npz", "--threads", "0", "--out", "m"], "--threads: must be >= 1"),
    (["latency", "m", "--reps", "0"], "--reps: must be >= 1"),
    (["search", "--lam", "nan"], "--lam: must be finite"),
])
def test_bad_numbers_are_one_line_usage_errors(argv, message, tmp_path, monkeypatch, capsys):
    from penndyn.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("penndyn: error: ") and err.count("\n") == 1 and message in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_states_are_checked_at_every_entry_point():
    from penndyn.errors import DataError
    from penndyn.models import PENN, NumpyTorque, predict

    model = PENN(3, hidden=(8,))
    ok = np.zeros((2, 3))
    for call in (lambda **a: predict(model, **a), lambda **a: NumpyTorque(model)(**a)):
        with pytest.raises(DataError, match="q has 5 joints, the model expects 3"):
            call(q=np.zeros((2, 5)), qd=ok, qdd=ok)
        with pytest.raises(DataError, match="qd contains NaN or inf"):
            call(q=ok, qd=np.full((2, 3), np.nan), qdd=ok)
        with pytest.raises(DataError, match="qdd has 1 rows"):
            call(q=ok, qd=ok, qdd=np.zeros((1, 3)))


def _failing_fsync(monkeypatch, fail_at: int | None):
    """Patch os.fsync: count calls on files; the ``fail_at``-th raises ENOSPC, as a full
    disk does when the data cannot be written out."""
    import errno
    import stat

    real = os.fsync
    calls = {"n": 0}

    def fsync(fd):
        if stat.S_ISREG(os.fstat(fd).st_mode):
            calls["n"] += 1
            if calls["n"] == fail_at:
                raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return calls, real


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_full_disk_at_every_write_then_resume_gives_the_same_weights(data, whole, tmp_path,
                                                                        monkeypatch):
    """ENOSPC at each fsync of a run (checkpoints, weights, metrics, manifest, log lines):
    the error reaches the caller, no temporary file or lock is left, an old model that
    --force was replacing is unchanged, and once space is back, resume (or training
    again) ends in the weights of an uninterrupted run."""
    calls, real = _failing_fsync(monkeypatch, None)
    train.train(data, CONFIG, FAST, out=tmp_path / "count")
    writes = calls["n"]
    assert writes >= 10
    expected = _state(whole.model)
    old = tmp_path / "old"
    shutil.copytree(whole.folder, old)
    before = _files(old)
    for k in range(1, writes + 1):
        out = tmp_path / f"k{k}"
        _failing_fsync(monkeypatch, k)
        with pytest.raises(OSError, match="No space left"):
            train.train(data, CONFIG, FAST, out=out)
        if k % 4 == 1:  # a replacement cut by a full disk leaves the old model as it was
            with pytest.raises(OSError, match="No space left"):
                _failing_fsync(monkeypatch, k)
                train.train(data, CONFIG, FAST, out=old, force=True)
            assert _files(old) == before, k
            # beside it only locks and the resumable staging folder, no half-swapped copy
            hidden = {p.name for p in tmp_path.iterdir() if p.name.startswith(".")
                      and not p.name.endswith(".lock")}
            assert hidden <= {".old.partial"}, (k, hidden)
        monkeypatch.setattr(os, "fsync", real)
        leftovers = [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
        assert not leftovers, (k, leftovers)
        if (out / _folder.CHECKPOINT).exists():
            model = train.train(data, CONFIG, FAST, out=out, resume=True).model
        else:
            model = train.train(data, CONFIG, FAST, out=out, force=True).model
        got = _state(model)
        assert all(torch.equal(expected[n], got[n]) for n in expected), k
    retried = train.train(data, CONFIG, FAST, out=old, force=True).model  # space is back
    assert all(torch.equal(expected[n], v) for n, v in _state(retried).items())
    assert not (tmp_path / ".old.partial").exists()


def test_a_full_disk_is_one_line_exit_1_from_the_cli(data, tmp_path, monkeypatch, capsys):
    from penndyn.cli import main

    data.save(tmp_path / "d.npz")
    _failing_fsync(monkeypatch, 3)
    code = main(["train", str(tmp_path / "d.npz"), "--model", "tspenn", "--hidden", "8,8",
                 "--epochs", "2", "--out", str(tmp_path / "m")])
    err = "".join(line + "\n" for line in capsys.readouterr().err.splitlines()
                  if not line.startswith("penndyn: warning: "))  # the small data's
    assert code == 1, err
    assert err.startswith("penndyn: cannot ") and err.count("\n") == 1
    assert "No space left on device" in err and str(tmp_path / "m") in err, err


def _cli(argv, capsys):
    from penndyn.cli import main

    code = main(argv)
    err = capsys.readouterr().err
    return code, err


@pytest.mark.parametrize("content, message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "holds a JSON list"),
    ('{"rows": 3}', "no 'space'"),
    ('{"space": {"widths": [8]}, "entries": [{"x": 1}], "deadline_ms": 5, "target": "t"}',
     "a field is missing or mistyped"),
    ('{"space": {}, "entries": [], "deadline_ms": "5", "target": "t"}', "'deadline_ms' is '5'"),
])
def test_a_bad_table_or_search_settings_file_is_one_line(content, message, tmp_path,
                                                         monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "table.json").write_text(content)
    code, err = _cli(["nas-bench", "compare", "--table", "table.json"], capsys)
    assert code == 2 and err.startswith("penndyn: error: ") and err.count("\n") == 1, err
    assert message in err
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "search.json").write_text(content)
    code, err = _cli(["search", "--resume", "s"], capsys)
    assert code == 2 and err.count("\n") == 1 and "search's settings" in err, err
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["search.json"]


def test_files_given_on_the_command_line_are_checked_before_the_work(tmp_path, monkeypatch,
                                                                    capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder").mkdir()
    code, err = _cli(["simulate", "--seconds", "1", "--trajectories", "1", "--out", "d.npz",
                      "--json", "folder"], capsys)
    assert code == 2 and "--json: folder is a folder" in err and err.count("\n") == 1
    assert not (tmp_path / "d.npz").exists()  # refused before the simulation ran
    (tmp_path / "log.csv").write_text("t,q_1,tau_1\n0,0,0\n0.01,0,0\n")
    for pattern, message in (("q=pos_{j}", "only {i}"), ("q=pos", "must contain {i}")):
        code, err = _cli(["data", "import", "log.csv", "--robot-dof", "1", "--map", pattern,
                          "--out", "x.npz"], capsys)
        assert code == 2 and message in err and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "log.csv"]


def test_the_lock_of_out_dot_lies_beside_the_folder(data, tmp_path, monkeypatch):
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    train.train(data, CONFIG, FAST, out=".")
    assert not [p.name for p in here.iterdir() if p.name.endswith(".lock")]
    assert (tmp_path / ".here.lock").exists()
    assert _folder.load_model(here) is not None  # its manifest lists every file in it


def test_an_export_whose_constants_float32_cannot_hold_is_refused(tmp_path):
    from penndyn.embedded import ConstantRangeError, generate_float
    from penndyn.models import PENN

    for alpha in (1e300, 1e-300):
        with pytest.raises(ConstantRangeError, match="float32 cannot hold"):
            generate_float(PENN(2, hidden=(4,), alpha=alpha))
    generate_float(PENN(2, hidden=(4,), alpha=1e3))  # in range: fine


@pytest.mark.slow
def test_a_simulation_that_cannot_end_stops_with_one_line(robot_a):
    """Gains or friction that make the closed loop too stiff used to step for ever."""
    from penndyn.errors import SimulationError

    refs = sim.random_trajectories(robot_a, 1, 1.0, "mixed", seed=0)
    with pytest.raises(SimulationError, match="integration stopped"):
        sim.simulate(robot_a, refs, 1.0, rate=50.0, gains=sim.Gains(kp=1e8, kd=1e5))
    stiff = robot_a.with_friction(1e6)  # the largest a friction law takes
    with pytest.raises(SimulationError, match="integration stopped"):
        sim.simulate(stiff, refs, 1.0, rate=50.0)


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--kp", "1e308", "--out", "d.npz"], "--kp: must be <= 1e+08"),
    (["simulate", "--rtol", "2", "--out", "d.npz"], "--rtol: must be <= 0.1"),
    (["simulate", "--via-step", "1e308", "--kind", "via", "--seconds", "1", "--trajectories",
      "1", "--out", "d.npz"], None),  # a step beyond the range reaches any pose: fine
    (["reproduce", "table1", "--methods", "abc"], "--methods applies to reproduce arms"),
    (["nas-bench", "build", "--out", "mine.txt"], "penndyn replaces only a table it wrote"),
])
def test_odd_values_found_by_the_flag_fuzz(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.txt").write_text("the user's notes\n")
    code, err = _cli(argv, capsys)
    if message is None:
        assert code == 0, err
    else:
        assert code == 2 and message in err and err.count("\n") == 1, err
    assert (tmp_path / "mine.txt").read_text() == "the user's notes\n"
