"""The rig a calibration talks to: the virtual rig (a truth model on the simulator) or a folder of
measured records, behind one interface.

``VirtualRig`` runs experiments on the simulator: open-loop records, closed-loop step tests with a
given controller, a closed-loop chirp. ``RecordFolder`` holds the same experiments as measured
files (``prbs*``, ``chirp*``, ``steps/*``, optional ``wide*`` and ``closed_chirp*``) and cannot run
new ones: asked for step tests with a new controller, it predicts them with the model it is given.

Also here: the single experiments the commands run on the simulated rig (``simulate``,
``step_test``) and the open-loop records of the calibration (PRBS, chirp, wide range).
Everything returns in-memory Records; nothing is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from typing import TYPE_CHECKING

from nanocal.errors import Failure, InputError
from nanocal.model import StageModel

if TYPE_CHECKING:
    from nanocal.plotting import FigureItem
    from nanocal.records import Record
    from nanocal.sim.controller import ClosedLoopResult
    from nanocal.sim.plant import SimResult

__all__ = ["OpenLoopRun", "simulate", "open_loop", "simulated_chirp", "check_command_range", "StepTest", "step", "step_test", "controller_dict", "step_figure",
           "check_duration", "cross_coupling_records", "wide_range_input", "VirtualRig", "RecordFolder",
           "scan_record_folder", "RECORD_EXTENSIONS", "is_record_file", "PRBS", "OPEN_CHIRP", "CLOSED_CHIRP", "STEP", "WIDE"]

RECORD_EXTENSIONS = (".csv", ".csv.gz", ".parquet", ".mat")


def is_record_file(path: Path) -> bool:
    """A file a calibration folder's scan takes as a record (by its name's ending, as RECORD_EXTENSIONS)."""
    return path.is_file() and path.name.lower().endswith(RECORD_EXTENSIONS)

# the calibration's experiments (chosen for the thesis rig; all in SI units)
PRBS = dict(order=10, bit_period_s=0.002, amplitude_V=0.1, periods=4)  # section 6.3, linear range
OPEN_CHIRP = dict(f0_Hz=1.0, f1_Hz=250.0, rate_Hz_per_s=10.0, amplitude_V=0.05)
CLOSED_CHIRP = dict(f0_Hz=1.0, f1_Hz=250.0, rate_Hz_per_s=5.0, amplitude_m=3e-6)  # Fig. 6.3's amplitude
STEP = dict(rise_s=0.1, duration_s=1.5)
WIDE = dict(duration_s=40.0, slow_V=3.2, slow_Hz=1.1, broadband_V=0.4, band_Hz=220.0)  # about +-0.9 mm
MAX_STEP_ERROR_PERCENT = 2.0  # the acceptance figure for the steps after calibration

#: a simulated motion beyond this is a failure: the drive is far outside any rig's range
MAX_MOTION_M = 0.01


# ---- one open-loop record ---------------------------------------------------------------------


@dataclass(frozen=True)
class OpenLoopRun:
    """An open-loop record of the simulated rig with what the simulator saw beside it."""

    record: Record  # time_s, voltage_V, position_m, extra columns
    sim: SimResult
    warnings: list[str] = field(default_factory=list)

    @property
    def overspeed_samples(self) -> int:
        return int(np.count_nonzero(self.sim.overspeed))


def _motion_warnings(model: StageModel, x: np.ndarray) -> list[str]:
    """A motion beyond ±10 mm is a Failure; beyond the flexure's stress limit (eq. 3.14), a warning."""
    from nanocal import flexure

    bad = ~np.isfinite(x)
    if bad.any():  # the integration ran away: say so and why, not "a file has NaN"
        i = int(np.argmax(bad))
        raise Failure(
            f"the simulation diverged at t = {i / model.rig.sample_rate_Hz:.4g} s: the stage's position grew without "
            "bound (a spring that softens with the deflection, a negative cubic term, loses its restoring force "
            "beyond some travel; or the model is unstable); check the model's effects and the amplitude")
    peak = float(np.max(np.abs(x)))
    if peak > MAX_MOTION_M:
        raise Failure(
            f"the simulated stage moved {peak * 1e3:.3g} mm, beyond ±10 mm: the drive is far outside the rig's range "
            "(lower the amplitude, or move away from the resonance)"
        )
    limit = flexure.mechanical_range(model.flexure).stress_limit_m
    if peak > limit:
        return [f"the simulated stage moved {peak * 1e3:.3g} mm, beyond the flexure's stress limit of "
                f"{limit * 1e3:.3g} mm (eq. 3.14): the real stage would yield"]
    return []


