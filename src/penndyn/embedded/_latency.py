"""Latency models: the paper's eq. 16 and a per-target model fitted from measurements.

The paper's eq. 16 estimates latency from the operation count and the clock,
``La = gamma * N_MAC / f_clk``, with one constant gamma (cycles per multiply-accumulate)
per target. penndyn calibrates gamma against simulator measurements and also fits a
linear model, ``cycles = c0 + c_mac N_MAC + c_neuron N_neuron + c_dof n + c_entries m``
(m = n (n + 1) / 2 Cholesky entries), weighted to minimise relative error. It accounts for
the per-neuron work (requantization, activation tables) and the float32 assembly (softplus
of the diagonal, the n^2 products; soft float on the AVR and the Cortex-M0+) that eq. 16
ignores. Both are
pure functions of the architecture, microseconds to evaluate: what the search calls.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from penndyn.embedded._targets import get_target
from penndyn.models import ModelConfig

FITTED_FILE = "latency_models.json"


def architecture_cost(config: ModelConfig) -> tuple[int, int]:
    """(multiply-accumulates, hidden neurons) of one torque evaluation of ``config``:
    the mass network's forward, tangent and reverse passes plus the gravity and friction
    networks' forward passes (what the generated C computes)."""
    n = config.dof
    m = n * (n + 1) // 2
    out = m + (n if config.kind in ("lnn", "penn") else 0)
    widths = [n, *config.hidden, out]
    sizes = [a * b for a, b in zip(widths[:-1], widths[1:], strict=True)]
    macs = 2 * sum(sizes) + m * widths[-2] + sum(sizes[:-1])
    neurons = 3 * sum(config.hidden)
    for extra in (config.gravity_hidden, config.friction_hidden):
        if extra:
            w = [n, *extra, n]
            macs += sum(a * b for a, b in zip(w[:-1], w[1:], strict=True))
            neurons += sum(extra)
    if config.friction_head != "network":  # the structured head: a tanh and an exp per joint
        neurons += 2 * n
    return macs, neurons


@dataclass(frozen=True)
class LatencyModel:
    """Per-target latency, fitted from measured cycles: ``estimate(config) -> seconds``."""

    target: str
    int8: bool
    clock_hz: float
    c0: float
    c_mac: float
    c_neuron: float
    c_dof: float
    c_entries: float
    gamma: float  # eq. 16: cycles per MAC, least squares through the origin
    points: int
    max_relative_error: float  # of the fit on its own measurements
    eq16_max_relative_error: float  # of eq. 16 (calibrated gamma) on the same measurements

    def cycles(self, config: ModelConfig) -> float:
        return float(np.dot(self.coefficients(), _features(config)))

    def coefficients(self) -> np.ndarray:
        return np.array([self.c0, self.c_mac, self.c_neuron, self.c_dof, self.c_entries])

    def estimate(self, config: ModelConfig) -> float:
        """Seconds of one torque evaluation on the target."""
        return self.cycles(config) / self.clock_hz

    def eq16(self, config: ModelConfig) -> float:
        """The paper's eq. 16 with the calibrated gamma (seconds)."""
        return self.gamma * architecture_cost(config)[0] / self.clock_hz

    def to_dict(self) -> dict:
        return asdict(self)


def _features(config: ModelConfig) -> np.ndarray:
    macs, neurons = architecture_cost(config)
    n = config.dof
    return np.array([1.0, macs, neurons, n, n * (n + 1) / 2])


def fit_latency(target: str, int8: bool, configs: list[ModelConfig],
                cycles: list[float]) -> LatencyModel:
    """Fit of the linear model (least relative squares) and of eq. 16's gamma."""
    t = get_target(target)
    a = np.array([_features(c) for c in configs])
    y = np.asarray(cycles, float)
    coef = np.linalg.lstsq(a / y[:, None], np.ones(len(y)), rcond=None)[0]
    macs = a[:, 1]
    gamma = float(np.sum(macs / y) / np.sum((macs / y) ** 2))  # least relative squares
    rel = float(np.max(np.abs(a @ coef - y) / y))
    rel16 = float(np.max(np.abs(gamma * macs - y) / y))
    return LatencyModel(target, int8, t.clock_hz, *(float(c) for c in coef), gamma, len(y),
                        rel, rel16)


def load_latency_models(path: str | Path | None = None) -> dict[tuple[str, bool], LatencyModel]:
    """The fitted models shipped with penndyn (or those in ``path``)."""
    if path is None:
        text = resources.files("penndyn.embedded").joinpath(FITTED_FILE).read_text()
    else:
        text = Path(path).read_text()
    return {(d["target"], d["int8"]): LatencyModel(**d) for d in json.loads(text)["models"]}


def eq16_seconds(config: ModelConfig, target: str, gamma: float) -> float:
    """The paper's eq. 16: gamma * N_MAC / f_clk (seconds)."""
    return gamma * architecture_cost(config)[0] / get_target(target).clock_hz
