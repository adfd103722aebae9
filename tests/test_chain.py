"""The chain mass model: Newton-Euler on a known kinematic chain with learned inertias."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import arm_urdf, random_states

from penndyn import robots, sim, train
from penndyn.cli import main
from penndyn.errors import RobotError
from penndyn.models import ModelConfig, ModelConfigError, build


def chain_model(robot, kind="penn"):
    return build(train.chain_config(ModelConfig(kind, robot.dof), robot)).double()


@pytest.mark.parametrize("name", ["robot-a", "robot-7dof", "ur5", "panda"])
def test_chain_with_the_true_inertias_is_pinocchio(name):
    robot = robots.load(name)
    model = chain_model(robot)
    model.chain.set_inertial_parameters(robots.inertial_parameters(robot), robot.model.armature)
    q, qd, qdd = random_states(robot, 16, seed=1)
    x = [torch.tensor(v) for v in (q, qd, qdd)]
    inertia, coriolis, gravity = (t.detach().numpy() for t in model.chain.terms(*x))
    scale = np.abs(robot.rigid_body_torque(q, qd, qdd)).max()
    # float32 kinematics (the model's buffers): agreement to ~1e-7 of the torque scale
    for ours, ref in ((inertia, robot.inertia_torque(q, qdd)),
                      (coriolis, robot.coriolis(q, qd)), (gravity, robot.gravity(q)),
                      (model.chain.torque(*x).detach().numpy(),
                       robot.rigid_body_torque(q, qd, qdd))):
        np.testing.assert_allclose(ours, ref, atol=1e-5 * scale)
    h = model.mass_matrix(x[0]).detach().numpy()
    np.testing.assert_allclose(h, robot.mass_matrix(q), atol=1e-5 * np.abs(h).max())


def test_chain_torque_is_euler_lagrange_of_its_own_mass_matrix():
    """With random (physically consistent) link parameters, c from the recursion equals
    dH/dt qd - 1/2 d/dq (qd^T H qd) by float64 autograd of the chain's own H(q), and H is
    symmetric positive definite."""
    robot = robots.load("ur5")
    model = chain_model(robot)
    torch.manual_seed(0)
    with torch.no_grad():
        model.chain.factor.add_(0.3 * torch.randn_like(model.chain.factor))
        model.chain.armature_raw.add_(torch.randn_like(model.chain.armature_raw))
    q, qd, qdd = (torch.tensor(v) for v in random_states(robot, 6, seed=2))
    _, coriolis, _ = model.chain.terms(q, qd, qdd)
    for b in range(len(q)):
        qb, qdb = q[b:b + 1].clone().requires_grad_(True), qd[b]

        def mass(x):
            return model.mass_matrix(x)[0]
        jac = torch.autograd.functional.jacobian(mass, qb)[..., 0, :]  # (n, n, n): dH_ij/dq_k
        h_dot_qd = torch.einsum("ijk,k,j->i", jac, qdb, qdb)
        d_kinetic = 0.5 * torch.einsum("ijk,i,j->k", jac, qdb, qdb)
        torch.testing.assert_close(coriolis[b], h_dot_qd - d_kinetic, rtol=1e-9, atol=1e-10)
    h = model.mass_matrix(q)
    torch.testing.assert_close(h, h.transpose(1, 2))
    assert torch.linalg.eigvalsh(h).min() > 0


@pytest.mark.slow
def test_chain_learns_what_the_network_cannot(tmp_path):
    """On a 3-DoF arm, a chain PENN trained on 18 s of motion fits held-out motion to
    < 1.5 % on every joint (measured 0.86, 0.07, 0.63 %); its folder saves and loads the
    same torque."""
    robot = robots.load("robot-friction")
    refs = sim.random_trajectories(robot, 4, 6.0, "mixed", seed=5)
    data = sim.simulate(robot, refs, 6.0, rate=100.0, seed=5)
    held = sim.simulate(robot, sim.random_trajectories(robot, 1, 6.0, "mixed", seed=9), 6.0,
                        rate=100.0, seed=9)
    config = train.chain_config(ModelConfig("penn", 3), robot)
    result = train.train(data, config, train.TrainConfig(epochs=300, batch_size=128,
                                                         threads=1), out=tmp_path / "m")
    assert result.model.config.chain_scale is not None
    tau = result.model.double().torque(*(torch.tensor(v) for v in (held.q, held.qd, held.qdd)))
    err = tau.detach().numpy() - held.tau_m
    per_joint = 100 * np.linalg.norm(err, axis=0) / np.linalg.norm(held.tau_m, axis=0)
    assert per_joint.max() < 1.5, per_joint
    loaded = train.load_model(tmp_path / "m").double()
    assert loaded.config == result.model.config
    torch.testing.assert_close(loaded.torque(*(torch.tensor(v) for v in (
        held.q, held.qd, held.qdd))), tau)


@pytest.mark.parametrize(("name", "kind"), [("robot-a", "penn"), ("ur5", "tspenn"),
                                           ("panda", "penn")])
def test_regressor_torque_is_the_recursions(name, kind):
    """Training's path (Pinocchio's joint torque regressor precomputed per sample, times
    the links' parameters) gives the Newton-Euler recursion's torque and g to float64
    precision, on links and armatures away from the start and a per-joint scale."""
    robot = robots.load(name)
    config = dataclasses.replace(train.chain_config(ModelConfig(kind, robot.dof), robot),
                                 alpha=3.0, joint_scale=tuple(np.linspace(0.5, 2.0, robot.dof)))
    model = build(config).double()
    torch.manual_seed(1)
    with torch.no_grad():
        for chain in (model.chain, model.gravity_chain):
            if chain is not None:
                chain.factor.add_(0.3 * torch.randn_like(chain.factor))
                chain.armature_raw.add_(torch.randn_like(chain.armature_raw))
    q, qd, qdd = random_states(robot, 40, seed=3)
    pin_model = robots.chain_model(*model.chain.kinematic_rows())
    y_dyn = torch.from_numpy(robots.torque_regressor(pin_model, q, qd, qdd, gravity=False))
    y_grav = torch.from_numpy(robots.gravity_regressor(pin_model, q))
    assert y_grav.shape == (40, robot.dof, 4 * robot.dof)
    states = [torch.tensor(v) for v in (q, qd, qdd)]
    with torch.no_grad():
        recursion = model.virtual_torque(*states)
        regressed = model.regressed_virtual_torque(states[1], states[2], y_dyn, y_grav)
        gravity = model.virtual_gravity(*model.to_virtual(states[0]))
        regressed_gravity = model.regressed_virtual_gravity(y_grav)
    scale = float(recursion.abs().max())
    assert float((regressed - recursion).abs().max()) <= 1e-12 * scale
    assert float((regressed_gravity - gravity).abs().max()) <= 1e-12 * scale
    # the full regressor at rest is the gravity regressor, padded with inertia columns
    full = robots.torque_regressor(pin_model, q, 0 * qd, 0 * qdd)
    links = np.arange(robot.dof)[:, None] * 10
    np.testing.assert_array_equal(full[:, :, (links + np.arange(4)).ravel()], y_grav.numpy())
    assert not full[:, :, (links + np.arange(4, 10)).ravel()].any()


def _friction_tspenn(trajectories: int, seconds: float, epochs: int, optimizer: str):
    """robot-friction, its simulated data, a chain TS-PENN and small settings."""
    robot = robots.load("robot-friction")
    data = sim.simulate(robot, sim.random_trajectories(robot, trajectories, seconds, "mixed",
                                                       seed=2), seconds, rate=50.0, seed=2)
    settings = train.TrainConfig(epochs=epochs, static_epochs=epochs,
                                 refine_epochs=epochs // 2, batch_size=64, speed_tol=0.05,
                                 accel_tol=0.5, min_static=10, threads=1,
                                 chain_optimizer=optimizer)
    return robot, data, train.chain_config(ModelConfig("tspenn", 3), robot), settings


def test_lbfgs_through_regressors_beats_adam_through_the_recursion(monkeypatch):
    """A chain TS-PENN trains through its regressors by full-batch L-BFGS (the default)
    and, past the regressor budget, through the recursion by Adam. On the same data and
    budget of rounds/epochs, the first ends far closer to the truth (H, g, f, torque on
    other states), and both start from the same model."""
    robot, data, config, settings = _friction_tspenn(6, 6.0, 8, "lbfgs")
    fast = train.train(data, config, settings)
    assert fast.metrics["chain_training"] == "regressor"
    assert {r["optimizer"] for r in fast.log} == {"lbfgs"}
    assert fast.metrics["optimizer_steps"] == sum(
        max(r["iterations"] for r in fast.log if r["phase"] == name)
        for name in ("gravity", "dynamics", "refine"))
    monkeypatch.setattr("penndyn.train._phases.REGRESSOR_BUDGET_BYTES", 0)
    slow = train.train(data, config, settings)
    assert slow.metrics["chain_training"] == "newton-euler"
    assert "optimizer" not in slow.log[0]
    q, qd, qdd = random_states(robot, 50, seed=4)
    states = [torch.tensor(v) for v in (q, qd, qdd)]
    truth = {"H": robot.mass_matrix(q), "g": robot.gravity(q),
             "tau": robot.inverse_dynamics(q, qd, qdd)}

    def errors(model):
        model = model.double()
        with torch.no_grad():
            out = {"H": model.mass_matrix(states[0]), "g": model.gravity(states[0]),
                   "tau": model.torque(*states)}
        return {k: float(np.linalg.norm(v.numpy() - truth[k]) / np.linalg.norm(truth[k]))
                for k, v in out.items()}

    start, lbfgs, adam = errors(build(config)), errors(fast.model), errors(slow.model)
    for key in truth:
        assert lbfgs[key] < 0.1 * adam[key] < 0.1 * start[key], (key, lbfgs, adam, start)


def test_adam_through_regressors_takes_the_recursions_steps(monkeypatch):
    """A chain TS-PENN trained by Adam through the regressors (``chain_optimizer="adam"``)
    and through the recursion (no regressor budget) take the same steps: after its three
    phases, the same H, g, f and torque, to float32 rounding. (Weights are not compared:
    the combinations of link parameters that no torque depends on get gradients of
    rounding size from the recursion, which Adam turns into steps, and none from the
    regressor.)"""
    robot, data, config, settings = _friction_tspenn(3, 4.0, 4, "adam")
    fast = train.train(data, config, settings)
    assert fast.metrics["chain_training"] == "regressor"
    assert "optimizer" not in fast.log[0]  # Adam's epochs
    monkeypatch.setattr("penndyn.train._phases.REGRESSOR_BUDGET_BYTES", 0)
    slow = train.train(data, config, settings)
    assert slow.metrics["chain_training"] == "newton-euler"
    states = [torch.tensor(v) for v in random_states(robot, 50, seed=4)]

    def outputs(model):
        model = model.double()
        with torch.no_grad():
            return {"H": model.mass_matrix(states[0]), "g": model.gravity(states[0]),
                    "f": model.friction(states[1]), "tau": model.torque(*states)}

    start, a, b = outputs(build(config)), outputs(fast.model), outputs(slow.model)
    for key, value in b.items():
        moved = float((value - start[key]).abs().max())
        gap = float((a[key] - value).abs().max())
        assert gap <= 1e-3 * moved, (key, gap, moved)


def test_tspenn_chain_keeps_its_gravity_apart_and_frozen_in_step_two():
    robot = robots.load("robot-a")
    model = chain_model(robot, "tspenn")
    gravity_ids = {id(p) for p in model.gravity_parameters()}
    mass_ids = {id(p) for p in model.mass_parameters()}
    assert gravity_ids and mass_ids and not gravity_ids & mass_ids
    q = torch.tensor(random_states(robot, 4)[0])
    with torch.no_grad():
        model.gravity_chain.factor.mul_(2.0)  # g follows the gravity chain, not the mass one
    torch.testing.assert_close(model.gravity(q), model.gravity_chain.gravity(q))
    assert not torch.allclose(model.gravity(q), model.chain.gravity(q))
    # step 2 alone (no step 1, no refinement): the gravity chain keeps its start, exactly
    friction = robots.load("robot-friction")
    data = sim.simulate(friction, sim.random_trajectories(friction, 3, 4.0, "mixed", seed=2),
                        4.0, rate=50.0, seed=2)
    start = build(train.chain_config(ModelConfig("tspenn", 3), friction))
    result = train.train(data, train.chain_config(ModelConfig("tspenn", 3), friction),
                         train.TrainConfig(epochs=3, static_epochs=0, refine_epochs=0,
                                           speed_tol=0.05, accel_tol=0.5, min_static=10,
                                           threads=1))
    trained = result.model
    assert torch.equal(trained.gravity_chain.factor, start.gravity_chain.factor)
    assert not torch.equal(trained.chain.factor, start.chain.factor)


@pytest.mark.parametrize(("name", "kind", "alpha"), [("ur5", "penn", "per-joint"),
                                                     ("panda", "tspenn", "scalar")])
def test_chain_float32_c_matches_the_float64_model(name, kind, alpha):
    """The generated C (pd_rnea, pd_sincos: no libm) gives the torque, g and f of the
    float64 model within float32 rounding, with and without the per-joint scale."""
    from penndyn.embedded import HostTorque, generate

    robot = robots.load(name)
    q, qd, qdd = random_states(robot, 200, seed=4)
    q = q + np.where(np.arange(200)[:, None] % 2 == 0, 6.0, -7.0)  # beyond +-2 pi too
    data = sim.simulate(robot, sim.random_trajectories(robot, 1, 2.0, "mixed", seed=1), 2.0,
                        rate=50.0)
    config = train.chain_config(ModelConfig(kind, robot.dof), robot)
    if alpha == "per-joint":
        config = train.choose_joint_scaling(data).apply(config)
    config = dataclasses.replace(config, chain_scale=train.choose_chain_scale(data, config))
    model = build(config)
    torch.manual_seed(3)
    with torch.no_grad():  # random, physically consistent links; friction head moved off
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    m64 = build(config).double()
    m64.load_state_dict(model.state_dict())
    x = [torch.tensor(v) for v in (q, qd, qdd)]
    with torch.no_grad():
        refs = (m64.torque(*x).numpy(), m64.gravity(x[0]).numpy(), m64.friction(x[1]).numpy())
    host = HostTorque(generate(model), robot.dof)
    for got, ref in ((host(q, qd, qdd), refs[0]), (host.gravity(q), refs[1]),
                     (host.friction(qd), refs[2])):
        per_sample = np.linalg.norm(got - ref, axis=1) / np.linalg.norm(ref, axis=1)
        assert per_sample.max() < 1e-5, per_sample.max()


def test_chain_configuration_errors():
    robot = robots.load("robot-a")
    config = train.chain_config(ModelConfig("penn", 3), robot)
    assert ModelConfig.from_dict(json.loads(config.to_json())) == config
    with pytest.raises(ModelConfigError, match="needs kinematics"):
        ModelConfig("penn", 3, mass_model="chain")
    with pytest.raises(ModelConfigError, match="3 rows of 15"):
        ModelConfig("penn", 3, mass_model="chain", kinematics=config.kinematics[:2],
                    gravity_vector=(0, 0, -9.81))
    with pytest.raises(ModelConfigError, match="only for mass_model 'chain'"):
        ModelConfig("penn", 3, kinematics=config.kinematics)
    with pytest.raises(ModelConfigError, match="unknown mass_model"):
        ModelConfig("penn", 3, mass_model="urdf")
    with pytest.raises(ModelConfigError, match="finite"):
        ModelConfig("penn", 3, mass_model="chain", kinematics=config.kinematics,
                    gravity_vector=(0, 0, float("nan")))
    from penndyn.quant import quantize
    with pytest.raises(ModelConfigError, match="network mass model only"):
        quantize(build(config), np.zeros((4, 3)), np.zeros((4, 3)))


def test_chain_refuses_a_prismatic_joint(tmp_path):
    urdf = tmp_path / "slide.urdf"
    text = arm_urdf("slide", (0.2, 0.2), (1.0, 0.5), 0.02, "zy", (-1, -1), (1, 1), (0, 0))
    urdf.write_text(text.replace('name="joint2" type="revolute"',
                                 'name="joint2" type="prismatic"'))
    with pytest.raises(RobotError, match="not a revolute joint"):
        robots.kinematic_chain(robots.load(str(urdf)))


def test_cli_trains_a_chain_with_the_robot_and_refuses_one_without(capsys, tmp_path):
    data = tmp_path / "d.npz"
    assert main(["simulate", "--robot", "robot-friction", "--seconds", "4", "--rate", "50",
                 "--trajectories", "4", "--hold", "0.4", "--move", "0.5", "--via-step", "0.5",
                 "--out", str(data)]) == 0
    capsys.readouterr()
    status = main(["train", str(data), "--model", "penn", "--mass-model", "chain",
                   "--epochs", "2", "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert status == 2 and err.startswith("penndyn: error: ") and "--robot" in err
    assert err.count("\n") == 1 and not (tmp_path / "m").exists()
    status = main(["train", str(data), "--model", "penn", "--robot", "robot-friction",
                   "--mass-model", "network", "--epochs", "2", "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert status == 2 and "does not use it" in err and not (tmp_path / "m").exists()
    status = main(["train", str(data), "--model", "penn", "--robot", "robot-7dof",
                   "--epochs", "2", "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert status == 2 and "has 7 joints but the model is configured for 3" in err
    assert not (tmp_path / "m").exists()
    status = main(["train", str(data), "--model", "tspenn", "--robot", "robot-friction",
                   "--epochs", "2", "--static-epochs", "2", "--refine-epochs", "1",
                   "--out", str(tmp_path / "m")])
    out = capsys.readouterr().out
    assert status == 0 and "mass model chain" in out
    links = next(line for line in out.splitlines() if "identified links" in line)
    masses = [float(v) for v in links.split("mass (kg) ")[1].split(";")[0].split()]
    assert len(masses) == 3 and all(v > 0 for v in masses)
    saved = json.loads((tmp_path / "m" / "config.json").read_text())["model"]
    assert saved["mass_model"] == "chain" and len(saved["kinematics"]) == 3
    status = main(["control", str(tmp_path / "m"), "--robot", "robot-friction",
                   "--seconds", "1"])
    assert status == 0 and "PD alone" in capsys.readouterr().out
    status = main(["export", str(tmp_path / "m"), "--target", "host", "--int8", "--data",
                   str(data), "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert status == 2 and "network mass model only" in err and err.count("\n") == 1
    assert not (tmp_path / "c").exists()
    status = main(["export", str(tmp_path / "m"), "--target", "host", "--out",
                   str(tmp_path / "c")])
    assert status == 0 and "pd_rnea" in (tmp_path / "c" / "penndyn_model.c").read_text()


@pytest.mark.slow
def test_chain_exports_to_onnx(tmp_path):
    pytest.importorskip("onnxruntime")
    from penndyn.embedded import export_onnx

    robot = robots.load("robot-a")
    model = build(train.chain_config(ModelConfig("penn", robot.dof), robot))
    report = export_onnx(model, tmp_path / "a.onnx", states=200)
    assert report["max_relative_error"] <= 1e-5 and (tmp_path / "a.onnx").stat().st_size


@pytest.mark.parametrize("target", ["arduino-mega", "rpi-zero"])
def test_chain_c_on_a_board_is_the_hosts(toolchain, target):
    """The chain's C on a simulated board gives the host's torque: on the AVR every
    constant (the gravity vector too) is read from flash, where a generic pointer would
    read RAM (it did: joint 2's gravity came out 0.037 for -2.413 N m)."""
    from penndyn.embedded import HostTorque, generate
    from penndyn.embedded._measure import bench_inputs, measure
    from penndyn.embedded._targets import get_target

    robot = robots.load("robot-friction")
    sources = generate(build(train.chain_config(ModelConfig("tspenn", 3), robot)))
    q, qd, qdd = (np.array([v]) for v in bench_inputs(3))
    want = HostTorque(sources, 3)(q, qd, qdd)[0]
    got = np.asarray(measure(sources, get_target(target), reps=2).result)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_warm_start_is_consistent_least_squares():
    """The chain's warm start: a consistent link is left as it is by the projection, an
    inconsistent one is moved onto J >= floor; on simulated data the start lowers the
    torque loss of a fresh chain PENN by orders of magnitude."""
    from penndyn.train import _chain_fit, _phases

    robot = robots.load("robot-a")
    true = torch.tensor(robots.inertial_parameters(robot))
    torch.testing.assert_close(_chain_fit._consistent(true, 1e-12), true, rtol=1e-9,
                               atol=1e-12)
    bad = true.clone()
    bad[0, 0] = -0.5  # a negative mass
    fixed = _chain_fit._consistent(bad, 1e-6)
    chain = build(train.chain_config(ModelConfig("penn", 3), robot)).chain.double()
    chain.set_inertial_parameters(fixed)  # a Cholesky factor exists: J is definite
    assert float(torch.linalg.eigvalsh(chain.pseudo_inertia().detach()).min()) >= 0.9e-6
    friction = robots.load("robot-friction")
    data = sim.simulate(friction, sim.random_trajectories(friction, 4, 6.0, "mixed", seed=3),
                        6.0, rate=50.0, seed=3)
    config = dataclasses.replace(train.chain_config(ModelConfig("penn", 3), friction),
                                 alpha=10.0, chain_scale=(1.0, 0.1))
    model = build(config)
    phase = _phases.Phase("joint", list(model.parameters()), data, None, 1)
    batches = _phases.PhaseTensors.of(model, phase)
    loss = _phases.loss_fn(model, "torque", False)
    with torch.no_grad():
        before = float(loss(*batches.train))
        _chain_fit.warm_start(model, batches.train, frozen_gravity=False)
        after = float(loss(*batches.train))
    assert after < 1e-3 * before, (before, after)


@pytest.mark.slow  # about 9 s on 2 idle cores
def test_a_chain_killed_inside_an_lbfgs_phase_resumes_to_the_same_model(tmp_path,
                                                                        monkeypatch):
    """An L-BFGS phase writes its checkpoint when it ends; a run killed inside one
    repeats that phase from its start on --resume and ends with the same weights, bit
    for bit, with no round logged twice."""
    from penndyn.train import _state

    robot = robots.load("robot-friction")
    data = sim.simulate(robot, sim.random_trajectories(robot, 6, 6.0, "mixed", seed=2),
                        6.0, rate=50.0, seed=2)
    config = train.chain_config(ModelConfig("tspenn", 3), robot)
    settings = train.TrainConfig(epochs=8, static_epochs=8, refine_epochs=4,
                                 speed_tol=0.05, accel_tol=0.5, min_static=10, threads=1)
    whole = train.train(data, config, settings, out=tmp_path / "whole")
    real_append = _state.append_log

    rounds = [r["epoch"] for r in whole.log if r["phase"] == "dynamics"]
    assert rounds  # killed after the phase's first round, before its checkpoint

    def killed(out_dir, record):
        real_append(out_dir, record)
        if record["phase"] == "dynamics" and record["epoch"] == rounds[0]:
            raise KeyboardInterrupt

    monkeypatch.setattr(_state, "append_log", killed)
    with pytest.raises(KeyboardInterrupt):
        train.train(data, config, settings, out=tmp_path / "cut")
    monkeypatch.setattr(_state, "append_log", real_append)
    resumed = train.train(data, config, settings, out=tmp_path / "cut", resume=True)
    assert resumed.metrics["resumed"]
    for key, value in whole.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[key]), key
    logged = [json.loads(line) for line in
              (tmp_path / "cut" / "train_log.jsonl").read_text().splitlines()]
    assert [(r["phase"], r["epoch"]) for r in logged] == [(r["phase"], r["epoch"])
                                                          for r in whole.log]


