"""A noise study: TS-PENN's torque, g and f errors against measurement noise.

``penndyn reproduce noise``: robot-friction (Fig. 5's arm) is simulated as in Fig. 5, then
measured as a real arm is: Gaussian noise of ``NOISE_LEVELS`` on q (rad) and tau_m (N m),
qd and qdd not logged (derived from q). Each noisy log goes through ``data.preprocess``
twice, without filtering (import's default) and with a low-pass (Butterworth at 0.1 x rate, zero
phase), and PENN and TS-PENN are trained on it; both are scored on clean motion they did
not see, against the simulator's ground truth. Fig. 5's criteria at each level: TS-PENN's
g and f MAE >= 95 % below PENN's, TS-PENN's tau_m MAE within twice PENN's; and the noise
level up to which each still holds. Where derived qd and qdd are too noisy for the
default static thresholds, the thresholds are loosened as ``penndyn data info`` advises
(``data.diagnose``), and the report says so.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from penndyn._io import append_json_line, read_json_lines
from penndyn._plotting import pyplot, save_png
from penndyn.data import (
    DEFAULT_ORDER,
    Dataset,
    JointLog,
    Preprocessing,
    diagnose,
    join,
    preprocess,
)
from penndyn.errors import PenndynError
from penndyn.eval import evaluate
from penndyn.progress import Progress, track
from penndyn.reproduce._common import Budget, training_data, write_outputs
from penndyn.reproduce.fig5 import (
    CONFIGS,
    REDUCTION_TARGET,
    REFINE_EPOCHS,
    ROBOT,
    TAU_FACTOR,
    evaluation_data,
)
from penndyn.train import TrainConfig, train

#: (std of q in rad, std of tau_m in N m) per level; robot-friction's RMS torques are
#: 2 to 7 N m, so the largest tau noise is about 1 % of them (1e-4 rad is about what a
#: 16-bit encoder's quantization gives).
NOISE_LEVELS = ((0.0, 0.0), (1e-4, 0.002), (1e-3, 0.02), (3e-3, 0.06))
PREPROCESSING = {"none": Preprocessing(cutoff={}), "low-pass": Preprocessing(cutoff="auto")}
#: Names the journal's older rows gave the filters ("default" was the 0.1 x rate low-pass
#: before import's default became no filter).
_OLD_NAMES = {"default": "low-pass"}
MODELS = ("PENN", "TS-PENN")


def study_budget(quick: bool) -> Budget:
    """Fig. 5's budget (40 trajectories of 25 s with many static poses, 300 epochs), so
    that the zero-noise row is Fig. 5's set-up with qd and qdd derived from q."""
    if quick:
        return Budget.quick()
    return Budget.full(trajectories=40, static_poses=True)


def noisy_log(clean: Dataset, q_std: float, tau_std: float, seed: int) -> list[JointLog]:
    """One log per trajectory of ``clean`` as a real arm measures it: q and tau_m with
    Gaussian noise, no qd, no qdd."""
    rng = np.random.default_rng(seed)
    logs = []
    for tid in clean.trajectory_ids:
        part = clean.select(clean.trajectory == tid)
        q = part.q + q_std * rng.standard_normal(part.q.shape)
        tau = part.tau_m + tau_std * rng.standard_normal(part.tau_m.shape)
        logs.append(JointLog(tuple(f"joint{j + 1}" for j in range(clean.dof)),
                             part.t - part.t[0], q, None, tau))
    return logs


