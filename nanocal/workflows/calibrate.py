"""The whole calibration (issue 7) as library calls in memory.

On the virtual rig (a truth model on the simulator, ``nanocal/resources/virtual_rig.toml`` by
default) or on a folder of measured records, starting from the theory (Appendix A, the
theoretical force law):

1. open-loop PRBS (working) and chirp (validation) records -> identify (m, c, k);
2. Ziegler-Nichols PID tuning on the identified model;
3. closed-loop step tests with that controller and the theoretical law -> feedforward tuning
   (errorL/errorN per direction);
4. a closed-loop chirp -> FRF and resonances;
5. a wide-range open-loop record -> diagnosis (the missing effects);
6. m, c, the law and the diagnosed effects' parameters fitted together on every record (the stages
   before each fit a part with the rest held, and a part fitted around a biased one inherits the bias);
7. the final model, and the step tests again with it (the Table 5.1 analogue after).

Each stage is the same analysis the single command runs, called on in-memory Records; the result
keeps every stage's result so that the command layer writes each stage's report with the same
report sections as the single commands. On the virtual rig the truth is used for nothing but
producing the records and being shown beside the results.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from typing import TYPE_CHECKING

from nanocal.errors import InputError
from nanocal.model import THEORETICAL_LAW, StageModel
from nanocal.progress import notify, part

if TYPE_CHECKING:
    from nanocal.analysis.diagnose import DiagnoseResult
    from nanocal.analysis.feedforward import FeedforwardResult
    from nanocal.analysis.frequency import ChirpResult
    from nanocal.analysis.identify import IdentifyResult
    from nanocal.analysis.joint import JointFit
    from nanocal.analysis.pid import PidResult
    from nanocal.plotting import FigureItem

__all__ = ["Calibration", "calibrate", "theory_model", "virtual_rig_path", "load_truth", "effective_parameters",
           "errors_against_truth", "fold_into_law", "PARAM_ROWS", "STAGE_NAMES", "MAX_STEP_ERROR_PERCENT"]

from nanocal.workflows.rig import MAX_STEP_ERROR_PERCENT  # noqa: E402,F401  (part of this module's API)

#: the stages as the progress callback names them
STAGE_NAMES = ("records", "identify", "tune-pid", "step tests", "tune-feedforward", "closed-loop chirp",
               "diagnose", "joint fit", "final step tests")


def virtual_rig_path() -> Path:
    return Path(__file__).resolve().parents[1] / "resources" / "virtual_rig.toml"


def theory_model() -> StageModel:
    """The starting point: Appendix A's linear part and the theoretical law (errorL 0, errorN 2.88)."""
    from nanocal.model import default_model

    m = default_model()
    return m.replace(force_law=THEORETICAL_LAW, name="theory (Appendix A, theoretical force law)").with_effects([])


def load_truth(rig_file: Path | None = None, mass_kg: float | None = None, damping_Ns_per_m: float | None = None,
               resonance_Hz: float | None = None) -> StageModel:
    """The virtual rig's truth: a model file (default: the shipped virtual rig) with overrides."""
    from nanocal.model import Effect, load

    truth = load(rig_file if rig_file is not None else virtual_rig_path())
    for name, v in (("rig_mass_kg", mass_kg), ("rig_damping_Ns_per_m", damping_Ns_per_m),
                    ("rig_resonance_Hz", resonance_Hz)):
        if v is not None and (not math.isfinite(v) or v <= 0):
            raise InputError(f"{name} must be > 0, got {v:g}", parameter=name)
    if mass_kg is not None or damping_Ns_per_m is not None:
        try:  # the model file's own checks (a rate the sample rate cannot resolve, ...)
            truth = truth.with_linear(mass_kg=mass_kg if mass_kg is not None else truth.linear.mass_kg,
                                      damping_Ns_per_m=damping_Ns_per_m if damping_Ns_per_m is not None
                                      else truth.linear.damping_Ns_per_m)
        except ValueError as exc:
            given = tuple(n for n, v in (("rig_mass_kg", mass_kg), ("rig_damping_Ns_per_m", damping_Ns_per_m))
                          if v is not None)
            raise InputError(f"{' and '.join(given)}: the virtual rig cannot be simulated with "
                             f"{'these values' if len(given) > 1 else 'this value'} "
                             f"({str(exc).removeprefix('model: ')})", parameter=given) from None
    if resonance_Hz is not None:
        if resonance_Hz >= 0.45 * truth.rig.sample_rate_Hz:
            raise InputError(f"rig_resonance_Hz {resonance_Hz:g} Hz must lie below 0.45 of the sample rate "
                             f"({0.45 * truth.rig.sample_rate_Hz:g} Hz)", parameter="rig_resonance_Hz")
        res = [e for e in truth.effects if e.name == "resonance"]
        others = [e for e in truth.effects if e.name != "resonance"]
        params = dict(res[0].params) if res else {"damping_ratio": 0.02, "weight": 0.03}
        params["frequency_hz"] = float(resonance_Hz)
        try:
            truth = truth.with_effects(others + [Effect("resonance", params)] + res[1:])
        except ValueError as exc:
            raise InputError(f"rig_resonance_Hz: the virtual rig cannot be simulated with this value "
                             f"({str(exc).removeprefix('model: ')})", parameter="rig_resonance_Hz") from None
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
        "resonance_frequencies_hz": sorted(p.extra_mode_frequencies_hz),  # (a coupled body's mode counts)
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


