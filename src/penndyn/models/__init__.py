"""Physics-embedded models: LNN, PENN and TS-PENN with a fast Lagrangian torque.

>>> import torch
>>> from penndyn.models import TSPENN
>>> model = TSPENN(dof=3, alpha=100.0)
>>> q = qd = qdd = torch.zeros(8, 3)
>>> model.torque(q, qd, qdd).shape
torch.Size([8, 3])
"""

from penndyn.models._chain import RigidBodyChain, chain_length_scale
from penndyn.models._config import (
    ACTIVATIONS,
    FRICTION_HEADS,
    KINDS,
    MASS_MODELS,
    ModelConfig,
    ModelConfigError,
)
from penndyn.models._friction import FrictionHead
from penndyn.models._lagrangian import (
    LATENT_NAMES,
    LNN,
    PENN,
    TSPENN,
    LagrangianModel,
    build,
    require_network,
)
from penndyn.models._numpy import NumpyTorque, activation_and_slope
from penndyn.models._predict import predict

__all__ = [
    "ACTIVATIONS",
    "FRICTION_HEADS",
    "FrictionHead",
    "KINDS",
    "LATENT_NAMES",
    "LNN",
    "PENN",
    "TSPENN",
    "LagrangianModel",
    "MASS_MODELS",
    "RigidBodyChain",
    "ModelConfig",
    "ModelConfigError",
    "NumpyTorque",
    "activation_and_slope",
    "build",
    "chain_length_scale",
    "predict",
    "require_network",
]
