"""Running a search: child training in warm worker processes, the journal, resume."""

from __future__ import annotations

import ctypes
import functools
import json
import math
import os
import shutil
import signal
import sys
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, NamedTuple

from penndyn import _folders
from penndyn._io import append_json_line, atomic_write_text, read_json_lines
from penndyn.nas._fidelity import Calibration, ChildBudget, promoted
from penndyn.nas._searchers import Searcher, StatefulSearcher, make_searcher
from penndyn.nas._space import Architecture, Constraint, Reward, SearchError, SearchSpace
from penndyn.progress import Progress, Task

SUMMARY = "summary.json"
JOURNAL = "journal.jsonl"
SETTINGS = "search.json"
CONTROLLER = "controller.safetensors"
RUNGS = "rungs.jsonl"


#: prctl(2) option: the signal a process gets when its parent dies (Linux).
PR_SET_PDEATHSIG = 1


def _worker_init(parent: int | None = None) -> None:
    """A worker: one torch thread, and (on Linux) killed when its parent dies, so that a
    SIGKILL of the search leaves no worker training on."""
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    if parent is not None and sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:  # the parent died before the line above
            os._exit(1)


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """Spawned worker processes for children: one torch thread each, killed with the
    search (``_worker_init``)."""
    return ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                               initializer=_worker_init, initargs=(os.getpid(),))


@functools.lru_cache(maxsize=2)
def _load_data(path: str, mtime_ns: int, size: int):
    """The data set at ``path`` as it is now (the key holds its time and size, so a file
    written anew is read anew)."""
    from penndyn.data import Dataset  # noqa: PLC0415

    return Dataset.load(path)


def train_child(data_path: str, arch: dict, dof: int, friction_hidden: list[int],
                budget: dict, seed: int, folder: str) -> dict:
    """Train one child (in a worker); returns its validation error (%). ``seed`` draws
    the initial weights, and the data split too unless ``budget`` has a ``split_seed``."""
    from penndyn.train import TrainConfig, train  # noqa: PLC0415

    stat = os.stat(data_path)  # a worker trains many children on one file: read it once
    data = _load_data(data_path, stat.st_mtime_ns, stat.st_size)
    a = Architecture.from_dict(arch)
    tc = TrainConfig(epochs=budget["epochs"], batch_size=budget["batch_size"],
                     learning_rate=budget["learning_rate"], patience=budget["patience"],
                     steps=budget.get("steps"), seed=seed, split_seed=budget.get("split_seed"),
                     threads=1, checkpoint_every=10**6)
    start = time.time()
    # force: a child folder left by a killed run is penndyn's own and is replaced
    result = train(data, a.config(dof, tuple(friction_hidden)), tc, out=folder, alpha=None,
                   force=True)
    return {"error_percent": float(result.metrics["validation_error_percent"]),
            "seconds": time.time() - start}


@dataclass
class SearchResult:
    trials: list[dict] = field(default_factory=list)
    best: dict | None = None
    folder: Path | None = None
    #: Multi-fidelity: steps per rung, trainings per rung, steps spent, the estimate's
    #: accuracy (``_SearchRun.fidelity``); None for a single-fidelity search.
    fidelity: dict | None = None
    #: The best architecture's error over seeds against the gaps between the best
    #: architectures (``_seed_noise``); None when not measured.
    noise: dict | None = None

    def summary(self) -> dict:
        trained = [t for t in self.trials if t["trained"]]
        return {"trials": len(self.trials), "trained": len(trained),
                "full_budget": sum(t["status"] == "ok" for t in self.trials),
                "stopped": sum(t["status"] == "stopped" for t in self.trials),
                "over_deadline": sum(t["status"] == "over_deadline" for t in self.trials),
                "failed": sum(t["status"] == "failed" for t in self.trials),
                "cached": sum(t["status"] == "cached" for t in self.trials),
                "best": self.best, "fidelity": self.fidelity, "noise": self.noise}


def append_line(path: Path, record: dict) -> None:
    """Append one JSON line, flushed and fsynced (``penndyn._io.append_json_line``)."""
    append_json_line(path, record)


def read_journal(folder: Path) -> list[dict]:
    return read_journal_file(Path(folder) / JOURNAL)


