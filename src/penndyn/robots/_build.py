"""Robot constructors: a serial-arm builder, URDF loading, real arms of example-robot-data."""

from __future__ import annotations

import importlib.util
import math
import os
import sys
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

from penndyn.errors import PenndynWarning, RobotError
from penndyn.robots._friction import JointFriction
from penndyn.robots._robot import Robot

_JOINTS = {"x": pin.JointModelRX, "y": pin.JointModelRY, "z": pin.JointModelRZ}


def cylinder_inertia(mass: float, length: float, radius: float) -> pin.Inertia:
    """Spatial inertia of a solid cylinder along the local z axis, base at the origin.

    mass in kg, length and radius in m; the centre of mass lies at (0, 0, length / 2).
    """
    izz = 0.5 * mass * radius**2
    ixx = mass * (3.0 * radius**2 + length**2) / 12.0
    return pin.Inertia(mass, np.array([0.0, 0.0, length / 2.0]), np.diag([ixx, ixx, izz]))


def serial_arm(
    name: str,
    lengths: Sequence[float],
    masses: Sequence[float],
    radius: float | Sequence[float] = 0.02,
    axes: str | None = None,
    lower: Sequence[float] | None = None,
    upper: Sequence[float] | None = None,
    friction: float | Sequence[float] | JointFriction = 0.0,
    armature: float | Sequence[float] = 0.0,
    max_velocity: float = 10.0,
    max_effort: float = 1.0e4,
    description: str = "",
) -> Robot:
    """Build a serial arm of revolute joints with cylindrical links.

    Joint i+1 sits at the tip of link i; every link is a solid cylinder along its
    joint frame's z axis (so the arm points straight up at q = 0). ``axes`` gives each
    joint's rotation axis, by default ``"z"`` for the first joint and ``"y"`` for the
    rest (a typical arm: base yaw, then pitch joints).

    Args:
        lengths: link lengths (m), one per joint.
        masses: link masses (kg).
        radius: link radius (m), > 0 so that H(q) is never singular.
        axes: rotation axes, a string of x, y, z of length dof.
        lower, upper: joint position limits (rad); by default +-pi for z joints and
            +-2 rad for the others.
        friction: a ``JointFriction`` law, or viscous friction coefficients beta
            (N m s/rad), scalar or per joint.
        armature: reflected rotor inertia of each joint's motor (kg m^2), added to the
            diagonal of H(q) (Pinocchio's ``model.armature``).
        max_velocity, max_effort: limits stored in the model (rad/s, N m).
    """
    lengths_a = np.asarray(lengths, dtype=float)
    masses_a = np.asarray(masses, dtype=float)
    n = lengths_a.size
    if n == 0 or lengths_a.ndim != 1 or masses_a.shape != lengths_a.shape:
        raise RobotError(
            f"serial_arm needs as many masses as lengths (>= 1), got {lengths_a.size} "
            f"lengths and {masses_a.size} masses"
        )
    radii = np.broadcast_to(np.asarray(radius, dtype=float), (n,))
    for label, values in (("lengths", lengths_a), ("masses", masses_a), ("radius", radii)):
        if not np.all(np.isfinite(values)) or np.any(values <= 0):
            raise RobotError(f"serial_arm {label} must be finite and > 0, got {values}")
    axes = axes if axes is not None else "z" + "y" * (n - 1)
    if len(axes) != n or any(a not in _JOINTS for a in axes):
        raise RobotError(f"axes must be a string of {n} letters from x, y, z, got {axes!r}")
    default_lo = np.array([-math.pi if a == "z" else -2.0 for a in axes])
    lo = default_lo if lower is None else np.asarray(lower, dtype=float)
    hi = -default_lo if upper is None else np.asarray(upper, dtype=float)
    if lo.shape != (n,) or hi.shape != (n,) or np.any(lo >= hi):
        raise RobotError(f"joint limits must be {n} pairs with lower < upper, got {lo}, {hi}")
    law = (friction if isinstance(friction, JointFriction)
           else JointFriction.make(n, viscous=friction))
    beta = np.array(law.viscous)
    rotor = np.broadcast_to(np.asarray(armature, dtype=float), (n,))
    if not np.all(np.isfinite(rotor)) or np.any(rotor < 0):
        raise RobotError(f"armature must be finite and >= 0, got {rotor}")

    model = pin.Model()
    model.name = name
    parent = 0
    placement = pin.SE3.Identity()
    for i in range(n):
        joint = _JOINTS[axes[i]]()
        parent = model.addJoint(
            parent,
            joint,
            placement,
            f"joint{i + 1}",
            np.array([max_effort]),
            np.array([max_velocity]),
            lo[i : i + 1],
            hi[i : i + 1],
        )
        model.appendBodyToJoint(
            parent, cylinder_inertia(masses_a[i], lengths_a[i], radii[i]), pin.SE3.Identity()
        )
        placement = pin.SE3(np.eye(3), np.array([0.0, 0.0, lengths_a[i]]))
    model.damping = beta.copy()
    model.armature = rotor.copy()
    return Robot(name, model, law, description)


