"""Command pipelines: each takes typed arguments, computes with the library functions, writes
its report folder and returns the results dict (the same as `--json` prints).

The CLI (nanocal.cli) only parses and renders; everything a command does lives here so that it
can be called from Python as well.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nanocal.errors import Failure, InputError
from nanocal.model import StageModel, load_or_default


def _model_input(model_file: Path | None) -> tuple[StageModel, list[Path]]:
    model = load_or_default(model_file)
    return model, ([Path(model_file)] if model_file is not None else [])


# ---- range -------------------------------------------------------------------------------------


def range_command(*, law: str, model_file: Path | None, report_dir: Path | None, argv: list[str]) -> dict:
    from nanocal import flexure
    from nanocal.model import THEORETICAL_LAW
    from nanocal.report.run import Run

    model, inputs = _model_input(model_file)
    run = Run("range", argv, report_dir=report_dir, model=model, model_file=model_file, inputs=inputs,
              options={"law": law})
    with run:
        results = flexure.range_report(model, law)
        used = THEORETICAL_LAW if law == "theoretical" else model.force_law
        _range_figures(run, model, used, results)
        run.add_table(
            "Ranges",
            ["quantity", "positive [mm]", "negative [mm]"],
            [
                ["stress limit (eq. 3.14)", results["mechanical_range_m"] * 1e3, -results["mechanical_range_m"] * 1e3],
                ["safe range (30 % safety)", results["safe_range_m"] * 1e3, -results["safe_range_m"] * 1e3],
                ["continuous force 133.8 N", results["actuator_range_m"]["continuous"]["positive"] * 1e3,
                 results["actuator_range_m"]["continuous"]["negative"] * 1e3],
                ["peak force 445 N", results["actuator_range_m"]["peak"]["positive"] * 1e3,
                 results["actuator_range_m"]["peak"]["negative"] * 1e3],
            ],
        )
        run.add_table(
            "Encoder frequency limit (eq. 6.1, f = v_max / (4 dx))",
            ["sine amplitude", "frequency limit [Hz]"],
            [[k, v] for k, v in results["encoder_frequency_limit_Hz"].items()],
        )
        run.add_text(
            "Other figures",
            f"natural frequency of the linear model (eq. 3.4): {results['natural_frequency_Hz']:.4g} Hz; "
            f"cross-coupling force increase (eq. 7.5) at X = 1 mm, Y = 2 mm: "
            f"{results['cross_coupling_force_N_at_x1mm_y2mm']:.4g} N (Table 7.1 measured 2.74 N).",
        )
        run.results = results
        folder = run.finish()
    results = dict(results, report=str(folder))
    return results


def _range_figures(run, model: StageModel, law, results: dict) -> None:
    from nanocal import flexure
    from nanocal.model import THEORETICAL_LAW
    from nanocal.plotting import new_figure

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
    run.add_figure(fig, "force_law", "Force law", "Elastic force against displacement with the actuator's force limits.")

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
    run.add_figure(fig, "stress", "Stress limit", "Maximum normal stress (bending + axial) against displacement.")

    dx = np.logspace(-7, -2.5, 300)
    fig, ax = new_figure(figsize=(7, 4.2))
    ax.loglog(dx * 1e6, flexure.encoder_frequency_limit(dx, model.rig.encoder_max_speed_m_per_s), label="encoder limit")
    ax.axhline(model.rig.sample_rate_Hz / 2, color="r", ls="--", label="Nyquist frequency")
    ax.set_xlabel("sine amplitude dx [µm]")
    ax.set_ylabel("frequency limit [Hz]")
    ax.set_title("Encoder frequency limit (eq. 6.1, Fig. 6.6)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    run.add_figure(fig, "encoder_limit", "Encoder frequency limit",
                   "Highest frequency at which a sine of the given amplitude stays under the encoder's speed limit.")

    xg, yg = np.meshgrid(np.linspace(-1e-3, 1e-3, 81), np.linspace(0, 2e-3, 81))
    fig, ax = new_figure(figsize=(7, 4.2))
    cs = ax.contourf(xg * 1e3, yg * 1e3, flexure.cross_coupling_force(xg, yg, fx), levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax, label="ΔF_x [N]")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_title("Cross-coupling force increase (eq. 7.5, Fig. 7.3)")
    run.add_figure(fig, "cross_coupling", "Cross-coupling", "Extra x-force caused by a y displacement (eq. 7.5).")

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
    run.add_figure(fig, "duffing", "Duffing frequency response",
                   "All real branches of the harmonic-balance amplitude (direction-averaged law, eq. 3.21); "
                   "between the fold points (dotted) three branches coexist: the hysteresis of Fig. 3.10. "
                   "At 5.7 V the amplitudes reach several mm, where the neglected L^3 x^2/700 term matters.")




# ---- simulate ----------------------------------------------------------------------------------


def _parse_levels(text: str) -> list[float]:
    try:
        levels = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise InputError(f"--levels must be numbers separated by commas, got {text!r}") from None
    if not levels or not all(np.isfinite(levels)):
        raise InputError(f"--levels must be finite numbers separated by commas, got {text!r}")
    return levels


def build_excitation(
    signal: str, *, fs: float, duration: float, amplitude: float, f0: float, f1: float, rate: float | None,
    direction: str, frequency: float, order: int, bit_period: float, periods: int | None, levels: str,
    dwell: float, seed: int,
) -> np.ndarray:
    """The open-loop command [V] for `nanocal simulate` (validated; errors name the option)."""
    from nanocal import signals

    _check_duration(duration, fs)
    if not np.isfinite(amplitude) or amplitude <= 0:
        raise InputError(f"--amplitude must be > 0 V, got {amplitude:g}")
    if signal == "prbs":
        if periods is None:
            n_bit = max(1, int(round(bit_period * fs)))
            periods = max(1, int(duration * fs) // (n_bit * (2**order - 1))) if 2 <= order <= 31 else 1
        return signals.prbs(order, bit_period, amplitude, fs, periods=periods, seed=seed).signal
    if signal == "chirp":
        if direction not in ("up", "down"):
            raise InputError(f"--direction must be up or down, got {direction!r}")
        r = rate if rate is not None else abs(f1 - f0) / duration
        return signals.chirp(f0, f1, r, amplitude, fs, direction=direction).signal
    if signal == "multisine":
        return signals.multisine(f0, f1, duration, amplitude, fs, seed=seed).signal
    if signal == "sine":
        return signals.sine(frequency, amplitude, duration, fs).signal
    if signal == "step":
        return signals.step_sequence(_parse_levels(levels), dwell, fs).signal
    raise InputError(f"--signal must be one of prbs, chirp, multisine, sine, step; got {signal!r}")


def _check_out_path(out: Path) -> None:
    if out.suffix.lower() not in (".csv", ".parquet"):
        raise InputError(f"--out {out}: unknown extension {out.suffix!r}; use .csv or .parquet")
    if out.exists():
        raise InputError(f"--out {out}: already exists; nanocal never overwrites files — choose another name")


def simulate_command(
    *, out: Path, signal: str, duration: float, amplitude: float, f0: float, f1: float, rate: float | None,
    direction: str, frequency: float, order: int, bit_period: float, periods: int | None, levels: str,
    dwell: float, ideal: bool, intersample: str, model_file: Path | None, seed: int,
    report_dir: Path | None, argv: list[str],
) -> dict:
    from nanocal import records as data
    from nanocal.report.run import Run
    from nanocal.sim.plant import simulate_open_loop

    out = Path(out)
    _check_out_path(out)
    model, inputs = _model_input(model_file)
    fs = model.rig.sample_rate_Hz
    u = build_excitation(
        signal, fs=fs, duration=duration, amplitude=amplitude, f0=f0, f1=f1, rate=rate, direction=direction,
        frequency=frequency, order=order, bit_period=bit_period, periods=periods, levels=levels, dwell=dwell,
        seed=seed,
    )
    if np.max(np.abs(u)) > model.rig.dac_range_V:
        opt = "--levels" if signal == "step" else "--amplitude"
        raise InputError(f"{opt}: the command reaches {np.max(np.abs(u)):g} V, beyond the DAC's ±{model.rig.dac_range_V:g} V")
    options = dict(signal=signal, duration_s=duration, amplitude_V=amplitude, f0_Hz=f0, f1_Hz=f1, rate_Hz_per_s=rate,
                   direction=direction, frequency_Hz=frequency, order=order, bit_period_s=bit_period,
                   periods=periods, levels_V=levels, dwell_s=dwell, ideal=ideal, intersample=intersample)
    run = Run("simulate", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
              inputs=inputs, options=options, outputs=[("--out", out)])
    with run:
        sim = simulate_open_loop(model, u, seed=seed, ideal=ideal, intersample=intersample)
        _check_motion(run, model, sim.true_position_m)
        rec = data.record_from_arrays(sim.to_columns(), kind="open", generic=False, source=str(out))
        n_over = int(np.count_nonzero(sim.overspeed))
        if n_over:
            run.add_warning(
                f"the stage moved faster than the encoder's {model.rig.encoder_max_speed_m_per_s:g} m/s at {n_over} "
                "samples (column encoder_overspeed): a real encoder would lose counts there (eq. 6.1)"
            )
        _simulate_figures(run, sim)
        results = {
            "data_file": str(out),
            "signal": signal,
            "n_samples": int(u.size),
            "sample_rate_Hz": fs,
            "duration_s": u.size / fs,
            "max_abs_voltage_V": float(np.max(np.abs(sim.voltage_V))),
            "max_abs_position_m": float(np.max(np.abs(sim.position_m))),
            "max_abs_velocity_mps": float(np.max(np.abs(sim.velocity_mps))),
            "encoder_overspeed_samples": n_over,
            "seed": seed,
            "ideal": ideal,
        }
        run.results = results
        data.write_record(out, rec)
        run.add_output(out, "simulated open-loop record")
        folder = run.finish()
    return dict(results, report=str(folder), warnings=list(run.warnings))


def _check_motion(run, model: StageModel, x: np.ndarray) -> None:
    """A simulated motion beyond the rig is a failure (10 mm), beyond the stress limit a warning."""
    from nanocal import flexure

    peak = float(np.max(np.abs(x)))
    if peak > 0.01:
        raise Failure(
            f"the simulated stage moved {peak * 1e3:.3g} mm, beyond ±10 mm: the drive is far outside the rig's range "
            "(lower --amplitude, or move away from the resonance)"
        )
    limit = flexure.mechanical_range(model.flexure).stress_limit_m
    if peak > limit:
        run.add_warning(
            f"the simulated stage moved {peak * 1e3:.3g} mm, beyond the flexure's stress limit of {limit * 1e3:.3g} mm "
            "(eq. 3.14): the real stage would yield"
        )


def _simulate_figures(run, sim) -> None:
    from nanocal.plotting import new_figure

    fig, (a1, a2) = new_figure(2, 1, figsize=(8, 5.5), sharex=True)
    a1.plot(sim.time_s, sim.voltage_V, lw=0.6)
    a1.set_ylabel("voltage_V [V]")
    a1.grid(True, alpha=0.3)
    a2.plot(sim.time_s, sim.position_m * 1e6, lw=0.6)
    a2.set_ylabel("position_m [µm]")
    a2.set_xlabel("time [s]")
    a2.grid(True, alpha=0.3)
    a1.set_title("Simulated open-loop record")
    run.add_figure(fig, "record", "Record", "Command at the amplifier input and encoder position.")




# ---- check -------------------------------------------------------------------------------------


def parse_mat_columns(text: str | None) -> dict[str, str] | None:
    """`--mat-columns time_s=t,voltage_V=u` -> {"time_s": "t", "voltage_V": "u"}."""
    if not text:
        return None
    out = {}
    for item in text.split(","):
        name, sep, var = item.partition("=")
        if not sep or not name.strip() or not var.strip():
            raise InputError(f"--mat-columns: expected column=variable pairs separated by commas, got {item!r}")
        out[name.strip()] = var.strip()
    return out


def read_records(files, kind: str, *, generic: bool, mat_columns: str | None):
    from nanocal import records as data

    mapping = parse_mat_columns(mat_columns)
    if mapping and not any(Path(f).suffix.lower() == ".mat" for f in files):
        raise InputError("--mat-columns applies to .mat files only; none was given")
    return [data.read_record(f, kind, generic=generic, mat_columns=mapping if Path(f).suffix.lower() == ".mat" else None)
            for f in files]


def check_command(*, file: Path, kind: str, generic: bool, mat_columns: str | None = None) -> dict[str, Any]:
    (rec,) = read_records([file], kind, generic=generic, mat_columns=mat_columns)
    cols = {}
    for name in rec.frame.columns:
        v = rec.frame[name].to_numpy()
        cols[name] = {"min": float(v.min()), "max": float(v.max())}
    return {
        "file": str(file),
        "kind": rec.kind,
        "generic": generic,
        "n_samples": rec.n_samples,
        "sample_rate_Hz": rec.sample_rate_Hz,
        "duration_s": rec.duration_s,
        "columns": cols,
    }




# ---- step --------------------------------------------------------------------------------------


def controller_overrides(model: StageModel, **overrides) -> StageModel:
    """The model with the controller options the user gave (None = keep the model's)."""
    changes = {k: v for k, v in overrides.items() if v is not None}
    for key in ("kp", "ki", "kd", "newton_gain"):
        if key in changes and (not np.isfinite(changes[key]) or changes[key] < 0):
            raise InputError(f"--{key.replace('_', '-')} must be a finite number >= 0, got {changes[key]:g}")
    return model.with_controller(**changes) if changes else model


def _check_duration(duration: float, fs: float, option: str = "--duration") -> None:
    """A record length that is > 0 s and within the signal generators' sample limit."""
    from nanocal.signals import MAX_SAMPLES

    if not np.isfinite(duration) or duration <= 0:
        raise InputError(f"{option} must be > 0 s, got {duration:g}")
    if duration * fs > MAX_SAMPLES:
        raise InputError(f"{option} {duration:g} s is {duration * fs:.3g} samples at {fs:g} Hz, more than the limit "
                         f"of {MAX_SAMPLES} samples")


def run_step(model: StageModel, *, target: float, rise: float, duration: float, start: float, law: str,
             seed: int, ideal: bool, rate_limit: float | None):
    """One closed-loop step on the simulated rig; returns (result, metrics, warnings)."""
    from nanocal import signals
    from nanocal.sim.controller import require_stable, simulate_closed_loop, step_metrics, step_references
    from nanocal.model import THEORETICAL_LAW

    _check_duration(duration, model.rig.sample_rate_Hz)
    if not np.isfinite(rise) or rise <= 0:
        raise InputError(f"--rise must be > 0 s, got {rise:g}")
    if abs(target) > 0.01:
        raise InputError(f"--target {target:g} m is beyond 10 mm; targets are in metres (1 mm = 0.001)")
    if not np.isfinite(start) or start < 0:
        raise InputError(f"--start must be >= 0 s, got {start:g}")
    from nanocal import flexure

    warnings = []
    f_needed = abs(float(flexure.elastic_force(target, model.flexure, model.force_law)))
    lin, rig = model.linear, model.rig
    f_max = lin.force_constant_N_per_A * min(rig.dac_range_V * lin.amplifier_gain_A_per_V, rig.amplifier_current_limit_A)
    if f_needed > f_max:
        raise InputError(
            f"--target {target:g} m needs {f_needed:.4g} N to hold (eq. 5.3), more than the DAC and amplifier can give "
            f"({f_max:.4g} N)"
        )
    safe = flexure.mechanical_range(model.flexure).safe_range_m
    if abs(target) > safe:
        warnings.append(f"the target is beyond the safe range of ±{safe * 1e3:.4g} mm (eq. 3.14 with the safety factor)")
    fs = model.rig.sample_rate_Hz
    refs = step_references(target, rise, duration, fs, start_s=start, rate_limit_mps=rate_limit)
    vmax = model.rig.encoder_max_speed_m_per_s
    if rate_limit is None and signals.exceeds_rate(refs.position_m, vmax, fs):
        warnings.append(
            f"the reference moves faster than the encoder's {vmax:g} m/s (peak {np.max(np.abs(refs.velocity_mps)):.3g} m/s); "
            "use a longer --rise or --rate-limit"
        )
    res = simulate_closed_loop(model, refs, law=THEORETICAL_LAW if law == "theoretical" else None,
                               seed=seed, ideal=ideal)
    require_stable(res)
    metrics = step_metrics(res, target, start + rise)
    if np.isnan(metrics["settling_time_s"]):
        warnings.append("the position did not settle within the record; try a longer --duration")
    return res, metrics, warnings


def step_command(*, target: float, rise: float, duration: float, start: float, law: str, feedforward: str | None,
                 velocity: str | None, newton_gain: float | None, newton_stiffness: str | None, kp: float | None,
                 ki: float | None, kd: float | None, rate_limit: float | None, ideal: bool, out: Path | None,
                 model_file: Path | None, seed: int, report_dir: Path | None, argv: list[str]) -> dict:
    from nanocal import records as data
    from nanocal.report.run import Run

    if out is not None:
        _check_out_path(Path(out))
    model, inputs = _model_input(model_file)
    model = controller_overrides(model, feedforward=feedforward, velocity=velocity, newton_gain=newton_gain,
                                 newton_stiffness=newton_stiffness, kp=kp, ki=ki, kd=kd)
    options = dict(target_m=target, rise_s=rise, duration_s=duration, start_s=start, law=law,
                   rate_limit_mps=rate_limit, ideal=ideal, controller=model.to_dict()["controller"])
    run = Run("step", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file, inputs=inputs,
              options=options, outputs=[("--out", out)])
    with run:
        res, metrics, warns = run_step(model, target=target, rise=rise, duration=duration, start=start, law=law,
                                       seed=seed, ideal=ideal, rate_limit=rate_limit)
        for w in warns:
            run.add_warning(w)
        rec = data.record_from_arrays(res.to_columns(), kind="closed", source="step record")
        data.write_record(run.path_for("step.csv"), rec)
        data_file = run.final_path_for("step.csv")
        if out is not None:
            data.write_record(out, rec)
            run.add_output(out, "closed-loop step record")
        _step_figures(run, res, metrics)
        run.add_table(
            "Step response",
            ["quantity", "value"],
            [[k, v] for k, v in metrics.items()],
            note="errors are reference - position; percentages of |target|",
        )
        results = dict(metrics, law=law, controller=model.to_dict()["controller"],
                       data_file=str(out if out is not None else data_file))
        run.results = results
        folder = run.finish()
    return dict(results, report=str(folder), warnings=list(run.warnings))


def _step_figures(run, res, metrics) -> None:
    from nanocal.plotting import new_figure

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
    axes[2].set_ylabel("voltage_V [V]")
    axes[3].plot(t, res.velocity_mps * 1e3, "k-", lw=1.0, label="true")
    axes[3].plot(t, res.velocity_estimate_mps * 1e3, "g-", lw=0.7, label="estimate")
    axes[3].set_ylabel("velocity [mm/s]")
    axes[3].set_xlabel("time [s]")
    axes[3].legend()
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[0].set_title(f"Closed-loop step to {metrics['target_m'] * 1e3:g} mm: max transient error "
                      f"{metrics['max_transient_error_percent']:+.2f} %")
    run.add_figure(fig, "step", "Step response", "Reference and position, error, command voltage, and velocity (true and estimated).")




# ---- tune-pid ----------------------------------------------------------------------------------


def tune_pid_command(*, rule: str, ultimate_gain: float | None, ultimate_period: float | None, out: Path | None,
                     model_file: Path | None, report_dir: Path | None, argv: list[str]) -> dict:
    from nanocal.sim import controller as control
    from nanocal.report.run import Run

    if rule not in control.ZN_RULES:
        raise InputError(f"--rule must be one of {', '.join(control.ZN_RULES)}, got {rule!r}")
    if (ultimate_gain is None) != (ultimate_period is None):
        raise InputError("--ultimate-gain and --ultimate-period go together (give both or neither)")
    for name, v in (("--ultimate-gain", ultimate_gain), ("--ultimate-period", ultimate_period)):
        if v is not None and (not np.isfinite(v) or v <= 0):
            raise InputError(f"{name} must be > 0, got {v:g}")
    if out is not None and Path(out).exists():
        raise InputError(f"--out {out}: already exists; nanocal never overwrites files — choose another name")
    model, inputs = _model_input(model_file)
    unit = model.controller.pid_unit_V_per_m
    run = Run("tune-pid", argv, report_dir=report_dir, model=model, model_file=model_file, inputs=inputs,
              options=dict(rule=rule, ultimate_gain=ultimate_gain, ultimate_period_s=ultimate_period),
              outputs=[("--out", out)])
    with run:
        check = None
        if ultimate_gain is None:
            ku_v, tu = control.ultimate_by_simulation(model)
            ku_m, tu_m = control.ultimate_by_margin(model)
            check = {"ultimate_gain_V_per_m": ku_m, "ultimate_period_s": tu_m,
                     "relative_difference_gain": abs(ku_v - ku_m) / ku_m,
                     "relative_difference_period": abs(tu - tu_m) / tu_m}
            if check["relative_difference_gain"] > 0.01 or check["relative_difference_period"] > 0.01:
                raise Failure(
                    f"tune-pid: simulation (Ku {ku_v:.6g} V/m, Tu {tu * 1e3:.4g} ms) and gain margin "
                    f"(Ku {ku_m:.6g} V/m, Tu {tu_m * 1e3:.4g} ms) disagree by more than 1 %"
                )
            ku = ku_v / unit
            _zn_figure(run, model, ku_v)
        else:
            ku, tu = float(ultimate_gain), float(ultimate_period)
        kp, ki, kd = control.zn_gains(ku, tu, rule)
        results = {
            "ultimate_gain": ku, "ultimate_period_s": tu, "rule": rule, "kp": kp, "ki": ki, "kd": kd,
            "gain_unit_V_per_m": unit, "ultimate_gain_V_per_m": ku * unit,
            "kp_V_per_m": kp * unit, "ki_V_per_m_s": ki * unit, "kd_V_s_per_m": kd * unit,
            "margin_check": check,
        }
        run.add_table("Ziegler-Nichols (Table 4.1)", ["quantity", "value"], [[k, v] for k, v in results.items() if k != "margin_check"],
                      note=f"gains in Table 4.2 units: 1 unit = {unit:g} V/m of position error")
        if out is not None:
            tuned = model.with_controller(kp=kp, ki=ki, kd=kd)
            tuned.save(out)
            run.add_output(out, "model with the tuned PID gains")
            results["model_file"] = str(out)
        run.results = results
        folder = run.finish()
    return dict(results, report=str(folder))


def _zn_figure(run, model, ku_v: float) -> None:
    from nanocal.sim.controller import _oscillation
    from nanocal.plotting import new_figure

    fig, ax = new_figure(figsize=(8, 4))
    for f, style in ((0.9, "-"), (1.0, "-"), (1.1, "-")):
        t, dev = _oscillation(model, f * ku_v, seconds=1.0)
        ax.plot(t, dev * 1e6, style, lw=0.8, label=f"kp = {f:g} Ku")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("deviation from steady state [µm]")
    ax.set_title("P-only loop on the linear model (1 µm step): decaying, sustained, growing")
    ax.set_ylim(-2, 2)
    ax.grid(True, alpha=0.3)
    ax.legend()
    run.add_figure(fig, "ultimate_gain", "Ultimate gain", "The Ziegler-Nichols experiment on the simulated loop.")




# ---- tune-feedforward --------------------------------------------------------------------------


def _target_key(t: float) -> str:
    return f"{t * 1e3:+g}"


def _parse_targets(text: str | None) -> tuple[float, ...]:
    from nanocal.analysis.feedforward import STANDARD_TARGETS_M

    if text is None:
        return STANDARD_TARGETS_M
    try:
        vals = tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise InputError(f"--targets must be distances in metres separated by commas, got {text!r}") from None
    if not vals or any(not np.isfinite(v) or v == 0 or abs(v) > 0.01 for v in vals):
        raise InputError(f"--targets must be non-zero distances within ±0.01 m, got {text!r}")
    return vals


def _max_error_percent(res, target: float) -> float:
    e = res.reference_m - res.position_m
    i = int(np.argmax(np.abs(e)))
    return float(100.0 * e[i] / abs(target))


def _simulate_steps(truth: StageModel, controller_model: StageModel, targets, *, rise: float, duration: float,
                    seed: int, progress=None):
    from nanocal.sim.controller import require_stable, simulate_closed_loop, step_references

    out = []
    for i, t in enumerate(targets):
        res = simulate_closed_loop(truth, step_references(t, rise, duration, truth.rig.sample_rate_Hz),
                                   controller_model=controller_model, seed=seed + i)
        require_stable(res, f"the step to {t * 1e3:g} mm")
        out.append(res)
        if progress is not None:
            progress()
    return out


def tune_feedforward_command(*, files: list[Path], simulate: bool, rig_file: Path | None, law: str,
                             targets: str | None, rise: float, duration: float, out: Path | None, generic: bool,
                             mat_columns: str | None, model_file: Path | None, seed: int, report_dir: Path | None,
                             argv: list[str]) -> dict:
    from nanocal import flexure
    from nanocal import records as data
    from nanocal.analysis.feedforward import fit_feedforward
    from nanocal.model import THEORETICAL_LAW, load
    from nanocal.report.run import Run

    if simulate == bool(files):
        raise InputError("give step-test record FILES or --simulate (not both, not neither)")
    if out is not None and Path(out).exists():
        raise InputError(f"--out {out}: already exists; nanocal never overwrites files — choose another name")
    if not np.isfinite(rise) or rise <= 0:
        raise InputError(f"--rise must be > 0 s, got {rise:g}")
    model, inputs = _model_input(model_file)
    start = model.replace(force_law=THEORETICAL_LAW) if law == "theoretical" else model
    truth = None
    if simulate:
        truth = load(rig_file) if rig_file is not None else load_or_default(None)
        if rig_file is not None:
            inputs.append(Path(rig_file))
    _check_duration(duration, (truth or model).rig.sample_rate_Hz)
    tlist = _parse_targets(targets) if simulate else ()
    run = Run("tune-feedforward", argv, report_dir=report_dir, seed=seed, model=start, model_file=model_file,
              inputs=inputs + [Path(f) for f in files],
              options=dict(simulate=simulate, law=law, targets_m=list(tlist), rise_s=rise, duration_s=duration),
              outputs=[("--out", out)])
    with run:
        before: dict[str, float] = {}
        after: dict[str, float] = {}
        if simulate:
            from rich.progress import Progress

            with Progress(transient=True, console=_progress_console()) as prog:
                task = prog.add_task("step tests", total=2 * len(tlist))
                res_before = _simulate_steps(truth, start, tlist, rise=rise, duration=duration, seed=seed,
                                             progress=lambda: prog.advance(task))
                records = []
                for t, r in zip(tlist, res_before):
                    rec = data.record_from_arrays(r.to_columns(), kind="closed", source=f"step {t * 1e3:+g} mm")
                    name = f"steps/step_{_target_key(t)}mm.csv"
                    data.write_record(run.path_for(name), rec)
                    records.append(rec)
                    before[_target_key(t)] = _max_error_percent(r, t)
                fit = fit_feedforward(records, start)
                tuned = start.replace(force_law=fit.law(start.force_law), spring="law")  # the tuned law is the plant's spring
                res_after = _simulate_steps(truth, tuned, tlist, rise=rise, duration=duration, seed=seed + 1000,
                                            progress=lambda: prog.advance(task))
            for t, r in zip(tlist, res_after):
                after[_target_key(t)] = _max_error_percent(r, t)
        else:
            records = read_records(files, "closed", generic=generic, mat_columns=mat_columns)
            for rec in records:
                if not rec.has_column("reference_m"):
                    raise InputError(f"{rec.path}: column 'reference_m' is missing; tune-feedforward needs closed-loop step records")
            fit = fit_feedforward(records, start)
            tuned = start.replace(force_law=fit.law(start.force_law), spring="law")  # the tuned law is the plant's spring
            # after: predicted by simulating the same steps with the tuned law as truth and in the controller
            tl = [float(r.reference_m[-1]) for r in records]
            for rec, t in zip(records, tl):
                e = rec.reference_m - rec.position_m
                i = int(np.argmax(np.abs(e)))
                before[_target_key(t)] = float(100 * e[i] / abs(t))
            for t, r in zip(tl, _simulate_steps(tuned, tuned, tl, rise=rise, duration=duration, seed=seed)):
                after[_target_key(t)] = _max_error_percent(r, t)
        if fit.positive is None and fit.negative is None:
            raise InputError("no settled step in either direction")
        results = _feedforward_results(fit, tuned, before, after, simulate, truth)
        _feedforward_report(run, fit, start, tuned, before, after, results)
        model_path = Path(out) if out is not None else run.path_for("tuned_model.toml")
        tuned.save(model_path)
        results["model_file"] = str(out if out is not None else run.final_path_for("tuned_model.toml"))
        if out is not None:
            run.add_output(out, "model with the tuned force law")
        results["actuator_range_m"] = flexure.range_report(tuned, "model")["actuator_range_m"]
        run.results = results
        folder = run.finish()
    return dict(results, report=str(folder))


def _progress_console():
    from rich.console import Console

    return Console(stderr=True)


def _side_dict(est) -> dict | None:
    if est is None:
        return None
    d = {"errorL": est.errorL_N_per_m, "errorN": est.errorN,
         "uncertainty": {"errorL": est.sd_errorL, "errorN": est.sd_errorN},
         "records": est.records, "residuals_N": est.residuals_N, "errorN_identifiable": est.errorN_identifiable}
    if est.statement:
        d["statement"] = est.statement
    return d


def _feedforward_results(fit, tuned, before, after, simulate, truth) -> dict:
    res = {
        "positive": _side_dict(fit.positive),
        "negative": _side_dict(fit.negative),
        "max_transient_error_percent": {"before": before, "after": after},
        "after_is": "re-run on the simulator" if simulate else "predicted by simulating the tuned model",
        "law_used": {"positive": {"errorL": tuned.force_law.positive.errorL_N_per_m, "errorN": tuned.force_law.positive.errorN},
                     "negative": {"errorL": tuned.force_law.negative.errorL_N_per_m, "errorN": tuned.force_law.negative.errorN}},
        "settled_points": [{"record": p.source, "target_m": p.target_m, "position_m": p.position_m, "force_N": p.force_N,
                            "force_se_N": p.force_se_N, "hold_s": p.hold_s} for p in fit.points],
    }
    if truth is not None:
        res["truth"] = {"positive": {"errorL": truth.force_law.positive.errorL_N_per_m, "errorN": truth.force_law.positive.errorN},
                        "negative": {"errorL": truth.force_law.negative.errorL_N_per_m, "errorN": truth.force_law.negative.errorN}}
    return res


def _feedforward_report(run, fit, start, tuned, before, after, results) -> None:
    from nanocal import flexure
    from nanocal.plotting import new_figure

    rows = []
    mags = sorted({abs(float(k)) for k in before})
    for mag in mags:
        kp, kn = f"{mag:+g}", f"{-mag:+g}"
        rows.append([mag, before.get(kp), after.get(kp), before.get(kn), after.get(kn)])
    run.add_table("Max transient error [% of target] (layout of Table 5.1)",
                  ["|target| [mm]", "before, positive", "after, positive", "before, negative", "after, negative"], rows,
                  note=f"after: {results['after_is']}; error = reference - position")
    srows = []
    for side in ("positive", "negative"):
        d = results[side]
        if d is None:
            srows.append([side, "no records", "", "", ""])
            continue
        srows.append([side, d["errorL"], d["uncertainty"]["errorL"],
                      d["errorN"] if d["errorN"] is not None else "not identifiable",
                      d["uncertainty"]["errorN"] if d["uncertainty"]["errorN"] is not None else ""])
    run.add_table("Estimated correction factors (eq. 5.3)", ["direction", "errorL [N/m]", "sd", "errorN", "sd"], srows)
    for side in ("positive", "negative"):
        d = results[side]
        if d is not None and d.get("statement"):
            run.add_warning(f"{side}: {d['statement']}")
    x = np.linspace(-1.1e-3, 1.1e-3, 441)
    fig, (a1, a2) = new_figure(2, 1, figsize=(8, 7), sharex=True)
    a1.plot(x * 1e3, np.abs(flexure.elastic_force(x, start.flexure, start.force_law)), "--", label="before")
    a1.plot(x * 1e3, np.abs(flexure.elastic_force(x, tuned.flexure, tuned.force_law)), "-", label="after (tuned)")
    px = np.array([p.position_m for p in fit.points])
    pf = np.array([p.force_N for p in fit.points])
    a1.plot(px * 1e3, np.abs(pf), "ko", label="settled records")
    a1.set_ylabel("|force| [N]")
    a1.set_title("Force law before and after tuning (Fig. 5.16)")
    a1.legend()
    a1.grid(True, alpha=0.3)
    a2.plot(px * 1e3, pf - flexure.elastic_force(px, start.flexure, start.force_law), "s", label="before")
    a2.plot(px * 1e3, pf - flexure.elastic_force(px, tuned.flexure, tuned.force_law), "o", label="after")
    a2.axhline(0, color="k", lw=0.6)
    a2.set_xlabel("settled position [mm]")
    a2.set_ylabel("measured - law [N]")
    a2.legend()
    a2.grid(True, alpha=0.3)
    run.add_figure(fig, "force_law", "Force law", "The law before and after tuning with the settled force of each record.")
    rng = flexure.range_report(tuned, "model")["actuator_range_m"]
    run.add_table("Actuator-limited range with the tuned law", ["force", "positive [mm]", "negative [mm]"],
                  [["continuous 133.8 N", rng["continuous"]["positive"] * 1e3, rng["continuous"]["negative"] * 1e3],
                   ["peak 445 N", rng["peak"]["positive"] * 1e3, rng["peak"]["negative"] * 1e3]])




# ---- cross-coupling ----------------------------------------------------------------------------


def cross_coupling_command(*, files: list[Path], simulate: bool, table_7_1: bool, scale: float, x_targets: str | None,
                           y_values: str | None, duration: float, generic: bool, mat_columns: str | None,
                           model_file: Path | None, seed: int, report_dir: Path | None, argv: list[str]) -> dict:
    from nanocal.analysis import coupling
    from nanocal import records as data
    from nanocal.sim.controller import require_stable, simulate_closed_loop, step_references
    from nanocal.analysis.feedforward import settled_point
    from nanocal.report.run import Run

    modes = sum([bool(files), simulate, table_7_1])
    if modes != 1:
        raise InputError("give records FILES with position_y_m, or --simulate, or --table-7-1 (exactly one)")
    if not np.isfinite(scale) or scale < 0:
        raise InputError(f"--coupling-scale must be >= 0, got {scale:g}")
    model, inputs = _model_input(model_file)
    if simulate:
        _check_duration(duration, model.rig.sample_rate_Hz)
    run = Run("cross-coupling", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
              inputs=inputs + [Path(f) for f in files],
              options=dict(simulate=simulate, table_7_1=table_7_1, coupling_scale=scale))
    with run:
        scale_fit = None
        if table_7_1:
            lines = coupling.table_7_1_lines(model)
            mode = "table 7.1 (thesis, as given)"
        else:
            if simulate:
                xs = coupling.DEFAULT_X_TARGETS_M if x_targets is None else _parse_targets(x_targets)
                ys = coupling.DEFAULT_Y_M if y_values is None else _parse_levels(y_values)
                if any(abs(y) > 0.01 for y in ys):
                    raise InputError("--y-values are displacements in metres within ±0.01 m")
                records = []
                for i, x in enumerate(xs):
                    for j, y in enumerate(ys):
                        res = simulate_closed_loop(model, step_references(x, 0.1, duration, model.rig.sample_rate_Hz),
                                                   seed=seed + 100 * i + j, cross_coupling=(y, scale))
                        require_stable(res, f"the step to {x * 1e3:g} mm at y = {y * 1e3:g} mm")
                        cols = res.to_columns()
                        cols["position_y_m"] = np.full(res.time_s.size, y)
                        rec = data.record_from_arrays(cols, kind="closed", source=f"x {x * 1e3:+g} mm, y {y * 1e3:g} mm")
                        data.write_record(run.path_for(f"records/x{x * 1e3:+g}mm_y{y * 1e3:g}mm.csv"), rec)
                        records.append(rec)
                mode = "simulated"
            else:
                records = read_records(files, "closed", generic=generic, mat_columns=mat_columns)
                mode = "records"
            points = []
            for rec in records:
                if not rec.has_column("position_y_m"):
                    raise InputError(f"{rec.path or rec.source}: column 'position_y_m' is missing; cross-coupling needs the second axis's displacement")
                p = settled_point(rec, model)
                points.append((p.target_m, p.position_m, float(np.mean(rec.column("position_y_m"))), p.force_N))
            lines, scale_fit = coupling.analyse_points(points, model)
        rows = [[ln.x_m * 1e3, ln.slope_N_per_m * 1e-3, ln.intercept_N, ln.r, ln.delta_F_at_ymax_N, ln.y_max_m * 1e3,
                 ln.theory_delta_F_N] for ln in lines]
        run.add_table("Cross-axis coupling (Table 7.1 layout)",
                      ["X [mm]", "slope [N/mm]", "intercept [N]", "R", "ΔF at y_max [N]", "y_max [mm]", "eq. 7.5 ΔF [N]"], rows)
        _coupling_figure(run, model, lines)
        results = {
            "mode": mode,
            "lines": [{"x_m": ln.x_m, "slope_N_per_m": ln.slope_N_per_m, "intercept_N": ln.intercept_N, "r": ln.r,
                       "delta_F_at_ymax_N": ln.delta_F_at_ymax_N, "y_max_m": ln.y_max_m,
                       "theory_delta_F_N": ln.theory_delta_F_N} for ln in lines],
            "coupling_scale": scale_fit,
            "simulated_coupling_scale": scale if simulate else None,
        }
        run.results = results
        folder = run.finish()
    return dict(results, report=str(folder))


def _coupling_figure(run, model, lines) -> None:
    from nanocal import flexure
    from nanocal.plotting import new_figure

    fig, ax = new_figure(figsize=(8, 4.5))
    x = np.array([ln.x_m for ln in lines])
    order = np.argsort(x)
    ax.plot(x[order] * 1e3, np.array([ln.delta_F_at_ymax_N for ln in lines])[order], "o-", label="measured ΔF at y_max (line fit)")
    xx = np.linspace(-1.1e-3, 1.1e-3, 221)
    ymax = max(ln.y_max_m for ln in lines)
    ax.plot(xx * 1e3, np.abs(flexure.cross_coupling_force(xx, ymax, model.flexure)), "--", label=f"eq. 7.5 at y = {ymax * 1e3:g} mm")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("|ΔF_x| [N]")
    ax.set_title("Cross-axis coupling: force increase against X (Fig. 7.3 section)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    run.add_figure(fig, "cross_coupling", "Cross-coupling", "Force increase caused by the y displacement, measured and eq. 7.5.")
