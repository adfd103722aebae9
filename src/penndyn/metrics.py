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
