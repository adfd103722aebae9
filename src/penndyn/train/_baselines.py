"""The baselines a user would pick instead of a PENN, on the same data.

* ``fit_least_squares``: the field's standard when the kinematics are known. The joint
  torque is linear in the inertial parameters (Pinocchio's joint torque regressor,
  10 per body: m, m c, and the rotational inertia at the joint frame), the motors'
  reflected inertia (armature) and the friction coefficients (viscous qd and Coulomb
  tanh(qd / vc) columns). Structurally unidentifiable combinations are removed by
  keeping the base columns (QR with column pivoting of the regressor at random
  states); the rest are fitted by weighted least squares (each joint's rows divided
  by that joint's RMS torque, so every joint counts alike).
* ``train_mlp``: a black box tau = MLP(q, qd, qdd) with inputs and outputs normalized
  per joint, trained with the same optimizer, schedule and early stopping as the PENNs.

Both return models with ``latents(q, qd, qdd)`` giving the names of
``LagrangianModel.latents`` (numpy in, numpy out), so ``baseline_errors`` scores them
like ``penndyn.eval.evaluate``; the MLP has no latent terms (NaN).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import torch
from torch import nn

from penndyn._seeding import keeps_global_rng
from penndyn.data import Dataset
from penndyn.errors import DataError
from penndyn.metrics import joint_scores
from penndyn.robots import Robot, torque_regressor
from penndyn.train._nonparametric import base_latents

#: Pinocchio's dynamic parameters of one body, in its order (``toDynamicParameters``).
BODY_PARAMETERS = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_yy", "I_xz", "I_yz",
                   "I_zz")
#: Relative tolerance on R's diagonal (QR with pivoting of the column-normalized
#: regressor) below which a column counts as a combination of the others.
RANK_TOLERANCE = 1e-7


# -- least squares ----------------------------------------------------------------------------
def _regressor(robot: Robot, q, qd, qdd, coulomb_velocity: float) -> np.ndarray:
    """(B * n, p): rows joint-major per sample; columns: bodies' parameters, armature,
    viscous, Coulomb. tau_m = Y theta with theta the true values (friction sign: tau_m =
    rnea - tau_f = rnea + Fv qd + Fc tanh(qd / vc))."""
    n = robot.dof
    bodies = torque_regressor(robot.model, q, qd, qdd)  # the chain's training uses it too
    eye = np.eye(n)
    extra = [qdd[:, :, None] * eye, qd[:, :, None] * eye,
             np.tanh(qd / coulomb_velocity)[:, :, None] * eye]
    return np.concatenate([bodies, *extra], axis=2).reshape(len(q) * n, -1)


def parameter_names(robot: Robot) -> list[str]:
    names = [f"{joint}.{p}" for joint in robot.joint_names for p in BODY_PARAMETERS]
    for kind in ("armature", "viscous", "coulomb"):
        names += [f"{joint}.{kind}" for joint in robot.joint_names]
    return names


def _pivoted_rank(matrix: np.ndarray) -> tuple[int, np.ndarray]:
    """Numerical rank and pivot order of ``matrix`` with unit-norm columns (all-zero
    columns last)."""
    norms = np.linalg.norm(matrix, axis=0)
    used = norms > 0
    scaled = matrix[:, used] / norms[used]
    _, r, piv = scipy.linalg.qr(scaled, mode="economic", pivoting=True)
    diag = np.abs(np.diag(r))
    rank = int(np.sum(diag > RANK_TOLERANCE * diag[0])) if diag.size else 0
    return rank, np.concatenate([np.flatnonzero(used)[piv], np.flatnonzero(~used)])


@dataclass
class LeastSquaresModel:
    """Identified base parameters of a robot; ``latents`` like a LagrangianModel's."""

    robot: Robot
    columns: np.ndarray  # indices into parameter_names(robot)
    theta: np.ndarray  # fitted values of those columns
    coulomb_velocity: float
    names: list[str] = field(default_factory=list)
    fit_seconds: float = 0.0

    @property
    def parameters(self) -> dict[str, float]:
        """The base parameters by name (a base parameter stands for itself plus the
        dependent combinations folded into it)."""
        return {self.names[c]: float(v) for c, v in zip(self.columns, self.theta, strict=True)}

    def _apply(self, q, qd, qdd) -> np.ndarray:
        y = _regressor(self.robot, q, qd, qdd, self.coulomb_velocity)[:, self.columns]
        return (y @ self.theta).reshape(len(q), self.robot.dof)

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """inertia, coriolis, gravity, friction (estimate of tau_f), total (N m)."""
        q, qd, qdd = (np.asarray(a, np.float64) for a in (q, qd, qdd))
        zero = np.zeros_like(q)
        total = self._apply(q, qd, qdd)  # H qdd + c + g - tau_f
        gravity = self._apply(q, zero, zero)
        friction = -self._friction_part(qd)
        coriolis = self._apply(q, qd, zero) - gravity + friction
        inertia = total - coriolis - gravity + friction
        return {"inertia": inertia, "coriolis": coriolis, "gravity": gravity,
                "friction": friction, "total": total}

    def _friction_part(self, qd: np.ndarray) -> np.ndarray:
        """Fv qd + Fc tanh(qd / vc) from the fitted friction columns (N m)."""
        n = self.robot.dof
        out = np.zeros_like(qd)
        for c, v in zip(self.columns, self.theta, strict=True):
            if c < 11 * n:  # bodies and armature
                continue
            kind, j = divmod(int(c) - 11 * n, n)  # 0: viscous, 1: Coulomb
            out[:, j] += v * (qd[:, j] if kind == 0 else
                              np.tanh(qd[:, j] / self.coulomb_velocity))
        return out


