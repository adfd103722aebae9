"""CSV logs of real robots: import with a column mapping, export at full precision."""

from __future__ import annotations

import csv
import gzip
import io
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from penndyn._io import atomic_write_text
from penndyn.data._bag import JointLog
from penndyn.data._dataset import LATENTS, SIGNALS, Dataset
from penndyn.data._derive import DEFAULT_ORDER, check_window, savgol_derivative, smallest_window
from penndyn.data._prep import Preprocessing, held_repeats, join, preprocess
from penndyn.errors import DataError

#: Default column names; ``{i}`` is the joint number (1-based by default).
DEFAULT_COLUMNS: dict[str, str] = {
    "t": "t",
    "q": "q{i}",
    "qd": "qd{i}",
    "qdd": "qdd{i}",
    "tau_m": "tau{i}",
    "trajectory": "trajectory",
    "H_qdd": "H_qdd{i}",
    "c": "c{i}",
    "g": "g{i}",
    "tau_f": "tau_f{i}",
}


@dataclass(frozen=True)
class _Table:
    """A CSV's values (rows x columns) by column name, read through ``read_csv``'s
    field patterns."""

    name: str
    values: np.ndarray
    col: dict[str, int]
    patterns: dict[str, str]
    dof: int
    index_base: int

    def joint_columns(self, field: str) -> list[str]:
        return [self.patterns[field].format(i=j + self.index_base) for j in range(self.dof)]

    def take(self, field: str, required: bool) -> np.ndarray | None:
        """The (rows, dof) block of a per-joint field; None when the log has none of its
        columns (an error if ``required``), an error when it has only some."""
        names = self.joint_columns(field)
        have = [n in self.col for n in names]
        if not any(have):
            if required:
                raise DataError(f"{self.name}: missing columns for {field}: {', '.join(names)}")
            return None
        if not all(have):
            lacking = [n for n, h in zip(names, have, strict=True) if not h]
            raise DataError(f"{self.name}: missing columns {', '.join(lacking)} for {field}")
        return self.values[:, [self.col[n] for n in names]]

    def column(self, field: str) -> np.ndarray | None:
        """A field of one column (t, trajectory); None when the log lacks it."""
        name = self.patterns[field]
        return self.values[:, self.col[name]] if name in self.col else None


def _time(tbl: _Table, rate: float | None) -> np.ndarray:
    """Time stamps (s): the time column, or made from ``rate`` (Hz) when there is none."""
    t = tbl.column("t")
    if t is not None:
        return t
    if rate is not None and rate > 0:
        return np.arange(tbl.values.shape[0]) / rate
    raise DataError(
        f"{tbl.name}: no time column {tbl.patterns['t']!r}; map it or give the rate in Hz")


def _trajectory(tbl: _Table) -> np.ndarray | None:
    """Integer trajectory ids of the rows, or None when the log has no such column."""
    raw = tbl.column("trajectory")
    if raw is None:
        return None
    if np.any(raw != np.round(raw)):
        raise DataError(f"{tbl.name}: trajectory ids must be integers")
    return raw.astype(np.int64)


def _check_pattern(field: str, pattern: str) -> None:
    """A column pattern formats with ``{i}`` (the joint number) and nothing else; a
    per-joint field's pattern names ``{i}``."""
    try:
        pattern.format(i=1)
    except (KeyError, IndexError, ValueError, AttributeError) as exc:
        raise DataError(f"column pattern {field}={pattern!r}: only {{i}} (the joint number) "
                        f"may stand in braces ({type(exc).__name__}: {exc})") from None
    if field not in ("t", "trajectory") and pattern.format(i=1) == pattern.format(i=2):
        raise DataError(f"column pattern {field}={pattern!r} must contain {{i}}, the joint "
                        "number, e.g. 'pos_{i}'")


