"""Running a search: child training in warm worker processes, the journal, resume."""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from penndyn._io import atomic_write_text
from penndyn.nas._searchers import make_searcher
from penndyn.nas._space import Architecture, Constraint, Reward, SearchError, SearchSpace

JOURNAL = "journal.jsonl"
SETTINGS = "search.json"


@dataclass(frozen=True)
class ChildBudget:
    """The short, fixed training of every child."""

    epochs: int = 40
    batch_size: int = 512
    learning_rate: float = 3e-3
    patience: int = 15


_DATA_CACHE: dict[str, Any] = {}


def _worker_init() -> None:
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)


def train_child(data_path: str, arch: dict, dof: int, friction_hidden: list[int],
                budget: dict, seed: int, folder: str) -> dict:
    """Train one child (in a worker); returns its validation error (%)."""
    from penndyn.data import Dataset  # noqa: PLC0415
    from penndyn.train import TrainConfig, train  # noqa: PLC0415

    if data_path not in _DATA_CACHE:
        _DATA_CACHE[data_path] = Dataset.load(data_path)
    data = _DATA_CACHE[data_path]
    a = Architecture.from_dict(arch)
    tc = TrainConfig(epochs=budget["epochs"], batch_size=budget["batch_size"],
                     learning_rate=budget["learning_rate"], patience=budget["patience"],
                     seed=seed, threads=1, checkpoint_every=10**6)
    start = time.time()
    result = train(data, a.config(dof, tuple(friction_hidden)), tc, out=folder, alpha=None)
    return {"error_percent": float(result.metrics["validation_error_percent"]),
            "seconds": time.time() - start}


@dataclass
class SearchResult:
    trials: list[dict] = field(default_factory=list)
    best: dict | None = None
    folder: Path | None = None

    def summary(self) -> dict:
        trained = [t for t in self.trials if t["trained"]]
        return {"trials": len(self.trials), "trained": len(trained),
                "over_deadline": sum(t["status"] == "over_deadline" for t in self.trials),
                "failed": sum(t["status"] == "failed" for t in self.trials),
                "cached": sum(t["status"] == "cached" for t in self.trials),
                "best": self.best}


def _append(path: Path, record: dict) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def read_journal(folder: Path) -> list[dict]:
    path = Path(folder) / JOURNAL
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a torn last line (killed mid-write) is dropped; the trial reruns
    return out


def _is_better(trial: dict, best: dict | None) -> bool:
    return trial["status"] in ("ok", "cached") and (
        best is None or trial["error_percent"] < best["error_percent"])


