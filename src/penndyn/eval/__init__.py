"""Evaluation of a trained model on a data set: torque error and latent-term errors.

Torque error (%), the paper's Table I metric, over the whole set::

    error = 100 * ||tau_hat - tau_m||_F / ||tau_m||_F

Latent errors are mean absolute errors (N m) against the simulator's ground truth:
``tau_m`` (total), ``H_qdd`` (inertia), ``c`` (Coriolis), ``g`` (gravity) and ``f``
(the friction estimate against tau_f).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from penndyn.data import Dataset
from penndyn.errors import DataError
from penndyn.metrics import joint_scores, mean_absolute_error, torque_error_percent
from penndyn.models import LagrangianModel, predict

#: Latent-term names in reports -> (model output, data set field).
LATENT_PAIRS = {
    "tau_m": ("total", "tau_m"),
    "H_qdd": ("inertia", "H_qdd"),
    "c": ("coriolis", "c"),
    "g": ("gravity", "g"),
    "f": ("friction", "tau_f"),
}


def evaluate(model: LagrangianModel, data: Dataset) -> dict[str, Any]:
    """Torque error (%) overall, per joint and the worst joint (each joint's error is
    relative to that joint's own torque), nMSE per joint (MSE / variance of the joint's
    torque on ``data``) and latent MAEs (N m) when known."""
    if data.dof != model.config.dof:
        raise DataError(
            f"the data set has {data.dof} joints but the model has {model.config.dof}"
        )
    pred = predict(model, data.q, data.qd, data.qdd)
    scores = joint_scores(pred["total"], data.tau_m)  # the one owner of per-joint scores
    per_joint = scores["error_percent_per_joint"]
    result: dict[str, Any] = {
        "samples": len(data),
        "torque_error_percent": scores["error_percent"],
        "torque_error_percent_per_joint": per_joint,
        "worst_joint": int(np.argmax(per_joint)),
        "nmse_per_joint": scores["nmse_per_joint"],
        "rms_tau_m_per_joint": np.sqrt(np.mean(np.square(data.tau_m), axis=0)).tolist(),
        "mae": {"tau_m": mean_absolute_error(pred["total"], data.tau_m)},
    }
    if data.has_latents:
        for name, (ours, theirs) in LATENT_PAIRS.items():
            result["mae"][name] = mean_absolute_error(pred[ours], getattr(data, theirs))
    return result


def predictions(model: LagrangianModel, data: Dataset) -> dict[str, np.ndarray]:
    """The model's latents on ``data`` (N, n) arrays by report name (tau_m, H_qdd, c, g, f)."""
    pred = predict(model, data.q, data.qd, data.qdd)
    return {name: pred[ours] for name, (ours, _) in LATENT_PAIRS.items()}


from penndyn.eval._plot import plot_latents  # noqa: E402 (needs predictions above)

__all__ = ["LATENT_PAIRS", "evaluate", "plot_latents", "predictions", "torque_error_percent"]