def open_loop(model: StageModel, voltage_V, *, seed: int = 0, ideal: bool = False, intersample: str = "zoh",
              source: str = "virtual rig") -> OpenLoopRun:
    """Drive the simulated rig with ``voltage_V`` [V] at the model's sample rate."""
    from nanocal import records
    from nanocal.sim.plant import simulate_open_loop

    u = _input_array(voltage_V)
    if u.size and np.max(np.abs(u)) > model.rig.dac_range_V:
        raise InputError(f"voltage_V reaches {np.max(np.abs(u)):g} V, beyond the DAC's ±{model.rig.dac_range_V:g} V",
                         parameter="voltage_V")
    sim = simulate_open_loop(model, u, seed=seed, ideal=ideal, intersample=intersample)
    warnings = _motion_warnings(model, sim.true_position_m)
    rec = records.record_from_arrays(sim.to_columns(), kind="open", generic=False, source=source)
    n_over = int(np.count_nonzero(sim.overspeed))
    if n_over:
        warnings.append(
            f"the stage moved faster than the encoder's {model.rig.encoder_max_speed_m_per_s:g} m/s at {n_over} "
            "samples (column encoder_overspeed): a real encoder would lose counts there (eq. 6.1)"
        )
    return OpenLoopRun(rec, sim, warnings)


def simulate(model: StageModel, voltage_V, sample_rate_Hz: float | None = None, seed: int = 0, *,
             ideal: bool = False, intersample: str = "zoh", generic: bool = False):
    """The public API's simulator: the open-loop Record of ``model`` driven with ``voltage_V`` [V].

    ``sample_rate_Hz`` defaults to the model's (1 kHz on the thesis rig); another rate simulates
    the same stage on a rig sampled at that rate. ``model`` may also be a model file's path.

    ``generic=True`` simulates any model in its own units (a system that is not the rig, e.g. one
    identified with ``generic=True``): the bare plant with ideal instruments (no DAC, amplifier
    noise or encoder: those are the rig's), no refusal of a motion beyond the rig's ±10 mm or of an
    input beyond the DAC's range; the Record is generic (columns in the model's units).
    """
    from nanocal.analysis.compare import _as_model

    model = _as_model(model)[0]
    if sample_rate_Hz is not None and sample_rate_Hz != model.rig.sample_rate_Hz:
        if not math.isfinite(sample_rate_Hz) or sample_rate_Hz <= 0:
            raise InputError(f"sample_rate_Hz must be > 0 Hz, got {sample_rate_Hz:g}", parameter="sample_rate_Hz")
        try:
            model = model.with_rig(sample_rate_Hz=float(sample_rate_Hz))
        except ValueError as exc:
            raise InputError(f"the model cannot be simulated at sample_rate_Hz = {sample_rate_Hz:g}: {exc}",
                             parameter="sample_rate_Hz") from None
    if generic:
        return _generic_run(model, voltage_V, intersample)
    return open_loop(model, voltage_V, seed=seed, ideal=ideal, intersample=intersample).record


