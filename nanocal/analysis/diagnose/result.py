"""The diagnosis's result: DiagnoseResult (effects, model, fits, what remains, JSON) and its figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nanocal.analysis.diagnose.criterion import (
    LINEAR_TOLERANCE, MIN_BIC_GAIN, MIN_FIT_GAIN, MIN_HELD_OUT_GAIN, SIGNIFICANCE,
)
from nanocal.analysis.diagnose.data import HELD_OUT_BLOCKS, Segment, TRAIN_FRACTION, _plant_stiffness, runs_of
from nanocal.analysis.diagnose.evidence import Evidence, _welch_size
from nanocal.analysis.diagnose.noise import AR_ORDER
from nanocal.analysis.metrics import fit_percent
from nanocal.model import StageModel
from nanocal.plotting import FigureItem, new_figure

__all__ = ["DiagnoseResult"]


@dataclass
class DiagnoseResult:
    """What the diagnosis found: ``effects`` (in the order found, as `nanocal diagnose` reports them),
    ``model`` (the diagnosed StageModel), ``fit_percent`` ({"before", "after"} on all the samples), and
    what they rest on (the iterations, the evidence, the simulated outputs)."""

    effects: list  # nanocal.model.DiagnosedEffect (an Effect with its uncertainty, fit %, signature, meaning)
    model: StageModel
    fit_percent: dict
    model_before: StageModel
    iterations: list[dict]
    undecidable: list[str]
    evidence_before: Evidence
    evidence_after: Evidence
    segments: list[Segment]
    yhat_before: list[np.ndarray]
    yhat_after: list[np.ndarray]
    generic: bool = False
    #: per record: "rest" or "estimated", the diagnosed model's initial state, the test (see _StartState)
    initial_states: list[dict] = field(default_factory=list)
    #: after the last effect: does the held-out residual still carry structure beyond the noise model, and where
    remaining: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    #: what the diagnosis cost: {"simulations": the samples it simulated over the records' samples (int),
    #: "simulation_s": one simulation of the records with the diagnosed model [s], "wall_s": its time [s]}
    cost: dict = field(default_factory=dict)
    #: what is in the records but not in the stage (nanocal.analysis.diagnose.disturbance.Drift), fitted per record
    disturbances: list = field(default_factory=list)

    def held_out(self) -> dict:
        """The held-out blocks and how well the model as given and the diagnosed one simulate them."""
        segs = self.segments
        y = np.concatenate([s.y[s.held_out] for s in segs])

        def rms(yh):
            e = y - np.concatenate([h[s.held_out] for s, h in zip(segs, yh)])
            return float(np.sqrt(np.mean(e**2)))

        yb = np.concatenate([h[s.held_out] for s, h in zip(segs, self.yhat_before)])
        ya = np.concatenate([h[s.held_out] for s, h in zip(segs, self.yhat_after)])
        return {"blocks": f"the tenths {', '.join(str(b + 1) for b in HELD_OUT_BLOCKS)} of each record",
                "records": [{"name": s.name, "samples": [list(r) for r in runs_of(s.held_out)]} for s in segs],
                "rms_error_before": rms(self.yhat_before), "rms_error_after": rms(self.yhat_after),
                "rms_error_unit": "record units" if self.generic else "m",
                "fit_percent_before": fit_percent(y, yb), "fit_percent_after": fit_percent(y, ya)}

    def to_dict(self) -> dict:
        """The keys the diagnose command prints as JSON (the command adds "model_file", where it saved the model)."""
        ev = self.evidence_before
        return {
            "effects": [e.to_dict() for e in self.effects],
            "fit_percent": dict(self.fit_percent),
            "held_out": self.held_out(),
            "iterations": [dict(it) for it in self.iterations],
            "undecidable": list(self.undecidable),
            "evidence": {
                "residual_peaks_Hz": ev.residual_peaks_Hz,
                "excited_band_Hz": list(ev.excited_band_Hz),
                "max_abs_position_m": ev.max_abs_x,
                "residual_force_by_velocity_sign_N": ev.by_velocity,
                "residual_rms_by_time_m": ev.by_time["segment_rms_m"],
            },
            "records": [{"name": s.name, "n_samples": int(s.y.size), "n_train": s.n_train,
                         **({"initial_state": dict(st)} if st is not None else {})}
                        for s, st in zip(self.segments, self.initial_states or [None] * len(self.segments))],
            "criterion": {
                "noise_model": f"AR({AR_ORDER}) of the best refitted candidate's residual, fixed for every candidate "
                               "of an iteration",
                "bic": "N ln(innovation RSS / N) + p ln N on the training blocks",
                "min_bic_gain": MIN_BIC_GAIN, "min_held_out_log_likelihood_gain": MIN_HELD_OUT_GAIN,
                "min_fit_gain_points": MIN_FIT_GAIN, "significance_sigma": SIGNIFICANCE,
                "linear_tolerance": LINEAR_TOLERANCE, "train_fraction": TRAIN_FRACTION,
            },
            "remaining": dict(self.remaining),
            "disturbances": [d.entry([s.name for s in self.segments], "record units" if self.generic else "m")
                             for d in self.disturbances],
            "cost": dict(self.cost),
        }

    def figures(self) -> list[FigureItem]:
        """Measured against simulated, the FRFs (when the record is coherent enough), the residual
        spectrum, and the residual force against position and velocity, before and after."""
        items = [_fig_measured_vs_simulated(self), _fig_frf(self), _fig_residual_spectrum(self),
                 _fig_residual_vs_position_velocity(self), _fig_force_terms(self), _fig_hysteresis(self),
                 _fig_force_constant(self), _fig_drift(self)]
        return [it for it in items if it is not None]


def _units(r: DiagnoseResult, values_m=None) -> tuple[float, str]:
    """(factor, unit) of a length axis: nm, µm or mm by the scale of ``values_m``; record units if generic."""
    from nanocal.plotting import length_unit

    if r.generic:
        return 1.0, "record units"
    return length_unit(r.segments[0].y if values_m is None else values_m)


def _fig_measured_vs_simulated(r: DiagnoseResult) -> FigureItem:
    """Every record, one after the other on one time axis (a dotted line where the next one starts)."""
    segs = r.segments
    starts = np.cumsum([0.0] + [s.y.size / s.fs for s in segs])
    y_all = np.concatenate([s.y for s in segs])
    ys, yunit = _units(r, y_all)
    (bs, bunit) = _units(r, y_all - np.concatenate(r.yhat_before))
    (as_, aunit) = _units(r, y_all - np.concatenate(r.yhat_after))
    fig, axes = new_figure(3, 1, figsize=(8, 7), sharex=True)
    for i, (s, yb, ya, t0) in enumerate(zip(segs, r.yhat_before, r.yhat_after, starts)):
        t = t0 + np.arange(s.y.size) / s.fs
        first = i == 0
        axes[0].plot(t, s.y * ys, "b-", lw=0.6, label="measured" if first else None)
        axes[0].plot(t, yb * ys, "r--", lw=0.6, label="model as given" if first else None)
        axes[0].plot(t, ya * ys, "g:", lw=0.8, label="diagnosed model" if first else None)
        axes[1].plot(t, (s.y - yb) * bs, "r-", lw=0.5)
        axes[2].plot(t, (s.y - ya) * as_, "g-", lw=0.5)
        for ax in axes:
            for j, (a, b) in enumerate(runs_of(s.held_out)):
                ax.axvspan(t0 + a / s.fs, t0 + b / s.fs, color="0.85", lw=0,
                           label="held out" if ax is axes[0] and first and j == 0 else None)
            if i > 0:
                ax.axvline(t0, color="k", ls=":", lw=0.8, label="the next record starts")
    axes[0].set_ylabel(f"position [{yunit}]")
    axes[1].set_ylabel(f"residual before [{bunit}]")
    axes[2].set_ylabel(f"residual after [{aunit}]")
    axes[2].set_xlabel("time, the records one after the other [s]" if len(segs) > 1 else "time [s]")
    handles, labels = axes[0].get_legend_handles_labels()
    keep = {lab: h for h, lab in zip(handles, labels)}  # one entry per label
    axes[0].legend(keep.values(), keep.keys(), fontsize=8)
    fp = r.fit_percent
    names = "; ".join(f"{s.name} from {t0:g} s" for s, t0 in zip(segs, starts)) if len(segs) > 1 else segs[0].name
    return FigureItem("measured_vs_simulated", "Measured and simulated, before and after",
                      f"{names}: the grey blocks are held out (never fitted; {TRAIN_FRACTION:.0%} of the samples are "
                      f"training). Fit {fp['before']:.3f} % before, {fp['after']:.3f} % after.", fig)


def _fig_frf(r: DiagnoseResult) -> FigureItem | None:
    """By frequency: the measured FRF against the model's (the same H1 estimate of the simulated output)."""
    from nanocal.analysis.frequency import h1_estimate
    from nanocal.plotting import bode_axes, magnitude_db

    s0 = r.segments[0]
    meas = h1_estimate(s0.u, s0.y, s0.fs)
    band = (meas.frequency_Hz > 1.0) & (meas.coherence > 0.8)
    if band.sum() <= 3:
        return None
    fig, axes = new_figure(2, 1, figsize=(8, 6), sharex=True)
    f = meas.frequency_Hz[band]
    for resp, style, label in ((meas.response, "k-", "measured"),
                               (h1_estimate(s0.u, r.yhat_before[0], s0.fs).response, "r--", "model as given"),
                               (h1_estimate(s0.u, r.yhat_after[0], s0.fs).response, "g:", "diagnosed model")):
        axes[0].plot(f, magnitude_db(resp[band]), style, lw=0.9, label=label)
        axes[1].plot(f, np.degrees(np.unwrap(np.angle(resp[band]))), style, lw=0.9)
    bode_axes(axes[0], axes[1], "record unit / input unit" if r.generic else "m/V")
    axes[0].legend(fontsize=8)
    return FigureItem("frf", "Measured FRF against the model's, before and after",
                      f"{s0.name}: H1 estimates of voltage_V -> position_m, measured and simulated with the same input "
                      "(coherence above 0.8 shown).", fig)


