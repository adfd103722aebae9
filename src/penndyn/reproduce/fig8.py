"""Figs. 8 and 9 of the paper: architecture-search traces for a 3-DoF robot on the
STM32F4 (float32 latency model, 5 ms deadline): random search, the baseline NAS (the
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
from penndyn.nas import ChildBudget, Constraint, SearchSpace, read_journal, search
from penndyn.reproduce._common import write_outputs
from penndyn.robots import load

ROBOT = "robot-friction"
TARGET = "stm32f4"
DEADLINE_MS = 5.0
METHODS = {"random search": "random", "baseline NAS": "rl-no-latency",
           "NAS with 5 ms constraint": "rl"}
PAPER = {"latency_ms": (8.58, 4.98), "error_percent": (2.37, 0.56)}


def reproduce_fig8(out: Path, quick: bool = False, seed: int = 0, workers: int = 2,
                   progress: bool = False) -> dict:
    start = time.time()
    robot = load(ROBOT)
    trials = 6 if quick else 100
    budget = ChildBudget(epochs=2 if quick else 40)
    data_path = out / "data.npz"
    if not data_path.exists():
        count, seconds = (3, 6.0) if quick else (12, 10.0)
        refs = sim.random_trajectories(robot, count, seconds, "mixed", seed,
                                       **sim.MANY_STATIC_POSES)
        sim.simulate(robot, refs, seconds, 50.0, seed=seed).save(data_path)
    space = SearchSpace() if not quick else SearchSpace(widths=(0, 8, 128), max_layers=3,
                                                        alphas=(1.0, 10.0))
    constraint = Constraint(TARGET, robot.dof, DEADLINE_MS / 1e3, int8=False)
    runs = {}
    for label, method in METHODS.items():
        folder = out / "searches" / method
        say = _trial_printer(label, trials) if progress else False
        search(data_path, folder, constraint=constraint, space=space, method=method,
               trials=trials, workers=workers, seed=seed, budget=budget,
               resume=folder.exists(), progress=say)
        runs[label] = read_journal(folder)
    summary = {label: _summary(journal) for label, journal in runs.items()}
    base = summary["baseline NAS"]
    nas = summary["NAS with 5 ms constraint"]
    payload = {
        "robot": ROBOT, "target": TARGET, "deadline_ms": DEADLINE_MS, "trials": trials,
        "budget": {"epochs": budget.epochs}, "space": {"widths": space.widths,
                                                       "max_layers": space.max_layers,
                                                       "alphas": space.alphas},
        "summary": summary,
        "constraint_buys": {"baseline_best_latency_ms": base["best"]["latency_ms"],
                            "constrained_best_latency_ms": nas["best_feasible"]["latency_ms"]
                            if nas["best_feasible"] else None},
        "paper": PAPER, "quick": quick, "seconds": time.time() - start,
        "counting_rule": "every proposal is a trial; over-deadline proposals are not "
                         "trained (reward -penalty, 100 lambda by default); no searcher "
                         "repeats an architecture before the space is exhausted (random "
                         "search: uniform without replacement)",
    }
    _plot_fig8(runs, out / "fig8.png")
    _plot_fig9(runs["NAS with 5 ms constraint"], out / "fig9.png")
    rows = [{"method": label, **{k: v for k, v in t.items() if k != "method"}}
            for label, journal in runs.items() for t in journal]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    rows = [{k: r.get(k, "") for k in keys} for r in rows]
    write_outputs(out, "fig8", payload, rows, _markdown(payload))
    return payload


def _summary(journal: list[dict]) -> dict:
    done = [t for t in journal if t["error_percent"] is not None and t["status"] != "failed"]
    feasible = [t for t in done if t["latency_ms"] <= DEADLINE_MS]
    unscaled = [t for t in done if t["alpha"] == 1.0]

    def brief(t):
        return None if t is None else {k: t[k] for k in ("hidden", "alpha", "error_percent",
                                                          "latency_ms", "trial")}

    def best(ts):
        return brief(min(ts, key=lambda t: t["error_percent"])) if ts else None

    return {"trials": len(journal), "trained": sum(t["trained"] for t in journal),
            "over_deadline_not_trained": sum(t["status"] == "over_deadline" for t in journal),
            "trained_over_deadline": sum(t["trained"] and t["over_deadline"] for t in journal),
            "cached": sum(t["status"] == "cached" for t in journal),
            "failed": sum(t["status"] == "failed" for t in journal),
            "best": best(done), "best_feasible": best(feasible),
            "best_unscaled_alpha_1": best(unscaled)}


def _markdown(p: dict) -> str:
    lines = [f"# Figs. 8 and 9: architecture search on {p['target']} "
             f"({p['deadline_ms']:g} ms deadline, {p['robot']})", "",
             f"{p['trials']} trials per method, children trained {p['budget']['epochs']} "
             f"epochs. Counting rule: {p['counting_rule']}.", "",
             "| method | trained | over deadline, not trained | best error % (latency ms) | "
             "best within 5 ms | best at alpha = 1 |", "|---|---|---|---|---|---|"]

    def cell(b):
        if b is None:
            return "-"
        return (f"{b['error_percent']:.3f} ({b['latency_ms']:.2f} ms, "
                f"{'x'.join(map(str, b['hidden']))}, alpha {b['alpha']:g}, trial "
                f"{b['trial']})")

    for label, s in p["summary"].items():
        lines.append(f"| {label} | {s['trained']} | {s['over_deadline_not_trained']} | "
                     f"{cell(s['best'])} | {cell(s['best_feasible'])} | "
                     f"{cell(s['best_unscaled_alpha_1'])} |")
    cb = p["constraint_buys"]
    nas = p["summary"]["NAS with 5 ms constraint"]
    lines += ["", f"The baseline NAS's best takes {cb['baseline_best_latency_ms']:.2f} ms; NAS "
              f"with the constraint finds "
              + (f"{nas['best_feasible']['error_percent']:.3f} % at "
                 f"{cb['constrained_best_latency_ms']:.2f} ms." if nas["best_feasible"]
                 else "nothing within the deadline."),
              "The paper: latency 8.58 -> 4.98 ms, error 2.37 -> 0.56 %.", "",
              "![fig8](fig8.png)", "", "![fig9](fig9.png)", ""]
    return "\n".join(lines)


def _plot_fig8(runs: dict, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 4), sharey=True)
    for ax, (label, journal) in zip(axes, runs.items(), strict=True):
        done = [t for t in journal if t["error_percent"] is not None]
        lat = [t["latency_ms"] for t in done]
        err = [t["error_percent"] for t in done]
        ax.scatter(lat, err, c=[t["trial"] for t in done], cmap="viridis", s=14)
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
        ax.set_xlabel("latency on STM32F4 (ms)")
    axes[0].set_ylabel("validation error (%)")
    fig.tight_layout()
    save_png(fig, path)


def _plot_fig9(journal: list[dict], path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    trial = [t["trial"] for t in journal]
    err = [t["error_percent"] if t["error_percent"] is not None else math.nan for t in journal]
    axes[0].plot(trial, err, ".")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("error (%)")
    axes[1].plot(trial, [t["latency_ms"] for t in journal], ".")
    axes[1].axhline(DEADLINE_MS, color="r", ls="--")
    axes[1].set_ylabel("latency (ms)")
    axes[2].plot(trial, np.log10([t["alpha"] for t in journal]), ".")
    axes[2].set_ylabel("log10 alpha")
    axes[2].set_xlabel("trial")
    axes[0].set_title("NAS with the 5 ms constraint")
    fig.tight_layout()
    save_png(fig, path)


def _trial_printer(label: str, trials: int):
    """A ``Progress`` that prints one line per trial of the search ``label``."""
    def show(event) -> None:
        if event.state == "running":
            print(f"fig8: {label}: trial {event.done:.0f}/{trials} "
                  f"{event.info['record']['status']}", flush=True)
    return show