def from_urdf(
    path: str | os.PathLike[str],
    friction: float | Sequence[float] | JointFriction | None = None,
    locked_joints: Sequence[str] = (),
    name: str | None = None,
    chain: str | None = None,
) -> Robot:
    """Load a robot from a URDF file (kinematics and inertias; meshes are not needed).

    Args:
        path: the URDF file.
        friction: a ``JointFriction`` law or viscous friction beta (N m s/rad); by
            default viscous friction with the joints' URDF
            ``<dynamics damping=...>`` values.
        locked_joints: names of joints to lock at their neutral position (for example a
            gripper's fingers), removing them from the model.
        name: the robot's name; by default the URDF's.
        chain: the arm to take out of a larger robot (a two-armed robot, a mobile
            manipulator): ``BASE_LINK:TIP_LINK`` (the joints between the two links) or
            the joint names in the data's order, comma-separated; every other joint is
            locked at its neutral position, its links carried by the link it hangs on.
    """
    file = Path(path)
    if not file.is_file():
        raise RobotError(f"URDF file not found: {file}")
    try:
        file.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RobotError(f"could not read URDF {file}: it is not UTF-8 text (byte "
                         f"0x{exc.object[exc.start]:02x} at offset {exc.start}); the URDF "
                         "parser reads UTF-8 only: save the file as UTF-8") from None
    model, error, said = _capturing_fd2(lambda: pin.buildModelFromUrdf(str(file)))
    if error is not None:
        first = (str(error).strip().splitlines() or [type(error).__name__])[0]
        parser = " ".join(said.split())
        raise RobotError(f"could not read URDF {file}: {first}"
                         + (f" (the parser: {parser[:200]})" if parser else "")) from None
    _check_parser_output(said, file)
    _check_inertias(model, file)
    if chain is not None:
        keep = _chain_joints(model, chain, str(file))
        locked_joints = [*locked_joints, *(model.names[j] for j in range(1, model.njoints)
                                           if j not in keep and model.joints[j].nv > 0)]
    robot = _finish(model, friction, locked_joints, name or model.name or file.stem,
                    str(file))
    if chain is not None and list(robot.model.parents[1:]) != list(range(robot.dof)):
        raise RobotError(f"the joints of --chain {chain!r} are not one serial chain in {file}"
                         "; available chains: " + (", ".join(_chains(model)) or "none"))
    if chain is not None and "," in chain:
        wanted = [j.strip() for j in chain.split(",")]
        if list(robot.model.names[1:]) != wanted:
            raise RobotError(f"the joints of --chain are not in the order of their chain in "
                             f"{file}: {', '.join(robot.model.names[1:])}")
    return robot


def _check_parser_output(said: str, file: Path) -> None:
    """urdfdom prints what it skipped on fd 2 and builds the model without it (a link
    whose ``<mass value="nan"/>`` it cannot parse comes out massless): its errors refuse
    the URDF in one line; its warnings are one warning line."""
    lines = [" ".join(line.split()) for line in said.splitlines() if line.strip()]
    messages = [line for line in lines if not line.startswith("at line ")]
    errors = [line.removeprefix("Error:").strip() for line in messages
              if line.startswith("Error:")]
    if errors:
        raise RobotError(f"could not read URDF {file}: the parser: {'; '.join(errors)[:300]}")
    if messages:
        warnings.warn(f"URDF {file}: the parser: {'; '.join(messages)[:300]}",
                      PenndynWarning, stacklevel=3)


