"""`nanocal calibrate`: the whole calibration (nanocal.workflows.calibrate), written as one report
with each stage's own report under ``stages/``, written by the same report sections as the single
commands, and the records under ``data/``."""

from __future__ import annotations

import time
from pathlib import Path

from nanocal.commands._common import command, place
from nanocal.errors import InputError

__all__ = ["STAGE_FOLDERS", "MODEL_FILES", "report_sections", "run"]

#: the stage report folders, in order
STAGE_FOLDERS = {"identify": "1-identify", "tune-pid": "2-tune-pid", "tune-feedforward": "3-tune-feedforward",
                 "chirp-test": "4-chirp-test", "diagnose": "5-diagnose"}


def _fmt_param(key, v):
    if v is None:
        return "-"
    if key == "resonance_frequencies_hz":
        return ", ".join(f"{f:.4g}" for f in v) if v else "none"
    return v


def _write_records(run, cal) -> None:
    """The records of the calibration in data/ (on the virtual rig: all of them, as simulated)."""
    from nanocal import records
    from nanocal.analysis.metrics import target_key

    if not cal.virtual:
        return
    recs = cal.records
    for name in ("prbs", "chirp"):
        records.write_record(run.path_for(f"data/{name}.csv"), recs[name])
    for rec in recs["wide"]:
        records.write_record(run.path_for("data/wide.csv"), rec)
    for folder in ("steps", "steps_after"):
        for rec in recs.get(folder) or []:
            records.write_record(run.path_for(f"data/{folder}/step_{target_key(float(rec.reference_m[-1]))}mm.csv"), rec)
    if recs.get("closed_chirp") is not None:
        records.write_record(run.path_for("data/closed_chirp.csv"), recs["closed_chirp"])


#: the model files of the stages (models/): each stage's input model and the models it produced
MODEL_FILES = {"theory": "models/0-theory.toml", "identified": "models/1-identified.toml",
               "PID tuned": "models/2-pid.toml", "feedforward tuned": "models/3-feedforward.toml",
               "diagnosed (before folding)": "models/4-diagnosed.toml", "diagnosed": "models/5-diagnosed-folded.toml"}


def _stage_list(cal) -> list[tuple]:
    """(stage, command module, result, input model, output model) of each stage that ran."""
    from nanocal.commands import chirp_test, diagnose, identify, tune_feedforward, tune_pid

    return [("identify", identify, cal.identify, "theory", "identified"),
            ("tune-pid", tune_pid, cal.pid, "identified", "PID tuned"),
            ("tune-feedforward", tune_feedforward, cal.feedforward, "PID tuned", "feedforward tuned"),
            ("chirp-test", chirp_test, cal.chirp, "feedforward tuned", None),
            ("diagnose", diagnose, cal.diagnosis, "feedforward tuned", "diagnosed (before folding)")]


def _stage_results(run, name: str, module, written, result, out_model: str | None, seed: int) -> dict:
    """A stage's results as its command gives them: the model file it wrote, the record it read."""
    d = dict(written) if isinstance(written, dict) else result.to_dict()
    d.pop("report", None)  # the stage's report is the folder itself
    if out_model is not None:
        path = str(run.final_path_for(MODEL_FILES[out_model]))
        d = module.with_model_file(d, path) if hasattr(module, "with_model_file") else dict(d, model_file=path)
    if name == "chirp-test":
        source = Path(result.source)
        d.update(data_file=str(run.final_path_for("data/closed_chirp.csv")) if not source.is_absolute() else str(source),
                 seed=seed, simulated=False)
    return d


def _stage_reports(run, cal, seed: int) -> None:
    """Each stage's report, by the report sections of its own command, and the stages' models."""
    models = dict(cal.models)
    models["diagnosed (before folding)"] = cal.diagnosis.model
    for key, path in MODEL_FILES.items():
        models[key].with_provenance(**run.provenance()).save(run.path_for(path))
    for name, module, result, in_model, out_model in _stage_list(cal):
        if result is None:
            continue
        stage = run.stage(STAGE_FOLDERS[name], name, model=models[in_model], seed=seed,
                          model_file=run.final_path_for(MODEL_FILES[in_model]),
                          options={"stage_of": "calibrate", "stage": name})
        with stage:
            written = module.report_sections(stage, result)  # chirp-test's gives its JSON with the FRF files
            stage.results = _stage_results(run, name, module, written, result, out_model, seed)
            stage.finish()


