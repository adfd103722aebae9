"""Batched evaluation of a model on numpy arrays."""

from __future__ import annotations

import numpy as np
import torch

from penndyn._checks import states
from penndyn.models._lagrangian import LATENT_NAMES, LagrangianModel


def predict(
    model: LagrangianModel, q, qd, qdd, batch_size: int = 16384
) -> dict[str, np.ndarray]:
    """The model's latents (inertia, coriolis, gravity, friction, total) as float64
    numpy arrays (N, n) in N m, evaluated in the model's dtype without gradients."""
    dtype = next(model.parameters()).dtype
    checked = states(model.config.dof, "the model", q=q, qd=qd, qdd=qdd)
    arrays = [np.array(a) for a in checked]  # writable copies
    parts: dict[str, list[np.ndarray]] = {k: [] for k in LATENT_NAMES}
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for i in range(0, arrays[0].shape[0], batch_size):
            chunk = [torch.as_tensor(a[i : i + batch_size], dtype=dtype) for a in arrays]
            for k, v in model.latents(*chunk).items():
                parts[k].append(v.double().numpy())
    model.train(was_training)
    return {k: np.concatenate(v) for k, v in parts.items()}
