"""What a user needs to know about a data set before training: rate and jitter, gaps,
the workspace covered, saturation, static samples for TS-PENN, the noise on qdd, and
warnings where training is likely to fail."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from penndyn.data._dataset import STATIC_ACCEL_TOL, STATIC_SPEED_TOL, Dataset
from penndyn.data._derive import noise_std

#: Factors of the static thresholds tried to find ones that give TS-PENN enough poses.
STATIC_FACTORS = (1, 2, 5, 10, 20, 50, 100)
#: Share of the samples in the training split (``TrainConfig.split``'s first entry).
TRAIN_SHARE = 0.7
#: Below this share of a joint's range (limits, or 2 pi without them) a warning.
LOW_COVERAGE = 0.25
#: A joint whose torque sits within 0.1 % of its peak on more than this share: saturated?
SATURATION_SHARE = 0.005
#: A warning above this ratio of qdd's high-frequency residual to RMS(qdd).
NOISY_QDD = 0.2


def static_poses(data, mask, resolution: float = 0.01) -> int:
    """How many distinct poses (q to ``resolution`` rad) the static samples are at: g is
    learnt from these poses, and a hold gives many samples of one pose."""
    if not mask.any():
        return 0
    return int(len(np.unique(np.round(data.q[mask] / resolution), axis=0)))


def diagnose(data: Dataset, lower: np.ndarray | None = None, upper: np.ndarray | None = None,
             speed_tol: float = STATIC_SPEED_TOL, accel_tol: float = STATIC_ACCEL_TOL,
             min_static: int = 100) -> dict[str, Any]:
    """A JSON-able report on ``data``; ``lower``/``upper``: joint limits (rad) to compare
    the covered range with. Its ``warnings`` say where training is likely to fail."""
    n = data.dof
    warnings: list[str] = []
    steps = np.concatenate([np.diff(data.t[data.trajectory == i])
                            for i in data.trajectory_ids]) if len(data) > 1 else np.zeros(0)
    steps = steps[steps > 0]
    median = float(np.median(steps)) if steps.size else math.nan
    jitter = float(np.std(steps) / median) if steps.size else math.nan
    imported = data.metadata.get("import", {})
    raw = imported.get("raw", {})
    out: dict[str, Any] = {
        "samples": len(data), "dof": n, "trajectories": int(data.trajectory_ids.size),
        "duration_s": float(sum(np.ptp(data.t[data.trajectory == i])
                                for i in data.trajectory_ids)),
        "rate_hz": 1.0 / median if median > 0 else None,
        "step_jitter_relative": jitter,
        "raw_step_jitter_s": raw.get("step_jitter_s"),
        "gaps": imported.get("counts", {}).get("gaps"),
        "longest_gap_s": raw.get("longest_gap_s"),
    }
    if steps.size and jitter > 0.05:
        warnings.append(f"time steps vary by {100 * jitter:.1f} % (std/median): qd and qdd "
                        "derived from q are unreliable; re-import with a --rate to resample")
    q_min, q_max = data.q.min(axis=0), data.q.max(axis=0)
    span = np.full(n, 2 * math.pi)
    if lower is not None and upper is not None:
        finite = np.isfinite(lower) & np.isfinite(upper) & (upper - lower < 1e3)
        span = np.where(finite, upper - lower, span)
    coverage = (q_max - q_min) / span
    out["joints"] = [{"q_min": float(q_min[j]), "q_max": float(q_max[j]),
                      "coverage": float(coverage[j]),
                      **({"lower": float(lower[j]), "upper": float(upper[j])}
                         if lower is not None else {})} for j in range(n)]
    low = [j + 1 for j in range(n) if coverage[j] < LOW_COVERAGE]
    if low:
        warnings.append(f"joint(s) {', '.join(map(str, low))} cover less than "
                        f"{100 * LOW_COVERAGE:.0f} % of their range: the model will not know "
                        "the rest of the workspace")
    peak = np.max(np.abs(data.tau_m), axis=0)
    at_peak = np.mean(np.abs(data.tau_m) >= 0.999 * peak, axis=0)
    out["saturation_share"] = at_peak.tolist()
    flat = [j + 1 for j in range(n) if peak[j] > 0 and at_peak[j] > SATURATION_SHARE]
    if flat:
        warnings.append(f"the torque of joint(s) {', '.join(map(str, flat))} sits at its peak "
                        f"on more than {100 * SATURATION_SHARE:g} % of the samples: saturated "
                        "motors do not follow the model; drop those samples")
    dead = [j + 1 for j in range(n) if peak[j] == 0]
    if dead:
        warnings.append(f"joint(s) {', '.join(map(str, dead))} have no torque at all")
    counts = {f: int(data.static_mask(speed_tol * f, accel_tol * f).sum())
              for f in STATIC_FACTORS}
    need = math.ceil(min_static / TRAIN_SHARE)
    enough = next((f for f in STATIC_FACTORS if counts[f] >= need), None)
    mask = data.static_mask(speed_tol, accel_tol)
    out["static"] = {"speed_tol": speed_tol, "accel_tol": accel_tol, "samples": counts[1],
                     "poses": static_poses(data, mask),
                     "needed": need, "by_factor": {str(f): c for f, c in counts.items()},
                     "enough_at": None if enough is None else
                     {"speed_tol": speed_tol * enough, "accel_tol": accel_tol * enough}}
    if counts[1] < need:
        hint = ("record holds at rest (TS-PENN's step 1 fits g on them)" if enough is None
                else f"--speed-tol {speed_tol * enough:g} --accel-tol {accel_tol * enough:g} "
                f"would find {counts[enough]}")
        warnings.append(f"{counts[1]} static samples (|qd| <= {speed_tol:g}, |qdd| <= "
                        f"{accel_tol:g}); TS-PENN needs about {need}: {hint}")
    noise = qdd_noise(data)
    propagated = _propagated_qdd_noise(data)
    if propagated is not None:  # smoothing hides noise from qdd's own differences
        noise = np.maximum(noise, propagated)
    out["qdd_noise_relative"] = noise.tolist()
    noisy = [j + 1 for j in range(n) if noise[j] > NOISY_QDD]
    if noisy:
        warnings.append(f"qdd of joint(s) {', '.join(map(str, noisy))} is noisy (estimated noise"
                        f" > {100 * NOISY_QDD:.0f} % of its RMS): filter harder "
                        "(--cutoff) or widen the Savitzky-Golay window")
    if data.trajectory_ids.size < 3:
        warnings.append(f"{data.trajectory_ids.size} trajectory(ies): the validation and test "
                        "splits will be cut from the same motion as the training split")
    out["warnings"] = warnings
    return out


def qdd_noise(data: Dataset) -> np.ndarray:
    """Per joint, an estimate of the noise on qdd over RMS(qdd) (dimensionless): the
    robust spread (1.4826 x median absolute deviation) of qdd's second differences over
    sqrt(6), which is the standard deviation of white noise and ignores the few jumps of
    a clean signal (a hold's start and end)."""
    parts = [data.qdd[data.trajectory == i] for i in data.trajectory_ids]
    if not parts:
        return np.zeros(data.dof)
    rms = np.sqrt(np.mean(data.qdd**2, axis=0))
    return noise_std(parts, differences=2) / np.where(rms > 0, rms, 1.0)


def _propagated_qdd_noise(data: Dataset) -> np.ndarray | None:
    """Per joint, the noise std of a derived qdd over RMS(qdd), as its Savitzky-Golay
    record says (the signal's noise through the filter's coefficients), or None."""
    records = [data.metadata.get("import", {}).get("derived", {}).get("qdd"),
               data.metadata.get("derived", {}).get("qdd")]
    for record in records:
        items = record if isinstance(record, list) else [record]
        stds = [r.get("noise_std") for r in items if isinstance(r, dict)]
        if stds and all(s is not None and len(s) == data.dof for s in stds):
            rms = np.sqrt(np.mean(data.qdd**2, axis=0))
            return np.max(stds, axis=0) / np.where(rms > 0, rms, 1.0)
    return None


def plot_diagnosis(data: Dataset, report: dict[str, Any],
                   path: str | os.PathLike[str]) -> Path:
    """A PNG of the report: workspace covered against the limits, the time steps, the
    static samples against their thresholds and the spectrum of qdd per joint."""
    from scipy.signal import welch  # noqa: PLC0415 (the plot only: import time)

    from penndyn._plotting import pyplot, save_png  # noqa: PLC0415 (matplotlib: import time)

    plt = pyplot()
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5))
    n = data.dof
    for j, joint in enumerate(report["joints"]):
        if "lower" in joint and math.isfinite(joint["lower"]) and math.isfinite(joint["upper"]):
            ax[0, 0].plot([joint["lower"], joint["upper"]], [j, j], color="0.8", lw=8,
                          solid_capstyle="butt", label="limits" if j == 0 else None)
        ax[0, 0].plot([joint["q_min"], joint["q_max"]], [j, j], color="C0", lw=4,
                      solid_capstyle="butt", label="covered" if j == 0 else None)
    ax[0, 0].set_yticks(range(n), [f"joint {j + 1}" for j in range(n)])
    ax[0, 0].set_xlabel("q (rad)")
    ax[0, 0].set_title("workspace covered")
    ax[0, 0].legend(fontsize="small")
    steps = np.concatenate([np.diff(data.t[data.trajectory == i])
                            for i in data.trajectory_ids])
    deviation = 100 * (steps / np.median(steps) - 1)
    reach = max(1.0, float(np.max(np.abs(deviation))))
    ax[0, 1].hist(deviation, bins=60, range=(-reach, reach), color="C1")
    ax[0, 1].set_xlabel(f"time step - median ({1e3 * np.median(steps):.4g} ms), % of it")
    ax[0, 1].set_ylabel("samples")
    ax[0, 1].set_title(f"time steps (jitter {100 * report['step_jitter_relative']:.2g} %)")
    static = report["static"]
    factors = [int(f) for f in static["by_factor"]]
    ax[1, 0].loglog(factors, [max(c, 0.5) for c in static["by_factor"].values()], "o-")
    ax[1, 0].axhline(static["needed"], color="k", ls="--", lw=1, label="TS-PENN needs")
    ax[1, 0].set_xlabel(f"threshold factor (x {static['speed_tol']:g} rad/s, "
                        f"x {static['accel_tol']:g} rad/s^2)")
    ax[1, 0].set_ylabel("static samples")
    ax[1, 0].set_title("static samples")
    ax[1, 0].legend(fontsize="small")
    rate = report["rate_hz"] or 1.0
    longest = max(data.trajectory_ids, key=lambda i: int(np.sum(data.trajectory == i)))
    seg = data.qdd[data.trajectory == longest]
    for j in range(n):
        f, p = welch(seg[:, j], fs=rate, nperseg=min(256, len(seg)))
        ax[1, 1].semilogy(f, p, label=f"joint {j + 1}")
    ax[1, 1].set_xlabel("frequency (Hz)")
    ax[1, 1].set_ylabel("PSD of qdd ((rad/s^2)^2/Hz)")
    ax[1, 1].set_title("qdd spectrum (noise floor at the right)")
    ax[1, 1].legend(fontsize="x-small", ncol=2)
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.suptitle(f"{len(data)} samples, {report['trajectories']} trajectories, "
                 f"{len(report['warnings'])} warning(s)")
    fig.tight_layout()
    return save_png(fig, path)


