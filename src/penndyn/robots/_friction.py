"""Joint friction laws: viscous, Coulomb and Stribeck, per joint, smooth."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from penndyn.errors import RobotError

#: The keys of a friction specification, in the order ``describe`` writes them.
KEYS = ("viscous", "coulomb", "coulomb_negative", "stribeck", "coulomb_velocity",
        "stribeck_velocity")
#: Short names the command line accepts besides the keys.
ALIASES = {"Fv": "viscous", "Fc": "coulomb", "Fc-": "coulomb_negative", "Fs": "stribeck",
           "vc": "coulomb_velocity", "vs": "stribeck_velocity",
           "coulomb-negative": "coulomb_negative", "coulomb-velocity": "coulomb_velocity",
           "stribeck-velocity": "stribeck_velocity"}


#: Bound on every friction coefficient and speed (SI units): beyond it a typo.
MAX_COEFFICIENT = 1e6


@dataclass(frozen=True)
class JointFriction:
    """A smooth per-joint friction law (the torque the joints' friction exerts, N m):

        tau_f = -(Fv qd + (Fc(qd) + Fs exp(-(qd / vs)^2)) tanh(qd / vc))

    viscous Fv (N m s/rad), Coulomb Fc (N m), Stribeck Fs (N m: the static friction in
    excess of Coulomb's), vc (rad/s: the speed over which tanh smooths Coulomb's sign
    change) and vs (rad/s: the Stribeck speed). ``coulomb_negative`` (N m) makes the law
    asymmetric: Fc(qd) blends from ``coulomb_negative`` for qd < 0 to ``coulomb`` for
    qd > 0 as (Fc+ + Fc-)/2 + (Fc+ - Fc-)/2 tanh(qd / vc); None: symmetric.

    Every field holds one value per joint (a scalar is broadcast by ``make``).
    """

    viscous: tuple[float, ...]
    coulomb: tuple[float, ...]
    stribeck: tuple[float, ...]
    coulomb_velocity: tuple[float, ...]
    stribeck_velocity: tuple[float, ...]
    coulomb_negative: tuple[float, ...] | None = None

    @classmethod
    def make(
        cls,
        dof: int,
        viscous: object = 0.0,
        coulomb: object = 0.0,
        stribeck: object = 0.0,
        coulomb_velocity: object = 0.01,
        stribeck_velocity: object = 0.1,
        coulomb_negative: object | None = None,
    ) -> JointFriction:
        """Broadcast scalars to ``dof`` joints and check every value (``RobotError``)."""
        values = {"viscous": viscous, "coulomb": coulomb, "stribeck": stribeck,
                  "coulomb_velocity": coulomb_velocity, "stribeck_velocity": stribeck_velocity,
                  "coulomb_negative": coulomb_negative}
        out: dict[str, Any] = {}
        for key, value in values.items():
            if value is None:
                out[key] = None
                continue
            try:
                arr = np.asarray(value, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise RobotError(f"friction {key} must be numbers, got {value!r}") from None
            if arr.size not in (1, dof):
                raise RobotError(
                    f"friction {key} needs one value or {dof} (one per joint), got {arr.size}")
            arr = np.broadcast_to(arr, (dof,))
            if not np.all(np.isfinite(arr)):
                raise RobotError(f"friction {key} must be finite, got {arr.tolist()}")
            if key.endswith("velocity"):
                if np.any(arr <= 0):
                    raise RobotError(f"friction {key} must be > 0 rad/s, got {arr.tolist()}")
            elif np.any(arr < 0):
                raise RobotError(f"friction {key} must be >= 0, got {arr.tolist()}")
            if np.any(arr > MAX_COEFFICIENT):
                raise RobotError(f"friction {key} must be <= {MAX_COEFFICIENT:g} (SI units), "
                                 f"got {arr.tolist()}")
            out[key] = tuple(float(v) for v in arr)
        return cls(**out)

    @classmethod
    def from_dict(cls, d: dict[str, Any], dof: int) -> JointFriction:
        unknown = set(d) - set(KEYS)
        if unknown:
            raise RobotError(f"unknown friction keys {sorted(unknown)}; use {', '.join(KEYS)}")
        return cls.make(dof, **d)

    @classmethod
    def parse(cls, text: str, dof: int) -> JointFriction:
        """From the command line: ``"2.5,2.5,1.5"`` (viscous only, as before) or items
        ``key=VALUES`` separated by spaces, for example
        ``"viscous=2.5,2.5,1.5 coulomb=0.4 stribeck=0.2 vc=0.01 vs=0.1"``."""
        items = text.split()
        if not items:
            raise RobotError("--friction is empty")
        if len(items) == 1 and "=" not in items[0]:
            return cls.make(dof, viscous=_numbers(items[0], "viscous"))
        spec: dict[str, Any] = {}
        for item in items:
            key, sep, value = item.partition("=")
            key = ALIASES.get(key, key)
            if not sep or key not in KEYS:
                raise RobotError(
                    f"--friction items are KEY=VALUES with KEY one of {', '.join(KEYS)} "
                    f"(or {', '.join(ALIASES)}), got {item!r}")
            spec[key] = _numbers(value, key)
        return cls.make(dof, **spec)

    # -- properties ---------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return len(self.viscous)

    @functools.cached_property
    def is_viscous(self) -> bool:
        """Whether the law is viscous only (no Coulomb or Stribeck term)."""
        dry = (*self.coulomb, *self.stribeck, *(self.coulomb_negative or ()))
        return not any(v > 0 for v in dry)

    @property
    def asymmetric(self) -> bool:
        return self.coulomb_negative is not None and self.coulomb_negative != self.coulomb

    def to_dict(self) -> dict[str, Any]:
        return {f.name: None if getattr(self, f.name) is None else list(getattr(self, f.name))
                for f in fields(self)}

    def describe(self) -> str:
        """One line, for reports: the nonzero terms."""
        parts = [f"viscous {_short(self.viscous)} N m s/rad"]
        if not self.is_viscous:
            parts.append(f"Coulomb {_short(self.coulomb)} N m")
            if self.asymmetric:
                parts.append(f"(qd < 0: {_short(self.coulomb_negative)})")
            if any(v > 0 for v in self.stribeck):
                parts.append(f"Stribeck {_short(self.stribeck)} N m at "
                             f"{_short(self.stribeck_velocity)} rad/s")
            parts.append(f"smoothed over {_short(self.coulomb_velocity)} rad/s")
        return ", ".join(parts)

    # -- the law ----------------------------------------------------------------------
    @functools.cached_property
    def _arrays(self) -> dict[str, np.ndarray]:
        """The fields as float64 arrays, made once: ``torque`` runs in the integrator's
        right-hand side."""
        return {f.name: np.asarray(getattr(self, f.name), dtype=np.float64)
                for f in fields(self) if getattr(self, f.name) is not None}

    def torque(self, qd: np.ndarray) -> np.ndarray:
        """tau_f (N m) for qd (rad/s) of shape (B, dof); no validation (a kernel)."""
        a = self._arrays
        out = a["viscous"] * qd
        if self.is_viscous:
            return -out
        s = np.tanh(qd / a["coulomb_velocity"])
        fc = a["coulomb"]
        if self.asymmetric:
            fneg = a["coulomb_negative"]
            fc = 0.5 * (fc + fneg) + 0.5 * (fc - fneg) * s
        dry = fc + a["stribeck"] * np.exp(-(qd / a["stribeck_velocity"]) ** 2)
        return -(out + dry * s)


def _numbers(text: str, key: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise RobotError(f"friction {key} must be numbers separated by commas, "
                         f"got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise RobotError(f"friction {key} must be finite, got {text!r}")
    return values


def _short(values) -> str:
    vals = list(values or ())
    if vals and all(v == vals[0] for v in vals):
        return f"{vals[0]:g}"
    return "(" + ", ".join(f"{v:g}" for v in vals) + ")"
