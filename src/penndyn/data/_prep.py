"""From a raw joint log to a data set: units, a uniform grid, zero-phase filtering, qd
and qdd.

``preprocess(log, Preprocessing(...))`` runs, in this order:

1. **units**: ``scale`` multiplies q, qd or tau (``deg`` for degrees, a number or one
   number per joint: current x torque constant x gear ratio for tau, say);
2. **grid**: the log is cut where a step exceeds ``max_gap`` (each piece becomes a
   trajectory) and each piece is sampled at ``rate`` Hz from its first stamp by cubic
   splines through the logged values (exact at the logged stamps). A logger that runs
   faster than its sensor repeats each reading for several rows (sample and hold): a
   staircase whose steps Savitzky-Golay would take for motion. Where at least
   ``HOLD_FRACTION`` of a signal's rows repeat the row before in every joint, the
   repeats are left out of the spline (a rest, a run over ``REST_RUNS`` times the
   median run, keeps its rows) and the count lands in ``counts["held_repeats"]``; the
   default rate is then that of q's fresh rows (the sensor's, not the logger's);
3. **filter**: a Butterworth low-pass of order ``FILTER_ORDER`` run forwards and
   backwards (``scipy.signal.sosfiltfilt``: zero phase, so torque and motion stay
   aligned), with a cut-off per signal in Hz;
4. **derivatives**: with ``derive="auto"`` and a logged qd, qd is kept and qdd is its
   derivative (one differentiation, not two); otherwise (qd not logged, or
   ``derive="always"``) qd and qdd are the first and second derivatives of q. Either by
   Savitzky-Golay (``derivative="savgol"``; its window ``"auto"``, the default, is
   chosen per joint and per derivative from the log's own noise: see ``data._derive``)
   or by central differences of the filtered signal (``"gradient"``).

Every choice and every count lands in the data set's ``metadata["import"]``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import butter, sosfiltfilt

from penndyn.data._bag import JointLog
from penndyn.data._dataset import Dataset
from penndyn.data._derive import (
    DEFAULT_ORDER,
    check_window,
    impulse_response,
    savgol_derivative,
    smallest_window,
)
from penndyn.errors import DataError

FILTER_ORDER = 4
#: The cut-off ``"auto"`` gives a signal, as a fraction of the rate (10 Hz at 100 Hz).
DEFAULT_CUTOFF_FRACTION = 0.1
#: The default largest step inside one trajectory, in median steps of the log.
DEFAULT_GAP_STEPS = 5.0
SCALED = ("q", "qd", "tau")
FILTERED = ("q", "qd", "tau")
UNITS = {"deg": math.pi / 180.0, "rad": 1.0}
DERIVATIVES = ("savgol", "gradient")
#: The share of a signal's rows that must repeat the row before, in every joint, for
#: the signal to be taken as sampled and held.
HOLD_FRACTION = 0.2
#: A run of repeats over this many times the median run is a rest, not a hold.
REST_RUNS = 3.0
#: The fewest fresh readings a log needs to be taken as sampled and held.
MIN_READINGS = 10


def held_repeats(values: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (samples, joints) that repeat the row before in every joint
    because the signal was sampled and held (see the module docstring); none unless at
    least ``HOLD_FRACTION`` of the rows do."""
    same = np.r_[False, np.all(values[1:] == values[:-1], axis=1)]
    if same.mean() < HOLD_FRACTION:
        return np.zeros(len(values), bool)
    # runs: a fresh row and the repeats after it
    start = np.flatnonzero(~same)
    if start.size < MIN_READINGS:  # a log at rest, or too short to tell
        return np.zeros(len(values), bool)
    length = np.diff(np.r_[start, len(values)])
    typical = float(np.median(length[length > 1]))
    rest = np.repeat(length > REST_RUNS * typical, length)
    return same & ~rest


