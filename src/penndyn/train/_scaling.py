"""The scaling policy: alpha, the per-joint change of coordinates k, the chain's
parameter scale, chosen from the training data (docs/models.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from penndyn.data import Dataset
from penndyn.errors import DataError, PenndynError
from penndyn.models import MASS_MODELS, ModelConfig, chain_length_scale
from penndyn.robots import Robot, kinematic_chain, load

#: Automatic alpha makes the RMS of the virtual torque alpha * tau_m equal to this (N m).
ALPHA_TARGET_RMS = 10.0


#: How far alpha="per-joint" evens out the joints' torque scales (see choose_joint_scaling;
#: the measurements behind 0.5 are in docs/models.md).
JOINT_SCALE_EXPONENT = 0.5


#: alpha="auto" scales LNN and PENN per joint (exponent AUTO_JOINT_SCALE_EXPONENT) when the
#: joints' RMS torques differ by this factor or more, else it is the paper's scalar alpha
#: ("scalar"). Measured in docs/models.md: PENN on the arms benchmark's 3-DoF arms (spread
#: 3.7 and 20) fits better with the scalar, on its 6- and 7-DoF arms (205 to 973) and on
#: the real SARCOS log (29: test nMSE 0.023 against the scalar's 0.148, its wrist joints
#: 10-24 times better) with the per-joint scale.
AUTO_SPREAD = 25.0


#: TS-PENN's threshold: its step 1 fits g on static samples with one MSE over the joints,
#: which under one scalar leaves the joints with small static torques (a yaw joint's g is
#: near 0) the others' absolute error; measured in docs/models.md (robot-light, spread 20:
#: 1.39 % with joint 1 at 8.1 % under the scalar, 0.73 % with every joint <= 1.7 % per
#: joint; robot-coulomb, spread 3.7, keeps the scalar).
AUTO_SPREAD_TSPENN = 10.0


AUTO_JOINT_SCALE_EXPONENT = 1.0


def chain_config(config: ModelConfig, robot: Robot) -> ModelConfig:
    """``config`` with the chain mass model on ``robot``'s kinematics (its inertias are
    not used: the model learns them); ``train`` chooses the parameters' scale."""
    if robot.dof != config.dof:
        raise DataError(f"robot {robot.name!r} has {robot.dof} joints but the model is "
                        f"configured for {config.dof}")
    rows, gravity = kinematic_chain(robot)
    return replace(config, mass_model="chain", kinematics=rows, gravity_vector=gravity,
                   chain_scale=None)


def choose_chain_scale(data: Dataset, config: ModelConfig) -> tuple[float, float]:
    """(m0 kg, l0 m) for the chain's parameters: l0 the mean joint offset, m0 the mass
    whose weight at the arm's reach makes the largest joint RMS torque of ``data``."""
    length = chain_length_scale(config.kinematics)
    reach = max(float(np.linalg.norm(np.asarray(config.kinematics)[:, 9:12], axis=1).sum()),
                length)
    gravity = max(float(np.linalg.norm(config.gravity_vector)), 1.0)
    rms = float(np.sqrt(np.mean(np.square(np.asarray(data.tau_m, np.float64)), axis=0)).max())
    mass = rms / (gravity * reach) if rms > 0 else 1.0
    return float(f"{mass:.4g}"), float(f"{length:.4g}")


def choose_alpha(tau_m: np.ndarray) -> float:
    """Data-chosen alpha: ALPHA_TARGET_RMS / RMS(tau_m), to 2 significant digits.

    tau is linear in H and g, so this maps the robot to a virtual one whose torques
    (and H, g) are of order one in the networks' units.
    """
    rms = float(np.sqrt(np.mean(np.square(tau_m))))
    if not rms > 0:
        raise DataError("tau_m is all zero: cannot choose alpha from the data")
    alpha = ALPHA_TARGET_RMS / rms
    return float(f"{alpha:.2g}")


