"""Choose the RL controller's hyperparameters on one tabular benchmark (the tuning
table) and report them on another (the evaluation table), so that the comparison in
`penndyn nas-bench compare` is not tuned on its own table.

    python benchmarks/nas_tune.py TUNING_TABLE.json [--eval TABLE.json] --json out.json
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

from penndyn.nas import _searchers, compare_methods
from penndyn.nas._searchers import RLController

# The grid of the settings in use (chosen on the robot-5dof table of 3 trainings per
# architecture, with searchers that do not repeat); earlier grids went down to 0.001.
GRID = {"learning_rate": (0.005, 0.01, 0.02, 0.05), "entropy_weight": (0.03, 0.1, 0.3),
        "baseline_decay": (0.95,), "normalize": (False, True)}


def with_settings(settings: dict):
    class Tuned(RLController):
        def __init__(self, space, seed=0):
            super().__init__(space, seed=seed, **settings)
    return Tuned


def median_trials(table: dict, settings: dict, seeds: int) -> dict:
    _searchers.METHODS["rl"] = with_settings(settings)
    try:
        return compare_methods(table, ("rl",), seeds=seeds)["methods"]["rl"]
    finally:
        _searchers.METHODS["rl"] = RLController


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("tuning", type=Path)
    parser.add_argument("--eval", type=Path)
    parser.add_argument("--seeds", type=int, default=15)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    tuning = json.loads(args.tuning.read_text())
    rows = []
    for values in itertools.product(*GRID.values()):
        settings = dict(zip(GRID, values, strict=True))
        r = median_trials(tuning, settings, args.seeds)
        rows.append({**settings, "median": r["median"], "q75": r["q75"],
                     "unsolved": r["unsolved"]})
        print(settings, r["median"], r["q75"], r["unsolved"], flush=True)
    best = min(rows, key=lambda r: (r["unsolved"], r["median"], r["q75"]))
    out = {"tuning_table": str(args.tuning), "grid": GRID, "rows": rows, "best": best}
    print("best on the tuning table:", best)
    if args.eval:
        settings = {k: best[k] for k in GRID}
        table = json.loads(args.eval.read_text())
        _searchers.METHODS["rl"] = with_settings(settings)
        out["evaluation"] = compare_methods(table, ("rl", "random", "tpe"), seeds=30)
        _searchers.METHODS["rl"] = RLController
        e = out["evaluation"]["methods"]
        print("on the evaluation table:", {m: e[m]["median"] for m in e})
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
