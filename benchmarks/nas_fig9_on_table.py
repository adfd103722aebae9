"""Fig. 9's measure on a nas-bench table: exact errors, no child noise.

    python benchmarks/nas_fig9_on_table.py TABLE.json [--seeds 30] [--trials 100]
        [--max-trials 300] [--json out.json]

Per seed: random search runs ``--trials`` trials and keeps its best error within the
deadline and the trial that found it; then the RL controller of the same seed runs
until it proposes an architecture within the deadline at or below that error (at most
``--max-trials``; one more when it never does). This is `penndyn reproduce fig8`'s
Fig. 9 comparison (random search's best, trials to reach it) with the table's errors in
place of trained children, so that it shows what the controller does on that measure
by itself. The trial at which one run of random search found its best is conditioned on
the best being among its trials (it is uniform over them); beside it the script reports
random search's exact median trials to reach the same error (``random_search_median``,
with the table's count of architectures at or below it), as `penndyn nas-bench compare`
counts random search for its goal, the table's best error.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from penndyn.nas import Reward, SearchSpace, make_searcher
from penndyn.nas._bench import _lookup, random_search_median


def _search(method: str, space, lookup, deadline_ms: float, seed: int, trials: int,
            goal: float | None = None):
    """With ``goal``: the trials to reach it (``trials + 1`` if never); without: the
    best error within the deadline and the trial that found it."""
    searcher, reward = make_searcher(method, space, seed), Reward()
    best, found = None, None
    for trial in range(1, trials + 1):
        arch = searcher.propose()
        entry = lookup[arch]
        over = entry["latency_ms"] > deadline_ms
        searcher.observe(arch, reward(entry["error_percent"], over))
        if over:
            continue
        if goal is not None and entry["error_percent"] <= goal:
            return trial
        if goal is None and (best is None or entry["error_percent"] < best):
            best, found = entry["error_percent"], trial
    return trials + 1 if goal is not None else (best, found)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--max-trials", type=int, default=300)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    table = json.loads(Path(args.table).read_text())
    space = SearchSpace(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in table["space"].items()})
    lookup, deadline = _lookup(table), float(table["deadline_ms"])
    feasible = [e["error_percent"] for e in table["entries"]
                if e["latency_ms"] <= deadline and e["error_percent"] is not None]
    random_trials, rl_trials, goals = [], [], []
    for seed in range(args.seeds):
        best, found = _search("random", space, lookup, deadline, seed, args.trials)
        goals.append(best)
        random_trials.append(found)
        rl_trials.append(_search("rl", space, lookup, deadline, seed, args.max_trials,
                                 goal=best))
    out = {"table": Path(args.table).name, "seeds": args.seeds, "trials": args.trials,
           "random_search": {"median": float(np.median(random_trials)),
                             "trials": random_trials},
           "rl": {"median": float(np.median(rl_trials)), "trials": rl_trials,
                  "unsolved": int(sum(t > args.max_trials for t in rl_trials))},
           "goals_percent": goals}
    exact = [random_search_median(len(table["entries"]), sum(e <= g for e in feasible))
             for g in goals]
    out["random_exact"] = {"median": float(np.median(exact)), "trials": exact}
    out["random_over_rl"] = out["random_search"]["median"] / out["rl"]["median"]
    out["exact_over_rl"] = out["random_exact"]["median"] / out["rl"]["median"]
    print(f"{out['table']}: random search {out['random_search']['median']:g} trials to "
          f"its best of {args.trials}, RL {out['rl']['median']:g} to reach it "
          f"({out['rl']['unsolved']} of {args.seeds} not within {args.max_trials}): "
          f"{out['random_over_rl']:.2f} times; random search's exact median to that error "
          f"{out['random_exact']['median']:g}: {out['exact_over_rl']:.2f} times")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