def _fig_residual_spectrum(r: DiagnoseResult) -> FigureItem:
    from scipy import signal

    from nanocal.plotting import legend

    fs = r.segments[0].fs
    fig, ax = new_figure(1, 1, figsize=(8, 4))
    eb = np.concatenate([s.y - yh for s, yh in zip(r.segments, r.yhat_before)])
    ea = np.concatenate([s.y - yh for s, yh in zip(r.segments, r.yhat_after)])
    ys, yunit = _units(r, eb)
    nper = _welch_size(eb.size)
    f, pb = signal.welch(eb * ys, fs, nperseg=min(nper, eb.size))
    _, pa = signal.welch(ea * ys, fs, nperseg=min(nper, ea.size))
    pos = f > 0
    ax.loglog(f[pos], pb[pos], "r-", lw=0.7, label="before")
    ax.loglog(f[pos], pa[pos], "g-", lw=0.7, label="after")
    for pk in r.evidence_before.residual_peaks_Hz:
        ax.axvline(pk, color="r", lw=0.4, ls=":", label="residual peak (resonance candidate)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"residual PSD [{yunit}²/Hz]")
    legend(ax, fontsize=8)
    return FigureItem("residual_spectrum", "Residual spectrum before and after",
                      "Welch estimate; dotted lines: the peaks that pointed to resonance candidates.", fig)


def _binned(values: np.ndarray, force: np.ndarray, bins: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres, mean force) over equal-count bins of ``values``."""
    edges = np.unique(np.quantile(values, np.linspace(0, 1, bins + 1)))
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, max(edges.size - 2, 0))
    centres, means = [], []
    for j in range(edges.size - 1):
        sel = idx == j
        if sel.any():
            centres.append(0.5 * (edges[j] + edges[j + 1]))
            means.append(float(np.mean(force[sel])))
    return np.array(centres), np.array(means)


def _explained(r: DiagnoseResult, ev: Evidence, forces: list[np.ndarray]) -> np.ndarray:
    """The part of the residual force before that the diagnosed model explains, along the measured path.

    A plant with a spring: -(m0 D² + c0 D + k0)(ŷ1 - ŷ0), the residual force's own operator (the model as
    given's m, c, k, numerical derivatives D) applied to the diagnosed model's simulation less the given one's;
    the residual before is this plus the same of the diagnosed model's own error, so it lies on the residual
    where the diagnosed model explains the records. Not the forces found alone: the model as given may have
    taken part of them into its m, c, k (friction into the damping of a linear fit), which the diagnosis gives
    back, and the derivatives weigh the fast part of a force less. An integrating plant (judged on tiles, its
    simulation from rest drifts): the forces found with the change of m, c, k along the measured motion,
    (m1 - m0) x'' + (c1 - c0) x' + (k1 - k0) x + the forces."""
    from nanocal.analysis.diagnose.evidence import _residual_force

    before, after = r.model_before.linear, r.model.linear
    if _plant_stiffness(r.model_before) > 0:
        rf0 = _residual_force(r.model_before, r.segments, r.yhat_before)[2]
        rf1 = _residual_force(r.model_before, r.segments, r.yhat_after)[2]
        if rf0.size == ev.x.size:
            return rf0 - rf1
    dm, dc = after.mass_kg - before.mass_kg, after.damping_Ns_per_m - before.damping_Ns_per_m
    dk = _plant_stiffness(r.model) - _plant_stiffness(r.model_before)
    fs = r.segments[0].fs
    lengths = ev.lengths or (ev.x.size,)
    a = np.concatenate([np.gradient(v, 1.0 / fs) for v in np.split(ev.v, np.cumsum(lengths)[:-1])])
    return dm * a + dc * ev.v + dk * ev.x + np.sum(forces, axis=0)


def _fig_force_terms(r: DiagnoseResult) -> FigureItem | None:
    """Where forces of the position and velocity were found (force terms, friction, a Duffing spring: every
    effect whose module gives its force shape): the residual force against position and against velocity,
    before and after (position in mm, velocity in mm/s), with the part of the residual before that the diagnosed
    model explains (``_explained``) and each force law found."""
    from nanocal.effects import MODULES

    found = []
    for e in r.effects:
        shape = getattr(MODULES[e.name], "force_shape", None)
        got = shape(e.params) if shape is not None else None
        if got is not None:
            key, f = got
            label = f"{e.params[key]:.4g} × {e.params['term']}" if "term" in e.params else \
                f"{e.name} {key} = {e.params[key]:.4g}"
            found.append((label, e.params[key], f))
    if not found:
        return None
    ev = r.evidence_before
    fx, unit = (1.0, "record units") if r.generic else (1e3, "mm")  # as the residual force's other figure
    fig, axes = new_figure(1, 2, figsize=(11, 4.2))
    for evi, colour, label in ((r.evidence_before, "C3", "before"), (r.evidence_after, "C2", "after")):
        for ax, values in zip(axes, (evi.x, evi.v)):
            c, f = _binned(values, evi.residual_force_N)
            ax.plot(c * fx, f, "o-", color=colour, ms=3, lw=0.8, label=f"residual force, {label}")
    forces = [coef * shape(ev.x, ev.v) for _, coef, shape in found]
    total = _explained(r, ev, forces)
    names = "; ".join(label for label, _, _ in found)
    for ax, values in zip(axes, (ev.x, ev.v)):
        c, f = _binned(values, total)
        ax.plot(c * fx, f, "-", color="k", lw=1.4, label=f"explained by the diagnosed model ({names}, refitted m, c, k)")
        for j, ((label, _, _), force) in enumerate(zip(found, forces)):
            c, f = _binned(values, force)
            ax.plot(c * fx, f, ":", color=f"C{j + 4}", lw=1.0, label=f"force law found: {label}")
    axes[0].set_xlabel(f"position [{unit}]")
    axes[1].set_xlabel(f"velocity [{unit}/s]")
    for ax in axes:
        ax.set_ylabel("mean residual force [N]" if not r.generic else "mean residual force [model's force unit]")
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    return FigureItem("force_terms", "Forces found: residual force against position and velocity",
                      "The force the model misses, −(m e'' + c e' + k e), in twenty equal-count bins of the measured "
                      "position and velocity, before and after the diagnosis. Black: the part of the residual before "
                      "that the diagnosed model explains (its simulation against the model as given, through the same "
                      "derivatives; the forces found and the m, c and k refitted with them: a linear fit that took a "
                      "friction into its damping gets it back). Dotted: each force law found (friction, force terms, "
                      "a Duffing spring), on the spring's side. The black curve on the residual before, and the "
                      "residual after flat and zero: the forces found explain it.", fig)


def _fig_residual_vs_position_velocity(r: DiagnoseResult) -> FigureItem:
    fig, axes = new_figure(1, 2, figsize=(9, 4))
    for ev, colour, label in ((r.evidence_before, "r", "before"), (r.evidence_after, "g", "after")):
        bp = ev.by_position
        axes[0].plot(np.array(bp["x_centres_m"]) * (1.0 if r.generic else 1e3), bp["mean_residual_force_N"],
                     colour + "o-", ms=3, lw=0.8, label=label)
        bv = ev.by_velocity
        axes[1].bar([0 if label == "before" else 0.35, 1 if label == "before" else 1.35],
                    [bv["mean_residual_force_negative_v_N"], bv["mean_residual_force_positive_v_N"]], width=0.3,
                    color=colour, label=label)
    axes[0].set_xlabel("position [record units]" if r.generic else "position [mm]")
    axes[0].set_ylabel("mean residual force [N]")
    axes[0].legend(fontsize=8)
    axes[1].set_xticks([0.17, 1.17], ["v < 0", "v > 0"])
    axes[1].set_xlabel("direction of motion")
    axes[1].set_ylabel("mean residual force [N]")
    axes[1].legend(fontsize=8)
    return FigureItem("residual_vs_position_velocity", "Residual force against position and velocity sign",
                      "The force the residual stands for, −(m e'' + c e' + k e) with e = measured − simulated and the "
                      "model's m, c and small-signal k (numerical derivatives): the force the model misses, to first "
                      "order. Mean in ten position bins and by the velocity's sign: a slope means a stiffness error, "
                      "a cubic shape hardening, different slopes either side asymmetry, a step between v < 0 and "
                      "v > 0 friction; flat and zero when the model explains the data.", fig)


def _found(r: DiagnoseResult, name: str):
    return next((e for e in r.effects if e.name == name), None)


def _fig_hysteresis(r: DiagnoseResult) -> FigureItem | None:
    """A hysteresis found: the residual force against position over the record's largest cycles, beside the
    loops the diagnosed model draws along the same measured path (its hysteretic force z, and the change of
    the elastic stiffness it came with)."""
    from nanocal.sim.kernels import bouc_wen_path

    e = _found(r, "hysteresis")
    if e is None:
        return None
    ev = r.evidence_before
    p = e.params
    beta = p["beta_per_m"]
    n0 = ev.lengths[0] if ev.lengths else ev.x.size
    x = ev.x[:n0]
    z = p["alpha_N_per_m"] * bouc_wen_path(np.ascontiguousarray(x), beta * p["gamma"], beta * p["delta"])
    dk = _plant_stiffness(r.model) - _plant_stiffness(r.model_before)
    drawn = dk * x + z  # what the diagnosed model adds on the spring's side, against the model as given
    w = min(x.size, max(200, x.size // 10))
    k0 = int(np.argmax(np.convolve(np.abs(x), np.ones(w), "valid"))) if x.size > w else 0
    sel = slice(k0, k0 + w)
    fig, ax = new_figure(1, 1, figsize=(6.5, 4.5))
    fx, unit = _units(r, x)
    ax.plot(x[sel] * fx, ev.residual_force_N[:n0][sel], ".", color="C3", ms=1.5, alpha=0.5,
            label="residual force (the model as given)")
    ax.plot(x[sel] * fx, drawn[sel], "-", color="C2", lw=1.0, label="the loops the diagnosed model draws")
    ax.set_xlabel(f"position [{unit}]")
    ax.set_ylabel("force [N]" if not r.generic else "force [model's force unit]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return FigureItem("hysteresis_loops", "Hysteresis: residual force against position, with the model's loops",
                      "Over the tenth of the first record with the largest motion: the force the model as given "
                      "misses, −(m e'' + c e' + k e), against the measured position, and what the diagnosed model "
                      "adds along the same path (its Bouc-Wen force z and the change of its elastic stiffness). A loop "
                      "(two forces at one position, by the direction of motion) is a force with memory.", fig)


def _fig_force_constant(r: DiagnoseResult) -> FigureItem | None:
    """A force constant that varies with position: kf(x)/kf against position, the diagnosed law and the data's
    own estimate (1 - residual force / actuator force, binned by position where the force is large)."""
    e = _found(r, "force_constant_variation")
    if e is None:
        return None
    ev = r.evidence_before
    a1, a2 = e.params["slope_per_m"], e.params["curvature_per_m2"]
    xs = np.linspace(float(np.min(ev.x)), float(np.max(ev.x)), 200)
    f_act = r.model_before.linear.gain_N_per_V * ev.u
    big = np.abs(f_act) > 0.3 * np.max(np.abs(f_act)) if np.any(f_act) else np.zeros(ev.x.size, bool)
    fig, ax = new_figure(1, 1, figsize=(6.5, 4.5))
    fx, unit = _units(r, ev.x)
    if big.sum() > 40:
        c, m = _binned(ev.x[big], 1.0 - ev.residual_force_N[big] / f_act[big])
        ax.plot(c * fx, m, "o", color="C3", ms=3, label="from the data: 1 − residual force / kf kd u")
    ax.plot(xs * fx, 1.0 + a1 * xs + a2 * xs * xs, "-", color="C2", lw=1.2,
            label=f"diagnosed: 1 + {a1:.4g} x + {a2:.4g} x²")
    ax.axhline(1.0, color="0.5", lw=0.6)
    ax.set_xlabel(f"position [{unit}]")
    ax.set_ylabel("force constant / its value at x = 0 [-]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return FigureItem("force_constant", "The force constant against position",
                      "kf(x)/kf of the diagnosed model over the records' range, and the data's estimate of it in "
                      "equal-count position bins where the actuator's force is large (the residual force is the "
                      "force the model as given misses, −(m e'' + c e' + k e)).", fig)


def _fig_drift(r: DiagnoseResult) -> FigureItem | None:
    """A drift of the measured position: the fitted drift of each record over time, beside the residual it was
    fitted to (one second's moving average)."""
    if not r.disturbances:
        return None
    d = r.disturbances[0]
    fig, ax = new_figure(1, 1, figsize=(8, 4))
    allv = np.concatenate(d.values)
    fx, unit = _units(r, allv if np.any(allv) else None)
    for j, (s, yh, dv) in enumerate(zip(r.segments, r.yhat_after, d.values)):
        t = np.arange(s.y.size) / s.fs
        e = s.y - (yh - dv)  # the residual of the plant alone
        w = max(1, int(round(s.fs)))
        smooth = np.convolve(e, np.ones(w) / w, "same") if e.size > w else e
        ax.plot(t, smooth * fx, color=f"C{j}", lw=0.6, alpha=0.5, label=f"residual, 1 s mean ({s.name.split('/')[-1]})")
        ax.plot(t, dv * fx, "--", color=f"C{j}", lw=1.4, label="drift fitted")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"measured position − plant [{unit}]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return FigureItem("sensor_drift", "Drift of the measured position over time",
                      "The measured position less the diagnosed plant's simulation (one second's moving average) and "
                      "the drift fitted to it, rate t + A (1 − exp(−t/τ)): in the record, not in the stage (it is not "
                      "stored in the model).", fig)
