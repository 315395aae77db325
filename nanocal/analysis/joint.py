"""The plant's mass, damping and spring fitted together on every record a calibration has (issue 25).

The calibration's stages each fit a part of the plant with the rest held: identify fits m, c and a
linear k on small motions, the feedforward tuning fits the law (errorL, errorN of eq. 5.3 per
direction) with m and c held at identify's values, the diagnosis adds the missing effects. Where the
spring is not linear over the identification records (the law's two directions differ at a few µm
already), identify's m and c are biased and the law tuned around them inherits the bias. This last
stage removes it: an output-error least-squares fit of m, c and the spring together (the law's four
corrections, or a linear k), every other part of the model held, on all the records at once, each
simulated with its measured voltage_V (a closed-loop step record too: its voltage is the plant's input
as much as an open-loop record's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nanocal.errors import InputError
from nanocal.model import ForceLaw, LawSide, StageModel

__all__ = ["JointFit", "fit_plant_jointly", "same_rate_records", "plant_parameters", "MAX_RELATIVE_CHANGE",
           "MOVE_SIGMAS", "MAX_UNDETERMINED_SD", "MAX_RECORD_DROP_POINTS", "SAME_RATE_TOLERANCE"]

#: a joint fit that moves m, c or the small-signal stiffness by more than this (relative) from the stages'
#: values is not a refinement of them: the records and the model disagree elsewhere, and the fit is refused
MAX_RELATIVE_CHANGE = 0.2
#: a parameter may move beyond this many standard deviations of its stage's estimate only to a value the
#: joint fit determines: at least this many of the joint fit's own standard deviations from where it started
MOVE_SIGMAS = 3.0
#: a parameter no stage estimated alone may move only where the joint fit determines it: the move beyond
#: MOVE_SIGMAS of the joint fit's deviation, or that deviation within this fraction of the value
MAX_UNDETERMINED_SD = 0.1
#: the most a record's held-out fit may fall [points of fit %] in a joint fit that is kept
MAX_RECORD_DROP_POINTS = 0.1
#: records whose rates differ by less than this (relative) share a rate: a rate computed from printed time
#: stamps differs from the nominal one in its last digits (999.9999999 Hz for 1 kHz)
SAME_RATE_TOLERANCE = 1e-6


def same_rate_records(records) -> tuple[list, list]:
    """(the records sampled at the first record's rate within SAME_RATE_TOLERANCE, the others)."""
    records = list(records)
    if not records:
        return [], []
    fs = records[0].sample_rate_Hz
    same = [abs(r.sample_rate_Hz / fs - 1.0) <= SAME_RATE_TOLERANCE for r in records]
    return [r for r, s in zip(records, same) if s], [r for r, s in zip(records, same) if not s]


@dataclass
class JointFit:
    """The joint fit: ``model`` (the input model with m, c and the spring refitted), the fitted
    parameters and their standard deviations (SI, keys as in the model file), the fit % of the input
    model and of the result on the training samples of all the records together (the held-out blocks
    of each record, nanocal.analysis.diagnose.data.held_out_mask, are left out of the fit), and the
    number of samples fitted.

    ``kept`` says whether the fit passed its checks (``checks``: the training and held-out fits before
    and after, each record's held-out fit, each parameter's move in standard deviations of its stage's
    estimate and of the joint fit's own, the relative change of m, c, k); when not, ``reasons`` says
    which checks failed and by how much, and the calibration keeps the model it started from."""

    model: StageModel
    params: dict
    uncertainty: dict
    fit_percent_before: float
    fit_percent_after: float
    n_samples: int
    start_params: dict = field(default_factory=dict)
    checks: dict = field(default_factory=dict)
    reasons: list = field(default_factory=list)
    records: list = field(default_factory=list)  # the names of the records fitted

    @property
    def kept(self) -> bool:
        return not self.reasons

    def to_dict(self) -> dict:
        return {"params": dict(self.params), "uncertainty": dict(self.uncertainty),
                "start_params": dict(self.start_params),
                "fit_percent": {"before": self.fit_percent_before, "after": self.fit_percent_after},
                "n_samples": self.n_samples, "records": list(self.records), "kept": self.kept,
                "rejected_because": "; ".join(self.reasons) if self.reasons else None,
                "checks": self.checks}


class _AllSamples:
    """Every record, each simulated over its whole length (from rest, or from its estimated initial state
    when it does not start at rest: decided once, with the start model); the residual is that of the
    training samples (the held-out blocks of each record are for judging the fit, not for making it)."""

    def __init__(self, records, model: StageModel, intersample: str):
        from nanocal.analysis.diagnose.data import _StartState, segments_from_records

        self.segs = segments_from_records(records)
        self.intersample = intersample
        self.starts = [_StartState(model, s, intersample) for s in self.segs]
        self.full_target = np.concatenate([s.y for s in self.segs])
        self.held_out = np.concatenate([s.held_out for s in self.segs])
        self.target = self.full_target[~self.held_out]
        self.n = self.target.size

    def simulate_full(self, model: StageModel, substeps: int | None = None) -> np.ndarray:
        return np.concatenate([st.simulate(model, s, self.intersample, substeps)[0]
                               for st, s in zip(self.starts, self.segs)])

    def simulate(self, model: StageModel, substeps: int | None = None) -> np.ndarray:
        return self.simulate_full(model, substeps)[~self.held_out]

    def residual(self, model: StageModel, substeps: int | None = None) -> np.ndarray:
        return self.target - self.simulate(model, substeps)

    def fits(self, y_full: np.ndarray) -> dict:
        """Fit % of a full simulation: on the training samples, on the held-out ones, and each record's held-out
        samples (MATLAB's fit, their error against their spread about the whole record's mean: a held-out block
        of a step record that has settled holds little spread about its own mean, and its fit would be noise's)."""
        from nanocal.analysis.metrics import fit_percent

        out = {"training": fit_percent(self.target, y_full[~self.held_out]),
               "held_out": fit_percent(self.full_target[self.held_out], y_full[self.held_out]), "records": []}
        i = 0
        for s in self.segs:
            n = s.y.size
            h = s.held_out
            den = float(np.linalg.norm(s.y[h] - s.y.mean()))
            err = float(np.linalg.norm(s.y[h] - y_full[i: i + n][h]))
            out["records"].append(100.0 * (1.0 - err / den) if den > 0 else float("nan"))
            i += n
        return out


def _names(model: StageModel) -> list[str]:
    if model.spring == "law" and model.effect("linear_mismatch") is None:
        return ["mass_kg", "damping_Ns_per_m", "errorL_positive_N_per_m", "errorN_positive",
                "errorL_negative_N_per_m", "errorN_negative"]
    if model.linear.stiffness_N_per_m > 0 and model.effect("linear_mismatch") is None:
        return ["mass_kg", "damping_Ns_per_m", "stiffness_N_per_m"]
    return ["mass_kg", "damping_Ns_per_m"]


def _values(model: StageModel) -> dict:
    lin, fl = model.linear, model.force_law
    return {"mass_kg": lin.mass_kg, "damping_Ns_per_m": lin.damping_Ns_per_m,
            "stiffness_N_per_m": lin.stiffness_N_per_m,
            "errorL_positive_N_per_m": fl.positive.errorL_N_per_m, "errorN_positive": fl.positive.errorN,
            "errorL_negative_N_per_m": fl.negative.errorL_N_per_m, "errorN_negative": fl.negative.errorN}


def plant_parameters(model: StageModel) -> dict:
    """The values the joint fit can move, keyed as JointFit.params (m, c, k and the law's corrections)."""
    return _values(model)


def _scales(model: StageModel) -> dict:
    """The size of a unit step of each internal parameter (so that every one is of order one)."""
    lin = model.linear
    k = model.law_small_signal_stiffness() if model.spring == "law" else lin.stiffness_N_per_m
    v = _values(model)
    return {"mass_kg": lin.mass_kg, "damping_Ns_per_m": max(lin.damping_Ns_per_m, 1e-3 * lin.mass_kg),
            "stiffness_N_per_m": max(lin.stiffness_N_per_m, 1e-300),
            "errorL_positive_N_per_m": max(abs(k), 1.0), "errorL_negative_N_per_m": max(abs(k), 1.0),
            "errorN_positive": max(abs(v["errorN_positive"]), 1.0), "errorN_negative": max(abs(v["errorN_negative"]), 1.0)}


def _effect_names(model: StageModel) -> list[tuple[int, str]]:
    """The numeric parameters of the model's effects, as (index in model.effects, parameter name)."""
    return [(i, k) for i, e in enumerate(model.effects) for k, v in e.params.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]


def _build(model: StageModel, names: list[str], z: np.ndarray) -> StageModel:
    """The model at internal parameters z: m, c and the spring as steps of _scales from the model's values,
    then the effects' numeric parameters (a positive one by its logarithm, any other as a step of its size)."""
    from nanocal.model import Effect

    v0, sc = _values(model), _scales(model)
    v = dict(v0)
    for name, zi in zip(names, z):
        v[name] = v0[name] + float(zi) * sc[name]
    effects = [dict(e.params) for e in model.effects]
    for (i, k), zi in zip(_effect_names(model), z[len(names):]):
        p0 = float(model.effects[i].params[k])
        effects[i][k] = p0 * math.exp(min(float(zi), 30.0)) if p0 > 0 else p0 + float(zi) * max(abs(p0), 1e-12)
    if v["mass_kg"] <= 0 or v["damping_Ns_per_m"] < 0 or v["stiffness_N_per_m"] < 0:
        raise InputError("outside the physical range")
    new = model.with_linear(mass_kg=v["mass_kg"], damping_Ns_per_m=v["damping_Ns_per_m"],
                            stiffness_N_per_m=v["stiffness_N_per_m"])
    if "errorN_positive" in names:
        new = new.replace(force_law=ForceLaw(LawSide(v["errorL_positive_N_per_m"], v["errorN_positive"]),
                                             LawSide(v["errorL_negative_N_per_m"], v["errorN_negative"])))
        new = new.with_linear(stiffness_N_per_m=new.law_small_signal_stiffness())
    if effects:
        new = new.with_effects([Effect(e.name, p) for e, p in zip(model.effects, effects)])
    return new


def fit_plant_jointly(model: StageModel, records, *, intersample: str = "zoh", max_nfev: int = 60,
                      prior_sd: dict | None = None) -> JointFit:
    """m, c and the spring (the law's errorL/errorN per direction when the plant's spring is the law, else
    a linear k; none for a plant without one) fitted together on the training samples of all ``records``
    (open- or closed-loop, each simulated with its voltage_V; all at one rate), every other part of
    ``model`` held, and judged (JointFit.kept, .reasons, .checks): kept only when it raises the fit on the
    training samples and on the held-out ones, lowers no record's held-out fit by more than
    MAX_RECORD_DROP_POINTS, moves m, c and the stiffness by at most MAX_RELATIVE_CHANGE, and moves no
    parameter beyond MOVE_SIGMAS standard deviations of its stage's estimate (``prior_sd``, keys as
    JointFit.params; a parameter without one is judged by the joint fit's own) unless the joint fit
    determines the new value (it lies MOVE_SIGMAS of its own standard deviations from the start).
    Raises InputError when the fit itself fails or the records are not at one rate."""
    from nanocal.analysis.diagnose.fit import _least_squares, _objective

    records = list(records)
    if not records:
        raise InputError("no records to fit the plant on", parameter="records")
    same, other = same_rate_records(records)
    if other:
        raise InputError(f"{other[0].path or other[0].source} is sampled at {other[0].sample_rate_Hz:.9g} Hz, "
                         f"{same[0].path or same[0].source} at {same[0].sample_rate_Hz:.9g} Hz: the joint fit "
                         "needs one rate", parameter="records")
    start = model.with_rig(sample_rate_Hz=records[0].sample_rate_Hz)
    data = _AllSamples(records, start, intersample)
    names = _names(start)
    extra = _effect_names(start)
    n_z = len(names) + len(extra)
    scale = float(np.std(data.target)) or 1.0
    resid = _objective(lambda z: _build(start, names, z), data, scale)
    sol = _least_squares(resid, [np.zeros(n_z)], scale, max_nfev, 1e-6, 1e-12)
    if sol is None:
        raise InputError("the joint fit of m, c and the spring failed on these records", parameter="records")
    fitted = _build(start, names, sol.z)
    y_before, y_after = data.simulate_full(start), data.simulate_full(fitted)
    fits = {"before": data.fits(y_before), "after": data.fits(y_after)}
    params, sd, params0 = _parameters(start, fitted, names, extra, _sd_z(sol, data, y_after, scale, start, n_z))
    checks, reasons = _judge(start, fitted, data, fits, params0, params, sd, prior_sd or {})
    final = fitted.with_rig(sample_rate_Hz=model.rig.sample_rate_Hz)
    return JointFit(final, params, sd, float(fits["before"]["training"]), float(fits["after"]["training"]),
                    int(data.n), params0, checks, reasons, [s.name for s in data.segs])


def _sd_z(sol, data: _AllSamples, y_after: np.ndarray, scale: float, start: StageModel, n_z: int) -> np.ndarray:
    """Standard deviations of the internal parameters: the Newey-West covariance of the least-squares estimate
    (the output error is coloured: noise filtered by the plant), over a decay time 2m/c of lags."""
    from nanocal.analysis.metrics import hac_covariance

    J = sol.jac * scale
    r = data.target - y_after[~data.held_out]
    lin = start.linear
    lags = int(min(math.ceil(2.0 * lin.mass_kg / max(lin.damping_Ns_per_m, 1e-300) * data.segs[0].fs),
                   max(data.n // 10, 1)))
    try:
        cov = hac_covariance(J, r, lags)
    except (np.linalg.LinAlgError, ValueError):
        return np.full(n_z, np.nan)
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def _parameters(start: StageModel, fitted: StageModel, names, extra, sd_z) -> tuple[dict, dict, dict]:
    """(the fitted parameters, their standard deviations, their start values), keyed as JointFit.params."""
    vals, vals0, sc = _values(fitted), _values(start), _scales(start)
    params = {n: float(vals[n]) for n in names}
    params0 = {n: float(vals0[n]) for n in names}
    sd = {n: float(sd_z[j] * sc[n]) for j, n in enumerate(names)}
    counts: dict = {}
    for e in start.effects:
        counts[e.name] = counts.get(e.name, 0) + 1
    for j, (i, k) in enumerate(extra, start=len(names)):
        e = fitted.effects[i]
        label = f"{e.name}.{k}" if counts[e.name] == 1 else f"{e.name}[{i}].{k}"
        p0 = float(start.effects[i].params[k])
        params[label] = float(e.params[k])
        params0[label] = p0
        sd[label] = float(sd_z[j] * (abs(float(e.params[k])) if p0 > 0 else max(abs(p0), 1e-12)))
    return params, sd, params0


def _judge(start: StageModel, fitted: StageModel, data: _AllSamples, fits: dict, params0: dict, params: dict,
           sd: dict, prior_sd: dict) -> tuple[dict, list[str]]:
    """The joint fit's checks (see fit_plant_jointly) and, for each that failed, why and by how much."""
    b, a = fits["before"], fits["after"]
    reasons = []
    checks = {"training_fit": {"before": b["training"], "after": a["training"],
                               "passed": bool(math.isfinite(a["training"]) and a["training"] >= b["training"] - 1e-9)},
              "held_out_fit": {"before": b["held_out"], "after": a["held_out"],
                               "passed": bool(math.isfinite(a["held_out"]) and a["held_out"] >= b["held_out"] - 1e-9)}}
    for key, what in (("training_fit", "the records it fitted"), ("held_out_fit", "the held-out part of the records")):
        c = checks[key]
        if not c["passed"]:
            reasons.append(f"its fit on {what} fell from {c['before']:.3f} % to {c['after']:.3f} %")
    checks["records"] = []
    for s, fb, fa in zip(data.segs, b["records"], a["records"]):
        ok = bool(math.isfinite(fa) and fa >= fb - MAX_RECORD_DROP_POINTS) or not math.isfinite(fb)
        checks["records"].append({"name": s.name, "held_out_before": fb, "held_out_after": fa, "passed": ok})
        if not ok:
            reasons.append(f"its held-out fit on {s.name} fell from {fb:.3f} % to {fa:.3f} % "
                           f"(more than {MAX_RECORD_DROP_POINTS:g} point)")
    k0, k1 = _stiffness(start), _stiffness(fitted)
    change = max(abs(fitted.linear.mass_kg / start.linear.mass_kg - 1),
                 abs(fitted.linear.damping_Ns_per_m / max(start.linear.damping_Ns_per_m, 1e-300) - 1),
                 abs(k1 / k0 - 1) if k0 > 0 else 0.0)
    checks["relative_change"] = {"value": change, "limit": MAX_RELATIVE_CHANGE, "passed": change <= MAX_RELATIVE_CHANGE}
    if change > MAX_RELATIVE_CHANGE:
        reasons.append(f"it moved m, c or the stiffness by {100 * change:.0f} % (more than {100 * MAX_RELATIVE_CHANGE:.0f} %)")
    checks["moves"] = {}
    for name in params:
        move = _move(name, params0[name], params[name], prior_sd.get(name), sd.get(name))
        checks["moves"][name] = move
        if not move["passed"] and move["sd_stage"] is not None:
            reasons.append(f"{name} moved from {move['before']:.6g} to {move['after']:.6g}, "
                           f"{move['sigmas_stage']:.3g} standard deviations of its stage's estimate "
                           f"(± {move['sd_stage']:.3g}) but only {move['sigmas_joint']:.3g} of the joint fit's "
                           f"own (± {move['sd_joint']:.3g}): a move the records do not determine")
        elif not move["passed"]:
            reasons.append(f"{name} moved from {move['before']:.6g} to {move['after']:.6g}, "
                           f"{move['sigmas_joint']:.3g} of the joint fit's own standard deviations (± "
                           f"{move['sd_joint']:.3g}, over {100 * MAX_UNDETERMINED_SD:g} % of the value): a move the "
                           "records do not determine")
    return checks, reasons


def _move(name: str, before: float, after: float, sd_stage: float | None, sd_joint: float | None) -> dict:
    """One parameter's move in standard deviations of its stage's estimate and of the joint fit's own. With a
    stage's deviation it passes when within MOVE_SIGMAS of it, or beyond MOVE_SIGMAS of the joint fit's own (a
    value the joint fit determines). Without one (a parameter no earlier stage estimated alone) it passes when
    the joint fit determines the move (beyond MOVE_SIGMAS of its own deviation) or the value itself (its own
    deviation within MAX_UNDETERMINED_SD of it): a large move of a value the records leave open fails."""
    d = abs(after - before)
    sj = float(sd_joint) if sd_joint is not None and math.isfinite(sd_joint) else float("nan")
    has_stage = sd_stage is not None and math.isfinite(sd_stage) and sd_stage > 0
    ss = float(sd_stage) if has_stage else float("nan")

    def sig(s):
        if d == 0:
            return 0.0
        return float("inf") if s == 0 else d / s  # (nan for an unknown deviation)

    z_stage, z_joint = sig(ss), sig(sj)
    if d == 0:
        passed = True
    elif has_stage:
        passed = bool(z_stage <= MOVE_SIGMAS or (math.isfinite(sj) and z_joint >= MOVE_SIGMAS))
    else:
        scale = max(abs(after), abs(before))
        passed = bool(math.isfinite(sj) and (z_joint >= MOVE_SIGMAS or sj <= MAX_UNDETERMINED_SD * scale))
    return {"before": before, "after": after, "sd_stage": ss if has_stage else None, "sd_joint": sj,
            "sigmas_stage": z_stage if has_stage else None, "sigmas_joint": z_joint, "passed": passed}


def _stiffness(model: StageModel) -> float:
    return model.law_small_signal_stiffness() if model.spring == "law" else model.linear.stiffness_N_per_m
