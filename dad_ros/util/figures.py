"""Figures people look at: drawn without pyplot's global state, saved atomically, released.

`new_figure` gives a plain `matplotlib.figure.Figure`: no backend is chosen (so a library
function never calls `matplotlib.use`, which would change the caller's backend) and no pyplot
registry keeps it alive. `save_figure` writes it through `atomic_path` (a reader sees the old
PNG or the new one) and releases it even when drawing or writing fails; a figure that pyplot
made (the caller's own) is closed there too.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from dad_ros.util.atomic import PathLike, atomic_path

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def new_figure(figsize: tuple[float, float] | None = None, dpi: float | None = None
               ) -> Figure:
    """A Figure (inches, dots per inch; None: matplotlib's defaults) that only the caller holds."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=dpi)


def save_figure(fig: Figure, path: PathLike, dpi: float = 100) -> Path:
    """Write `fig` to `path` atomically (format from the suffix) and release it.

    Raises:
        OSError: the folder cannot be created or the file not replaced (`path` is untouched).

    """
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        if getattr(fig.canvas, 'manager', None) is not None:  # a pyplot figure
            import matplotlib.pyplot as plt

            plt.close(fig)
        else:
            fig.clear()
    return path
