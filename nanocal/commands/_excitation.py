"""What `chirp-test` and `prbs-test` share: the files beside the report (the simulated record, the
excitation for the rig as the Simulink "structure with time" of Appendix B), and the report
pieces of a frequency-response test (warnings worded for the CLI, resonance tables, FRF files).

The numbers come from nanocal.analysis.frequency; this module words them and writes files.
"""

from __future__ import annotations

import datetime as _dt
import io
import math
from pathlib import Path

import numpy as np

from nanocal.analysis import frequency as fq
from nanocal.commands._common import PARAMETER_FLAGS, check_out_path
from nanocal.errors import InputError

# ---- the files beside the report ------------------------------------------------------------------


def check_exclusive(measured: Path | None, out: Path | None, export_only: Path | None) -> None:
    """--measured, --export-only and --out: analyse a record, or write an excitation, or simulate."""
    if measured is not None and export_only is not None:
        raise InputError("--measured and --export-only exclude each other (analyse a record or write an excitation)")
    if measured is not None and out is not None:
        raise InputError("--out names the simulated record; with --measured nothing is simulated")
    if export_only is not None and out is not None:
        raise InputError("--out names the simulated record; with --export-only use the --export-only file name")


def default_out(kind: str, seed: int) -> Path:
    """<kind>-<UTC time>-<seed>-<id>.csv in the working directory (never inside a folder of example data:
    the run's record belongs with the run), unique per run by construction: the id
    is this process's id (no two live processes share it) followed by a per-process count and two
    random bytes (runs of one process, a reused pid, another machine on a shared folder). Runs
    started in the same second with the same seed therefore never collide.

    (An --out the user names is refused if it exists; a default name is never an existing file.)
    """
    import os
    import secrets

    global _DEFAULT_COUNT
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    while True:
        _DEFAULT_COUNT += 1
        path = Path(f"{kind}-{stamp}-{seed}-{os.getpid():x}{_DEFAULT_COUNT}{secrets.token_hex(2)}.csv")
        if not os.path.lexists(path):
            return path


_DEFAULT_COUNT = 0


def export_paths(path: Path) -> tuple[Path, Path]:
    """(mat, csv) for --export-only PATH (PATH ends in .mat or .csv; the other has the same stem)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".mat":
        return path, path.with_suffix(".csv")
    if ext == ".csv":
        return path.with_suffix(".mat"), path
    raise InputError(f"--export-only {path}: use a .mat file name (a .csv with the same stem is written beside it)")


def check_export(mat: Path, csv: Path) -> None:
    for p in (mat, csv):
        if p.exists():
            raise InputError(f"--export-only {p}: already exists; nanocal never overwrites files — choose another name")


def check_destination(measured: Path | None, out: Path | None, export_only: Path | None, kind: str,
                      seed: int) -> tuple[Path | None, tuple[Path, Path] | None]:
    """(the record to simulate, (mat, csv) to export), checked before the run starts; None where not used."""
    if export_only is not None:
        mat, csv = export_paths(Path(export_only))
        check_export(mat, csv)
        return None, (mat, csv)
    if measured is None:
        out = Path(out) if out is not None else default_out(kind, seed)
        check_out_path(out)
        return out, None
    return None, None


def outputs(out: Path | None, export_only: Path | None) -> list[tuple[str, Path | None]]:
    """The files written beside the report, for Run's check that none lies inside it."""
    outs: list[tuple[str, Path | None]] = [("--out", out)]
    if export_only is not None:
        outs += [("--export-only", p) for p in export_paths(Path(export_only))]
    return outs


def write_excitation(run, mat: Path, csv: Path, time_s: np.ndarray, values: np.ndarray, column: str) -> None:
    """The excitation as Appendix B's ``X`` (``X.time``, ``X.signals.values``) and as a CSV, written under
    hidden temporary names that the run publishes when it completes (Run.stage_output)."""
    import scipy.io

    from nanocal import records, signals
    from nanocal.fileio import atomic_write_bytes

    check_export(mat, csv)
    for p in (mat, csv):
        p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"X": signals.export_matlab_struct(time_s, values)}, do_compression=True)
    atomic_write_bytes(run.stage_output(mat, "excitation as the Simulink structure with time X (Appendix B)"),
                       buf.getvalue())
    data = records.record_bytes({"time_s": np.asarray(time_s, float), column: np.asarray(values, float)}, ".csv",
                                source=str(csv))
    atomic_write_bytes(run.stage_output(csv, "excitation as CSV"), data)


def export(run, mat: Path, csv: Path, time_s: np.ndarray, values: np.ndarray, column: str) -> None:
    """write_excitation: both files are the run's outputs, published when it completes."""
    write_excitation(run, mat, csv, time_s, values, column)


def write_sim_record(run, out: Path, rec, description: str) -> None:
    """The simulated record, written under a hidden temporary name that the run publishes as ``out``
    when it completes (an interrupted run leaves no finished-looking record; see Run.stage_output)."""
    from nanocal import records
    from nanocal.fileio import atomic_write_bytes

    out = Path(out)
    data = records.record_bytes(rec, out.suffix.lower(), source=str(out))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create the folder {out.parent} ({exc.strerror or exc})") from None
    atomic_write_bytes(run.stage_output(out, description), data)


