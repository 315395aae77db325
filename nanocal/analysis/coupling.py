"""Cross-axis coupling (chapter 7): the x force a second-axis displacement y adds.

From settled closed-loop records that carry `position_y_m` (the y screw held still), each x target
gets the regression line of the settled x force against y (Table 7.1: slope, intercept,
correlation R, Delta F at the largest y), set beside eq. 7.5. The coupling scale is the
least-squares factor between the measured force increase F(y) - F(0) and eq. 7.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nanocal.errors import InputError
from nanocal.model import StageModel


@dataclass
class CouplingLine:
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


DEFAULT_X_TARGETS_M = (5e-5, 1e-4, 2e-4, 4e-4, 6e-4, 8e-4, 9e-4, 1e-3, -5e-5, -1e-4, -2e-4, -4e-4, -6e-4, -8e-4, -9e-4, -1e-3)
DEFAULT_Y_M = (0.0, 0.5e-3, 1.0e-3, 1.5e-3, 2.0e-3)
