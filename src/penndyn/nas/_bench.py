"""A tabular benchmark: every architecture of a space trained once, so that search
methods can be compared over many seeds in seconds (NAS-Bench style).

The default table, ``bench_robot-f-paper4.json``, is the search space itself: up to 4
hidden layers of {8, 16, 32, 64, 128} and the paper's 7 alphas, 5460 architectures; the
5222 within the deadline are trained once each (not a sample) with the same short child
budget on one robot's data; latencies come from the target's fitted latency model.
Any other space can be built (``space``): the reduced tables (up to 3 layers of
{8, 32, 128}: 273 architectures, each trained 3 times) and ``bench_robot-f-paper.json``
(the paper's widths up to 3 layers, 1085 architectures) ship too.

Architectures over the deadline are not trained unless asked (``train_over_deadline``):
a search never trains them, so their entries hold ``error_percent: null``. A larger
space can reuse the runs of a table built with the same settings (``reuse``).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from concurrent.futures import as_completed
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from penndyn import _folders, robots, sim
from penndyn._checks import output_file
from penndyn._io import atomic_write_text, read_json
from penndyn.data import Dataset
from penndyn.errors import PenndynError
from penndyn.nas._run import (
    ChildBudget,
    append_line,
    read_journal_file,
    train_child,
    worker_pool,
)
from penndyn.nas._searchers import make_searcher
from penndyn.nas._space import Architecture, Constraint, Reward, SearchError, SearchSpace
from penndyn.progress import Progress, Task

BENCH_SPACE = SearchSpace()  # the search space: the paper's widths, depths and alphas
#: The shipped tables' children: 80 epochs (single fidelity, as before steps existed).
BENCH_BUDGET = ChildBudget(epochs=80, batch_size=256, learning_rate=3e-3, patience=20,
                           steps=None, rungs=1)
#: Trajectories of 10 s at 50 Hz the children learn (the shipped tables: 8, 4000 samples).
BENCH_TRAJECTORIES = 8
BENCH_REPEATS = 1
BENCH_ROBOT = "robot-f"
DEFAULT_TABLE = Path(__file__).with_name("bench_robot-f-paper4.json")


#: What a nas-bench table holds at its top level, with the types (see ``read_json``).
TABLE_KEYS = {"space": dict, "entries": list, "deadline_ms": (int, float), "target": str}


def _check_table_file(out: Path) -> None:
    """Before a build: ``out`` is new or a nas-bench table (which the build replaces);
    a folder, or a file penndyn did not write, is refused unchanged."""
    try:
        output_file(out)
        if out.exists():
            read_json(out, "a nas-bench table", TABLE_KEYS)
    except PenndynError as exc:
        raise SearchError(f"{exc}; penndyn replaces only a table it wrote: choose "
                          "another --out") from None


def build_table(out: str | Path, robot: str = BENCH_ROBOT, target: str = "stm32f4",
                deadline_ms: float = 5.0, workers: int = 2, seed: int = 0,
                budget: ChildBudget = BENCH_BUDGET, repeats: int = BENCH_REPEATS,
                progress: bool | Progress = False, space: SearchSpace = BENCH_SPACE,
                child_fn=train_child, reuse: dict | None = None,
                train_over_deadline: bool = False,
                trajectories: int = BENCH_TRAJECTORIES) -> dict:
    """Train every architecture of ``space`` within the deadline ``repeats`` times (child
    seeds ``seed`` .. ``seed + repeats - 1``, one data set) and write the table to ``out``.

    An entry's ``error_percent`` is the mean over the repeats (``error_runs`` holds each),
    so that the table ranks architectures rather than lucky initialisations; entries over
    the deadline hold ``None`` (``trained: false``) unless ``train_over_deadline``.
    Finished runs go to a journal beside ``out``: a build killed midway resumes where it
    stopped. ``reuse``: a table built with the same robot, target, deadline, seed, child
    budget, alphas and repeats (any widths and depth); its runs of architectures in
    ``space`` are taken, not trained again (the runs are deterministic).
    ``progress`` (see ``penndyn.progress``): task ``nas-bench build``, in trainings;
    ``info`` has the run's ``record`` (architecture, repeat, error_percent).
    ``budget`` must train every child to its full budget (one rung: a table holds the
    error each architecture reaches); ``trajectories``: of 10 s at 50 Hz.
    """
    if repeats < 1 or workers < 1 or trajectories < 1:
        raise SearchError("repeats, workers and trajectories must be >= 1")
    if budget.rungs != 1:
        raise SearchError("a table trains every child to the full budget: give a budget "
                          "of one rung")
    _check_table_file(Path(out))
    r = robots.load(robot)
    settings = {"robot": robot, "target": target, "deadline_ms": deadline_ms, "seed": seed,
                "budget": budget.settings(), "space": asdict(space),
                "train_over_deadline": train_over_deadline}
    if trajectories != BENCH_TRAJECTORIES:  # the shipped tables do not record it
        settings["data"] = {"trajectories": trajectories, "seconds": 10.0, "rate_hz": 50.0}
    settings = json.loads(json.dumps(settings))  # as it reads back
    work = _open_build(Path(out), settings, r, seed, trajectories)
    data_path = work / "data.npz"
    samples = len(Dataset.load(data_path).q)
    constraint = Constraint(target, r.dof, deadline_ms / 1e3, int8=False)
    archs = space.architectures()
    latency = {a: constraint.latency(a) for a in archs}
    trained = {a for a in archs if train_over_deadline or latency[a] <= deadline_ms / 1e3}
    journal = work / "runs.jsonl"
    done: dict[tuple[Architecture, int], dict] = {}
    for record in read_journal_file(journal):
        done[(Architecture.from_dict(record), record["repeat"])] = record
    if reuse is not None:
        for record in _reusable_runs(reuse, settings, repeats, trained):
            key = (Architecture.from_dict(record), record["repeat"])
            if key not in done:
                append_line(journal, record)
                done[key] = record
    todo = [(a, k) for k in range(repeats) for a in archs
            if a in trained and (a, k) not in done]
    # wall time of a resumed build: the journaled runs' training time over the workers
    start = time.time() - sum(rec["train_seconds"] for rec in done.values()) / workers
    with Task(progress, "nas-bench build", len(trained) * repeats, "training") as task:
        _train_runs(todo, done, journal, work, data_path, r.dof, constraint, budget, seed,
                    workers, child_fn, task)
    entries = _entries(archs, trained, done, repeats, latency)
    reused = sum(bool(run.get("reused")) for run in done.values())
    table = {**settings, "int8": False, "repeats": repeats, "reused_runs": reused,
             "samples": samples, "seconds": time.time() - start, "entries": entries}
    atomic_write_text(out, json.dumps(table, indent=1) + "\n")
    shutil.rmtree(work, ignore_errors=True)
    return table


def _entries(archs, trained, done, repeats: int, latency) -> list[dict]:
    """One table entry per architecture: the mean error of its runs (None when it was
    not trained), the runs' errors, latency (ms) and training time (s)."""
    entries = []
    for a in archs:
        runs = [done[(a, k)] for k in range(repeats)] if a in trained else []
        errors = [run["error_percent"] for run in runs]
        entries.append({**a.to_dict(), "error_percent": float(np.mean(errors)) if runs else None,
                        "error_runs": errors, "latency_ms": 1e3 * latency[a],
                        "train_seconds": float(sum(run["train_seconds"] for run in runs)),
                        "trained": bool(runs)})
    entries.sort(key=lambda e: (len(e["hidden"]), e["hidden"], e["alpha"]))
    return entries


