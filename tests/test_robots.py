"""Robot ground truth against Pinocchio and independent references."""

from __future__ import annotations

import json
import re

import numpy as np
import pinocchio as pin
import pytest
from conftest import arm_urdf, random_states

from penndyn import robots
from penndyn.errors import DataError, RobotError

PRESETS = list(robots.PRESETS)


def rel(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)


@pytest.mark.parametrize("name", PRESETS)
def test_terms_sum_to_rnea(name):
    robot = robots.load(name)
    q, qd, qdd = random_states(robot, 50, seed=1)
    H = robot.mass_matrix(q)
    total = np.einsum("bij,bj->bi", H, qdd) + robot.coriolis(q, qd) + robot.gravity(q)
    data = robot.model.createData()
    ref = np.array([pin.rnea(robot.model, data, *s) for s in zip(q, qd, qdd, strict=True)])
    assert rel(total, ref) < 1e-10
    assert rel(robot.rigid_body_torque(q, qd, qdd), ref) < 1e-12
    assert rel(robot.inertia_torque(q, qdd), np.einsum("bij,bj->bi", H, qdd)) < 1e-10


@pytest.mark.parametrize("name", PRESETS)
def test_mass_matrix_symmetric_positive_definite(name):
    robot = robots.load(name)
    q, _, _ = random_states(robot, 200, seed=2)
    H = robot.mass_matrix(q)
    assert np.allclose(H, np.transpose(H, (0, 2, 1)), rtol=0, atol=1e-15 * np.abs(H).max())
    assert np.all(np.linalg.eigvalsh(H)[:, 0] > 0)


def test_table1_magnitudes_follow_the_paper():
    for name, target in robots.TABLE1_MAGNITUDES.items():
        measured = robots.magnitudes(robots.load(name)).mass_matrix
        assert target / 1.5 <= measured <= target * 1.5, (name, measured, target)
    # Robots b..g are exact scalings of robot-a: masses s^3, lengths s.
    a, g = robots.load("robot-a"), robots.load("robot-g")
    s = robots.table1_scale("robot-g")
    assert np.isclose(g.model.inertias[3].mass, s**3 * a.model.inertias[3].mass)
    ratio = robots.magnitudes(g).gravity / robots.magnitudes(a).gravity
    assert np.isclose(ratio, s**4, rtol=1e-9)


def test_single_link_pendulum_matches_hand_formulae():
    m, length, r, armature = 0.7, 0.4, 0.03, 0.05
    arm = robots.serial_arm("pendulum", [length], [m], r, axes="y", armature=armature)
    q = np.linspace(-1.5, 1.5, 7)[:, None]
    # Link along z, rotating about y: COM height (l/2) cos q, so g(q) = -m g0 (l/2) sin q.
    g0 = 9.81
    assert np.allclose(arm.gravity(q)[:, 0], -m * g0 * length / 2 * np.sin(q[:, 0]), rtol=1e-12)
    inertia = m * (3 * r**2 + length**2) / 12 + m * (length / 2) ** 2 + armature
    assert np.allclose(arm.mass_matrix(q)[:, 0, 0], inertia, rtol=1e-12)
    assert np.allclose(arm.coriolis(q, np.ones_like(q)), 0.0, atol=1e-14)


@pytest.mark.parametrize("name", ["robot-a", "robot-friction", "robot-7dof"])
def test_coriolis_matches_christoffel_symbols_of_H(name):
    """c_i = sum_jk (dH_ij/dq_k - 1/2 dH_jk/dq_i) qd_j qd_k, dH by central differences."""
    robot = robots.load(name)
    q, qd, _ = random_states(robot, 5, seed=4)
    n, h = robot.dof, 1e-6
    for qi, qdi in zip(q, qd, strict=True):
        dH = np.empty((n, n, n))  # dH[k] = dH/dq_k
        for k in range(n):
            e = np.zeros(n)
            e[k] = h
            dH[k] = (robot.mass_matrix(qi + e) - robot.mass_matrix(qi - e)) / (2 * h)
        c_ref = np.einsum("kij,j,k->i", dH, qdi, qdi)
        c_ref -= 0.5 * np.einsum("ijk,j,k->i", dH, qdi, qdi)
        atol = 1e-8 * np.abs(c_ref).max()
        assert np.allclose(robot.coriolis(qi, qdi), c_ref, rtol=1e-6, atol=atol)