@dataclass(frozen=True)
class Preprocessing:
    """How ``preprocess`` turns a log into a data set (see the module docstring).

    rate: Hz of the grid; None: the log's own (1 / median step, to 3 digits).
    max_gap: s; None: ``DEFAULT_GAP_STEPS`` median steps.
    cutoff: Hz per signal (q, qd, tau), None (or left out) for no filter on it, ``"auto"``
        for ``DEFAULT_CUTOFF_FRACTION`` x rate; ``"auto"`` alone is that for every signal,
        ``{}`` (the default) filters nothing: the derivatives' window is chosen from the
        log's noise, and on the noise study's logs a low-pass helped TS-PENN nowhere.
    derive: ``auto`` (a logged qd is kept and qdd is its derivative; without one, qd and
        qdd from q) or ``always`` (qd and qdd from q).
    savgol_window: odd samples, or ``"auto"`` (per joint, from the log's noise);
    savgol_order: the fit's polynomial order.
    scale: per signal, ``deg``, ``rad``, a number, or one number per joint.
    """

    rate: float | None = None
    max_gap: float | None = None
    cutoff: Mapping[str, float | None] | str = field(default_factory=dict)
    derive: str = "auto"
    derivative: str = "savgol"
    savgol_window: int | str = "auto"
    savgol_order: int = DEFAULT_ORDER
    scale: Mapping[str, Any] = field(default_factory=dict)


def parse_scale(value: str, dof: int) -> float | list[float]:
    """``deg``/``rad``, a number or ``dof`` comma-separated numbers, checked."""
    text = value.strip()
    if text in UNITS:
        return UNITS[text]
    try:
        numbers = [float(v) for v in text.split(",")]
    except ValueError:
        raise DataError(f"unknown unit {value!r}: use {', '.join(UNITS)}, a factor or one "
                        f"factor per joint ({dof}, comma-separated)") from None
    if len(numbers) not in (1, dof):
        raise DataError(f"a scale takes 1 or {dof} factors (one per joint), got {len(numbers)}")
    if not all(math.isfinite(v) and v != 0 for v in numbers):
        raise DataError(f"scale factors must be finite and non-zero, got {value!r}")
    return numbers[0] if len(numbers) == 1 else numbers


def preprocess(log: JointLog, prep: Preprocessing = Preprocessing(),
               metadata: Mapping[str, Any] | None = None) -> Dataset:
    """The data set of ``log`` on a uniform grid, filtered, with qd and qdd."""
    if prep.derive not in ("auto", "always"):
        raise DataError(f"derive must be 'auto' or 'always', got {prep.derive!r}")
    if prep.derivative not in DERIVATIVES:
        raise DataError(f"derivative must be one of {', '.join(DERIVATIVES)}, got "
                        f"{prep.derivative!r}")
    check_window(prep.savgol_window, prep.savgol_order)
    if log.tau is None:
        raise DataError("the log has no torque (tau)")
    signals, factors = _scaled(log, prep.scale)
    held = {name: held_repeats(np.asarray(v)) for name, v in signals.items()
            if v is not None and not (name == "tau" and log.tau_t is not None)}
    t = np.asarray(log.t, np.float64)
    if t.size < 2:
        raise DataError(f"the log has {t.size} sample(s); it needs many more")
    steps = np.diff(t)
    if not np.all(steps > 0):
        raise DataError("the log's time stamps must increase strictly")
    median = float(np.median(steps))
    if held.get("q") is not None and held["q"].any():  # the sensor's rate, not the logger's
        median = float(np.median(np.diff(t[~held["q"]])))
    rate = float(prep.rate) if prep.rate is not None else float(f"{1.0 / median:.3g}")
    if not (math.isfinite(rate) and rate > 0):
        raise DataError(f"the rate must be a positive number of Hz, got {prep.rate}")
    max_gap = DEFAULT_GAP_STEPS * median if prep.max_gap is None else float(prep.max_gap)
    if not (max_gap > 1.0 / rate):
        raise DataError(f"max_gap ({max_gap:g} s) must exceed the grid step 1/rate "
                        f"({1.0 / rate:g} s)")
    cutoff = _cutoffs(prep.cutoff, rate)
    fewest = (prep.savgol_window if prep.savgol_window != "auto"
              else smallest_window(prep.savgol_order))
    need = max(fewest, _filter_length() if any(cutoff.values()) else 0, 4)
    cuts = np.flatnonzero(steps > max_gap)
    bounds = list(zip(np.r_[0, cuts + 1], np.r_[cuts + 1, t.size], strict=True))
    pieces, dropped = [], 0
    for start, stop in bounds:
        grid = _grid(t[start], t[stop - 1], rate)
        if grid.size < need:
            dropped += 1
            continue
        pieces.append((start, stop, grid))
    if not pieces:
        longest = max(_grid(t[a], t[b - 1], rate).size for a, b in bounds)
        raise DataError(f"no stretch of the log between gaps (> {max_gap:g} s) has the "
                        f"{need} samples at {rate:g} Hz that the filter and the derivatives "
                        f"need; the longest has {longest}")
    grids, raw = [], []
    for start, stop, grid in pieces:
        piece = _resampled(log, signals, t[start:stop], slice(start, stop), grid, need,
                           held)
        if piece is None:  # the torque topic does not cover enough of it
            dropped += 1
            continue
        grids.append(piece[0])
        raw.append(piece[1])
    if not grids:
        raise DataError("the torque topic does not overlap any stretch of the joint states "
                        "long enough to use")
    filtered = [{name: _lowpass(v, cutoff[name], rate) if cutoff.get(name) else v
                 for name, v in values.items()} for values in raw]
    from_q = "qd" not in raw[0] or prep.derive == "always"
    source = "q" if from_q else "qd"
    response = (impulse_response(lambda x: _lowpass(x, cutoff[source], rate),
                                 int(20 * rate / cutoff[source]))
                if cutoff.get(source) else None)
    made, how = {}, {}
    for deriv, name in enumerate(("qd", "qdd") if from_q else ("qdd",), start=1):
        made[name], how[name] = _derivative([v[source] for v in filtered],
                                            [v[source] for v in raw], rate, deriv, prep,
                                            response)
    qd = made.get("qd", [v.get("qd") for v in filtered])
    record = _record(log, prep, steps, cuts, max_gap, rate, cutoff, factors,
                     {"trajectories": len(grids), "dropped_short_stretches": dropped,
                      "held_repeats": {k: int(v.sum()) for k, v in held.items()}},
                     source, how)
    meta = {**(metadata or {}), "rate_hz": rate, "joints": list(log.joints), "import": record}
    return Dataset(t=np.concatenate(grids), q=np.concatenate([v["q"] for v in filtered]),
                   qd=np.concatenate(qd), qdd=np.concatenate(made["qdd"]),
                   tau_m=np.concatenate([v["tau"] for v in filtered]),
                   trajectory=np.concatenate([np.full(g.size, k, np.int64)
                                              for k, g in enumerate(grids)]),
                   metadata=meta)