def auto_spread(kind: str) -> float:
    """The joint torque spread from which ``alpha="auto"`` scales per joint:
    ``AUTO_SPREAD_TSPENN`` for TS-PENN, ``AUTO_SPREAD`` for the others."""
    return AUTO_SPREAD_TSPENN if kind == "tspenn" else AUTO_SPREAD


def torque_spread(tau_m: np.ndarray) -> float:
    """max over min of the joints' RMS torques (dimensionless; inf if a joint's is 0)."""
    rms = np.sqrt(np.mean(np.square(np.asarray(tau_m, np.float64)), axis=0))
    return float(rms.max() / rms.min()) if rms.min() > 0 else math.inf


@dataclass(frozen=True)
class JointScaling:
    """The data-chosen scaling of ``alpha="per-joint"``: alpha, the per-joint change of
    coordinates k and the networks' input normalization (see ``ModelConfig``)."""

    alpha: float
    joint_scale: tuple[float, ...]
    q_mean: tuple[float, ...]
    q_std: tuple[float, ...]
    qd_std: tuple[float, ...]
    mass_input_std: float

    def apply(self, config: ModelConfig) -> ModelConfig:
        return replace(config, alpha=self.alpha, joint_scale=self.joint_scale,
                       q_mean=self.q_mean, q_std=self.q_std, qd_std=self.qd_std,
                       mass_input_std=self.mass_input_std)


def choose_joint_scaling(data: Dataset, exponent: float = JOINT_SCALE_EXPONENT
                         ) -> JointScaling:
    """Per-joint scaling from the data: alpha = ALPHA_TARGET_RMS / G (N m) and
    k_j = (G / RMS(tau_j)) ** exponent, with G the geometric mean over the joints of
    RMS(tau_j); the geometric mean of k is 1.

    exponent 1 gives every joint's virtual torque alpha k_j tau_j the RMS
    ALPHA_TARGET_RMS, so one unweighted MSE weights every joint alike; 0 is the paper's
    scalar alpha; the default 0.5 closes half of the gap on a log scale (joints whose
    torques differ 1000x are scaled to differ 32x). Equal RMS on every joint gives k = 1
    whatever the exponent. The gravity network sees (q - mean) / std per joint, the
    friction network qd / RMS(qd) per joint, the mass network q' centred per joint and
    divided by one spread, the geometric mean of the std of q' = q / k.
    """
    if not (math.isfinite(exponent) and 0.0 <= exponent <= 1.0):
        raise PenndynError(f"the joint-scale exponent must be in [0, 1], got {exponent}")
    tau = np.asarray(data.tau_m, np.float64)
    rms = np.sqrt(np.mean(np.square(tau), axis=0))
    dead = np.flatnonzero(~(rms > 1e-9 * max(float(rms.max()), 1e-300)))
    if dead.size:
        raise DataError(
            f"tau_m of joint(s) {', '.join(str(j) for j in dead)} is all zero in the training "
            "data: no torque scale can be chosen for them; use --alpha scalar or a number (one "
            "scalar scale) or record motion that loads every joint"
        )
    geo = float(np.exp(np.mean(np.log(rms))))
    alpha = float(f"{ALPHA_TARGET_RMS / geo:.3g}")
    k = tuple(float(f"{v:.4g}") for v in (geo / rms) ** exponent)

    def spread(x: np.ndarray) -> tuple[float, ...]:
        return tuple(float(f"{v:.4g}") if v > 1e-6 else 1.0 for v in x)

    q, qd = np.asarray(data.q, np.float64), np.asarray(data.qd, np.float64)
    q_std = spread(q.std(axis=0))
    mass_std = float(f"{np.exp(np.mean(np.log(np.divide(q_std, k)))):.4g}")
    return JointScaling(alpha, k, tuple(float(f"{v:.6g}") for v in q.mean(axis=0)),
                        q_std, spread(np.sqrt(np.mean(qd * qd, axis=0))), mass_std)


