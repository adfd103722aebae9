"""Reproductions of the paper's figures (``penndyn reproduce table1|fig5|fig6|fig8|fig9``),
the benchmark of real arms (``penndyn reproduce arms``) and the noise study
(``penndyn reproduce noise``); the benchmark of real robot logs (``reproduce real``);
Fig. 1 with the firmware in the loop (``fig1-pil``).

``REPRODUCTIONS`` names each one with what it takes: the CLI loops over it, so a new
reproduction is one entry here."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from penndyn.reproduce.arms import reproduce_arms
from penndyn.reproduce.fig1_pil import reproduce_fig1_pil
from penndyn.reproduce.fig5 import reproduce_fig5
from penndyn.reproduce.fig6 import reproduce_fig6
from penndyn.reproduce.fig8 import reproduce_fig8
from penndyn.reproduce.noise import reproduce_noise
from penndyn.reproduce.real import reproduce_real
from penndyn.reproduce.table1 import reproduce_table1


@dataclass(frozen=True)
class Reproduction:
    """One reproduction: ``run(out, quick, seed=, progress=, **options)`` writes
    ``out/STEM.md`` (and more) and returns its payload. ``options`` maps the option names
    it takes beyond those (``threads``, ``workers``, ``robots``, ``methods``, ``splits``,
    ``data``, ``friction_head``, ``mass_model``, ``report_only``, ``target``, ``int8``)
    to ``run``'s keywords.
    ``own_progress``: it draws its own progress (``progress=True`` always)."""

    run: Callable[..., dict[str, Any]]
    stem: str
    options: Mapping[str, str] = field(default_factory=dict)
    own_progress: bool = False

    def __call__(self, out, quick: bool = False, seed: int = 0, progress: Any = False,
                 **options: Any) -> dict[str, Any]:
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            raise TypeError(f"reproduce {self.stem} takes no {', '.join(unknown)}")
        return self.run(out, quick, seed=seed, progress=True if self.own_progress else progress,
                        **{self.options[k]: v for k, v in options.items()})


_THREADS = {"threads": "threads"}
_SEARCH = {"workers": "workers", "target": "target", "int8": "int8"}
#: Every reproduction by the name the CLI gives it (fig9 shares fig8's runs and report).
REPRODUCTIONS: dict[str, Reproduction] = {
    "table1": Reproduction(reproduce_table1, "table1", {**_THREADS, "robots": "robot_names"}),
    "fig1-pil": Reproduction(reproduce_fig1_pil, "fig1-pil", _THREADS),
    "fig5": Reproduction(reproduce_fig5, "fig5", _THREADS),
    "fig6": Reproduction(reproduce_fig6, "fig6", _THREADS, own_progress=True),
    "fig8": Reproduction(reproduce_fig8, "fig8", _SEARCH, own_progress=True),
    "fig9": Reproduction(reproduce_fig8, "fig8", _SEARCH, own_progress=True),
    "arms": Reproduction(reproduce_arms, "arms", {
        **_THREADS, "robots": "arms", "methods": "methods", "splits": "splits",
        "friction_head": "friction_head", "mass_model": "mass_model",
        "report_only": "report_only"}),
    "noise": Reproduction(reproduce_noise, "noise", {**_THREADS, "report_only": "report_only"}),
    "real": Reproduction(reproduce_real, "real", {**_THREADS, "data": "data",
                                                  "splits": "splits"}),
}

__all__ = [
    "REPRODUCTIONS",
    "Reproduction",
    "reproduce_arms",
    "reproduce_fig1_pil",
    "reproduce_fig5",
    "reproduce_fig6",
    "reproduce_fig8",
    "reproduce_noise",
    "reproduce_real",
    "reproduce_table1",
]