def simulated_chirp(model: StageModel, sweep, loop: str, amplitude: float, fs: float, seed: int, *,
                    source: str = "<simulated chirp>"):
    """A chirp test on the simulated rig: the sweep (nanocal.analysis.frequency.Sweep) of ``amplitude`` as the
    command [V] (``loop`` "open") or as the reference [m] of the model's controller ("closed"). Returns
    (the Record, whether the closed loop's command reached the DAC's range); Failure when the loop diverges."""
    from nanocal import records, signals

    ch = signals.chirp(sweep.f0_Hz, sweep.f1_Hz, sweep.rate_Hz_per_s, amplitude, fs, direction=sweep.direction)
    if loop == "closed":
        from nanocal.sim.controller import references_from_position, simulate_closed_loop

        res = simulate_closed_loop(model, references_from_position(ch.signal, fs), seed=seed)
        if res.unstable_at >= 0:
            t = res.time_s[res.unstable_at]
            raise Failure(f"the closed loop diverged at t = {t:.3f} s ({sweep.start_Hz + sweep.slope_Hz_per_s * t:.4g} Hz)")
        rec = records.record_from_arrays(res.to_columns(), kind="closed", source=source)
        return rec, bool(np.max(np.abs(res.voltage_V)) >= 0.999 * model.rig.dac_range_V)
    from nanocal.sim.plant import simulate_open_loop

    sim = simulate_open_loop(model, ch.signal, seed=seed)
    return records.record_from_arrays(sim.to_columns(), kind="open", source=source), False


def check_command_range(model: StageModel, voltage_V, parameter: str = "amplitude_V") -> None:
    """Refuse a command beyond the DAC's range (InputError naming ``parameter``, the option that sized it)."""
    u = np.asarray(voltage_V, dtype=float)
    if u.size and np.max(np.abs(u)) > model.rig.dac_range_V:
        raise InputError(f"{parameter}: the command reaches {np.max(np.abs(u)):g} V, beyond the DAC's "
                         f"±{model.rig.dac_range_V:g} V", parameter=parameter)


def _generic_run(model: StageModel, voltage_V, intersample: str):
    """The bare plant in the model's own units (``simulate(..., generic=True)``)."""
    from nanocal import records
    from nanocal.sim.plant import simulate_open_loop

    u = _input_array(voltage_V)
    with np.errstate(all="ignore"):
        sim = simulate_open_loop(model, u, seed=None, ideal=True, intersample=intersample)
    if not np.all(np.isfinite(sim.true_position_m)):
        raise Failure("the simulation diverged (the position is not finite): the model is unstable for this input "
                      "(a softening spring driven beyond its range?)")
    cols = {k: v for k, v in sim.to_columns().items() if k != "encoder_overspeed"}
    return records.record_from_arrays(cols, kind="open", generic=True, source="simulation (generic)")


def _input_array(voltage_V) -> np.ndarray:
    if hasattr(voltage_V, "voltage_V") and not isinstance(voltage_V, np.ndarray):
        raise TypeError("voltage_V must be an array of the input [V]; for a Record pass record.voltage_V")
    u = np.asarray(voltage_V, dtype=float)
    if u.ndim != 1 or not np.all(np.isfinite(u)):
        raise InputError("voltage_V must be a 1-D array of finite numbers [V]", parameter="voltage_V")
    return u


# ---- one closed-loop step ---------------------------------------------------------------------


@dataclass(frozen=True)
class StepTest:
    """A closed-loop step on the simulated rig (``nanocal.step``, ``nanocal step``).

    ``result`` is the simulated loop (time_s, reference_m, position_m, voltage_V, velocity_mps,
    ...), ``metrics`` the step's figures (target_m, max_transient_error_m and _percent,
    steady_state_error_m, noise_std_m, settling_time_s, ...; SI units, percentages of |target|),
    ``warnings`` what the run noticed. ``model`` is the model whose controller ran the step, ``law``
    the controller's force law ("model" or "theoretical"). ``to_dict()`` holds the keys of
    the JSON of ``nanocal step`` but for those the command adds (data_file, report); ``figures()`` the
    report's figure.
    """

    result: ClosedLoopResult
    metrics: dict[str, float]
    warnings: list[str]
    model: StageModel | None = None
    law: str = "model"

    @property
    def record(self) -> Record:
        """The closed-loop record of the step (time_s, reference_m, position_m, voltage_V, ...)."""
        return _closed_record(self.result, "step record")

    def to_dict(self) -> dict:
        """The step's metrics, the law and the controller (its PID gains also in SI), the warnings."""
        d = dict(self.metrics, law=self.law)
        if self.model is not None:
            d["controller"] = controller_dict(self.model)
        d["warnings"] = list(self.warnings)
        return d

    def figures(self) -> list[FigureItem]:
        """The step: reference and position, error, command voltage, velocity (true and estimated)."""
        return [step_figure(self.result, self.metrics)]


