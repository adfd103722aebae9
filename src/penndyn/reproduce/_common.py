"""Shared pieces of the reproductions: data sets, output files, plots."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from penndyn import robots, sim
from penndyn._io import atomic_write_text
from penndyn.data import Dataset


@dataclass(frozen=True)
class Budget:
    """Data and training sizes of a reproduction; ``quick`` is for tests."""

    trajectories: int
    seconds: float
    rate: float
    epochs: int
    static_epochs: int
    eval_seconds: float
    #: Via points as a random walk with short holds (many static poses), or None for
    #: the default via points (uniform poses, 1 s holds, 1.5 s moves).
    static_poses: bool = False

    @staticmethod
    def full(trajectories: int = 16, static_poses: bool = False) -> Budget:
        return Budget(trajectories=trajectories, seconds=25.0, rate=100.0, epochs=300,
                      static_epochs=300, eval_seconds=50.0, static_poses=static_poses)

    @staticmethod
    def quick() -> Budget:
        return Budget(trajectories=5, seconds=6.0, rate=40.0, epochs=3, static_epochs=3,
                      eval_seconds=5.0)


#: Random-walk via points: 0.4 s holds, 0.5 s moves, steps of at most 0.5 rad: about
#: 28 static poses per 25 s trajectory (``sim.MANY_STATIC_POSES``, its one owner).
STATIC_POSE_VIA = sim.MANY_STATIC_POSES


def training_data(name: str, budget: Budget, seed: int = 0) -> Dataset:
    """Simulated training data for a robot: alternating via points and sinusoids."""
    robot = robots.load(name)
    via = STATIC_POSE_VIA if budget.static_poses else {}
    refs = sim.random_trajectories(robot, budget.trajectories, budget.seconds, "mixed", seed,
                                   **via)
    return sim.simulate(robot, refs, budget.seconds, budget.rate, seed=seed)


def write_outputs(out: Path, stem: str, payload: dict[str, Any], rows: list[dict[str, Any]],
                  markdown: str, indent: int | None = 2) -> None:
    """``stem``.json, .csv (one row per entry) and .md, each written atomically;
    ``indent`` None writes the JSON on one line (a payload of long arrays)."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"{stem}.json", json.dumps(payload, indent=indent) + "\n")
    buffer = io.StringIO()
    if rows:
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    atomic_write_text(out / f"{stem}.csv", buffer.getvalue())
    atomic_write_text(out / f"{stem}.md", markdown)
