"""The structured friction head: viscous, Coulomb, asymmetric and Stribeck terms per joint.

    f(v) = -(Fv v + (Fc + Fa s + Fs exp(-(v / vs)^2)) s),    s = tanh(v / vc)

with v the joint speed (rad/s). Fv, Fc, Fs >= 0 (softplus of free parameters),
Fa = Fc tanh(a) (the half-difference of Coulomb friction between the two directions,
so that Fc + Fa and Fc - Fa stay >= 0), vc and vs > 0
(rad/s: vc the exp of a free parameter, vs up to ``MAX_STRIBECK_VELOCITY``
through a sigmoid). It models what an MLP of qd rounds off: the sign
change of dry friction at rest, a step over about vc. The coefficients are kept in the
virtual torque units the networks work in (alpha k times N m), so the head adds to
the friction network's output as it is; ``physical`` gives them in SI units.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

#: The largest Stribeck speed (rad/s). Unbounded, vs runs off to several rad/s on
#: Coulomb-plus-viscous data, where exp(-(v/vs)^2) ~ 1 - (v/vs)^2 trades Coulomb and
#: viscous friction against each other (a local minimum that held Coulomb 40 % off).
MAX_STRIBECK_VELOCITY = 0.5
#: Initial values: coefficients (virtual N m, N m s/rad) and speeds (rad/s).
INITIAL = {"viscous": 0.1, "coulomb": 0.1, "stribeck": 0.05, "coulomb_velocity": 0.01,
           "stribeck_velocity": 0.1}


def _inverse_softplus(y: float) -> float:
    return math.log(math.expm1(y))


class FrictionHead(nn.Module):
    """Per-joint structured friction on the real speed v = k qd' (see module docstring)."""

    def __init__(self, dof: int, joint_scale: torch.Tensor):
        super().__init__()
        full = lambda v: nn.Parameter(torch.full((dof,), float(v)))  # noqa: E731
        self.raw_viscous = full(_inverse_softplus(INITIAL["viscous"]))
        self.raw_coulomb = full(_inverse_softplus(INITIAL["coulomb"]))
        self.raw_stribeck = full(_inverse_softplus(INITIAL["stribeck"]))
        self.asymmetry = full(0.0)
        self.log_coulomb_velocity = full(math.log(INITIAL["coulomb_velocity"]))
        ratio = INITIAL["stribeck_velocity"] / MAX_STRIBECK_VELOCITY
        self.raw_stribeck_velocity = full(math.log(ratio / (1 - ratio)))
        self.register_buffer("_k", joint_scale.float(), persistent=False)

    def coefficients(self, dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
        """Fv, Fc, Fa, Fs (virtual units) and vc, vs (rad/s), each (dof,), computed in
        ``dtype`` (default: the parameters')."""
        cast = (lambda p: p) if dtype is None else (lambda p: p.to(dtype))
        coulomb = F.softplus(cast(self.raw_coulomb))
        return {
            "viscous": F.softplus(cast(self.raw_viscous)),
            "coulomb": coulomb,
            "asymmetry": coulomb * torch.tanh(cast(self.asymmetry)),
            "stribeck": F.softplus(cast(self.raw_stribeck)),
            "coulomb_velocity": torch.exp(cast(self.log_coulomb_velocity)),
            "stribeck_velocity": MAX_STRIBECK_VELOCITY * torch.sigmoid(
                cast(self.raw_stribeck_velocity)),
        }

    def forward(self, qd_virtual: torch.Tensor) -> torch.Tensor:
        """The virtual friction torque (B, dof) at virtual speeds qd' = qd / k."""
        c = self.coefficients()
        v = qd_virtual * self._k.to(qd_virtual.dtype)
        s = torch.tanh(v / c["coulomb_velocity"])
        dry = c["coulomb"] + c["asymmetry"] * s + c["stribeck"] * torch.exp(
            -(v / c["stribeck_velocity"]) ** 2)
        return -(c["viscous"] * v + dry * s)

    def virtual_constants(self) -> dict[str, torch.Tensor]:
        """float64 constants of the head on the virtual speed qd' (what export uses):
        f' = -(fv qd' + (fc + fa s + fs exp(-(qd' ivs)^2)) s), s = tanh(qd' ivc)."""
        c = {k: v.detach() for k, v in self.coefficients(torch.float64).items()}
        k = self._k.double()
        return {"fv": c["viscous"] * k, "fc": c["coulomb"], "fa": c["asymmetry"],
                "fs": c["stribeck"], "ivc": k / c["coulomb_velocity"],
                "ivs": k / c["stribeck_velocity"]}

    def physical(self, torque_output_scale: torch.Tensor) -> dict[str, list[float]]:
        """The friction law in SI units: viscous (N m s/rad), coulomb, coulomb_negative,
        stribeck (N m), coulomb_velocity, stribeck_velocity (rad/s), per joint; with the
        model's 1 / (alpha k) (``torque_output_scale``)."""
        c = {k: v.detach() for k, v in self.coefficients(torch.float64).items()}
        s = torque_output_scale.double()
        return {
            "viscous": (c["viscous"] * s).tolist(),
            "coulomb": ((c["coulomb"] + c["asymmetry"]) * s).tolist(),
            "coulomb_negative": ((c["coulomb"] - c["asymmetry"]) * s).tolist(),
            "stribeck": (c["stribeck"] * s).tolist(),
            "coulomb_velocity": c["coulomb_velocity"].tolist(),
            "stribeck_velocity": c["stribeck_velocity"].tolist(),
        }
