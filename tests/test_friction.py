"""Joint friction: the robot's law (viscous, Coulomb, Stribeck), its simulation, and the
models' structured friction head against it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from penndyn import robots, sim
from penndyn.cli import main
from penndyn.errors import RobotError
from penndyn.models import ModelConfig, ModelConfigError, NumpyTorque, build
from penndyn.robots import JointFriction

LAW = JointFriction.make(3, viscous=(0.5, 1.0, 0.2), coulomb=(0.4, 0.8, 0.1),
                         coulomb_negative=(0.3, 0.8, 0.25), stribeck=(0.2, 0.0, 0.05),
                         coulomb_velocity=(0.01, 0.02, 0.005), stribeck_velocity=0.1)


def scalar_friction(law: JointFriction, j: int, v: float) -> float:
    """The documented formula, one joint and one speed at a time (the reference)."""
    s = math.tanh(v / law.coulomb_velocity[j])
    neg = law.coulomb[j] if law.coulomb_negative is None else law.coulomb_negative[j]
    fc = 0.5 * (law.coulomb[j] + neg) + 0.5 * (law.coulomb[j] - neg) * s
    fs = law.stribeck[j] * math.exp(-((v / law.stribeck_velocity[j]) ** 2))
    return -(law.viscous[j] * v + (fc + fs) * s)


def test_friction_law_matches_its_formula_and_its_limits():
    qd = np.random.default_rng(0).normal(0, 0.3, (200, 3))
    got = LAW.torque(qd)
    ref = np.array([[scalar_friction(LAW, j, v) for j, v in enumerate(row)] for row in qd])
    assert np.max(np.abs(got - ref)) < 1e-14
    # far from rest: viscous plus the direction's Coulomb level; at rest: zero
    fast = LAW.torque(np.array([[2.0, 2.0, 2.0], [-2.0, -2.0, -2.0]]))
    beta, fc, fneg = (np.array(v) for v in (LAW.viscous, LAW.coulomb, LAW.coulomb_negative))
    assert np.allclose(fast[0], -(2 * beta + fc), atol=1e-9)
    assert np.allclose(fast[1], 2 * beta + fneg, atol=1e-9)
    assert np.array_equal(LAW.torque(np.zeros((1, 3))), np.zeros((1, 3)))
    viscous = JointFriction.make(3, viscous=(1.0, 2.0, 3.0))
    assert viscous.is_viscous and not LAW.is_viscous and LAW.asymmetric
    assert np.array_equal(viscous.torque(qd), -np.array([1.0, 2.0, 3.0]) * qd)


@pytest.mark.parametrize(("spec", "message"), [
    ({"viscous": (1.0, 2.0)}, "one value or 3"),
    ({"coulomb": -0.1}, ">= 0"),
    ({"coulomb_velocity": 0.0}, "> 0 rad/s"),
    ({"stribeck": float("nan")}, "finite"),
])
def test_friction_law_refuses_bad_values(spec, message):
    with pytest.raises(RobotError, match=message):
        JointFriction.make(3, **spec)


def test_friction_spec_parses_and_refuses():
    assert JointFriction.parse("2.5,2.5,1.5", 3).viscous == (2.5, 2.5, 1.5)
    law = JointFriction.parse("viscous=1 Fc=0.3,0.2,0.1 vs=0.2 coulomb_negative=0.4", 3)
    assert law.coulomb == (0.3, 0.2, 0.1) and law.stribeck_velocity == (0.2,) * 3
    assert law.coulomb_negative == (0.4,) * 3 and law.viscous == (1.0,) * 3
    with pytest.raises(RobotError, match="KEY=VALUES"):
        JointFriction.parse("viscous=1 dry=0.3", 3)
    with pytest.raises(RobotError, match="numbers"):
        JointFriction.parse("coulomb=a", 3)
    assert JointFriction.from_dict(law.to_dict(), 3) == law


def test_robot_with_coulomb_friction_is_consistent():
    robot = robots.load("robot-coulomb")
    assert not robot.friction_law.is_viscous
    rng = np.random.default_rng(1)
    q, qd, qdd = rng.normal(size=(3, 50, 3)) * np.array([[[1.0]], [[0.05]], [[2.0]]])
    tau = robot.inverse_dynamics(q, qd, qdd)
    assert np.allclose(robot.forward_dynamics(q, qd, tau), qdd, rtol=1e-9, atol=1e-9)
    assert np.allclose(tau + robot.friction(qd), robot.rigid_body_torque(q, qd, qdd),
                       rtol=1e-12, atol=1e-12)
    # simulation: labels obey the equation of motion with the dry friction on every sample
    refs = sim.random_trajectories(robot, 1, 3.0, "via", seed=2, hold=0.5, move=0.5)
    d = sim.simulate(robot, refs, 3.0, 100.0)
    assert np.max(np.abs(d.tau_m + d.tau_f - (d.H_qdd + d.c + d.g))) < 1e-9
    assert np.array_equal(d.tau_f, robot.friction_law.torque(d.qd))
    assert d.metadata["friction"]["coulomb"] == list(robot.friction_law.coulomb)


def test_simulate_cli_takes_a_friction_law_and_refuses_bad_ones(capsys, tmp_path):
    out = tmp_path / "d.npz"
    assert main(["simulate", "--robot", "robot-a", "--seconds", "1", "--rate", "50",
                 "--friction", "viscous=0.01 coulomb=0.002 vc=0.01", "--out", str(out)]) == 0
    capsys.readouterr()
    for bad, text in (("viscous=1 coulomb=0.3,0.3", "one value or 3"),
                      ("coulomb=-1", ">= 0"), ("viscous=1 sticky=2", "KEY=VALUES")):
        assert main(["simulate", "--robot", "robot-a", "--seconds", "1", "--friction", bad,
                     "--out", str(tmp_path / "x.npz")]) == 2
        err = capsys.readouterr().err
        assert text in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.npz").exists()


# -- the structured friction head ----------------------------------------------------------
def head_model(head: str, joint_scale=None, seed=0):
    config = ModelConfig("tspenn", 3, (8,), gravity_hidden=(8,), alpha=4.0,
                         friction_head=head, joint_scale=joint_scale,
                         friction_hidden=None if head == "structured" else (8,))
    torch.manual_seed(seed)
    model = build(config).double()
    with torch.no_grad():
        for p in model.friction_head.parameters():
            p.add_(0.4 * torch.randn_like(p))
    return model


@pytest.mark.parametrize("joint_scale", [None, (0.3, 1.0, 4.0)])
def test_head_is_the_friction_law_it_reports(joint_scale):
    """friction_law() in SI units, evaluated by the robot's own JointFriction, gives
    the model's friction: the head's formula, its asymmetry and its scaling agree."""
    model = head_model("structured", joint_scale)
    law = JointFriction.make(3, **model.friction_law())
    qd = np.random.default_rng(3).normal(0, 0.5, (300, 3))
    got = model.friction(torch.as_tensor(qd)).detach().numpy()
    assert np.max(np.abs(got - law.torque(qd))) < 1e-12
    # the numpy snapshot carries the head
    zeros = np.zeros_like(qd)
    tau = NumpyTorque(model)(zeros, qd, zeros)
    ref = model.torque(*(torch.as_tensor(a) for a in (zeros, qd, zeros))).detach().numpy()
    assert np.max(np.abs(tau - ref)) < 1e-12


def test_head_recovers_coulomb_and_stribeck_coefficients():
    """Fitted to asymmetric Coulomb and Stribeck friction with a 5 mrad/s step, the head
    recovers the law's coefficients (identifiable: the Stribeck speed is bounded)."""
    truth = JointFriction.make(3, viscous=(1.0, 0.5, 0.1), coulomb=(0.6, 0.3, 0.05),
                               coulomb_negative=(0.4, 0.3, 0.05), stribeck=(0.2, 0.1, 0.02),
                               coulomb_velocity=0.005, stribeck_velocity=0.1)
    rng = np.random.default_rng(0)
    qd = np.concatenate([rng.normal(0, 0.6, (3000, 3)), rng.normal(0, 0.02, (1000, 3))])
    target = torch.as_tensor(truth.torque(qd))
    model = head_model("structured")
    head = model.friction_head
    opt = torch.optim.Adam(head.parameters(), lr=0.1)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 1500)
    x = torch.as_tensor(qd)
    for _ in range(1500):
        opt.zero_grad()
        loss = torch.mean((model.friction(x) - target) ** 2)
        loss.backward()
        opt.step()
        schedule.step()
    got = model.friction_law()
    residual = np.abs(model.friction(x).detach().numpy() - target.numpy())
    assert np.mean(residual) / np.mean(np.abs(target.numpy())) < 0.002
    for key in ("viscous", "coulomb", "coulomb_negative", "stribeck", "coulomb_velocity"):
        assert np.allclose(got[key], getattr(truth, key), rtol=0.05), key


def test_friction_head_configuration_is_checked():
    with pytest.raises(ModelConfigError, match="lnn has no friction"):
        ModelConfig("lnn", 3, friction_head="structured")
    with pytest.raises(ModelConfigError, match="structured\\+network"):
        ModelConfig("penn", 3, friction_hidden=(8,), friction_head="structured")
    with pytest.raises(ModelConfigError, match="unknown friction_head"):
        ModelConfig("penn", 3, friction_head="lugre")
    # a config.json written before the head: penn and tspenn always named their network
    old = ModelConfig.from_dict({"kind": "penn", "dof": 3, "friction_hidden": [32, 32, 32]})
    assert old.friction_head == "network" and build(old).friction_head is None
    new = ModelConfig("tspenn", 3)
    assert new.friction_head == "structured" and build(new).friction_net is None
    assert ModelConfig.from_dict(json.loads(new.to_json())) == new
