"""The motion range of the stage (``nanocal.motion_range``, ``nanocal range``): the stress limit
of the CBPM beams (eq. 3.14) and the safe range, where the voice coil's continuous and peak forces
are used up (sec. 5.1), the encoder's frequency limit (eq. 6.1) and the flexure's figures (the
force law, the stress, the encoder limit, the cross-coupling of eq. 7.5 and the Duffing response
of eq. 3.22). Lengths in m, forces in N, stresses in Pa, frequencies in Hz unless a name says
rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from nanocal.errors import InputError
from nanocal.model import ForceLaw, StageModel

if TYPE_CHECKING:
    from nanocal.plotting import FigureItem

__all__ = ["RangeResult", "motion_range", "range_figures"]


@dataclass(frozen=True)
class RangeResult:
    """The ranges of a stage model (``nanocal.motion_range``).

    ``model`` is the model analysed, ``law_name`` "model" (its force law) or "theoretical"
    (errorL = 0, errorN = 2.88 in both directions, eq. 3.18), ``law`` the law used. ``to_dict()``
    holds the keys of the JSON of ``nanocal range`` (mechanical_range_m, safe_range_m,
    actuator_range_m {continuous, peak} x {positive, negative} [m], ...) but for ``report``;
    ``figures()`` the report's figures.
    """

    model: StageModel
    law_name: str
    law: ForceLaw
    results: dict

    @property
    def mechanical_range_m(self) -> float:
        """The stress-limited displacement X_S [m] (eq. 3.14)."""
        return float(self.results["mechanical_range_m"])

    @property
    def safe_range_m(self) -> float:
        """The stress limit after the safety factor [m]."""
        return float(self.results["safe_range_m"])

    def to_dict(self) -> dict:
        """The keys of the JSON of ``nanocal range`` (CONTRACT.md), without the command's ``report``."""
        import copy

        return copy.deepcopy(self.results)

    def figures(self) -> list[FigureItem]:
        """force_law, stress, encoder_limit, cross_coupling and duffing, as nanocal.plotting.FigureItem."""
        return range_figures(self.model, self.law, self.results)


def motion_range(model: StageModel | None = None, law: str = "model") -> RangeResult:
    """The motion range of the stage (sec. 3.2.4, 5.1), as ``nanocal range``.

    model: the stage (None: nanocal.model.default_model()); law: "model" (the model's force law)
    or "theoretical" (errorL = 0, errorN = 2.88, eq. 3.18) for the actuator ranges and figures.
    """
    from nanocal import flexure
    from nanocal.model import THEORETICAL_LAW

    from nanocal.model import as_model

    model = as_model(model, default=True)
    if law not in flexure.LAW_NAMES:
        raise InputError(f"law must be one of {', '.join(flexure.LAW_NAMES)}, got {law!r}", parameter="law")
    if law == "model" and model.linear.stiffness_N_per_m == 0.0:
        raise InputError("the model has no spring (k = 0: a drive on a rail): no flexure's force law or stress limits "
                         "its travel, which is what the range computes (sec. 3.2.4); for the thesis flexure's range "
                         "pass law theoretical", parameter="law")
    results = flexure.range_report(model, law)
    used = THEORETICAL_LAW if law == "theoretical" else model.force_law
    return RangeResult(model, law, used, results)


def range_figures(model: StageModel, law: ForceLaw, results: dict) -> list[FigureItem]:
    """The figures of ``nanocal range``: the force law with the actuator limits, the beam stress,
    the encoder's frequency limit, the cross-coupling force (eq. 7.5) and the Duffing response."""
    return [_force_law_figure(model, law), _stress_figure(model, results), _encoder_figure(model),
            _coupling_figure(model), _duffing_figure(model, law)]


def _force_law_figure(model: StageModel, law: ForceLaw) -> FigureItem:
    from nanocal import flexure
    from nanocal.model import THEORETICAL_LAW
    from nanocal.plotting import FigureItem, new_figure

    fx = model.flexure
    x = np.linspace(-2.2e-3, 2.2e-3, 801)
    fig, ax = new_figure(figsize=(7, 4.2))
    ax.plot(x * 1e3, flexure.elastic_force(x, fx, law), label="law used")
    if law != THEORETICAL_LAW:
        ax.plot(x * 1e3, flexure.elastic_force(x, fx, THEORETICAL_LAW), "--", label="theoretical (eq. 3.18)")
    for f, style in ((flexure.CONTINUOUS_FORCE_N, ":"), (flexure.PEAK_FORCE_N, "-.")):
        ax.axhline(f, color="k", ls=style, lw=0.8)
        ax.axhline(-f, color="k", ls=style, lw=0.8)
    ax.set_xlabel("displacement x [mm]")
    ax.set_ylabel("elastic force F_el [N]")
    ax.set_title("Force law (eq. 5.3) and actuator limits (133.8 N, 445 N)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return FigureItem("force_law", "Force law", "Elastic force against displacement with the actuator's force limits.",
                      fig)


