"""The model configuration: the only thing needed to rebuild a model."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from penndyn.errors import PenndynError

KINDS = ("lnn", "penn", "tspenn")
ACTIVATIONS = ("softplus", "tanh")


class ModelConfigError(PenndynError):
    """A model configuration that makes no sense or does not match its data or file."""


@dataclass(frozen=True)
class ModelConfig:
    """What a Lagrangian model is made of.

    kind: ``lnn`` (one network q -> (L, g)), ``penn`` (the same plus a friction network
        f(qd), trained jointly) or ``tspenn`` (separate networks for L, g and f, trained
        in two steps).
    dof: number of joints.
    hidden: hidden widths of the mass network (and of the shared L/g network of lnn
        and penn).
    gravity_hidden: hidden widths of the gravity network (tspenn only).
    friction_hidden: hidden widths of the friction network (penn and tspenn).
    activation: ``softplus`` or ``tanh`` (smooth: the torque needs second derivatives).
    alpha: torque scaling factor; the networks model the virtual robot alpha * tau.
    diagonal_shift, diagonal_epsilon: diag(L) = softplus(raw + shift) + epsilon, in
        virtual units.
    """

    kind: str
    dof: int
    hidden: tuple[int, ...] = (64, 64, 64, 64)
    gravity_hidden: tuple[int, ...] | None = None
    friction_hidden: tuple[int, ...] | None = None
    activation: str = "tanh"
    alpha: float = 1.0
    diagonal_shift: float = 0.0
    diagonal_epsilon: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("hidden", "gravity_hidden", "friction_hidden"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, tuple(int(v) for v in value))
        if self.kind not in KINDS:
            raise ModelConfigError(f"unknown model kind {self.kind!r}; use one of {KINDS}")
        if self.dof < 1:
            raise ModelConfigError(f"dof must be >= 1, got {self.dof}")
        if self.activation not in ACTIVATIONS:
            raise ModelConfigError(
                f"unknown activation {self.activation!r}; use one of {ACTIVATIONS}"
            )
        if not (math.isfinite(self.alpha) and self.alpha > 0):
            raise ModelConfigError(f"alpha must be finite and > 0, got {self.alpha}")
        if self.diagonal_epsilon <= 0:
            raise ModelConfigError("diagonal_epsilon must be > 0 so that H stays definite")
        widths = [*self.hidden, *(self.gravity_hidden or ()), *(self.friction_hidden or ())]
        if not self.hidden or any(w < 1 for w in widths):
            raise ModelConfigError(f"hidden widths must be >= 1 and non-empty, got {widths}")
        if self.kind == "lnn" and (self.friction_hidden or self.gravity_hidden):
            raise ModelConfigError("lnn has neither a friction nor a separate gravity network")
        if self.kind == "penn" and self.gravity_hidden:
            raise ModelConfigError("penn shares one network for L and g; use tspenn")
        if self.kind in ("penn", "tspenn") and not self.friction_hidden:
            object.__setattr__(self, "friction_hidden", (32, 32, 32))
        if self.kind == "tspenn" and not self.gravity_hidden:
            object.__setattr__(self, "gravity_hidden", (32, 32, 32, 32))

    def with_alpha(self, alpha: float) -> ModelConfig:
        return replace(self, alpha=float(alpha))

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ModelConfigError(f"unknown model configuration keys {sorted(unknown)}")
        try:
            return cls(**d)
        except TypeError as exc:
            raise ModelConfigError(f"bad model configuration: {exc}") from None
