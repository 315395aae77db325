"""Figures without pyplot: ``new_figure`` builds a ``matplotlib.figure.Figure`` directly, so
nothing in nanocal switches the global backend or keeps figures alive in pyplot's registry.
A notebook shows such a figure by evaluating it; ``fig.savefig`` writes it on any backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

FIGURE_DPI = 110


@dataclass(frozen=True)
class FigureItem:
    """One figure of a result: a file name stem, a title and caption for reports, the Figure."""

    name: str
    title: str
    caption: str
    figure: Any  # matplotlib.figure.Figure


def new_figure(nrows: int = 1, ncols: int = 1, **kw: Any):
    """(fig, axes) like ``pyplot.subplots(nrows, ncols, **kw)``, but a plain Figure outside pyplot.

    ``figsize`` and ``layout`` (default "constrained") go to the Figure, the rest (``sharex``,
    ``gridspec_kw``, ...) to ``Figure.subplots``.
    """
    from matplotlib.figure import Figure

    fig_kw = {k: kw.pop(k) for k in ("figsize", "dpi", "layout") if k in kw}
    fig_kw.setdefault("layout", "constrained")
    fig = Figure(**fig_kw)
    return fig, fig.subplots(nrows, ncols, **kw)


def close_figure(fig: Any) -> None:
    """Release a figure's memory (a plain Figure needs nothing; a pyplot figure is closed)."""
    import sys

    plt = sys.modules.get("matplotlib.pyplot")
    if plt is not None:
        try:
            plt.close(fig)
        except Exception:  # a Figure not managed by pyplot needs no closing
            pass
