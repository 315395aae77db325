"""The candidates: what the diagnosis tests, built from the effect modules (nanocal.effects) with the
toolkit KIT they are handed, and the equation-error start for force-shaped effects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Callable

import numpy as np

from nanocal.analysis.diagnose.data import Segment, _plant_stiffness
from nanocal.analysis.diagnose.evidence import Evidence, _regression
from nanocal.effects import CATALOGUE, EFFECT_NAMES, MODULES
from nanocal.model import Effect, StageModel

__all__ = ["CANDIDATES", "Candidate", "KIT", "LINEAR", "Z_MAX", "equation_error_base", "equation_error_scores",
           "missing_candidates", "term_candidates"]


@dataclass
class Candidate:
    """One effect to test: its parameters in an unconstrained internal form."""

    name: str
    n_params: int
    # (model, internal params) -> candidate model with the effect (and the linear part)
    build: Callable[[StageModel, np.ndarray], StageModel]
    # starting points (internal) from the data and the current model
    starts: Callable[[Evidence, StageModel], list[np.ndarray]]
    # internal -> reported params (SI, the names of the vocabulary)
    report: Callable[[StageModel, np.ndarray], dict]
    # None when the data can decide, else the statement why not
    precondition: Callable[[Evidence, StageModel], str | None]
    own_from: int = 3  # z[own_from:] are the effect's own parameters (z[:3] scale m, c, k)
    # the effect's size that must lie beyond SIGNIFICANCE standard deviations of zero (None: linear_mismatch)
    contrast: Callable[[dict, Evidence], float] | None = None
    contrast_text: str = ""
    diff_step: float = 1e-6  # relative step of the finite-difference Jacobian
    # the evidence that pointed to the effect, in words: (evidence, reported params) -> text
    signature: Callable[[Evidence, dict], str] = lambda ev, params: ""
    # own_from < 3 (the effect replaces the stiffness): its own internal parameters as `current` holds
    # the effect, relative to the model `orig` the joint refit starts from
    restart: Callable[[StageModel, StageModel], np.ndarray] | None = None
    # an effect the model holds in its linear part, not as an entry: its parameters as the model holds them
    read_back: Callable[[StageModel], dict] | None = None
    # (params, uncertainty, model) -> the same with the other form of the vocabulary added
    other_form: Callable[[dict, dict, StageModel], tuple[dict, dict]] | None = None
    # what tells two candidates of one effect apart (force_term: the term); "" for the effect's one candidate
    variant: str = ""
    # the physical reading of what the candidate found (force_term: the term's meaning)
    meaning: str = ""
    # a force of this shape (x, v) -> f on the spring's side, linear in one coefficient, and that coefficient
    # back to the internal parameter (model, value) -> z[own_from]: the equation-error start (None: not a
    # force shape, e.g. a delay)
    shape: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    from_value: Callable[[StageModel, float], float] | None = None
    # a force of the position and velocity alone, which a term of the force-term library could be instead
    state_force: bool = False
    # the effects this one replaces when it is accepted (stribeck_friction: coulomb_friction)
    replaces: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        """The candidate's name in the iterations' records ("force_term v^3"; else the effect's name)."""
        return f"{self.name} {self.variant}" if self.variant else self.name

    @property
    def repeatable(self) -> bool:
        """May the model hold it more than once (one resonance after the other)?"""
        return CATALOGUE[self.name].repeatable


# internal log-parameters are kept within +-Z_MAX (a factor of e^3 = 20 either way): beyond that a
# candidate is not a correction of the model any more, and the RK4 substeps would explode
Z_MAX = 3.0


def _clamp(z: float) -> float:
    return max(-Z_MAX, min(Z_MAX, float(z)))


def _clamp_exp(z: float) -> float:
    """An absolute log-parameter kept where exp() stays finite."""
    return max(-60.0, min(60.0, float(z)))


def _lin_build(base: StageModel, z: np.ndarray) -> StageModel:
    """z = 0 is the base model itself; z scales m, c and the plant's stiffness by exp(z)."""
    z = [_clamp(v) for v in z[:3]]
    lin = base.linear
    m = base.with_linear(mass_kg=lin.mass_kg * math.exp(z[0]), damping_Ns_per_m=max(lin.damping_Ns_per_m, 1e-9) * math.exp(z[1]))
    if z[2] == 0.0:
        return m
    return m.with_stiffness(_plant_stiffness(base) * math.exp(z[2]))


def _lin_report(base: StageModel, z: np.ndarray) -> dict:
    m = _lin_build(base, z)
    return {"mass_kg": m.linear.mass_kg, "damping_Ns_per_m": m.linear.damping_Ns_per_m,
            "stiffness_N_per_m": m.linear.stiffness_N_per_m}


def _with_effect(model: StageModel, effect: Effect) -> StageModel:
    """The model with the effect added (replacing an earlier one of the name, unless it is repeatable)."""
    keep = [e for e in model.effects if e.name != effect.name or CATALOGUE[effect.name].repeatable]
    return model.with_effects(keep + [effect])


def _no_precondition(ev: Evidence, model: StageModel) -> str | None:
    return None


def _simple(name: str, key: str, to_value: Callable[[StageModel, float], float],
            starts: Callable[[Evidence, StageModel], list[float]], contrast, contrast_text: str,
            signature: Callable[[Evidence, dict], str], precondition=None, diff_step: float = 1e-6,
            other_form=None) -> Candidate:
    """A candidate with one own parameter `key` = to_value(base, z[3])."""

    def build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect(name, {key: to_value(base, float(z[3]))}))

    return Candidate(name, 4, build, lambda ev, m: [np.array([0.0, 0.0, 0.0, z]) for z in starts(ev, m)],
                     lambda b, z: {key: to_value(b, float(z[3]))}, precondition or _no_precondition, 3,
                     contrast, contrast_text, diff_step, signature, other_form=other_form)


