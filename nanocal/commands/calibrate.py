"""`nanocal calibrate`: the whole calibration story, end to end (issue 7).

On the built-in virtual rig (``nanocal/resources/virtual_rig.toml``, the truth) or on a folder of
measured records (``--data DIR``), starting from the theory (Appendix A, the theoretical force law):

1. open-loop PRBS (working) and chirp (validation) records -> ``identify`` (m, c, k);
2. ``tune-pid`` (Ziegler-Nichols on the identified model);
3. closed-loop step tests with that controller and the theoretical law -> ``tune-feedforward``
   (errorL/errorN per direction);
4. a closed-loop chirp -> ``chirp-test`` (FRF, resonances);
5. a wide-range open-loop record -> ``diagnose`` (the missing effects);
6. the final model, and the step tests again with it (the Table 5.1 analogue after).

Each stage is the command itself, run on the records in the report's ``data/`` folder, with its
own report folder under ``stages/``. On the virtual rig the records are simulated first; the
truth is used for nothing else than producing them and being shown beside the results.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nanocal.errors import InputError
from nanocal.model import THEORETICAL_LAW, StageModel

RECORD_EXTENSIONS = (".csv", ".parquet", ".mat")

# the virtual rig's experiments (chosen for the thesis rig; all in SI units)
PRBS = dict(order=10, bit_period_s=0.002, amplitude_V=0.1, periods=4)  # section 6.3, linear range
OPEN_CHIRP = dict(f0_Hz=1.0, f1_Hz=250.0, rate_Hz_per_s=10.0, amplitude_V=0.05)
CLOSED_CHIRP = dict(f0_Hz=1.0, f1_Hz=250.0, rate_Hz_per_s=5.0, amplitude_m=3e-6)  # Fig. 6.3's amplitude
STEP = dict(rise_s=0.1, duration_s=1.5)
WIDE = dict(duration_s=40.0, slow_V=3.2, slow_Hz=1.1, broadband_V=0.4, band_Hz=220.0)  # about +-0.9 mm
MAX_STEP_ERROR_PERCENT = 2.0  # the acceptance figure for the steps after calibration


def virtual_rig_path() -> Path:
    return Path(__file__).resolve().parents[1] / "resources" / "virtual_rig.toml"


def theory_model() -> StageModel:
    """The starting point: Appendix A's linear part and the theoretical law (errorL 0, errorN 2.88)."""
    from nanocal.model import default_model

    m = default_model()
    return m.replace(force_law=THEORETICAL_LAW, name="theory (Appendix A, theoretical force law)").with_effects([])


def load_truth(rig_file: Path | None, mass: float | None, damping: float | None, resonance_hz: float | None) -> StageModel:
    from nanocal.model import Effect, load

    truth = load(rig_file if rig_file is not None else virtual_rig_path())
    for name, v in (("--rig-mass", mass), ("--rig-damping", damping), ("--rig-resonance", resonance_hz)):
        if v is not None and (not math.isfinite(v) or v <= 0):
            raise InputError(f"{name} must be > 0, got {v:g}")
    if mass is not None or damping is not None:
        truth = truth.with_linear(mass_kg=mass if mass is not None else truth.linear.mass_kg,
                                  damping_Ns_per_m=damping if damping is not None else truth.linear.damping_Ns_per_m)
    if resonance_hz is not None:
        if resonance_hz >= 0.45 * truth.rig.sample_rate_Hz:
            raise InputError(f"--rig-resonance {resonance_hz:g} Hz must lie below 0.45 of the sample rate "
                             f"({0.45 * truth.rig.sample_rate_Hz:g} Hz)")
        res = [e for e in truth.effects if e.name == "resonance"]
        others = [e for e in truth.effects if e.name != "resonance"]
        params = dict(res[0].params) if res else {"damping_ratio": 0.02, "weight": 0.03}
        params["frequency_hz"] = float(resonance_hz)
        truth = truth.with_effects(others + [Effect("resonance", params)] + res[1:])
    return truth


# ---- the parameters compared at every stage --------------------------------------------------