#: A URDF value beyond this magnitude is refused (no link weighs 1e9 kg, no joint's limit
#: is 1e9 rad): 1e308 where a number was meant to be large is not a robot.
IMPLAUSIBLE = 1e9


def _check_inertias(model: pin.Model, file: Path) -> None:
    """What urdfdom reads but no robot has: every link's mass, centre of mass and
    inertia finite and under 1e9 in magnitude, no mass negative, no inertia matrix with a
    negative eigenvalue; friction and damping finite, >= 0 and under 1e9; each joint's
    lower limit at most its upper, both under 1e9 in magnitude."""
    for j in range(1, model.njoints):
        inertia = model.inertias[j]
        matrix = np.asarray(inertia.inertia)
        values = np.concatenate([[inertia.mass], inertia.lever, matrix.ravel()])
        bad = (not np.all(np.isfinite(values)) or inertia.mass < 0
               or np.max(np.abs(values)) > IMPLAUSIBLE)
        if not bad:
            eig = np.linalg.eigvalsh(0.5 * (matrix + matrix.T))
            bad = eig[0] < -1e-9 * max(1.0, float(np.abs(eig).max()))
        if bad:
            raise RobotError(f"could not use URDF {file}: the links on joint "
                             f"{model.names[j]} have mass {inertia.mass:g} kg and inertia "
                             f"{np.round(matrix.ravel(), 6).tolist()} kg m^2; give each link "
                             "a finite mass >= 0 and a positive semidefinite inertia")
    for what, values in (("damping", model.damping), ("friction", model.friction)):
        values = np.asarray(values)
        if values.size and (not np.all(np.isfinite(values)) or values.min() < 0
                            or values.max() > IMPLAUSIBLE):
            raise RobotError(f"could not use URDF {file}: joint {what} "
                             f"{values.tolist()}; give finite values >= 0")
    lo, hi = np.asarray(model.lowerPositionLimit), np.asarray(model.upperPositionLimit)
    finite = np.isfinite(lo) & np.isfinite(hi)
    wrong = finite & ((lo > hi) | (np.abs(lo) > IMPLAUSIBLE) | (np.abs(hi) > IMPLAUSIBLE))
    if np.any(wrong):
        k = int(np.argmax(wrong))
        raise RobotError(f"could not use URDF {file}: position limits [{lo[k]:g}, {hi[k]:g}]"
                         f" (coordinate {k + 1}); give lower <= upper, each under "
                         f"{IMPLAUSIBLE:.0e} in magnitude")


def _chains(model: pin.Model) -> list[str]:
    """``ROOT_LINK:TIP_LINK`` of every chain from the root to a joint without children."""
    bodies = [f for f in model.frames if f.type == pin.FrameType.BODY]
    if not bodies:
        return []
    root = bodies[0].name
    parents = set(model.parents[1:])
    out = []
    for j in range(1, model.njoints):
        if j not in parents:
            tip = next((f.name for f in bodies if f.parentJoint == j), None)
            if tip is not None:
                out.append(f"{root}:{tip}")
    return out


