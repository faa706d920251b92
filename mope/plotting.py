"""Plotting primitives every mope figure shares: a bare figure, the axis style, the colours, a safe PNG write.

Figures are bare :class:`matplotlib.figure.Figure` objects, never pyplot's: there is no global backend
state to set up, and ``savefig`` renders through Agg whatever backend the process has. matplotlib is
imported only when a figure is made, so importing a module that plots costs nothing until it does.
Used by the report (:mod:`mope.report`) and the expert learning curve (:mod:`mope.experts.curve`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from mope.io import atomic_write

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def figure(width: float, height: float, *, layout: str | None = "constrained", dpi: float | None = None) -> Figure:
    """A bare figure (no pyplot), rendered through Agg when saved.

    Args:
        width, height: size in inches.
        layout: matplotlib's layout engine (``None``: none, e.g. to call ``tight_layout`` later).
        dpi: the figure's resolution (``None``: matplotlib's default).

    Returns:
        The empty figure.
    """
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=dpi, layout=layout)


def label_axes(ax: Axes, xlabel: str, ylabel: str, ylim: tuple[float, float]) -> None:
    """The axis labels, limits and light grid every mope figure uses."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)


def colors(n: int) -> list:
    """``n`` colours of the qualitative ``tab10`` palette, repeating after ten.

    Returns:
        RGBA tuples, one per line or bar group.
    """
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(k % 10) for k in range(n)]


def write_png(path: str | Path, fig: Figure, dpi: float | str = "figure") -> Path:
    """Saves ``fig`` as PNG to ``path`` through a temporary sibling and a rename (see :func:`mope.io.atomic_write`).

    Args:
        path: the PNG file; its folder is made if missing.
        fig: the figure to render.
        dpi: resolution of the file (``"figure"``: the figure's own).

    Returns:
        ``path``.
    """
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