def controller_dict(model: StageModel) -> dict:
    """The controller section of the model with the PID gains also in SI (kp_V_per_m [V/m],
    ki_V_per_m_s [V/(m s)], kd_V_s_per_m [V s/m])."""
    import dataclasses

    d = dataclasses.asdict(model.controller)  # every key, also those a saved model leaves out
    u = model.controller.pid_unit_V_per_m
    return dict(d, kp_V_per_m=d["kp"] * u, ki_V_per_m_s=d["ki"] * u, kd_V_s_per_m=d["kd"] * u)


def step_figure(res: ClosedLoopResult, metrics: dict) -> FigureItem:
    """The figure of a closed-loop step: position [mm], error [µm], voltage [V], velocity [mm/s]."""
    from nanocal.plotting import FigureItem, new_figure

    t = res.time_s
    fig, axes = new_figure(4, 1, figsize=(8, 9), sharex=True)
    axes[0].plot(t, res.reference_m * 1e3, "r-", lw=1, label="reference")
    axes[0].plot(t, res.position_m * 1e3, "b-", lw=0.8, label="position (encoder)")
    axes[0].set_ylabel("position [mm]")
    axes[0].legend()
    axes[1].plot(t, (res.reference_m - res.position_m) * 1e6, lw=0.8)
    axes[1].axhline(metrics["max_transient_error_m"] * 1e6, color="k", ls=":", lw=0.8)
    axes[1].set_ylabel("error [µm]")
    axes[2].plot(t, res.voltage_V, lw=0.8)
    axes[2].set_ylabel("voltage [V]")
    axes[3].plot(t, res.velocity_mps * 1e3, "k-", lw=1.0, label="true")
    axes[3].plot(t, res.velocity_estimate_mps * 1e3, "g-", lw=0.7, label="estimate")
    axes[3].set_ylabel("velocity [mm/s]")
    axes[3].set_xlabel("time [s]")
    axes[3].legend()
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[0].set_title(f"Closed-loop step to {metrics['target_m'] * 1e3:g} mm: max transient error "
                      f"{metrics['max_transient_error_percent']:+.2f} %")
    return FigureItem("step", "Step response",
                      "Reference and position, error, command voltage, and velocity (true and estimated).", fig)


def check_duration(duration_s: float, fs: float, parameter: str = "duration_s") -> None:
    """A record length that is > 0 s and within the signal generators' sample limit."""
    from nanocal.signals import MAX_SAMPLES

    if not np.isfinite(duration_s) or duration_s <= 0:
        raise InputError(f"{parameter} must be > 0 s, got {duration_s:g}", parameter=parameter)
    if duration_s * fs > MAX_SAMPLES:
        raise InputError(f"{parameter} {duration_s:g} s is {duration_s * fs:.3g} samples at {fs:g} Hz, more than "
                         f"the limit of {MAX_SAMPLES} samples", parameter=parameter)


