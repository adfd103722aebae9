"""A run's phases (one for LNN and PENN; TS-PENN's gravity, dynamics and refine steps),
their samples as tensors (with a chain model's regressors) and their losses."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from penndyn.data import Dataset
from penndyn.errors import DataError
from penndyn.models import LagrangianModel
from penndyn.robots import chain_model, gravity_regressor, torque_regressor
from penndyn.train._config import JOINT_WEIGHT_CAP, TrainConfig, effective_joint_weighting

#: A chain model trains through joint torque regressors precomputed per sample (one
#: matrix product per step instead of the Newton-Euler recursion) when a phase's
#: regressors take at most this many bytes (float32: 56 n^2 bytes per sample, 2.7 kB at
#: 7 DoF, so 780,000 samples); beyond it, through the recursion.
REGRESSOR_BUDGET_BYTES = 2 * 2**30


@dataclass
class Phase:
    """One step of training: which parameters, on which samples, against which target.

    target: ``torque`` (the virtual torque of every sample) or ``gravity`` (g' on static
    samples, TS-PENN's step 1). ``frozen_gravity``: the gravity network gets no gradient
    (TS-PENN's step 2). ``anchor``: static samples whose gravity loss is added to every
    batch (step 3 keeps step 1's separation of g and f; None where the model's form
    separates them, ``_separated_by_form``). ``joint_weights``: the torque loss's weight
    per joint (``joint_weights``), None: unweighted.
    """

    name: str
    params: list[torch.nn.Parameter]
    train: Dataset
    val: Dataset | None
    epochs: int
    target: str = "torque"
    learning_rate: float | None = None
    frozen_gravity: bool = False
    anchor: Dataset | None = None
    patience: int | None = None  # epochs without a better validation loss; None: config's
    joint_weights: tuple[float, ...] | None = None


def budget_epochs(config: TrainConfig, epochs: int, samples: int) -> tuple[int, int]:
    """(epochs, patience) of a phase given ``epochs`` in the config's epoch units, on
    ``samples`` training samples: as they are without ``config.steps``; with it, the
    epochs that make ``steps * epochs / config.epochs`` optimizer steps and the patience
    in the same proportion to them as ``config.patience`` to ``config.epochs``."""
    if config.steps is None or epochs == 0:
        return epochs, config.patience
    batches = max(1, math.ceil(samples / config.batch_size))
    scaled = max(1, math.ceil(config.steps * epochs / config.epochs / batches))
    return scaled, max(1, math.ceil(scaled * config.patience / config.epochs))


def _phase(name, params, train_set, val_set, epochs, config, **kw) -> Phase:
    count, patience = budget_epochs(config, epochs, len(train_set))
    return Phase(name, params, train_set, val_set, count, patience=patience, **kw)


def joint_weights(model: LagrangianModel, train_set: Dataset, config: TrainConfig
                  ) -> tuple[float, ...] | None:
    """The torque loss's weight per joint (``TrainConfig.joint_weighting``): with a
    per-joint scale and ``variance`` (``auto``: for the network mass model),
    mean(tau_j^2) / var(tau_j) on the training part
    (at most ``JOINT_WEIGHT_CAP``), divided by the weights' mean; else None."""
    if effective_joint_weighting(config, model.config.mass_model) == "none" or \
            not model.scaled:
        return None
    tau = np.asarray(train_set.tau_m, np.float64)
    square, variance = np.mean(tau * tau, axis=0), np.var(tau, axis=0)
    ratio = np.where(variance * JOINT_WEIGHT_CAP > square, square / np.where(
        variance > 0, variance, 1.0), JOINT_WEIGHT_CAP)
    return tuple(float(f"{v:.6g}") for v in ratio / ratio.mean())


def phases_for(model: LagrangianModel, train_set, val_set, config) -> list[Phase]:
    c = model.config
    weights = joint_weights(model, train_set, config)
    if c.kind != "tspenn":
        return [_phase("joint", list(model.parameters()), train_set, val_set, config.epochs,
                       config, joint_weights=weights)]
    static = train_set.static_mask(config.speed_tol, config.accel_tol)
    found = int(static.sum())
    if found < config.min_static:
        raise DataError(
            f"TS-PENN needs >= {config.min_static} static samples (|qd| <= {config.speed_tol} "
            f"rad/s, |qdd| <= {config.accel_tol} rad/s^2) in the training split; found "
            f"{found}. Loosen speed_tol/accel_tol (--speed-tol/--accel-tol), or record holds "
            "at rest"
        )
    val_static = val_set.static_mask(config.speed_tol, config.accel_tol)
    gravity_val = val_set.select(val_static) if val_static.sum() >= 10 else None
    anchor = None if _separated_by_form(model) else train_set.select(static)
    return [
        _phase("gravity", model.gravity_parameters(), train_set.select(static),
               gravity_val, config.static_epochs, config, target="gravity"),
        _phase("dynamics", [*model.mass_parameters(), *model.friction_parameters()],
               train_set, val_set, config.epochs, config, frozen_gravity=True,
               joint_weights=weights),
        _phase("refine", list(model.parameters()), train_set, val_set, config.refine_epochs,
               config, learning_rate=config.refine_learning_rate,
               anchor=anchor, joint_weights=weights),
    ]


def _separated_by_form(model: LagrangianModel) -> bool:
    """Whether the model's g and friction cannot trade against each other whatever the
    torque loss: a chain's g(q) (linear in its links' first moments) beside a structured
    friction head, which vanishes at rest (f(0) = 0). There step 3 needs no anchor on
    the static samples; with one, g is pulled toward their torque, Coulomb friction at
    |qd| <= speed_tol included."""
    return model.chain is not None and model.friction_net is None


def param_groups(model: LagrangianModel, params, config: TrainConfig) -> list[dict]:
    """Adam's groups: the networks' weights at gain 1, the physical parameters at
    ``physical_lr_gain`` (a group left empty is dropped)."""
    physical = {id(p) for p in model.physical_parameters()}
    groups = [{"params": [p for p in params if id(p) not in physical], "gain": 1.0},
              {"params": [p for p in params if id(p) in physical],
               "gain": float(config.physical_lr_gain)}]
    return [g for g in groups if g["params"]]


@dataclass
class PhaseTensors:
    """A phase's samples as tensors, torques in the virtual units the networks fit:
    ``train``, ``val`` and ``anchor`` (step 3's static samples, whose g' is fitted)
    (q, qd, qdd, tau'), and for a chain model whose regressors fit
    ``REGRESSOR_BUDGET_BYTES`` the two regressors (Y without gravity, Y of gravity)
    after them (``regressed``); the anchor's gravity loss needs no Y without gravity,
    which it holds as None."""

    train: tuple[torch.Tensor, ...]
    val: tuple[torch.Tensor, ...] | None
    anchor: tuple[torch.Tensor, ...] | None
    regressed: bool = False

    @staticmethod
    def of(model: LagrangianModel, phase: Phase, cache: dict | None = None) -> PhaseTensors:
        dtype = next(model.parameters()).dtype
        scale = _virtual_torque_scale(model, dtype)
        parts = [d for d in (phase.train, phase.val, phase.anchor) if d is not None]
        regressed = model.chain is not None and sum(
            _regressor_bytes(d, dtype) for d in parts) <= REGRESSOR_BUDGET_BYTES
        cache = {} if cache is None else cache

        def scaled(data: Dataset | None, gravity_only: bool = False
                   ) -> tuple[torch.Tensor, ...] | None:
            if data is None:
                return None
            q, qd, qdd, tau = _tensors(data, dtype)
            out = (q, qd, qdd, tau * scale)
            if not regressed:
                return out
            if gravity_only:
                return (*out, None, _gravity_regressor(model, data, dtype, cache))
            return (*out, *_chain_regressors(model, data, dtype, cache))

        return PhaseTensors(scaled(phase.train), scaled(phase.val),
                            scaled(phase.anchor, gravity_only=True), regressed)


def _tensors(data: Dataset, dtype) -> tuple[torch.Tensor, ...]:
    return tuple(torch.tensor(np.array(a), dtype=dtype)
                 for a in (data.q, data.qd, data.qdd, data.tau_m))


def _regressor_bytes(data: Dataset, dtype) -> int:
    n = data.dof
    return len(data) * n * 14 * n * torch.finfo(dtype).bits // 8


def _chain_regressors(model: LagrangianModel, data: Dataset, dtype, cache: dict
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """(Y without gravity (B, n, 10 n), Yg (B, n, 4 n)) at ``data``'s states, for the
    chain's kinematics as the model holds them, in its dtype; computed once per data
    set of a run (``cache``, keyed by the data set's identity). TS-PENN's two chains
    share the kinematics."""
    key = id(data)
    if key not in cache:
        as_held = np.dtype(torch.empty((), dtype=dtype).numpy().dtype)
        pin_model = chain_model(*model.chain.kinematic_rows())
        dynamics = torque_regressor(pin_model, data.q, data.qd, data.qdd, dtype=as_held,
                                    gravity=False)
        cache[key] = (data, (torch.from_numpy(dynamics), torch.from_numpy(
            gravity_regressor(pin_model, data.q, dtype=as_held))))
    return cache[key][1]


def _gravity_regressor(model: LagrangianModel, data: Dataset, dtype, cache: dict
                       ) -> torch.Tensor:
    """Yg (B, n, 4 n) at ``data``'s states (``_chain_regressors``' second, computed
    alone when the data set needs no other)."""
    key = id(data)
    if key in cache:
        return cache[key][1][1]
    key = ("gravity", id(data))
    if key not in cache:
        as_held = np.dtype(torch.empty((), dtype=dtype).numpy().dtype)
        pin_model = chain_model(*model.chain.kinematic_rows())
        cache[key] = (data, torch.from_numpy(gravity_regressor(pin_model, data.q,
                                                               dtype=as_held)))
    return cache[key][1]


def _virtual_torque_scale(model: LagrangianModel, dtype) -> torch.Tensor | float:
    """alpha k (n,) with a per-joint scale, else alpha: tau' = this * tau (N m)."""
    if model.scaled:
        return (1.0 / model.torque_output_scale()).to(dtype)
    return model.config.alpha


def loss_fn(model: LagrangianModel, target: str, compiled: bool,
            weights: tuple[float, ...] | None = None):
    """The phase's loss of a batch (q, qd, qdd, tau') or, with regressors,
    (q, qd, qdd, tau', Y without gravity, Y of gravity); a torque loss's squared errors
    weighted per joint by ``weights`` (None: unweighted)."""
    if target == "gravity":
        def gravity_loss(q, qd, qdd, tau, *regressors):
            g = (model.regressed_virtual_gravity(regressors[1]) if regressors else
                 model.virtual_gravity(*model.to_virtual(q)))
            return torch.mean(torch.square(g - tau))
        return gravity_loss
    torque = model.virtual_torque
    if compiled:
        torque = torch.compile(torque, dynamic=False)
    w = None if weights is None else torch.tensor(weights,
                                                  dtype=next(model.parameters()).dtype)

    def torque_loss(q, qd, qdd, tau, *regressors):
        pred = (model.regressed_virtual_torque(qd, qdd, *regressors) if regressors else
                torque(q, qd, qdd))
        square = torch.square(pred - tau)
        return torch.mean(square if w is None else square * w.to(square.dtype))
    return torque_loss