def read_journal_file(path: Path) -> list[dict]:
    """The records of a JSON-lines journal. A line that cannot be read (a torn last line
    after a kill, or damage anywhere) is skipped with a warning; the lines after it are
    kept, and the file is never rewritten."""
    records, bad = read_json_lines(path)
    if bad:
        warnings.warn(f"{path}: skipped {len(bad)} unreadable line(s) (line "
                      f"{', '.join(map(str, bad[:5]))}); their trials are run again",
                      RuntimeWarning, stacklevel=2)
    return records


def _save_controller(searcher, out: Path, trials: int) -> None:
    """The controller's state after ``trials`` journaled trials (atomic)."""
    if not isinstance(searcher, StatefulSearcher):
        return
    from safetensors.torch import save  # noqa: PLC0415

    from penndyn._io import atomic_write_bytes  # noqa: PLC0415

    tensors, meta = searcher.state_tensors()
    atomic_write_bytes(out / CONTROLLER, save(tensors, metadata={**meta,
                                                                 "trials": str(trials)}))


def _load_controller(searcher, out: Path, trials: int) -> bool:
    """Restore the saved controller if it is the state after exactly ``trials`` trials
    (else the journal is replayed into a fresh controller: its state is a deterministic
    function of the seed and the trials)."""
    path = out / CONTROLLER
    if not (isinstance(searcher, StatefulSearcher) and path.exists() and trials):
        return False
    from safetensors import safe_open  # noqa: PLC0415

    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
            if meta.get("trials") != str(trials):
                return False
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
        searcher.load_state_tensors(tensors, meta)
    except Exception:  # noqa: BLE001 - a damaged checkpoint: fall back to the replay
        return False
    return True


def _is_better(trial: dict, best: dict | None) -> bool:
    return trial["status"] in ("ok", "cached") and not trial.get("estimated") and (
        best is None or trial["error_percent"] < best["error_percent"])


class Work(NamedTuple):
    """One training a runner does: trial ``trial``'s child at ``rung`` of the budget."""

    trial: int
    arch: Architecture
    latency: float
    rung: int = 0


def _run_local(workers, run: _SearchRun, child_fn, child_args, children) -> None:
    """Spawned worker processes (one torch thread each, reused). A worker that dies takes
    the pool with it: every training running then is retried once, then marked failed."""
    data_path, dof, friction_hidden, seed = child_args
    pool = worker_pool(workers)
    pending: dict[Any, tuple[Work, int]] = {}

    def submit(work: Work, attempt: int) -> None:
        try:
            fut = pool.submit(child_fn, data_path, work.arch.to_dict(), dof, friction_hidden,
                              run.child_budget(work.rung), seed + work.trial,
                              str(children / f"{work.trial:05d}"))
        except BrokenProcessPool as exc:  # a worker died since the last wait: the pool
            fut = Future()  # is rebuilt below, and this trial handled as one that ran
            fut.set_exception(exc)
        pending[fut] = (work, attempt)

    try:
        while True:
            while len(pending) < workers:
                work = run.next_work()
                if work is None:
                    break
                submit(work, 0)
            if not pending:
                return
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            broken = []
            for fut in done:
                work, attempt = pending.pop(fut)
                try:
                    value = fut.result()
                except BrokenProcessPool:
                    broken.append((work, attempt))
                    continue
                except Exception as exc:  # noqa: BLE001 - a child that fails is a result
                    if attempt == 0:
                        submit(work, 1)
                    else:
                        run.finish(work, None, str(exc))
                    continue
                run.finish(work, value)
            if broken:
                broken += list(pending.values())
                pending.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = worker_pool(workers)
                for work, attempt in sorted(broken, key=lambda b: (b[0].trial, b[0].rung)):
                    if attempt == 0:
                        submit(work, 1)
                    else:
                        run.finish(work, None, "the worker process died twice")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


BEST = "best"


def _install_best(out: Path, children: Path, trial_id: int) -> bool:
    """Copy child ``trial_id`` into ``out/best``: built beside it, its manifest (which
    names the trial) written last as the mark that the copy is whole, then swapped in by
    rename. False when the child folder is gone."""
    src = children / f"{trial_id:05d}"
    if not src.is_dir():
        return False
    tmp = _folders.staging_path(out / BEST)
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    _folders.write_manifest(tmp, "model", {"search_trial": trial_id})  # replaces the child's
    _folders.swap_in(tmp, out / BEST)
    return True


def _best_trial(folder: Path) -> int | None:
    manifest = _folders.read_manifest(folder) if folder.is_dir() else None
    if not manifest or manifest.get("status") != "complete":
        return None
    return (manifest.get("settings") or {}).get("search_trial")


