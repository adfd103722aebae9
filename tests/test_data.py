"""Data sets: files, CSV import, splits and static samples."""

from __future__ import annotations

import io
import math
import zipfile

import numpy as np
import pytest

from penndyn.data import Dataset, read_csv, write_csv
from penndyn.errors import DataError


def test_npz_round_trip_keeps_every_value(friction_data, tmp_path):
    path = friction_data.save(tmp_path / "d.npz")
    back = Dataset.load(path)
    for name, arr in friction_data.arrays().items():
        assert np.array_equal(getattr(back, name), arr), name
        assert getattr(back, name).dtype == arr.dtype
    assert back.metadata["robot"] == "robot-friction"
    assert back.metadata["units"]["tau_m"] == "N m"
    with np.load(path, allow_pickle=False) as npz:
        assert {"t", "q", "qd", "qdd", "tau_m", "H_qdd", "c", "g", "tau_f"} <= set(npz.files)
        assert npz["q"].shape == (len(friction_data), 3) and npz["q"].dtype == np.float64


def test_csv_round_trip_keeps_every_value(friction_data, tmp_path):
    path = write_csv(friction_data, tmp_path / "d.csv")
    back = read_csv(path, dof=3)
    for name, arr in friction_data.arrays().items():
        assert np.array_equal(getattr(back, name), arr), name


def test_savgol_derives_velocity_and_acceleration(tmp_path):
    t = np.arange(2000) / 500.0
    q = np.stack([np.sin(1.3 * t), 0.5 * np.cos(2.1 * t)], axis=1)
    qd = np.stack([1.3 * np.cos(1.3 * t), -1.05 * np.sin(2.1 * t)], axis=1)
    qdd = np.stack([-1.69 * np.sin(1.3 * t), -2.205 * np.cos(2.1 * t)], axis=1)
    rows = np.column_stack([t, q, np.full_like(q, 0.5)])
    lines = ["time,pos_0,pos_1,eff_0,eff_1"] + [",".join(map(repr, r.tolist())) for r in rows]
    path = tmp_path / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    d = read_csv(path, 2, {"t": "time", "q": "pos_{i}", "tau_m": "eff_{i}"}, index_base=0)
    assert np.array_equal(d.q, q)
    assert np.max(np.abs(d.qd - qd)) < 1e-5  # rad/s, speeds of order 1
    assert np.max(np.abs(d.qdd - qdd)) < 1e-3
    assert d.metadata["derived"]["qd"]["method"] == "savgol"


def _write(tmp_path, text, name="bad.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD_HEADER = "t,q1,q2,qd1,qd2,qdd1,qdd2,tau1,tau2"


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (f"{GOOD_HEADER}\n0,1,2,3,4,5,6,7,8\n0.1,1,nan,3,4,5,6,7,8\n", "NaN or inf in column 'q2'"),
        (f"{GOOD_HEADER}\n0,1,2,3,4,5,6,7,8\n0.1,1,2,3,4,5,6,inf,8\n", "NaN or inf"),
        ("t,q1,q2,tau1\n0,1,2,3\n", "missing columns tau2"),
        ("t,q1,q2\n0,1,2\n", "missing columns for tau_m"),
        (f"{GOOD_HEADER}\n0,1,2,3,4,5,6,7,8\n0.1,1,2,3\n", "row 3 has 4 fields"),
        (f"{GOOD_HEADER}\n0,1,2,3,4,5,6,7,8\n0,1,2,3,4,5,6,7,8\n", "time stamps must increase"),
        (f"{GOOD_HEADER}\n0,1,2,3,4,5,6,7,x\n", "non-number 'x'"),
        (f"{GOOD_HEADER},q3\n0,1,2,3,4,5,6,7,8,9\n", "more joints than dof=2"),
        ("t,q1,q2,tau1,tau2\n0,1,2,3,4\n0.1,1,2,3,4\n0.5,1,2,3,4\n", "fewer than the Savitzky"),
        (f"{GOOD_HEADER}\n", "at least one data row"),
    ],
)
def test_bad_csv_gets_a_clear_error(tmp_path, body, message):
    with pytest.raises(DataError, match=message):
        read_csv(_write(tmp_path, body), dof=2)