def reproduce_noise(out: Path, quick: bool = False, seed: int = 0,
                    progress: bool | Progress = False, threads: int = 2,
                    report_only: bool = False) -> dict[str, Any]:
    """Run the study; writes noise.{md,csv,json} and noise.png to ``out``. Each fit is
    journaled (``noise.jsonl``): a killed run resumes with the fits it finished.
    ``report_only``: fit nothing, report the journaled fits (the levels not reached are
    left out and the report says so)."""
    budget = study_budget(quick)
    levels = NOISE_LEVELS[:2] if quick else NOISE_LEVELS
    started = time.perf_counter()
    base = TrainConfig(epochs=budget.epochs, static_epochs=budget.static_epochs, seed=seed,
                       min_static=10 if quick else 100, threads=threads)
    settings = {"quick": quick, "budget": budget.__dict__, "seed": seed,
                "levels": [list(level) for level in levels],  # as JSON gives it back
                "savgol": [Preprocessing().savgol_window, Preprocessing().savgol_order]}
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "noise.jsonl"
    done = {}
    for r in read_json_lines(journal)[0]:
        if r.get("settings") == settings and "row" in r:
            name = _OLD_NAMES.get(r["row"]["preprocessing"], r["row"]["preprocessing"])
            done[(r["row"]["q_std"], name)] = {**r["row"], "preprocessing": name}
    rows = []
    jobs = [(lv, p) for lv in levels for p in PREPROCESSING]
    if report_only:
        jobs = [j for j in jobs if (j[0][0], j[1]) in done]
        if not jobs:
            raise PenndynError(f"{journal} holds no fits with these settings")
    else:
        clean = training_data(ROBOT, budget, seed)
        test = evaluation_data(budget.eval_seconds)
    for (q_std, tau_std), prep_name in track(jobs, progress, "noise", "fit"):
        row = done.get((q_std, prep_name))
        if row is None:
            logs = noisy_log(clean, q_std, tau_std, seed + 17)
            parts = [preprocess(log, PREPROCESSING[prep_name]) for log in logs]
            data = join(parts)
            report = diagnose(data, min_static=base.min_static)
            config, loosened = base, None
            if report["static"]["samples"] < report["static"]["needed"]:
                loosened = report["static"]["enough_at"]
                if loosened is not None:
                    config = replace(base, **loosened)
            row = {"q_std": q_std, "tau_std": tau_std, "preprocessing": prep_name,
                   "static_thresholds": {"speed_tol": config.speed_tol,
                                         "accel_tol": config.accel_tol},
                   "loosened": loosened is not None,
                   "qdd_noise_relative": report["qdd_noise_relative"],
                   "savgol_windows": _windows(parts), "models": {}}
            for name in MODELS:
                refine = min(REFINE_EPOCHS, budget.epochs) if name == "TS-PENN" else 0
                try:
                    result = train(data, CONFIGS[name], replace(config, refine_epochs=refine),
                                   alpha="scalar")
                except PenndynError as exc:  # a refused or diverged fit is a result here
                    row["models"][name] = {"error": f"{type(exc).__name__}: {exc}"}
                    continue
                scores = evaluate(result.model, test)
                row["models"][name] = {"torque_error_percent": scores["torque_error_percent"],
                                       "per_joint": scores["torque_error_percent_per_joint"],
                                       "mae": scores["mae"],
                                       "train_seconds": result.metrics["train_seconds"]}
            row["criteria"] = _criteria(row["models"])
            append_json_line(journal, {"settings": settings, "row": row})
        rows.append(row)
    holds = {p: _holds_up_to(rows, p) for p in PREPROCESSING}
    payload = {"quick": quick, "robot": ROBOT, "budget": budget.__dict__, "seed": seed,
               "rows": rows, "criteria_hold_up_to": holds,
               # a report from the journal alone fitted nothing: no wall time of its own
               "wall_seconds": None if report_only else time.perf_counter() - started,
               "fit_seconds": sum(m.get("train_seconds", 0.0) for r in rows
                                  for m in r["models"].values())}
    flat = [{"q_std": r["q_std"], "tau_std": r["tau_std"], "preprocessing": r["preprocessing"],
             **{f"{m}_{k}": r["models"].get(m, {}).get("mae", {}).get(k)
                for m in MODELS for k in ("tau_m", "g", "f")}} for r in rows]
    missing = [f"q std {lv[0]:g} ({p})" for lv in levels for p in PREPROCESSING
               if (lv[0], p) not in {(r["q_std"], r["preprocessing"]) for r in rows}]
    payload["not_fitted"] = missing
    write_outputs(out, "noise", payload, flat, _markdown(rows, holds, quick, missing))
    _plot(out / "noise.png", rows)
    return payload


def _windows(parts: list[Dataset]) -> dict[str, list[int]]:
    """The median Savitzky-Golay window (samples) per joint that the import chose for
    qd and for qdd, over the trajectories (one log each)."""
    out = {}
    for name in ("qd", "qdd"):
        chosen = [p.metadata["import"]["derived"][name]["window"] for p in parts]
        out[name] = np.median(np.asarray(chosen, float), axis=0).astype(int).tolist()
    return out


def _criteria(models: dict[str, Any]) -> dict[str, bool | None]:
    penn, ts = models.get("PENN", {}).get("mae"), models.get("TS-PENN", {}).get("mae")
    if penn is None or ts is None:
        return {"g": None, "f": None, "tau_m": None}
    reduction = {t: 100.0 * (1 - ts[t] / penn[t]) if penn[t] > 0 else 0.0 for t in ("g", "f")}
    return {"g": reduction["g"] >= REDUCTION_TARGET, "f": reduction["f"] >= REDUCTION_TARGET,
            "tau_m": ts["tau_m"] <= TAU_FACTOR * penn["tau_m"],
            "g_reduction_percent": reduction["g"], "f_reduction_percent": reduction["f"]}