def search(data_path: str | os.PathLike[str], out: str | os.PathLike[str], *,
           constraint: Constraint, space: SearchSpace | None = None, method: str = "rl",
           trials: int = 50, workers: int = 1, seed: int = 0,
           budget: ChildBudget | None = None, reward: Reward | None = None,
           resume: bool = False, progress=None, child_fn=train_child) -> SearchResult:
    """Search ``space`` for the most accurate child meeting ``constraint``.

    Counting rule: every proposal is a trial, including those over the deadline, which
    are known before training (the latency model), get reward -penalty and are not
    trained; a proposal already trained is answered from the journal (status cached)."""
    out = Path(out)
    space = space or SearchSpace()
    budget = budget or ChildBudget()
    if reward is None:
        reward = Reward(use_latency=method != "rl-no-latency")
    if trials < 1 or workers < 1:
        raise SearchError("trials and workers must be >= 1")
    if reward.use_latency:
        constraint.check(space)
    settings = {"method": method, "seed": seed, "space": asdict(space),
                "target": constraint.target, "dof": constraint.dof,
                "deadline_s": constraint.deadline_s, "int8": constraint.int8,
                "budget": asdict(budget), "reward": asdict(reward), "data": str(data_path)}
    if out.exists() and (out / SETTINGS).exists():
        if not resume:
            raise SearchError(f"{out} holds a search; use --resume to continue it or another "
                              "--out")
        saved = json.loads((out / SETTINGS).read_text())
        now = json.loads(json.dumps(settings))
        changed = [k for k in now if k != "data" and saved.get(k) != now[k]]
        if changed:
            raise SearchError(f"--resume with different settings: {changed}")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / SETTINGS, json.dumps(settings, indent=2) + "\n")
    searcher = make_searcher(method, space, seed)
    result = SearchResult(folder=out)
    journal = out / JOURNAL
    seen: dict[Architecture, dict] = {}
    for record in read_journal(out):
        arch = Architecture.from_dict(record)
        searcher.replay(arch, record["reward"])
        result.trials.append(record)
        if record["status"] == "ok":
            seen[arch] = record
        if _is_better(record, result.best):
            result.best = record
    if result.trials:
        # rewrite without a torn tail, so that appends start on a clean line
        atomic_write_text(journal, "".join(json.dumps(r) + "\n" for r in result.trials))
    children = out / "children"
    pool = None
    pending: dict[Any, tuple[int, Architecture, int, float]] = {}
    next_id = len(result.trials)

    def record(trial_id, arch, status, error, latency, seconds=0.0):
        nonlocal pool
        over = latency > constraint.deadline_s
        r = reward(error, over) if status != "failed" else -reward.penalty
        rec = {"trial": trial_id, **arch.to_dict(), "latency_ms": 1e3 * latency,
               "over_deadline": over, "error_percent": error, "reward": r,
               "trained": status == "ok", "status": status, "seconds": seconds,
               "method": method}
        _append(journal, rec)
        searcher.observe(arch, r)
        result.trials.append(rec)
        if status == "ok":
            seen[arch] = rec
        if _is_better(rec, result.best):
            old = result.best
            result.best = rec
            best_dir = out / "best"
            src = children / f"{seen[arch]['trial']:05d}"
            if src.exists():
                tmp = out / ".best.tmp"
                shutil.rmtree(tmp, ignore_errors=True)
                shutil.copytree(src, tmp)
                shutil.rmtree(best_dir, ignore_errors=True)
                tmp.rename(best_dir)
            del old
        if status == "ok":
            shutil.rmtree(children / f"{trial_id:05d}", ignore_errors=True)
        if progress:
            progress(rec, result)

    def submit(trial_id, arch, attempt):
        fut = pool.submit(child_fn, str(data_path), arch.to_dict(), constraint.dof,
                          list(constraint.friction_hidden), asdict(budget), seed + trial_id,
                          str(children / f"{trial_id:05d}"))
        pending[fut] = (trial_id, arch, attempt, constraint.latency(arch))

    try:
        while len(result.trials) < trials:
            while pool is None or (len(pending) < workers
                                   and len(result.trials) + len(pending) < trials):
                if pool is None:
                    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                               initializer=_worker_init)
                    continue
                arch = searcher.propose()
                latency = constraint.latency(arch)
                trial_id = next_id
                next_id += 1
                if reward.use_latency and latency > constraint.deadline_s:
                    record(trial_id, arch, "over_deadline", None, latency)
                elif arch in seen:
                    record(trial_id, arch, "cached", seen[arch]["error_percent"], latency)
                else:
                    submit(trial_id, arch, 0)
                if len(result.trials) >= trials:
                    break
            if not pending:
                continue
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            broken = []
            for fut in done:
                trial_id, arch, attempt, latency = pending.pop(fut)
                try:
                    value = fut.result()
                except BrokenProcessPool:
                    broken.append((trial_id, arch, attempt))
                    continue
                except Exception as exc:  # noqa: BLE001 - a child that fails is a result
                    if attempt == 0:
                        submit(trial_id, arch, 1)
                    else:
                        record(trial_id, arch, "failed", None, latency)
                        result.trials[-1]["error"] = str(exc)[:200]
                    continue
                err = value["error_percent"]
                record(trial_id, arch, "ok" if math.isfinite(err) else "failed", err,
                       latency, value["seconds"])
            if broken:
                # a worker died: every running trial is lost with the pool; retry each once
                for trial_id, arch, attempt, _ in list(pending.values()):
                    broken.append((trial_id, arch, attempt))
                pending.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                           initializer=_worker_init)
                for trial_id, arch, attempt in sorted(broken, key=lambda b: b[0]):
                    if attempt == 0:
                        submit(trial_id, arch, 1)
                    else:
                        record(trial_id, arch, "failed", None, constraint.latency(arch))
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    shutil.rmtree(children, ignore_errors=True)
    return result