def read_csv(
    path: str | os.PathLike[str],
    dof: int,
    columns: Mapping[str, str] | None = None,
    index_base: int = 1,
    rate: float | None = None,
    savgol_window: int | str = "auto",
    savgol_order: int = DEFAULT_ORDER,
    uniform_tolerance: float = 0.05,
    metadata: Mapping | None = None,
    preprocessing: Preprocessing | None = None,
) -> Dataset:
    """Import a CSV log (``.csv``, or gzip-compressed ``.csv.gz``) with a header row
    into a ``Dataset``.

    Args:
        path: the CSV file.
        dof: the robot's number of joints; the file must have exactly this many.
        columns: patterns overriding ``DEFAULT_COLUMNS`` per field (t, q, qd, qdd, tau_m,
            trajectory, and H_qdd, c, g, tau_f if the log has them); ``{i}`` is the joint
            number. Units must be SI (rad, rad/s, rad/s^2, N m, s).
        index_base: the number of the first joint in column names (1 or 0).
        rate: sampling rate (Hz) to make t from when the log has no time column.
        savgol_window, savgol_order: Savitzky-Golay window (samples, odd, or ``"auto"``:
            chosen per joint from the log's noise, see ``data._derive``) and polynomial
            order used to derive missing qd and qdd from q (uniform sampling needed).
        uniform_tolerance: largest relative deviation of a time step from the median
            step accepted when deriving qd and qdd.

    q and tau_m are required; qd and qdd are derived from q when absent.
    preprocessing: each trajectory of the log goes through ``preprocess`` (a uniform grid
    at its rate, gaps split, filtering, qd and qdd from q) as a bag does; then jittered
    time stamps are fine, and logged qdd and the latents are not used. Without it, a log
    whose q must be differentiated and was sampled and held (the logger faster than the
    encoders: rows repeated, see ``data._prep``) goes through ``preprocess`` unfiltered,
    its derivatives taken from the fresh rows at the sensor's rate.
    """
    source = Path(path)
    if not source.is_file():
        raise DataError(f"CSV file not found: {source}")
    if dof < 1:
        raise DataError(f"dof must be >= 1, got {dof}")
    patterns = _patterns(columns)
    header, table = _read_table(source)
    tbl = _Table(source.name, table, {name: k for k, name in enumerate(header)}, patterns,
                 dof, index_base)
    extra = patterns["q"].format(i=dof + index_base)
    if extra in tbl.col:
        raise DataError(
            f"{source.name} has a column {extra!r}: the log has more joints than dof={dof}"
        )
    q = tbl.take("q", True)
    tau_m = tbl.take("tau_m", True)
    t = _time(tbl, rate)
    traj = _trajectory(tbl)
    ids = np.zeros(t.size, np.int64) if traj is None else traj
    qd, qdd = tbl.take("qd", False), tbl.take("qdd", False)
    if preprocessing is None and (qd is None or qdd is None) and held_repeats(q).any():
        preprocessing = Preprocessing(cutoff={}, derive="auto", savgol_window=savgol_window,
                                      savgol_order=savgol_order)
    if preprocessing is not None:
        parts = [preprocess(log, preprocessing)
                 for log in _joint_logs(tbl, source, t, ids, q, qd, tau_m)]
        first = parts[0].metadata
        return join(parts, {**first, "source": str(source), "dof": dof, **(metadata or {})})
    derived: dict[str, Any] = {}
    if qd is None or qdd is None:
        d1, d2, how = _derivatives(
            q, t, ids, savgol_window, savgol_order, uniform_tolerance, source.name
        )
        if qd is None:
            qd, derived["qd"] = d1, how[0]
        if qdd is None:
            qdd, derived["qdd"] = d2, how[1]
    latents = {name: tbl.take(name, False) for name in LATENTS}
    if any(v is None for v in latents.values()):
        latents = {}
    meta = {
        "source": str(source),
        "dof": dof,
        "derived": derived,
        **(metadata or {}),
    }
    return Dataset(t=t, q=q, qd=qd, qdd=qdd, tau_m=tau_m, trajectory=traj, **latents,
                   metadata=meta)


def _patterns(columns: Mapping[str, str] | None) -> dict[str, str]:
    """``DEFAULT_COLUMNS`` with the user's overrides, each checked."""
    patterns = {**DEFAULT_COLUMNS, **(columns or {})}
    unknown = set(patterns) - set(DEFAULT_COLUMNS)
    if unknown:
        raise DataError(f"unknown column mapping fields {sorted(unknown)}")
    for field, pattern in patterns.items():
        _check_pattern(field, pattern)
    return patterns


def _joint_logs(tbl, source: Path, t, ids, q, qd, tau_m) -> list[JointLog]:
    """One ``JointLog`` per trajectory of the table, for ``preprocess`` as a bag's."""
    joints = tuple(tbl.joint_columns("q"))
    logs = []
    for tid in np.unique(ids):
        rows = ids == tid
        logs.append(JointLog(joints, t[rows], q[rows], None if qd is None else qd[rows],
                             tau_m[rows], source={"path": str(source), "storage": "csv",
                                                  "trajectory": int(tid)}))
    return logs


