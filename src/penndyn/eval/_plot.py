"""Pictures of a model's latent terms against the ground truth."""

from __future__ import annotations

import os
from pathlib import Path

from penndyn._plotting import pyplot, save_png
from penndyn.data import Dataset
from penndyn.models import LagrangianModel


def plot_latents(
    model: LagrangianModel, data: Dataset, path: str | os.PathLike[str], seconds: float = 20.0
) -> Path:
    """PNG of tau_m, g and f per joint (model dashed, truth solid) over the first
    ``seconds`` of the first trajectory of ``data``."""
    plt = pyplot()

    from penndyn.eval import predictions  # noqa: PLC0415

    first = data.trajectory == data.trajectory_ids[0]
    first &= data.t <= data.t[first][0] + seconds
    part = data.select(first)
    pred = predictions(model, part)
    rows = [("tau_m", "tau_m", "motor torque")]
    if part.has_latents:
        rows += [("g", "g", "gravity g"), ("f", "tau_f", "friction")]
    fig, axes = plt.subplots(len(rows), part.dof, figsize=(3.6 * part.dof, 2.4 * len(rows)),
                             sharex=True, squeeze=False)
    t = part.t - part.t[0]
    for r, (ours, theirs, label) in enumerate(rows):
        for j in range(part.dof):
            ax = axes[r, j]
            ax.plot(t, getattr(part, theirs)[:, j], "k", lw=1.4, label="truth")
            ax.plot(t, pred[ours][:, j], "r--", lw=1.1, label=model.config.kind)
            ax.grid(alpha=0.3)
            if r == 0:
                ax.set_title(f"joint {j + 1}")
            if j == 0:
                ax.set_ylabel(f"{label} (N m)")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize="small")
    fig.suptitle(f"{model.config.kind} (alpha {model.config.alpha:g}) against ground truth")
    fig.tight_layout()
    return save_png(fig, path, dpi=100)


__all__ = ["plot_latents"]