def _restore_best(out: Path, children: Path, best: dict | None) -> None:
    """After a kill: finish a swap of best/ that was cut between its renames, drop a
    copy that was cut short, and copy the journal's best child in if best/ lags it."""
    staged = _folders.staging_path(out / BEST)
    _folders.recover(out / BEST, "model", whole=_best_trial(staged) is not None)
    if best is not None and best.get("status") == "ok" \
            and _best_trial(out / BEST) != best["trial"]:
        _install_best(out, children, best["trial"])


def search(data_path: str | os.PathLike[str], out: str | os.PathLike[str], *,
           constraint: Constraint, space: SearchSpace | None = None, method: str = "rl",
           trials: int = 50, workers: int = 1, seed: int = 0,
           budget: ChildBudget | None = None, reward: Reward | None = None,
           resume: bool = False, progress: bool | Progress = False, child_fn=train_child,
           ray_address: str | None = None, force: bool = False,
           noise_seeds: int = 0) -> SearchResult:
    """Search ``space`` for the most accurate child meeting ``constraint``.

    Counting rule: every proposal is a trial, including those over the deadline, which
    are known before training (the latency model), get reward -penalty and are not
    trained. Searchers do not repeat an architecture until the space is exhausted; a
    proposal already trained is answered from the journal (status cached).
    ``ray_address``: run the children on that Ray cluster (the searcher stays here).
    One search per folder at a time (a lock beside it). ``force`` replaces an earlier
    search in ``out`` (only penndyn's, and only by a rename after the new one ended).
    ``progress`` (see ``penndyn.progress``): task ``search``, in trials; ``info`` has the
    trial's journal ``record``, the ``result`` so far and ``best_error_percent``.
    ``noise_seeds``: after the trials, the best architecture trains at the full budget
    with this many more seeds; the summary's ``noise`` sets their spread against the
    gap between the best and the tenth-best architecture (``SearchResult.noise``)."""
    out = Path(out)
    if force and not resume and (out / SETTINGS).exists():  # replaced, after it ended
        written = _folders.writing(out, "search", force=True, resumable=True)
    else:  # new, or continued in place (_open_folder checks the settings)
        written = _folders.writing(out, "search", resumable=True, resume=resume, exists=(
            SearchError(f"{out} holds a search; use --resume to continue it, --force to "
                        "replace it, or another --out")))
    with written as w:
        w.manifest = False  # _search writes the search folder's manifests
        result = _search(data_path, w.path, constraint=constraint, space=space,
                         method=method, trials=trials, workers=workers, seed=seed,
                         budget=budget, reward=reward, resume=resume, progress=progress,
                         child_fn=child_fn, ray_address=ray_address,
                         noise_seeds=noise_seeds)
        if w.replaces:
            result.folder = out
    return result


def _search(data_path, out: Path, *, constraint, space, method, trials, workers, seed,
            budget, reward, resume, progress, child_fn, ray_address,
            noise_seeds=0) -> SearchResult:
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
                "budget": budget.settings(), "reward": asdict(reward), "data": str(data_path),
                "trials": trials, "searcher": make_searcher(method, space, seed).settings(),
                "child_split_seed": seed}
    _open_folder(out, settings, resume)
    searcher, records, restored = _restored_searcher(out, method, space, seed)
    # every child of a search is validated on the same split (the search's seed); its
    # initial weights come from seed + trial: a split per trial would reward the luck of
    # the split (docs/nas.md)
    child_args = (str(data_path), constraint.dof, list(constraint.friction_hidden), seed)
    with Task(progress, "search", trials, "trial") as task:
        run = _SearchRun(out, constraint, reward, method, trials, task, searcher, records,
                         replay=not restored, budget=budget, split_seed=seed)
        if ray_address is not None:
            from penndyn.nas._ray import run_on_ray  # noqa: PLC0415

            run_on_ray(ray_address, run, child_fn, child_args, str(run.children.resolve()))
        else:
            _run_local(workers, run, child_fn, child_args, run.children)
    shutil.rmtree(run.children, ignore_errors=True)
    run.result.fidelity = run.fidelity()
    if noise_seeds and run.result.best is not None:
        run.result.noise = _seed_noise(run, child_fn, child_args, noise_seeds, workers)
    summary = run.result.summary()
    atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2) + "\n")
    plot_search(run.result.trials, out / "search.png", 1e3 * constraint.deadline_s)
    _folders.write_manifest(out, "search", settings)  # complete: every file listed
    return run.result