def fold_into_law(model: StageModel) -> StageModel:
    """On a model whose spring is the force law, diagnosed asymmetric or cubic stiffness are corrections
    of the law itself: fold them into errorL (per direction) and errorN, so that the controller's
    feedforward (which uses the law) has them too. The plant is unchanged (tested)."""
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


def fits_on(models: dict, records) -> dict:
    """Fit % (MATLAB compare) of each model on the same open-loop records, simulated with their input;
    whether a record starts at rest is decided once, with the first model, so the fits compare alike."""
    from nanocal.analysis.diagnose import model_fit_percent

    first = next(iter(models.values()), None)
    return {name: model_fit_percent(m, records, decided_with=first) for name, m in models.items()}


# ---- the calibration ------------------------------------------------------------------------------


@dataclass
class Calibration:
    """A calibration (``nanocal.calibrate``): every stage's result, the models they produced and the
    records they used (all in memory).

    ``model`` is the calibrated StageModel; ``models`` the model after each stage ("theory",
    "identified", "PID tuned", "feedforward tuned", "diagnosed", "jointly fitted" when the joint fit was kept); ``joint``
    the joint fit (None when it failed; ``joint.kept`` False when it failed its checks: ``joint.reasons``
    and ``warnings`` say why, and the model is then the diagnosed one); ``truth`` the virtual rig's model
    (None on measured records); ``before``/``after`` the max transient error [% of target] of the
    steps by target [mm]. ``to_dict()`` holds the keys of the JSON of ``nanocal calibrate`` but for
    those the command adds (model_file, each stage's report, report, wall_time_s).
    """

    virtual: bool
    truth: StageModel | None
    models: dict[str, StageModel]
    records: dict  # prbs, chirp, wide [..], steps [..], closed_chirp, steps_after [..] (virtual rig only)
    identify: IdentifyResult
    pid: PidResult
    feedforward: FeedforwardResult
    chirp: ChirpResult | None
    diagnosis: DiagnoseResult
    before: dict
    after: dict
    fit_percent_by_model: dict
    joint: JointFit | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def model(self) -> StageModel:
        """The calibrated model: the diagnosed one (its stiffness corrections folded into the law) with
        m, c, the law and its effects' parameters fitted together on every record."""
        return self.models.get("jointly fitted", self.models["diagnosed"])

    def stages(self) -> list[dict]:
        """The stage entries of the calibrate command's JSON output (the command adds each stage's report)."""
        idr, pr, ffr, dg = self.identify.to_dict(), self.pid.to_dict(), self.feedforward.to_dict(), self.diagnosis.to_dict()

        def side(d):
            return None if d is None else {k: d[k] for k in ("errorL", "errorN", "uncertainty") if k in d}

        out = [{"name": "identify", "fit_percent": idr["fit_percent"]["validation"],
                "fit_percent_working": idr["fit_percent"]["working"]},
               {"name": "tune-pid", "fit_percent": None, "kp": pr["kp"], "ki": pr["ki"], "kd": pr["kd"],
                "ultimate_gain": pr["ultimate_gain"], "ultimate_period_s": pr["ultimate_period_s"]},
               {"name": "tune-feedforward", "fit_percent": None, "positive": side(ffr["positive"]),
                "negative": side(ffr["negative"])}]
        if self.chirp is not None:
            out.append({"name": "chirp-test", "fit_percent": None,
                        "resonances_hz": self.chirp.to_dict()["resonances_hz"]})
        out.append({"name": "diagnose", "fit_percent": dg["fit_percent"]["after"],
                    "fit_percent_before": dg["fit_percent"]["before"],
                    "effects": [{"effect": e["effect"], "params": e["params"]} for e in dg["effects"]]})
        if self.joint is not None:  # kept or not (then rejected_because says why, checks by how much)
            jd = self.joint.to_dict()
            out.append({"name": "joint-fit", "fit_percent": jd["fit_percent"]["after"],
                        "fit_percent_before": jd["fit_percent"]["before"], "params": jd["params"],
                        "uncertainty": jd["uncertainty"], "start_params": jd["start_params"],
                        "n_samples": jd["n_samples"], "records": jd["records"], "kept": jd["kept"],
                        "rejected_because": jd["rejected_because"], "checks": jd["checks"]})
        return out

    def to_dict(self) -> dict:
        """The keys of the calibrate command's JSON output (the command adds model_file, report, wall time)."""
        truth_p = effective_parameters(self.truth) if self.truth is not None else None
        recovered = effective_parameters(self.model)
        return {
            "virtual_rig": self.virtual,
            "stages": self.stages(),
            "truth": truth_p,
            "recovered": recovered,
            "relative_error": errors_against_truth(recovered, truth_p) if truth_p is not None else None,
            "evolution": {name: effective_parameters(m) for name, m in self.models.items()},
            "fit_percent_by_model": dict(self.fit_percent_by_model),
            "max_transient_error_percent": {"before": dict(self.before), "after": dict(self.after),
                                            "after_is": "measured on the virtual rig" if self.virtual else
                                            "predicted by the calibrated model (no rig to run them on)"},
            "max_step_error_after_percent": max(abs(v) for v in self.after.values()),
            "resonances_hz": {"chirp_test": None if self.chirp is None else self.chirp.to_dict()["resonances_hz"],
                              "model": recovered["resonance_frequencies_hz"]},
        }

    def figures(self) -> list[FigureItem]:
        """The calibration's figures (nanocal.plotting.FigureItem): the Bode plot of the models, the step errors."""
        from nanocal.workflows import calibrate_figures

        return calibrate_figures.figures(self)