def effective_parameters(model: StageModel) -> dict:
    """What the model's plant really is (as the simulator compiles it): m, c, small-signal k,
    errorL/errorN per direction (k0 of eq. 5.3 taken off) and the extra modes' frequencies."""
    from nanocal.sim.kernels import P_C, P_KNEG, P_KPOS, P_M, P_NNEG, P_NPOS
    from nanocal.sim.plant import compile_plant

    p = compile_plant(model)
    k0 = model.flexure.k_cbpm_N_per_m + model.flexure.k_xyz_N_per_m
    kp, kn = float(p.p[P_KPOS]), float(p.p[P_KNEG])
    return {
        "mass_kg": float(p.p[P_M]),
        "damping_Ns_per_m": float(p.p[P_C]),
        "stiffness_N_per_m": 0.5 * (kp + kn),
        "errorL_positive_N_per_m": kp - k0,
        "errorN_positive": float(p.p[P_NPOS]),
        "errorL_negative_N_per_m": kn - k0,
        "errorN_negative": float(p.p[P_NNEG]),
        "resonance_frequencies_hz": sorted(float(w) / (2 * math.pi) for w in p.modes[:, 0]),
    }


PARAM_ROWS = [
    ("mass_kg", "mass m [kg]"),
    ("damping_Ns_per_m", "damping c [N s/m]"),
    ("stiffness_N_per_m", "small-signal stiffness k [N/m] (mean of both directions)"),
    ("errorL_positive_N_per_m", "errorL, x > 0 [N/m]"),
    ("errorN_positive", "errorN, x > 0 [-]"),
    ("errorL_negative_N_per_m", "errorL, x < 0 [N/m]"),
    ("errorN_negative", "errorN, x < 0 [-]"),
    ("resonance_frequencies_hz", "extra modes [Hz]"),
]


def errors_against_truth(recovered: dict, truth: dict) -> dict:
    """Relative error of each recovered parameter (the resonance: of the truth's modes, each to the
    nearest recovered one); None where the truth has nothing to compare with."""
    out = {}
    for key, _ in PARAM_ROWS:
        t, r = truth[key], recovered[key]
        if key == "resonance_frequencies_hz":
            out[key] = [min((abs(fr / ft - 1) for fr in r), default=None) for ft in t]
        else:
            out[key] = abs(r / t - 1) if t else None
    return out


# ---- the records --------------------------------------------------------------------------------


@dataclass
class DataFolder:
    prbs: Path
    chirp: Path
    steps: list[Path]
    wide: list[Path]
    closed_chirp: Path | None


def _matches(folder: Path, prefix: str) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.name.lower().startswith(prefix)
                  and p.suffix.lower() in RECORD_EXTENSIONS)