def test_friction_and_dynamics_are_consistent(friction_robot):
    robot = friction_robot
    q, qd, qdd = random_states(robot, 40, seed=5)
    beta = robot.friction_coefficients
    assert np.array_equal(robot.friction(qd), -beta * qd)
    tau_m = robot.inverse_dynamics(q, qd, qdd)
    assert rel(tau_m + robot.friction(qd), robot.rigid_body_torque(q, qd, qdd)) < 1e-12
    assert rel(robot.forward_dynamics(q, qd, tau_m), qdd) < 1e-10
    # A single state is a batch of one.
    assert robot.gravity(q[0]).shape == (robot.dof,)
    assert np.array_equal(robot.gravity(q[0]), robot.gravity(q[:1])[0])


def test_bad_states_are_rejected(robot_a):
    with pytest.raises(DataError, match="shape"):
        robot_a.gravity(np.zeros((4, 2)))
    with pytest.raises(DataError, match="NaN"):
        robot_a.gravity([0.0, np.nan, 0.0])
    with pytest.raises(DataError, match="batch sizes"):
        robot_a.coriolis(np.zeros((3, 3)), np.zeros((2, 3)))


def test_builder_rejects_nonsense():
    with pytest.raises(RobotError, match="radius"):
        robots.serial_arm("x", [0.1], [1.0], radius=0.0)
    with pytest.raises(RobotError, match="masses"):
        robots.serial_arm("x", [0.1, 0.1], [1.0])
    with pytest.raises(RobotError, match="axes"):
        robots.serial_arm("x", [0.1], [1.0], axes="q")
    with pytest.raises(RobotError, match="friction"):
        robots.serial_arm("x", [0.1], [1.0], friction=-1.0)


def test_unknown_robot_lists_known_names():
    with pytest.raises(RobotError, match="robot-a.*robot-7dof"):
        robots.load("robot-zz")


def test_urdf_matches_builder(tmp_path):
    lengths, masses, radius = (0.3, 0.25, 0.2), (1.2, 0.9, 0.5), 0.03
    axes, lower, upper, damping = "zyy", (-3, -2, -2), (3, 2, 2), (0.4, 0.3, 0.2)
    path = tmp_path / "arm.urdf"
    path.write_text(arm_urdf("arm", lengths, masses, radius, axes, lower, upper, damping))
    loaded = robots.load(path)
    built = robots.serial_arm("arm", lengths, masses, radius, axes, lower, upper, damping)
    assert loaded.dof == 3
    assert np.allclose(loaded.friction_coefficients, damping)
    assert np.allclose(loaded.lower_limits, lower) and np.allclose(loaded.upper_limits, upper)
    q, qd, qdd = random_states(built, 30, seed=6)
    assert rel(loaded.mass_matrix(q), built.mass_matrix(q)) < 1e-12
    assert rel(loaded.rigid_body_torque(q, qd, qdd), built.rigid_body_torque(q, qd, qdd)) < 1e-12
    # Locking a joint removes it.
    assert robots.from_urdf(path, locked_joints=["joint3"]).dof == 2
    with pytest.raises(RobotError, match="no joint named"):
        robots.from_urdf(path, locked_joints=["elbow"])


def test_bad_urdf_gets_clear_errors(tmp_path):
    with pytest.raises(RobotError, match="not found"):
        robots.from_urdf(tmp_path / "missing.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'><joint></robot")
    with pytest.raises(RobotError, match="could not read URDF"):
        robots.load(bad)