def _tables(run, r: dict, cal) -> None:
    from nanocal.workflows.calibrate import PARAM_ROWS

    names = list(r["evolution"])
    truth = r["truth"]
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
            row += [_fmt_param(key, truth[key]), err_s]
        rows.append(row)
    run.add_table("The model's evolution: theory → identified → tuned → diagnosed", cols, rows,
                  note="values as the simulator compiles each model (small-signal stiffness = mean of k+ and k-; errorL "
                       "relative to k0 of eq. 5.3; effects included)")
    fp = r["fit_percent_by_model"]
    run.add_table("Fit % of each stage's model on the diagnosis record", ["model", "fit [%]"], [[n, fp[n]] for n in fp],
                  note="simulated with the measured input of "
                       f"{', '.join(Path(rec.source).name for rec in cal.records['diagnosis'])} (MATLAB compare)")
    run.add_table("Stages", ["stage", "fit [%]", "report"],
                  [[s["name"], "-" if s["fit_percent"] is None else s["fit_percent"], s["report"] or "this report"] for s in r["stages"]],
                  note="identify: validation fit (chirp); diagnose: fit after, on its record; joint-fit: on every record")
    run.add_links("Each stage's own report", [(f"{s['name']}", s["report"]) for s in r["stages"] if s["report"]])
    joint = next((s for s in r["stages"] if s["name"] == "joint-fit"), None)
    if joint is not None:
        moves = joint["checks"]["moves"]
        kept = "kept" if joint["kept"] else f"NOT KEPT (the calibrated model is the diagnosed one): {joint['rejected_because']}"
        run.add_table("Joint fit: m, c, the law and the effects' parameters together on every record",
                      ["parameter", "start", "value", "standard deviation", "move [sd of its stage]",
                       "move [sd of the joint fit]"],
                      [[k, joint["start_params"][k], v, joint["uncertainty"][k], moves[k]["sigmas_stage"],
                        moves[k]["sigmas_joint"]] for k, v in joint["params"].items()],
                      note=f"output error on the {joint['n_samples']} training samples of the open-loop and closed-loop "
                           "records (each simulated with its measured voltage; the 3rd, 6th and 9th tenth of each "
                           f"held out); fit {joint['fit_percent_before']:.3f} % -> {joint['fit_percent']:.3f} %, held out "
                           f"{joint['checks']['held_out_fit']['before']:.3f} % -> {joint['checks']['held_out_fit']['after']:.3f} %"
                           f" (SI units, as in the model file); {kept}")
    mt = r["max_transient_error_percent"]
    run.add_table("Table 5.1 analogue: max transient error [% of target]",
                  ["target [mm]", "before (theoretical law)", "after (calibrated model)"],
                  [[k, mt["before"][k], mt["after"].get(k, float("nan"))] for k in mt["before"]],
                  note=f"after: {mt['after_is']}")
    res = r["resonances_hz"]
    run.add_table("Resonances", ["source", "frequencies [Hz]"],
                  [["closed-loop chirp test (plant estimate)", "-" if res["chirp_test"] is None else
                    ", ".join(f"{f:.4g}" for f in res["chirp_test"])],
                   ["calibrated model's extra modes", ", ".join(f"{f:.4g}" for f in res["model"]) or "none"]]
                  + ([["truth", ", ".join(f"{f:.4g}" for f in truth["resonance_frequencies_hz"])]] if truth is not None else []))


#: figures of the stages shown again in the calibration's own report
_DIAGNOSIS_FIGURES = {"residual_spectrum": "Diagnosis: residual spectrum before and after",
                      "residual_vs_position_velocity": "Diagnosis: residual force against position and velocity",
                      "measured_vs_simulated": "Diagnosis: measured and simulated, before and after"}


def report_sections(run, cal, r: dict) -> None:
    """The calibration's report: evolution, fits, stages, Table 5.1, resonances and the figures."""
    for w in cal.warnings:
        run.add_warning(w)
    _tables(run, r, cal)
    for item in cal.figures():
        run.add_figure(item.figure, item.name, item.title, item.caption)
    figures = {item.name: item for item in cal.diagnosis.figures()}
    for name, title in _DIAGNOSIS_FIGURES.items():
        if name in figures:
            run.add_figure(figures[name].figure, f"5-diagnose_{name}", title, "from stages/5-diagnose/report.html")
    if cal.chirp is not None:
        for item in cal.chirp.figures():
            if "frf" in item.name or "bode" in item.name:
                title = ("Closed-loop chirp: the plant's FRF, position / voltage (indirect)" if "plant" in item.name
                         else "Closed-loop chirp: FRF, position / reference")
                run.add_figure(item.figure, f"4-chirp-test_{item.name}", title, "from stages/4-chirp-test/report.html")