#: what an effect module's candidates(generic, evidence, kit) is handed (nanocal.effects.base): the
#: diagnosis's candidate type and the helpers its candidates are built with
def _bouc_wen_path(x: np.ndarray, g: float, h: float) -> np.ndarray:
    """The Bouc-Wen force per alpha along a measured path (nanocal.sim.kernels.bouc_wen_path)."""
    from nanocal.sim.kernels import bouc_wen_path

    return bouc_wen_path(np.ascontiguousarray(x, dtype=float), float(g), float(h))


def _measured_rows(ev: Evidence, model: StageModel) -> dict:
    """The records' equation-error rows (the measured position's central differences, per record): x, v, u, and
    the force the model's linear part leaves, kf kd u - m x'' - c x' (the input held over the two intervals);
    cached on the evidence for the model."""
    cache = getattr(ev, "_rows", None)
    if cache is not None and cache[0] is model:
        return cache[1]
    T = 1.0 / ev.sample_rate_Hz
    lin = model.linear
    xs, vs, us, bs = [], [], [], []
    at = 0
    for n in ev.lengths or (ev.x.size,):
        x, u = ev.x[at: at + n], ev.u[at: at + n]
        at += n
        if n < 5:
            continue
        a = (x[2:] - 2 * x[1:-1] + x[:-2]) / T**2
        v = (x[2:] - x[:-2]) / (2 * T)
        xs.append(x[1:-1])
        vs.append(v)
        us.append(0.5 * (u[1:-1] + u[:-2]))
        bs.append(lin.gain_N_per_V * us[-1] - lin.mass_kg * a - lin.damping_Ns_per_m * v)
    rows = {"x": np.concatenate(xs), "v": np.concatenate(vs), "u": np.concatenate(us), "target": np.concatenate(bs)}
    ev._rows = (model, rows)
    return rows


def _rss(columns: list[np.ndarray], b: np.ndarray) -> float:
    """The least-squares residual sum of squares of b on the columns (each scaled to unit rms)."""
    A = np.column_stack(columns)
    sc = np.sqrt(np.mean(A**2, axis=0))
    sc[sc == 0] = 1.0
    coef, *_ = np.linalg.lstsq(A / sc, b, rcond=None)
    r = b - (A / sc) @ coef
    return max(float(r @ r), 1e-300)


def _memoryless_rss(ev: Evidence, model: StageModel) -> float:
    """The equation error's RSS with the static forces (_static_columns): what an effect with memory or through
    the actuator must beat."""
    return _rss(_static_columns(ev, model), _measured_rows(ev, model)["target"])


def _static_columns(ev: Evidence, model: StageModel) -> list[np.ndarray]:
    """The equation error's columns of what the catalogue and the force-term library hold without memory and
    in the stage: a constant, x, x^2, x|x|, x^3, v, sign(v), v|v|, v^3, x^2 v, and the input's rate (a lag or a
    delay of the force)."""
    r = _measured_rows(ev, model)
    x, v, u = r["x"], r["v"], r["u"]
    du = np.gradient(u) * ev.sample_rate_Hz
    return [np.ones_like(x), x, x * x, x * np.abs(x), x**3, v, np.sign(v), v * np.abs(v), v**3, x * x * v, du]


