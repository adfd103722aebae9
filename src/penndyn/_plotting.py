"""Matplotlib without a screen, and PNG files written atomically."""

from __future__ import annotations

import io
import os
from pathlib import Path

from penndyn._io import atomic_write_bytes


def pyplot():
    """matplotlib.pyplot on the Agg backend (imported only when a plot is made)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def save_png(fig, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Write ``fig`` to ``path`` as PNG atomically and close it."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    pyplot().close(fig)
    target = Path(path)
    atomic_write_bytes(target, buffer.getvalue())
    return target
