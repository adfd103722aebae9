"""How to train (``TrainConfig``) and what a run returns (``TrainResult``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from penndyn.data import STATIC_ACCEL_TOL, STATIC_SPEED_TOL
from penndyn.errors import PenndynError
from penndyn.models import LagrangianModel

#: How a chain model trains through its regressors (``TrainConfig.chain_optimizer``).
CHAIN_OPTIMIZERS = ("adam", "lbfgs")


#: How the torque loss weighs the joints (``TrainConfig.joint_weighting``).
JOINT_WEIGHTINGS = ("auto", "variance", "none")


#: ``joint_weighting="variance"``: the largest weight a joint gets (its torque's mean
#: square over its variance, the weights then divided by their mean), so that a joint
#: whose torque barely varies in the log is not fitted to its noise alone.
JOINT_WEIGHT_CAP = 1000.0


#: How ``TrainConfig.validation`` may cut the validation and test parts.
VALIDATION_SPLITS = ("trajectories", "segments", "rows")


#: ``validation="segments"``: the number of pieces of equal duration per data set.
SEGMENTS = 20


#: The budget ``penndyn train`` uses unless --epochs is given (optimizer steps).
DEFAULT_STEPS = 8000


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
    ``joint_weighting``: with a per-joint scale (``alpha="per-joint"``, or ``auto`` on
    joints whose RMS torques differ widely) every joint's virtual torque has the same
    RMS, so a joint whose torque is mostly a constant (an elbow holding the forearm up)
    has little variation left in the loss and is fitted worst in nMSE. ``variance``
    weighs each joint's squared error by its torque's mean square over its variance on
    the training part (capped at ``JOINT_WEIGHT_CAP``, divided by the weights' mean):
    the loss is then the mean over the joints of their nMSE, the metric a real log is
    judged by. ``none``: one unweighted MSE (the scalar alpha's loss is always this).
    ``auto`` (the default): ``variance`` for the network mass model, ``none`` for the
    chain (``effective_joint_weighting``; measured in docs/models.md).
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
    joint_weighting: str = "auto"

    def __post_init__(self) -> None:
        if self.joint_weighting not in JOINT_WEIGHTINGS:
            raise PenndynError(f"joint_weighting must be one of {', '.join(JOINT_WEIGHTINGS)}"
                               f", got {self.joint_weighting!r}")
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
        ``physical_lr_gain`` existed trained at gain 1, one before ``joint_weighting``
        without weights, and resumes so."""
        known = {f.name for f in fields(cls)}
        return cls(**{"physical_lr_gain": 1.0, "joint_weighting": "none",
                      **{k: v for k, v in d.items() if k in known}})


def effective_joint_weighting(config: TrainConfig, mass_model: str) -> str:
    """``variance`` or ``none``: what ``config.joint_weighting`` means for a model of
    ``mass_model``. ``auto`` weighs the network mass model's joints: on the real logs its
    capacity is traded between the joints, and the weights make the trade the joints'
    mean nMSE; the chain, whose model class holds the simulated arms, fitted them no
    better weighted and up to 3 times slower (robot-7dof's TS-PENN 18 -> 60 s)."""
    if config.joint_weighting != "auto":
        return config.joint_weighting
    return "none" if mass_model == "chain" else "variance"


@dataclass
class TrainResult:
    """A trained model (best validation weights), its metrics and folder."""

    model: LagrangianModel
    metrics: dict[str, Any]
    folder: Path | None = None
    log: list[dict[str, Any]] = field(default_factory=list)


def config_dict(config: TrainConfig) -> dict[str, Any]:
    d = asdict(config)
    d["split"] = list(config.split)
    return d
