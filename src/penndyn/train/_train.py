"""Training of Lagrangian models: Adam, mini-batches, cosine schedule, early stopping,
two-step TS-PENN, safetensors checkpoints with resume."""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import time
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from penndyn import _folders
from penndyn._io import append_json_line, read_json_lines
from penndyn._seeding import keeps_global_rng
from penndyn.data import STATIC_ACCEL_TOL, STATIC_SPEED_TOL, Dataset
from penndyn.errors import DataError, PenndynError, PenndynWarning
from penndyn.metrics import joint_scores
from penndyn.models import (
    LagrangianModel,
    ModelConfig,
    ModelConfigError,
    build,
    chain_length_scale,
    predict,
)
from penndyn.progress import Progress, Task
from penndyn.robots import (
    Robot,
    chain_model,
    gravity_regressor,
    kinematic_chain,
    torque_regressor,
)
from penndyn.train import _folder as folder
from penndyn.train._chain_fit import warm_start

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


#: How a chain model trains through its regressors (``TrainConfig.chain_optimizer``).
CHAIN_OPTIMIZERS = ("adam", "lbfgs")
#: How ``TrainConfig.validation`` may cut the validation and test parts.
VALIDATION_SPLITS = ("trajectories", "segments", "rows")
#: ``validation="segments"``: the number of pieces of equal duration per data set.
SEGMENTS = 20
#: The budget ``penndyn train`` uses unless --epochs is given (optimizer steps).
DEFAULT_STEPS = 8000
#: A run counts as converged when its best validation loss came at least this fraction
#: of the budget before the end (its patience ran out or it improved no more), or when
#: the last 10 % of the budget lowered the training loss by less than CONVERGED_GAIN.
CONVERGED_GAIN = 0.01
#: A chain model trains through joint torque regressors precomputed per sample (one
#: matrix product per step instead of the Newton-Euler recursion) when a phase's
#: regressors take at most this many bytes (float32: 56 n^2 bytes per sample, 2.7 kB at
#: 7 DoF, so 780,000 samples); beyond it, through the recursion.
REGRESSOR_BUDGET_BYTES = 2 * 2**30
#: A chain phase through regressors (``_run_lbfgs_phase``): L-BFGS iterations per round,
#: its history, the most rounds, the relative training-loss gain of a round below which
#: it stops, and the rounds without a better validation loss after which it stops.
LBFGS_ITERATIONS = 20
LBFGS_HISTORY = 200
LBFGS_ROUNDS = 100
LBFGS_TOLERANCE = 1e-3
LBFGS_PATIENCE = 5


class TrainingDiverged(PenndynError):
    """The loss became NaN or inf; the last good weights were kept."""