def _scaled(log: JointLog, scale: Mapping[str, Any]):
    """The log's q, qd, tau with the unit scales applied, and the factors (per joint)."""
    n = log.dof
    signals = {"q": log.q, "qd": log.qd, "tau": log.tau}
    factors = {}
    for name, value in scale.items():
        if name not in SCALED:
            raise DataError(f"cannot scale {name!r}; scales apply to {', '.join(SCALED)}")
        factor = value if not isinstance(value, str) else parse_scale(value, n)
        factors[name] = np.broadcast_to(np.asarray(factor, np.float64), (n,)).tolist()
        if signals[name] is not None:
            signals[name] = signals[name] * np.asarray(factors[name])
    return signals, factors


def _resampled(log, signals, local_t, rows, grid, need, held):
    """(t, {q, qd if logged, tau}) of one stretch between gaps on its grid, through its
    fresh rows (``held``: the repeats of each signal); None if the torque topic covers
    too little of it."""
    def fresh(name):
        keep = ~held[name][rows]
        keep[0] = True
        return _resample(local_t[keep], signals[name][rows][keep], grid)

    values = {name: fresh(name) for name in ("q", "qd") if signals[name] is not None}
    if log.tau_t is None:
        values["tau"] = fresh("tau")
    else:  # the torque topic's stamps: only the part of the grid they cover
        inside = (grid >= log.tau_t[0]) & (grid <= log.tau_t[-1])
        if inside.sum() < need:
            return None
        grid = grid[inside]
        values = {k: v[inside] for k, v in values.items()}
        values["tau"] = _resample(log.tau_t, signals["tau"], grid)
    return grid, values


