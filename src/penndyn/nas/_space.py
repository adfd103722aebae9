"""The search space (the paper's Fig. 7b), architectures, the latency constraint, rewards."""

from __future__ import annotations

import math
from dataclasses import dataclass

from penndyn.embedded import LatencyModel, eq16_seconds, load_latency_models
from penndyn.errors import PenndynError
from penndyn.models import ModelConfig


class SearchError(PenndynError):
    """A search space, constraint or run that cannot work."""


#: The largest torque scale a search tries: alpha * tau must stay far inside float32.
MAX_ALPHA = 1e8


@dataclass(frozen=True)
class SearchSpace:
    """Up to ``max_layers`` hidden layers with widths from ``widths`` (0 ends the network;
    the first layer cannot be 0) and alpha from ``alphas``."""

    widths: tuple[int, ...] = (0, 8, 16, 32, 64, 128)
    max_layers: int = 4
    alphas: tuple[float, ...] = (0.1, 1.0, 10.0, 100.0, 400.0, 1000.0, 10000.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "alphas", tuple(float(a) for a in self.alphas))
        if self.max_layers < 1:
            raise SearchError(f"max_layers must be >= 1, got {self.max_layers}")
        if not any(w > 0 for w in self.widths):
            raise SearchError("the search space has no layer width > 0")
        if any(w < 0 for w in self.widths) or len(set(self.widths)) != len(self.widths):
            raise SearchError(f"widths must be distinct and >= 0, got {self.widths}")
        if not self.alphas or any(not (math.isfinite(a) and 0 < a <= MAX_ALPHA)
                                  for a in self.alphas):
            raise SearchError(f"alphas must be a non-empty set of numbers in (0, {MAX_ALPHA:g}]"
                              f" (float32 must hold alpha times the torque), got {self.alphas}")

    def slots(self) -> list[tuple[str, tuple]]:
        """(name, choices) of each decision, in the controller's order."""
        first = tuple(w for w in self.widths if w > 0)
        rest = [(f"layer{i + 1}", self.widths) for i in range(1, self.max_layers)]
        return [("layer1", first), *rest, ("alpha", self.alphas)]

    def decode(self, indices: list[int]) -> Architecture:
        slots = self.slots()
        hidden = []
        for (_, choices), i in zip(slots[:-1], indices[:-1], strict=True):
            if choices[i] == 0:
                break
            hidden.append(choices[i])
        return Architecture(tuple(hidden), slots[-1][1][indices[-1]])

    def encode(self, arch: Architecture) -> list[int]:
        slots = self.slots()
        widths = list(arch.hidden) + [0] * (self.max_layers - len(arch.hidden))
        out = []
        for (name, choices), w in zip(slots[:-1], widths, strict=True):
            if w not in choices:
                raise SearchError(f"{arch} is not in the search space ({name})")
            out.append(choices.index(w))
        if arch.alpha not in slots[-1][1]:
            raise SearchError(f"alpha {arch.alpha:g} is not in the search space")
        return [*out, slots[-1][1].index(arch.alpha)]

    def architectures(self) -> list[Architecture]:
        """Every distinct architecture of the space."""
        positive = [w for w in self.widths if w > 0]
        seqs: list[tuple[int, ...]] = [()]
        every = []
        for _ in range(self.max_layers):
            seqs = [s + (w,) for s in seqs for w in positive]
            every += seqs
        if 0 not in self.widths:
            every = [s for s in every if len(s) == self.max_layers]
        return [Architecture(h, a) for h in every for a in self.alphas]


@dataclass(frozen=True, order=True)
class Architecture:
    hidden: tuple[int, ...]
    alpha: float

    def config(self, dof: int, friction_hidden=(16, 16)) -> ModelConfig:
        """The child: a PENN with these mass-network widths and a fixed friction network."""
        return ModelConfig("penn", dof, self.hidden, friction_hidden=friction_hidden,
                           alpha=self.alpha)

    def label(self) -> str:
        return f"{'x'.join(map(str, self.hidden))} alpha {self.alpha:g}"

    def to_dict(self) -> dict:
        return {"hidden": list(self.hidden), "alpha": self.alpha}

    @staticmethod
    def from_dict(d: dict) -> Architecture:
        return Architecture(tuple(int(w) for w in d["hidden"]), float(d["alpha"]))


@dataclass(frozen=True)
class Constraint:
    """The real-time constraint: one torque on ``target`` within ``deadline_s``."""

    target: str
    dof: int
    deadline_s: float = 5e-3
    int8: bool = True
    friction_hidden: tuple[int, ...] = (16, 16)
    latency_model: LatencyModel | None = None

    def __post_init__(self) -> None:
        if not self.deadline_s > 0:
            raise SearchError(f"the deadline must be > 0 s, got {self.deadline_s}")
        if self.latency_model is None:
            fitted = load_latency_models().get((self.target, self.int8))
            object.__setattr__(self, "latency_model", fitted)

    def latency(self, arch: Architecture) -> float:
        """Seconds of one torque: the fitted per-target model (eq. 16 if none)."""
        config = arch.config(self.dof, self.friction_hidden)
        if self.latency_model is not None:
            return self.latency_model.estimate(config)
        return eq16_seconds(config, self.target, gamma=1.0)

    def feasible(self, arch: Architecture) -> bool:
        return self.latency(arch) <= self.deadline_s

    def check(self, space: SearchSpace) -> int:
        """How many architectures meet the deadline; an error if none does."""
        count = sum(self.feasible(a) for a in space.architectures())
        if count == 0:
            fastest = min(space.architectures(), key=self.latency)
            raise SearchError(
                f"no architecture of the search space meets {1e3 * self.deadline_s:g} ms on "
                f"{self.target}: the fastest, {fastest.label()}, takes "
                f"{1e3 * self.latency(fastest):.3g} ms; raise the deadline or allow smaller "
                "layers")
        return count


@dataclass(frozen=True)
class Reward:
    """Eq. 15: R = -penalty if La > L, else 100 - lam * e (e: validation error in %).

    The default penalty is 100 lam: an architecture over the deadline scores as badly as
    a child with 110 % error. A smaller one (100, say) rewards breaking the deadline over
    training any child worse than 20 % error, and the controller learns to do exactly
    that when short child budgets leave errors high (seen on the robot-7dof table).
    """

    lam: float = 10.0
    penalty: float | None = None  # None: 100 * lam
    use_latency: bool = True  # False: the paper's baseline NAS

    def __post_init__(self) -> None:
        if self.penalty is None:
            object.__setattr__(self, "penalty", 100.0 * self.lam)

    def __call__(self, error_percent: float | None, over_deadline: bool) -> float:
        if self.use_latency and over_deadline:
            return -self.penalty
        if error_percent is None or not math.isfinite(error_percent):
            return -self.penalty
        return 100.0 - self.lam * error_percent