def fit_least_squares(robot: Robot, data: Dataset, coulomb_velocity: float = 0.01,
                      seed: int = 0) -> LeastSquaresModel:
    """Identify the base parameters of ``robot`` (its URDF's kinematics) from ``data``.

    Raises ``DataError`` naming the parameters that the data cannot tell apart when the
    data excite fewer combinations than the robot's structure allows.
    """
    if data.dof != robot.dof:
        raise DataError(f"the data set has {data.dof} joints, {robot.name} {robot.dof}")
    if not (math.isfinite(coulomb_velocity) and coulomb_velocity > 0):
        raise DataError(f"coulomb_velocity must be > 0 rad/s, got {coulomb_velocity}")
    started = time.perf_counter()
    names = parameter_names(robot)
    n = robot.dof
    # structure: the base columns at random, exciting states
    rng = np.random.default_rng(seed)
    count = max(200, 4 * len(names))
    q = rng.uniform(robot.lower_limits, robot.upper_limits, (count, n))
    qd, qdd = rng.normal(0, 1.0, (count, n)), rng.normal(0, 3.0, (count, n))
    rank, pivots = _pivoted_rank(_regressor(robot, q, qd, qdd, coulomb_velocity))
    base = np.sort(pivots[:rank])
    # the data: weighted least squares on the base columns
    y = _regressor(robot, data.q, data.qd, data.qdd, coulomb_velocity)[:, base]
    rms = np.sqrt(np.mean(data.tau_m**2, axis=0))
    rms = np.where(rms > 0, rms, 1.0)
    w = np.tile(1.0 / rms, len(data))
    yw, tw = y * w[:, None], data.tau_m.reshape(-1) * w
    data_rank, data_pivots = _pivoted_rank(yw)
    if data_rank < rank:
        missing = sorted(names[base[k]] for k in data_pivots[data_rank:])
        shown = ", ".join(missing[:8]) + (" ..." if len(missing) > 8 else "")
        raise DataError(
            f"the data excite {data_rank} of {robot.name}'s {rank} base parameters; not "
            f"identifiable from them: {shown}. Record motion that moves every joint "
            "(speeds and accelerations of both signs)")
    theta, *_ = np.linalg.lstsq(yw, tw, rcond=None)
    return LeastSquaresModel(robot, base, theta, coulomb_velocity, names,
                             time.perf_counter() - started)


# -- the black-box MLP --------------------------------------------------------------------------
class MLPModel(nn.Module):
    """tau = MLP(q, qd, qdd): inputs and outputs normalized per joint (float32)."""

    def __init__(self, dof: int, hidden: tuple[int, ...], mean: np.ndarray, std: np.ndarray,
                 tau_std: np.ndarray):
        super().__init__()
        widths = [3 * dof, *hidden, dof]
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            layers += [nn.Linear(a, b), nn.Tanh()]
        self.net = nn.Sequential(*layers[:-1])
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        self.register_buffer("tau_std", torch.as_tensor(tau_std, dtype=torch.float32))
        self.dof = dof
        self.fit_seconds = 0.0

    def normalized(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std)

    def latents(self, q, qd, qdd) -> dict[str, np.ndarray]:
        """total (N m); the other latent terms are NaN (a black box has none)."""
        x = torch.as_tensor(np.concatenate([q, qd, qdd], axis=1), dtype=torch.float32)
        with torch.no_grad():
            total = (self.normalized(x) * self.tau_std).double().numpy()
        nan = np.full_like(total, np.nan)
        return {"inertia": nan, "coriolis": nan, "gravity": nan, "friction": nan,
                "total": total}


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def mlp_hidden_like(config) -> tuple[int, ...]:
    """The black-box MLP's hidden widths (four equal layers) for a comparison with the
    physics model of ``config`` (a ``ModelConfig``): as many weights and biases as that
    model has. The one owner of the "MLP as large as the PENN" rule."""
    from penndyn.models import build  # noqa: PLC0415 (models import nothing of train)

    return mlp_hidden_for(parameter_count(build(config)), config.dof)


