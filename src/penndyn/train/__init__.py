"""Training and the model folder.

>>> from penndyn import train
>>> from penndyn.models import ModelConfig
>>> result = train.train(data, ModelConfig("tspenn", dof=3), out="model/")  # doctest: +SKIP
>>> model = train.load_model("model/")                                     # doctest: +SKIP
"""

from penndyn.train._baseline_folder import is_baseline, load_baseline, save_baseline
from penndyn.train._baselines import (
    LeastSquaresModel,
    MLPModel,
    baseline_errors,
    fit_least_squares,
    mlp_hidden_for,
    mlp_hidden_like,
    parameter_count,
    parameter_names,
    train_mlp,
)
from penndyn.train._config import (
    DEFAULT_STEPS,
    JOINT_WEIGHTINGS,
    VALIDATION_SPLITS,
    TrainConfig,
    TrainingDiverged,
    TrainResult,
    effective_joint_weighting,
)
from penndyn.train._folder import load_model, save_model
from penndyn.train._nonparametric import (
    KNN_KS,
    GPBlendModel,
    KNNModel,
    LearnedResidualModel,
    PerJointModel,
    ResidualModel,
    SparseGPModel,
    base_latents,
    fit_gp_blend,
    fit_knn,
    fit_learned_residual,
    fit_residual,
    fit_sparse_gp,
    pick_per_joint,
)
from penndyn.train._phases import budget_epochs
from penndyn.train._scaling import (
    ALPHA_RULES,
    ALPHA_TARGET_RMS,
    AUTO_JOINT_SCALE_EXPONENT,
    AUTO_SPREAD,
    AUTO_SPREAD_TSPENN,
    JOINT_SCALE_EXPONENT,
    JointScaling,
    alpha_option,
    auto_spread,
    chain_config,
    choose_alpha,
    choose_chain_scale,
    choose_joint_scaling,
    model_config_for,
    torque_spread,
)
from penndyn.train._split import split_for_training
from penndyn.train._train import train

__all__ = [
    "GPBlendModel",
    "fit_gp_blend",
    "ALPHA_RULES",
    "alpha_option",
    "model_config_for",
    "ALPHA_TARGET_RMS",
    "AUTO_JOINT_SCALE_EXPONENT",
    "AUTO_SPREAD",
    "AUTO_SPREAD_TSPENN",
    "DEFAULT_STEPS",
    "JOINT_WEIGHTINGS",
    "effective_joint_weighting",
    "VALIDATION_SPLITS",
    "JOINT_SCALE_EXPONENT",
    "JointScaling",
    "KNN_KS",
    "KNNModel",
    "LearnedResidualModel",
    "PerJointModel",
    "ResidualModel",
    "SparseGPModel",
    "LeastSquaresModel",
    "MLPModel",
    "TrainConfig",
    "TrainResult",
    "TrainingDiverged",
    "base_latents",
    "baseline_errors",
    "budget_epochs",
    "chain_config",
    "choose_chain_scale",
    "choose_alpha",
    "choose_joint_scaling",
    "fit_knn",
    "pick_per_joint",
    "is_baseline",
    "load_baseline",
    "save_baseline",
    "fit_least_squares",
    "fit_residual",
    "fit_learned_residual",
    "fit_sparse_gp",
    "load_model",
    "mlp_hidden_for",
    "mlp_hidden_like",
    "parameter_count",
    "parameter_names",
    "save_model",
    "auto_spread",
    "torque_spread",
    "split_for_training",
    "train",
    "train_mlp",
]
