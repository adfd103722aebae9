"""The ``Dataset`` type: joint data with optional ground-truth latent terms."""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from penndyn._io import atomic_open
from penndyn.errors import DataError

#: Signals every data set has, each of shape (samples, dof).
SIGNALS = ("q", "qd", "qdd", "tau_m")
#: Ground-truth latent terms a simulated data set also has: inertia torque H qdd,
#: Coriolis/centripetal c, gravity g and friction tau_f, each (samples, dof).
LATENTS = ("H_qdd", "c", "g", "tau_f")
UNITS = {
    "t": "s", "q": "rad", "qd": "rad/s", "qdd": "rad/s^2",
    "tau_m": "N m", "H_qdd": "N m", "c": "N m", "g": "N m", "tau_f": "N m",
}
FORMAT = "penndyn-dataset-1"
#: A sample is static (qd = qdd = 0 up to noise, TS-PENN's step 1) within these, by
#: default: |qd| <= 1e-3 rad/s and |qdd| <= 1e-2 rad/s^2 on every joint.
STATIC_SPEED_TOL = 1e-3
STATIC_ACCEL_TOL = 1e-2


@dataclass(frozen=True, eq=False)
class Dataset:
    """Samples of a robot's motion: t (s), q (rad), qd (rad/s), qdd (rad/s^2), tau_m (N m).

    Every signal has shape (samples, dof); ``t`` and ``trajectory`` (an integer id per
    sample) have shape (samples,). The latent terms ``H_qdd``, ``c``, ``g``, ``tau_f``
    (N m) are present when known (simulated data) and ``None`` otherwise; then
    ``tau_m + tau_f = H_qdd + c + g``. ``metadata`` is a JSON-able dict (robot, rate,
    generator settings, seed, ...).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau_m: np.ndarray
    trajectory: np.ndarray | None = None
    H_qdd: np.ndarray | None = None
    c: np.ndarray | None = None
    g: np.ndarray | None = None
    tau_f: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        if t.ndim != 1 or t.size == 0:
            raise DataError(f"t must be a non-empty 1-D array, got shape {t.shape}")
        n_samples = t.size
        q = np.asarray(self.q, dtype=np.float64)
        if q.ndim != 2 or q.shape[0] != n_samples or q.shape[1] == 0:
            raise DataError(f"q must have shape ({n_samples}, dof), got {q.shape}")
        shape = q.shape
        arrays = {"t": t}
        for name in (*SIGNALS, *LATENTS):
            value = getattr(self, name)
            if value is None:
                if name in SIGNALS:
                    raise DataError(f"data set needs {name}")
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != shape:
                raise DataError(f"{name} must have shape {shape} like q, got {arr.shape}")
            arrays[name] = arr
        present = [n for n in LATENTS if n in arrays]
        if present and len(present) != len(LATENTS):
            raise DataError(f"latent terms must come together ({', '.join(LATENTS)})")
        for name, arr in arrays.items():
            if not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0]
                raise DataError(f"{name} contains NaN or inf (first at sample {bad[0]})")
        traj = np.zeros(n_samples, np.int64) if self.trajectory is None else self.trajectory
        traj = np.asarray(traj)
        if traj.shape != (n_samples,) or not np.issubdtype(traj.dtype, np.integer):
            raise DataError(f"trajectory must be {n_samples} integer ids, got {traj.shape}")
        arrays["trajectory"] = traj.astype(np.int64)
        for name, arr in arrays.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        _check_time(t, arrays["trajectory"])
        object.__setattr__(self, "metadata", dict(self.metadata))

    # -- shape ---------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        """Number of joints."""
        return int(self.q.shape[1])

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def has_latents(self) -> bool:
        """Whether the ground-truth latent terms are known."""
        return self.g is not None

    @property
    def trajectory_ids(self) -> np.ndarray:
        """The distinct trajectory ids, in order of first appearance."""
        _, first = np.unique(self.trajectory, return_index=True)
        return self.trajectory[np.sort(first)]

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays present, by name (t, signals, trajectory, latents when known)."""
        names = ("t", *SIGNALS, "trajectory", *LATENTS)
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    # -- selection -----------------------------------------------------------------------
    def select(self, mask_or_index: np.ndarray) -> Dataset:
        """The samples picked by a boolean mask or an index array, metadata kept."""
        idx = np.asarray(mask_or_index)
        if idx.dtype == bool and idx.shape != self.t.shape:
            raise DataError(f"mask must have shape {self.t.shape}, got {idx.shape}")
        if idx.size == 0 or (idx.dtype == bool and not idx.any()):
            raise DataError("selection is empty")
        picked = {n: a[idx] for n, a in self.arrays().items()}
        return replace(self, **picked)

    def static(self, speed_tol: float = STATIC_SPEED_TOL,
               accel_tol: float = STATIC_ACCEL_TOL) -> Dataset:
        """Samples at rest: every |qd| <= speed_tol (rad/s) and |qdd| <= accel_tol (rad/s^2).

        There tau_m = g(q) up to the thresholds' residual. Raises ``DataError`` saying how
        many samples are near rest when none qualifies.
        """
        mask = self.static_mask(speed_tol, accel_tol)
        if not mask.any():
            speed = np.max(np.abs(self.qd), axis=1)
            accel = np.max(np.abs(self.qdd), axis=1)
            raise DataError(
                f"no static samples with |qd| <= {speed_tol} rad/s and |qdd| <= {accel_tol} "
                f"rad/s^2 (smallest max |qd| is {speed.min():.3g}, smallest max |qdd| is "
                f"{accel.min():.3g}); loosen the thresholds or record holds at rest"
            )
        return self.select(mask)

    def static_mask(self, speed_tol: float = STATIC_SPEED_TOL,
                    accel_tol: float = STATIC_ACCEL_TOL) -> np.ndarray:
        """Boolean mask of the static samples (see ``static``)."""
        if speed_tol < 0 or accel_tol < 0:
            raise DataError("static thresholds must be >= 0")
        return np.all(np.abs(self.qd) <= speed_tol, axis=1) & np.all(
            np.abs(self.qdd) <= accel_tol, axis=1
        )

    def split(
        self, fractions: tuple[float, float, float] = (0.7, 0.15, 0.15), seed: int = 0
    ) -> tuple[Dataset, Dataset, Dataset]:
        """Train, validation and test sets by whole trajectories (never shuffled samples).

        Trajectories are shuffled with ``seed`` and dealt out so that each part gets
        about its fraction of the samples and at least one trajectory. A single long
        recording must first be cut with ``segment``.
        """
        fr = np.asarray(fractions, dtype=float)
        if fr.shape != (3,) or np.any(fr <= 0) or not np.isclose(fr.sum(), 1.0):
            raise DataError(f"fractions must be three positive numbers summing to 1, got {fr}")
        ids = self.trajectory_ids
        if ids.size < 3:
            raise DataError(
                f"splitting by trajectory needs >= 3 trajectories, this data set has "
                f"{ids.size}; cut it first with Dataset.segment(seconds) or simulate more"
            )
        order = np.random.default_rng(seed).permutation(ids)
        sizes = np.array([np.sum(self.trajectory == i) for i in order], dtype=float)
        cum = np.cumsum(sizes) / sizes.sum()
        # Trajectory j goes to the part whose cumulative fraction its midpoint falls in.
        part = np.searchsorted(np.cumsum(fr), cum - sizes / sizes.sum() / 2)
        part = np.minimum(part, 2)
        for p in range(3):  # every part gets at least one trajectory
            if not np.any(part == p):
                donor = np.bincount(part, minlength=3).argmax()
                j = np.flatnonzero(part == donor)[-1 if p > donor else 0]
                part[j] = p
        return tuple(self.select(np.isin(self.trajectory, order[part == p])) for p in range(3))

    def segment(self, seconds: float) -> Dataset:
        """Cut every trajectory into pieces of ``seconds`` (s), each with a new id."""
        if not seconds > 0:
            raise DataError(f"segment length must be > 0 s, got {seconds}")
        new = np.empty_like(self.trajectory)
        next_id = 0
        for tid in self.trajectory_ids:
            idx = np.flatnonzero(self.trajectory == tid)
            piece = np.floor((self.t[idx] - self.t[idx[0]]) / seconds).astype(np.int64)
            new[idx] = next_id + piece
            next_id += int(piece.max()) + 1
        return replace(self, trajectory=new)

    # -- summary -------------------------------------------------------------------------
    def summary(self, speed_tol: float = STATIC_SPEED_TOL,
                accel_tol: float = STATIC_ACCEL_TOL) -> dict[str, Any]:
        """Counts and per-joint RMS of each signal, JSON-able."""
        out: dict[str, Any] = {
            "samples": len(self),
            "dof": self.dof,
            "trajectories": int(self.trajectory_ids.size),
            "duration_s": float(sum(
                np.ptp(self.t[self.trajectory == i]) for i in self.trajectory_ids
            )),
            "static_samples": int(self.static_mask(speed_tol, accel_tol).sum()),
            "static_thresholds": {"speed_rad_s": speed_tol, "accel_rad_s2": accel_tol},
            "has_latents": self.has_latents,
            "rms": {
                name: np.sqrt(np.mean(arr**2, axis=0)).tolist()
                for name, arr in self.arrays().items()
                if name not in ("t", "trajectory")
            },
            "units": {k: v for k, v in UNITS.items() if k == "t" or getattr(self, k) is not None},
        }
        for key in ("robot", "rate_hz", "tracking_rms_rad"):
            if key in self.metadata:
                out[key] = self.metadata[key]
        return out

    # -- files ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the data set to ``path`` (.npz, float64, plus JSON metadata) atomically."""
        target = Path(path)
        if target.suffix != ".npz":
            raise DataError(f"data sets are saved as .npz, got {target.name}")
        meta = {**self.metadata, "format": FORMAT, "units": UNITS}
        try:
            meta_json = json.dumps(meta, sort_keys=True)
        except TypeError as exc:
            raise DataError(f"metadata is not JSON-serialisable: {exc}") from None
        buffer = io.BytesIO()
        np.savez(buffer, metadata=np.array(meta_json), **self.arrays())
        with atomic_open(target) as fh:
            fh.write(buffer.getbuffer())
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Dataset:
        """Read a data set written by ``save`` (no pickles are ever loaded)."""
        source = Path(path)
        if not source.is_file():
            raise DataError(f"data set not found: {source}")
        try:
            with np.load(source, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise DataError(f"{source} is not a readable .npz data set ({exc})") from None
        missing = [k for k in ("t", *SIGNALS) if k not in arrays]
        if missing:
            raise DataError(f"{source} lacks the arrays {', '.join(missing)}")
        meta: dict[str, Any] = {}
        if "metadata" in arrays:
            try:
                meta = json.loads(str(arrays.pop("metadata")))
            except json.JSONDecodeError as exc:
                raise DataError(f"{source} has malformed metadata: {exc}") from None
        known = {f.name for f in fields(cls)} - {"metadata"}
        return cls(**{k: v for k, v in arrays.items() if k in known}, metadata=meta)


def _check_time(t: np.ndarray, trajectory: np.ndarray) -> None:
    for tid in np.unique(trajectory):
        tt = t[trajectory == tid]
        if tt.size > 1 and np.any(np.diff(tt) <= 0):
            k = int(np.flatnonzero(np.diff(tt) <= 0)[0]) + 1
            raise DataError(
                f"time stamps must increase within each trajectory; trajectory {tid} goes "
                f"from {tt[k - 1]!r} to {tt[k]!r} s at its sample {k}"
            )