def _trials_to_goal(searcher, lookup, deadline: float, goal: float, reward: Reward,
                    max_trials: int) -> int:
    """The trials ``searcher`` takes to propose an architecture within ``deadline`` (ms)
    whose table error is at most ``goal`` (%); ``max_trials + 1`` if it never does."""
    for trial in range(1, max_trials + 1):
        arch = searcher.propose()
        e = lookup[arch]
        over = e["latency_ms"] > deadline
        searcher.observe(arch, reward(e["error_percent"], over))
        if not over and e["error_percent"] <= goal:
            return trial
    return max_trials + 1


def _open_build(out: Path, settings: dict, robot, seed: int, trajectories: int) -> Path:
    """The build's work folder beside ``out`` (penndyn's unfinished build with the same
    settings, or new), holding the settings and the data set the children train on."""
    work = out.parent / f".{out.name}.work"
    _folders.ownership(work, "table-build")  # an unfinished build of penndyn's, or new
    work.mkdir(parents=True, exist_ok=True)
    if _folders.read_manifest(work) is None:
        _folders.write_manifest(work, "table-build", status="running")
    settings_path = work / "settings.json"
    if settings_path.exists() and json.loads(settings_path.read_text()) != settings:
        raise SearchError(f"{work} holds an unfinished build with other settings; remove it "
                          "or build to another file")
    atomic_write_text(settings_path, json.dumps(settings) + "\n")
    data_path = work / "data.npz"
    if not data_path.exists():
        refs = sim.random_trajectories(robot, trajectories, 10.0, "mixed", seed,
                                       **sim.MANY_STATIC_POSES)
        sim.simulate(robot, refs, 10.0, 50.0, seed=seed).save(data_path)
    return work