def _prepare(data_dir, rig_file, rig_mass, rig_damping, rig_resonance, out, reading=None):
    """The rig and its records, every input checked before any work (the records of ``data_dir``
    read with the reading options ``reading``, commands._common.READING_DEFAULTS)."""
    from nanocal.commands._common import reading_options, refuse_reading_options
    from nanocal.workflows.calibrate import load_truth, theory_model
    from nanocal.workflows.rig import VirtualRig, scan_record_folder

    from nanocal.commands._common import check_new_file

    check_new_file(out)
    if data_dir is not None:
        if rig_file is not None or rig_mass is not None or rig_damping is not None or rig_resonance is not None:
            raise InputError("--rig and --rig-* describe the virtual rig; they do not go with --data")
        folder = scan_record_folder(Path(data_dir))
        return folder, folder.read(theory_model(), **reading_options(reading)), list(folder.paths)
    refuse_reading_options(reading, None, "without --data the virtual rig's records are simulated")
    truth = load_truth(rig_file, rig_mass, rig_damping, rig_resonance)
    return VirtualRig(truth), None, ([Path(rig_file)] if rig_file is not None else [])


@command()
def run(*, data_dir: Path | None, rig_file: Path | None, rig_mass: float | None, rig_damping: float | None,
        rig_resonance: float | None, out: Path | None, seed: int, report_dir: Path | None, argv: list[str],
        progress=None, no_report: bool = False, reading: dict | None = None,
        observer_force: str | None = None) -> dict:
    """The calibration on the virtual rig or on the records of ``data_dir`` (read with the reading
    options ``reading``, commands._common.READING_DEFAULTS); ``observer_force`` ("commanded" or
    "applied", None: the theory model's "commanded") is the observer input of the controller it
    tunes, runs and writes."""
    from nanocal.commands._common import reading_report, with_observer_force
    from nanocal.report.run import Run
    from nanocal.workflows.calibrate import calibrate_on, theory_model

    t_start = time.perf_counter()
    rig, recs, inputs = _prepare(data_dir, rig_file, rig_mass, rig_damping, rig_resonance, out, reading)
    read = [] if recs is None else [recs["prbs"], recs["chirp"], *recs["wide"], *recs["steps"]] + \
        ([recs["closed_chirp"]] if recs["closed_chirp"] is not None else [])
    start, observer_note = with_observer_force(theory_model(), observer_force)
    r = Run("calibrate", argv, report_dir=report_dir, seed=seed, model=start, inputs=inputs,
            options=dict(data=None if data_dir is None else str(data_dir), rig=None if rig_file is None else str(rig_file),
                         rig_mass_kg=rig_mass, rig_damping_Ns_per_m=rig_damping, rig_resonance_Hz=rig_resonance,
                         out=None if out is None else str(out), observer_force=start.controller.observer_force),
            outputs=[("--out", out)], no_report=no_report)
    with r:
        if recs is None:
            rig.seed = seed
            recs = rig.open_records()
        if observer_note:
            r.add_warning(observer_note)
        cal = calibrate_on(rig, recs, seed=seed, progress=progress, start=start)
        results = cal.to_dict()
        results["stages"] = [dict(s, report=f"stages/{STAGE_FOLDERS[s['name']]}/report.html"
                                  if r.writes_report and s["name"] in STAGE_FOLDERS else None)
                             for s in results["stages"]]
        results["observer_force"] = start.controller.observer_force  # of the controller it tuned and ran
        model = cal.model.with_provenance(**r.provenance(), source=f"the virtual rig (seed {seed})" if cal.virtual else None)
        if r.writes_report:
            _write_records(r, cal)
            _stage_reports(r, cal, seed)
            report_sections(r, cal, results)
            final_path = r.path_for("calibrated_model.toml")
            model.save(final_path)
            r.add_output(final_path, "calibrated stage model")
        else:  # no report: no stage reports, records or figures; the stages name no report
            for w in cal.warnings:
                r.add_warning(w)
        results["reading"] = reading_report(r, read)
        wrote_out = False
        if out is not None and not Path(out).exists():
            model.save(r.stage_output(out, "calibrated stage model (copy)"))  # published when the run completes
            wrote_out = True
        elif out is not None:  # it appeared during the run: keep the work, say where the model is
            r.add_warning(f"--out {out}: appeared during the run and was not overwritten; the calibrated "
                          "model is calibrated_model.toml in the report folder")
        final = out if wrote_out else r.final_path_for("calibrated_model.toml")
        results = place(results, "resonances_hz", model_file=None if final is None else str(final))
        results["wall_time_s"] = time.perf_counter() - t_start  # not compared by nanocal rerun
        r.results = results
        r.finish()
    return dict(results, report=r.report, warnings=list(r.warnings))
