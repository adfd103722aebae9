"""The command line: outputs, and one-line errors with exit code 2 for bad input."""

from __future__ import annotations

import dataclasses
import gzip
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import arm_urdf

from penndyn import train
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
    # gzip-compressed, as the shipped real logs are: the same data set
    packed = tmp_path / "log.csv.gz"
    packed.write_bytes(gzip.compress(csv.read_bytes()))
    status, _, _ = run(capsys, "data", "import", str(packed), "--robot-dof", "3",
                       "--robot", "robot-friction", "--out", str(tmp_path / "gz.npz"))
    assert status == 0
    assert np.array_equal(Dataset.load(tmp_path / "gz.npz").tau_m, friction_data.tau_m)


def test_run_writes_a_report(capsys, tmp_path):
    status, out, _ = run(capsys, "run", "--seconds", "4", "--trajectories", "4", "--rate",
                         "50", "--epochs", "2", "--eval-seconds", "3", "--out", str(tmp_path / "r"))
    assert status == 0
    names = sorted(p.name for p in (tmp_path / "r").iterdir())
    assert names == ["chain", "data.npz", "data.png", "latents-chain.png", "latents.png",
                     "model", "penndyn.json", "report.md", "summary.json"]
    assert (tmp_path / "r" / "latents.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "r" / "latents-chain.png").read_bytes()[:4] == b"\x89PNG"
    report = (tmp_path / "r" / "report.md").read_text()
    assert "TS-PENN" in report and "PD alone" in report and "true model" in report
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["training"]["kind"] == "tspenn"
    # the chain TS-PENN beside the networks, trained through its regressors, its
    # controller step through the generated C where gcc is found
    chain = summary["chain"]
    assert chain["training"]["kind"] == "tspenn"
    assert chain["training"]["chain_training"] == "regressor"
    assert train.load_model(tmp_path / "r" / "chain").config.mass_model == "chain"
    assert set(summary["tracking"]["results"]) == {"true model", "PD alone", "TS-PENN",
                                                   "TS-PENN chain"}
    assert summary["tracking"]["backends"] == {
        "TS-PENN": "numpy", "TS-PENN chain": "c" if shutil.which("gcc") else "torch"}
    assert "| TS-PENN chain |" in report and "| unseen motion: torque error % |" in report
    assert set(summary["evaluation"]["mae"]) == {"tau_m", "H_qdd", "c", "g", "f"}
    per_joint = summary["evaluation"]["torque_error_percent_per_joint"]
    assert len(per_joint) == 3
    assert summary["evaluation"]["worst_joint"] == int(np.argmax(per_joint)), per_joint
    assert "| joint | networks: torque error % |" in report and "worst joint" in out


def test_train_evaluate_control(capsys, tmp_path):
    data = tmp_path / "d.npz"
    assert main(["simulate", "--robot", "robot-friction", "--seconds", "4", "--rate", "50",
                 "--trajectories", "4", "--hold", "0.4", "--move", "0.5", "--via-step", "0.5",
                 "--out", str(data)]) == 0
    gen = Dataset.load(data).metadata["generator"]
    assert gen["trajectory_kinds"] == ["ViaPointTrajectory", "SinusoidTrajectory"] * 2
    assert gen["via_hold_move_s"] == [[0.4, 0.5], [0.4, 0.5]]
    model = tmp_path / "m"
    metrics = tmp_path / "metrics.json"
    status, out, _ = run(capsys, "train", str(data), "--model", "penn", "--hidden", "16,16",
                         "--epochs", "2", "--alpha", "5", "--out", str(model),
                         "--json", str(metrics))
    assert status == 0 and "alpha 5 (given)" in out
    assert "identified friction: viscous" in out  # the default structured head
    saved = json.loads(metrics.read_text())
    assert saved["alpha"] == 5.0 and len(saved["friction_law"]["coulomb"]) == 3
    status, _, err = run(capsys, "train", str(data), "--model", "penn", "--out", str(model))
    assert status == 2 and "already holds a trained model" in err
    status, out, _ = run(capsys, "evaluate", str(model), str(data))
    assert status == 0 and "torque error" in out and "MAE" in out
    assert "per joint (%)" in out and "worst joint" in out
    status, out, _ = run(capsys, "control", str(model), "--robot", "robot-friction",
                         "--seconds", "2")
    assert status == 0 and "PD alone" in out
    numpy_json, c_json = tmp_path / "np.json", tmp_path / "c.json"
    run(capsys, "control", str(model), "--robot", "robot-friction", "--seconds", "2",
        "--json", str(numpy_json))
    status, out, _ = run(capsys, "control", str(model), "--robot", "robot-friction",
                         "--seconds", "2", "--backend", "c", "--json", str(c_json))
    assert status == 0
    by_c, by_numpy = (json.loads(f.read_text()) for f in (c_json, numpy_json))
    name = next(k for k in by_c["results"] if k.startswith("penn"))
    assert by_c["backend"] == "c"  # the same model in the loop, float32 C: the same tracking
    assert by_c["results"][name]["tracking_rms_rad"] == pytest.approx(
        by_numpy["results"][name]["tracking_rms_rad"], rel=1e-3)
    status, _, err = run(capsys, "control", str(model), "--robot", "robot-7dof", "--seconds", "1")
    assert status == 2 and "has 3 joints" in err
    status, _, err = run(capsys, "train", str(data), "--model", "tspenn", "--epochs", "1",
                         "--speed-tol", "0", "--accel-tol", "0", "--out", str(tmp_path / "t"))
    assert status == 2 and "static samples" in err and "found 0" in err
    status, _, err = run(capsys, "train", str(data), "--model", "lnn", "--alpha", "big",
                         "--out", str(tmp_path / "x"))
    assert status == 2 and "alpha takes" in err
    status, _, err = run(capsys, "train", str(data), "--model", "lnn", "--alpha", "nan",
                         "--out", str(tmp_path / "x"))
    assert status == 2 and "alpha must be finite" in err
    # a joint that carries no torque: the per-joint scale cannot be chosen (one line, exit 2)
    d = Dataset.load(data)
    tau = d.tau_m.copy()
    tau[:, 2] = 0.0
    dead = tmp_path / "dead.npz"
    dataclasses.replace(d, tau_m=tau).save(dead)
    status, _, err = run(capsys, "train", str(dead), "--model", "penn", "--epochs", "1",
                         "--alpha", "per-joint", "--out", str(tmp_path / "y"))
    assert status == 2 and "joint(s) 2 is all zero" in err and len(err.strip().splitlines()) == 1
    status, out, _ = run(capsys, "train", str(dead), "--model", "penn", "--epochs", "1",
                         "--hidden", "8", "--out", str(tmp_path / "y"))
    assert status == 0 and "(auto (joint torque spread inf): scalar:" in out
    assert "test error per joint" in out
    # the per-joint scale weighs the joints by their torque's variation, and says so
    status, out, _ = run(capsys, "train", str(data), "--model", "penn", "--epochs", "1",
                         "--hidden", "8", "--alpha", "per-joint", "--out", str(tmp_path / "w"),
                         "--json", str(tmp_path / "w.json"))
    weights = json.loads((tmp_path / "w.json").read_text())["joint_weights"]
    assert status == 0 and "loss weight per joint" in out and len(weights) == 3
    assert np.mean(weights) == pytest.approx(1.0, rel=1e-4)
    status, out, _ = run(capsys, "train", str(data), "--model", "penn", "--epochs", "1",
                         "--hidden", "8", "--alpha", "per-joint", "--joint-weighting", "none",
                         "--out", str(tmp_path / "w2"), "--json", str(tmp_path / "w2.json"))
    assert status == 0 and "loss weight per joint" not in out
    assert json.loads((tmp_path / "w2.json").read_text())["joint_weights"] is None
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{not json")
    status, _, err = run(capsys, "evaluate", str(bad), str(data))
    assert status == 2 and "not valid JSON" in err


def test_reproduce_quick(capsys, tmp_path):
    status, out, _ = run(capsys, "reproduce", "fig5", "--quick", "--out", str(tmp_path / "f"))
    assert status == 0 and "TS-PENN" in out and "quick mode" in out
    assert (tmp_path / "f" / "fig5.png").exists() and (tmp_path / "f" / "fig5.json").exists()
    status, out, _ = run(capsys, "reproduce", "table1", "--quick", "--robots", "robot-a",
                         "--out", str(tmp_path / "t"), "--json", str(tmp_path / "t.json"))
    assert status == 0 and "robot-a" in out
    payload = json.loads((tmp_path / "t.json").read_text())
    assert payload["rows"][0]["robot"] == "robot-a" and len(payload["rows"][0]["sweep"]) == 7
    assert (tmp_path / "t" / "fig3.png").exists() and (tmp_path / "t" / "table1.csv").exists()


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


@pytest.mark.toolchain
@pytest.mark.slow  # about 9 s on 2 idle cores
def test_reproduce_fig6_quick(toolchain, tmp_path, capsys):
    out = tmp_path / "fig6"
    assert main(["reproduce", "fig6", "--quick", "--threads", "1", "--out", str(out),
                 "--json", str(tmp_path / "f6.json")]) == 0
    payload = json.loads((tmp_path / "f6.json").read_text())
    assert [r["dof"] for r in payload["fig6a"]] == [3, 5, 7]
    assert all(r["c_bit_exact"] for r in payload["fig6a"])
    boards = {(r["target"], r["mode"]) for r in payload["fig6b"] if "latency_ms" in r}
    assert ("stm32f4", "int8") in boards and ("arduino-mega", "float32") in boards
    assert (out / "fig6.png").stat().st_size > 10_000 and "eq. 16" in (out / "fig6.md").read_text()


@pytest.mark.slow
def test_reproduce_fig8_quick_and_fig9_reuses_the_runs(tmp_path, capsys):
    out = tmp_path / "fig8"
    assert main(["reproduce", "fig8", "--quick", "--out", str(out)]) == 0
    payload = json.loads((out / "fig8.json").read_text())
    assert set(payload["summary"]) == {"random search", "baseline NAS",
                                       "NAS with 5 ms constraint"}
    assert all(s["trials"] == 6 for s in payload["summary"].values())
    journals = {p: p.read_text() for p in out.glob("searches/*/journal.jsonl")}
    assert main(["reproduce", "fig9", "--quick", "--out", str(out)]) == 0
    assert {p: p.read_text() for p in out.glob("searches/*/journal.jsonl")} == journals
    assert (out / "fig9.png").exists() and (out / "fig8.png").exists()


@pytest.mark.slow
def test_reproduce_fig8_on_another_board_and_build(tmp_path, capsys, monkeypatch):
    """--target and --int8 put the deadline on that board's latency model: on the
    MKR1000's int8 build the quick space's 128-wide layers are over 5 ms, so the searches
    that know the deadline leave some proposals untrained. The default folder names the
    board; an unknown board is a one-line error and nothing is written."""
    from penndyn.embedded import load_latency_models
    from penndyn.nas import Constraint, SearchSpace

    monkeypatch.chdir(tmp_path)
    assert main(["reproduce", "fig8", "--quick", "--target", "mkr1000", "--int8"]) == 0
    out = tmp_path / "reproductions" / "fig8-mkr1000-int8-quick"
    payload = json.loads((out / "fig8.json").read_text())
    assert payload["target"] == "mkr1000" and payload["int8_latency"] is True
    model = load_latency_models()[("mkr1000", True)]
    space = SearchSpace(widths=(0, 8, 128), max_layers=3, alphas=(1.0, 10.0))
    constraint = Constraint("mkr1000", 3, 5e-3, int8=True, latency_model=model)
    assert 0 < constraint.check(space) < len(list(space.architectures()))  # it binds
    for line in (out / "searches" / "seed-0" / "rl" / "journal.jsonl").read_text().splitlines():
        trial = json.loads(line)
        arch_latency = constraint.latency(
            next(a for a in space.architectures() if list(a.hidden) == trial["hidden"]
                 and a.alpha == trial["alpha"])) * 1e3
        assert trial["latency_ms"] == pytest.approx(arch_latency)
        assert (trial["status"] == "over_deadline") == (arch_latency > 5.0)
    assert "mkr1000 (5 ms deadline on the int8 build's latency" in (out / "fig8.md").read_text()
    capsys.readouterr()
    assert main(["reproduce", "fig8", "--quick", "--target", "esp32", "--out",
                 str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "esp32" in err and "stm32f4" in err
    assert not (tmp_path / "no").exists()
    assert main(["reproduce", "real", "--quick", "--target", "mkr1000"]) == 2
    assert "--target applies to reproduce fig8 and fig9" in capsys.readouterr().err