def scan_data_folder(folder: Path) -> DataFolder:
    """The naming convention of --data DIR (README): prbs*, chirp*, steps/*, wide* (optional),
    closed_chirp* (optional); .csv, .parquet or .mat."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"--data {folder}: folder not found")
    if not folder.is_dir():
        raise InputError(f"--data {folder}: not a folder (give the folder that holds prbs*.csv, chirp*.csv, steps/)")
    prbs = _matches(folder, "prbs")
    chirp = _matches(folder, "chirp")
    if not prbs:
        raise InputError(f"--data {folder}: no prbs*.csv (the open-loop working record for identify) found")
    if len(prbs) > 1:
        raise InputError(f"--data {folder}: {len(prbs)} prbs* records ({', '.join(p.name for p in prbs)}); give one")
    if not chirp:
        raise InputError(f"--data {folder}: no chirp*.csv (the open-loop validation record for identify) found")
    if len(chirp) > 1:
        raise InputError(f"--data {folder}: {len(chirp)} chirp* records ({', '.join(p.name for p in chirp)}); give one")
    steps_dir = folder / "steps"
    if not steps_dir.is_dir():
        raise InputError(f"--data {folder}: no steps/ folder (closed-loop step records for tune-feedforward) found")
    steps = sorted(p for p in steps_dir.iterdir() if p.is_file() and p.suffix.lower() in RECORD_EXTENSIONS)
    if not steps:
        raise InputError(f"--data {steps_dir}: no step records (.csv, .parquet or .mat) in it")
    closed = _matches(folder, "closed_chirp")
    if len(closed) > 1:
        raise InputError(f"--data {folder}: {len(closed)} closed_chirp* records; give at most one")
    return DataFolder(prbs[0], chirp[0], steps, _matches(folder, "wide"), closed[0] if closed else None)


def _write(run, name: str, columns: dict, kind: str) -> Path:
    from nanocal import records as data

    rec = data.record_from_arrays(columns, kind=kind, source=name)
    path = run.path_for(name)
    data.write_record(path, rec)
    return path


def _wide_input(fs: float, seed: int) -> np.ndarray:
    from scipy import signal

    n = int(WIDE["duration_s"] * fs)
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    w = signal.lfilter(*signal.butter(4, WIDE["band_Hz"] / (fs / 2)), rng.normal(0.0, 1.0, n))
    taper = np.clip(t / 0.5, 0.0, 1.0)  # start from rest
    return taper * (WIDE["slow_V"] * np.sin(2 * np.pi * WIDE["slow_Hz"] * t) + WIDE["broadband_V"] * w / np.std(w))


def simulate_open_records(run, truth: StageModel, seed: int) -> dict[str, Path]:
    """The virtual rig's open-loop experiments, written to data/."""
    from nanocal import signals
    from nanocal.sim.plant import simulate_open_loop

    fs = truth.rig.sample_rate_Hz
    out = {}
    pr = signals.prbs(PRBS["order"], PRBS["bit_period_s"], PRBS["amplitude_V"], fs, periods=PRBS["periods"], seed=seed)
    ch = signals.chirp(OPEN_CHIRP["f0_Hz"], OPEN_CHIRP["f1_Hz"], OPEN_CHIRP["rate_Hz_per_s"], OPEN_CHIRP["amplitude_V"], fs)
    for name, u, s in (("data/prbs.csv", pr.signal, seed + 1), ("data/chirp.csv", ch.signal, seed + 2),
                       ("data/wide.csv", _wide_input(fs, seed + 3), seed + 4)):
        r = simulate_open_loop(truth, u, seed=s)
        out[name] = _write(run, name, {"time_s": r.time_s, "voltage_V": r.voltage_V, "position_m": r.position_m}, "open")
    return out


def simulate_steps(run, truth: StageModel, controller: StageModel, targets, seed: int, folder: str | None):
    """The step tests on `truth` with `controller`; their records written to `folder` (if given).
    Returns (closed-loop results, paths)."""
    from nanocal.commands.pipeline import _simulate_steps, _target_key

    res = _simulate_steps(truth, controller, targets, rise=STEP["rise_s"], duration=STEP["duration_s"], seed=seed)
    paths = []
    if folder is not None:
        for t, r in zip(targets, res):
            paths.append(_write(run, f"{folder}/step_{_target_key(t)}mm.csv", r.to_columns(), "closed"))
    return res, paths


def simulate_closed_chirp(run, truth: StageModel, controller: StageModel, seed: int) -> Path:
    from nanocal import signals
    from nanocal.sim.controller import references_from_position, require_stable, simulate_closed_loop

    fs = truth.rig.sample_rate_Hz
    ch = signals.chirp(CLOSED_CHIRP["f0_Hz"], CLOSED_CHIRP["f1_Hz"], CLOSED_CHIRP["rate_Hz_per_s"],
                       CLOSED_CHIRP["amplitude_m"], fs)
    r = simulate_closed_loop(truth, references_from_position(ch.signal, fs), controller_model=controller, seed=seed)
    require_stable(r, "the closed-loop chirp")
    return _write(run, "data/closed_chirp.csv", r.to_columns(), "closed")


# ---- the command ---------------------------------------------------------------------------------


