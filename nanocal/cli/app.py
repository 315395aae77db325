"""The nanocal command line: parse options, call one command, render the result.

Heavy modules (numpy, scipy, numba, matplotlib, control) are imported inside the commands so
that `nanocal --help` starts fast. The shared options are in nanocal.cli.options, the entry point
(exit codes, one error line) in nanocal.cli.main.
"""

from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from nanocal.cli.options import (AcceptLowSnrOpt, GenericOpt, Intersample, IntersampleOpt, JsonOpt, MatColumnsOpt, ModelOpt,
                                 NoReportOpt, ObserverForce, ObserverForceOpt, ReportDirOpt, SeedOpt, _argv, _emit,
                                 _finite, _floats, reading_options)
from nanocal.errors import NanocalError

__all__ = ["app", "LawChoice", "range_cmd", "Direction",
           "SignalChoice", "simulate_cmd", "KindChoice", "check_cmd", "FeedforwardChoice", "VelocityChoice",
           "StiffnessChoice", "step_cmd", "RuleChoice", "tune_pid_cmd", "tune_feedforward_cmd", "cross_coupling_cmd",
           "chirp_test_cmd", "prbs_test_cmd", "identify_cmd", "diagnose_cmd", "InitialState", "compare_cmd",
           "calibrate_cmd", "bench_cmd", "rerun_cmd", "new_model_cmd"]

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},  # -h as --help, for every command
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="nanocal: identification and calibration of compliant nano-positioning stages "
    "(SI units throughout: m, s, V, N, Hz).",
)


# ---- range ---------------------------------------------------------------------------------
class LawChoice(str, Enum):
    """The values the CLI accepts for an option (LawChoice); .value is the library's string."""

    model = "model"
    theoretical = "theoretical"