def write_csv(data: Dataset, path: str | os.PathLike[str]) -> Path:
    """Write ``data`` as CSV (header t, q1.., qd1.., qdd1.., tau1.., trajectory, latents)
    with 17 significant digits, so that ``read_csv`` gets every value back exactly."""
    names, blocks = ["t"], [data.t[:, None]]
    for field in (*SIGNALS, *LATENTS):
        arr = getattr(data, field)
        if arr is None:
            continue
        names += [DEFAULT_COLUMNS[field].format(i=j + 1) for j in range(data.dof)]
        blocks.append(arr)
    names.append("trajectory")
    blocks.append(data.trajectory[:, None].astype(np.float64))
    buffer = io.StringIO()
    np.savetxt(buffer, np.hstack(blocks), delimiter=",", fmt="%.17g",
               header=",".join(names), comments="")
    target = Path(path)
    atomic_write_text(target, buffer.getvalue())
    return target


def _read_table(source: Path) -> tuple[list[str], np.ndarray]:
    try:
        opened = (gzip.open(source, "rt", newline="", encoding="utf-8-sig")
                  if source.suffix == ".gz" else
                  source.open(newline="", encoding="utf-8-sig"))
        with opened as fh:
            rows = list(csv.reader(fh))
    except (OSError, EOFError) as exc:  # a damaged .gz
        raise DataError(f"{source.name}: cannot read it ({exc})") from None
    except UnicodeDecodeError as exc:
        raise DataError(f"{source.name}: not UTF-8 text (byte {exc.start}: "
                        f"{exc.object[exc.start:exc.start + 1]!r}); save the log as UTF-8 "
                        "CSV") from None
    except csv.Error as exc:
        raise DataError(f"{source.name}: not a readable CSV ({exc})") from None
    rows = [r for r in rows if r and any(cell.strip() for cell in r)]
    if len(rows) < 2:
        raise DataError(f"{source.name}: needs a header row and at least one data row")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        raise DataError(f"{source.name}: duplicate column names in the header")
    values = np.empty((len(rows) - 1, len(header)))
    for r, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise DataError(
                f"{source.name}: row {r} has {len(row)} fields, the header has {len(header)}"
            )
        try:
            values[r - 2] = [float(cell) for cell in row]
        except ValueError:
            bad = next(c for c in row if not _is_float(c))
            raise DataError(f"{source.name}: row {r} has a non-number {bad!r}") from None
    if not np.all(np.isfinite(values)):
        r, c = np.argwhere(~np.isfinite(values))[0]
        raise DataError(
            f"{source.name}: NaN or inf in column {header[c]!r} at row {r + 2}; drop or "
            "repair those rows"
        )
    return header, values


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _derivatives(q, t, ids, window, order, tolerance, name):
    """qd, qdd and how each was made (the trajectories grouped by sampling rate; the
    record is a list, one per rate, when there are several)."""
    check_window(window, order)
    fewest = window if window != "auto" else smallest_window(order)
    groups: dict[float, list[np.ndarray]] = {}
    for tid in np.unique(ids):
        idx = np.flatnonzero(ids == tid)
        if idx.size < fewest:
            raise DataError(
                f"{name}: trajectory {tid} has {idx.size} samples, fewer than the Savitzky-"
                f"Golay window {fewest}; give qd and qdd columns or a smaller window"
            )
        dt = np.diff(t[idx])
        step = float(np.median(dt))
        if step <= 0:
            raise DataError(f"{name}: time stamps must increase")
        if np.max(np.abs(dt - step)) > tolerance * step:
            raise DataError(
                f"{name}: time steps range from {dt.min():.6g} to {dt.max():.6g} s; deriving "
                "qd and qdd needs uniform sampling: resample the log or give qd and qdd"
            )
        groups.setdefault(float(f"{1.0 / step:.6g}"), []).append(idx)
    qd, qdd = np.empty_like(q), np.empty_like(q)
    how: list[list[dict[str, Any]]] = [[], []]
    for rate, members in groups.items():
        for k, out in enumerate((qd, qdd)):
            parts, record = savgol_derivative([q[i] for i in members], rate, k + 1, window,
                                              order)
            for i, part in zip(members, parts, strict=True):
                out[i] = part
            how[k].append({**record, "rate_hz": rate} if len(groups) > 1 else record)
    return qd, qdd, [h[0] if len(h) == 1 else h for h in how]
