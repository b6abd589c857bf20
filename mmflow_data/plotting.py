"""The one matplotlib entry point: pyplot on the Agg backend, loaded only when a plot is
drawn, and figures written atomically as PNG."""

from __future__ import annotations

from pathlib import Path

from .files import atomic_write


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    # deferred: loads matplotlib (1.6 s to import), which only the commands that draw need
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after the backend is chosen

    return plt


def save_figure(fig, out_png: Path, dpi: int = 100) -> Path:
    """Lay out, write atomically as PNG and close a figure; returns the path."""
    fig.tight_layout()
    atomic_write(out_png, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
    pyplot().close(fig)
    return out_png