KIT = SimpleNamespace(Candidate=Candidate, simple=_simple, lin_build=_lin_build, lin_report=_lin_report,
                      with_effect=_with_effect, regression=_regression, plant_stiffness=_plant_stiffness,
                      clamp=_clamp, clamp_exp=_clamp_exp, no_precondition=_no_precondition, Effect=Effect,
                      bouc_wen_path=_bouc_wen_path, measured_rows=_measured_rows, rss=_rss,
                      memoryless_rss=_memoryless_rss, static_columns=_static_columns)


def _maker(module):
    def make(generic: bool, ev: Evidence | None = None) -> list[Candidate]:
        return module.candidates(generic, ev, KIT)

    return make


#: effect name -> make(generic, evidence): the candidates that test the effect in one iteration (their
#: starts and bounds may follow the evidence), from the effect's module (nanocal.effects), in the
#: catalogue's order, which is the order of screening
CANDIDATES: dict[str, Callable[..., list[Candidate]]] = {name: _maker(mod) for name, mod in MODULES.items()}


def _after_catalogue(name: str) -> bool:
    """Is the effect tested by a stage of its own after the catalogue's (the force-term library)?"""
    return bool(getattr(MODULES[name], "AFTER_CATALOGUE", False))


def _make_candidates(generic: bool, ev: Evidence | None = None) -> list[Candidate]:
    """The catalogue's candidates, in screening order (the force-term library is a stage of its own)."""
    return [c for name, make in CANDIDATES.items() if not _after_catalogue(name) for c in make(generic, ev)]


def term_candidates(generic: bool, ev: Evidence | None = None) -> list[Candidate]:
    """The candidates of the stage after the catalogue's: one per term of the force-term library."""
    return [c for name, make in CANDIDATES.items() if _after_catalogue(name) for c in make(generic, ev)]


LINEAR = "linear_mismatch"  # the simplest explanation: m, c and k re-fitted, nothing added


def _shape_of(e: Effect):
    """(the parameter, the force shape f(x, v)) of an effect that is one force linear in one parameter, else None
    (the effect module's force_shape)."""
    shape = getattr(MODULES[e.name], "force_shape", None)
    return shape(e.params) if shape is not None else None


REST_SPEED_NOISE = 10.0  # a sample is at rest when its speed is below this many times the velocity's noise ...
REST_SPEED_FRACTION = 0.01  # ... or this fraction of the record's large speeds (its 99th percentile)


def _rest_speed(y: np.ndarray, v: np.ndarray, T: float) -> float:
    """The speed below which a sample counts as at rest: the velocity's noise (from the position noise, the
    MAD of the second differences) or a small fraction of the record's speeds, whichever is larger."""
    d2 = np.diff(y, 2)
    sigma_y = float(np.median(np.abs(d2 - np.median(d2)))) / 0.6745 / math.sqrt(6.0)
    return max(REST_SPEED_NOISE * sigma_y * math.sqrt(2.0) / (2 * T), REST_SPEED_FRACTION * float(np.quantile(np.abs(v), 0.99)))


def _equation_rows(current: StageModel, segs: list[Segment], shapes: list) -> tuple[np.ndarray, np.ndarray]:
    """The equation error's regression, kf kd u = m x'' + c x' + k x + sum theta_j f_j(x, v), over the moving
    samples of the records: (rows [x'', x', (x,) each effect's force shape, each of ``shapes``], kf kd u)."""
    lin = current.linear
    spring = _plant_stiffness(current) > 0
    rows, target = [], []
    for seg in segs:
        y, u, T = seg.y, seg.u, 1.0 / seg.fs
        x, v = y[1:-1], (y[2:] - y[:-2]) / (2 * T)
        a = (y[2:] - 2 * y[1:-1] + y[:-2]) / T**2
        cols = [a, v] + ([x] if spring else []) + [_shape_of(e)[1](x, v) for e in current.effects] + \
            [shape(x, v) for shape in shapes]
        moving = np.abs(v) >= _rest_speed(y, v, T)  # at rest, a stuck drive's friction is any force up to Fc
        rows.append(np.column_stack(cols)[moving])
        target.append(lin.gain_N_per_V * 0.5 * (u[1:-1] + u[:-2])[moving])
    return np.vstack(rows), np.concatenate(target)