def mlp_hidden_for(parameters: int, dof: int, depth: int = 4) -> tuple[int, ...]:
    """Equal widths at ``depth`` hidden layers whose MLP(q, qd, qdd) has about
    ``parameters`` weights and biases."""
    best, best_gap = (1,) * depth, math.inf
    for width in range(1, 2049):
        hidden = (width,) * depth
        widths = [3 * dof, *hidden, dof]
        count = sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))
        if abs(count - parameters) < best_gap:
            best, best_gap = hidden, abs(count - parameters)
        if count > parameters:
            break
    return best


#: A joint's torque scale is at least this fraction of the largest joint's (N m / N m).
TORQUE_SCALE_FLOOR = 1e-6


@keeps_global_rng
def train_mlp(train_set: Dataset, val_set: Dataset, hidden: tuple[int, ...],
              epochs: int = 300, batch_size: int = 1024, learning_rate: float = 3e-3,
              final_learning_rate: float = 3e-5, patience: int = 60, seed: int = 0,
              threads: int = 2, steps: int | None = None) -> MLPModel:
    """Train the black-box baseline (Adam, cosine schedule, best validation weights).

    ``steps``: the budget in optimizer steps instead of ``epochs`` (as ``TrainConfig``'s);
    the patience keeps its proportion to ``epochs``."""
    started = time.perf_counter()
    if steps is not None:
        if steps < 1:
            raise DataError(f"steps must be >= 1, got {steps}")
        scaled = max(1, math.ceil(steps / max(1, math.ceil(len(train_set) / batch_size))))
        patience = max(1, math.ceil(scaled * patience / epochs))
        epochs = scaled
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(seed)
        x = np.concatenate([train_set.q, train_set.qd, train_set.qdd], axis=1)
        mean, std = x.mean(0), x.std(0)
        std = np.where(std > 0, std, 1.0)
        tau_std = np.sqrt(np.mean(train_set.tau_m**2, axis=0))
        # a joint whose torque is float round-off of the others' (a residual that is
        # exact there) is not scaled up to unit size: its noise would be the targets
        # the shared layers learn
        floor = TORQUE_SCALE_FLOOR * float(tau_std.max()) if tau_std.max() > 0 else 1.0
        tau_std = np.maximum(tau_std, floor)
        model = MLPModel(train_set.dof, tuple(hidden), mean, std, tau_std)

        def tensors(d: Dataset) -> tuple[torch.Tensor, torch.Tensor]:
            xx = torch.as_tensor(np.concatenate([d.q, d.qd, d.qdd], axis=1), dtype=torch.float32)
            return xx, torch.as_tensor(d.tau_m / tau_std, dtype=torch.float32)

        xt, yt = tensors(train_set)
        xv, yv = tensors(val_set)
        opt = torch.optim.Adam(model.parameters(), lr=learning_rate)
        best, best_loss, waited = None, math.inf, 0
        gen = torch.Generator().manual_seed(seed)
        for epoch in range(epochs):
            lr = final_learning_rate + 0.5 * (learning_rate - final_learning_rate) * (
                1 + math.cos(math.pi * epoch / epochs))
            for group in opt.param_groups:
                group["lr"] = lr
            order = torch.randperm(len(xt), generator=gen)
            for i in range(0, len(xt), batch_size):
                pick = order[i:i + batch_size]
                opt.zero_grad()
                loss = torch.mean((model.normalized(xt[pick]) - yt[pick]) ** 2)
                loss.backward()
                opt.step()
            with torch.no_grad():
                val = float(torch.mean((model.normalized(xv) - yv) ** 2))
            if val < best_loss:
                best_loss, waited = val, 0
                best = {k: v.clone() for k, v in model.state_dict().items()}
            else:
                waited += 1
                if waited >= patience:
                    break
        if best is not None:
            model.load_state_dict(best)
        model.fit_seconds = time.perf_counter() - started
        return model
    finally:
        torch.set_num_threads(previous)


# -- scoring ------------------------------------------------------------------------------------
def baseline_errors(model: Any, data: Dataset) -> dict[str, Any]:
    """Torque error (%) overall and per joint, and latent predictions, of any model with
    ``latents(q, qd, qdd)`` (numpy) or a LagrangianModel."""
    pred = base_latents(model, data.q, data.qd, data.qdd)
    scores = joint_scores(pred["total"], data.tau_m)
    per_joint = scores["error_percent_per_joint"]
    return {"torque_error_percent": scores["error_percent"],
            "torque_error_percent_per_joint": per_joint,
            "worst_joint": int(np.argmax(per_joint)), "predictions": pred}