@app.command("range", short_help="Motion range [m]: stress limit (eq. 3.14) and actuator limits.")
def range_cmd(
    law: LawChoice = typer.Option(
        LawChoice.model, "--law",
        help="Force law: the model's errorL/errorN (model) or the theory of eq. 3.18 (errorL = 0 N/m, errorN = 2.88).",
    ),
    model: Optional[Path] = ModelOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Motion range [m]: stress-limited (eq. 3.14, 30 % safety) and actuator-limited (133.8 N continuous, 445 N peak)."""
    _finite(locals())
    from nanocal.commands import range as cmd

    results = cmd.run(law=law.value, model_file=model, report_dir=report_dir, no_report=no_report, argv=_argv())
    _emit(results, as_json, "range")


# ---- simulate ------------------------------------------------------------------------------
class Direction(str, Enum):
    """The values the CLI accepts for an option (Direction); .value is the library's string."""

    up = "up"
    down = "down"


class SignalChoice(str, Enum):
    """The values the CLI accepts for an option (SignalChoice); .value is the library's string."""

    prbs = "prbs"
    chirp = "chirp"
    multisine = "multisine"
    sine = "sine"
    step = "step"


@app.command("simulate", short_help="Write an open-loop record of the model on the simulated rig.")
def simulate_cmd(
    out: Path = typer.Option(..., "--out", help="Record to write (.csv or .parquet); never overwritten.", dir_okay=False),
    signal: SignalChoice = typer.Option(SignalChoice.prbs, "--signal", help="Excitation of the open-loop test."),
    duration: float = typer.Option(10.0, "--duration", help="Record length [s] (prbs: rounded to whole periods if --periods is not given)."),
    amplitude: float = typer.Option(0.1, "--amplitude", help="Command amplitude at the amplifier input [V] (peak)."),
    f0: float = typer.Option(1.0, "--f0", help="chirp start / multisine lowest frequency [Hz]."),
    f1: float = typer.Option(300.0, "--f1", help="chirp end / multisine highest frequency [Hz]."),
    rate: Optional[float] = typer.Option(None, "--rate", help="chirp sweep rate [Hz/s] (default: |f1-f0|/duration)."),
    direction: Direction = typer.Option(Direction.up, "--direction", help="chirp direction: up (f0 -> f1 [Hz]) or down (f1 -> f0)."),
    frequency: float = typer.Option(40.0, "--frequency", help="sine frequency [Hz]."),
    order: int = typer.Option(10, "--order", help="prbs register order (period 2^order - 1 bits)."),
    bit_period: float = typer.Option(0.002, "--bit-period", help="prbs bit duration [s] (a whole number of samples)."),
    periods: Optional[int] = typer.Option(None, "--periods", help="prbs periods (default: as many as fit in --duration)."),
    levels: str = typer.Option("0.5,-0.5,1,-1,0", "--levels", metavar="V,V,...", help="step levels [V], comma separated."),
    dwell: float = typer.Option(1.0, "--dwell", help="step dwell time per level [s]."),
    ideal: bool = typer.Option(False, "--ideal", help="Bypass the instruments: no DAC or encoder quantisation, no noise."),
    intersample: Intersample = IntersampleOpt,
    model: Optional[Path] = ModelOpt,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Write an open-loop record (time_s, voltage_V, position_m) of the model on the simulated rig."""
    _finite(locals())
    from nanocal.commands import simulate as cmd

    results = cmd.run(
        out=out, signal=signal.value, duration=duration, amplitude=amplitude, f0=f0, f1=f1, rate=rate,
        direction=direction.value, frequency=frequency, order=order, bit_period=bit_period, periods=periods,
        levels=_floats(levels, "--levels"), dwell=dwell, ideal=ideal, intersample=intersample.value, model_file=model,
        seed=seed, report_dir=report_dir, no_report=no_report, argv=_argv(),
    )
    _emit(results, as_json, "simulate")


# ---- check ---------------------------------------------------------------------------------
class KindChoice(str, Enum):
    """The values the CLI accepts for an option (KindChoice); .value is the library's string."""

    auto = "auto"
    open = "open"
    closed = "closed"


@app.command("check", short_help="Validate a data record and summarise it (rate, duration, ranges).")
@reading_options
def check_cmd(
    file: Path = typer.Argument(..., help="Data record (.csv, .parquet or .mat).", dir_okay=False),
    kind: KindChoice = typer.Option(KindChoice.auto, "--kind", help="open (time_s, voltage_V, position_m), closed (+ reference_m) or auto."),
    generic: bool = GenericOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    model: Optional[Path] = typer.Option(
        None, "--model", dir_okay=False,
        help="Stage model file (TOML) whose lowest natural frequency [Hz] the record's rate is checked against. "
        "Default: the thesis rig shipped with nanocal.",
    ),
    as_json: bool = JsonOpt,
) -> None:
    """Validate a data record against the file rules and summarise it (rate [Hz], duration [s], ranges)."""
    _finite(locals())
    from nanocal.commands import check as cmd

    results = cmd.run(file=file, kind=kind.value, generic=generic, mat_columns=mat_columns, model_file=model,
                      reading=reading)
    _emit(results, as_json, "check")


# ---- step ----------------------------------------------------------------------------------
class FeedforwardChoice(str, Enum):
    """The values the CLI accepts for an option (FeedforwardChoice); .value is the library's string."""

    none = "none"
    linear = "linear"
    nonlinear = "nonlinear"


class VelocityChoice(str, Enum):
    """The values the CLI accepts for an option (VelocityChoice); .value is the library's string."""

    derivative = "derivative"
    observer_low = "observer-low"
    observer_medium = "observer-medium"
    observer_high = "observer-high"


class StiffnessChoice(str, Enum):
    """The values the CLI accepts for an option (StiffnessChoice); .value is the library's string."""

    constant = "constant"
    position = "position"


def _val(e):
    return None if e is None else e.value


@app.command("step", short_help="A closed-loop step on the simulated rig (Fig. 4.5 controller).")
def step_cmd(
    target: float = typer.Option(..., "--target", help="Step size [m] (e.g. 0.0001 for 0.1 mm; negative moves the other way)."),
    rise: float = typer.Option(0.1, "--rise", help="Rise time of the s-curve reference (eq. 4.1) [s]."),
    duration: float = typer.Option(1.0, "--duration", help="Record length [s]."),
    start: float = typer.Option(0.05, "--start", help="Rest before the rise starts [s]."),
    law: LawChoice = typer.Option(LawChoice.model, "--law", help="Feedforward force law: the model's errorL/errorN or theoretical (0 N/m, 2.88)."),
    feedforward: Optional[FeedforwardChoice] = typer.Option(None, "--feedforward", help="none, linear (m a + c v + k x) or nonlinear (m a + c v + F_el(x)); default: the model's."),
    velocity: Optional[VelocityChoice] = typer.Option(None, "--velocity", help="Velocity estimate: derivative or the observer of Table 4.3; default: the model's."),
    observer_force: Optional[ObserverForce] = ObserverForceOpt,
    newton_gain: Optional[float] = typer.Option(None, "--newton-gain", help="Scale of the Newton block's k and c [-]; default: the model's."),
    newton_stiffness: Optional[StiffnessChoice] = typer.Option(None, "--newton-stiffness", help="Newton stiffness: constant k or position-dependent (eq. 3.19)."),
    kp: Optional[float] = typer.Option(None, "--kp", help="PID proportional gain [V/m: volts at the amplifier input per metre of error]; default: the model's (thesis: 0.21278 Table 4.2 units x 411.93 = 87.65 V/m)."),
    ki: Optional[float] = typer.Option(None, "--ki", help="PID integral gain [V/(m s)]; default: the model's (thesis: 7622 V/(m s))."),
    kd: Optional[float] = typer.Option(None, "--kd", help="PID derivative gain [V s/m]; default: the model's (thesis: 0.672 V s/m)."),
    rate_limit: Optional[float] = typer.Option(None, "--rate-limit", help="Limit the reference's speed [m/s] (section 6.1); off by default."),
    ideal: bool = typer.Option(False, "--ideal", help="No amplifier noise, no DAC or encoder quantisation."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write the closed-loop record here (.csv or .parquet; never overwritten).", dir_okay=False),
    model: Optional[Path] = ModelOpt,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """A closed-loop s-curve step on the simulated rig with the controller of Fig. 4.5 (errors in m and % of target)."""
    _finite(locals())
    from nanocal.commands import step as cmd

    results = cmd.run(
        target=target, rise=rise, duration=duration, start=start, law=law.value, feedforward=_val(feedforward),
        velocity=_val(velocity), observer_force=_val(observer_force), newton_gain=newton_gain, newton_stiffness=_val(newton_stiffness), kp_V_per_m=kp,
        ki_V_per_m_s=ki, kd_V_s_per_m=kd, rate_limit=rate_limit, ideal=ideal, out=out, model_file=model, seed=seed,
        report_dir=report_dir, no_report=no_report, argv=_argv(),
    )
    _emit(results, as_json, "step")


# ---- tune-pid ------------------------------------------------------------------------------
class RuleChoice(str, Enum):
    """The values the CLI accepts for an option (RuleChoice); .value is the library's string."""

    pi = "pi"
    classic = "classic"
    pessen = "pessen"
    no_overshoot = "no-overshoot"


@app.command("tune-pid", short_help="Ziegler-Nichols PID tuning (the rules of Table 4.1).")
def tune_pid_cmd(
    rule: RuleChoice = typer.Option(RuleChoice.no_overshoot, "--rule", help="Ziegler-Nichols rule of Table 4.1."),
    ultimate_gain: Optional[float] = typer.Option(None, "--ultimate-gain", help="Skip the search: the ultimate gain Ku [V/m] (the thesis's Table 4.2 Ku = 1.0639 units x 411.93 V/m = 438.25 V/m)."),
    ultimate_period: Optional[float] = typer.Option(None, "--ultimate-period", help="Skip the search: Tu [s]."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the model with the tuned gains to this TOML file (never overwritten).", dir_okay=False),
    model: Optional[Path] = ModelOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Ziegler-Nichols PID tuning: find Ku [V/m] and Tu [s] of the P-only loop, then apply a rule (gains in V/m, V/(m s), V s/m).

    The JSON has the gains in SI (kp_V_per_m, ki_V_per_m_s, kd_V_s_per_m, ultimate_gain_V_per_m) and, as
    extra fields, in the thesis's Table 4.2 units (kp, ki, kd, ultimate_gain; 1 unit = the model's
    pid_unit_V_per_m, 411.93 V/m on the thesis rig).
    """
    _finite(locals())
    from nanocal.commands import tune_pid as cmd

    results = cmd.run(rule=rule.value, ultimate_gain_V_per_m=ultimate_gain, ultimate_period=ultimate_period,
                     out=out, model_file=model, report_dir=report_dir, no_report=no_report, argv=_argv())
    _emit(results, as_json, "tune_pid")


# ---- tune-feedforward ----------------------------------------------------------------------
@app.command("tune-feedforward", short_help="Tune errorL and errorN (eq. 5.3) from settled step tests.")
@reading_options
def tune_feedforward_cmd(
    files: Optional[list[Path]] = typer.Argument(None, help="Closed-loop step records (time_s, reference_m, position_m, voltage_V).", dir_okay=False),
    simulate: bool = typer.Option(False, "--simulate", help="Run the standard steps on the simulator, tune, and re-run them."),
    rig: Optional[Path] = typer.Option(None, "--rig", help="With --simulate: the simulated truth (model TOML). Default: the thesis rig.", dir_okay=False),
    law: LawChoice = typer.Option(LawChoice.model, "--law", help="Starting law: the model's errorL/errorN or theoretical (0 N/m, 2.88)."),
    targets: Optional[str] = typer.Option(None, "--targets", metavar="M,M,...", help="With --simulate: step targets [m], comma separated (default ±0.0001,±0.0005,±0.0008,±0.001)."),
    rise: float = typer.Option(0.1, "--rise", help="Rise time of the steps [s]."),
    duration: float = typer.Option(1.5, "--duration", help="Length of each step record [s]."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the tuned model here (TOML; never overwritten). Default: in the report folder.", dir_okay=False),
    observer_force: Optional[ObserverForce] = ObserverForceOpt,
    generic: bool = GenericOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    model: Optional[Path] = ModelOpt,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Estimate errorL [N/m] and errorN of eq. 5.3 for each direction from settled step tests."""
    _finite(locals())
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import tune_feedforward as cmd

    with progress_bar("step tests") as progress:
        results = cmd.run(
            files=list(files or []), simulate=simulate, rig_file=rig, law=law.value,
            targets=_floats(targets, "--targets", "distances in metres"), rise=rise, duration=duration, out=out,
            observer_force=_val(observer_force),
            generic=generic, mat_columns=mat_columns, model_file=model, seed=seed, report_dir=report_dir, no_report=no_report,
            argv=_argv(), progress=progress, reading=reading,
        )
    _emit(results, as_json, "tune_feedforward")


# ---- cross-coupling ------------------------------------------------------------------------
@app.command("cross-coupling", short_help="Cross-axis coupling force against y, beside eq. 7.5.")
@reading_options
def cross_coupling_cmd(
    files: Optional[list[Path]] = typer.Argument(None, help="Settled closed-loop records with a position_y_m column [m].", dir_okay=False),
    simulate: bool = typer.Option(False, "--simulate", help="Produce the records on the simulator with a cross-coupling force."),
    table_7_1: bool = typer.Option(False, "--table-7-1", help="Analyse the thesis's Table 7.1 as shipped."),
    coupling_scale: float = typer.Option(0.5, "--coupling-scale", help="With --simulate: the simulated coupling as a multiple of eq. 7.5 [-]."),
    x_targets: Optional[str] = typer.Option(None, "--x-targets", metavar="M,M,...", help="With --simulate: x targets [m], comma separated (default those of Table 7.1)."),
    y_values: Optional[str] = typer.Option(None, "--y-values", metavar="M,M,...", help="With --simulate: y displacements [m], comma separated (default 0 to 0.002)."),
    duration: float = typer.Option(1.5, "--duration", help="With --simulate: length of each record [s]."),
    generic: bool = GenericOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    model: Optional[Path] = ModelOpt,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Cross-axis coupling (chapter 7): x force [N] against the y displacement [m], beside eq. 7.5."""
    _finite(locals())
    from nanocal.commands import cross_coupling as cmd

    results = cmd.run(
        files=list(files or []), simulate=simulate, table_7_1=table_7_1, scale=coupling_scale, x_targets=_floats(x_targets, "--x-targets", "distances in metres"),
        y_values=_floats(y_values, "--y-values", "displacements in metres"), duration=duration, generic=generic, mat_columns=mat_columns, model_file=model, seed=seed,
        report_dir=report_dir, no_report=no_report, argv=_argv(), reading=reading,
    )
    _emit(results, as_json, "cross_coupling")


# ---- chirp-test / prbs-test -----------------------------------------------------------------
MeasuredOpt = typer.Option(None, "--measured", help="Analyse this measured record instead of simulating (.csv, .parquet, .mat).", dir_okay=False)
ExportOpt = typer.Option(None, "--export-only", help="Only write the excitation for the rig: FILE.mat (Simulink structure with time, Appendix B) and a CSV beside it.", dir_okay=False)


@app.command("chirp-test", short_help="Swept-sine test (chapter 6): FRF, coherence, resonances.")
@reading_options
def chirp_test_cmd(
    f0: float = typer.Option(0.0, "--f0", help="Start frequency [Hz]."),
    f1: float = typer.Option(300.0, "--f1", help="End frequency [Hz] (below the Nyquist frequency)."),
    rate: float = typer.Option(1.0, "--rate", help="Sweep rate [Hz/s] (chapter 6: 1 Hz/s)."),
    direction: Direction = typer.Option(Direction.up, "--direction", help="up (f0 -> f1 [Hz]) or down (f1 -> f0)."),
    amplitude: Optional[float] = typer.Option(None, "--amplitude", help="Amplitude: of the reference [m] closed loop (default 3e-6) or of the command [V] open loop (default 0.02)."),
    closed_loop: bool = typer.Option(False, "--closed-loop", help="Sweep the position reference through the controller (as the thesis) instead of the voltage open loop."),
    observer_force: Optional[ObserverForce] = ObserverForceOpt,
    measured: Optional[Path] = MeasuredOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="Where to write the simulated record (default ./chirp-<time>-<seed>-<id>.csv in the working directory; never overwritten).", dir_okay=False),
    export_only: Optional[Path] = ExportOpt,
    generic: bool = GenericOpt,
    accept_low_snr: bool = AcceptLowSnrOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    model: Optional[Path] = ModelOpt,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Variable-frequency sine test (chapter 6): record, FRF [m/V or m/m] with coherence, resonances [Hz]."""
    _finite(locals())
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import chirp_test as cmd

    with progress_bar("chirp-test") as progress:
        results = cmd.run(
            measured=measured, closed_loop=closed_loop, observer_force=_val(observer_force), f0=f0, f1=f1, rate=rate, direction=direction.value, amplitude=amplitude,
            out=out, export_only=export_only, generic=generic, mat_columns=mat_columns, model_file=model, seed=seed,
            report_dir=report_dir, no_report=no_report, argv=_argv(), progress=progress, reading=reading,
            accept_low_snr=accept_low_snr,
        )
    _emit(results, as_json, "chirp_test")


@app.command("prbs-test", short_help="Open-loop PRBS test (section 6.3): FRF and resonances.")
@reading_options
def prbs_test_cmd(
    order: int = typer.Option(10, "--order", help="Shift-register order (period 2^order - 1 bits)."),
    bit_period: float = typer.Option(0.002, "--bit-period", help="Bit duration [s] (a whole number of samples)."),
    amplitude: float = typer.Option(0.05, "--amplitude", help="Command amplitude [V] (0.05 V keeps the stage within ~0.1 mm)."),
    periods: int = typer.Option(4, "--periods", help="Number of PRBS periods."),
    measured: Optional[Path] = MeasuredOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="Where to write the simulated record (default ./prbs-<time>-<seed>-<id>.csv in the working directory; never overwritten).", dir_okay=False),
    export_only: Optional[Path] = ExportOpt,
    generic: bool = GenericOpt,
    accept_low_snr: bool = AcceptLowSnrOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    model: Optional[Path] = ModelOpt,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Open-loop maximum-length PRBS test: record, FRF [m/V] with coherence, resonances [Hz]."""
    _finite(locals())
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import prbs_test as cmd

    with progress_bar("prbs-test") as progress:
        results = cmd.run(
            measured=measured, order=order, bit_period=bit_period, amplitude=amplitude, periods=periods, out=out,
            export_only=export_only, generic=generic, mat_columns=mat_columns, model_file=model, seed=seed,
            report_dir=report_dir, no_report=no_report, argv=_argv(), progress=progress, reading=reading,
            accept_low_snr=accept_low_snr,
        )
    _emit(results, as_json, "prbs_test")


# ---- identify ------------------------------------------------------------------------------
@app.command("identify", short_help="Identify b0/(s^2 + a1 s + a0) and the physical m, c, k.")
@reading_options
def identify_cmd(
    working: Path = typer.Argument(..., help="Open-loop working record (time_s, voltage_V, position_m).", dir_okay=False),
    validation: Optional[Path] = typer.Option(None, "--validation", help="Open-loop validation record (fit % only).", dir_okay=False),
    keep_stiffness: bool = typer.Option(False, "--keep-stiffness", help="Keep the model's stiffness k [N/m]; estimate mass [kg] and damping [N s/m] only (Fig. 6.13)."),
    offset: bool = typer.Option(False, "--offset", help="Also estimate a constant output offset [m]."),
    keep_law: bool = typer.Option(False, "--keep-law", help="Keep the model's force law (eq. 5.3, errorL [N/m], errorN) as the identified plant's spring, for a model whose law was tuned. Default: the identified plant's spring is linear, k x [N/m]."),
    unusual_stage: bool = typer.Option(False, "--unusual-stage", help="The stage really differs from the model by 100 times or more in mass [kg] or stiffness [N/m]; without it such a result is refused as a unit slip (a voltage in mV, a position in mm)."),
    accept_low_snr: bool = AcceptLowSnrOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="Write the updated model here (TOML; never overwritten). Default: in the report folder.", dir_okay=False),
    intersample: Intersample = IntersampleOpt,
    generic: bool = GenericOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    model: Optional[Path] = ModelOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Identify b0/(s^2 + a1 s + a0) [m/V] by output error; physical m [kg], c [N s/m], k [N/m] through kf kd."""
    _finite(locals())
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import identify as cmd

    with progress_bar("identify") as progress:
        results = cmd.run(
            working=working, validation=validation, keep_stiffness=keep_stiffness, out=out,
            intersample=intersample.value, generic=generic, mat_columns=mat_columns, model_file=model,
            report_dir=report_dir, no_report=no_report, argv=_argv(), offset=offset, keep_law=keep_law,
            unusual_stage=unusual_stage, accept_low_snr=accept_low_snr, progress=progress,
            reading=reading,
        )
    _emit(results, as_json, "identify")


# ---- diagnose ------------------------------------------------------------------------------
@app.command("diagnose", short_help="Which effect the model misses, and how much adding it helps.")
@reading_options
def diagnose_cmd(
    measured: list[Path] = typer.Argument(..., help="Measured records (time_s [s], voltage_V [V], position_m [m]; open or closed loop): the model is driven with their voltage_V.", dir_okay=False),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the diagnosed model here (TOML; never overwritten). Default: in the report folder.", dir_okay=False),
    max_effects: int = typer.Option(4, "--max-effects", help="Stop after adding this many effects (1 to 8)."),
    intersample: Intersample = IntersampleOpt,
    generic: bool = GenericOpt,
    accept_low_snr: bool = AcceptLowSnrOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    model: Optional[Path] = ModelOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Where do model and measurement disagree, which effect is missing (the effect vocabulary of the README), and how much does adding it close the gap (fit %)."""
    _finite(locals())
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import diagnose as cmd

    with progress_bar("diagnose") as progress:
        results = cmd.run(
            files=measured, out=out, generic=generic, intersample=intersample.value, mat_columns=mat_columns,
            model_file=model, max_effects=max_effects, report_dir=report_dir, no_report=no_report, argv=_argv(), progress=progress,
            reading=reading, accept_low_snr=accept_low_snr,
        )
    _emit(results, as_json, "diagnose")


# ---- compare -------------------------------------------------------------------------------
class InitialState(str, Enum):
    """The values the CLI accepts for an option (InitialState); .value is the library's string."""

    zero = "zero"
    estimate = "estimate"


@app.command("compare", short_help="How well a model follows records it was not fitted on (MATLAB's compare).")
@reading_options
def compare_cmd(
    records: list[Path] = typer.Argument(..., help="Records (time_s [s], voltage_V [V], position_m [m]; open or closed loop): each model is driven with their measured voltage_V.", dir_okay=False),
    model: list[Path] = typer.Option(..., "--model", help="Stage model file (TOML) to compare; repeat (--model A --model B) to compare several side by side.", dir_okay=False),
    initial_state: InitialState = typer.Option(
        InitialState.zero, "--initial-state",
        help="Simulate from rest (zero) or from an initial position [m] and velocity [m/s] estimated by least squares from the record (estimate), as MATLAB's compare."),
    intersample: Intersample = IntersampleOpt,
    generic: bool = GenericOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    reading: dict = None,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Simulate each model driven by each record's measured voltage_V and compare with its position_m: fit [%], RMS and largest error (in the record's position unit: m, or the record's own with --generic) per record and over all records."""
    _finite(locals())
    from nanocal.commands import compare as cmd

    results = cmd.run(
        files=records, model_files=model, generic=generic, intersample=intersample.value,
        initial_state=initial_state.value, mat_columns=mat_columns, report_dir=report_dir, no_report=no_report,
        argv=_argv(), reading=reading,
    )
    _emit(results, as_json, "compare")


# ---- new-model -----------------------------------------------------------------------------
@app.command("new-model", short_help="Write a linear start model for your own stage or drive (kf kd, m, c, k).")
def new_model_cmd(
    force_constant: float = typer.Option(..., "--force-constant", metavar="N_PER_V", help="Force per volt at the amplifier input kf kd [N/V] (kf [N/A] times the amplifier's gain [A/V]); the physical m, c, k that identify reports scale with it."),
    mass: Optional[float] = typer.Option(None, "--mass", metavar="KG", help="Mass m [kg], a start value that identify estimates. Default: 1.824 kg, the thesis rig's."),
    damping: Optional[float] = typer.Option(None, "--damping", metavar="NS_PER_M", help="Damping c [N s/m], a start value. Default: 22.353 N s/m, the thesis rig's."),
    stiffness: Optional[float] = typer.Option(None, "--stiffness", metavar="N_PER_M", help="Stiffness k [N/m], a start value (and the k that identify --keep-stiffness keeps). Default: 129460 N/m, the thesis rig's."),
    no_spring: bool = typer.Option(False, "--no-spring", help="A drive without a spring: k = 0 N/m (not with --stiffness)."),
    sample_rate: Optional[float] = typer.Option(None, "--sample-rate", metavar="HZ", help="Sampling rate of the controller and records [Hz]. Default: 1000 Hz, the thesis rig's."),
    range_m: Optional[float] = typer.Option(None, "--range", metavar="M", help="Travel ±M [m]: the model's safe range (range, step). Default: the thesis flexure's 1.3247 mm (eq. 3.14 less 30 %)."),
    out: Path = typer.Option(..., "--out", help="Model file to write (TOML; never overwritten).", dir_okay=False),
    as_json: bool = JsonOpt,
) -> None:
    """Write a linear model (spring k x, no thesis force law, errorN = 0) of your own stage or drive, so that
    identify --model FILE reports its physical m [kg], c [N s/m], k [N/m]; the output says which defaults it took."""
    _finite(locals())
    from nanocal.commands import new_model as cmd

    results = cmd.run(out=out, force_constant=force_constant, mass=mass, damping=damping, stiffness=stiffness,
                      no_spring=no_spring, sample_rate=sample_rate, range_m=range_m, argv=_argv())
    _emit(results, as_json, "new_model")


# ---- batch ---------------------------------------------------------------------------------
class BatchTask(str, Enum):
    """The values the CLI accepts for an option (BatchTask); .value is the library's string."""

    identify_diagnose = "identify-diagnose"


@app.command("batch", short_help="Identify and diagnose many stages at once, on Dask.")
@reading_options
def batch_cmd(
    folder: Path = typer.Argument(..., help="Folder with one sub-folder per stage or record: identify.csv (open loop: identified) and optionally measured.csv (diagnosed with that model).", file_okay=False),
    task: BatchTask = typer.Option(BatchTask.identify_diagnose, "--task", help="What each item does: identify-diagnose (identify identify.csv, then diagnose measured.csv)."),
    workers: Optional[int] = typer.Option(None, "--workers", metavar="N", help="Worker processes of the local Dask cluster (default: one per core; not with --scheduler)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", metavar="ADDRESS", help="Run on an existing Dask cluster, e.g. tcp://host:8786 (not with --workers)."),
    store: Optional[Path] = typer.Option(None, "--store", metavar="FILE", help="SQLite store of finished items (default FOLDER/nanocal-batch.sqlite): a second run takes them from it and computes only the rest.", dir_okay=False),
    generic: bool = GenericOpt,
    reading: dict = None,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Identify and diagnose every sub-folder of FOLDER: physical m [kg], c [N s/m], k [N/m], effects and fits
    [%] per item, the fleet's medians and outliers; exit 1 when an item failed (the others are kept)."""
    _finite(locals())
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import batch as cmd

    with progress_bar("batch") as progress:
        results = cmd.run(folder=folder, task=task.value, workers=workers, scheduler=scheduler, store=store,
                          generic=generic, report_dir=report_dir, no_report=no_report, argv=_argv(), reading=reading,
                          progress=progress)
    _emit(results, as_json, "batch")
    if any(it["status"] == "failed" for it in results["items"]):
        raise typer.Exit(1)


# ---- calibrate -----------------------------------------------------------------------------
@app.command("calibrate", short_help="The whole calibration, from PRBS and chirp to the final model.")
@reading_options
def calibrate_cmd(
    data: Optional[Path] = typer.Option(None, "--data", help="Folder of measured records: prbs*.csv (open loop, working), chirp*.csv (open loop, validation), steps/*.csv (closed-loop steps), optional wide*.csv (open loop, wide range) and closed_chirp*.csv. Default: the built-in virtual rig.", file_okay=False),
    rig: Optional[Path] = typer.Option(None, "--rig", help="Virtual rig's truth (model TOML). Default: nanocal/resources/virtual_rig.toml.", dir_okay=False),
    rig_mass: Optional[float] = typer.Option(None, "--rig-mass", help="Virtual rig's true mass [kg] (overrides the rig file)."),
    rig_damping: Optional[float] = typer.Option(None, "--rig-damping", help="Virtual rig's true damping [N s/m]."),
    rig_resonance: Optional[float] = typer.Option(None, "--rig-resonance", help="Virtual rig's base-frame mode frequency [Hz]."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write the calibrated model here (TOML; never overwritten).", dir_okay=False),
    observer_force: Optional[ObserverForce] = ObserverForceOpt,
    reading: dict = None,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """The whole calibration: PRBS + chirp -> identify -> tune-pid -> steps -> tune-feedforward -> closed-loop chirp -> diagnose -> final model."""
    _finite(locals())
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import calibrate as cmd

    with progress_bar("calibrate") as progress:
        results = cmd.run(data_dir=data, rig_file=rig, rig_mass=rig_mass, rig_damping=rig_damping,
                          rig_resonance=rig_resonance, out=out, observer_force=_val(observer_force), seed=seed, report_dir=report_dir, no_report=no_report, argv=_argv(),
                          progress=progress, reading=reading)
    _emit(results, as_json, "calibrate")


# ---- bench ---------------------------------------------------------------------------------
@app.command("bench", short_help="Speed against the peer tools, and their agreement.")
def bench_cmd(
    quick: bool = typer.Option(False, "--quick", help="Smaller sizes (about a tenth) for a fast check."),
    report_dir: Optional[Path] = ReportDirOpt,
    no_report: bool = NoReportOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Speed against the peers in one run: times [s], ratio = peer / nanocal (> 1: nanocal faster), agreement."""
    from nanocal.cli.progress import progress_bar
    from nanocal.commands import bench as cmd

    with progress_bar("bench") as progress:
        results = cmd.run(quick=quick, report_dir=report_dir, no_report=no_report, argv=_argv(), progress=progress)
    _emit(results, as_json, "bench")


# ---- rerun ---------------------------------------------------------------------------------
@app.command("rerun", short_help="Re-run a report from its run.json and compare the results.")
def rerun_cmd(
    run_json: Path = typer.Argument(..., help="run.json of a finished report; its inputs must still have their recorded SHA-256.", dir_okay=False),
    report_dir: Optional[Path] = typer.Option(None, "--report-dir", help="Folder to create for the re-run (must not exist). Default: reports/<UTC time>-rerun-<id>/.", file_okay=False),
    as_json: bool = JsonOpt,
) -> None:
    """Re-run a report from its run.json in a new folder and compare (numbers within 1e-12 relative, files byte for byte)."""
    from nanocal.commands import rerun

    results = rerun.rerun_command(run_json=run_json, report_dir=report_dir, argv=_argv())
    _emit(results, as_json, "rerun")
    if not results["identical"]:
        raise NanocalError(f"{run_json}: the re-run differs from the recorded run in {len(results['differences'])} "
                           f"place(s); see {results['report']}")


# ---- version, metavars ----------------------------------------------------------------------
def _print_version(value: bool) -> None:
    if value:
        from nanocal import __version__

        sys.stdout.write(f"nanocal {__version__}\n")
        raise typer.Exit(0)


@app.callback()
def _top(
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                 help="Print the version (nanocal X.Y.Z) and exit."),
) -> None:
    """nanocal: identification and calibration of compliant nano-positioning stages (SI units throughout:
    m, s, V, N, Hz)."""


class _Command(typer.core.TyperCommand):
    """A command whose arguments show their metavar alone in the help (FILE, FILE...), without the
    parser's type name (<file>, <list[Path]>) after it."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        for param in self.params:
            if isinstance(param, typer.core.TyperArgument) and param.metavar is not None:
                shown = param.metavar + ("..." if param.nargs != 1 else "")
                param.display_type_rich = lambda ctx: None
                param._rich_display_name = lambda shown=shown: shown


def _set_metavars() -> None:
    """A plain metavar for every option and argument that has none of its own (FILE, DIR, FILE...,
    N, NUMBER, TEXT) instead of the parser's type names (<list[Path]>, <int range>); flags and
    choices keep their own display."""
    import inspect
    import typing

    def plain(hint) -> type | None:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return plain(args[0]) if typing.get_origin(hint) is typing.Union and len(args) == 1 else hint

    for info in app.registered_commands:
        if info.cls in (None, typer.core.TyperCommand):
            info.cls = _Command
        hints = typing.get_type_hints(info.callback)
        for name, param in inspect.signature(info.callback).parameters.items():
            opt, hint = param.default, plain(hints.get(name))
            if getattr(opt, "metavar", "") is not None or hint is bool:
                continue
            if isinstance(hint, type) and issubclass(hint, Enum):
                continue
            if typing.get_origin(hint) is list:
                opt.metavar = "FILE"
            elif hint is Path:
                opt.metavar = "DIR" if getattr(opt, "file_okay", True) is False else "FILE"
            else:
                opt.metavar = {int: "N", float: "NUMBER", str: "TEXT"}.get(hint)


_set_metavars()