def _record(log, prep, steps, cuts, max_gap, rate, cutoff, factors, counts, source,
            how) -> dict:
    """What ``metadata["import"]`` says about how the data set was made."""
    gaps = steps[cuts].tolist()
    inner = steps[steps <= max_gap]
    return {
        **dict(log.source),
        "joints": list(log.joints),
        "counts": {**log.counts, "gaps": len(gaps), **counts},
        "raw": {"samples": int(steps.size + 1), "median_step_s": float(np.median(steps)),
                "step_jitter_s": float(np.std(inner)) if inner.size else 0.0,
                "longest_gap_s": max(gaps) if gaps else None},
        "rate_hz": rate, "max_gap_s": max_gap, "interpolation": "cubic spline",
        "scale": factors,
        "filter": {"kind": "butterworth", "order": FILTER_ORDER, "zero_phase": True,
                   "cutoff_hz": cutoff},
        "derived": {name: {"from": source, **record} for name, record in how.items()},
        "preprocessing": {k: (dict(v) if isinstance(v, Mapping) else v)
                          for k, v in asdict(prep).items()},
    }


def _cutoffs(spec, rate: float) -> dict[str, float | None]:
    if spec == "auto":
        return {name: DEFAULT_CUTOFF_FRACTION * rate for name in FILTERED}
    if isinstance(spec, str) or not isinstance(spec, Mapping):
        raise DataError(f"cutoff takes 'auto' or a mapping of signal to Hz, got {spec!r}")
    out: dict[str, float | None] = {name: None for name in FILTERED}
    for name, hz in spec.items():
        if name not in FILTERED:
            raise DataError(f"cannot filter {name!r}; the filter applies to "
                            f"{', '.join(FILTERED)}")
        if hz is None:
            continue
        hz = DEFAULT_CUTOFF_FRACTION * rate if hz == "auto" else float(hz)
        if not (math.isfinite(hz) and hz > 0):
            raise DataError(f"the cut-off of {name} must be a positive number of Hz, got {hz}")
        if hz >= rate / 2:
            raise DataError(f"the cut-off of {name} ({hz:g} Hz) is at or above the Nyquist "
                            f"frequency ({rate / 2:g} Hz at {rate:g} Hz); lower it or raise "
                            "the rate")
        out[name] = hz
    return out


def _filter_length() -> int:
    """Fewest samples ``sosfiltfilt`` takes with its default padding (3 x (2 sections
    + 1)), plus one."""
    sections = (FILTER_ORDER + 1) // 2
    return 3 * (2 * sections + 1) + 1


def _grid(start: float, stop: float, rate: float) -> np.ndarray:
    count = int(math.floor((stop - start) * rate + 1e-6)) + 1
    return start + np.arange(count) / rate


def _resample(t: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Cubic spline through (t, values) at ``grid`` (inside [t0, t_end]); exact at t."""
    if t.size < 4:
        return np.stack([np.interp(grid, t, v) for v in values.T], axis=1)
    return CubicSpline(t, values, axis=0)(np.clip(grid, t[0], t[-1]))


def _lowpass(values: np.ndarray, hz: float, rate: float) -> np.ndarray:
    sos = butter(FILTER_ORDER, hz, fs=rate, output="sos")
    return sosfiltfilt(sos, values, axis=0)


def _derivative(pieces, raw, rate: float, deriv: int, prep: Preprocessing, response):
    """The ``deriv``-th derivative of each stretch (samples along axis 0) and how it
    was made."""
    if prep.derivative == "savgol":
        return savgol_derivative(pieces, rate, deriv, prep.savgol_window, prep.savgol_order,
                                 raw, response)
    out = []
    for p in pieces:
        for _ in range(deriv):
            p = np.gradient(p, 1.0 / rate, axis=0)
        out.append(p)
    return out, {"method": f"gradient of the filtered signal, {deriv} time(s)"}



def join(parts: list[Dataset], metadata: Mapping[str, Any] | None = None) -> Dataset:
    """One data set of several (logs imported one by one), trajectories renumbered in
    order; the metadata is ``metadata`` or the first part's."""
    if not parts:
        raise DataError("nothing to join")
    ids, offset = [], 0
    for part in parts:
        local = np.unique(part.trajectory, return_inverse=True)[1]
        ids.append(local + offset)
        offset += int(local.max()) + 1
    return Dataset(t=np.concatenate([p.t for p in parts]),
                   q=np.concatenate([p.q for p in parts]),
                   qd=np.concatenate([p.qd for p in parts]),
                   qdd=np.concatenate([p.qdd for p in parts]),
                   tau_m=np.concatenate([p.tau_m for p in parts]),
                   trajectory=np.concatenate(ids),
                   metadata=dict(parts[0].metadata if metadata is None else metadata))
