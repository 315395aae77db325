"""Cross-axis coupling (chapter 7): the x force a second-axis displacement y adds.

From settled closed-loop records that carry `position_y_m` (the y screw held still), each x target
gets the regression line of the settled x force against y (Table 7.1: slope, intercept,
correlation R, Delta F at the largest y), set beside eq. 7.5. The coupling scale is the
least-squares factor between the measured force increase F(y) - F(0) and eq. 7.5.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from nanocal.errors import InputError
from nanocal.model import StageModel

if TYPE_CHECKING:
    from nanocal.plotting import FigureItem
    from nanocal.records import Record

__all__ = ["CouplingLine", "CouplingResult", "line_fit", "settled_points", "analyse_points", "analyse_records",
           "table_7_1_lines", "coupling_figure", "DEFAULT_X_TARGETS_M", "DEFAULT_Y_M"]


@dataclass
class CouplingLine:
    """One x target of Table 7.1: the regression line of the settled x force [N] against y [m]."""

    x_m: float
    slope_N_per_m: float
    intercept_N: float
    r: float
    delta_F_at_ymax_N: float
    y_max_m: float
    theory_delta_F_N: float  # eq. 7.5 at (x, y_max)


def line_fit(y: np.ndarray, F: np.ndarray) -> tuple[float, float, float]:
    """(slope, intercept, R) of F against y."""
    slope, intercept = np.polyfit(y, F, 1)
    r = float(np.corrcoef(y, F)[0, 1]) if np.std(F) > 0 and np.std(y) > 0 else float("nan")
    return float(slope), float(intercept), r


def analyse_points(points: list[tuple[float, float, float, float]], model: StageModel) -> tuple[list[CouplingLine], dict]:
    """points: (x target [m], settled x [m], y [m], settled x force [N]).

    Records of one target may settle at slightly different x (the integrator is still taking up
    the coupling force); each force is moved to the target along the model's local stiffness
    (eq. 3.19), so that the line against y holds the spring's share out.
    """
    from nanocal.flexure import cross_coupling_force, stiffness

    groups: dict[float, list[tuple[float, float]]] = {}
    for x, xbar, y, f in points:
        kt = float(stiffness(x, model.flexure, model.force_law))
        groups.setdefault(round(x, 9), []).append((y, f - kt * (xbar - x)))
    lines = []
    meas, theo = [], []
    for x, rows in sorted(groups.items(), key=lambda kv: (kv[0] < 0, abs(kv[0]))):
        ys = np.array([r[0] for r in rows])
        fs = np.array([r[1] for r in rows])
        if np.unique(ys).size < 2:
            raise InputError(f"x = {x * 1e3:g} mm: the records need at least two different y displacements")
        slope, intercept, r = line_fit(ys, fs)
        ymax = float(np.max(np.abs(ys)))
        th = float(cross_coupling_force(x, ymax, model.flexure))
        lines.append(CouplingLine(x, slope, intercept, r, abs(slope * ymax), ymax, th))
        f0 = fs[np.argmin(np.abs(ys))]
        for yy, ff in zip(ys, fs):
            meas.append(ff - f0)
            theo.append(float(cross_coupling_force(x, yy, model.flexure)) - float(cross_coupling_force(x, ys[np.argmin(np.abs(ys))], model.flexure)))
    meas, theo = np.array(meas), np.array(theo)
    denom = float(theo @ theo)
    scale = float(meas @ theo / denom) if denom > 0 else float("nan")
    resid = meas - scale * theo
    dof = max(meas.size - 1, 1)
    sd = float(np.sqrt(resid @ resid / dof / denom)) if denom > 0 else float("nan")
    return lines, {"scale": scale, "scale_sd": sd, "n_points": int(meas.size)}


def table_7_1_lines(model: StageModel) -> list[CouplingLine]:
    """The shipped Table 7.1 as given: each regression line's Delta F at Y = 2 mm beside eq. 7.5."""
    from nanocal.flexure import cross_coupling_force, load_table_7_1

    t = load_table_7_1()
    out = []
    for _, row in t.iterrows():
        x = float(row["x_m"])
        out.append(CouplingLine(x, float(row["slope_N_per_m"]), float(row["intercept_N"]), float(row["R"]),
                                abs(float(row["slope_N_per_m"])) * 2e-3, 2e-3,
                                float(cross_coupling_force(x, 2e-3, model.flexure))))
    return out


#: the x targets [m] and y displacements [m] of a simulated cross-coupling test (those of Table 7.1)
DEFAULT_X_TARGETS_M = (5e-5, 1e-4, 2e-4, 4e-4, 6e-4, 8e-4, 9e-4, 1e-3, -5e-5, -1e-4, -2e-4, -4e-4, -6e-4, -8e-4, -9e-4, -1e-3)
DEFAULT_Y_M = (0.0, 0.5e-3, 1.0e-3, 1.5e-3, 2.0e-3)