def _check_step(model: StageModel, target_m: float, rise_s: float, duration_s: float, start_s: float) -> list[str]:
    from nanocal import flexure

    check_duration(duration_s, model.rig.sample_rate_Hz)
    if not np.isfinite(rise_s) or rise_s <= 0:
        raise InputError(f"rise_s must be > 0 s, got {rise_s:g}", parameter="rise_s")
    if abs(target_m) > 0.01:
        raise InputError(f"target_m {target_m:g} m is beyond 10 mm; targets are in metres (1 mm = 0.001)",
                         parameter="target_m")
    if not np.isfinite(start_s) or start_s < 0:
        raise InputError(f"start_s must be >= 0 s, got {start_s:g}", parameter="start_s")
    f_needed = abs(float(flexure.elastic_force(target_m, model.flexure, model.force_law)))
    lin, rig = model.linear, model.rig
    f_max = lin.force_constant_N_per_A * min(rig.dac_range_V * lin.amplifier_gain_A_per_V, rig.amplifier_current_limit_A)
    if f_needed > f_max:
        raise InputError(
            f"target_m {target_m:g} m needs {f_needed:.4g} N to hold (eq. 5.3), more than the DAC and amplifier can "
            f"give ({f_max:.4g} N)", parameter="target_m")
    safe = flexure.mechanical_range(model.flexure).safe_range_m
    if abs(target_m) > safe:
        return [f"the target is beyond the safe range of ±{safe * 1e3:.4g} mm (eq. 3.14 with the safety factor)"]
    return []


def step_test(model: StageModel, target_m: float, *, rise_s: float = 0.1, duration_s: float = 1.0,
              start_s: float = 0.05, law: str = "model", seed: int = 0, ideal: bool = False,
              rate_limit_mps: float | None = None) -> StepTest:
    """One closed-loop s-curve step (eq. 4.1) with the controller of Fig. 4.5 on the simulated rig."""
    from nanocal import signals
    from nanocal.analysis.metrics import step_metrics
    from nanocal.model import THEORETICAL_LAW
    from nanocal.sim.controller import require_held_command, require_stable, simulate_closed_loop, step_references

    warnings = _check_step(model, target_m, rise_s, duration_s, start_s)
    fs = model.rig.sample_rate_Hz
    refs = step_references(target_m, rise_s, duration_s, fs, start_s=start_s, rate_limit_mps=rate_limit_mps)
    vmax = model.rig.encoder_max_speed_m_per_s
    if rate_limit_mps is None and signals.exceeds_rate(refs.position_m, vmax, fs):
        warnings.append(
            f"the reference moves faster than the encoder's {vmax:g} m/s (peak {np.max(np.abs(refs.velocity_mps)):.3g} "
            "m/s); use a longer rise time or a rate limit"
        )
    res = simulate_closed_loop(model, refs, law=THEORETICAL_LAW if law == "theoretical" else None,
                               seed=seed, ideal=ideal)
    require_stable(res)
    require_held_command(res, model.rig.dac_range_V, "the closed-loop step")
    metrics = step_metrics(res.time_s, res.reference_m, res.position_m, target_m, start_s + rise_s)
    if np.isnan(metrics["settling_time_s"]):
        warnings.append("the position did not settle within the record; try a longer duration")
    return StepTest(res, metrics, warnings, model, law)


def step(model: StageModel | None = None, *, target_m: float, rise_s: float = 0.1, duration_s: float = 1.0,
         start_s: float = 0.05, law: str = "model", seed: int = 0, ideal: bool = False,
         rate_limit_mps: float | None = None) -> StepTest:
    """One closed-loop s-curve step (eq. 4.1) on the simulated rig, as ``nanocal step``.

    model: the stage and its controller (Fig. 4.5; None: nanocal.model.default_model(); change the
    controller with ``model.with_controller(...)``). target_m: the step [m] (negative moves the
    other way); rise_s: the s-curve's rise time [s]; duration_s: the record's length [s];
    start_s: the rest before the rise [s]; law: the controller's feedforward force law, "model"
    (the model's errorL/errorN) or "theoretical" (errorL = 0, errorN = 2.88); seed: of the
    amplifier noise; ideal: no noise and no quantisation; rate_limit_mps: a limit of the
    reference's speed [m/s] (None: none). Returns a StepTest (``.metrics``, ``.record``,
    ``.to_dict()``, ``.figures()``).
    """
    from nanocal.flexure import LAW_NAMES

    from nanocal.model import as_model

    model = as_model(model, default=True)
    if law not in LAW_NAMES:
        raise InputError(f"law must be one of {', '.join(LAW_NAMES)}, got {law!r}", parameter="law")
    return step_test(model, float(target_m), rise_s=rise_s, duration_s=duration_s, start_s=start_s, law=law,
                     seed=seed, ideal=ideal, rate_limit_mps=rate_limit_mps)