@pytest.mark.skipif(not robots.real_robots_available(), reason="example-robot-data not installed")
@pytest.mark.parametrize(("name", "dof"), [("panda", 7), ("ur5", 6)])
def test_real_robots(name, dof):
    robot = robots.load(name)
    assert robot.dof == dof
    q, qd, qdd = random_states(robot, 20, seed=7)
    data = robot.model.createData()
    ref = np.array([pin.rnea(robot.model, data, *s) for s in zip(q, qd, qdd, strict=True)])
    total = np.einsum("bij,bj->bi", robot.mass_matrix(q), qdd)
    total += robot.coriolis(q, qd) + robot.gravity(q)
    assert rel(total, ref) < 1e-10
    assert np.all(np.linalg.eigvalsh(robot.mass_matrix(q))[:, 0] > 0)


def test_a_broken_urdf_is_one_line_with_the_parsers_words(tmp_path, capfd):
    """urdfdom prints its parse error on file descriptor 2 itself; it goes into the one
    line of the error instead."""
    from penndyn import robots
    from penndyn.errors import RobotError

    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot")
    with pytest.raises(RobotError) as info:
        robots.from_urdf(bad)
    message = str(info.value)
    assert "could not read URDF" in message and "\n" not in message
    assert "XML_ERROR" in message  # the parser's own words, kept
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize(("edit", "message"), [
    (lambda u: u.replace('<mass value="1.2"/>', '<mass value="nan"/>').encode(),
     "mass [nan] is not a float"),
    (lambda u: u.replace('<mass value="1.2"/>', '<mass value="-1.2"/>').encode(),
     "mass -1.2 kg"),
    (lambda u: u.replace('ixx="', 'ixx="inf" data-ixx="', 1).encode(), "not a valid double"),
    (lambda u: u.replace('name="arm"', 'name="bras-m\u00e9canique"').encode("latin-1"),
     "not UTF-8 text (byte 0xe9"),
    (lambda u: re.sub(r'ixx="[^"]*"', 'ixx="-1"', u, count=1).encode(),
     "positive semidefinite inertia"),
    (lambda u: u.replace('lower="-3"', 'lower="5"', 1).encode(), "position limits [5, 3]"),
    (lambda u: u.replace('<mass value="1.2"/>', '<mass value="1e308"/>').encode(),
     "mass 1e+308 kg"),
])
def test_a_urdf_the_parser_half_reads_is_refused_in_one_line(edit, message, tmp_path,
                                                             capfd):
    """urdfdom skips an inertial it cannot parse and builds the link massless (was: exit
    0, a wrong robot, its errors on stderr); a non-UTF-8 file was a UnicodeDecodeError."""
    lengths, masses, radius = (0.3, 0.25, 0.2), (1.2, 0.9, 0.5), 0.03
    path = tmp_path / "arm.urdf"
    path.write_bytes(edit(arm_urdf("arm", lengths, masses, radius, "zyy", (-3, -2, -2),
                                   (3, 2, 2), (0.4, 0.3, 0.2))))
    with pytest.raises(RobotError) as info:
        robots.from_urdf(path)
    assert message in str(info.value) and "\n" not in str(info.value), info.value
    assert capfd.readouterr().err == ""


def _two_armed_urdf() -> str:
    """A torso on a revolute waist with two 2-link arms (joints l1 l2, r1 r2)."""
    def link(name, m, z):
        return (f'<link name="{name}"><inertial><origin xyz="0.02 0.01 {z}" rpy="0 0 0"/>'
                f'<mass value="{m}"/><inertia ixx="0.02" iyy="0.03" izz="0.01" ixy="0" '
                'ixz="0" iyz="0"/></inertial></link>')

    def joint(name, parent, child, xyz, axis):
        return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/>'
                f'<child link="{child}"/><origin xyz="{xyz}" rpy="0.1 0 0"/>'
                f'<axis xyz="{axis}"/><limit lower="-3" upper="3" effort="50" velocity="5"/>'
                '</joint>')

    parts = ['<robot name="two_arms">', '<link name="base_link"/>', link("torso", 10, 0.3),
             joint("waist", "base_link", "torso", "0 0 0.1", "0 0 1")]
    for side, y in (("left", 0.2), ("right", -0.2)):
        s = side[0]
        parts += [link(f"{side}_upper", 2, 0.15), link(f"{side}_fore", 1, 0.12),
                  joint(f"{s}1", "torso", f"{side}_upper", f"0 {y} 0.5", "0 1 0"),
                  joint(f"{s}2", f"{side}_upper", f"{side}_fore", "0 0 0.3", "1 0 0")]
    return "\n".join([*parts, "</robot>"])