#: ``static_tolerances``: the thresholds are this many noise standard deviations.
STATIC_NOISE_FACTOR = 4.0
#: ... and never below these (rad/s, rad/s^2): TS-PENN's fixed thresholds.
STATIC_FLOOR = (STATIC_SPEED_TOL, STATIC_ACCEL_TOL)


def _signal_noise(data: Dataset, name: str) -> np.ndarray:
    """Per joint, the white-noise std of qd or qdd (rad/s, rad/s^2): the larger of the
    robust estimate from the signal's second differences and the noise its import
    recorded for a derived signal (smoothing hides noise from the differences)."""
    values = getattr(data, name)
    parts = [values[data.trajectory == i] for i in data.trajectory_ids]
    sigma = noise_std(parts, differences=2) if parts else np.zeros(data.dof)
    for record in (data.metadata.get("import", {}).get("derived", {}).get(name),
                   data.metadata.get("derived", {}).get(name)):
        items = record if isinstance(record, list) else [record]
        stds = [r.get("noise_std") for r in items if isinstance(r, dict)]
        if stds and all(s is not None and len(s) == data.dof for s in stds):
            sigma = np.maximum(sigma, np.max(stds, axis=0))
    return np.asarray(sigma, np.float64)


def static_tolerances(data: Dataset, factor: float = STATIC_NOISE_FACTOR) -> dict[str, Any]:
    """TS-PENN's static thresholds chosen from the log's own noise: ``speed_tol`` (rad/s)
    and ``accel_tol`` (rad/s^2) are ``factor`` times the largest joint's noise std of qd
    and of qdd, and at least ``STATIC_FLOOR``: a sample whose every |qd| and |qdd| lies
    within its noise cannot be told from rest. On a clean log they are the floor."""
    qd_noise, qdd_noise = _signal_noise(data, "qd"), _signal_noise(data, "qdd")
    speed = max(STATIC_FLOOR[0], factor * float(np.max(qd_noise, initial=0.0)))
    accel = max(STATIC_FLOOR[1], factor * float(np.max(qdd_noise, initial=0.0)))
    return {"speed_tol": float(f"{speed:.2g}"), "accel_tol": float(f"{accel:.2g}"),
            "from_noise": bool(speed > STATIC_FLOOR[0] or accel > STATIC_FLOOR[1]),
            "factor": factor, "qd_noise_std": qd_noise.tolist(),
            "qdd_noise_std": qdd_noise.tolist()}


def describe_tolerances(chosen: dict[str, Any]) -> str:
    """One line on the thresholds ``static_tolerances`` chose."""
    how = (f"{chosen['factor']:g} x the log's largest noise std of qd and qdd"
           if chosen["from_noise"] else "the fixed floor: the log's noise is below it")
    return (f"static samples: |qd| <= {chosen['speed_tol']:g} rad/s and |qdd| <= "
            f"{chosen['accel_tol']:g} rad/s^2 ({how})")
