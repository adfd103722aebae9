"""Choose the RL controller's settings on tuning tables and report them on held-out ones,
so that `penndyn nas-bench compare` is not tuned on the tables it reports.

    python benchmarks/nas_tune.py TUNING.json [TUNING2.json ...] [--eval HELD_OUT.json ...]
        [--seeds 30] [--confirm 4] [--confirm-seeds 60] --json out.json

Every setting of the grid runs on every tuning table (seeds 0..seeds-1) and is scored by
the geometric mean, over the tables, of random search's exact median trials divided by
the controller's median (ties: the larger smallest ratio). The best ``--confirm``
settings run again on other seeds (1000 onwards) and the best there is picked, so that
the pick is not the luckiest of many noisy medians. A setting qualifies only if it also
learns: rewarded by closeness to one architecture of a small space for 300 trials (as in
tests/test_nas.py), the policy's mean probability of that architecture over 6 seeds must
reach 0.5; a setting that commits too fast settles on a wrong architecture there (at
learning rate 0.1, 4 of 6 seeds end below 0.02), which the trials-to-first-hit count
does not see. The held-out tables then get the full comparison (controller, random
search, TPE; 30 seeds).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from pathlib import Path

import torch

from penndyn.nas import Architecture, SearchSpace, _searchers, compare_methods
from penndyn.nas._searchers import RLController

GRID = {"alpha_first": (True,), "learning_rate": (0.05,),
        "entropy_weight": (0.03, 0.1), "baseline_decay": (0.8, 0.95),
        "incumbent_weight": (0.0, 3.0, 10.0, 30.0)}


def with_settings(settings: dict):
    class Tuned(RLController):
        def __init__(self, space, seed=0):
            super().__init__(space, seed=seed, **settings)
    return Tuned


def learns(settings: dict, seeds: int = 6, trials: int = 300) -> float:
    """Mean probability, over ``seeds``, of the rewarded architecture after ``trials``
    with reward 100 - 30 x (decisions that differ from it)."""
    space = SearchSpace(widths=(0, 8, 16, 32), max_layers=2, alphas=(1.0, 10.0, 100.0))
    code = space.encode(Architecture((16, 8), 10.0))
    p = []
    for seed in range(seeds):
        rl = RLController(space, seed=seed, **settings)
        for _ in range(trials):
            a = rl.propose()
            rl.observe(a, 100.0 - 30 * sum(x != y for x, y in zip(space.encode(a), code,
                                                                   strict=True)))
        with torch.no_grad():
            p.append(float(rl._run(code)[1].exp()))
    return sum(p) / len(p)


def score(tables: dict[str, dict], settings: dict, seeds: int, seed_offset: int = 0) -> dict:
    """The controller's median trials per table, and the geometric mean and the smallest
    of random search's exact median over it."""
    _searchers.METHODS["rl"] = with_settings(settings)
    try:
        medians, ratios = {}, {}
        for name, table in tables.items():
            r = compare_methods(table, ("rl",), seeds=seeds, seed_offset=seed_offset)
            medians[name] = r["methods"]["rl"]["median"]
            ratios[name] = r["random_exact_median"] / medians[name]
    finally:
        _searchers.METHODS["rl"] = RLController
    geo = math.exp(sum(math.log(x) for x in ratios.values()) / len(ratios))
    return {"medians": medians, "ratios": ratios, "geomean": geo, "min": min(ratios.values())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tuning", type=Path, nargs="+")
    parser.add_argument("--eval", type=Path, nargs="*", default=[])
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--confirm", type=int, default=4)
    parser.add_argument("--confirm-seeds", type=int, default=60)
    parser.add_argument("--grid", type=json.loads, default=GRID, metavar="JSON",
                        help="the settings to try, {name: [values]} (default: GRID)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)  # tiny tensors; more threads oversubscribe a busy machine
    tuning = {p.stem: json.loads(p.read_text()) for p in args.tuning}
    rows = []
    for values in itertools.product(*args.grid.values()):
        settings = dict(zip(args.grid, values, strict=True))
        r = score(tuning, settings, args.seeds)
        rows.append({"settings": settings, **r})
        print(settings, {k: round(v, 2) for k, v in r["ratios"].items()},
              f"geomean {r['geomean']:.2f}", flush=True)
    rows.sort(key=lambda r: (-r["geomean"], -r["min"]))
    confirmed = []
    for row in rows:
        if len(confirmed) == args.confirm:
            break
        row["learns"] = learns(row["settings"])
        if row["learns"] < 0.5:
            print("does not learn", row["settings"], f"p = {row['learns']:.2f}", flush=True)
            continue
        r = score(tuning, row["settings"], args.confirm_seeds, seed_offset=1000)
        confirmed.append({"settings": row["settings"], "learns": row["learns"], **r})
        print("confirm", row["settings"], f"geomean {r['geomean']:.2f} (was "
              f"{row['geomean']:.2f}), learns p = {row['learns']:.2f}", flush=True)
    best = max(confirmed, key=lambda r: (r["geomean"], r["min"]))
    print("picked:", best["settings"], f"geomean {best['geomean']:.2f} on other seeds")
    out = {"tuning_tables": [str(p) for p in args.tuning], "grid": args.grid, "seeds": args.seeds,
           "rows": rows, "confirmed": confirmed, "best": best, "evaluation": {}}
    _searchers.METHODS["rl"] = with_settings(best["settings"])
    try:
        for path in args.eval:
            e = compare_methods(json.loads(path.read_text()), ("rl", "random", "tpe"),
                                seeds=30)
            out["evaluation"][str(path)] = e
            m = e["methods"]
            print(f"held out {path.name}: rl {m['rl']['median']}, random "
                  f"{m['random']['median']} (exact {e['random_exact_median']}), tpe "
                  f"{m['tpe']['median']}", flush=True)
    finally:
        _searchers.METHODS["rl"] = RLController
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