def _train_runs(todo, done, journal, work, data_path, dof, constraint, budget, seed,
                workers, child_fn, task: Task) -> None:
    """Train the (architecture, repeat) pairs of ``todo`` on ``workers`` processes; each
    finished run goes to the journal and ``done`` as it comes."""
    with worker_pool(workers) as pool:
        futures = {pool.submit(child_fn, str(data_path), a.to_dict(), dof,
                               list(constraint.friction_hidden), budget.settings(), seed + k,
                               str(work / f"child{i}")): (a, k)
                   for i, (a, k) in enumerate(todo)}
        for fut in as_completed(futures):
            a, k = futures[fut]
            value = fut.result()
            record = {**a.to_dict(), "repeat": k, "error_percent": value["error_percent"],
                      "train_seconds": value["seconds"]}
            append_line(journal, record)
            done[(a, k)] = record
            task.step(len(done), record=record)


def _reusable_runs(table: dict, settings: dict, repeats: int,
                   wanted: set[Architecture]) -> list[dict]:
    """The runs of ``table`` that a build with ``settings`` would make itself."""
    keys = ("robot", "target", "deadline_ms", "seed", "budget", "data")
    differ = [k for k in keys if table.get(k) != settings.get(k)]
    if table.get("space", {}).get("alphas") != settings["space"]["alphas"]:
        differ.append("alphas")
    if table.get("repeats", 1) != repeats:
        differ.append("repeats")
    if differ:
        raise SearchError(f"cannot reuse a table built with other {', '.join(differ)}")
    runs = []
    for e in table["entries"]:
        a = Architecture.from_dict(e)
        if a not in wanted or not e.get("error_runs"):
            continue
        seconds = e["train_seconds"] / len(e["error_runs"])
        runs += [{**a.to_dict(), "repeat": k, "error_percent": err, "train_seconds": seconds,
                  "reused": True} for k, err in enumerate(e["error_runs"])]
    return runs


def _lookup(table: dict) -> dict[Architecture, dict]:
    return {Architecture.from_dict(e): e for e in table["entries"]}