def _stress_figure(model: StageModel, results: dict) -> FigureItem:
    from nanocal import flexure
    from nanocal.plotting import FigureItem, new_figure

    fx = model.flexure
    xs = np.linspace(0, 2.5e-3, 400)
    fig, ax = new_figure(figsize=(7, 4.2))
    ax.plot(xs * 1e3, flexure.max_stress(xs, fx) / 1e6)
    ax.axhline(fx.yield_strength_Pa / 1e6, color="r", ls="--", label="yield strength")
    ax.axvline(results["mechanical_range_m"] * 1e3, color="k", ls=":", label="stress limit")
    ax.axvline(results["safe_range_m"] * 1e3, color="g", ls=":", label="safe range")
    ax.set_xlabel("displacement X_S [mm]")
    ax.set_ylabel("max normal stress [MPa]")
    ax.set_title("Stress in the CBPM beams (eq. 3.14)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return FigureItem("stress", "Stress limit", "Maximum normal stress (bending + axial) against displacement.", fig)


def _encoder_figure(model: StageModel) -> FigureItem:
    from nanocal import flexure
    from nanocal.plotting import FigureItem, new_figure

    dx = np.logspace(-7, -2.5, 300)
    fig, ax = new_figure(figsize=(7, 4.2))
    ax.loglog(dx * 1e6, flexure.encoder_frequency_limit(dx, model.rig.encoder_max_speed_m_per_s), label="encoder limit")
    ax.axhline(model.rig.sample_rate_Hz / 2, color="r", ls="--", label="Nyquist frequency")
    ax.set_xlabel("sine amplitude dx [µm]")
    ax.set_ylabel("frequency limit [Hz]")
    ax.set_title("Encoder frequency limit (eq. 6.1, Fig. 6.6)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return FigureItem("encoder_limit", "Encoder frequency limit",
                      "Highest frequency at which a sine of the given amplitude stays under the encoder's speed limit.",
                      fig)


def _coupling_figure(model: StageModel) -> FigureItem:
    from nanocal import flexure
    from nanocal.plotting import FigureItem, new_figure

    xg, yg = np.meshgrid(np.linspace(-1e-3, 1e-3, 81), np.linspace(0, 2e-3, 81))
    fig, ax = new_figure(figsize=(7, 4.2))
    cs = ax.contourf(xg * 1e3, yg * 1e3, flexure.cross_coupling_force(xg, yg, model.flexure), levels=20,
                     cmap="viridis")
    fig.colorbar(cs, ax=ax, label="ΔF_x [N]")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_title("Cross-coupling force increase (eq. 7.5, Fig. 7.3)")
    return FigureItem("cross_coupling", "Cross-coupling", "Extra x-force caused by a y displacement (eq. 7.5).", fig)


def _duffing_figure(model: StageModel, law: ForceLaw) -> FigureItem:
    from nanocal import flexure
    from nanocal.plotting import FigureItem, new_figure

    zeta, alpha, beta, gamma = flexure.duffing_coefficients(model, law)
    fig, axes = new_figure(1, 2, figsize=(10, 4))
    for ax, volts, w in zip(axes, (0.01, 5.7), (np.linspace(150, 450, 1500), np.linspace(150, 1200, 3000))):
        f0 = model.linear.gain_N_per_V * volts
        amp = flexure.duffing_amplitudes(w, f0, zeta, alpha, beta, gamma)
        n_real = np.sum(np.isfinite(amp), axis=1)
        stable = np.where(n_real[:, None] == 3, amp[:, [0, 2]], np.nan)
        single = np.where(n_real == 1, np.nanmax(amp, axis=1), np.nan)
        ax.plot(w, single * 1e3, "k-", lw=1.2, label="single branch")
        ax.plot(w, stable * 1e3, "b-", lw=1.2)
        ax.plot(w, np.where(n_real == 3, amp[:, 1], np.nan) * 1e3, "r--", lw=1.0, label="unstable middle branch")
        for wf in flexure.duffing_fold_points(f0, zeta, alpha, beta, gamma):
            ax.axvline(wf, color="gray", ls=":", lw=0.8)
        ax.set_xlabel("angular frequency [rad/s]")
        ax.set_ylabel("amplitude A [mm]")
        ax.set_title(f"Harmonic balance (eq. 3.22), {volts:g} V ({f0:.4g} N)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return FigureItem("duffing", "Duffing frequency response",
                      "All real branches of the harmonic-balance amplitude (direction-averaged law, eq. 3.21); "
                      "between the fold points (dotted) three branches coexist: the hysteresis of Fig. 3.10. "
                      "At 5.7 V the amplitudes reach several mm, where the neglected L^3 x^2/700 term matters.", fig)