# ---- the virtual rig ----------------------------------------------------------------------------


def _closed_record(res, source: str):
    from nanocal import records

    return records.record_from_arrays(res.to_columns(), kind="closed", source=source)


def wide_range_input(fs: float, seed: int) -> np.ndarray:
    """The wide-range open-loop command: a slow 1.1 Hz sine of 3.2 V (about ±0.9 mm) plus band-limited noise."""
    from scipy import signal

    n = int(WIDE["duration_s"] * fs)
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    w = signal.lfilter(*signal.butter(4, WIDE["band_Hz"] / (fs / 2)), rng.normal(0.0, 1.0, n))
    taper = np.clip(t / 0.5, 0.0, 1.0)  # start from rest
    return taper * (WIDE["slow_V"] * np.sin(2 * np.pi * WIDE["slow_Hz"] * t) + WIDE["broadband_V"] * w / np.std(w))


@dataclass
class VirtualRig:
    """A truth model on the simulator; every experiment is simulated on it (and only that)."""

    truth: StageModel
    seed: int = 0
    virtual: bool = field(default=True, init=False)

    def open_records(self) -> dict:
        """{"prbs", "chirp", "wide": [..]}: the open-loop experiments (section 6.3), as Records."""
        from nanocal import records, signals
        from nanocal.sim.plant import simulate_open_loop

        fs, seed = self.truth.rig.sample_rate_Hz, self.seed
        pr = signals.prbs(PRBS["order"], PRBS["bit_period_s"], PRBS["amplitude_V"], fs, periods=PRBS["periods"], seed=seed)
        ch = signals.chirp(OPEN_CHIRP["f0_Hz"], OPEN_CHIRP["f1_Hz"], OPEN_CHIRP["rate_Hz_per_s"],
                           OPEN_CHIRP["amplitude_V"], fs)
        out = {}
        for name, u, s in (("prbs", pr.signal, seed + 1), ("chirp", ch.signal, seed + 2),
                           ("wide", wide_range_input(fs, seed + 3), seed + 4)):
            r = simulate_open_loop(self.truth, u, seed=s)
            peak = float(np.max(np.abs(r.position_m)))
            if peak > records.POSITION_LIMIT_M:  # a virtual rig far from the stage: say so, not "convert the file"
                raise InputError(
                    f"the virtual stage set by rig, rig_mass_kg, rig_damping_Ns_per_m and rig_resonance_Hz moves "
                    f"{peak * 1e3:.3g} mm in the calibration's {name} experiment, beyond the ±{records.POSITION_LIMIT_M * 1e3:g} "
                    "mm a record may hold: its values are too far from the stage the calibration's excitation is made for",
                    parameter=("rig", "rig_mass_kg", "rig_damping_Ns_per_m", "rig_resonance_Hz"))
            cols = {"time_s": r.time_s, "voltage_V": r.voltage_V, "position_m": r.position_m}
            out[name] = records.record_from_arrays(cols, kind="open", source=f"data/{name}.csv")
        out["wide"] = [out["wide"]]
        return out

    def step_records(self, controller_model: StageModel, targets_m, seed: int, progress=None, *,
                     rise_s: float = STEP["rise_s"], duration_s: float = STEP["duration_s"]) -> list:
        """The step tests with ``controller_model``'s controller, as Records (named "step_<target>mm.csv")."""
        from nanocal.analysis.feedforward import simulate_steps
        from nanocal.analysis.metrics import target_key

        res = simulate_steps(self.truth, controller_model, targets_m, rise_s=rise_s, duration_s=duration_s,
                             seed=seed, progress=progress)
        return [_closed_record(r, f"step_{target_key(t)}mm.csv") for t, r in zip(targets_m, res)]

    def tune_feedforward(self, start: StageModel, targets_m, *, rise_s: float, duration_s: float, seed: int,
                         progress=None):
        """Step tests with ``start``'s law, the tuning, and the same steps again with the tuned law.

        Returns (FeedforwardResult with before/after measured on this rig, the "before" Records).
        """
        from nanocal.analysis.feedforward import (FeedforwardResult, fit_feedforward, simulate_steps, step_errors,
                                                  tuned_model)
        from nanocal.progress import part

        res_before = simulate_steps(self.truth, start, targets_m, rise_s=rise_s, duration_s=duration_s, seed=seed,
                                    progress=part(progress, 0.0, 0.5, "before: "))
        recs = [_closed_record(r, f"step {t * 1e3:+g} mm") for t, r in zip(targets_m, res_before)]
        fit = fit_feedforward(recs, start)
        if fit.positive is None and fit.negative is None:
            raise InputError("no settled step in either direction")
        tuned = tuned_model(start, fit)
        res_after = simulate_steps(self.truth, tuned, targets_m, rise_s=rise_s, duration_s=duration_s,
                                   seed=seed + 1000, progress=part(progress, 0.5, 1.0, "after: "))
        result = FeedforwardResult(fit, start, tuned, step_errors(res_before, targets_m),
                                   step_errors(res_after, targets_m), "re-run on the simulator", truth=self.truth)
        return result, recs

    def closed_chirp(self, controller_model: StageModel, seed: int):
        """The closed-loop chirp of the reference (Fig. 6.3's amplitude), as a Record."""
        from nanocal import signals
        from nanocal.sim.controller import references_from_position, require_stable, simulate_closed_loop

        fs = self.truth.rig.sample_rate_Hz
        ch = signals.chirp(CLOSED_CHIRP["f0_Hz"], CLOSED_CHIRP["f1_Hz"], CLOSED_CHIRP["rate_Hz_per_s"],
                           CLOSED_CHIRP["amplitude_m"], fs)
        r = simulate_closed_loop(self.truth, references_from_position(ch.signal, fs), controller_model=controller_model,
                                 seed=seed)
        require_stable(r, "the closed-loop chirp")
        return _closed_record(r, "data/closed_chirp.csv")


