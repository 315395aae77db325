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
from dataclasses import dataclass

import numpy as np

from nanocal.errors import InputError
from nanocal.model import ForceLaw, LawSide, StageModel

__all__ = ["JointFit", "fit_plant_jointly", "MAX_RELATIVE_CHANGE"]

#: a joint fit that moves m, c or the small-signal stiffness by more than this (relative) from the stages'
#: values is not a refinement of them: the records and the model disagree elsewhere, and the fit is refused
MAX_RELATIVE_CHANGE = 0.2


@dataclass
class JointFit:
    """The joint fit: ``model`` (the input model with m, c and the spring refitted), the fitted
    parameters and their standard deviations (SI, keys as in the model file), the fit % of the input
    model and of the result on all the records together, and the number of samples."""

    model: StageModel
    params: dict
    uncertainty: dict
    fit_percent_before: float
    fit_percent_after: float
    n_samples: int

    def to_dict(self) -> dict:
        return {"params": dict(self.params), "uncertainty": dict(self.uncertainty),
                "fit_percent": {"before": self.fit_percent_before, "after": self.fit_percent_after},
                "n_samples": self.n_samples}


class _AllSamples:
    """Every sample of every record, each record simulated over its whole length (from rest, or from
    its estimated initial state when it does not start at rest: decided once, with the start model)."""

    def __init__(self, records, model: StageModel, intersample: str):
        from nanocal.analysis.diagnose.data import _StartState, segments_from_records

        self.segs = segments_from_records(records)
        self.intersample = intersample
        self.starts = [_StartState(model, s, intersample) for s in self.segs]
        self.target = np.concatenate([s.y for s in self.segs])
        self.n = self.target.size

    def simulate(self, model: StageModel, substeps: int | None = None) -> np.ndarray:
        return np.concatenate([st.simulate(model, s, self.intersample, substeps)[0]
                               for st, s in zip(self.starts, self.segs)])

    def residual(self, model: StageModel, substeps: int | None = None) -> np.ndarray:
        return self.target - self.simulate(model, substeps)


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


def fit_plant_jointly(model: StageModel, records, *, intersample: str = "zoh", max_nfev: int = 60) -> JointFit:
    """m, c and the spring (the law's errorL/errorN per direction when the plant's spring is the law, else
    a linear k; none for a plant without one) fitted together on all ``records`` (open- or closed-loop,
    each simulated with its voltage_V), every other part of ``model`` held. Refuses (InputError) a fit
    that fails or that moves m, c or the stiffness by more than MAX_RELATIVE_CHANGE."""
    from nanocal.analysis.diagnose.fit import _least_squares, _objective
    from nanocal.analysis.metrics import fit_percent

    records = list(records)
    if not records:
        raise InputError("no records to fit the plant on", parameter="records")
    fs = records[0].sample_rate_Hz
    start = model.with_rig(sample_rate_Hz=fs)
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
    y_before, y_after = data.simulate(start), data.simulate(fitted)
    before, after = fit_percent(data.target, y_before), fit_percent(data.target, y_after)
    k0, k1 = _stiffness(start), _stiffness(fitted)
    change = max(abs(fitted.linear.mass_kg / start.linear.mass_kg - 1),
                 abs(fitted.linear.damping_Ns_per_m / max(start.linear.damping_Ns_per_m, 1e-300) - 1),
                 abs(k1 / k0 - 1) if k0 > 0 else 0.0)
    if not math.isfinite(after) or change > MAX_RELATIVE_CHANGE or after < before - 1e-9:
        raise InputError(f"the joint fit of m, c and the spring moved them by {100 * change:.0f} % "
                         f"(fit {before:.2f} % -> {after:.2f} %): the records and the model disagree elsewhere",
                         parameter="records")
    # standard deviations from the Jacobian (of the scaled residual) and the residual's variance
    J = sol.jac * scale
    s2 = float(np.sum((data.target - y_after) ** 2)) / max(data.n - n_z, 1)
    try:
        sd_z = np.sqrt(np.maximum(np.diag(np.linalg.inv(J.T @ J)) * s2, 0.0))
    except np.linalg.LinAlgError:
        sd_z = np.full(n_z, np.nan)
    vals, sc = _values(fitted), _scales(start)
    params = {n: float(vals[n]) for n in names}
    sd = {n: float(sd_z[j] * sc[n]) for j, n in enumerate(names)}
    counts = {}
    for e in start.effects:
        counts[e.name] = counts.get(e.name, 0) + 1
    for j, (i, k) in enumerate(extra, start=len(names)):
        e = fitted.effects[i]
        label = f"{e.name}.{k}" if counts[e.name] == 1 else f"{e.name}[{i}].{k}"
        p0 = float(start.effects[i].params[k])
        params[label] = float(e.params[k])
        sd[label] = float(sd_z[j] * (abs(float(e.params[k])) if p0 > 0 else max(abs(p0), 1e-12)))
    final = fitted.with_rig(sample_rate_Hz=model.rig.sample_rate_Hz)
    return JointFit(final, params, sd, float(before), float(after), int(data.n))


def _stiffness(model: StageModel) -> float:
    return model.law_small_signal_stiffness() if model.spring == "law" else model.linear.stiffness_N_per_m