def _holds_up_to(rows, prep: str) -> dict[str, float | None]:
    """Per criterion, the largest q noise (rad) up to which it holds at every level;
    None when it fails at the lowest."""
    out = {}
    ordered = sorted((r for r in rows if r["preprocessing"] == prep), key=lambda r: r["q_std"])
    for key in ("g", "f", "tau_m"):
        last = None
        for r in ordered:
            if not r["criteria"].get(key):
                break
            last = r["q_std"]
        out[key] = last
    return out


def _held(level: float | None, levels: list[float]) -> str:
    """Where a criterion holds, in words: up to ``level`` (q std, rad) of ``levels``."""
    if level is None:
        return f"fails at the lowest level (q std {levels[0]:g} rad)" if levels else "-"
    if level == levels[-1]:
        return f"holds at every level fitted (up to q std {level:g} rad)"
    after = levels[levels.index(level) + 1]
    return f"holds up to q std {level:g} rad, fails at {after:g} rad"


def _window_cell(row) -> str:
    w = row.get("savgol_windows")
    return "-" if w is None else f"{w['qd'][0]} / {w['qdd'][0]}"


def _f(v, fmt=".4f") -> str:
    return "-" if v is None else format(v, fmt)


def _trio(m: dict[str, Any]) -> str:
    """tau_m / g / f MAE of one model's scores, or its error."""
    if "mae" not in m:
        return m.get("error", "-")[:60]
    return " / ".join(_f(m["mae"].get(k)) for k in ("tau_m", "g", "f"))


def _markdown(rows, holds, quick: bool, missing: list[str]) -> str:
    lines = ["# Noise study: TS-PENN and PENN against measurement noise on q and tau"
             + (" (quick mode: tiny budget, no conclusions)" if quick else ""), "",
             f"{ROBOT}; q and tau_m measured with Gaussian noise, qd and qdd derived from q "
             f"(Savitzky-Golay of order {DEFAULT_ORDER}, the window chosen per joint from the "
             "log's noise: `window` is the median over the trajectories, for qd / qdd, of "
             "joint 1); `none`: no filter (import's default), `low-pass`: Butterworth order 4 at "
             "0.1 x rate, "
             "zero phase. MAE (N m) on clean unseen motion against the ground truth. Fig. "
             "5's criteria: g and f MAE >= 95 % below PENN's, tau_m MAE <= 2 x PENN's.", "",
             "| q std (rad) | tau std (N m) | filter | window | static tol | PENN tau / g / f"
             " | TS-PENN tau / g / f | TS-PENN error % | g, f reduction % | criteria |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, t = r["models"].get("PENN", {}), r["models"].get("TS-PENN", {})
        c = r["criteria"]
        verdict = ", ".join(f"{k} {'ok' if c.get(k) else 'MISSES'}" for k in ("g", "f", "tau_m"))
        tol = r["static_thresholds"]
        lines.append(
            f"| {r['q_std']:g} | {r['tau_std']:g} | {r['preprocessing']} | {_window_cell(r)} | "
            f"{tol['speed_tol']:g}, {tol['accel_tol']:g}{' (loosened)' if r['loosened'] else ''}"
            f" | {_trio(p)} | {_trio(t)} | {_f(t.get('torque_error_percent'), '.2f')} | "
            f"{_f(c.get('g_reduction_percent'), '.1f')}, {_f(c.get('f_reduction_percent'), '.1f')}"
            f" | {verdict} |")
    lines.append("")
    if missing:
        lines += ["", "Not fitted (the run was stopped before them; `--report-only` "
                  "reports what the journal holds): " + ", ".join(missing) + "."]
    for prep, h in holds.items():
        levels = sorted(r["q_std"] for r in rows if r["preprocessing"] == prep)
        said = ", ".join(f"{k}: " + _held(v, levels) for k, v in h.items())
        lines.append(f"- filter `{prep}`: {said}")
    lines += ["", "![noise](noise.png)", ""]
    return "\n".join(lines)


def _plot(path: Path, rows) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, term in zip(axes, ("tau_m", "g", "f"), strict=True):
        for prep, style in (("none", "--"), ("low-pass", "-")):
            for name, color in (("PENN", "C0"), ("TS-PENN", "C1")):
                pts = [(max(r["q_std"], 3e-5), r["models"][name]["mae"][term]) for r in rows
                       if r["preprocessing"] == prep and "mae" in r["models"].get(name, {})]
                if pts:
                    x, y = zip(*pts, strict=True)
                    ax.loglog(x, y, style, color=color, marker="o",
                              label=f"{name}, filter {prep}")
        ax.set_xlabel("q noise std (rad; 0 drawn at 3e-5)")
        ax.set_ylabel(f"MAE of {term} (N m)")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize="x-small")
    fig.suptitle("Errors against measurement noise (robot-friction, clean unseen motion)")
    fig.tight_layout()
    save_png(fig, path)


