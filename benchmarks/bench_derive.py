"""qd and qdd derived from a noisy q: the chosen Savitzky-Golay window against every
fixed window (an oracle that knows the truth picks the best per joint) and against the
old fixed default (15 samples, order 3).

The log is the noise study's: robot-friction simulated as for Fig. 5 (via points with
holds, 100 Hz), q measured with Gaussian noise of each level. Errors are RMS over the
samples at least 50 from a trajectory's ends, against the simulator's qd and qdd, the
mean over the joints.

    python benchmarks/bench_derive.py [--trajectories 10] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from penndyn.data import savgol_derivative
from penndyn.data._derive import DEFAULT_ORDER, candidate_windows
from penndyn.reproduce._common import Budget, training_data

LEVELS = (0.0, 1e-5, 1e-4, 1e-3, 3e-3)


def _rms(parts, truth, data):
    err = [p[50:-50] - truth[data.trajectory == i][50:-50]
           for p, i in zip(parts, data.trajectory_ids, strict=True)]
    return np.sqrt(np.mean(np.concatenate(err) ** 2, axis=0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=10)
    ap.add_argument("--json")
    args = ap.parse_args()
    data = training_data("robot-friction",
                         Budget.full(trajectories=args.trajectories, static_poses=True), 0)
    rows = []
    print("| q std (rad) | derivative | chosen windows | chosen RMS | oracle windows | "
          "oracle RMS | chosen / oracle | 15, order 3 RMS | choice s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for q_std in LEVELS:
        rng = np.random.default_rng(0)
        pieces = [data.q[data.trajectory == i]
                  + q_std * rng.standard_normal(data.q[data.trajectory == i].shape)
                  for i in data.trajectory_ids]
        for deriv, name in ((1, "qd"), (2, "qdd")):
            truth = getattr(data, name)
            started = time.perf_counter()
            out, record = savgol_derivative(pieces, 100.0, deriv)
            seconds = time.perf_counter() - started
            chosen = _rms(out, truth, data)
            fixed = {w: _rms(savgol_derivative(pieces, 100.0, deriv, w)[0], truth, data)
                     for w in candidate_windows(DEFAULT_ORDER, 400, 100.0)}
            best = [min(fixed, key=lambda w, j=j: fixed[w][j]) for j in range(data.dof)]
            oracle = np.array([fixed[w][j] for j, w in enumerate(best)])
            old = _rms(savgol_derivative(pieces, 100.0, deriv, 15, 3)[0], truth, data)
            row = {"q_std": q_std, "derivative": name, "windows": record["window"],
                   "rms": chosen.mean(), "oracle_windows": best, "oracle_rms": oracle.mean(),
                   "old_rms": old.mean(), "choice_seconds": seconds}
            rows.append(row)
            print(f"| {q_std:g} | {name} | {record['window']} | {row['rms']:.4g} | {best} | "
                  f"{row['oracle_rms']:.4g} | {row['rms'] / row['oracle_rms']:.2f} | "
                  f"{row['old_rms']:.4g} | {seconds:.2f} |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"trajectories": args.trajectories, "rows": rows}, fh, indent=1,
                      default=float)


if __name__ == "__main__":
    main()
