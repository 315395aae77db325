"""Figures without pyplot: ``new_figure`` builds a ``matplotlib.figure.Figure`` directly, so
nothing in nanocal switches the global backend or keeps figures alive in pyplot's registry.
A notebook shows such a figure by evaluating it; ``fig.savefig`` writes it on any backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["FIGURE_DPI", "FigureItem", "new_figure", "length_unit", "magnitude_db", "bode_axes", "legend",
           "close_figure"]

FIGURE_DPI = 110


@dataclass(frozen=True)
class FigureItem:
    """One figure of a result: a file name stem, a title and caption for reports, the Figure."""

    name: str
    title: str
    caption: str
    figure: Figure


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


#: the length units an axis may be shown in, smallest first: (name, factor from metres)
LENGTH_UNITS = (("nm", 1e9), ("µm", 1e6), ("mm", 1e3))


def length_unit(values_m: Any) -> tuple[float, str]:
    """(factor, unit) to show lengths given in metres: the smallest of nm, µm, mm in which the
    largest finite |value| stays below 1000 (a residual of 0.2 mm is shown as 200 µm, not as
    200 000 nm); nm for an all-zero or empty trace."""
    import numpy as np

    v = np.abs(np.asarray(values_m, dtype=float)).ravel()
    v = v[np.isfinite(v)]
    peak = float(v.max()) if v.size else 0.0
    for unit, factor in LENGTH_UNITS:
        if peak * factor < 1000.0:
            return factor, unit
    return LENGTH_UNITS[-1][1], LENGTH_UNITS[-1][0]


def magnitude_db(h: Any):
    """20 log10 |h| [dB], NaN where |h| is 0 (the one magnitude scale of every frequency response)."""
    import numpy as np

    mag = np.abs(np.asarray(h))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(mag > 0, 20.0 * np.log10(np.where(mag > 0, mag, 1.0)), np.nan)


def bode_axes(mag_ax: Any, phase_ax: Any, unit: str = "m/V") -> None:
    """The one frequency-response convention of every report: magnitude in dB re 1 ``unit``
    (m/V for the plant), phase in degrees, logarithmic frequency axis in Hz."""
    for ax in (mag_ax, phase_ax):
        ax.set_xscale("log")
        ax.grid(True, which="both", alpha=0.3)
    mag_ax.set_ylabel(f"magnitude [dB re 1 {unit}]")
    phase_ax.set_ylabel("phase [deg]")
    phase_ax.set_xlabel("frequency [Hz]")


def legend(ax: Any, **kw: Any):
    """``ax.legend`` with one entry per label (lines drawn repeatedly, e.g. one vertical line per
    resonance, all carry the same label and are listed once)."""
    handles, labels = ax.get_legend_handles_labels()
    seen: dict[str, Any] = {}
    for h, lab in zip(handles, labels):
        seen.setdefault(lab, h)
    return ax.legend(list(seen.values()), list(seen), **kw)


def close_figure(fig: Any) -> None:
    """Release a figure's memory (a plain Figure needs nothing; a pyplot figure is closed)."""
    import sys

    plt = sys.modules.get("matplotlib.pyplot")
    if plt is not None:
        try:
            plt.close(fig)
        except Exception:  # a Figure not managed by pyplot needs no closing
            pass
