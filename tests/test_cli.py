"""The command line: outputs, and one-line errors with exit code 2 for bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import arm_urdf

from penndyn.cli import main
from penndyn.data import Dataset, write_csv


def run(capsys, *argv):
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def test_robots_json_lists_presets_with_magnitudes(capsys):
    status, out, _ = run(capsys, "robots", "--json", "--samples", "300")
    rows = {r["name"]: r for r in json.loads(out)}
    assert status == 0 and {"robot-a", "robot-g", "robot-friction", "robot-7dof"} <= set(rows)
    assert rows["robot-g"]["mean_abs_H"] == pytest.approx(8.0, rel=0.1)
    assert rows["robot-7dof"]["dof"] == 7 and rows["robot-a"]["mean_abs_g"] > 0


def test_simulate_then_info(capsys, tmp_path):
    out_file = tmp_path / "a.npz"
    summary = tmp_path / "s.json"
    status, out, _ = run(
        capsys, "simulate", "--robot", "robot-a", "--seconds", "2", "--rate", "100",
        "--trajectories", "2", "--friction", "0.001", "--noise", "tau_m=1e-4",
        "--out", str(out_file), "--json", str(summary),
    )
    assert status == 0 and "tracking RMS" in out
    data = Dataset.load(out_file)
    assert data.q.shape == (400, 3) and data.trajectory_ids.tolist() == [0, 1]
    assert data.metadata["friction_coefficients"] == [0.001] * 3
    assert json.loads(summary.read_text())["samples"] == 400
    status, out, _ = run(capsys, "data", "info", str(out_file), "--json")
    assert status == 0 and json.loads(out)["metadata"]["robot"] == "robot-a"


def test_data_import_csv(capsys, tmp_path, friction_data):
    csv = write_csv(friction_data, tmp_path / "log.csv")
    out_file = tmp_path / "log.npz"
    status, _, _ = run(capsys, "data", "import", str(csv), "--robot-dof", "3",
                       "--robot", "robot-friction", "--out", str(out_file))
    assert status == 0
    assert np.array_equal(Dataset.load(out_file).tau_m, friction_data.tau_m)


def test_run_writes_a_report(capsys, tmp_path):
    status, out, _ = run(capsys, "run", "--seconds", "3", "--trajectories", "2", "--rate",
                         "100", "--out", str(tmp_path / "r"))
    assert status == 0
    names = sorted(p.name for p in (tmp_path / "r").iterdir())
    assert names == ["data.npz", "data.png", "report.md", "summary.json"]
    assert (tmp_path / "r" / "data.png").read_bytes()[:4] == b"\x89PNG"
    assert "tracking RMS" in (tmp_path / "r" / "report.md").read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["simulate", "--robot", "robot-zz", "--out", "x.npz"], "unknown robot 'robot-zz'; known"),
        (["simulate", "--robot", "missing.urdf", "--out", "x.npz"], "URDF file not found"),
        (["simulate", "--robot", "robot-a", "--seconds", "0", "--out", "x.npz"], "must be > 0"),
        (["simulate", "--robot", "robot-a", "--friction", "1,2", "--out", "x.npz"], "friction"),
        (["simulate", "--noise", "speed=1", "--out", "x.npz"], "--noise takes"),
        (["data", "info", "nothing.npz"], "data set not found"),
        (["data", "import", "nothing.csv", "--robot-dof", "3", "--out", "x.npz"], "not found"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    status, _, err = run(capsys, *args)
    assert status == 2
    assert err.startswith("penndyn: error: ") and message in err
    assert err.count("\n") == 1
    assert not (tmp_path / "x.npz").exists()


def test_malformed_urdf_and_csv(capsys, tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link")
    status, _, err = run(capsys, "simulate", "--robot", str(bad), "--out", str(tmp_path / "x.npz"))
    assert status == 2 and "could not read URDF" in err
    csv = tmp_path / "bad.csv"
    csv.write_text("t,q1,tau1\n0,0.1,1\n0.1,nan,1\n")
    status, _, err = run(capsys, "data", "import", str(csv), "--robot-dof", "1",
                         "--out", str(tmp_path / "x.npz"))
    assert status == 2 and "NaN or inf" in err
    status, _, err = run(capsys, "data", "import", str(csv), "--robot-dof", "1", "--robot",
                         "robot-a", "--out", str(tmp_path / "x.npz"))
    assert status == 2 and "does not match robot 'robot-a' with 3 joints" in err
    assert not (tmp_path / "x.npz").exists()


def test_urdf_robot_simulates(capsys, tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(arm_urdf("arm", (0.2, 0.2), (1.0, 0.5), 0.02, "zy", (-3, -2), (3, 2), (0, 0)))
    status, _, _ = run(capsys, "simulate", "--robot", str(urdf), "--seconds", "1", "--rate",
                       "50", "--out", str(tmp_path / "u.npz"))
    assert status == 0 and Dataset.load(tmp_path / "u.npz").dof == 2


def test_console_script_prints_no_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "penndyn.cli", "simulate", "--robot", "nope", "--out", "x.npz"],
        capture_output=True, text=True, cwd=tmp_path, check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "unknown robot 'nope'" in proc.stderr
