"""Error measures shared by training, evaluation and search (plain numpy).

The paper's Table I metric: ``torque_error_percent = 100 * ||tau_hat - tau|| / ||tau||``
with the Frobenius norm over every sample and joint of the set.
"""

from __future__ import annotations

import numpy as np


def torque_error_percent(predicted: np.ndarray, actual: np.ndarray) -> float:
    """100 * ||predicted - actual||_F / ||actual||_F over all samples and joints (%)."""
    predicted, actual = np.asarray(predicted, float), np.asarray(actual, float)
    denominator = np.linalg.norm(actual)
    if denominator == 0:
        return float("inf") if np.any(predicted != actual) else 0.0
    return float(100.0 * np.linalg.norm(predicted - actual) / denominator)


def mean_absolute_error(predicted: np.ndarray, actual: np.ndarray) -> float:
    """Mean of |predicted - actual| over all samples and joints (same unit as inputs)."""
    return float(np.mean(np.abs(np.asarray(predicted, float) - np.asarray(actual, float))))


def nmse_per_joint(predicted: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """Normalized mean squared error per joint: MSE_j / Var(actual_j) (dimensionless),
    the inverse-dynamics learning literature's metric. (samples, dof) in, (dof,) out; a
    joint whose actual torque does not vary gets inf (0 if predicted exactly)."""
    predicted = np.asarray(predicted, float)
    actual = np.asarray(actual, float)
    if predicted.shape != actual.shape or actual.ndim != 2:
        raise ValueError(f"nmse_per_joint needs two (samples, dof) arrays of one shape, got "
                         f"{predicted.shape} and {actual.shape}")
    mse = np.mean(np.square(predicted - actual), axis=0)
    var = np.var(actual, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(var > 0, mse / np.where(var > 0, var, 1.0),
                       np.where(mse > 0, np.inf, 0.0))
    return out


def joint_scores(predicted: np.ndarray, actual: np.ndarray) -> dict[str, object]:
    """Error % and nMSE, overall (nMSE: the mean over joints) and per joint."""
    predicted, actual = np.asarray(predicted, float), np.asarray(actual, float)
    nmse = nmse_per_joint(predicted, actual)
    return {"error_percent": torque_error_percent(predicted, actual),
            "error_percent_per_joint": [torque_error_percent(predicted[:, j], actual[:, j])
                                        for j in range(actual.shape[1])],
            "nmse": float(np.mean(nmse)), "nmse_per_joint": [float(v) for v in nmse]}