def _seed_noise(run: _SearchRun, child_fn, child_args, seeds: int, workers: int) -> dict:
    """Train the best architecture ``seeds`` more times at the full budget (other initial
    weights, the same split) in local workers, and compare the spread of its errors with
    the gap between the best and the tenth-best architecture the search trained (at the
    full budget when ten reached it, else with the estimates of the stopped ones)."""
    best = run.result.best
    arch = Architecture.from_dict(best)
    errors = _measured_noise(run.out / SUMMARY, best, seeds)
    if errors is None:
        errors = [best["error_percent"]] + _train_seeds(run, child_fn, child_args, arch,
                                                        seeds, workers)
    full = sorted(t["error_percent"] for t in run.result.trials if t["status"] == "ok")
    ranked, basis = full, "full budget"
    if len(full) < 10:
        ranked = sorted(t["error_percent"] for t in run.result.trials
                        if t["status"] in ("ok", "stopped"))
        basis = "full budget and estimates"
    gap = ranked[9] - ranked[0] if len(ranked) >= 10 else None
    spread = max(errors) - min(errors)
    verdict = ("merit: the spread over seeds is smaller than the gap" if gap is not None
               and spread < gap else "noise: the spread over seeds is not smaller than the "
               "gap" if gap is not None else "n/a (fewer than ten architectures trained)")
    return {"architecture": arch.to_dict(), "errors": errors, "spread": spread,
            "gap_to_tenth": gap, "ranked_on": basis, "verdict": verdict}


def _measured_noise(summary: Path, best: dict, seeds: int) -> list[float] | None:
    """The errors an earlier run of this search measured for the same best child with
    ``seeds`` more seeds (a resumed search that had ended), else None."""
    try:
        noise = json.loads(summary.read_text()).get("noise") or {}
    except (OSError, ValueError):
        return None
    errors = noise.get("errors") or []
    if (noise.get("architecture") == Architecture.from_dict(best).to_dict()
            and len(errors) == seeds + 1 and errors[0] == best["error_percent"]):
        return [float(e) for e in errors]
    return None


def _train_seeds(run: _SearchRun, child_fn, child_args, arch: Architecture, seeds: int,
                 workers: int) -> list[float]:
    """``arch``'s validation errors at the full budget for child seeds 1,000,000 on."""
    data_path, dof, friction_hidden, seed = child_args
    scratch = run.out / "noise"  # penndyn's, inside its own search folder
    with worker_pool(min(workers, seeds)) as pool:
        futures = [pool.submit(child_fn, data_path, arch.to_dict(), dof, friction_hidden,
                               run.child_budget(run.budget.top), seed + 1_000_000 + k,
                               str(scratch / f"{k:02d}")) for k in range(seeds)]
        errors = [float(f.result()["error_percent"]) for f in futures]
    shutil.rmtree(scratch, ignore_errors=True)
    return errors


def _open_folder(out: Path, settings: dict, resume: bool) -> None:
    """Check that ``out`` may hold this search (penndyn's own search folder with the same
    settings on resume, or a new one; anything else is refused, never changed), then mark
    it running and write the settings."""
    _folders.ownership(out, "search", compare=False)  # adds to it; replaces nothing
    if out.exists() and (out / SETTINGS).exists():
        if not resume:
            raise SearchError(f"{out} holds a search; use --resume to continue it, --force "
                              "to replace it, or another --out")
        saved = json.loads((out / SETTINGS).read_text())
        now = json.loads(json.dumps(settings))
        changed = [k for k in now if k not in ("data", "trials") and saved.get(k) != now[k]]
        if changed:
            raise SearchError(f"--resume with different settings: {changed}")
    out.mkdir(parents=True, exist_ok=True)
    _folders.write_manifest(out, "search", status="running")  # until this run ends
    atomic_write_text(out / SETTINGS, json.dumps(settings, indent=2) + "\n")


def _restored_searcher(out: Path, method: str, space: SearchSpace, seed: int
                       ) -> tuple[Searcher, list[dict], bool]:
    """The searcher as the journal left it: its saved state when that is the state after
    exactly the journaled trials, else a fresh one (replayed by the caller)."""
    records = read_journal(out)
    searcher = make_searcher(method, space, seed)
    restored = _load_controller(searcher, out, len(records))
    if not restored:  # a failed load may have changed it: replay into a fresh one
        searcher = make_searcher(method, space, seed)
    return searcher, records, restored