#: The scaling rules ``alpha`` may name (besides a number).
ALPHA_RULES = ("auto", "scalar", "per-joint")


def alpha_option(value: float | str | None) -> float | str | None:
    """``alpha`` as ``train`` takes it, checked: one of ``ALPHA_RULES``, None, or a
    finite number > 0 (a string that reads as one, as the CLI gives it)."""
    if value is None or value in ALPHA_RULES:
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise PenndynError(f"alpha takes {', '.join(ALPHA_RULES)} or a number, got "
                           f"{value!r}") from None
    if isinstance(value, bool) or not (math.isfinite(number) and number > 0):
        raise PenndynError(f"alpha must be finite and > 0, got {value!r}")
    return number


def model_config_for(kind: str, dof: int, robot: str | Robot | None = None,
                     chain: str | None = None, mass_model: str = "auto",
                     **fields: Any) -> ModelConfig:
    """The ``ModelConfig`` of ``kind`` for ``dof`` joints (``fields``: its other fields)
    with the mass model chosen: ``auto`` is the chain where the arm's kinematics are
    given (``robot``: a preset name, a URDF path or a ``Robot``; ``chain``: the arm's
    chain in a larger URDF), else the paper's networks."""
    if chain is not None and robot is None:
        raise PenndynError("--chain takes the arm out of a URDF: give it with --robot URDF")
    if mass_model not in ("auto", *MASS_MODELS):
        raise PenndynError(f"mass_model takes auto, {', '.join(MASS_MODELS)}, got "
                           f"{mass_model!r}")
    if mass_model == "auto":
        mass_model = "chain" if robot is not None else "network"
    config = ModelConfig(kind, dof, **fields)
    if mass_model == "network":
        if robot is not None:
            raise PenndynError("--robot gives the chain mass model its kinematics; the "
                               "network mass model does not use it (drop --robot or "
                               "--mass-model network)")
        return config
    if robot is None:
        raise PenndynError("the chain mass model needs the arm's kinematics: "
                           "--robot NAME|URDF")
    arm = robot if isinstance(robot, Robot) else load(str(robot), chain=chain)
    return chain_config(config, arm)


def scale_model(model_config: ModelConfig, train_set: Dataset, alpha: float | str | None
                ) -> tuple[ModelConfig, str]:
    """``model_config`` with the scaling ``alpha`` asks for (see ``train``), chosen from
    ``train_set``, and a line saying where it came from."""
    alpha = alpha_option(alpha)
    alpha_source = "config"
    exponent = JOINT_SCALE_EXPONENT
    if alpha == "auto":
        spread = torque_spread(train_set.tau_m)
        # a joint without torque has no scale of its own: the scalar alpha still trains it
        alpha, exponent = (("per-joint", AUTO_JOINT_SCALE_EXPONENT)
                           if auto_spread(model_config.kind) <= spread < math.inf
                           else ("scalar", exponent))
    else:
        spread = None
    if model_config.mass_model == "chain" and model_config.chain_scale is None:
        model_config = replace(model_config,
                               chain_scale=choose_chain_scale(train_set, model_config))
    why = "" if spread is None else f"auto (joint torque spread {spread:.3g}): "
    if alpha == "per-joint":
        model_config = choose_joint_scaling(train_set, exponent).apply(model_config)
        alpha_source = (f"{why}per joint: {ALPHA_TARGET_RMS:g} N m / G, k = (G / RMS(tau_j))^"
                        f"{exponent:g}")
    elif alpha == "scalar":
        model_config = model_config.with_alpha(choose_alpha(train_set.tau_m))
        alpha_source = f"{why}scalar: {ALPHA_TARGET_RMS:g} N m / RMS(tau_m)"
    elif alpha is not None:
        model_config = model_config.with_alpha(float(alpha))
        alpha_source = "given"
    return model_config, alpha_source