def finish(run, results: dict) -> dict:
    """Finish the report; the --json dict (results, report, warnings)."""
    run.results = results
    run.finish()
    return dict(results, report=run.report, warnings=list(run.warnings))


# ---- report pieces -----------------------------------------------------------------------------------


def add_figure(run, item) -> None:
    run.add_figure(item.figure, item.name, item.title, item.caption)


def alias_warning(fs: float, risk: tuple[str, float] | None) -> str | None:
    """The 0.3 fs warning of analysis.frequency.alias_risk, naming the CLI option."""
    if risk is None:
        return None
    name, f = risk
    option = PARAMETER_FLAGS.get(name, name)
    return (f"{option} = {f:g} Hz is above 0.3 fs = {fq.ALIAS_WARN_FRACTION * fs:g} Hz: with {fs:g} Hz sampling a "
            f"sine has fewer than {1 / fq.ALIAS_WARN_FRACTION:.3g} samples per period there and the held (ZOH) "
            "command is rich in aliases; the thesis stopped at 300 Hz at 1 kHz for this reason")


def record_warnings(run, checks: fq.RecordChecks) -> None:
    """The encoder's speed limit and the flexure's linear range, as the record shows them."""
    if checks.over_speed:
        run.add_warning(
            f"the stage moved at up to {checks.max_speed_mps:.3g} m/s in the record ({checks.speed_source}), faster "
            f"than the encoder's {checks.limit_mps:g} m/s: a real encoder loses counts there (eq. 6.1)"
        )
    if checks.beyond_linear_range:
        run.add_warning(
            f"the position reaches {checks.max_abs_position_m * 1e3:.3g} mm, beyond the ~0.2 mm where the flexure "
            "hardens (chapter 6 assumes small displacements): the response and its resonance frequencies then depend "
            "on the amplitude (Duffing, section 3.2.6); lower --amplitude for the linear behaviour"
        )


def coherence_warning(run, gap: fq.CoherenceGap | None, what: str, hint: str) -> None:
    if gap is not None:
        run.add_warning(
            f"the coherence of the {what} is below {fq.MIN_COHERENCE:g} on {100 * gap.n_low / gap.n_usable:.0f} % of the analysed "
            f"band ({gap.f_min_Hz:.4g}-{gap.f_max_Hz:.4g} Hz); no resonance is searched there — {hint}"
        )


def harmonic_warnings(run, harmonics: list[fq.Harmonic]) -> None:
    """Peaks at 2x, 3x (or 1/2, 1/3) of a stronger one: possibly a harmonic, not a mode."""
    for h in harmonics:
        run.add_warning(
            f"the peak at {h.resonance.frequency_Hz:.4g} Hz is at {h.ratio} x the stronger "
            f"{h.stronger.frequency_Hz:.4g} Hz one: it may be a harmonic from the nonlinear spring rather than a "
            "resonance; repeat with a smaller --amplitude (a resonance stays, a harmonic fades)"
        )


def encoder_warning(check: fq.SpeedCheck) -> str | None:
    if not check.exceeded:
        return None
    sp = check.speeds
    return (
        f"the {check.what} reaches a peak speed 2π·f·Δx = {sp['max_peak_speed_mps']:.3g} m/s at "
        f"{sp['at_frequency_Hz']:.4g} Hz (Δx = {sp['displacement_m'] * 1e6:.4g} µm), above the encoder's "
        f"{check.limit_mps:g} m/s from {check.first_over_Hz:.4g} Hz on: the encoder would lose counts there (eq. 6.1's "
        f"mean speed 4·Δx·f is {sp['max_mean_speed_mps_eq_6_1']:.3g} m/s, but the peak speed of a sine is π/2 times "
        "it and decides); lower --amplitude or --f1"
    )


def no_resonance_warning(run, resonances: list, searched: bool = True) -> None:
    if not resonances and searched:
        run.add_warning("no resonance stands out in the analysed band (coherence >= "
                        f"{fq.MIN_COHERENCE:g}, prominence >= {fq.MIN_PROMINENCE_DB:g} dB)")


def resonance_table(run, title: str, resonances: list, unit: str) -> None:
    run.add_table(
        title, ["frequency [Hz]", f"peak gain [{unit}]", "peak gain [dB]", "damping ratio", "|H| peaks at [Hz]"],
        [[r.frequency_Hz, r.peak_gain, 20 * math.log10(r.peak_gain), r.damping_ratio, r.peak_frequency_Hz]
         for r in resonances],
        note="frequency and damping from a local fit of one mode plus a smooth background (find_resonances)",
    )


def write_frf(run, name: str, est: fq.Estimate, unit_col: str) -> Path | None:
    """The estimate as a record in the report (frequency_Hz, magnitude, phase_deg, coherence); its final path
    (None: the run writes no report)."""
    from nanocal import records

    if not run.writes_report:
        return None
    frf = est.frf
    records.write_record(run.path_for(name), {
        "frequency_Hz": frf.frequency_Hz, unit_col: frf.magnitude, "phase_deg": frf.phase_deg,
        "coherence": frf.coherence,
    })
    run.add_output(run.path_for(name), "frequency response estimate")
    return run.final_path_for(name)
