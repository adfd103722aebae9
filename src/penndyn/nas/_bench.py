"""A tabular benchmark: every architecture of a small space trained once, so that search
methods can be compared over many seeds in seconds (NAS-Bench style).

The space: up to 3 hidden layers of {8, 32, 128} and the paper's 7 alphas: all
39 x 7 = 273 architectures are trained (not a sample), each with the same short child
budget on one robot's data; latencies come from the target's fitted latency model.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from penndyn import robots, sim
from penndyn._io import atomic_write_text
from penndyn.nas._run import ChildBudget, _worker_init, train_child
from penndyn.nas._searchers import make_searcher
from penndyn.nas._space import Architecture, Constraint, Reward, SearchSpace

BENCH_SPACE = SearchSpace(widths=(0, 8, 32, 128), max_layers=3)
BENCH_BUDGET = ChildBudget(epochs=80, batch_size=256, patience=20)
DEFAULT_TABLE = Path(__file__).with_name("bench_robot-friction.json")


def build_table(out: str | Path, robot: str = "robot-friction", target: str = "stm32f4",
                deadline_ms: float = 5.0, workers: int = 2, seed: int = 0,
                budget: ChildBudget = BENCH_BUDGET, progress=None) -> dict:
    r = robots.load(robot)
    refs = sim.random_trajectories(r, 8, 10.0, "mixed", seed, hold=0.4, move=0.5, step=0.5)
    data = sim.simulate(r, refs, 10.0, 50.0, seed=seed)
    work = Path(out).parent / f".{Path(out).name}.work"
    work.mkdir(parents=True, exist_ok=True)
    data.save(work / "data.npz")
    constraint = Constraint(target, r.dof, deadline_ms / 1e3, int8=False)
    archs = BENCH_SPACE.architectures()
    entries = []
    start = time.time()
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                             initializer=_worker_init) as pool:
        futures = {pool.submit(train_child, str(work / "data.npz"), a.to_dict(), r.dof,
                               list(constraint.friction_hidden), asdict(budget), seed,
                               str(work / f"child{i}")): a for i, a in enumerate(archs)}
        for fut in as_completed(futures):
            a = futures[fut]
            value = fut.result()
            entries.append({**a.to_dict(), "error_percent": value["error_percent"],
                            "latency_ms": 1e3 * constraint.latency(a),
                            "train_seconds": value["seconds"]})
            if progress:
                progress(len(entries), len(archs), entries[-1])
    entries.sort(key=lambda e: (len(e["hidden"]), e["hidden"], e["alpha"]))
    table = {"robot": robot, "target": target, "deadline_ms": deadline_ms, "int8": False,
             "space": asdict(BENCH_SPACE), "budget": asdict(budget), "seed": seed,
             "samples": len(data.q), "seconds": time.time() - start, "entries": entries}
    atomic_write_text(out, json.dumps(table, indent=1) + "\n")
    import shutil  # noqa: PLC0415

    shutil.rmtree(work, ignore_errors=True)
    return table


def _lookup(table: dict) -> dict[Architecture, dict]:
    return {Architecture.from_dict(e): e for e in table["entries"]}


def compare_methods(table: dict, methods=("rl", "random", "tpe"), seeds: int = 30,
                    tolerance: float = 0.05, max_trials: int | None = None,
                    lam: float = 10.0) -> dict:
    """Trials each method needs to reach the table's best feasible error (within
    ``tolerance``, relative) over ``seeds`` runs: median and interquartile range."""
    space = SearchSpace(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in table["space"].items()})
    lookup = _lookup(table)
    deadline = table["deadline_ms"]
    feasible = [e for e in table["entries"] if e["latency_ms"] <= deadline]
    best = min(e["error_percent"] for e in feasible)
    goal = best * (1 + tolerance)
    n_goal = sum(e["error_percent"] <= goal for e in feasible)
    max_trials = max_trials or 3 * len(table["entries"])
    reward = Reward(lam=lam)
    results = {}
    for method in methods:
        counts = []
        for seed in range(seeds):
            searcher = make_searcher(method, space, seed)
            needed = max_trials + 1
            for trial in range(1, max_trials + 1):
                arch = searcher.propose()
                e = lookup[arch]
                over = e["latency_ms"] > deadline
                searcher.observe(arch, reward(e["error_percent"], over))
                if not over and e["error_percent"] <= goal:
                    needed = trial
                    break
            counts.append(needed)
        c = np.array(counts, float)
        results[method] = {"median": float(np.median(c)), "q25": float(np.percentile(c, 25)),
                           "q75": float(np.percentile(c, 75)),
                           "unsolved": int(np.sum(c > max_trials)), "trials": counts}
    return {"best_error_percent": best, "goal_error_percent": goal, "tolerance": tolerance,
            "architectures": len(table["entries"]), "feasible": len(feasible),
            "at_goal": n_goal, "max_trials": max_trials, "seeds": seeds, "methods": results,
            "random_over_rl": results.get("random", {}).get("median", np.nan)
            / results.get("rl", {}).get("median", np.nan) if "rl" in results else None}
