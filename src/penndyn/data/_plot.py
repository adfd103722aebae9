"""A picture of a data set: joint motion, motor torque and the latent terms over time."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from penndyn._plotting import pyplot, save_png
from penndyn.data._dataset import Dataset


def plot_dataset(
    data: Dataset, path: str | os.PathLike[str], trajectory: int | None = None
) -> Path:
    """Save a PNG of one trajectory (the first by default): q, tau_m and, when known,
    g and tau_f per joint against time."""
    plt = pyplot()

    tid = int(data.trajectory_ids[0] if trajectory is None else trajectory)
    mask = data.trajectory == tid
    t = data.t[mask]
    rows = [("q (rad)", data.q), ("tau_m (N m)", data.tau_m)]
    if data.has_latents:
        rows += [("g (N m)", data.g), ("tau_f (N m)", data.tau_f)]
    fig, axes = plt.subplots(len(rows), 1, figsize=(9, 2.2 * len(rows)), sharex=True)
    static = data.static_mask()[mask]
    for ax, (label, arr) in zip(np.atleast_1d(axes), rows, strict=True):
        for j in range(data.dof):
            ax.plot(t, arr[mask, j], lw=1, label=f"joint {j + 1}")
        if static.any():
            ax.fill_between(t, 0, 1, where=static, transform=ax.get_xaxis_transform(),
                            color="0.85", step="mid", label="static")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(loc="upper right", fontsize="small", ncol=data.dof + 1)
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    robot = data.metadata.get("robot", "data set")
    fig.suptitle(f"{robot}: trajectory {tid}")
    fig.tight_layout()
    return save_png(fig, path, dpi=110)