@dataclass(frozen=True)
class TrainConfig:
    """How to train. Times in epochs; learning rates for Adam.

    epochs: most epochs per phase; patience: stop a phase after this many epochs
    without a better validation loss. The learning rate decays from ``learning_rate``
    to ``final_learning_rate`` along a cosine over ``epochs``. TS-PENN first fits g on
    the static samples (|qd| <= speed_tol rad/s and |qdd| <= accel_tol rad/s^2; at
    least ``min_static`` of them) for ``static_epochs``, then L and f with g frozen for
    ``epochs``; ``refine_epochs`` > 0 adds a third step that trains all three networks
    together on all samples, from ``refine_learning_rate`` down, with step 1's loss on
    the static samples kept beside the torque loss: motion data alone cannot tell a
    constant offset between g and f, the static samples pin it, and the dynamic data
    remove the error g keeps from a limited set of static poses. 0 is the paper's two
    steps exactly (what the third step measured: docs/models.md).
    ``physical_lr_gain``: the learning rate of the physical parameters (the structured
    friction head's coefficients and the chain's link inertias) is this many times the
    networks': they sit on softplus and pseudo-inertia scales where one Adam step of
    the networks' rate moves them too slowly (docs/models.md).
    ``steps``: the budget in optimizer steps instead of epochs, so that it does not
    shrink with the data (300 epochs of 12,000 samples are about 2,700 steps at the
    default batch, of 60,000 about 12,600): the main phase runs ``steps`` steps (epochs =
    steps / batches per epoch, rounded up); ``static_epochs``, ``refine_epochs`` and
    ``patience`` keep their proportion to ``epochs``. None: the budget is ``epochs``.
    ``validation``: how the validation and test parts are cut from the data, to match
    what the model will be asked: ``trajectories`` (whole trajectories: unseen motion),
    ``segments`` (every trajectory cut into ``SEGMENTS`` pieces of equal duration, split
    by piece: unseen stretches of the same motions) or ``rows`` (random samples:
    interpolation between training states, the setting of a log whose test rows lie
    between its training rows).
    ``chain_optimizer``: a chain model whose regressors fit ``REGRESSOR_BUDGET_BYTES``
    trains through them by ``lbfgs`` (a least-squares start, then full-batch L-BFGS:
    ``_run_lbfgs_phase``) or ``adam`` (the same mini-batch steps as through the
    recursion, each a matrix product instead); docs/models.md compares them.
    """

    epochs: int = 300
    batch_size: int = 1024
    learning_rate: float = 3e-3
    final_learning_rate: float = 3e-5
    weight_decay: float = 0.0
    patience: int = 60
    static_epochs: int = 300
    refine_epochs: int = 100
    refine_learning_rate: float = 3e-4
    speed_tol: float = STATIC_SPEED_TOL
    accel_tol: float = STATIC_ACCEL_TOL
    min_static: int = 100
    split: tuple[float, float, float] = (0.7, 0.15, 0.15)
    seed: int = 0
    split_seed: int | None = None  # the train/validation/test split's seed; None: seed
    threads: int = 2
    checkpoint_every: int = 10
    compile: bool = False
    physical_lr_gain: float = 10.0
    steps: int | None = None
    validation: str = "trajectories"
    chain_optimizer: str = "lbfgs"

    def __post_init__(self) -> None:
        object.__setattr__(self, "split", tuple(float(v) for v in self.split))
        if self.chain_optimizer not in CHAIN_OPTIMIZERS:
            raise PenndynError(f"chain_optimizer must be one of {', '.join(CHAIN_OPTIMIZERS)}, "
                               f"got {self.chain_optimizer!r}")
        if self.steps is not None and (isinstance(self.steps, bool)
                                       or not isinstance(self.steps, int) or self.steps < 1):
            raise PenndynError(f"steps must be an integer >= 1 or None, got {self.steps!r}")
        if self.validation not in VALIDATION_SPLITS:
            raise PenndynError(f"validation must be one of {', '.join(VALIDATION_SPLITS)}, "
                               f"got {self.validation!r}")
        if (self.epochs < 1 or self.batch_size < 1 or self.static_epochs < 0
                or self.refine_epochs < 0):
            raise PenndynError(
                "epochs and batch_size must be >= 1, static_epochs and refine_epochs >= 0"
            )
        if not (self.learning_rate > 0 and self.final_learning_rate > 0
                and self.physical_lr_gain > 0):
            raise PenndynError("learning rates and physical_lr_gain must be > 0")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The configuration a checkpoint or model folder recorded; one written before
        ``physical_lr_gain`` existed trained at gain 1, and resumes so."""
        known = {f.name for f in fields(cls)}
        return cls(**{"physical_lr_gain": 1.0, **{k: v for k, v in d.items() if k in known}})


@dataclass
class TrainResult:
    """A trained model (best validation weights), its metrics and folder."""

    model: LagrangianModel
    metrics: dict[str, Any]
    folder: Path | None = None
    log: list[dict[str, Any]] = field(default_factory=list)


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


def _tensors(data: Dataset, dtype) -> tuple[torch.Tensor, ...]:
    return tuple(torch.tensor(np.array(a), dtype=dtype)
                 for a in (data.q, data.qd, data.qdd, data.tau_m))


def split_for_training(data: Dataset, config: TrainConfig) -> tuple[Dataset, Dataset, Dataset]:
    """Train/validation/test as ``config.validation`` says: by trajectory (a data set of
    fewer than 3 trajectories is first cut into 10 pieces of equal duration), by
    segment (``SEGMENTS`` pieces of equal duration) or by random rows."""
    if config.validation == "rows":
        return _split_rows(data, config.split, _split_seed(config))
    if config.validation == "segments":
        span = float(np.sum([np.ptp(data.t[data.trajectory == i])
                             for i in data.trajectory_ids]))
        if span <= 0:
            raise DataError("data set too short to split into segments")
        data = data.segment(span / SEGMENTS * 1.0000001)
    elif data.trajectory_ids.size < 3:
        span = float(np.ptp(data.t))
        if span <= 0:
            raise DataError("data set too short to split")
        data = data.segment(span / 10 * 1.0000001)
    return data.split(config.split, seed=_split_seed(config))


#: Below this range (rad) a joint has not moved: H's column and f of it are not learnt.
STILL_RANGE = 1e-3


def data_warnings(train_set: Dataset, parameters: int) -> list[str]:
    """What makes a training split too small or too degenerate to learn from: fewer
    torque equations (samples x joints) than the model has parameters, every sample at
    one pose, a joint that does not move. One line each; empty when none applies."""
    out = []
    n, dof = len(train_set), train_set.dof
    if n * dof < parameters:
        out.append(f"{n} training samples give {n * dof} torque equations for a model of "
                   f"{parameters} parameters: {'far ' if n * dof * 10 < parameters else ''}"
                   "too few to pin it down, it can fit the noise; record more motion (or "
                   "use a smaller model, --hidden)")
    if n > 1 and len(np.unique(np.round(train_set.q / STILL_RANGE), axis=0)) == 1:
        out.append("every training sample is at one pose: nothing about how H and g vary "
                   "with q can be learnt")
    else:
        still = [j + 1 for j in range(dof) if np.ptp(train_set.q[:, j]) < STILL_RANGE]
        if still:
            out.append(f"joint(s) {', '.join(map(str, still))} do not move in the training "
                       f"split (range < {STILL_RANGE:g} rad): their inertia and friction are "
                       "not learnt")
    return out


def _split_rows(data: Dataset, fractions, seed: int) -> tuple[Dataset, Dataset, Dataset]:
    """Random rows for each part, in their order in time within each part."""
    n = len(data)
    if n < 3:
        raise DataError(f"splitting by rows needs >= 3 samples, the data set has {n}")
    order = np.random.default_rng(seed).permutation(n)
    cuts = np.round(np.cumsum(fractions)[:2] * n).astype(int)
    cuts = np.clip(cuts, [1, 2], [n - 2, n - 1])
    cuts[1] = max(cuts[1], cuts[0] + 1)
    return tuple(data.select(np.sort(part)) for part in np.split(order, cuts))


def _split_seed(config: TrainConfig) -> int:
    return config.seed if config.split_seed is None else config.split_seed


def train(
    data: Dataset,
    model_config: ModelConfig,
    config: TrainConfig = TrainConfig(),
    out: str | os.PathLike[str] | None = None,
    alpha: float | str | None = "auto",
    resume: bool = False,
    progress: bool | Progress = False,
    force: bool = False,
) -> TrainResult:
    """Train a model on ``data`` and write the model folder to ``out`` (if given).

    alpha: ``"scalar"`` (the paper's one alpha, chosen from the training split's tau_m,
    see ``choose_alpha``), ``"per-joint"`` (per-joint scaling and input normalization
    chosen from the training split, see ``choose_joint_scaling``), ``"auto"`` (per joint,
    exponent ``AUTO_JOINT_SCALE_EXPONENT``, when the joints' RMS torques differ by
    ``auto_spread(kind)`` or more, else scalar), a number (that scalar alpha), or ``None`` to
    keep ``model_config``'s scaling. ``resume`` continues from
    the checkpoint in ``out``. ``out`` must be new, empty or a model folder penndyn
    wrote; a finished model there is replaced only with ``force``, by a rename after the
    new one is trained (``penndyn._folders``). One writer per folder at a time.
    ``progress`` (see ``penndyn.progress``): one task per phase, ``train KIND (PHASE)``,
    in epochs, with ``info`` ``train_loss`` and ``val_loss`` (virtual units).
    """
    if data.dof != model_config.dof:
        raise DataError(
            f"the data set has {data.dof} joints but the model is configured for "
            f"{model_config.dof}"
        )
    out_dir = None if out is None else Path(out)
    train_set, val_set, test_set = split_for_training(data, config)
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
    elif isinstance(alpha, str):
        raise PenndynError("alpha takes 'auto', 'scalar', 'per-joint', a number or None, got "
                           f"{alpha!r}")
    elif alpha is not None:
        model_config = model_config.with_alpha(float(alpha))
        alpha_source = "given"
    if out_dir is None:
        if resume:
            raise PenndynError("resume needs the model folder (out)")
        return _train_in(data, train_set, val_set, test_set, model_config, config, None,
                         None, progress, alpha_source)
    with _folders.lock(out_dir):
        work = _working_folder(out_dir, resume, force)
        state = None
        if resume:
            state = _read_checkpoint(work)
            saved = ModelConfig.from_dict(state["model"])
            if saved != model_config:
                raise ModelConfigError(
                    f"{out_dir} was started with another model configuration ({saved}); "
                    "resume with the same settings or use a new folder"
                )
            config = TrainConfig.from_dict(state["train"])
        result = _train_in(data, train_set, val_set, test_set, model_config, config, work,
                           state, progress, alpha_source)
        if work != out_dir:  # a replacement, built beside: swapped in now that it worked
            _folders.swap_in(work, out_dir)
            result.folder = out_dir
        return result


def _working_folder(out_dir: Path, resume: bool, force: bool) -> Path:
    """Where this run writes: ``out_dir``, or beside it when it replaces a finished model
    (``force``); refuses folders penndyn may not change (see ``penndyn._folders``)."""
    staging = _folders.staging_path(out_dir)
    if resume:
        for candidate in (out_dir, staging):
            if (candidate / folder.CHECKPOINT).is_file():
                _folders.ownership(candidate, "model")
                return candidate
        raise PenndynError(f"nothing to resume in {out_dir}: no {folder.CHECKPOINT}")
    if _folders.ownership(out_dir, "model") == "new":
        return out_dir
    if (out_dir / folder.CHECKPOINT).exists():
        raise PenndynError(
            f"{out_dir} holds an unfinished run; pass resume=True (--resume) or use a new folder"
        )
    if not (out_dir / folder.WEIGHTS).exists():
        return out_dir  # penndyn's, and nothing finished in it
    if not force:
        raise PenndynError(f"{out_dir} already holds a trained model; use --force (force=True) "
                           "or another --out")
    if staging.exists():  # a replacement that was stopped: penndyn's own, started over
        _folders.ownership(staging, "model")
        shutil.rmtree(staging)
    return staging


@keeps_global_rng
def _train_in(data, train_set, val_set, test_set, model_config, config, out_dir, state,
              progress, alpha_source):
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _run(data, train_set, val_set, test_set, model_config, config, out_dir, state,
                    progress, alpha_source)
    finally:
        torch.set_num_threads(previous_threads)


@dataclass
class Phase:
    """One step of training: which parameters, on which samples, against which target.

    target: ``torque`` (the virtual torque of every sample) or ``gravity`` (g' on static
    samples, TS-PENN's step 1). ``frozen_gravity``: the gravity network gets no gradient
    (TS-PENN's step 2). ``anchor``: static samples whose gravity loss is added to every
    batch (step 3 keeps step 1's separation of g and f).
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


def _phases(model: LagrangianModel, train_set, val_set, config) -> list[Phase]:
    c = model.config
    if c.kind != "tspenn":
        return [_phase("joint", list(model.parameters()), train_set, val_set, config.epochs,
                       config)]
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
    return [
        _phase("gravity", model.gravity_parameters(), train_set.select(static),
               gravity_val, config.static_epochs, config, target="gravity"),
        _phase("dynamics", [*model.mass_parameters(), *model.friction_parameters()],
               train_set, val_set, config.epochs, config, frozen_gravity=True),
        _phase("refine", list(model.parameters()), train_set, val_set, config.refine_epochs,
               config, learning_rate=config.refine_learning_rate,
               anchor=train_set.select(static)),
    ]


def _run(data, train_set, val_set, test_set, model_config, config, out_dir, state, progress,
         alpha_source):
    torch.manual_seed(config.seed)
    model = build(model_config)
    phases = _phases(model, train_set, val_set, config)  # refuses what cannot train
    if state is None:  # what can train but will likely train badly
        for line in data_warnings(train_set, sum(p.numel() for p in model.parameters())):
            warnings.warn(line, PenndynWarning, stacklevel=2)
    if out_dir is not None and _folders.read_manifest(out_dir) is None:
        out_dir.mkdir(parents=True, exist_ok=True)  # penndyn's before its first file
        _folders.write_manifest(out_dir, "model", status="running")
    log: list[dict[str, Any]] = []
    start_phase, start_epoch = 0, 0
    resumed = state is not None
    if state is not None:
        folder.load_weights(model, state["tensors"]["model"], out_dir / folder.CHECKPOINT)
        start_phase, start_epoch = state["phase"], state["epoch"]
        log = _read_log(out_dir, start_phase, start_epoch)
    started = time.perf_counter()
    compile_seconds = 0.0
    alpha = model_config.alpha
    regressors: dict = {}  # the chain's regressors, shared by the phases
    for p_index in range(start_phase, len(phases)):
        phase = phases[p_index]
        if phase.epochs == 0:
            continue
        first_epoch = start_epoch if p_index == start_phase else 0
        ph_state = state if (state is not None and p_index == start_phase) else None
        compile_seconds += _run_phase(model, phase, p_index, first_epoch, ph_state, config,
                                      out_dir, log, progress, model_config, regressors)
        state = None
    train_seconds = time.perf_counter() - started
    model.eval()
    metrics = {
        "kind": model_config.kind,
        "alpha": alpha,
        "alpha_source": alpha_source,
        "samples": {"train": len(train_set), "validation": len(val_set), "test": len(test_set)},
        "joint_scale": list(model_config.joint_scale) if model_config.joint_scale else None,
        "validation_split": config.validation,
        **_errors(model, train_set, "train"),
        **_errors(model, val_set, "validation"),
        **_errors(model, test_set, "test"),
        **_convergence(log, phases, config),
        "train_seconds": train_seconds,
        "compile_seconds": compile_seconds,
        # how the chain's rigid-body torque was computed in training
        "chain_training": None if model.chain is None else
        ("regressor" if regressors else "newton-euler"),
        "epochs_run": {ph.name: sum(1 for r in log if r["phase"] == ph.name)
                       for ph in phases if ph.epochs > 0},
        "resumed": resumed,
        "friction_law": model.friction_law(),
    }
    if out_dir is not None:
        folder.save_model(model, out_dir, {
            "train": _train_dict(config),
            "data": {"samples": len(data), "dof": data.dof,
                     "robot": data.metadata.get("robot"), "split_seed": _split_seed(config),
                     # how a log was imported (bag, topic, joints, grid, filter, ...)
                     "import": data.metadata.get("import")},
        })
        folder.write_json(out_dir / folder.METRICS, metrics)
        for name in folder.RUN_FILES:
            (out_dir / name).unlink(missing_ok=True)
        _folders.write_manifest(out_dir, "model", {"train": _train_dict(config),
                                                   "model": model_config.to_dict()})
    return TrainResult(model, metrics, out_dir, log)


def _errors(model: LagrangianModel, data: Dataset, name: str) -> dict[str, Any]:
    """The torque error (%) on ``data`` overall, per joint and the worst joint; the nMSE
    (MSE / variance of each joint's torque on ``data``), mean and per joint."""
    pred = predict(model, data.q, data.qd, data.qdd)["total"]
    scores = joint_scores(pred, data.tau_m)
    per_joint = scores["error_percent_per_joint"]
    return {f"{name}_error_percent": scores["error_percent"],
            f"{name}_error_percent_per_joint": per_joint,
            f"{name}_worst_joint": int(np.argmax(per_joint)),
            f"{name}_nmse": scores["nmse"], f"{name}_nmse_per_joint": scores["nmse_per_joint"]}


def _convergence(log: list[dict[str, Any]], phases: list[Phase], config: TrainConfig
                 ) -> dict[str, Any]:
    """Whether the last phase that fits the torque converged: it stopped on its patience,
    or its last tenth of epochs lowered the training loss by less than CONVERGED_GAIN
    (relative); and the optimizer steps of every phase (L-BFGS iterations where a chain
    phase ran L-BFGS)."""
    steps = 0
    for ph in phases:
        rows = [r for r in log if r["phase"] == ph.name]
        if rows and rows[-1].get("optimizer") == "lbfgs":
            steps += int(rows[-1]["iterations"])
        else:
            steps += max(1, math.ceil(len(ph.train) / config.batch_size)) * len(rows)
    main = [ph for ph in phases if ph.target == "torque" and ph.epochs > 0]
    if not main:
        return {"converged": None, "optimizer_steps": steps}
    phase = main[-1]
    rows = [r for r in log if r["phase"] == phase.name]
    if not rows:
        return {"converged": None, "optimizer_steps": steps}
    lbfgs = rows[-1].get("optimizer") == "lbfgs"
    stopped = len(rows) < (min(phase.epochs, LBFGS_ROUNDS) if lbfgs else phase.epochs)
    tenth = max(1, len(rows) // 10)
    before = rows[-tenth - 1]["train_loss"] if len(rows) > tenth else rows[0]["train_loss"]
    gain = (before - rows[-1]["train_loss"]) / before if before > 0 else 0.0
    return {"converged": bool(stopped or gain < CONVERGED_GAIN),
            "stopped_early": stopped, "last_tenth_train_loss_gain": float(gain),
            "epochs_budget": {ph.name: ph.epochs for ph in phases if ph.epochs > 0},
            "optimizer_steps": steps}


def _train_dict(config: TrainConfig) -> dict[str, Any]:
    d = asdict(config)
    d["split"] = list(config.split)
    return d


def _loss_fn(model: LagrangianModel, target: str, compiled: bool):
    """The phase's loss of a batch (q, qd, qdd, tau') or, with regressors,
    (q, qd, qdd, tau', Y without gravity, Y of gravity)."""
    if target == "gravity":
        def gravity_loss(q, qd, qdd, tau, *regressors):
            g = (model.regressed_virtual_gravity(regressors[1]) if regressors else
                 model.virtual_gravity(*model.to_virtual(q)))
            return torch.mean(torch.square(g - tau))
        return gravity_loss
    torque = model.virtual_torque
    if compiled:
        torque = torch.compile(torque, dynamic=False)

    def torque_loss(q, qd, qdd, tau, *regressors):
        pred = (model.regressed_virtual_torque(qd, qdd, *regressors) if regressors else
                torque(q, qd, qdd))
        return torch.mean(torch.square(pred - tau))
    return torque_loss


def _run_phase(model, phase, p_index, first_epoch, state, config, out_dir, log,
               progress, model_config, regressor_cache=None) -> float:
    """Train ``phase`` from ``first_epoch`` (resuming ``state`` if given); the model ends
    with the phase's best validation weights. Returns the compile time (s).
    ``regressor_cache``: a dict the phases of one run share their chain regressors in."""
    for p in model.gravity_parameters():  # TS-PENN step 2: g stays as step 1 left it
        p.requires_grad_(not phase.frozen_gravity)
    batches = _PhaseTensors.of(model, phase, regressor_cache)
    if batches.regressed and config.chain_optimizer == "lbfgs":
        _run_lbfgs_phase(model, phase, p_index, first_epoch, state, config, out_dir, log,
                         progress, model_config, batches)
        return 0.0
    lr_start = phase.learning_rate or config.learning_rate
    lr_end = min(config.final_learning_rate, lr_start)
    optimizer = torch.optim.Adam(_param_groups(model, phase.params, config), lr=lr_start,
                                 weight_decay=config.weight_decay, fused=True)
    best = _Best()
    if state is not None:
        _load_optimizer(optimizer, state)
        best = _Best(state["best_loss"], state["best_epoch"], state["bad"],
                     {k: v.clone() for k, v in state["tensors"]["best"].items()})
    compiled = config.compile and phase.target == "torque" and not batches.regressed
    loss_fn = _loss_fn(model, phase.target, compiled)
    compile_seconds = 0.0
    if compiled:
        t0 = time.perf_counter()
        loss_fn(*(x[:config.batch_size] for x in batches.train)).backward()
        optimizer.zero_grad(set_to_none=True)
        compile_seconds = time.perf_counter() - t0
    with Task(progress, f"train {model_config.kind} ({phase.name})", phase.epochs,
              "epoch") as task:
        for epoch in range(first_epoch, phase.epochs):
            lr = lr_end + 0.5 * (lr_start - lr_end) * (
                1 + math.cos(math.pi * epoch / phase.epochs))
            train_loss = _epoch(model, optimizer, loss_fn, batches, config, p_index, epoch, lr)
            val_loss = train_loss
            if batches.val is not None:
                with torch.no_grad():
                    val_loss = float(_loss_fn(model, phase.target, False)(*batches.val))
            if not (math.isfinite(train_loss) and math.isfinite(val_loss)):
                _diverged(model, best.weights, best.epoch, epoch, phase, config, out_dir)
            improved = best.offer(model, val_loss, epoch)
            record = {"phase": phase.name, "phase_index": p_index, "epoch": epoch,
                      "train_loss": train_loss, "val_loss": val_loss, "lr": lr,
                      "best": improved}
            log.append(record)
            if out_dir is not None:
                _append_log(out_dir, record)
            task.step(epoch + 1, train_loss=train_loss, val_loss=val_loss)
            if out_dir is not None and ((epoch + 1) % config.checkpoint_every == 0):
                _write_checkpoint(out_dir, model, optimizer, best.weights, model_config,
                                  config, p_index, epoch + 1, best.loss, best.epoch, best.bad)
            if best.bad >= (phase.patience or config.patience):
                break
    if best.weights is not None:
        model.load_state_dict(best.weights)
    if out_dir is not None:  # phase done: the next one starts from here
        _write_checkpoint(out_dir, model, optimizer, best.weights, model_config, config,
                          p_index + 1, 0, math.inf, -1, 0, fresh_optimizer=True)
    return compile_seconds


def _run_lbfgs_phase(model, phase, p_index, first_epoch, state, config, out_dir, log,
                     progress, model_config, batches: _PhaseTensors) -> None:
    """A chain model's phase through its regressors: full-batch L-BFGS (strong Wolfe line
    search) on the phase's loss over all its training samples, in rounds of
    ``LBFGS_ITERATIONS`` iterations (one log record each; at most the phase's epochs and
    ``LBFGS_ROUNDS`` in all), keeping the round of best validation loss. Two stages: the
    friction head's speeds (vc, vs) held at their start until a round lowers the training
    loss by less than ``LBFGS_TOLERANCE`` (relative), then everything until the same;
    either also ends when the validation loss has not improved for ``LBFGS_PATIENCE``
    rounds. (Free from the start, L-BFGS's first long steps can drop a joint's Stribeck
    term to zero, where its speed has no gradient left: robot-coulomb's joint 3 ended at
    1.3 % so.) A round costs about an epoch of Adam, and the optimum of a few hundred
    link parameters takes tens of rounds where Adam takes hundreds of epochs
    (docs/models.md). The checkpoint is written when the phase ends, so a run killed
    inside it repeats the phase whole: a resumed run gives the same weights."""
    for p in model.gravity_parameters():
        p.requires_grad_(not phase.frozen_gravity)
    free = [p for p in phase.params if p.requires_grad]
    speeds = set()
    if model.friction_head is not None:
        head = model.friction_head
        speeds = {id(head.log_coulomb_velocity), id(head.raw_stribeck_velocity)}
    stages = [[p for p in free if id(p) not in speeds], free]
    if len(stages[0]) == len(free) or not stages[0]:
        stages = [free]
    loss_fn = _loss_fn(model, phase.target, False)
    gravity_loss = _loss_fn(model, "gravity", False)

    def objective() -> torch.Tensor:
        loss = loss_fn(*batches.train)
        if batches.anchor is not None:
            loss = loss + gravity_loss(*batches.anchor)
        return loss

    best = _Best()
    if state is not None and state["best_epoch"] >= 0:
        best = _Best(state["best_loss"], state["best_epoch"], state["bad"],
                     {k: v.clone() for k, v in state["tensors"]["best"].items()})
    rounds = min(phase.epochs, LBFGS_ROUNDS)
    epoch, iterations = first_epoch, 0
    if phase.target == "torque" and first_epoch == 0:
        with torch.no_grad():
            before, weights = float(objective()), copy.deepcopy(model.state_dict())
            warm_start(model, batches.train, phase.frozen_gravity)
            if not float(objective()) < before:  # a start only where it helps
                model.load_state_dict(weights)
    model.train()
    with Task(progress, f"train {model_config.kind} ({phase.name}, L-BFGS)", rounds,
              "round") as task:
        for stage, params in enumerate(stages):
            optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=LBFGS_ITERATIONS,
                                          history_size=LBFGS_HISTORY,
                                          line_search_fn="strong_wolfe",
                                          tolerance_grad=0.0, tolerance_change=0.0)

            def closure(optimizer=optimizer) -> torch.Tensor:
                optimizer.zero_grad(set_to_none=True)
                loss = objective()
                loss.backward()
                return loss

            done_before = iterations
            best.bad = 0
            while epoch < rounds:
                with torch.no_grad():
                    before = float(objective())
                optimizer.step(closure)
                iterations = done_before + int(optimizer.state[params[0]].get("n_iter", 0))
                with torch.no_grad():
                    train_loss = float(objective())
                    val_loss = train_loss if batches.val is None else float(
                        loss_fn(*batches.val))
                if not (math.isfinite(train_loss) and math.isfinite(val_loss)):
                    _diverged(model, best.weights, best.epoch, epoch, phase, config, out_dir)
                improved = best.offer(model, val_loss, epoch)
                record = {"phase": phase.name, "phase_index": p_index, "epoch": epoch,
                          "train_loss": train_loss, "val_loss": val_loss, "lr": 1.0,
                          "best": improved, "optimizer": "lbfgs", "stage": stage,
                          "iterations": iterations}
                log.append(record)
                if out_dir is not None:
                    _append_log(out_dir, record)
                task.step(epoch + 1, train_loss=train_loss, val_loss=val_loss)
                epoch += 1
                gain = (before - train_loss) / before if before > 0 else 0.0
                if gain < LBFGS_TOLERANCE or best.bad >= LBFGS_PATIENCE:
                    break
            if best.weights is not None:  # the next stage starts from the best round
                model.load_state_dict(best.weights)
    if out_dir is not None:  # phase done: the next one starts from here
        _write_checkpoint(out_dir, model, None, best.weights, model_config, config,
                          p_index + 1, 0, math.inf, -1, 0, fresh_optimizer=True)


def _param_groups(model: LagrangianModel, params, config: TrainConfig) -> list[dict]:
    """Adam's groups: the networks' weights at gain 1, the physical parameters at
    ``physical_lr_gain`` (a group left empty is dropped)."""
    physical = {id(p) for p in model.physical_parameters()}
    groups = [{"params": [p for p in params if id(p) not in physical], "gain": 1.0},
              {"params": [p for p in params if id(p) in physical],
               "gain": float(config.physical_lr_gain)}]
    return [g for g in groups if g["params"]]


@dataclass
class _PhaseTensors:
    """A phase's samples as tensors, torques in the virtual units the networks fit:
    ``train``, ``val`` and ``anchor`` (step 3's static samples, whose g' is fitted)
    (q, qd, qdd, tau'), and for a chain model whose regressors fit
    ``REGRESSOR_BUDGET_BYTES`` the two regressors (Y without gravity, Y of gravity)
    after them (``regressed``)."""

    train: tuple[torch.Tensor, ...]
    val: tuple[torch.Tensor, ...] | None
    anchor: tuple[torch.Tensor, ...] | None
    regressed: bool = False

    @staticmethod
    def of(model: LagrangianModel, phase: Phase, cache: dict | None = None) -> _PhaseTensors:
        dtype = next(model.parameters()).dtype
        scale = _virtual_torque_scale(model, dtype)
        parts = [d for d in (phase.train, phase.val, phase.anchor) if d is not None]
        regressed = model.chain is not None and sum(
            _regressor_bytes(d, dtype) for d in parts) <= REGRESSOR_BUDGET_BYTES
        cache = {} if cache is None else cache

        def scaled(data: Dataset | None) -> tuple[torch.Tensor, ...] | None:
            if data is None:
                return None
            q, qd, qdd, tau = _tensors(data, dtype)
            out = (q, qd, qdd, tau * scale)
            return (*out, *_chain_regressors(model, data, dtype, cache)) if regressed else out

        return _PhaseTensors(scaled(phase.train), scaled(phase.val), scaled(phase.anchor),
                             regressed)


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


@dataclass
class _Best:
    """The best validation loss so far, its epoch and weights, and the epochs since."""

    loss: float = math.inf
    epoch: int = -1
    bad: int = 0
    weights: dict[str, torch.Tensor] | None = None

    def offer(self, model: LagrangianModel, loss: float, epoch: int) -> bool:
        """Keep the model's weights if ``loss`` is the best yet; whether it was."""
        if loss < self.loss:
            self.loss, self.epoch, self.bad = loss, epoch, 0
            self.weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
            return True
        self.bad += 1
        return False


def _epoch(model, optimizer, loss_fn, batches: _PhaseTensors, config, p_index: int,
           epoch: int, lr: float) -> float:
    """One pass over the phase's training samples in a seeded random order at learning
    rate ``lr``; the mean training loss."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("gain", 1.0)
    gen = torch.Generator().manual_seed(config.seed * 1_000_003 + p_index * 7919 + epoch)
    n = batches.train[0].shape[0]
    perm = torch.randperm(n, generator=gen)
    gravity_loss = _loss_fn(model, "gravity", False) if batches.anchor is not None else None
    total = 0.0
    model.train()
    for i in range(0, n, config.batch_size):
        pick = perm[i:i + config.batch_size]
        optimizer.zero_grad(set_to_none=True)
        loss = loss_fn(*(x.index_select(0, pick) for x in batches.train))
        if batches.anchor is not None:
            pick = torch.randint(0, batches.anchor[0].shape[0], (config.batch_size,),
                                 generator=gen)
            loss = loss + gravity_loss(*(x.index_select(0, pick) for x in batches.anchor))
        loss.backward()
        optimizer.step()
        total += float(loss.detach()) * min(config.batch_size, n - i)
    return total / n


def _virtual_torque_scale(model: LagrangianModel, dtype) -> torch.Tensor | float:
    """alpha k (n,) with a per-joint scale, else alpha: tau' = this * tau (N m)."""
    if model.scaled:
        return (1.0 / model.torque_output_scale()).to(dtype)
    return model.config.alpha


def _diverged(model, best_weights, best_epoch, epoch, phase, config, out_dir):
    where = ""
    if best_weights is not None:
        model.load_state_dict(best_weights)
        if out_dir is not None:
            folder.save_model(model, out_dir, {"train": _train_dict(config),
                                               "diverged_at_epoch": epoch})
            where = f"; kept the last good weights (epoch {best_epoch}) in {out_dir}"
    raise TrainingDiverged(
        f"training diverged in phase {phase.name!r} at epoch {epoch} (loss is NaN or inf)"
        f"{where}; lower the learning rate (now {config.learning_rate:g}) or check the data"
    )


# -- checkpoints and log -------------------------------------------------------------------
def _write_checkpoint(out_dir, model, optimizer, best_weights, model_config, config, phase,
                      epoch, best_loss, best_epoch, bad, fresh_optimizer=False):
    """One file, one rename: the weights, the best weights, the optimizer and the state."""
    opt_tensors, groups = {}, []
    if not fresh_optimizer:
        sd = optimizer.state_dict()
        for idx, st in sd["state"].items():
            for key, value in st.items():
                opt_tensors[f"{idx}.{key}"] = torch.as_tensor(value)
        groups = sd["param_groups"]
    state = {"model": model_config.to_dict(), "train": _train_dict(config), "phase": phase,
             "epoch": epoch, "best_loss": best_loss if math.isfinite(best_loss) else None,
             "best_epoch": best_epoch, "bad": bad, "optimizer_groups": groups}
    best = best_weights if best_weights is not None else model.state_dict()
    folder.write_checkpoint(out_dir / folder.CHECKPOINT,
                            {"model": model.state_dict(), "best": best,
                             "optimizer": opt_tensors}, state)


def _read_checkpoint(out_dir: Path) -> dict[str, Any]:
    """The checkpoint's state, checked, with its tensors under "tensors"."""
    path = out_dir / folder.CHECKPOINT
    if not path.is_file():
        raise PenndynError(f"nothing to resume in {out_dir}: no {folder.CHECKPOINT}")
    parts, state = folder.read_checkpoint(path)
    ints = ("phase", "epoch", "best_epoch", "bad")
    bad_keys = [k for k in ints if not (isinstance(state.get(k), int)
                                         and not isinstance(state.get(k), bool))]
    bad_keys += [k for k in ("model", "train") if not isinstance(state.get(k), dict)]
    if not isinstance(state.get("optimizer_groups"), list):
        bad_keys.append("optimizer_groups")
    loss = state.get("best_loss")
    if loss is not None and not isinstance(loss, int | float):
        bad_keys.append("best_loss")
    if bad_keys or not ("model" in parts and "best" in parts):
        raise ModelConfigError(f"{path}: the checkpoint's state is damaged (bad or missing "
                               f"{', '.join(bad_keys) or 'tensors'}); it cannot be resumed")
    if not (0 <= state["phase"] <= 3 and state["epoch"] >= 0 and state["bad"] >= 0
            and state["best_epoch"] >= -1):
        raise ModelConfigError(f"{path}: phase {state['phase']}, epoch {state['epoch']} is not "
                               "a point a run can be at; it cannot be resumed")
    state["best_loss"] = math.inf if loss is None else float(loss)
    state["tensors"] = parts
    return state


def _load_optimizer(optimizer, state: dict[str, Any]) -> None:
    groups = state.get("optimizer_groups") or []
    if not groups:
        return
    per_param: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in state["tensors"].get("optimizer", {}).items():
        idx, key = name.split(".", 1)
        per_param.setdefault(int(idx), {})[key] = value
    try:
        optimizer.load_state_dict({"state": per_param, "param_groups": groups})
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise ModelConfigError(f"the checkpoint's optimizer state does not fit this run "
                               f"({exc}); it cannot be resumed") from None


def _append_log(out_dir: Path, record: dict[str, Any]) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    append_json_line(out_dir / folder.LOG, record)


def _read_log(out_dir: Path, phase_index: int, epoch: int) -> list[dict[str, Any]]:
    """Log lines before the checkpoint; the log is rewritten to them (atomically), as the
    epochs after the checkpoint run again. A damaged line is skipped, never ends it."""
    records, _ = read_json_lines(out_dir / folder.LOG)
    kept = [r for r in records
            if isinstance(r.get("phase_index"), int) and isinstance(r.get("epoch"), int)
            and (r["phase_index"] < phase_index
                 or (r["phase_index"] == phase_index and r["epoch"] < epoch))]
    if (out_dir / folder.LOG).exists():
        folder.atomic_write_text(out_dir / folder.LOG,
                                 "".join(json.dumps(r) + "\n" for r in kept))
    return kept