@dataclass(frozen=True)
class CouplingResult:
    """A cross-coupling analysis (chapter 7; ``nanocal.cross_coupling``, ``nanocal cross-coupling``).

    ``mode`` says where the lines come from ("records", "simulated" or "table 7.1 (thesis, as
    given)"); ``lines`` one CouplingLine per x target (Table 7.1's layout beside eq. 7.5);
    ``coupling_scale`` the least-squares factor between the measured force increase and eq. 7.5
    ({"scale", "scale_sd", "n_points"}; None for Table 7.1); ``simulated_coupling_scale`` the
    factor the simulator used (None unless simulated); ``records`` the records analysed and
    ``simulated`` (x [m], y [m], Record) of each simulated one. ``to_dict()`` holds the keys of
    the JSON of ``nanocal cross-coupling`` but for those the command adds (reading, report, warnings).
    """

    mode: str
    lines: list[CouplingLine]
    coupling_scale: dict | None
    model: StageModel = field(repr=False)
    simulated_coupling_scale: float | None = None
    records: list[Record] = field(default_factory=list, repr=False)
    simulated: list[tuple[float, float, Record]] = field(default_factory=list, repr=False)

    def to_dict(self) -> dict:
        """mode, lines (x_m, slope_N_per_m, intercept_N, r, delta_F_at_ymax_N, y_max_m,
        theory_delta_F_N), coupling_scale and simulated_coupling_scale."""
        return {
            "mode": self.mode,
            "lines": [{"x_m": ln.x_m, "slope_N_per_m": ln.slope_N_per_m, "intercept_N": ln.intercept_N, "r": ln.r,
                       "delta_F_at_ymax_N": ln.delta_F_at_ymax_N, "y_max_m": ln.y_max_m,
                       "theory_delta_F_N": ln.theory_delta_F_N} for ln in self.lines],
            "coupling_scale": None if self.coupling_scale is None else dict(self.coupling_scale),
            "simulated_coupling_scale": self.simulated_coupling_scale,
        }

    def figures(self) -> list[FigureItem]:
        """The force increase against X, measured and eq. 7.5 (nanocal.plotting.FigureItem)."""
        return [coupling_figure(self.model, self.lines)]


def settled_points(recs, model: StageModel) -> list[tuple[float, float, float, float]]:
    """(x target [m], settled x [m], mean y [m], settled x force [N]) of each closed-loop record
    with a ``position_y_m`` column (the second axis held still)."""
    from nanocal.analysis.feedforward import settled_point

    points = []
    for rec in recs:
        if not rec.has_column("position_y_m"):
            raise InputError(f"{rec.path or rec.source}: column 'position_y_m' is missing; cross-coupling needs the "
                             "second axis's displacement")
        p = settled_point(rec, model)
        points.append((p.target_m, p.position_m, float(np.mean(rec.column("position_y_m"))), p.force_N))
    return points


def analyse_records(recs, model: StageModel, mode: str = "records") -> CouplingResult:
    """The coupling lines of settled closed-loop records with ``position_y_m`` (see analyse_points)."""
    recs = list(recs)
    lines, scale_fit = analyse_points(settled_points(recs, model), model)
    return CouplingResult(mode, lines, scale_fit, model, records=recs)


def coupling_figure(model: StageModel, lines: list[CouplingLine]) -> FigureItem:
    """|Delta F_x| [N] at y_max against X [mm]: the lines' values beside eq. 7.5 (Fig. 7.3's section)."""
    from nanocal import flexure
    from nanocal.plotting import FigureItem, new_figure

    fig, ax = new_figure(figsize=(8, 4.5))
    x = np.array([ln.x_m for ln in lines])
    order = np.argsort(x)
    ax.plot(x[order] * 1e3, np.array([ln.delta_F_at_ymax_N for ln in lines])[order], "o-",
            label="measured ΔF at y_max (line fit)")
    xx = np.linspace(-1.1e-3, 1.1e-3, 221)
    ymax = max(ln.y_max_m for ln in lines)
    ax.plot(xx * 1e3, np.abs(flexure.cross_coupling_force(xx, ymax, model.flexure)), "--",
            label=f"eq. 7.5 at y = {ymax * 1e3:g} mm")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("|ΔF_x| [N]")
    ax.set_title("Cross-axis coupling: force increase against X (Fig. 7.3 section)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return FigureItem("cross_coupling", "Cross-coupling",
                      "Force increase caused by the y displacement, measured and eq. 7.5.", fig)