def test_an_unknown_chain_optimizer_is_refused_in_one_line():
    from penndyn.errors import PenndynError

    with pytest.raises(PenndynError, match="chain_optimizer must be one of adam, lbfgs, got 'sgd'"):
        train.TrainConfig(chain_optimizer="sgd")


def test_normal_equations_loss_is_the_phase_loss_and_feasible_keeps_the_fit():
    """The quadratic the warm start returns is the phase's torque loss at any parameters
    (speeds held), not only at its solution; moving a consistent solution along the
    gram's null directions until a link is indefinite and projecting it back by
    ``_feasible`` keeps the fit, where projecting the link alone does not."""
    from penndyn.train import _chain_fit, _phases

    friction = robots.load("robot-friction")
    data = sim.simulate(friction, sim.random_trajectories(friction, 4, 6.0, "mixed", seed=3),
                        6.0, rate=50.0, seed=3)
    config = dataclasses.replace(train.chain_config(ModelConfig("penn", 3), friction),
                                 alpha=10.0, chain_scale=(1.0, 0.1))
    model = build(config).double()
    phase = _phases.Phase("joint", list(model.parameters()), data, None, 1)
    batches = _phases.PhaseTensors.of(model, phase)
    loss = _phases.loss_fn(model, "torque", False)
    with torch.no_grad():
        quadratic = _chain_fit.warm_start(model, batches.train, frozen_gravity=False)
        assert quadratic is not None
        torch.testing.assert_close(quadratic.loss(model), loss(*batches.train),
                                   rtol=1e-7, atol=1e-12)
        gen = torch.Generator().manual_seed(0)
        for p in model.chain.parameters():  # elsewhere than the start
            p.add_(0.05 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
        torch.testing.assert_close(quadratic.loss(model), loss(*batches.train),
                                   rtol=1e-7, atol=1e-12)
    n = 3
    with torch.no_grad():
        x = _chain_fit._current(model, model.friction_head.coefficients(torch.float64))
    gram, count = quadratic.gram, quadratic.count
    norms = gram.diagonal().clamp_min(1e-6 * float(gram.diagonal().mean())).sqrt()
    values, vectors = torch.linalg.eigh(gram / norms[:, None] / norms[None, :])
    null = vectors[:, values < 1e-9 * float(values.max())] / norms[:, None]
    assert null.shape[1] > 0  # the chain has combinations no torque sees
    floor = 1e-6 * float(model.chain._armature_scale)

    def indefinite(y):
        j = _chain_fit._pseudo_inertia(y[:10 * n].reshape(n, 10))
        return float(torch.linalg.eigvalsh(j).min()) < -1e-3

    moved = x + null @ (3.0 * null.T @ torch.ones(len(x), dtype=torch.float64)) / float(
        (null.T @ torch.ones(len(x), dtype=torch.float64)).norm())
    step = 1.0
    while not indefinite(moved) and step < 1e6:  # far enough that a link is indefinite
        step *= 4
        moved = x + step * (moved - x)
    assert indefinite(moved)

    def increase(z):
        d = z - moved
        return float(d @ gram @ d) / count

    plain = moved.clone()
    plain[:10 * n] = _chain_fit._consistent(moved[:10 * n].reshape(n, 10), floor).reshape(-1)
    kept = _chain_fit._feasible(moved, gram, n, floor, 0.0)
    assert not indefinite(kept)
    assert increase(kept) < 1e-3 * increase(plain), (increase(kept), increase(plain))


def test_a_chain_tspenn_refines_without_the_static_anchor():
    """TS-PENN's step 3 anchors g to the static samples' torque only where g and the
    friction could trade (a friction network); a chain beside the structured head is
    separated by its form, and the anchor would pull g toward static friction."""
    from penndyn.train import _phases

    robot = robots.load("robot-friction")
    data = sim.simulate(robot, sim.random_trajectories(robot, 3, 4.0, "mixed", seed=2),
                        4.0, rate=50.0, seed=2)
    settings = train.TrainConfig(speed_tol=0.05, accel_tol=0.5, min_static=10)
    train_set, val_set, _ = data.split((0.4, 0.3, 0.3), seed=0)
    chain = build(train.chain_config(ModelConfig("tspenn", 3), robot))
    network = build(dataclasses.replace(train.chain_config(ModelConfig("tspenn", 3), robot),
                                        friction_head="structured+network"))
    refine = _phases.phases_for(chain, train_set, val_set, settings)[-1]
    assert refine.name == "refine" and refine.anchor is None
    refine = _phases.phases_for(network, train_set, val_set, settings)[-1]
    assert refine.anchor is not None and len(refine.anchor) >= 10


def test_weighted_normal_equations_are_the_weighted_phase_loss():
    """With a weight per joint (``TrainConfig.joint_weighting``) the warm start solves the
    weighted loss: its quadratic equals the weighted torque loss at the start and at
    other parameters, and its start fits the weighted loss at least as well as the
    unweighted start does."""
    from penndyn.train import _chain_fit, _phases

    friction = robots.load("robot-friction")
    data = sim.simulate(friction, sim.random_trajectories(friction, 4, 6.0, "mixed", seed=3),
                        6.0, rate=50.0, seed=3)
    config = dataclasses.replace(train.chain_config(ModelConfig("penn", 3), friction),
                                 alpha=10.0, chain_scale=(1.0, 0.1))
    weights = (0.2, 1.1, 1.7)
    model, plain = build(config).double(), build(config).double()
    plain.load_state_dict(model.state_dict())
    phase = _phases.Phase("joint", list(model.parameters()), data, None, 1,
                          joint_weights=weights)
    batches = _phases.PhaseTensors.of(model, phase)
    weighted = _phases.loss_fn(model, "torque", False, weights)
    with torch.no_grad():
        quadratic = _chain_fit.warm_start(model, batches.train, frozen_gravity=False,
                                          weights=weights)
        torch.testing.assert_close(quadratic.loss(model), weighted(*batches.train),
                                   rtol=1e-7, atol=1e-12)
        gen = torch.Generator().manual_seed(1)
        for p in model.chain.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
        torch.testing.assert_close(quadratic.loss(model), weighted(*batches.train),
                                   rtol=1e-7, atol=1e-12)
        _chain_fit.warm_start(plain, batches.train, frozen_gravity=False)
        assert not torch.allclose(weighted(*batches.train),
                                  _phases.loss_fn(model, "torque", False)(*batches.train))
        _chain_fit.warm_start(model, batches.train, frozen_gravity=False, weights=weights)
        assert float(weighted(*batches.train)) <= float(
            _phases.loss_fn(plain, "torque", False, weights)(*batches.train)) * (1 + 1e-9)