def _open_stages(rig, start: StageModel, recs: dict, progress) -> tuple:
    """Stages 1-2: identify on PRBS (working) and chirp (validation), then Ziegler-Nichols."""
    from nanocal.analysis.identify import identify
    from nanocal.analysis.pid import tune_pid

    notify(progress, STAGE_NAMES[1], 1 / len(STAGE_NAMES))
    # (a rig set far from the start model on purpose, --rig-mass, is no unit slip)
    idr = identify(recs["prbs"], start, validation=recs["chirp"], unusual_stage=True)
    notify(progress, STAGE_NAMES[2], 2 / len(STAGE_NAMES))
    pid = tune_pid(idr.model, "no-overshoot")  # Table 4.1, no overshoot as in the thesis
    return idr, pid


def _feedforward_stage(rig, recs: dict, pid_model: StageModel, seed: int, progress):
    """Stages 3-4: the step tests with the tuned PID and the theoretical law, then the tuning."""
    from nanocal.analysis.feedforward import STANDARD_TARGETS_M, record_step_errors, tune_feedforward
    from nanocal.workflows.rig import STEP

    notify(progress, STAGE_NAMES[3], 3 / len(STAGE_NAMES))
    if rig.virtual:
        recs["steps"] = rig.step_records(pid_model, STANDARD_TARGETS_M, seed + 10)
    before = record_step_errors(recs["steps"])
    notify(progress, STAGE_NAMES[4], 4 / len(STAGE_NAMES))
    ffr = tune_feedforward(recs["steps"], pid_model, rise_s=STEP["rise_s"], duration_s=STEP["duration_s"], seed=seed)
    return ffr, before


