"""The baselines: least-squares identification (Pinocchio's regressor) and a black-box MLP."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import random_states

from penndyn import robots, sim
from penndyn.data import Dataset
from penndyn.errors import DataError
from penndyn.models import PENN
from penndyn.robots import JointFriction
from penndyn.train import (
    TrainConfig,
    baseline_errors,
    fit_least_squares,
    mlp_hidden_for,
    parameter_count,
    split_for_training,
    train_mlp,
)
from penndyn.train._baselines import _regressor, parameter_names


def test_regressor_times_true_parameters_is_pinocchio_inverse_dynamics():
    law = JointFriction.make(7, viscous=0.3, coulomb=0.2, coulomb_velocity=0.01)
    robot = robots.load("robot-7dof").with_friction(law)
    q, qd, qdd = random_states(robot, 40, seed=1)
    y = _regressor(robot, q, qd, qdd, 0.01)
    m = robot.model
    theta = np.concatenate([
        *(m.inertias[i].toDynamicParameters() for i in range(1, m.njoints)),
        m.armature, law.viscous, law.coulomb])
    assert y.shape[1] == len(parameter_names(robot)) == 13 * 7
    tau = robot.inverse_dynamics(q, qd, qdd)
    assert np.max(np.abs((y @ theta).reshape(40, 7) - tau)) < 1e-9 * np.max(np.abs(tau))


def test_least_squares_identifies_a_viscous_arm_exactly(friction_robot, friction_data):
    model = fit_least_squares(friction_robot, friction_data)
    held = sim.simulate(friction_robot, sim.random_trajectories(friction_robot, 1, 4.0,
                        "sinusoid", seed=9), 4.0, 100.0)
    result = baseline_errors(model, held)
    assert result["torque_error_percent"] < 1e-8
    assert max(result["torque_error_percent_per_joint"]) < 1e-8
    pred = result["predictions"]
    for ours, truth in (("gravity", held.g), ("friction", held.tau_f),
                        ("inertia", held.H_qdd), ("coriolis", held.c)):
        assert np.max(np.abs(pred[ours] - truth)) < 1e-8, ours
    params = model.parameters
    assert params["joint1.viscous"] == pytest.approx(2.5, rel=1e-9)
    assert abs(params["joint2.coulomb"]) < 1e-8


def test_least_squares_names_what_the_data_cannot_identify(friction_robot):
    """Joint 1 (the yaw) never moves: its inertia, armature and friction are unseen."""
    q, qd, qdd = random_states(friction_robot, 300, seed=2)
    for x in (q, qd, qdd):
        x[:, 0] = 0.0
    tau = friction_robot.inverse_dynamics(q, qd, qdd)
    data = Dataset(t=np.arange(300) * 0.01, q=q, qd=qd, qdd=qdd, tau_m=tau)
    with pytest.raises(DataError, match="not identifiable") as info:
        fit_least_squares(friction_robot, data)
    message = str(info.value)
    assert "joint1.viscous" in message and "joint1.coulomb" in message
    assert "\n" not in message


def test_mlp_baseline_has_the_penns_size_and_learns(friction_data):
    penn = PENN(3)
    hidden = mlp_hidden_for(parameter_count(penn), 3)
    assert len(hidden) == 4
    data = friction_data.segment(2.0)
    train_set, val_set, test_set = split_for_training(data, TrainConfig())
    mlp = train_mlp(train_set, val_set, hidden, epochs=30, batch_size=128)
    assert abs(parameter_count(mlp) - parameter_count(penn)) < 0.05 * parameter_count(penn)
    result = baseline_errors(mlp, test_set)
    # predicting zero torque is 100 %: it fits the 11 s it saw, and generalizes poorly
    # from them (which is what the benchmark measures against the PENNs)
    assert baseline_errors(mlp, train_set)["torque_error_percent"] < 30
    assert result["torque_error_percent"] < 60
    assert np.all(np.isnan(result["predictions"]["gravity"]))


def test_baseline_cli_and_its_bad_input(capsys, tmp_path, friction_robot, friction_data):
    from penndyn.cli import main

    path = tmp_path / "d.npz"
    friction_data.segment(2.0).save(path)
    out = tmp_path / "ls.json"
    assert main(["baseline", str(path), "--method", "least-squares", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "per joint" in text and "joint1.viscous 2.5" in text
    info = json.loads(out.read_text())
    assert info["torque_error_percent"] < 1e-6 and len(info["torque_error_percent_per_joint"]) == 3
    # a joint that never moves: exit 2, one line naming the parameters
    q, qd, qdd = random_states(friction_robot, 300, seed=2)
    for x in (q, qd, qdd):
        x[:, 0] = 0.0
    still = Dataset(t=np.arange(300) * 0.01, q=q, qd=qd, qdd=qdd,
                    tau_m=friction_robot.inverse_dynamics(q, qd, qdd),
                    trajectory=np.repeat(np.arange(3), 100), metadata={"robot": "robot-friction"})
    still.save(tmp_path / "still.npz")
    assert main(["baseline", str(tmp_path / "still.npz"), "--method", "least-squares"]) == 2
    err = capsys.readouterr().err.strip()
    assert "not identifiable" in err and "joint1.viscous" in err and len(err.splitlines()) == 1
    no_robot = Dataset(t=still.t, q=q, qd=qd, qdd=qdd, tau_m=still.tau_m,
                       trajectory=still.trajectory)
    no_robot.save(tmp_path / "anon.npz")
    assert main(["baseline", str(tmp_path / "anon.npz"), "--method", "least-squares"]) == 2
    assert "--robot" in capsys.readouterr().err


def test_reproduce_arms_quick_writes_tables_and_flags_the_bars(capsys, tmp_path):
    from penndyn.cli import main

    out = tmp_path / "arms"
    assert main(["reproduce", "arms", "--quick", "--robots", "robot-coulomb", "--methods",
                 "penn,least-squares", "--splits", "speed", "--mass-model", "network",
                 "--out", str(out), "--json", str(tmp_path / "a.json")]) == 0
    payload = json.loads((tmp_path / "a.json").read_text())
    rows = payload["rows"]
    assert [(r["method"], r["split"]) for r in rows] == [
        ("penn", "held-out"), ("least-squares", "held-out"), ("penn", "speed"),
        ("least-squares", "speed")]
    assert payload["arms"]["robot-coulomb"]["coulomb"] is True
    for r in rows:
        assert len(r["held_out"]["all"]["per_joint"]) == 3
    # two epochs of the network PENN cannot meet the bar, and the table says so (the
    # chain's least-squares start and two L-BFGS rounds can: it is not the one to miss)
    assert rows[0]["meets"]["torque"] is False
    assert "MISSES" in (out / "arms.md").read_text()
    assert (out / "arms.png").stat().st_size > 0 and (out / "arms.csv").exists()
    # the journal: a second run refits nothing, and --report-only rebuilds the report
    journal = (out / "arms.jsonl").read_bytes()
    assert main(["reproduce", "arms", "--quick", "--robots", "robot-coulomb", "--methods",
                 "least-squares", "--splits", "none", "--out", str(out)]) == 0
    assert (out / "arms.jsonl").read_bytes() == journal
    (out / "arms.md").unlink()
    assert main(["reproduce", "arms", "--quick", "--report-only", "--mass-model", "network",
                 "--out", str(out), "--json", str(tmp_path / "b.json")]) == 0
    again = json.loads((tmp_path / "b.json").read_text())["rows"]
    assert sorted((r["method"], r["split"]) for r in again) == sorted(
        (r["method"], r["split"]) for r in rows)
    assert "MISSES" in (out / "arms.md").read_text()
    capsys.readouterr()
    assert main(["reproduce", "arms", "--quick", "--robots", "robot-z", "--out",
                 str(tmp_path / "z")]) == 2
    assert "unknown arm 'robot-z'" in capsys.readouterr().err
