"""Figs. 8 and 9 of the paper: architecture-search traces for a 3-DoF robot on the
STM32F4 (float32 latency model, 5 ms deadline; ``target`` and ``int8`` choose another
board or the int8 build's latency): random search, the baseline NAS (the
controller without the latency term) and NAS with the latency constraint. Fig. 8: error
against latency per trial; Fig. 9: error, latency and alpha against trial number. The
three searches share the child training, seeds and trial budget; their journals make the
reproduction resumable (a second call reuses them).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from penndyn import sim
from penndyn._plotting import pyplot, save_png
from penndyn.embedded import load_latency_models
from penndyn.nas import ChildBudget, Constraint, SearchError, SearchSpace, read_journal, search
from penndyn.nas._run import RUNGS, read_journal_file
from penndyn.reproduce._common import write_outputs
from penndyn.robots import load

ROBOT = "robot-friction"
TARGET = "stm32f4"
DEADLINE_MS = 5.0
METHODS = {"random search": "random", "baseline NAS": "rl-no-latency",
           "NAS with 5 ms constraint": "rl"}
PAPER = {"latency_ms": (8.58, 4.98), "error_percent": (2.37, 0.56)}


#: The searches of Fig. 9's comparison: seeds 0 .. SEEDS - 1 (seed 0 is Fig. 8's).
SEEDS = 5
#: The children: ``penndyn search``'s default budget, 2000 steps at the full budget by
#: successive halving over 3 rungs of eta 3 (222, 667, 2000 steps; docs/nas.md).
BUDGET = ChildBudget()
#: The data the children learn: 40 trajectories of 10 s at 50 Hz (20,000 samples).
DATA = (40, 10.0, 50.0)
FIG8_ERROR_BAR = 1.0
FIG9_RATIO_BAR = 3.0


def reproduce_fig8(out: Path, quick: bool = False, seed: int = 0, workers: int = 2,
                   progress: bool = False, seeds: int | None = None, target: str = TARGET,
                   int8: bool = False) -> dict:
    """Run random search, the baseline NAS and NAS with the constraint, 100 trials each,
    for ``seeds`` search seeds (from ``seed``), and write fig8.{md,json,csv,png} and
    fig9.png. The deadline is on ``target`` (a board of ``penndyn.embedded``), with the
    float32 build's latency or, with ``int8``, the int8 build's (the children's error is
    of the float model either way). Resumable: each search keeps its journal under
    searches/seed-K/."""
    start = time.time()
    robot = load(ROBOT)
    constraint = Constraint(target, robot.dof, DEADLINE_MS / 1e3, int8=int8)
    if constraint.latency_model is None:  # before anything is written
        raise SearchError(f"no latency model of {target}{' int8' if int8 else ''}; boards "
                          f"with one: {', '.join(sorted({t for t, _ in load_latency_models()}))}")
    trials = 6 if quick else 100
    seeds = seeds or (1 if quick else SEEDS)
    budget = ChildBudget(steps=9, rungs=2, eta=3, batch_size=64) if quick else BUDGET
    data_path = out / "data.npz"
    if not data_path.exists():
        count, seconds, rate = (3, 6.0, 40.0) if quick else DATA
        refs = sim.random_trajectories(robot, count, seconds, "mixed", seed,
                                       **sim.MANY_STATIC_POSES)
        sim.simulate(robot, refs, seconds, rate, seed=seed).save(data_path)
    space = SearchSpace() if not quick else SearchSpace(widths=(0, 8, 128), max_layers=3,
                                                        alphas=(1.0, 10.0))
    by_seed: dict[int, dict[str, list[dict]]] = {}
    noise = fidelity = None
    for k in range(seed, seed + seeds):
        runs = by_seed[k] = {}
        for label, method in METHODS.items():
            folder = out / "searches" / f"seed-{k}" / method
            say = _trial_printer(f"seed {k}: {label}", trials) if progress else False
            result = search(data_path, folder, constraint=constraint, space=space,
                            method=method, trials=trials, workers=workers, seed=k,
                            budget=budget, resume=folder.exists(), progress=say,
                            noise_seeds=2 if (k == seed and method == "rl") else 0)
            runs[label] = read_journal(folder)
            if k == seed and method == "rl":
                noise, fidelity = result.noise, result.fidelity
    runs = by_seed[seed]
    summary = {label: _summary(journal) for label, journal in runs.items()}
    base = summary["baseline NAS"]
    nas = summary["NAS with 5 ms constraint"]
    fig9 = _fig9(by_seed)
    bars = _bars(summary, fig9)
    payload = {
        "robot": ROBOT, "target": target, "int8_latency": int8, "deadline_ms": DEADLINE_MS,
        "trials": trials,
        "budget": budget.settings(), "space": {"widths": space.widths,
                                               "max_layers": space.max_layers,
                                               "alphas": space.alphas},
        "data": {"trajectories": DATA[0], "seconds": DATA[1], "rate_hz": DATA[2]}
        if not quick else "quick",
        "seeds": list(by_seed), "summary": summary,
        "summary_by_seed": {str(k): {label: _summary(j) for label, j in r.items()}
                            for k, r in by_seed.items()},
        "fig9": fig9, "bars": bars, "noise": noise, "fidelity": fidelity,
        "constraint_buys": {"baseline_best_latency_ms": base["best"]["latency_ms"]
                            if base["best"] else None,
                            "constrained_best_latency_ms": nas["best_feasible"]["latency_ms"]
                            if nas["best_feasible"] else None},
        "paper": PAPER, "quick": quick, "seconds": time.time() - start,
        "child_seconds": _child_seconds(out / "searches"), "workers": workers,
        "counting_rule": "every proposal is a trial; over-deadline proposals are not "
                         "trained (reward -penalty, 100 lambda by default); no searcher "
                         "repeats an architecture before the space is exhausted (random "
                         "search: uniform without replacement); a child stopped at a "
                         "lower rung is a trial rewarded with its estimated full-budget "
                         "error, and only children trained to the full budget count as "
                         "found",
    }
    _plot_fig8(runs, out / "fig8.png", f"{target}{' int8' if int8 else ''}")
    _plot_fig9(runs["NAS with 5 ms constraint"], out / "fig9.png", by_seed)
    rows = [{"seed": k, "method": label, **{k2: v for k2, v in t.items() if k2 != "method"}}
            for k, r in by_seed.items() for label, journal in r.items() for t in journal]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    rows = [{k: r.get(k, "") for k in keys} for r in rows]
    write_outputs(out, "fig8", payload, rows, _markdown(payload))
    return payload


def _child_seconds(searches: Path) -> float:
    """Seconds of child training in every search under ``searches`` (each rung of a child
    and each trial trained to the top), whichever call of the reproduction trained them."""
    total = 0.0
    for folder in sorted(p.parent for p in searches.glob("*/*/journal.jsonl")):
        total += sum(t.get("seconds") or 0.0 for t in read_journal(folder)
                     if t["status"] == "ok")
        total += sum(r.get("seconds") or 0.0 for r in read_journal_file(folder / RUNGS))
    return total


def _found(journal: list[dict]) -> list[tuple[int, float]]:
    """(trial number counted from 1, error) of every child trained to the full budget
    within the deadline, in journal order."""
    return [(i + 1, t["error_percent"]) for i, t in enumerate(journal)
            if t["status"] == "ok" and t["latency_ms"] <= DEADLINE_MS]


def _trials_to(journal: list[dict], error: float) -> int | None:
    """The first trial at which the search had found a child within the deadline at or
    below ``error`` (None: not within its trials)."""
    return next((n for n, e in _found(journal) if e <= error), None)


def _fig9(by_seed: dict[int, dict[str, list[dict]]]) -> dict:
    """Per seed: random search's best error within the deadline, the trial it found it
    at, and the trials each other search needed to reach it; medians over the seeds (a
    search that never reached it counts as more than its trials)."""
    rows = []
    for k, runs in by_seed.items():
        found = _found(runs["random search"])
        if not found:
            continue
        best = min(e for _, e in found)
        row = {"seed": k, "random_best_error_percent": best,
               "random search": _trials_to(runs["random search"], best)}
        for label in ("baseline NAS", "NAS with 5 ms constraint"):
            row[label] = _trials_to(runs[label], best)
        rows.append(row)

    def median(label):
        values = [r[label] if r[label] is not None else math.inf for r in rows]
        return float(np.median(values)) if values else None

    medians = {label: median(label) for label in METHODS}
    ratio = (medians["random search"] / medians["NAS with 5 ms constraint"]
             if rows and medians["NAS with 5 ms constraint"] else None)
    return {"per_seed": rows, "median_trials": medians, "random_over_nas": ratio}


def _bars(summary: dict, fig9: dict) -> dict:
    nas = summary["NAS with 5 ms constraint"]["best_feasible"]
    base = summary["baseline NAS"]["best"]
    fig8_met = nas is not None and nas["error_percent"] <= FIG8_ERROR_BAR
    base_traded = (nas is not None and base is not None
                   and (base["latency_ms"] > DEADLINE_MS
                        or base["error_percent"] > nas["error_percent"]))
    ratio = fig9["random_over_nas"]
    return {"fig8_constrained_best_within_1_percent_and_deadline": fig8_met,
            "fig8_baseline_over_deadline_or_worse": base_traded,
            "fig9_nas_3x_fewer_trials": ratio is not None and ratio >= FIG9_RATIO_BAR}


def _summary(journal: list[dict]) -> dict:
    done = [t for t in journal if t["error_percent"] is not None and t["status"] == "ok"]
    feasible = [t for t in done if t["latency_ms"] <= DEADLINE_MS]
    unscaled = [t for t in done if t["alpha"] == 1.0]

    def brief(t):
        return None if t is None else {k: t[k] for k in ("hidden", "alpha", "error_percent",
                                                          "latency_ms", "trial")}

    def best(ts):
        return brief(min(ts, key=lambda t: t["error_percent"])) if ts else None

    return {"trials": len(journal), "trained": sum(t["trained"] for t in journal),
            "full_budget": sum(t["status"] == "ok" for t in journal),
            "over_deadline_not_trained": sum(t["status"] == "over_deadline" for t in journal),
            "trained_over_deadline": sum(t["trained"] and t["over_deadline"] for t in journal),
            "cached": sum(t["status"] == "cached" for t in journal),
            "failed": sum(t["status"] == "failed" for t in journal),
            "best": best(done), "best_feasible": best(feasible),
            "best_unscaled_alpha_1": best(unscaled)}


def _markdown(p: dict) -> str:
    b = p["budget"]
    child = (f"children trained {b['epochs']} epochs" if b.get("steps") is None else
             f"children trained up to {b['steps']} optimizer steps (batch {b['batch_size']}, "
             f"learning rate {b['learning_rate']:g}) by successive halving over "
             f"{b['rungs']} rungs of eta {b['eta']}")
    build = "int8" if p.get("int8_latency") else "float32"
    lines = [f"# Figs. 8 and 9: architecture search on {p['target']} "
             f"({p['deadline_ms']:g} ms deadline on the {build} build's latency, "
             f"{p['robot']})", "",
             f"{p['trials']} trials per method and seed, {child}; seeds {p['seeds']} (Fig. 8: "
             f"seed {p['seeds'][0]}). Counting rule: {p['counting_rule']}.", "",
             "| method | trained (full budget) | over deadline, not trained | best error % "
             "(latency ms) | best within 5 ms | best at alpha = 1 |",
             "|---|---|---|---|---|---|"]

    def cell(b):
        if b is None:
            return "-"
        return (f"{b['error_percent']:.3f} ({b['latency_ms']:.2f} ms, "
                f"{'x'.join(map(str, b['hidden']))}, alpha {b['alpha']:g}, trial "
                f"{b['trial']})")

    for label, s in p["summary"].items():
        lines.append(f"| {label} | {s['trained']} ({s.get('full_budget', s['trained'])}) | "
                     f"{s['over_deadline_not_trained']} | {cell(s['best'])} | "
                     f"{cell(s['best_feasible'])} | {cell(s['best_unscaled_alpha_1'])} |")
    cb = p["constraint_buys"]
    nas = p["summary"]["NAS with 5 ms constraint"]
    base = cb["baseline_best_latency_ms"]
    lines += ["", (f"The baseline NAS's best takes {base:.2f} ms; " if base is not None
                   else "The baseline NAS found nothing; ") + "NAS with the constraint finds "
              + (f"{nas['best_feasible']['error_percent']:.3f} % at "
                 f"{cb['constrained_best_latency_ms']:.2f} ms." if nas["best_feasible"]
                 else "nothing within the deadline."),
              "The paper: latency 8.58 -> 4.98 ms, error 2.37 -> 0.56 %.", ""]
    f9 = p["fig9"]
    lines += ["## Fig. 9: trials to reach random search's best error (within the deadline)",
              "", "| seed | random search's best % | random search | baseline NAS | NAS with "
              "5 ms constraint |", "|---|---|---|---|---|"]
    for r in f9["per_seed"]:
        def n(v):
            return "not reached" if v is None else str(v)
        lines.append(f"| {r['seed']} | {r['random_best_error_percent']:.3f} | "
                     f"{n(r['random search'])} | {n(r['baseline NAS'])} | "
                     f"{n(r['NAS with 5 ms constraint'])} |")
    med = f9["median_trials"]
    lines += ["", "Median trials: " + ", ".join(f"{k} {v:g}" for k, v in med.items()
                                                   if v is not None)
              + (f"; random search / NAS with the constraint = {f9['random_over_nas']:.2f}"
                 if f9["random_over_nas"] is not None else "") + ".", ""]
    noise = p.get("noise")
    if noise:
        gap = noise["gap_to_tenth"]
        lines += [f"Seed noise (seed {p['seeds'][0]}, NAS with the constraint): the best "
                  f"architecture {'x'.join(map(str, noise['architecture']['hidden']))} alpha "
                  f"{noise['architecture']['alpha']:g} over {len(noise['errors'])} child seeds: "
                  + ", ".join(f"{e:.3f}" for e in noise["errors"])
                  + f" % (spread {noise['spread']:.3f}); best to tenth-best architecture ("
                  f"{noise['ranked_on']}): "
                  + ("n/a" if gap is None else f"{gap:.3f}") + f". {noise['verdict']}.", ""]
    fid = p.get("fidelity")
    if fid:
        est = "; ".join(f"rung {q['rung']} ({q['children']} children): median "
                        f"{q['median_error_percent']:.1f} %, worst {q['max_error_percent']:.1f} %"
                        for q in fid["estimate"] if q["median_error_percent"] is not None)
        lines += [f"Multi-fidelity (seed {p['seeds'][0]}, NAS with the constraint): steps "
                  f"{fid['steps']}, trainings per rung {fid['trainings_per_rung']}, "
                  f"{fid['child_steps']} child steps, {fid['saving']:.1f}x fewer than "
                  f"training every child to the full budget. The estimate of a stopped "
                  f"child's full-budget error, left one out over the children that reached "
                  f"the top: {est or 'too few children reached the top'}.", ""]
    bars = p["bars"]

    def verdict(ok):
        return "meets" if ok else "MISSES"

    lines += ["## Bars", "",
              f"- Fig. 8, NAS with the constraint's best <= {FIG8_ERROR_BAR:g} % and within "
              f"{p['deadline_ms']:g} ms: "
              f"{verdict(bars['fig8_constrained_best_within_1_percent_and_deadline'])}.",
              "- Fig. 8, the baseline NAS's best over the deadline or worse in error: "
              f"{verdict(bars['fig8_baseline_over_deadline_or_worse'])}.",
              f"- Fig. 9, NAS with the constraint reaches random search's best in <= 1/"
              f"{FIG9_RATIO_BAR:g} of its trials (median over {len(p['seeds'])} seeds): "
              f"{verdict(bars['fig9_nas_3x_fewer_trials'])}.", "",
              f"Child training: {p['child_seconds'] / 60:.1f} min of worker time over all the "
              f"searches ({p['child_seconds'] / 60 / p['workers']:.1f} min on "
              f"{p['workers']} workers); this call: {p['seconds'] / 60:.1f} min (a call "
              "that finds the searches done only measures the noise and renders).", "",
              "![fig8](fig8.png)", "", "![fig9](fig9.png)", ""]
    return "\n".join(lines)


def _plot_fig8(runs: dict, path: Path, board: str) -> None:
    plt = pyplot()
    from matplotlib.ticker import NullFormatter  # noqa: PLC0415 - with pyplot, lazily

    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 4), sharey=True)
    for ax, (label, journal) in zip(axes, runs.items(), strict=True):
        done = [t for t in journal if t["error_percent"] is not None]
        err = [t["error_percent"] for t in done]
        for full, style in ((False, dict(s=10, alpha=0.35, marker="o")),
                            (True, dict(s=22, edgecolors="k", linewidths=0.4))):
            these = [t for t in done if (t["status"] == "ok") == full]
            ax.scatter([t["latency_ms"] for t in these], [t["error_percent"] for t in these],
                       c=[t["trial"] for t in these], cmap="viridis", vmin=0,
                       vmax=len(journal), **style)
        ax.xaxis.set_minor_formatter(NullFormatter())
        skipped = [t["latency_ms"] for t in journal if t["status"] == "over_deadline"]
        if skipped:
            top = max(err) if err else 100.0
            ax.plot(skipped, [top] * len(skipped), "rx", ms=4, label="over deadline "
                    "(not trained)")
            ax.legend(fontsize=7)
        ax.axvline(DEADLINE_MS, color="r", ls="--")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(label)
        ax.set_xlabel(f"latency on {board} (ms)")
    axes[0].set_ylabel("validation error (%): full budget (outlined), estimate (pale)")
    fig.tight_layout()
    save_png(fig, path)


def _plot_fig9(journal: list[dict], path: Path, by_seed: dict | None = None) -> None:
    """Error, latency and alpha against trial (the constrained search of Fig. 8's seed),
    and the best error found so far against trial for every method and seed."""
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    trial = [t["trial"] for t in journal]
    err = [t["error_percent"] if t["error_percent"] is not None else math.nan for t in journal]
    full = [t["status"] == "ok" for t in journal]
    axes[0].plot([x for x, f in zip(trial, full, strict=True) if f],
                 [e for e, f in zip(err, full, strict=True) if f], ".", label="full budget")
    axes[0].plot([x for x, f in zip(trial, full, strict=True) if not f],
                 [e for e, f in zip(err, full, strict=True) if not f], ".", alpha=0.4,
                 label="stopped (estimate)")
    axes[0].legend(fontsize=7)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("error (%)")
    axes[1].plot(trial, [t["latency_ms"] for t in journal], ".")
    axes[1].axhline(DEADLINE_MS, color="r", ls="--")
    axes[1].set_ylabel("latency (ms)")
    axes[2].plot(trial, np.log10([t["alpha"] for t in journal]), ".")
    axes[2].set_ylabel("log10 alpha")
    axes[0].set_title("NAS with the 5 ms constraint")
    colors = dict(zip(METHODS, ("tab:gray", "tab:blue", "tab:red"), strict=True))
    for runs in (by_seed or {}).values():
        for label, j in runs.items():
            found = _found(j)
            if found:
                xs, es = zip(*found, strict=True)
                axes[3].step(xs, np.minimum.accumulate(es), where="post", color=colors[label],
                             alpha=0.6, lw=1)
    for label, c in colors.items():
        axes[3].plot([], [], color=c, label=label)
    axes[3].legend(fontsize=7)
    axes[3].set_yscale("log")
    axes[3].set_ylabel("best within deadline (%)")
    axes[3].set_xlabel("trial")
    fig.tight_layout()
    save_png(fig, path)


def _trial_printer(label: str, trials: int):
    """A ``Progress`` that prints one line per trial of the search ``label``."""
    def show(event) -> None:
        if event.state == "running":
            print(f"fig8: {label}: trial {event.done:.0f}/{trials} "
                  f"{event.info['record']['status']}", flush=True)
    return show