def random_search_median(architectures: int, at_goal: int) -> int:
    """The exact median number of trials uniform random search without replacement needs
    to draw one of ``at_goal`` goal architectures out of ``architectures``: the smallest t
    with P(T <= t) = 1 - C(N - t, k) / C(N, k) >= 1/2."""
    n, k = architectures, at_goal
    if not 1 <= k <= n:
        raise ValueError(f"need 1 <= at_goal <= architectures, got {k} of {n}")
    total = math.comb(n, k)
    return next(t for t in range(1, n + 1) if 2 * math.comb(n - t, k) <= total)


def compare_methods(table: dict, methods=("rl", "random", "tpe"), seeds: int = 30,
                    tolerance: float = 0.05, max_trials: int | None = None,
                    lam: float = 10.0, seed_offset: int = 0,
                    progress: bool | Progress = False, threads: int = 1) -> dict:
    """Trials each method needs to reach the table's best feasible error (within
    ``tolerance``, relative) over ``seeds`` runs (seeds ``seed_offset`` onwards): median
    and interquartile range. ``random_exact_median`` is random search's median without
    sampling noise (:func:`random_search_median`). ``progress`` (see
    ``penndyn.progress``): one task per method, ``compare METHOD``, in runs (seeds);
    ``info`` has the run's ``trials``. The controllers' tensors are tiny: they run on
    ``threads`` torch threads (more oversubscribe a busy machine), the caller's count
    restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _compare_methods(table, methods, seeds, tolerance, max_trials, lam,
                                seed_offset, progress)
    finally:
        torch.set_num_threads(previous)


def _compare_methods(table, methods, seeds, tolerance, max_trials, lam, seed_offset,
                     progress) -> dict:
    if seeds < 1:
        raise SearchError(f"seeds must be >= 1, got {seeds}")
    if not tolerance >= 0:
        raise SearchError(f"tolerance must be >= 0 (relative to the best error), got "
                          f"{tolerance}")
    if max_trials is not None and max_trials < 1:
        raise SearchError(f"max_trials must be >= 1, got {max_trials}")
    try:  # a table from a file: every field it needs, or one line saying which is off
        space = SearchSpace(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in table["space"].items()})
        lookup = _lookup(table)
        deadline = float(table["deadline_ms"])
        feasible = [e for e in table["entries"] if float(e["latency_ms"]) <= deadline]
        errors = [float(e["error_percent"]) for e in feasible]  # None over the deadline
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise SearchError(f"not a nas-bench table: a field is missing or mistyped ({exc!r})"
                          ) from None
    if not feasible or not all(math.isfinite(v) for v in errors):
        raise SearchError("the table has no architecture within its deadline, or one within "
                          "it whose error is not a finite number")
    best = min(e["error_percent"] for e in feasible)
    goal = best * (1 + tolerance)
    n_goal = sum(e["error_percent"] <= goal for e in feasible)
    max_trials = max_trials or 3 * len(table["entries"])
    reward = Reward(lam=lam)
    results = {}
    for method in methods:
        counts = []
        with Task(progress, f"compare {method}", seeds, "run") as task:
            for seed in range(seed_offset, seed_offset + seeds):
                searcher = make_searcher(method, space, seed)
                counts.append(_trials_to_goal(searcher, lookup, deadline, goal, reward,
                                              max_trials))
                task.step(len(counts), trials=counts[-1])
        c = np.array(counts, float)
        results[method] = {"median": float(np.median(c)), "q25": float(np.percentile(c, 25)),
                           "q75": float(np.percentile(c, 75)),
                           "unsolved": int(np.sum(c > max_trials)), "trials": counts}
    return {"best_error_percent": best, "goal_error_percent": goal, "tolerance": tolerance,
            "architectures": len(table["entries"]), "feasible": len(feasible),
            "at_goal": n_goal, "max_trials": max_trials, "seeds": seeds,
            "seed_offset": seed_offset, "methods": results,
            "random_exact_median": random_search_median(len(table["entries"]), n_goal),
            "random_over_rl": results["random"]["median"] / results["rl"]["median"]
            if "rl" in results and "random" in results else None}