def equation_error_scores(current: StageModel, cands: list[Candidate],
                          segs: list[Segment]) -> tuple[int, list[tuple[float, float]]] | None:
    """Force-shaped candidates ranked without a simulation: (n, the moving samples the equation error is
    taken on; for each candidate (its score n ln(RSS/n) with its shape added to the current model's forces,
    all re-estimated by least squares as in equation_error_base, less that of the current forces alone;
    its coefficient added to the current model as it stands: the current model's equation error regressed
    on the shape alone)). None when an effect of the model is not a force shape."""
    if any(_shape_of(e) is None for e in current.effects) or any(c.shape is None for c in cands):
        return None
    X, b = _equation_rows(current, segs, [c.shape for c in cands])
    n0 = X.shape[1] - len(cands)
    n = b.size
    if n <= n0 + 1:
        return None
    scale = np.sqrt(np.mean(X**2, axis=0))
    scale[scale == 0] = 1.0
    Xs = X / scale

    def rss(cols):
        A = Xs[:, cols]
        r = b - A @ np.linalg.lstsq(A, b, rcond=None)[0]
        return max(float(r @ r), 1e-300)

    base_cols = list(range(n0))
    score0 = n * math.log(rss(base_cols) / n)
    # the current model's own equation error: m x'' + c x' + k x + its forces as they stand
    lin = current.linear
    spring = _plant_stiffness(current) > 0
    theta = [lin.mass_kg, lin.damping_Ns_per_m] + ([_plant_stiffness(current)] if spring else []) + \
        [e.params[_shape_of(e)[0]] for e in current.effects]
    r_cur = b - X[:, :n0] @ np.array(theta, dtype=float)
    out = []
    for j in range(len(cands)):
        f = X[:, n0 + j]
        ff = float(f @ f)
        out.append((n * math.log(rss(base_cols + [n0 + j]) / n) - score0, float(f @ r_cur) / ff if ff > 0 else 0.0))
    return n, out


def equation_error_base(current: StageModel, cand: Candidate, segs: list[Segment]) -> tuple[StageModel, float] | None:
    """(the current model with m, c, k and its force-shaped effects re-estimated by equation error, the
    candidate's own coefficient) from the measured motion: kf kd u = m x'' + c x' + k x + sum theta_j f_j(x, v),
    the acceleration and velocity by central differences, the input held over the two intervals, the samples
    at rest left out (where a drive sticks, its friction is not +-Fc but whatever holds it). A start
    that does not drift: a simulation from rest of an integrating plant (no spring) wanders with every
    error of its forces, so a fit that starts from the current model may stay in its basin. None when the
    candidate or an effect of the model is not a force shape (a delay, a lag, a mode, a limit) or the
    estimate is not physical."""
    if cand.shape is None or any(_shape_of(e) is None for e in current.effects):
        return None
    spring = _plant_stiffness(current) > 0
    X, b = _equation_rows(current, segs, [cand.shape])
    scale = np.sqrt(np.mean(X**2, axis=0))
    if not np.all(scale > 0):
        return None
    theta = np.linalg.lstsq(X / scale, b, rcond=None)[0] / scale
    m, c = float(theta[0]), float(theta[1])
    k = float(theta[2]) if spring else 0.0
    i = 3 if spring else 2
    if not (m > 0 and c >= 0 and k >= 0 and np.all(np.isfinite(theta))):
        return None
    effects = []
    for e, th in zip(current.effects, theta[i:-1]):
        key = _shape_of(e)[0]
        bound = next(q for form in CATALOGUE[e.name].forms() for q in form if q.name == key)
        if not (th >= bound.lower if bound.lower_inclusive else th > bound.lower) or th > bound.upper:
            return None  # outside the effect's bounds (a friction force must be positive)
        effects.append(Effect(e.name, {**e.params, key: float(th)}))
    try:
        base = current.with_linear(mass_kg=m, damping_Ns_per_m=max(c, 1e-9 * m)).with_effects(effects)
        if spring and current.spring == "linear":  # (a law's stiffness stays the law's)
            base = base.with_stiffness(k)
    except ValueError:
        return None
    return base, float(theta[-1])


def missing_candidates() -> list[str]:
    """The effects of the vocabulary the diagnosis has no candidate for (none, when complete)."""
    return [name for name in EFFECT_NAMES if name not in CANDIDATES]