def calibrate_command(*, data_dir: Path | None, rig_file: Path | None, rig_mass: float | None,
                      rig_damping: float | None, rig_resonance: float | None, out: Path | None, seed: int,
                      report_dir: Path | None, argv: list[str]) -> dict:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from nanocal.commands.pipeline import _progress_console
    from nanocal.report.run import Run

    t_start = time.perf_counter()
    if out is not None and Path(out).exists():
        raise InputError(f"--out {out}: already exists; nanocal never overwrites files — choose another name")
    virtual = data_dir is None
    if not virtual and (rig_file is not None or rig_mass is not None or rig_damping is not None or rig_resonance is not None):
        raise InputError("--rig and --rig-* describe the virtual rig; they do not go with --data")
    truth = load_truth(rig_file, rig_mass, rig_damping, rig_resonance) if virtual else None
    folder = None if virtual else scan_data_folder(Path(data_dir))
    start = theory_model()
    inputs = [Path(rig_file)] if rig_file is not None else []
    if folder is not None:
        from nanocal.commands.pipeline import read_records

        # every record checked before any work: a malformed one is named now
        read_records([folder.prbs, folder.chirp, *folder.wide], "open", generic=False, mat_columns=None)
        seen = {}
        for rec in read_records(folder.steps, "closed", generic=False, mat_columns=None):
            t = float(rec.reference_m[-1])
            if t == 0.0:
                raise InputError(f"{rec.path}: the reference ends at 0 m; a step record must end at its target")
            if round(t, 12) in seen:
                raise InputError(f"{rec.path}: a second step record to {t * 1e3:g} mm (also {seen[round(t, 12)]}); "
                                 "give one record per target")
            seen[round(t, 12)] = rec.path
        if folder.closed_chirp is not None:
            read_records([folder.closed_chirp], "closed", generic=False, mat_columns=None)
        inputs += [folder.prbs, folder.chirp, *folder.steps, *folder.wide] + ([folder.closed_chirp] if folder.closed_chirp else [])
    run = Run("calibrate", argv, report_dir=report_dir, seed=seed, model=start, inputs=inputs,
              options=dict(data=None if data_dir is None else str(data_dir), rig=None if rig_file is None else str(rig_file),
                           rig_mass_kg=rig_mass, rig_damping_Ns_per_m=rig_damping, rig_resonance_Hz=rig_resonance,
                           out=None if out is None else str(out)),
              outputs=[("--out", out)])
    stage_names = ["records", "identify", "tune-pid", "step tests", "tune-feedforward", "closed-loop chirp",
                   "diagnose", "final step tests", "report"]
    with run:
        with Progress(TextColumn("[bold]calibrate[/bold] {task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeElapsedColumn(), transient=True, console=_progress_console()) as prog:
            task = prog.add_task(stage_names[0], total=len(stage_names))

            def next_stage(i):
                prog.update(task, completed=i, description=stage_names[i] if i < len(stage_names) else "done")

            results = _calibrate(run, start, truth, folder, seed, next_stage)
            next_stage(len(stage_names) - 1)
            final_path = run.path_for("calibrated_model.toml")
            final_model = results.pop("_final_model")
            final_model.save(final_path)
            run.add_output(final_path, "calibrated stage model")
            wrote_out = False
            if out is not None and not Path(out).exists():
                final_model.save(out)
                run.add_output(out, "calibrated stage model (copy)")
                wrote_out = True
            elif out is not None:  # it appeared during the run: keep the work, say where the model is
                run.add_warning(f"--out {out}: appeared during the run and was not overwritten; the calibrated "
                                "model is calibrated_model.toml in the report folder")
            results["model_file"] = str(out) if wrote_out else str(run.final_path_for("calibrated_model.toml"))
            _publish_stage_paths(run)
            results["wall_time_s"] = time.perf_counter() - t_start  # not compared by nanocal rerun
            run.results = results
            report_folder = run.finish()
            next_stage(len(stage_names))
    return dict(results, report=str(report_folder), warnings=list(run.warnings))


def _publish_stage_paths(run) -> None:
    """The stage reports were written inside this run's work folder; their run.json and report.html
    name it. Before this run is published, point those paths to where the stages will be."""
    from nanocal.fileio import atomic_write_text

    work, final = str(run.work_dir), str(run.final_dir)
    for stage in sorted(run.path_for("stages").iterdir()):
        for name in ("run.json", "report.html"):
            p = stage / name
            if p.is_file():
                text = p.read_text("utf-8")
                if work in text:
                    atomic_write_text(p, text.replace(work, final), overwrite=True)


def _stage_run(run, name: str) -> Path:
    return run.path_for(f"stages/{name}")


def _calibrate(run, start: StageModel, truth: StageModel | None, folder: DataFolder | None, seed: int, next_stage) -> dict:
    from nanocal.analysis import diagnose as dg
    from nanocal.commands.excitation import chirp_test_command
    from nanocal.analysis.feedforward import STANDARD_TARGETS_M
    from nanocal.analysis.identify import identify_command
    from nanocal.model import load
    from nanocal.commands.pipeline import _max_error_percent, _target_key, tune_feedforward_command, tune_pid_command

    virtual = truth is not None
    models: dict[str, StageModel] = {"theory": start}
    start_path = run.path_for("models/0-theory.toml")
    start.save(start_path)
    stages: list[dict] = []
    warnings: list[str] = []

    # 1. records
    if virtual:
        paths = simulate_open_records(run, truth, seed)
        prbs, chirp, wide = paths["data/prbs.csv"], paths["data/chirp.csv"], [paths["data/wide.csv"]]
    else:
        prbs, chirp, wide = folder.prbs, folder.chirp, list(folder.wide)
    next_stage(1)

    # 2. identify (PRBS working, chirp validation)
    idr = identify_command(working=prbs, validation=chirp, keep_stiffness=False, out=run.path_for("models/1-identified.toml"),
                           intersample="zoh", generic=False, mat_columns=None, model_file=start_path,
                           report_dir=_stage_run(run, "1-identify"),
                           argv=["nanocal", "identify", str(prbs), "--validation", str(chirp), "--model", str(start_path)])
    identified = load(run.path_for("models/1-identified.toml"))
    models["identified"] = identified
    stages.append({"name": "identify", "fit_percent": idr["fit_percent"]["validation"],
                   "fit_percent_working": idr["fit_percent"]["working"], "report": "stages/1-identify/report.html"})
    next_stage(2)

    # 3. tune-pid: Ziegler-Nichols (Table 4.1, no overshoot as in the thesis) on the identified model
    pid_path = run.path_for("models/2-pid.toml")
    pr = tune_pid_command(rule="no-overshoot", ultimate_gain=None, ultimate_period=None, out=pid_path,
                          model_file=run.path_for("models/1-identified.toml"), report_dir=_stage_run(run, "2-tune-pid"),
                          argv=["nanocal", "tune-pid", "--model", str(run.path_for("models/1-identified.toml"))])
    pid_model = load(pid_path)
    models["PID tuned"] = pid_model
    stages.append({"name": "tune-pid", "fit_percent": None, "kp": pr["kp"], "ki": pr["ki"], "kd": pr["kd"],
                   "ultimate_gain": pr["ultimate_gain"], "ultimate_period_s": pr["ultimate_period_s"],
                   "report": "stages/2-tune-pid/report.html"})
    next_stage(3)

    # 4. step tests with that controller and the theoretical law (the "before" of Table 5.1)
    targets = STANDARD_TARGETS_M
    if virtual:
        res_before, step_paths = simulate_steps(run, truth, pid_model, targets, seed + 10, "data/steps")
        before = {_target_key(t): _max_error_percent(r, t) for t, r in zip(targets, res_before)}
    else:
        from nanocal.commands.pipeline import read_records

        step_paths = list(folder.steps)
        before = {}
        for rec in read_records(step_paths, "closed", generic=False, mat_columns=None):
            t = float(rec.reference_m[-1])
            if t == 0.0:
                raise InputError(f"{rec.path}: the reference ends at 0 m; a step record must end at its target")
            if _target_key(t) in before:
                raise InputError(f"{rec.path}: a second step record to {t * 1e3:g} mm; give one record per target")
            e = rec.reference_m - rec.position_m
            i = int(np.argmax(np.abs(e)))
            before[_target_key(t)] = float(100 * e[i] / abs(t))
    next_stage(4)

    # 5. tune-feedforward on the step records
    ff_path = run.path_for("models/3-feedforward.toml")
    ffr = tune_feedforward_command(files=step_paths, simulate=False, rig_file=None, law="model", targets=None,
                                   rise=STEP["rise_s"], duration=STEP["duration_s"], out=ff_path, generic=False,
                                   mat_columns=None, model_file=pid_path, seed=seed, report_dir=_stage_run(run, "3-tune-feedforward"),
                                   argv=["nanocal", "tune-feedforward", *map(str, step_paths), "--model", str(pid_path)])
    tuned = load(ff_path)
    models["feedforward tuned"] = tuned
    def side(d):
        return None if d is None else {k: d[k] for k in ("errorL", "errorN", "uncertainty") if k in d}

    stages.append({"name": "tune-feedforward", "fit_percent": None, "positive": side(ffr["positive"]),
                   "negative": side(ffr["negative"]),
                   "report": "stages/3-tune-feedforward/report.html"})
    next_stage(5)

    # 6. closed-loop chirp: FRF and resonances
    cc = simulate_closed_chirp(run, truth, tuned, seed + 20) if virtual else folder.closed_chirp
    chirp_res = None
    if cc is not None:
        chirp_res = chirp_test_command(measured=cc, closed_loop=True, f0=CLOSED_CHIRP["f0_Hz"], f1=CLOSED_CHIRP["f1_Hz"],
                                       rate=CLOSED_CHIRP["rate_Hz_per_s"], direction="up", amplitude=None, out=None,
                                       export_only=None, generic=False, mat_columns=None, model_file=ff_path, seed=seed,
                                       report_dir=_stage_run(run, "4-chirp-test"),
                                       argv=["nanocal", "chirp-test", "--measured", str(cc), "--closed-loop", "--model", str(ff_path)])
        stages.append({"name": "chirp-test", "fit_percent": None, "resonances_hz": chirp_res["resonances_hz"],
                       "report": "stages/4-chirp-test/report.html"})
    else:
        warnings.append("no closed_chirp* record in the data folder: no closed-loop FRF")
    next_stage(6)

    # 7. diagnose on the wide-range record (or, without one, on the PRBS and chirp records)
    diag_files = wide if wide else [prbs, chirp]
    if not wide:
        warnings.append("no wide* record: diagnose ran on the PRBS and chirp records, which stay in the linear range; "
                        "amplitude-dependent effects cannot be decided from them")
    dg_path = run.path_for("models/4-diagnosed.toml")
    dgr = dg.diagnose_command(files=diag_files, out=dg_path, generic=False, intersample="zoh", mat_columns=None,
                              model_file=ff_path, max_effects=4, report_dir=_stage_run(run, "5-diagnose"),
                              argv=["nanocal", "diagnose", *map(str, diag_files), "--model", str(ff_path)],
                              show_progress=False)
    final = fold_into_law(load(dg_path))
    models["diagnosed"] = final
    stages.append({"name": "diagnose", "fit_percent": dgr["fit_percent"]["after"],
                   "fit_percent_before": dgr["fit_percent"]["before"],
                   "effects": [{"effect": e["effect"], "params": e["params"]} for e in dgr["effects"]],
                   "report": "stages/5-diagnose/report.html"})
    next_stage(7)

    # 8. the step tests with the final model (on the rig; with measured data: predicted by the model)
    if virtual:
        res_after, _ = simulate_steps(run, truth, final, targets, seed + 30, "data/steps_after")
        after_targets = targets
    else:
        after_targets = tuple(float(k) * 1e-3 for k in before)
        res_after, _ = simulate_steps(run, final, final, after_targets, seed + 30, None)
    after = {_target_key(t): _max_error_percent(r, t) for t, r in zip(after_targets, res_after)}
    next_stage(8)

    # fit % of every stage's model on the same record (the wide-range one): the gap closing
    fits = _fits_on(models, diag_files)
    for w in warnings:
        run.add_warning(w)
    truth_p = effective_parameters(truth) if truth is not None else None
    recovered = effective_parameters(final)
    results = {
        "virtual_rig": virtual,
        "stages": stages,
        "truth": truth_p,
        "recovered": recovered,
        "relative_error": errors_against_truth(recovered, truth_p) if truth_p is not None else None,
        "evolution": {name: effective_parameters(m) for name, m in models.items()},
        "fit_percent_by_model": fits,
        "max_transient_error_percent": {"before": before, "after": after,
                                        "after_is": "measured on the virtual rig" if virtual else
                                        "predicted by the calibrated model (no rig to run them on)"},
        "max_step_error_after_percent": max(abs(v) for v in after.values()),
        "resonances_hz": {"chirp_test": None if chirp_res is None else chirp_res["resonances_hz"],
                          "model": recovered["resonance_frequencies_hz"]},
        "_final_model": final,
    }
    _calibrate_report(run, results, models, truth, prbs, chirp, diag_files, chirp_res)
    return results


def fold_into_law(model: StageModel) -> StageModel:
    """On a model whose spring is the force law, diagnosed asymmetric or cubic stiffness are corrections
    of the law itself: fold them into errorL (per direction) and errorN, so that the controller's
    feedforward (which uses the law) has them too. The plant is unchanged (tested)."""
    import dataclasses

    if model.spring != "law" or model.effect("linear_mismatch") is not None:
        return model
    law = model.force_law
    k0 = model.flexure.k_cbpm_N_per_m + model.flexure.k_xyz_N_per_m
    pos, neg = law.positive, law.negative
    asym = model.effect("asymmetric_stiffness")
    if asym is not None:
        pos = dataclasses.replace(pos, errorL_N_per_m=asym.params["stiffness_positive_N_per_m"] - k0)
        neg = dataclasses.replace(neg, errorL_N_per_m=asym.params["stiffness_negative_N_per_m"] - k0)
    cub = model.effect("cubic_stiffness")
    if cub is not None:
        pos = dataclasses.replace(pos, errorN=pos.errorN + cub.params["errorN"])
        neg = dataclasses.replace(neg, errorN=neg.errorN + cub.params["errorN"])
    rest = [e for e in model.effects if e.name not in ("asymmetric_stiffness", "cubic_stiffness")]
    return model.replace(force_law=dataclasses.replace(law, positive=pos, negative=neg)).with_effects(rest)


def _fits_on(models: dict, files) -> dict:
    from nanocal.analysis import diagnose as dg
    from nanocal.commands.pipeline import read_records

    recs = read_records(list(files), "open", generic=False, mat_columns=None)
    segs = dg.segments_from_records(recs)
    y = np.concatenate([s.y for s in segs])
    out = {}
    for name, m in models.items():
        m2 = m.with_rig(sample_rate_Hz=segs[0].fs)
        out[name] = dg.fit_percent(y, np.concatenate([dg.simulate(m2, s) for s in segs]))
    return out


def _fmt_param(key, v):
    if v is None:
        return "-"
    if key == "resonance_frequencies_hz":
        return ", ".join(f"{f:.4g}" for f in v) if v else "none"
    return v


def _calibrate_report(run, r: dict, models: dict, truth, prbs, chirp, diag_files, chirp_res) -> None:
    from nanocal.analysis.frequency import h1_estimate
    from nanocal.commands.pipeline import read_records
    from nanocal.plotting import new_figure
    from nanocal.sim.plant import simulate_open_loop

    names = list(r["evolution"])
    cols = ["parameter"] + names + (["truth (virtual rig)", "error of the final model"] if truth is not None else [])
    rows = []
    for key, label in PARAM_ROWS:
        row = [label] + [_fmt_param(key, r["evolution"][n][key]) for n in names]
        if truth is not None:
            err = r["relative_error"][key]
            if key == "resonance_frequencies_hz":
                err_s = ", ".join("-" if e is None else f"{100 * e:.3f} %" for e in err) or "-"
            else:
                err_s = "-" if err is None else f"{100 * err:.3f} %"
            row += [_fmt_param(key, r["truth"][key]), err_s]
        rows.append(row)
    run.add_table("The model's evolution: theory → identified → tuned → diagnosed", cols, rows,
                  note="values as the simulator compiles each model (small-signal stiffness = mean of k+ and k-; errorL "
                       "relative to k0 of eq. 5.3; effects included)")
    fp = r["fit_percent_by_model"]
    run.add_table("Fit % of each stage's model on the diagnosis record", ["model", "fit [%]"], [[n, fp[n]] for n in fp],
                  note=f"simulated with the measured input of {', '.join(Path(f).name for f in diag_files)} (MATLAB compare)")
    stage_rows = [[s["name"], "-" if s["fit_percent"] is None else s["fit_percent"], s["report"]] for s in r["stages"]]
    run.add_table("Stages", ["stage", "fit [%]", "report"], stage_rows,
                  note="identify: validation fit (chirp); diagnose: fit after, on its record")
    run.add_links("Each stage's own report", [(f"{s['name']}", s["report"]) for s in r["stages"]])
    mt = r["max_transient_error_percent"]
    keys = list(mt["before"])
    run.add_table("Table 5.1 analogue: max transient error [% of target]", ["target [mm]", "before (theoretical law)",
                                                                            "after (calibrated model)"],
                  [[k, mt["before"][k], mt["after"].get(k, float("nan"))] for k in keys],
                  note=f"after: {mt['after_is']}")
    res = r["resonances_hz"]
    run.add_table("Resonances", ["source", "frequencies [Hz]"],
                  [["closed-loop chirp test (plant estimate)", "-" if res["chirp_test"] is None else
                    ", ".join(f"{f:.4g}" for f in res["chirp_test"])],
                   ["calibrated model's extra modes", ", ".join(f"{f:.4g}" for f in res["model"]) or "none"]]
                  + ([["truth", ", ".join(f"{f:.4g}" for f in r["truth"]["resonance_frequencies_hz"])]] if truth is not None else []))

    # Bode: the validation chirp's measured FRF against each model's response to the same input
    (rec,) = read_records([chirp], "open", generic=False, mat_columns=None)
    fs = rec.sample_rate_Hz
    frf = h1_estimate(rec.voltage_V, rec.position_m, fs)
    f, H = frf.frequency_Hz, frf.response
    band = (f >= 2.0) & (frf.coherence > 0.9)  # where the chirp excited the stage
    fig, axes = new_figure(2, 1, figsize=(8, 6.5), sharex=True)
    axes[0].loglog(f[band], np.abs(H[band]), "k-", lw=1.2, label="measured (H1, validation chirp)")
    axes[1].semilogx(f[band], np.degrees(np.unwrap(np.angle(H[band]))), "k-", lw=1.2)
    for (name, m), style in zip(models.items(), ["c:", "b--", "m-.", "y--", "r-"]):
        if name == "PID tuned":
            continue
        ysim = simulate_open_loop(m.with_rig(sample_rate_Hz=fs), rec.voltage_V, ideal=True).position_m
        Hm = h1_estimate(rec.voltage_V, ysim, fs).response
        axes[0].loglog(f[band], np.abs(Hm[band]), style, lw=0.9, label=name)
        axes[1].semilogx(f[band], np.degrees(np.unwrap(np.angle(Hm[band]))), style, lw=0.9)
    axes[0].set_ylabel("|X/V| [m/V]")
    axes[1].set_ylabel("phase [deg]")
    axes[1].set_xlabel("frequency [Hz]")
    axes[0].legend(fontsize=8)
    run.add_figure(fig, "bode", "Bode: measured FRF and each stage's model",
                   "The validation chirp's H1 estimate and the same estimate of each model's simulated response to "
                   "the same input: the theory is off in mass and damping; the diagnosed model has the base-frame mode.")
    # step errors
    fig, ax = new_figure(1, 1, figsize=(8, 4))
    x = np.arange(len(keys))
    ax.bar(x - 0.2, [mt["before"][k] for k in keys], 0.4, label="before (theoretical law)", color="tab:red")
    ax.bar(x + 0.2, [mt["after"].get(k, np.nan) for k in keys], 0.4, label="after (calibrated)", color="tab:green")
    ax.axhline(MAX_STEP_ERROR_PERCENT, color="k", lw=0.6, ls=":")
    ax.axhline(-MAX_STEP_ERROR_PERCENT, color="k", lw=0.6, ls=":")
    ax.set_xticks(x, [f"{k} mm" for k in keys])
    ax.set_ylabel("max transient error [% of target]")
    ax.legend(fontsize=8)
    run.add_figure(fig, "step_errors", "Step tests before and after calibration (Table 5.1 analogue)",
                   f"Dotted: ±{MAX_STEP_ERROR_PERCENT:g} %. {mt['after_is']}.")
    # the diagnosis and chirp figures, from their stage reports
    for stage, png, title in (("5-diagnose", "residual_spectrum.png", "Diagnosis: residual spectrum before and after"),
                              ("5-diagnose", "residual_vs_position_velocity.png", "Diagnosis: residual force against position and velocity"),
                              ("5-diagnose", "measured_vs_simulated.png", "Diagnosis: measured and simulated, before and after")):
        p = run.path_for(f"stages/{stage}/{png}")
        if p.is_file():
            run.add_png(p.read_bytes(), f"{stage}_{png}", title, f"from stages/{stage}/report.html")
    if chirp_res is not None:
        for png in sorted(run.path_for("stages/4-chirp-test").glob("*.png")):
            if "frf" in png.name or "bode" in png.name:
                title = ("Closed-loop chirp: the plant's FRF, position / voltage (indirect)" if "plant" in png.name
                         else "Closed-loop chirp: FRF, position / reference")
                run.add_png(png.read_bytes(), f"4-chirp-test_{png.name}", title, "from stages/4-chirp-test/report.html")