def _chirp_stage(rig, recs: dict, tuned: StageModel, seed: int, warnings: list, progress):
    """Stage 5: the closed-loop chirp's FRF and resonances (none without a closed_chirp record)."""
    from nanocal.analysis.frequency import closed_loop_chirp
    from nanocal.workflows.rig import CLOSED_CHIRP

    notify(progress, STAGE_NAMES[5], 5 / len(STAGE_NAMES))
    if rig.virtual:
        recs["closed_chirp"] = rig.closed_chirp(tuned, seed + 20)
    if recs.get("closed_chirp") is None:
        warnings.append("no closed_chirp* record in the data folder: no closed-loop FRF")
        return None
    return closed_loop_chirp(recs["closed_chirp"], tuned, f0_Hz=CLOSED_CHIRP["f0_Hz"], f1_Hz=CLOSED_CHIRP["f1_Hz"],
                             rate_Hz_per_s=CLOSED_CHIRP["rate_Hz_per_s"])


def _diagnosis_stage(recs: dict, tuned: StageModel, warnings: list, progress):
    """Stage 6: diagnose on the wide-range record (or, without one, on the PRBS and chirp records)."""
    from nanocal.analysis.diagnose import diagnose

    diag_recs = list(recs["wide"]) or [recs["prbs"], recs["chirp"]]
    if not recs["wide"]:
        warnings.append("no wide* record: diagnose ran on the PRBS and chirp records, which stay in the linear range; "
                        "amplitude-dependent effects cannot be decided from them")
    dg = diagnose(diag_recs, tuned, max_effects=4, progress=part(progress, 6 / len(STAGE_NAMES),
                                                                 7 / len(STAGE_NAMES), "diagnose: "))
    return dg, diag_recs


def _stage_sd(idr, ffr, diagnosed: StageModel) -> dict:
    """The standard deviations of the stages' estimates of the parameters the joint fit starts from (m, c
    and k from identify, errorL/errorN from the feedforward tuning): how well the records each stage used
    determine them, whether or not the diagnosis moved them since (it refits m, c and folds a stiffness
    effect into the law)."""
    from nanocal.analysis.joint import plant_parameters as _values

    start = _values(diagnosed)
    out = {}
    unc = idr.physical.std_coloured or {}  # (None when identify has no coloured covariance)
    for key in ("mass_kg", "damping_Ns_per_m", "stiffness_N_per_m"):
        if key in unc and key in start:
            out[key] = float(unc[key])
    for side in ("positive", "negative"):
        d = ffr.to_dict().get(side) or {}
        for key, name in (("errorL", f"errorL_{side}_N_per_m"), ("errorN", f"errorN_{side}")):
            sd = (d.get("uncertainty") or {}).get(key)
            if sd is not None and name in start:
                out[name] = float(sd)
    return out


def _joint_stage(recs: dict, diagnosed: StageModel, prior_sd: dict, warnings: list, progress):
    """Stage 7: m, c, the law and the effects' parameters fitted together on every record with a voltage
    (open loop and closed loop) at the first record's rate (records at another rate left out, with a
    warning); None (and a warning) when the fit fails, a JointFit whose ``kept`` is False (and a warning
    that says why) when it fails its checks."""
    from nanocal.analysis.joint import fit_plant_jointly, same_rate_records

    notify(progress, STAGE_NAMES[7], 7 / len(STAGE_NAMES))
    every = [recs["prbs"], recs["chirp"], *recs["wide"], *(recs.get("steps") or [])]
    if recs.get("closed_chirp") is not None:
        every.append(recs["closed_chirp"])
    every, other = same_rate_records(every)
    if other:
        warnings.append(f"the joint fit left out {len(other)} record(s) sampled at another rate than "
                        f"{every[0].sample_rate_Hz:.6g} Hz: {', '.join(str(r.path or r.source) for r in other)}")
    try:
        joint = fit_plant_jointly(diagnosed, every, prior_sd=prior_sd)
    except InputError as exc:
        warnings.append(f"the joint fit of m, c and the law was not kept: {exc}; the calibrated model is the "
                        "diagnosed one")
        return None
    if not joint.kept:
        warnings.append(f"the joint fit of m, c and the law was not kept: {'; '.join(joint.reasons)}; the calibrated "
                        "model is the diagnosed one")
    return joint