def test_a_chain_is_taken_out_of_a_larger_robot(tmp_path):
    path = tmp_path / "two_arms.urdf"
    path.write_text(_two_armed_urdf())
    full = robots.load(path)
    left = robots.load(path, chain="torso:left_fore")
    assert left.dof == 2 and list(left.model.names[1:]) == ["l1", "l2"]
    # the arm's dynamics are the whole robot's with the other joints locked at 0: the
    # same torques on its joints as Pinocchio's full model at rest elsewhere
    q, qd, qdd = random_states(left, 20, seed=4)
    idx = [full.model.getJointId(n) - 1 for n in ("l1", "l2")]
    for k in range(20):
        qf, vf, af = (np.zeros(full.dof) for _ in range(3))
        qf[idx], vf[idx], af[idx] = q[k], qd[k], qdd[k]
        tau_full = pin.rnea(full.model, full.model.createData(), qf, vf, af)[idx]
        tau = pin.rnea(left.model, left.model.createData(), q[k], qd[k], qdd[k])
        np.testing.assert_allclose(tau, tau_full, rtol=1e-10, atol=1e-10)
    assert robots.load(path, chain="base_link:right_fore").model.names[1:].tolist() == [
        "waist", "r1", "r2"]
    assert list(robots.load(path, chain="waist, r1").model.names[1:]) == ["waist", "r1"]
    with pytest.raises(RobotError, match="available chains: base_link:left_fore, "
                                         "base_link:right_fore"):
        robots.load(path, chain="torso:left_hand")
    with pytest.raises(RobotError, match="not below"):
        robots.load(path, chain="left_fore:torso")
    with pytest.raises(RobotError, match="not in the order"):
        robots.load(path, chain="l2,l1")
    with pytest.raises(RobotError, match="not one serial chain"):
        robots.load(path, chain="l1,r1")
    with pytest.raises(RobotError, match="no joint named 'x1'"):
        robots.load(path, chain="l1,x1")
    with pytest.raises(RobotError, match="not of the robot"):
        robots.load("robot-a", chain="a:b")


def test_train_and_least_squares_take_an_arm_out_of_a_larger_robot(tmp_path, capsys):
    from penndyn import sim
    from penndyn.cli import main

    path = tmp_path / "two_arms.urdf"
    path.write_text(_two_armed_urdf())
    arm = robots.load(path, chain="torso:left_fore")
    refs = sim.random_trajectories(arm, 3, 4.0, "mixed", seed=2)
    data = sim.simulate(arm, refs, 4.0, rate=50.0, seed=2)
    data.save(tmp_path / "left.npz")
    base = ["--robot", str(path), "--chain"]
    train_left = ["train", str(tmp_path / "left.npz"), "--model", "penn"]
    assert main(["baseline", str(tmp_path / "left.npz"), "--method", "least-squares",
                 *base, "torso:left_fore", "--json", str(tmp_path / "ls.json")]) == 0
    ls = json.loads((tmp_path / "ls.json").read_text())
    assert ls["torque_error_percent"] < 1e-6, ls["torque_error_percent"]  # the exact model
    assert main([*train_left, *base, "torso:left_fore", "--steps",
                 "20", "--out", str(tmp_path / "m")]) == 0
    capsys.readouterr()
    # a link that is not there, a chain of other DoF, --chain without a URDF: one line,
    # and nothing written
    assert main([*train_left, *base, "torso:left_hand", "--out",
                 str(tmp_path / "m2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "available chains" in err
    assert not (tmp_path / "m2").exists()
    assert main([*train_left, *base, "base_link:left_fore",
                 "--out", str(tmp_path / "m3")]) == 2
    assert "3 joints" in capsys.readouterr().err and not (tmp_path / "m3").exists()
    assert main([*train_left, "--chain", "torso:left_fore",
                 "--out", str(tmp_path / "m4")]) == 2
    assert "--robot URDF" in capsys.readouterr().err
