"""`nanocal simulate`: an open-loop record of the model on the simulated rig."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nanocal.commands._common import check_out_path, command, model_input
from nanocal.errors import InputError

__all__ = ["build_excitation", "record_figure", "run"]


def build_excitation(
    signal: str, *, fs: float, duration: float, amplitude: float, f0: float, f1: float, rate: float | None,
    direction: str, frequency: float, order: int, bit_period: float, periods: int | None, levels: list[float],
    dwell: float, seed: int,
) -> np.ndarray:
    """The open-loop command [V] of ``signal`` (validated; errors name the option)."""
    from nanocal import signals
    from nanocal.workflows.rig import check_duration

    check_duration(duration, fs)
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
        return signals.step_sequence(list(levels), dwell, fs).signal
    raise InputError(f"--signal must be one of prbs, chirp, multisine, sine, step; got {signal!r}")


def record_figure(sim):
    from nanocal.plotting import FigureItem, new_figure

    fig, (a1, a2) = new_figure(2, 1, figsize=(8, 5.5), sharex=True)
    a1.plot(sim.time_s, sim.voltage_V, lw=0.6)
    a1.set_ylabel("voltage [V]")
    a1.grid(True, alpha=0.3)
    a2.plot(sim.time_s, sim.position_m * 1e6, lw=0.6)
    a2.set_ylabel("position [µm]")
    a2.set_xlabel("time [s]")
    a2.grid(True, alpha=0.3)
    a1.set_title("Simulated open-loop record")
    return FigureItem("record", "Record", "Command at the amplifier input and encoder position.", fig)


@command({"voltage_V": "--amplitude"})
def run(
    *, out: Path, signal: str = "prbs", duration: float = 10.0, amplitude: float = 0.1, f0: float = 1.0,
    f1: float = 300.0, rate: float | None = None, direction: str = "up", frequency: float = 40.0, order: int = 10,
    bit_period: float = 0.002, periods: int | None = None, levels: list[float] = (0.5, -0.5, 1.0, -1.0, 0.0),
    dwell: float = 1.0, ideal: bool = False, intersample: str = "zoh", model_file: Path | None = None, seed: int = 0,
    report_dir: Path | None = None, argv: list[str] = ("nanocal", "simulate"), progress=None, no_report: bool = False,
) -> dict:
    from nanocal.report.run import Run
    from nanocal.workflows.rig import check_command_range, open_loop

    out = Path(out)
    check_out_path(out)
    model, inputs = model_input(model_file)
    fs = model.rig.sample_rate_Hz
    u = build_excitation(
        signal, fs=fs, duration=duration, amplitude=amplitude, f0=f0, f1=f1, rate=rate, direction=direction,
        frequency=frequency, order=order, bit_period=bit_period, periods=periods, levels=levels, dwell=dwell,
        seed=seed,
    )
    check_command_range(model, u, "levels_V" if signal == "step" else "amplitude_V")
    options = dict(signal=signal, duration_s=duration, amplitude_V=amplitude, f0_Hz=f0, f1_Hz=f1, rate_Hz_per_s=rate,
                   direction=direction, frequency_Hz=frequency, order=order, bit_period_s=bit_period,
                   periods=periods, levels_V=[float(v) for v in levels], dwell_s=dwell, ideal=ideal,
                   intersample=intersample)
    r = Run("simulate", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
            inputs=inputs, options=options, outputs=[("--out", out)], no_report=no_report)
    with r:
        ol = open_loop(model, u, seed=seed, ideal=ideal, intersample=intersample, source=str(out))
        sim = ol.sim
        for w in ol.warnings:
            r.add_warning(w)
        item = record_figure(sim)
        r.add_figure(item.figure, item.name, item.title, item.caption)
        results = {
            "data_file": str(out),
            "signal": signal,
            "n_samples": int(u.size),
            "sample_rate_Hz": fs,
            "duration_s": u.size / fs,
            "max_abs_voltage_V": float(np.max(np.abs(sim.voltage_V))),
            "max_abs_position_m": float(np.max(np.abs(sim.position_m))),
            "max_abs_velocity_mps": float(np.max(np.abs(sim.velocity_mps))),
            "encoder_overspeed_samples": ol.overspeed_samples,
            "seed": seed,
            "ideal": ideal,
        }
        r.results = results
        from nanocal.commands._excitation import write_sim_record

        write_sim_record(r, out, ol.record, "simulated open-loop record")  # published when the run completes
        r.finish()
    return dict(results, report=r.report, warnings=list(r.warnings))
