from __future__ import annotations

import os

import numpy as np
import pytest

from penndyn import robots, sim


def arm_urdf(name, lengths, masses, radius, axes, lower, upper, damping) -> str:
    """A URDF of the same arm ``robots.serial_arm`` builds, written independently."""
    axis_vec = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}
    parts = [f'<robot name="{name}">', '<link name="base"/>']
    parent, offset = "base", 0.0
    for i, (length, m) in enumerate(zip(lengths, masses, strict=True)):
        ixx = m * (3 * radius**2 + length**2) / 12
        izz = m * radius**2 / 2
        parts += [
            f'<joint name="joint{i + 1}" type="revolute">',
            f'  <parent link="{parent}"/><child link="link{i + 1}"/>',
            f'  <origin xyz="0 0 {offset}" rpy="0 0 0"/><axis xyz="{axis_vec[axes[i]]}"/>',
            f'  <limit lower="{lower[i]}" upper="{upper[i]}" effort="100" velocity="10"/>',
            f'  <dynamics damping="{damping[i]}" friction="0"/>',
            "</joint>",
            f'<link name="link{i + 1}"><inertial><origin xyz="0 0 {length / 2}" rpy="0 0 0"/>',
            f'  <mass value="{m}"/>',
            f'  <inertia ixx="{ixx}" iyy="{ixx}" izz="{izz}" ixy="0" ixz="0" iyz="0"/>',
            "</inertial></link>",
        ]
        parent, offset = f"link{i + 1}", length
    parts.append("</robot>")
    return "\n".join(parts)


@pytest.fixture(scope="session")
def robot_a():
    return robots.load("robot-a")


@pytest.fixture(scope="session")
def friction_robot():
    return robots.load("robot-friction")


@pytest.fixture(scope="session")
def friction_data(friction_robot):
    """Two trajectories (via points, sinusoids) of 8 s at 250 Hz."""
    refs = sim.random_trajectories(friction_robot, 2, 8.0, "mixed", seed=3)
    return sim.simulate(friction_robot, refs, 8.0, rate=250.0, seed=3)


@pytest.fixture(scope="session")
def search_data(tmp_path_factory):
    """A small robot-friction data set the search tests' children train on."""
    robot = robots.load("robot-friction")
    refs = sim.random_trajectories(robot, 3, 6.0, "mixed", seed=2)
    path = tmp_path_factory.mktemp("nas") / "data.npz"
    sim.simulate(robot, refs, 6.0, 40.0, seed=2).save(path)
    return path


def random_states(robot, count, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.lower_limits, robot.upper_limits, (count, robot.dof))
    qd = rng.normal(0, 1.5, (count, robot.dof))
    qdd = rng.normal(0, 3.0, (count, robot.dof))
    return q, qd, qdd


def _toolchain_missing() -> list[str]:
    import shutil
    from pathlib import Path

    tools = ["avr-gcc", "simavr", "arm-none-eabi-gcc", "qemu-system-arm", "qemu-arm"]
    missing = [t for t in tools if shutil.which(t) is None]
    include = os.environ.get("QEMU_PLUGIN_INCLUDE", "/usr/local/include")
    if not (Path(include) / "qemu-plugin.h").exists():
        missing.append("qemu-plugin.h")
    return missing


@pytest.fixture(scope="session")
def toolchain():
    """Skip (outside CI only) when the cross toolchains are absent; in CI they must exist."""
    missing = _toolchain_missing()
    if missing:
        reason = f"cross toolchain absent ({', '.join(missing)}): scripts/install-toolchains.sh"
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the toolchain tests: {reason}")
        pytest.skip(reason)