# ---- a folder of measured records -----------------------------------------------------------------


@dataclass
class RecordFolder:
    """The calibration's experiments as measured files (the naming convention of the README)."""

    folder: Path
    prbs: Path
    chirp: Path
    steps: list[Path]
    wide: list[Path]
    closed_chirp: Path | None
    virtual: bool = field(default=False, init=False)

    @property
    def paths(self) -> list[Path]:
        return [self.prbs, self.chirp, *self.steps, *self.wide] + ([self.closed_chirp] if self.closed_chirp else [])

    def read(self, model: StageModel | None = None, **options) -> dict:
        """Every record read and checked (a refusal names the file): {"prbs", "chirp", "wide", "steps", "closed_chirp"}.

        ``options``: read_record's reading options (columns, time_unit, window, detrend, resample, comment,
        skip_rows, sep, decimal),
        the same for every record (a ``reference_m`` entry of ``columns`` is for the closed-loop ones).
        With ``model``, a rate below 5 times its lowest natural frequency is refused (a time unit slip)."""
        from nanocal import records
        from nanocal.analysis.metrics import target_key

        f0 = None if model is None else records.lowest_natural_frequency_Hz(model)
        unit = options.get("time_unit", "s")
        open_options = dict(options)
        if options.get("columns"):
            open_options["columns"] = {k: v for k, v in options["columns"].items() if k != "reference_m"} or None

        def read_record(path, kind):
            rec = records.read_record(path, kind, **(open_options if kind == "open" else options))
            records.check_sample_rate(rec, f0, time_unit=unit, what="the theory model the calibration starts from")
            return rec

        out = {"prbs": read_record(self.prbs, "open"), "chirp": read_record(self.chirp, "open"),
               "wide": [read_record(p, "open") for p in self.wide]}
        seen: dict[str, Path] = {}
        steps = []
        for p in self.steps:
            rec = read_record(p, "closed")
            t = float(rec.reference_m[-1])
            if t == 0.0:
                raise InputError(f"{rec.path}: the reference ends at 0 m; a step record must end at its target")
            if target_key(t) in seen:
                raise InputError(f"{rec.path}: a second step record to {t * 1e3:g} mm (also {seen[target_key(t)]}); "
                                 "give one record per target")
            seen[target_key(t)] = rec.path
            steps.append(rec)
        out["steps"] = steps
        out["closed_chirp"] = read_record(self.closed_chirp, "closed") if self.closed_chirp is not None else None
        return out


