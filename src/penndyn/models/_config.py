"""The model configuration: the only thing needed to rebuild a model."""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from penndyn.errors import PenndynError

KINDS = ("lnn", "penn", "tspenn")
#: Bounds of a configuration read from a file: beyond them a typo or a hostile file.
MAX_DOF, MAX_LAYERS, MAX_WIDTH = 64, 32, 16384
#: Configuration fields that hold one number per joint.
PER_JOINT = ("joint_scale", "q_mean", "q_std", "qd_std")
ACTIVATIONS = ("softplus", "tanh")
#: What models the friction of penn and tspenn: the paper's network f(qd), the
#: structured head (viscous, Coulomb, Stribeck per joint), or both summed.
FRICTION_HEADS = ("network", "structured", "structured+network")
#: What models H(q) and g(q): the paper's networks, or link inertias on the known
#: kinematic chain (``models._chain``).
MASS_MODELS = ("network", "chain")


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
    friction_head: ``network`` (the paper's MLP f(qd)), ``structured`` (per joint
        -(Fv qd + (Fc + Fa s + Fs exp(-(qd/vs)^2)) s), s = tanh(qd/vc), with learned
        coefficients: it keeps dry friction's sign change at rest) or
        ``structured+network`` (the two summed: the head's step, the network's rest).
        None (the default) chooses: ``structured`` for penn and tspenn unless
        ``friction_hidden`` is given, then ``network`` (so configurations written
        before the head existed, which all name their friction network, load as they
        were); ``network`` for lnn, which has no friction model.
    activation: ``softplus`` or ``tanh`` (smooth: the torque needs second derivatives).
    alpha: torque scaling factor; the networks model the virtual robot alpha * tau.
    joint_scale: per-joint change of generalized coordinates k (dimensionless, one per
        joint; None: all ones). The networks model the robot in the coordinates
        q' = q / k, where tau' = alpha k tau, H' = alpha K H K, g' = alpha k g and
        f' = alpha k f (K = diag(k)): an exact change of variables, so every network
        still models a rigid body, and a joint with small torques is scaled up to the
        others' size.
    q_mean, q_std: per-joint mean (rad) and spread (rad) of q; the gravity network sees
        (q - q_mean) / q_std. None: it sees q' as it is.
    mass_input_std: one spread (virtual rad) for the mass network's input, which sees
        (q' - q_mean / k) / mass_input_std: centred per joint, but one gain for every
        joint, so that the network's sensitivity to each virtual coordinate starts in
        proportion (a per-joint gain would amplify the kinetic-energy gradient, and so
        c', along the joints that k scales up). None: q' as it is.
    qd_std: per-joint spread of qd (rad/s); the friction network sees qd / qd_std.
    diagonal_shift, diagonal_epsilon: diag(L) = softplus(raw + shift) + epsilon, in
        virtual units.
    mass_model: ``network`` (the paper's: networks give L(q) and g(q)) or ``chain``
        (learned link inertias and armatures on the known kinematic chain: H, c and g
        from the Newton-Euler recursion, see ``models._chain``; tspenn's g is a second
        chain of its own). ``hidden`` and ``gravity_hidden`` are then unused.
    kinematics: the chain, one row of 15 numbers per joint (``robots.kinematic_chain``);
        chain only.
    gravity_vector: the base's gravity acceleration (m/s^2, 3); chain only.
    chain_scale: (m0 kg, l0 m), the size of the link parameters at the start; chain
        only (``penndyn.train`` chooses it from the data).
    """

    kind: str
    dof: int
    hidden: tuple[int, ...] = (64, 64, 64, 64)
    gravity_hidden: tuple[int, ...] | None = None
    friction_hidden: tuple[int, ...] | None = None
    friction_head: str | None = None
    activation: str = "tanh"
    alpha: float = 1.0
    joint_scale: tuple[float, ...] | None = None
    q_mean: tuple[float, ...] | None = None
    q_std: tuple[float, ...] | None = None
    qd_std: tuple[float, ...] | None = None
    mass_input_std: float | None = None
    diagonal_shift: float = 0.0
    diagonal_epsilon: float = 1e-4
    mass_model: str = "network"
    kinematics: tuple[tuple[float, ...], ...] | None = None
    gravity_vector: tuple[float, ...] | None = None
    chain_scale: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        self._check_types()
        for name in ("hidden", "gravity_hidden", "friction_hidden"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, tuple(int(v) for v in value))
        for name in PER_JOINT:
            value = getattr(self, name)
            if value is not None:
                try:
                    object.__setattr__(self, name, tuple(float(v) for v in value))
                except (TypeError, ValueError):
                    raise ModelConfigError(
                        f"{name} must be a list of numbers, got {value!r}") from None
        object.__setattr__(self, "dof", int(self.dof))
        self._check_chain()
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
        for name in PER_JOINT:
            value = getattr(self, name)
            if value is None:
                continue
            if len(value) != self.dof:
                raise ModelConfigError(
                    f"{name} needs one value per joint ({self.dof}), got {len(value)}")
            if not all(math.isfinite(v) for v in value):
                raise ModelConfigError(f"{name} must be finite, got {list(value)}")
            if name != "q_mean" and not all(v > 0 for v in value):
                raise ModelConfigError(f"{name} must be > 0 on every joint, got {list(value)}")
        if (self.q_mean is None) != (self.q_std is None):
            raise ModelConfigError("q_mean and q_std go together: give both or neither")
        if self.mass_input_std is not None:
            if not (isinstance(self.mass_input_std, int | float)
                    and math.isfinite(self.mass_input_std) and self.mass_input_std > 0):
                raise ModelConfigError(
                    f"mass_input_std must be a number > 0, got {self.mass_input_std!r}")
            if self.q_mean is None:
                raise ModelConfigError("mass_input_std needs q_mean (the centre)")
        if self.diagonal_epsilon <= 0:
            raise ModelConfigError("diagonal_epsilon must be > 0 so that H stays definite")
        widths = [*self.hidden, *(self.gravity_hidden or ()), *(self.friction_hidden or ())]
        if not self.hidden or any(w < 1 for w in widths):
            raise ModelConfigError(f"hidden widths must be >= 1 and non-empty, got {widths}")
        if self.kind == "lnn" and (self.friction_hidden or self.gravity_hidden):
            raise ModelConfigError("lnn has neither a friction nor a separate gravity network")
        if self.kind == "penn" and self.gravity_hidden:
            raise ModelConfigError("penn shares one network for L and g; use tspenn")
        if self.friction_head is None:
            head = ("structured" if self.kind != "lnn" and not self.friction_hidden
                    else "network")
            object.__setattr__(self, "friction_head", head)
        if self.friction_head not in FRICTION_HEADS:
            raise ModelConfigError(
                f"unknown friction_head {self.friction_head!r}; use one of {FRICTION_HEADS}")
        if self.kind == "lnn" and self.friction_head != "network":
            raise ModelConfigError("lnn has no friction model; use penn or tspenn")
        if self.friction_head == "structured":
            if self.friction_hidden:
                raise ModelConfigError(
                    "friction_head 'structured' has no friction network: drop "
                    "friction_hidden or use 'structured+network'")
        elif self.kind in ("penn", "tspenn") and not self.friction_hidden:
            object.__setattr__(self, "friction_hidden", (32, 32, 32))
        if self.kind == "tspenn" and not self.gravity_hidden:
            object.__setattr__(self, "gravity_hidden", (32, 32, 32, 32))

    def _check_chain(self) -> None:
        """The chain fields: present with ``mass_model="chain"``, absent otherwise."""
        fields_ = ("kinematics", "gravity_vector", "chain_scale")
        if not isinstance(self.mass_model, str) or self.mass_model not in MASS_MODELS:
            raise ModelConfigError(
                f"unknown mass_model {self.mass_model!r}; use one of {MASS_MODELS}")
        if self.mass_model == "network":
            given = [f for f in fields_ if getattr(self, f) is not None]
            if given:
                raise ModelConfigError(f"{', '.join(given)}: only for mass_model 'chain'")
            return
        if self.kinematics is None or self.gravity_vector is None:
            raise ModelConfigError("mass_model 'chain' needs kinematics and gravity_vector "
                                   "(robots.kinematic_chain)")
        try:
            rows = tuple(tuple(float(v) for v in row) for row in self.kinematics)
            gravity = tuple(float(v) for v in self.gravity_vector)
            scale = None if self.chain_scale is None else \
                tuple(float(v) for v in self.chain_scale)
        except (TypeError, ValueError):
            raise ModelConfigError("kinematics, gravity_vector and chain_scale must hold "
                                   "numbers") from None
        if len(rows) != self.dof or any(len(r) != 15 for r in rows):
            raise ModelConfigError(f"kinematics needs {self.dof} rows of 15 numbers")
        if len(gravity) != 3 or (scale is not None and len(scale) != 2):
            raise ModelConfigError("gravity_vector needs 3 numbers and chain_scale 2")
        values = [*(v for r in rows for v in r), *gravity, *(scale or ())]
        if not all(math.isfinite(v) for v in values) or (scale and min(scale) <= 0):
            raise ModelConfigError("kinematics, gravity_vector and chain_scale must be "
                                   "finite, chain_scale > 0")
        object.__setattr__(self, "kinematics", rows)
        object.__setattr__(self, "gravity_vector", gravity)
        object.__setattr__(self, "chain_scale", scale)

    def _check_types(self) -> None:
        """Types and bounds before anything is computed from them (a configuration may
        come from a file that is not penndyn's)."""
        def fail(name: str, what: str) -> None:
            raise ModelConfigError(f"{name} must be {what}, got {getattr(self, name)!r}")

        if not isinstance(self.kind, str):
            fail("kind", "a string")
        if isinstance(self.dof, bool) or not isinstance(self.dof, numbers.Integral) \
                or not 1 <= self.dof <= MAX_DOF:
            fail("dof", f"an integer from 1 to {MAX_DOF}")
        for name in ("hidden", "gravity_hidden", "friction_hidden"):
            value = getattr(self, name)
            if value is None:
                continue
            if not isinstance(value, list | tuple) or len(value) > MAX_LAYERS or not all(
                    isinstance(v, numbers.Integral) and not isinstance(v, bool)
                    and 1 <= v <= MAX_WIDTH
                    for v in value):
                fail(name, f"a list of at most {MAX_LAYERS} integers from 1 to {MAX_WIDTH}")
        for name in ("friction_head", "activation"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, str):
                fail(name, "a string")
        for name in ("alpha", "diagonal_shift", "diagonal_epsilon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                    or not math.isfinite(value):
                fail(name, "a finite number")
        for name in PER_JOINT:
            value = getattr(self, name)
            if value is not None and not isinstance(value, list | tuple):
                fail(name, "a list of numbers")

    def with_alpha(self, alpha: float) -> ModelConfig:
        return replace(self, alpha=float(alpha))

    @property
    def per_joint_scaled(self) -> bool:
        """Whether the torque scale differs between joints (``joint_scale`` not all 1)."""
        return self.joint_scale is not None and any(k != 1.0 for k in self.joint_scale)

    def to_dict(self) -> dict[str, Any]:
        def plain(v):
            return [plain(x) for x in v] if isinstance(v, tuple) else v
        return {k: plain(v) for k, v in asdict(self).items()}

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
