"""How children train: the budget of one child and how a search spends it over rungs
(successive halving), and the estimate of a stopped child's full-budget error."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from penndyn.nas._space import SearchError


@dataclass(frozen=True)
class ChildBudget:
    """How every child of a search trains, and how the search spends its training.

    ``steps``: a child's full budget in optimizer steps (None: ``epochs`` epochs, the
    budget of the tables built before steps existed). ``rungs`` > 1 is multi-fidelity
    (successive halving with ASHA's asynchronous promotion rule): a child first trains
    ``steps / eta**(rungs - 1)`` steps; when its validation error is among the best
    ``ceil(n / eta)`` of the n errors reached at that rung so far, it trains again (from the
    start, with its learning-rate schedule fitted to the larger budget) at ``eta``
    times the steps, up to ``steps``. A child stopped below the top rung is rewarded
    with an estimate of its full-budget error, calibrated on the children that reached
    the top (``Calibration``). ``rungs`` 1: every child trains the full budget.
    ``patience`` (epochs) keeps its proportion to the budget.
    """

    epochs: int = 40
    batch_size: int = 512
    learning_rate: float = 1e-2
    patience: int = 15
    steps: int | None = 2000
    rungs: int = 3
    eta: int = 3

    def __post_init__(self) -> None:
        if self.steps is not None and self.steps < 1:
            raise SearchError(f"a child's steps must be >= 1, got {self.steps}")
        if self.rungs < 1 or self.eta < 2:
            raise SearchError(f"rungs must be >= 1 and eta >= 2, got {self.rungs}, {self.eta}")
        if self.rungs > 1 and self.steps is None:
            raise SearchError("multi-fidelity (rungs > 1) counts the budget in steps: "
                              "give steps")
        if self.rungs > 1 and self.steps < self.eta ** (self.rungs - 1):
            raise SearchError(f"{self.steps} steps cannot be cut into {self.rungs} rungs of "
                              f"eta {self.eta}")

    @property
    def top(self) -> int:
        """The index of the full-budget rung."""
        return self.rungs - 1

    def rung_steps(self, rung: int) -> int | None:
        """Optimizer steps of a child at ``rung`` (None: the epoch budget)."""
        if self.steps is None:
            return None
        return max(1, round(self.steps / self.eta ** (self.top - rung)))

    def settings(self) -> dict:
        """The budget as journals and tables record it (without the multi-fidelity
        fields when it has none, as tables built before them recorded it)."""
        d = asdict(self)
        if self.steps is None and self.rungs == 1:
            for key in ("steps", "rungs", "eta"):
                d.pop(key)
        return d

    def for_rung(self, rung: int) -> dict:
        """The budget a child function gets for one rung."""
        return {**self.settings(), "steps": self.rung_steps(rung), "rung": rung}



def promoted(errors: list[float], error: float, eta: int) -> bool:
    """Whether a child with ``error`` goes on to the next rung: among the best
    ``ceil(n / eta)`` of the n errors reached at its rung so far (``errors``, its own
    included), decided on arrival so that its trial can be rewarded at once; the first
    child of a rung always goes on, so the top rung (and the estimate's calibration) has
    children from the start."""
    ranked = sorted(errors)
    keep = -(-len(ranked) // eta)
    return bool(error <= ranked[keep - 1])


class Calibration:
    """The full-budget error of a child stopped at a lower rung, estimated from the
    children that reached the top: the rung's error times the median ratio of full to
    rung error over those children (1 until two of them are known: the rung's error
    itself, which a longer training rarely makes worse)."""

    def __init__(self, rungs: int):
        self.pairs: list[list[tuple[float, float]]] = [[] for _ in range(rungs)]

    def add(self, history: dict[int, float], full: float) -> None:
        for rung, error in history.items():
            if rung < len(self.pairs) - 1 and error > 0:
                self.pairs[rung].append((error, full))

    @staticmethod
    def _ratio(pairs) -> float:
        return float(np.median([f / e for e, f in pairs])) if len(pairs) >= 2 else 1.0

    def estimate(self, rung: int, error: float) -> float:
        return error * self._ratio(self.pairs[rung])

    def quality(self) -> list[dict]:
        """Per lower rung: how far the estimate is from the truth, left one out over the
        children with both errors (median and largest relative error, %)."""
        out = []
        for rung, pairs in enumerate(self.pairs[:-1]):
            rel = [abs(e * self._ratio(pairs[:i] + pairs[i + 1:]) - f) / f
                   for i, (e, f) in enumerate(pairs) if f > 0]
            out.append({"rung": rung, "children": len(pairs),
                        "ratio": self._ratio(pairs),
                        "median_error_percent": 100 * float(np.median(rel)) if rel else None,
                        "max_error_percent": 100 * float(max(rel)) if rel else None})
        return out