class _SearchRun:
    """One run of a search: the searcher, the journal, the trials so far and the best.

    The runners (``_run_local``, ``run_on_ray``) ask ``next_work()`` for a training (a
    new trial's first rung, or a promoted child's next one), train the child on
    ``child_budget(work.rung)`` and report with ``finish(work, value)``; every trial,
    trained or not, goes through ``record``, which appends it to the journal first. A
    lower rung's result goes to ``rungs.jsonl`` first (a resumed search reuses it).
    """

    def __init__(self, out: Path, constraint: Constraint, reward: Reward, method: str,
                 trials: int, task: Task, searcher: Searcher, records: list[dict],
                 replay: bool, budget: ChildBudget | None = None, split_seed: int = 0):
        """``records``: the journal so far; ``replay``: feed them to ``searcher`` (whose
        saved state could not be restored)."""
        self.out, self.constraint, self.reward, self.method = out, constraint, reward, method
        self.trials, self.task, self.searcher = trials, task, searcher
        self.budget, self.split_seed = budget or ChildBudget(), split_seed
        self.result = SearchResult(folder=out)
        self.journal = out / JOURNAL
        self.rung_journal = out / RUNGS
        self.children = out / "children"
        self.seen: dict[Architecture, dict] = {}
        self.open: set[int] = set()  # proposed trials not journaled yet
        self.promoted: list[Work] = []
        self.at_rung: list[list[float]] = [[] for _ in range(self.budget.rungs)]
        self.history: dict[int, dict[int, float]] = {}
        self.calibration = Calibration(self.budget.rungs)
        for record in records:
            arch = Architecture.from_dict(record)
            if replay:
                self.searcher.replay(arch, record["reward"])
            self._remember(record, arch)
        journaled = {(int(r["trial"]), Architecture.from_dict(r)) for r in records}
        self.rung_cache: dict[tuple[int, Architecture, int], dict] = {}
        for line in read_journal_file(self.rung_journal):
            key = (int(line["trial"]), Architecture.from_dict(line), int(line["rung"]))
            if key[:2] in journaled:
                self._rung_result(key[0], key[2], line["error_percent"])
            else:  # in training when the search stopped: reused, not trained again
                self.rung_cache[key] = line
        for record in records:
            if record.get("status") == "ok" and int(record["trial"]) in self.history:
                self.calibration.add(self.history[int(record["trial"])],
                                     record["error_percent"])
        _restore_best(out, self.children, self.result.best)
        # ids after the largest journaled one: a skipped line never makes two trials
        # share one
        self.next_id = max((int(r.get("trial", -1)) for r in self.result.trials),
                           default=-1) + 1

    def fidelity(self) -> dict | None:
        """What multi-fidelity spent and how well it estimated (None with one rung)."""
        b = self.budget
        if b.rungs == 1:
            return None
        trained = [t for t in self.result.trials if t["trained"]]
        spent = sum(int(t.get("steps") or 0) for t in trained)
        return {"rungs": b.rungs, "eta": b.eta,
                "steps": [b.rung_steps(k) for k in range(b.rungs)],
                "trainings_per_rung": [len(e) for e in self.at_rung[:-1]]
                + [sum(t["status"] == "ok" for t in trained)],
                "child_steps": spent,
                "child_steps_at_full_budget": len(trained) * b.steps,
                "saving": len(trained) * b.steps / spent if spent else None,
                "estimate": self.calibration.quality()}

    def child_budget(self, rung: int) -> dict:
        return {**self.budget.for_rung(rung), "split_seed": self.split_seed}

    def _rung_result(self, trial: int, rung: int, error: float) -> None:
        self.at_rung[rung].append(error)
        self.history.setdefault(trial, {})[rung] = error

    def _remember(self, rec: dict, arch: Architecture) -> bool:
        """Add a trial to the result; True when it is the new best."""
        self.result.trials.append(rec)
        if rec["status"] in ("ok", "stopped"):
            self.seen[arch] = rec
        if _is_better(rec, self.result.best):  # only a fully trained child can be better
            self.result.best = rec
            return True
        return False

    def record(self, trial_id, arch, status, error, latency, seconds=0.0, **extra) -> None:
        over = latency > self.constraint.deadline_s
        r = self.reward(error, over) if status != "failed" else -self.reward.penalty
        rec = {"trial": trial_id, **arch.to_dict(), "latency_ms": 1e3 * latency,
               "over_deadline": over, "error_percent": error, "reward": r,
               "trained": status in ("ok", "stopped"), "status": status, "seconds": seconds,
               "method": self.method, **extra}
        append_line(self.journal, rec)
        self.open.discard(trial_id)
        self.searcher.observe(arch, r)
        best = self._remember(rec, arch)
        _save_controller(self.searcher, self.out, len(self.result.trials))
        if best:
            _install_best(self.out, self.children, trial_id)
        if status in ("ok", "stopped"):
            shutil.rmtree(self.children / f"{trial_id:05d}", ignore_errors=True)
        leader = self.result.best
        self.task.step(len(self.result.trials), record=rec, result=self.result,
                       best_error_percent=None if leader is None else leader["error_percent"])

    def next_work(self) -> Work | None:
        """The next training: a promoted child's next rung first, else the next proposal
        that needs training (recording over-deadline and repeated proposals on the way,
        and finishing rungs a stopped search had trained already); None when there is
        none now."""
        while True:
            if self.promoted:
                work = self.promoted.pop(0)
            elif len(self.result.trials) + len(self.open) < self.trials:
                work = self._propose()
                if work is None:
                    continue
            else:
                return None
            cached = self.rung_cache.pop((work.trial, work.arch, work.rung), None)
            if cached is None:
                return work
            self.finish(work, {"error_percent": cached["error_percent"],
                               "seconds": cached.get("seconds", 0.0)}, cached=cached)

    def _propose(self) -> Work | None:
        arch = self.searcher.propose()
        latency = self.constraint.latency(arch)
        trial_id = self.next_id
        self.next_id += 1
        if self.reward.use_latency and latency > self.constraint.deadline_s:
            self.record(trial_id, arch, "over_deadline", None, latency)
        elif arch in self.seen:
            seen = self.seen[arch]
            self.record(trial_id, arch, "cached", seen["error_percent"], latency,
                        **({"estimated": True} if seen.get("estimated") else {}))
        else:
            self.open.add(trial_id)
            return Work(trial_id, arch, latency, 0)
        return None

    def finish(self, work, value=None, error=None, cached: dict | None = None) -> None:
        """The result of one training (``value``: the child function's dict, None when it
        failed with ``error``)."""
        err = None if value is None else float(value["error_percent"])
        steps = self.budget.rung_steps(work.rung) or 0
        if err is None or not math.isfinite(err):
            self.record(work.trial, work.arch, "failed", None, work.latency)
            self.result.trials[-1]["error"] = (error or "non-finite error")[:200]
            return
        if work.rung < self.budget.top:
            self._rung_result(work.trial, work.rung, err)
            if cached is None:
                up = promoted(self.at_rung[work.rung], err, self.budget.eta)
                append_line(self.rung_journal, {
                    "trial": work.trial, **work.arch.to_dict(), "rung": work.rung,
                    "steps": steps, "error_percent": err, "promoted": up,
                    "seconds": value["seconds"]})
            else:
                up = bool(cached["promoted"])
            if up:
                self.promoted.append(work._replace(rung=work.rung + 1))
                return
            spent = sum(self.budget.rung_steps(k) or 0 for k in range(work.rung + 1))
            self.record(work.trial, work.arch, "stopped",
                        self.calibration.estimate(work.rung, err), work.latency,
                        value["seconds"], estimated=True, rung=work.rung,
                        rung_error_percent=err, steps=spent)
            return
        self.calibration.add(self.history.pop(work.trial, {}), err)
        spent = sum(self.budget.rung_steps(k) or 0 for k in range(work.rung + 1))
        extra = {"rung": work.rung, "steps": spent} if self.budget.steps is not None else {}
        self.record(work.trial, work.arch, "ok", err, work.latency, value["seconds"],
                    **extra)


def plot_search(trials: list[dict], path: Path, deadline_ms: float) -> None:
    """Error against latency of every trial with an error, and the error by trial (PNG)."""
    from penndyn._plotting import pyplot, save_png  # noqa: PLC0415

    done = [t for t in trials if t["error_percent"] is not None]
    if not done:
        return
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.scatter([t["latency_ms"] for t in done], [t["error_percent"] for t in done], s=12)
    a.axvline(deadline_ms, color="r", ls="--", label="deadline")
    a.set_xlabel("latency (ms)")
    a.set_ylabel("validation error (%)")
    a.set_yscale("log")
    a.legend()
    b.plot([t["trial"] for t in done], [t["error_percent"] for t in done], ".", label="error %")
    b.set_yscale("log")
    b.set_xlabel("trial")
    b.set_ylabel("validation error (%)")
    fig.tight_layout()
    save_png(fig, path)