def test_nonuniform_time_cannot_be_differentiated(tmp_path):
    t = np.cumsum(np.r_[0.0, np.where(np.arange(59) % 2, 0.01, 0.02)])
    body = "t,q1,tau1\n" + "".join(f"{v!r},{math.sin(v)!r},0\n" for v in t.tolist())
    with pytest.raises(DataError, match="uniform sampling"):
        read_csv(_write(tmp_path, body), dof=1)


def test_split_is_by_trajectory(friction_robot):
    from penndyn import sim

    refs = sim.random_trajectories(friction_robot, 10, 1.0, seed=0)
    d = sim.simulate(friction_robot, refs, 1.0, rate=50.0)
    train, val, test = d.split((0.6, 0.2, 0.2), seed=1)
    parts = [set(p.trajectory_ids.tolist()) for p in (train, val, test)]
    assert all(parts) and not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
    assert set().union(*parts) == set(range(10))
    assert len(train) + len(val) + len(test) == len(d)
    assert len(train) == 6 * 50 and len(val) == len(test) == 2 * 50
    again = d.split((0.6, 0.2, 0.2), seed=1)
    assert np.array_equal(again[0].q, train.q)


def test_split_needs_trajectories_or_segments(friction_data):
    one = friction_data.select(friction_data.trajectory == friction_data.trajectory_ids[0])
    with pytest.raises(DataError, match="segment"):
        one.split()
    pieces = one.segment(2.0)
    assert pieces.trajectory_ids.size == 4
    assert all(len(p) > 0 for p in pieces.split())


def test_static_selection_uses_both_thresholds(friction_data):
    mask = friction_data.static_mask(1e-3, 1e-2)
    expected = np.all(np.abs(friction_data.qd) <= 1e-3, axis=1)
    expected &= np.all(np.abs(friction_data.qdd) <= 1e-2, axis=1)
    assert np.array_equal(mask, expected) and mask.any() and not mask.all()
    assert len(friction_data.static(1e-3, 1e-2)) == mask.sum()
    moving = friction_data.select(~mask)
    with pytest.raises(DataError, match="no static samples.*loosen"):
        moving.static(1e-3, 1e-2)


def test_invalid_arrays_are_rejected():
    t = np.arange(5.0)
    z = np.zeros((5, 2))
    with pytest.raises(DataError, match="qd must have shape"):
        Dataset(t, z, np.zeros((4, 2)), z, z)
    with pytest.raises(DataError, match="NaN"):
        Dataset(t, z, z, z, np.full((5, 2), np.nan))
    with pytest.raises(DataError, match="latent terms must come together"):
        Dataset(t, z, z, z, z, g=z)
    with pytest.raises(DataError, match="increase"):
        Dataset(t[::-1].copy(), z, z, z, z)


def test_save_is_atomic(friction_data, tmp_path, monkeypatch):
    path = friction_data.save(tmp_path / "d.npz")
    before = path.read_bytes()

    def broken(fh, **arrays):
        fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="disk full"):
        friction_data.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]


def test_corrupt_and_pickled_files_are_refused(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(DataError, match="not a readable"):
        Dataset.load(bad)
    buffer = io.BytesIO()
    np.savez(buffer, t=np.arange(3.0), q=np.array([{"evil": 1}] * 3, dtype=object))
    sneaky = tmp_path / "sneaky.npz"
    sneaky.write_bytes(buffer.getvalue())
    with pytest.raises(DataError, match="not a readable"):
        Dataset.load(sneaky)
    with zipfile.ZipFile(tmp_path / "empty.npz", "w"):
        pass
    with pytest.raises(DataError, match="lacks the arrays"):
        Dataset.load(tmp_path / "empty.npz")


def test_saved_files_get_ordinary_permissions(friction_data, tmp_path):
    import os

    mask = os.umask(0o022)
    try:
        path = friction_data.save(tmp_path / "d.npz")
    finally:
        os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o644