def _final_steps(rig, recs: dict, final: StageModel, before: dict, seed: int, progress) -> dict:
    """Stage 8: the step tests with the final model (on the rig; from measured data: predicted by it)."""
    from nanocal.analysis.feedforward import STANDARD_TARGETS_M, simulate_steps, step_errors
    from nanocal.analysis.metrics import max_transient_error_percent, target_key
    from nanocal.workflows.rig import STEP

    notify(progress, STAGE_NAMES[8], 8 / len(STAGE_NAMES))
    if rig.virtual:
        recs["steps_after"] = rig.step_records(final, STANDARD_TARGETS_M, seed + 30)
        return {target_key(float(r.reference_m[-1])): max_transient_error_percent(r.reference_m, r.position_m, t)
                for t, r in zip(STANDARD_TARGETS_M, recs["steps_after"])}
    targets = tuple(float(k) * 1e-3 for k in before)
    res = simulate_steps(final, final, targets, rise_s=STEP["rise_s"], duration_s=STEP["duration_s"], seed=seed + 30)
    return step_errors(res, targets)


def calibrate(data=None, *, truth: StageModel | None = None, seed: int = 0, progress=None,
              reading: dict | None = None, observer_force: str = "commanded") -> Calibration:
    """The whole calibration: on the virtual rig (``truth``, default the shipped virtual rig) or on the
    folder of measured records ``data`` (prbs*, chirp*, steps/*, optional wide* and closed_chirp*),
    each read with ``reading`` (nanocal.records.read_record's columns, time_unit, window, detrend,
    resample) and refused if its rate is implausible for the theory model. ``observer_force``
    ("commanded" or "applied") is the observer input of the controller it tunes and runs."""
    from nanocal.workflows.rig import VirtualRig, scan_record_folder

    if data is not None and truth is not None:
        raise InputError("truth describes the virtual rig; it does not go with data", parameter=("truth", "data"))
    if reading and data is None:
        raise InputError("reading options apply to the records of data; the virtual rig's are simulated",
                         parameter=("reading", "data"))
    start = theory_model().with_controller(observer_force=observer_force)  # refuses an unknown choice
    if data is None:
        truth = truth if truth is not None else load_truth()
        rig = VirtualRig(truth, seed)
        notify(progress, STAGE_NAMES[0], 0.0)
        recs = rig.open_records()
    else:
        rig = scan_record_folder(data)
        recs = rig.read(theory_model(), **(reading or {}))
    return calibrate_on(rig, recs, seed=seed, progress=progress, start=start)


def calibrate_on(rig, recs: dict, *, seed: int = 0, progress=None, start: StageModel | None = None) -> Calibration:
    """The stages on a rig whose open-loop records (and, from a folder, every record) are read.

    ``start``: the model the calibration starts from (default theory_model(); its controller's
    modes, e.g. the observer's force input, are the ones tuned and run)."""
    start = theory_model() if start is None else start
    warnings: list[str] = []
    idr, pid = _open_stages(rig, start, recs, progress)
    ffr, before = _feedforward_stage(rig, recs, pid.model, seed, progress)
    chirp = _chirp_stage(rig, recs, ffr.model, seed, warnings, progress)
    dg, diag_recs = _diagnosis_stage(recs, ffr.model, warnings, progress)
    diagnosed = fold_into_law(dg.model)
    joint = _joint_stage(recs, diagnosed, _stage_sd(idr, ffr, diagnosed), warnings, progress)
    kept = joint is not None and joint.kept
    final = joint.model if kept else diagnosed
    after = _final_steps(rig, recs, final, before, seed, progress)
    models = {"theory": start, "identified": idr.model, "PID tuned": pid.model, "feedforward tuned": ffr.model,
              "diagnosed": diagnosed}
    if kept:
        models["jointly fitted"] = joint.model
    recs["diagnosis"] = diag_recs
    fits = fits_on(models, diag_recs)
    notify(progress, "done", 1.0)
    return Calibration(rig.virtual, getattr(rig, "truth", None), models, recs, idr, pid, ffr, chirp, dg, before, after,
                       fits, joint, warnings)