def _chain_joints(model: pin.Model, spec: str, source: str) -> set[int]:
    """The ids of the joints ``spec`` (see ``from_urdf``'s ``chain``) names in ``model``;
    RobotError naming the available chains (or joints) otherwise."""
    available = "; available chains: " + (", ".join(_chains(model)) or "none")
    text = spec.strip()
    if ":" in text:
        base, _, tip = (part.strip() for part in text.partition(":"))
        ids = {}
        for link in (base, tip):
            if not link or not model.existFrame(link, pin.FrameType.BODY):
                raise RobotError(f"no link named {link!r} in {source}{available}")
            ids[link] = model.frames[model.getFrameId(link, pin.FrameType.BODY)].parentJoint
        keep, j = [], ids[tip]
        while j != ids[base]:
            if j == 0:
                raise RobotError(f"link {tip!r} is not below link {base!r} in {source}"
                                 f"{available}")
            keep.append(j)
            j = model.parents[j]
        if not any(model.joints[k].nv > 0 for k in keep):
            raise RobotError(f"no moving joint between links {base!r} and {tip!r} in "
                             f"{source}{available}")
        return set(keep)
    names = [n.strip() for n in text.split(",")]
    if not all(names) or len(set(names)) != len(names):
        raise RobotError(f"--chain takes BASE_LINK:TIP_LINK or distinct joint names, "
                         f"got {spec!r}")
    for n in names:
        if not model.existJointName(n):
            raise RobotError(f"no joint named {n!r} in {source}; joints: "
                             f"{', '.join(model.names[1:])}{available}")
    return {model.getJointId(n) for n in names}


def _capturing_fd2(call):
    """``call()`` with file descriptor 2 sent to a temporary file (urdfdom prints its
    parse errors there itself): (result, the RuntimeError, ValueError or OSError it
    raised, what was written there)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        result, error = None, None
        try:
            result = call()
        except (RuntimeError, ValueError, OSError) as exc:
            error = exc
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        sink.seek(0)
        return result, error, sink.read().decode(errors="replace")


def _finish(
    model: pin.Model,
    friction: float | Sequence[float] | JointFriction | None,
    locked_joints: Sequence[str],
    name: str,
    source: str,
) -> Robot:
    if locked_joints:
        ids = []
        for joint in locked_joints:
            if not model.existJointName(joint):
                known = ", ".join(model.names[1:])
                raise RobotError(f"no joint named {joint!r} to lock in {source}; joints: {known}")
            ids.append(model.getJointId(joint))
        model = pin.buildReducedModel(model, ids, pin.neutral(model))
    if model.nv == 0:
        raise RobotError(f"{source} has no moving joints")
    if isinstance(friction, JointFriction):
        law: JointFriction | np.ndarray = friction
    else:
        beta = np.array(model.damping) if friction is None else np.asarray(friction, dtype=float)
        if beta.ndim not in (0, 1) or (beta.ndim == 1 and beta.size != model.nv):
            raise RobotError(
                f"friction must be a scalar or {model.nv} values for {name}, got {beta.size}"
            )
        law = np.broadcast_to(beta, (model.nv,)).copy()
    lo, hi = np.array(model.lowerPositionLimit), np.array(model.upperPositionLimit)
    if model.nq == model.nv and (np.any(~np.isfinite(lo)) or np.any(~np.isfinite(hi))):
        raise RobotError(f"{source}: every joint needs finite position limits")
    return Robot(name, model, law, f"from {source}")


#: Real arms from the optional ``example-robot-data-loaders`` package: name -> (loader
#: name, joints to lock).
REAL_ROBOTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "panda": ("panda", ("panda_finger_joint1", "panda_finger_joint2")),
    "ur5": ("ur5", ()),
}


def real_robots_available() -> bool:
    """Whether the optional example-robot-data package is installed."""
    return importlib.util.find_spec("example_robot_data") is not None


def load_real(
    name: str, friction: float | Sequence[float] | JointFriction | None = None
) -> Robot:
    """Load a real arm (``panda``: Franka Panda, 7 arm joints; ``ur5``) offline.

    Needs the optional extra ``pip install 'penndyn[robots]'``.
    """
    if name not in REAL_ROBOTS:
        raise RobotError(f"unknown real robot {name!r}; known: {', '.join(REAL_ROBOTS)}")
    if not real_robots_available():
        raise RobotError(
            f"robot {name!r} needs example-robot-data: pip install 'penndyn[robots]'"
        )
    import example_robot_data  # noqa: PLC0415 (optional dependency)

    loader, locked = REAL_ROBOTS[name]
    model = example_robot_data.load(loader).model
    return _finish(pin.Model(model), friction, locked, name, f"example-robot-data:{loader}")