def _matches(folder: Path, prefix: str) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name.lower().startswith(prefix) and is_record_file(p))


def _one(folder: Path, prefix: str, what: str) -> Path:
    found = _matches(folder, prefix)
    if not found:
        raise InputError(f"data {folder}: no {prefix}*.csv ({what}) found", parameter="data")
    if len(found) > 1:
        raise InputError(f"data {folder}: {len(found)} {prefix}* records ({', '.join(p.name for p in found)}); give one",
                         parameter="data")
    return found[0]


def scan_record_folder(folder) -> RecordFolder:
    """The naming convention of a calibration's folder of records: prbs*, chirp*, steps/*, wide*
    (optional), closed_chirp* (optional); .csv, .csv.gz, .parquet or .mat."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"data {folder}: folder not found", parameter="data")
    if not folder.is_dir():
        raise InputError(f"data {folder}: not a folder (give the folder that holds prbs*.csv, chirp*.csv, steps/)",
                         parameter="data")
    prbs = _one(folder, "prbs", "the open-loop working record for identify")
    chirp = _one(folder, "chirp", "the open-loop validation record for identify")
    steps_dir = folder / "steps"
    if not steps_dir.is_dir():
        raise InputError(f"data {folder}: no steps/ folder (closed-loop step records for tune-feedforward) found",
                         parameter="data")
    steps = sorted(p for p in steps_dir.iterdir() if is_record_file(p))
    if not steps:
        raise InputError(f"data {steps_dir}: no step records (.csv, .csv.gz, .parquet or .mat) in it", parameter="data")
    closed = _matches(folder, "closed_chirp")
    if len(closed) > 1:
        raise InputError(f"data {folder}: {len(closed)} closed_chirp* records; give at most one", parameter="data")
    return RecordFolder(folder, prbs, chirp, steps, _matches(folder, "wide"), closed[0] if closed else None)


# ---- cross-axis coupling (chapter 7) ------------------------------------------------------------


def cross_coupling_records(model: StageModel, x_targets_m, y_values_m, *, coupling_scale: float, duration_s: float,
                           seed: int) -> list:
    """Settled steps to each x target with the second axis held at each y displacement, the coupling
    force being ``coupling_scale`` times eq. 7.5: [(x [m], y [m], Record with a ``position_y_m`` column)]."""
    from nanocal import records
    from nanocal.sim.controller import require_stable, simulate_closed_loop, step_references

    if any(abs(y) > 0.01 for y in y_values_m):
        raise InputError("y_values_m are displacements in metres within ±0.01 m", parameter="y_values_m")
    out = []
    for i, x in enumerate(x_targets_m):
        for j, y in enumerate(y_values_m):
            res = simulate_closed_loop(model, step_references(x, 0.1, duration_s, model.rig.sample_rate_Hz),
                                       seed=seed + 100 * i + j, cross_coupling=(y, coupling_scale))
            require_stable(res, f"the step to {x * 1e3:g} mm at y = {y * 1e3:g} mm")
            cols = res.to_columns()
            cols["position_y_m"] = np.full(res.time_s.size, y)
            rec = records.record_from_arrays(cols, kind="closed", source=f"x {x * 1e3:+g} mm, y {y * 1e3:g} mm")
            out.append((x, y, rec))
    return out
