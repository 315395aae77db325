"""The loop: screen every candidate, refit the best, judge them with one noise model, accept the
winner, refit everything together, until no candidate passes; then what remains.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from nanocal.analysis.diagnose.candidates import (
    Candidate, LINEAR, _lin_build, _make_candidates, _shape_of, equation_error_base, equation_error_scores,
    term_candidates,
)
from nanocal.analysis.diagnose.disturbance import fit_drift
from nanocal.analysis.diagnose.criterion import MIN_BIC_GAIN, MIN_FIT_GAIN, _choose, _judge, _passes, _prefer_catalogue
from nanocal.analysis.diagnose.data import Segment, _plant_stiffness, segments_from_records
from nanocal.analysis.diagnose.evidence import Evidence, gather_evidence
from nanocal.analysis.diagnose.fit import (
    CLEAR_SCREEN_MARGIN, FROZEN_REFIT, CandidateFit, MIN_SAMPLES, N_REFINE, REFIT_FTOL, SCREEN_NFEV, _FullData,
    _WindowData, _evaluate, judge_data, _least_squares, _linear_change, _objective, _refit, start_objective,
)
from nanocal.analysis.diagnose.noise import NoiseModel, _delta_std, sandwich_covariance
from nanocal.analysis.diagnose.remains import remaining
from nanocal.analysis.diagnose.result import DiagnoseResult
from nanocal.effects import CATALOGUE
from nanocal.analysis.metrics import fit_percent
from nanocal.errors import InputError
from nanocal.model import StageModel
from nanocal.progress import Progress, notify, part
from nanocal.sim.discretise import INTERSAMPLE
from nanocal.sim.plant import SIMULATED

__all__ = ["MIN_COHERENCE", "N_COHERENCE_SEGMENTS", "WEAK_COUNTS", "check_options", "check_record", "diagnose",
           "responds"]


@dataclass
class _Accepted:
    cand: Candidate
    z_own: np.ndarray  # the effect's own internal parameters
    signature: str
    fit_before: float
    fit_after: float


def _linear_log_ratio(orig: StageModel, cur: StageModel) -> np.ndarray:
    """z of _lin_build that takes orig's linear part to cur's."""
    return np.array([math.log(cur.linear.mass_kg / orig.linear.mass_kg),
                     math.log(max(cur.linear.damping_Ns_per_m, 1e-9) / max(orig.linear.damping_Ns_per_m, 1e-9)),
                     math.log(_plant_stiffness(cur) / _plant_stiffness(orig)) if _plant_stiffness(orig) > 0 else 0.0])


class _Composite:
    """The model with every accepted effect, as one function of one parameter vector
    w = [free linear log-scales] + [each effect's own parameters], for the joint refit."""

    def __init__(self, orig: StageModel, accepted: list[_Accepted]):
        self.orig = orig
        self.accepted = accepted
        # an effect that sets the stiffness itself (asymmetric) leaves the common k-scale free of meaning
        self.lin_free = [0, 1] if any(a.cand.own_from < 3 for a in accepted) else [0, 1, 2]
        self.sizes = [a.cand.n_params - a.cand.own_from for a in accepted]

    @property
    def n_params(self) -> int:
        return len(self.lin_free) + sum(self.sizes)

    def build(self, w: np.ndarray) -> StageModel:
        zl = np.zeros(3)
        zl[self.lin_free] = w[: len(self.lin_free)]
        m = _lin_build(self.orig, zl)
        i = len(self.lin_free)
        for a, k in zip(self.accepted, self.sizes):
            zz = np.zeros(a.cand.n_params)
            zz[a.cand.own_from:] = w[i: i + k]
            i += k
            m = a.cand.build(m, zz)
        return m

    def start(self, current: StageModel) -> np.ndarray:
        zl = _linear_log_ratio(self.orig, current)[self.lin_free]
        own = []
        for a in self.accepted:
            z = np.array(a.z_own, dtype=float)
            if a.cand.restart is not None:  # relative to the model's k, now the original one
                z = a.cand.restart(self.orig, current)
            own.append(z)
        return np.concatenate([zl] + own)

    def reported(self, model: StageModel) -> list[dict]:
        """Each accepted effect's parameters as the model holds them (in acceptance order)."""
        out, seen = [], {}
        for a in self.accepted:
            if a.cand.read_back is not None:
                out.append(a.cand.read_back(model))
                continue
            same = [e for e in model.effects if e.name == a.cand.name]
            j = seen.get(a.cand.name, 0)
            seen[a.cand.name] = j + 1
            # repeated effects (resonances) were appended in order after the ones the model had before
            n_before = sum(1 for e in self.orig.effects if e.name == a.cand.name)
            out.append(dict(same[n_before + j].params if a.cand.repeatable else same[-1].params))
        return out


def _joint_refit(orig: StageModel, accepted: list[_Accepted], current: StageModel, full: _FullData,
                 noise: NoiseModel, max_nfev: int = 100):
    """Refit the linear part and every accepted effect together (an effect fitted before the next one
    was found has absorbed part of it). Returns (model, params per effect, uncertainty per effect)."""
    comp = _Composite(orig, accepted)
    scale = float(np.std(full.y_train)) or 1.0
    resid = _objective(comp.build, full, scale)
    w0 = comp.start(current)
    r_cur = resid.evaluate(w0)  # (kept: the fit's first evaluation is this one)
    sol = _least_squares(resid, [w0], scale, max_nfev, min(a.cand.diff_step for a in accepted) if accepted else 1e-6,
                         1e-10, frozen=FROZEN_REFIT, ftol=REFIT_FTOL)
    if sol is not None and sol.cost <= 0.5 * float(r_cur @ r_cur):
        w = sol.z
        model = comp.build(w)
    else:  # the joint refit did not improve on the accepted candidate's fit: keep that
        w = w0
        model = current
    # the effects' own parameters now stand at the refit values (the next refit starts there)
    i = len(comp.lin_free)
    for a, k in zip(accepted, comp.sizes):
        if a.cand.own_from >= 3:
            a.z_own = np.array(w[i: i + k], dtype=float)
        i += k
    params = comp.reported(model)
    unc = [{} for _ in params]
    if sol is not None:
        e_t = resid.cached(w)
        e_t = (full.residual(model) if e_t is None else e_t) / scale
        try:
            cov = sandwich_covariance(sol.jac, e_t, noise, full.train.slices)
            unc = _uncertainty(cov, lambda ww: comp.reported(comp.build(ww)), w)
        except (np.linalg.LinAlgError, ValueError):
            pass
    return model, params, unc, comp.n_params


def _uncertainty(cov: np.ndarray, report, w: np.ndarray) -> list[dict]:
    """One standard deviation of every reported parameter of every effect, by the delta method."""
    try:
        std = _delta_std(lambda ww: {(k, key): v for k, eff in enumerate(report(ww)) for key, v in eff.items()}, w, cov)
    except (np.linalg.LinAlgError, ValueError, KeyError, IndexError):
        return [{} for _ in report(w)]
    out = [{} for _ in report(w)]
    for (k, key), v in std.items():
        out[k][key] = v
    return out


def _extra_params(cand: Candidate, p_cur: int) -> int:
    """Parameters a candidate fits beyond the current model's (m, c, k the first time; asymmetry
    replaces the one stiffness by two)."""
    own = cand.n_params - cand.own_from - (1 if cand.own_from < 3 else 0)
    return own + (0 if p_cur else 3)


#: a candidate whose screening predicts less than this fraction of the held-out fit gain the criterion asks
#: (MIN_FIT_GAIN) is not refitted: its error on the windows, ||e1|| / ||e0||, times the current model's error
#: (100 - fit %) is the fit it would add, and a refit adds what screening found (Silverbox's second effects:
#: 0.015 predicted, 0.011-0.014 refitted)
SCREEN_GAIN_FRACTION = 1.0 / 3.0


def _admissible(cand: Candidate, accepted: list[_Accepted], current: StageModel, ev: Evidence,
                undecidable: list[str]) -> bool:
    """May the candidate be tested now: not accepted already (unless it repeats), and the records can decide
    on it (else why not goes to ``undecidable``, once)?"""
    if any(a.cand.key == cand.key for a in accepted) and (not cand.repeatable or cand.variant):
        return False
    if any(cand.name in a.cand.replaces for a in accepted):  # (Coulomb friction once Stribeck's replaced it)
        return False
    why = cand.precondition(ev, current)
    if why is not None:
        # once the effect is named, its evidence is gone from the residual (a mode found leaves no peak): the
        # records decided on it, and "cannot decide" after naming it would contradict the result
        if why not in undecidable and not any(a.cand.key == cand.key for a in accepted):
            undecidable.append(why)
        return False
    return True


def _screen(cands: list[Candidate], accepted: list[_Accepted], current: StageModel, ev: Evidence, screen_data,
            undecidable: list[str], p_cur: int, progress: Progress | None, error_points: float = math.inf,
            too_small: list | None = None) -> list[tuple[float, Candidate, np.ndarray]]:
    """Fit every admissible candidate on the screening data. Returns (score, candidate, z), best first,
    of those whose score (N ln(RSS/N) + p ln N of the extra parameters) beats the current model's by
    more than MIN_BIC_GAIN: the others cannot pass the criterion on all the data either; nor can one whose
    predicted fit gain, (1 - ||e1|| / ||e0||) ``error_points`` (the current model's 100 - held-out fit %),
    stays below SCREEN_GAIN_FRACTION of MIN_FIT_GAIN (those go to ``too_small``: (key, predicted gain))."""
    r0 = screen_data.residual(current)
    n = screen_data.n
    rss0 = max(float(r0 @ r0), 1e-300)
    score0 = n * math.log(rss0 / n)
    screened = []
    for j, cand in enumerate(cands):
        if cand.name == LINEAR and accepted:
            continue  # the joint refit has re-fitted m, c and k already
        if not _admissible(cand, accepted, current, ev, undecidable):
            continue
        starts = cand.starts(ev, current)
        scale = float(np.std(screen_data.target)) or 1.0
        obj = _objective(lambda z, cand=cand: cand.build(current, z), screen_data, scale)
        if len(starts) > 1:  # several starting points: screening goes on from the one that already fits best
            starts = [min(starts, key=lambda z: float(np.sum(obj.evaluate(z) ** 2)))]
        sol = _least_squares(obj, starts, scale, SCREEN_NFEV, cand.diff_step, 1e-8, frozen=True,
                             final_jacobian=False)
        notify(progress, f"screened {cand.name}", (j + 1) / len(cands))
        if sol is not None:
            rss = 2 * sol.cost * sol.scale**2
            score = n * math.log(max(rss, 1e-300) / n) + _extra_params(cand, p_cur) * math.log(n)
            gain = (1.0 - math.sqrt(max(rss, 0.0) / rss0)) * error_points
            if score < score0 - MIN_BIC_GAIN and gain < SCREEN_GAIN_FRACTION * MIN_FIT_GAIN:
                if too_small is not None:
                    too_small.append({"effect": cand.key, "predicted_fit_gain_points": float(gain),
                                      "_screened": (score - score0, cand, sol.z)})
            elif score < score0 - MIN_BIC_GAIN:
                screened.append((score - score0, cand, sol.z))
    screened.sort(key=lambda t: t[0])
    return screened


def _screen_equation_error(cands: list[Candidate], accepted: list[_Accepted], current: StageModel, ev: Evidence,
                           segs: list[Segment], undecidable: list[str]) -> list[tuple[float, Candidate, np.ndarray]] | None:
    """An integrating plant's force-shaped candidates screened by equation error, no simulation
    (equation_error_scores): (score, candidate, z at the current model with the coefficient the current
    model's equation error gives), best first, of those whose score beats the current forces' re-estimate
    by MIN_BIC_GAIN. The simulation from the current model is a poor guide there (a missing force moves a
    drive quadratically in time, and the tiles show what the current model's drift lets them show: screened
    so, the constant force of tests/data/independent_drive was predicted to add 0.015 points of fit, and
    its refit added 3.1), and the refits start from the equation-error model too. None when a candidate or
    an effect of the model is not a force shape."""
    admissible = [cand for cand in cands if _admissible(cand, accepted, current, ev, undecidable)]
    if not admissible:
        return []
    got = equation_error_scores(current, admissible, segs)
    if got is None:
        return None
    n, scores = got
    screened = []
    for cand, (d_score, value) in zip(admissible, scores):
        score = d_score + math.log(max(n, 2))  # one parameter more: the coefficient
        if score < -MIN_BIC_GAIN:
            z = np.zeros(cand.n_params)
            try:
                z[cand.own_from] = cand.from_value(current, value)
            except (ValueError, OverflowError, ZeroDivisionError):
                continue
            screened.append((score, cand, z))
    screened.sort(key=lambda t: t[0])
    return screened


def _candidate_record(c: CandidateFit) -> dict:
    return {"effect": c.name, **({"term": c.cand.variant} if c.cand.variant else {}), "delta_bic": c.delta_bic, "held_out_log_likelihood_gain": c.held_out_gain,
            "fit_train_percent": c.fit_train, "fit_validation_percent": c.fit_val,
            "fit_gain_points": c.fit_gain, "linear_change": c.linear_change,
            "significance_sigma": c.significance, "significance_of": c.cand.contrast_text or None,
            "passes": _passes(c), "params": c.params, "uncertainty": c.uncertainty,
            **({"abandoned": "no better than the current model after its first evaluations"} if c.sol.abandoned else {})}


class _Search:
    """The state of the diagnosis between iterations: the model so far, its residuals and evidence."""

    def __init__(self, model: StageModel, segs: list[Segment], generic: bool, intersample: str):
        self.orig, self.segs, self.generic = model, segs, generic
        self.full = judge_data(segs, intersample, model)  # tiles for an integrating plant
        self.whole = getattr(self.full, "whole", self.full)  # the whole records: the fits reported
        self.tiled = self.whole is not self.full
        self.noise: NoiseModel | None = None
        self.screen_data = self.full.screen if self.tiled else (_WindowData.spread(segs, intersample) or self.full)
        self.y_all = np.concatenate([s.y for s in segs])
        self.cur_train, self.cur_held, self.yhat0 = _evaluate(model, self.full)
        self.ev0 = gather_evidence(model, segs, self.yhat0)
        self.current, self.yhat, self.ev = model, self.yhat0, self.ev0
        self.p_cur = 0  # parameters fitted on these records so far
        self.accepted: list[_Accepted] = []
        self.params: list[dict] = []
        self.unc: list[dict] = []
        self.iterations: list[dict] = []
        self.undecidable: list[str] = []
        self.too_small: list[dict] = []  # screened candidates not refitted this iteration (too small to matter)
        self._whole_fits: list[tuple] = []  # (model, its fit_whole) of the last few asked

    def fit_now(self) -> float:
        return fit_percent(self.y_all, np.concatenate(self.yhat))

    def fit_whole(self, model: StageModel | None = None) -> float:
        """Fit % of a model (the current one) simulated over the whole records, as reported."""
        model = self.current if model is None else model
        if not self.tiled and model is self.current:
            return self.fit_now()
        for m, fit in self._whole_fits:  # the same model asked again (before and after a step, the report)
            if m is model:
                return fit
        fit = fit_percent(self.y_all, np.concatenate(self.whole.simulate(model)))
        self._whole_fits = self._whole_fits[-3:] + [(model, fit)]
        return fit

    def finish(self) -> None:
        """An integrating plant's effects were chosen on tiles: all of them and m, c refitted together once
        more on the whole records, kept when that raises the whole records' fit."""
        if not self.tiled or not self.accepted or self.noise is None:
            return
        model, params, unc, p_cur = _joint_refit(self.orig, self.accepted, self.current, self.whole, self.noise)
        if self.fit_whole(model) > self.fit_whole():
            self.current, self.params, self.unc, self.p_cur = model, params, unc, p_cur
            self.cur_train, self.cur_held, self.yhat = _evaluate(self.current, self.full)
            self.ev = gather_evidence(self.current, self.segs, self.yhat)
            self.accepted[-1].fit_after = self.fit_whole()

    def _refits(self, screened, progress: Progress | None, skip: int = 0, leave=()) -> list[CandidateFit]:
        """The best screened candidates refitted on all the training samples: the runner-up too unless
        screening left no doubt; re-fitting m, c, k alone is the simplest explanation: always a contender
        while it is one. ``skip``: the first ``skip`` screened were refitted already; the next N_REFINE are.
        ``leave``: candidates refitted elsewhere (an integrating plant's force shapes, _start_refits)."""
        if skip:
            refit = [t for t in screened[skip:] if t[1].name != LINEAR][:N_REFINE]
        else:
            n_ref = N_REFINE if len(screened) < 2 or screened[1][0] - screened[0][0] < CLEAR_SCREEN_MARGIN else 1
            refit = screened[:n_ref] + [t for t in screened[n_ref:] if t[1].name == LINEAR]
        refit = [t for t in refit if not any(t[1] is c for c in leave)]
        fits: list[CandidateFit] = []
        for j, (_, cand, z) in enumerate(refit):
            got = _refit(cand, self.current, self.full, z, self.p_cur + _extra_params(cand, self.p_cur),
                         abandon_rss=float(self.cur_train @ self.cur_train))
            notify(progress, f"refitted {cand.name}", (j + 1) / len(refit))
            if got is not None:
                fits.append(got)
        return fits

    def remaining_now(self) -> dict:
        """What remains in the current model's held-out residual (see ``remaining``; once per model)."""
        if getattr(self, "_remaining_of", None) is not self.current:
            self._remaining = remaining(self.current, self.segs, self.yhat, self.ev, self.full.intersample,
                                        self.full.localise, self.generic)
            self._remaining_of = self.current
        return self._remaining

    def _stage(self, cands: list[Candidate], noise: "NoiseModel | None", progress: Progress | None):
        """(screened, refitted and judged fits, the noise model) of one stage of candidates; the noise
        model is the one given, or (None) made from the best refitted candidate's residual."""
        fit_held = fit_percent(self.full.y_held, self.full.y_held - self.cur_held)
        n_small = len(self.too_small)
        screened = None
        if self.tiled and cands and all(c.shape is not None for c in cands):  # the force-term library's stage
            screened = _screen_equation_error(cands, self.accepted, self.current, self.ev, self.segs,
                                              self.undecidable)
        if screened is None:
            screened = _screen(cands, self.accepted, self.current, self.ev, self.screen_data, self.undecidable,
                               self.p_cur, part(progress, 0.0, 0.7), 100.0 - fit_held, self.too_small)
        # an integrating plant: its forces trade off in the drift (a constant force against the friction and the
        # damping), so a candidate fitted with the earlier effects held where they were may take another's
        # place: its best force-shaped candidates are refitted once each from the better of two starts, the
        # current model's and the equation-error one (_start_refits); the others from the current model
        # (screening from the current model cannot tell how much such a force adds there: a candidate it
        # predicts too small is one of them too)
        shaped = sorted([t for t in screened + [d["_screened"] for d in self.too_small[n_small:]]
                         if t[1].shape is not None], key=lambda t: t[0])[:N_REFINE] if self.tiled else []
        if len(shaped) > 1 and shaped[1][0] - shaped[0][0] >= CLEAR_SCREEN_MARGIN:  # screening left no doubt
            shaped = shaped[:1]
        self.too_small = [d for d in self.too_small if not any(d["_screened"] is t for t in shaped)]
        fits = self._refits(screened, part(progress, 0.7, 0.9), leave=[t[1] for t in shaped])
        fits += self._start_refits(shaped)
        if fits and noise is None:  # the noise model of this iteration, then held fixed for every candidate
            best_raw = min(fits, key=lambda f: float(f.e_train @ f.e_train))
            noise = NoiseModel.fit(best_raw.e_train, self.full.train.slices)
        for f in fits:
            _judge(f, self.current if f.base is None else f.base, self.cur_train, self.cur_held, self.p_cur, noise,
                   self.full, self.ev)
        if noise is not None and not any(_passes(f) and f.name != LINEAR for f in fits) \
                and self.remaining_now()["structured"]:
            # screening ranks on short windows; what led there may not hold over whole records: the next ones
            done = {id(f.cand) for f in fits}
            n_done = next((i for i, t in enumerate(screened) if id(t[1]) not in done and t[1].name != LINEAR), len(screened))
            more = self._refits(screened, part(progress, 0.9, 0.95), skip=max(n_done, 1))
            for f in more:
                _judge(f, self.current, self.cur_train, self.cur_held, self.p_cur, noise, self.full, self.ev)
            fits += more
            # the equation-error start when nothing passed from the current model either
            if not self.tiled and not any(_passes(f) and f.name != LINEAR for f in more):
                fits += self._equation_error_refits(screened, noise)
        return screened, fits, noise

    def _start_refits(self, shaped) -> list[CandidateFit]:
        """Each of these screened force-shaped candidates refitted once, not yet judged: from the current
        model with screening's parameters or added to the model re-estimated by equation error with it
        (equation_error_base), whichever start fits the training tiles better."""
        out = []
        for _, cand, z in shaped:
            starts = [(self.current, np.asarray(z, dtype=float))]
            got = self._equation_error_start(cand)
            if got is not None:
                starts.append(got)
            objs = [start_objective(cand, b, self.full) for b, _ in starts]
            k = 0
            if len(starts) > 1:
                rss = [float(np.sum(o.evaluate(zz) ** 2)) for o, (_, zz) in zip(objs, starts)]
                k = int(np.argmin(rss))
            base, z0 = starts[k]
            fit = _refit(cand, base, self.full, z0, self.p_cur + _extra_params(cand, self.p_cur),
                         abandon_rss=float(self.cur_train @ self.cur_train), objective=objs[k])
            if fit is None:
                continue
            if base is not self.current:
                fit.base = base
                fit.linear_change = _linear_change(self.current, fit.model)
            out.append(fit)
        return out

    def _equation_error_start(self, cand: Candidate) -> tuple[StageModel, np.ndarray] | None:
        """(the current model re-estimated by equation error with the candidate, the candidate's start on it:
        equation_error_base), or None."""
        got = equation_error_base(self.current, cand, self.segs)
        if got is None:
            return None
        base, value = got
        z0 = np.zeros(cand.n_params)
        z0[cand.own_from] = cand.from_value(base, value)
        return base, z0

    def _equation_error_refits(self, screened, noise: "NoiseModel") -> list[CandidateFit]:
        """The best screened force-shaped candidates refitted once more, each added to the model re-estimated
        by equation error with it (equation_error_base): a start the simulation from rest cannot mislead."""
        out = []
        for _, cand, _z in [t for t in screened if t[1].shape is not None][:N_REFINE]:
            got = self._equation_error_start(cand)
            if got is None:
                continue
            base, z0 = got
            fit = _refit(cand, base, self.full, z0, self.p_cur + _extra_params(cand, self.p_cur),
                         abandon_rss=float(self.cur_train @ self.cur_train))
            if fit is None:
                continue
            fit.base = base
            fit.linear_change = _linear_change(self.current, fit.model)
            _judge(fit, base, self.cur_train, self.cur_held, self.p_cur, noise, self.full, self.ev)
            out.append(fit)
        return out

    def iteration(self, it: int, progress: Progress | None) -> bool:
        """Screen, refit and judge the catalogue's candidates and, when none but m, c, k alone passes while
        the held-out residual is still structured, the force-term library's; add the winner. False when
        none passes."""
        self.too_small = []
        screened, fits, noise = self._stage(_make_candidates(self.generic, self.ev), None, part(progress, 0.0, 0.55))
        fits.sort(key=lambda f: f.delta_bic)
        best = _choose(fits)
        record = {"iteration": it + 1}
        # the force-term library: when no catalogue effect but m, c, k alone passes, or the winner is itself a
        # force of x and v (which a term of the library could be instead), while the held-out residual is
        # still structured; a term replaces a catalogue winner only when clearly better (MIN_BIC_GAIN)
        if best is None or best.name == LINEAR or best.cand.state_force:
            rem = self.remaining_now()
            record["remaining_before_terms"] = {k: rem[k] for k in ("structured", "p_value", "fit_gain_points")}
            if rem["structured"]:
                more, term_fits, noise = self._stage(term_candidates(self.generic, self.ev), noise,
                                                     part(progress, 0.55, 0.85))
                screened, fits = screened + more, fits + term_fits
                fits.sort(key=lambda f: f.delta_bic)
                best = _prefer_catalogue(best, _choose(fits))
        self.iterations.append({
            **record,
            "not_refitted": [{k: v for k, v in d.items() if k != "_screened"} for d in self.too_small],
            "screened": [{"effect": cd.name, **({"term": cd.variant} if cd.variant else {}), "delta_score_screen": b,
                          "params": cd.report(self.current, z)} for b, cd, z in screened],
            "candidates": [_candidate_record(c) for c in fits],
            "noise_model_order": None if noise is None else noise.order,
            "chosen": best.cand.key if best is not None else None,
        })
        if best is None:
            return False
        notify(progress, f"joint refit with {best.name}", 0.85)
        self._accept(best, noise)
        return True

    def _accept(self, best: CandidateFit, noise: NoiseModel) -> None:
        """Add the winner, refit everything together, and gather the evidence anew."""
        if best.base is not None:  # added to the equation-error model: the earlier effects start from there
            n0 = len(self.orig.effects)
            for a, e in zip(self.accepted, best.base.effects[n0:]):
                a.z_own = np.array([a.cand.from_value(best.base, e.params[_shape_of(e)[0]])], dtype=float)
        self.noise = noise
        if best.cand.replaces:  # (Stribeck friction replaces the Coulomb friction accepted before it)
            self.accepted = [a for a in self.accepted if a.cand.name not in best.cand.replaces]
        self.accepted.append(_Accepted(best.cand, np.asarray(best.z[best.cand.own_from:], dtype=float),
                                       best.cand.signature(self.ev, best.params), self.fit_whole(), float("nan")))
        self.current, self.params, self.unc, self.p_cur = _joint_refit(self.orig, self.accepted, best.model, self.full,
                                                                      noise)
        self.cur_train, self.cur_held, self.yhat = _evaluate(self.current, self.full)
        self.accepted[-1].fit_after = self.fit_whole()
        self.iterations[-1]["after_joint_refit"] = {"fit_percent": self.accepted[-1].fit_after, "params": self.params}
        self.ev = gather_evidence(self.current, self.segs, self.yhat)

    def effects(self) -> list:
        """The accepted effects as reported (DiagnosedEffect; the other form of the vocabulary where there is one)."""
        from nanocal.model import DiagnosedEffect

        out = []
        for a, pr, un in zip(self.accepted, self.params, self.unc):
            if a.cand.other_form is not None:
                pr, un = a.cand.other_form(pr, un, self.current)
            out.append(DiagnosedEffect(a.cand.name, dict(pr), dict(un), {"before": a.fit_before, "after": a.fit_after},
                                       a.signature, a.cand.meaning or CATALOGUE[a.cand.name].meaning))
        return out


def check_options(*, intersample: str, max_effects: int) -> None:
    """Refuse an intersample behaviour other than zoh or foh, and a max_effects outside 1..8."""
    if intersample not in INTERSAMPLE:
        raise InputError(f"intersample must be zoh or foh, got {intersample!r}", parameter="intersample")
    if not isinstance(max_effects, int) or max_effects < 1 or max_effects > 8:
        raise InputError(f"max_effects must be a whole number from 1 to 8, got {max_effects!r}", parameter="max_effects")


def _prepare(records, model: StageModel, generic: bool) -> tuple[list[Segment], StageModel]:
    """The records as segments, checked, and the model at their sample rate."""
    segs = segments_from_records(records if isinstance(records, (list, tuple)) else [records])
    if not segs:
        raise InputError("records: give at least one measured record (time_s, voltage_V, position_m)",
                         parameter="records")
    fs = segs[0].fs
    if any(abs(s.fs - fs) > 1e-9 * fs for s in segs):
        rates = ", ".join(f"{s.name}: {s.fs:.6g} Hz" for s in segs)
        raise InputError(f"all records of one diagnosis must have the same sample rate ({rates})")
    if abs(model.rig.sample_rate_Hz - fs) > 1e-9 * fs:
        try:
            model = model.with_rig(sample_rate_Hz=fs)
        except ValueError as exc:
            raise InputError(f"model (sampled at {model.rig.sample_rate_Hz:.6g} Hz) does not fit {segs[0].name} at "
                             f"{fs:.6g} Hz: {exc}", parameter="model") from None
    for s in segs:
        check_record(s, model, generic)
    return segs, model


def diagnose(records, model: StageModel, *, intersample: str = "zoh", generic: bool = False, max_effects: int = 4,
             progress: Progress | None = None, accept_low_snr: bool = False) -> "DiagnoseResult":
    """Find the effects the model misses in the records (see the module docstring).

    records (first; the older order, the model first, is swapped back with a DeprecationWarning):
    nanocal.records.Record objects or record files' paths (open or closed loop: the model is
    driven with their voltage_V); model: a StageModel or a model file's path; generic: the records are not from the rig (any units; the cubic candidate is a
    Duffing term); progress: ``progress(text, fraction)`` as the work goes on; accept_low_snr: a record
    whose position the response test cannot tell from noise is diagnosed, with a warning, not refused.
    """
    from nanocal.analysis.response import check_record as check_responds
    from nanocal.model import as_model, records_first
    from nanocal.records import as_records

    records, model = records_first(records, model, "diagnose")
    started, simulated = time.perf_counter(), SIMULATED.samples
    check_options(intersample=intersample, max_effects=max_effects)
    records = as_records(records, generic=generic)
    model = as_model(model)
    segs, given = _prepare(records, model, generic)
    # another system: the rig's current limit is not its own (the result keeps the given rig)
    model = given.for_other_system() if generic else given

    def as_given(m: StageModel) -> StageModel:
        return m.with_rig(amplifier_current_limit_A=given.rig.amplifier_current_limit_A) if generic else m

    # a position that does not respond to its input holds nothing to diagnose
    low_snr = [w for w in (check_responds(rec, accept_low_snr)
                           for rec in (records if isinstance(records, (list, tuple)) else [records])) if w]
    notify(progress, "simulating the model as given", 0.0)
    search = _Search(model, segs, generic, intersample)
    _check_start(search, model, segs)
    given_segs, given_yhat0 = segs, search.yhat0
    silent = [s.name for s in segs if not responds(s)]
    if silent:
        search.undecidable.append(f"{', '.join(silent)}: position_m does not respond to voltage_V (their coherence "
                                  f"stays below {MIN_COHERENCE:g} at every frequency): the record holds noise, nothing "
                                  "to diagnose")
        max_effects = 0
    drift = None
    if not search.tiled and max_effects > 0:
        # a drift of the measured position (a disturbance, not the plant; better than the plant's response to a
        # constant force): taken out of the records the plant's effects are searched on (an integrating plant's
        # tiles cannot tell a drift from the plant's own wander: not tested there)
        notify(progress, "testing for a drift of the measured position", 0.0)
        drift = fit_drift(segs, search.yhat0, step=_step_responses(model, segs, intersample))
        if drift is not None:
            segs = drift.corrected(segs)
            search = _Search(model, segs, generic, intersample)
    _iterate(search, max_effects, progress)
    notify(progress, "done", 1.0)
    fit0 = search.fit_whole(model) if drift is None else float("nan")
    disturbances = []
    if drift is not None:  # the drift refitted with the plant as diagnosed, on the records as measured
        final = fit_drift(given_segs, search.yhat, search.noise)
        y_all = np.concatenate([s.y for s in given_segs])
        fit0 = fit_percent(y_all, np.concatenate(given_yhat0))
        if final is not None:
            disturbances = [final]
            search.yhat = [yh + d for yh, d in zip(search.yhat, final.values)]
        else:
            search.undecidable.append("a drift of the measured position was taken out before the plant's effects "
                                      "were searched, but does not pass the criterion with the diagnosed plant")
        search.segs = segs = given_segs
        search.y_all = y_all
    states = search.full.initial_states(search.current)
    notify(progress, "what remains", 1.0)
    rem = search.remaining_now()
    if not search.accepted and rem["structured"]:
        rem["statement"] = "no effect named, but " + rem["statement"]
    # the figures show the whole records' simulations (an integrating plant was judged on tiles)
    yhat0, yhat1 = (search.whole.simulate(model), search.whole.simulate(search.current)) if search.tiled else \
        (given_yhat0, search.yhat)
    cost = _cost(search, started, simulated)
    fit1 = search.fit_now() if drift is not None else search.fit_whole()
    return DiagnoseResult(effects=search.effects(), model=as_given(search.current), remaining=rem, cost=cost,
                          disturbances=disturbances,
                          fit_percent={"before": fit0, "after": fit1}, model_before=given,
                          iterations=search.iterations, undecidable=search.undecidable,
                          evidence_before=search.ev0, evidence_after=search.ev, segments=segs,
                          yhat_before=yhat0, yhat_after=yhat1, generic=generic,
                          initial_states=states, warnings=low_snr + _state_warnings(segs, states))


def _step_responses(model: StageModel, segs: list[Segment], intersample: str) -> list[np.ndarray]:
    """Each record's response of the model's linear part to a constant unit force from its start [m/N]: what a
    constant force (a force term "1") would add, the plant's alternative to a drift."""
    from nanocal.analysis.identify import simulate_tf

    lin = model.linear
    m, c, k = lin.mass_kg, lin.damping_Ns_per_m, _plant_stiffness(model)
    return [simulate_tf(1.0 / m, c / m, k / m, np.ones(s.y.size), s.fs, intersample) for s in segs]


def _iterate(search: "_Search", max_effects: int, progress: Progress | None) -> None:
    """The search's iterations until no candidate passes (at most max_effects), then its finish."""
    for it in range(max_effects):
        step = part(progress, it / max_effects, (it + 1) / max_effects, f"effect {it + 1}: ")
        if not search.iteration(it, step):
            break
    search.finish()


def _cost(search: "_Search", started: float, simulated: int) -> dict:
    """The diagnosis's cost: the samples it simulated in simulations of its records (machine-independent),
    one such simulation's time with the diagnosed model (the median of three, from rest, after the
    diagnosis, counted in neither) and the diagnosis's wall time."""
    from nanocal.analysis.diagnose.data import simulate

    wall = time.perf_counter() - started
    n = sum(s.y.size for s in search.segs)
    sims = (SIMULATED.samples - simulated) / max(n, 1)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        for s in search.segs:
            simulate(search.current, s, None, search.full.intersample)
        times.append(time.perf_counter() - t0)
    return {"simulations": int(round(sims)), "simulation_s": float(sorted(times)[1]), "wall_s": float(wall)}


MIN_START_FIT = -100.0  # a model with a spring that explains less than this [fit %] of a record is not its model


def _check_start(search: "_Search", model: StageModel, segs: list[Segment]) -> None:
    """Refuse a record that the model as given cannot be the model of: a fit far below zero (an error twice
    the record's own variation) is a broken record (an encoder not zeroed, a unit slip) or another stage's
    model, never a missing effect. A drive without a spring is exempt: its simulation from rest drifts with
    every force it lacks."""
    from nanocal.analysis.response import offset_drift_hint

    if search.tiled:
        return
    fit0 = search.fit_whole(model)
    if fit0 >= MIN_START_FIT:
        return
    names = ", ".join(s.name for s in segs)
    hint = next((h for h in (offset_drift_hint(s.u, s.y) for s in segs) if h), None)
    why = (hint if hint else "is it the model of this stage, in these units? (identify the stage on its own records "
           "first)")
    raise InputError(f"{names}: the model as given explains {fit0:.4g} % of position_m (below {MIN_START_FIT:g} %): "
                     f"the record or the model is wrong, not an effect missing; {why}",
                     parameter="detrend" if hint else "model")


def _state_warnings(segs: list[Segment], states: list[dict]) -> list[str]:
    """A warning for each record that does not start at rest (simulated from an estimated state)."""
    return [f"{s.name}: does not start at rest (Wald test p = {st['p_value']:.3g} < {st['level']:g}); every model is "
            "simulated on it from an estimated initial state (as MATLAB's compare), for the diagnosed model "
            f"position {st['position_m']:.4g} m, velocity {st['velocity_mps']:.4g} m/s"
            for s, st in zip(segs, states) if st["state"] == "estimated"]




MIN_COHERENCE = 0.5  # a record whose input-output coherence stays below this everywhere holds noise only
N_COHERENCE_SEGMENTS = 32  # Welch segments of the coherence test (noise alone reaches 0.5 with odds 0.5^31)


def responds(s: Segment) -> bool:
    """Does the record's output respond to its input at all (coherence above MIN_COHERENCE somewhere)?"""
    from nanocal.analysis.frequency import h1_estimate

    frf = h1_estimate(s.u, s.y, s.fs, segment_s=s.u.size / N_COHERENCE_SEGMENTS / s.fs)
    return bool(np.any(frf.coherence > MIN_COHERENCE))


WEAK_COUNTS = 20  # a record whose position moves less than this many encoder counts rms is too weak


def check_record(s: Segment, model: StageModel, generic: bool = False) -> None:
    """Refuse records from which nothing can be decided."""
    fs = s.fs
    if np.ptp(s.u) == 0:
        raise InputError(f"{s.name}: the input is constant; nothing can be decided from a record that does not excite the stage")
    if not generic and np.std(s.y) < WEAK_COUNTS * model.rig.encoder_resolution_m:
        raise InputError(f"{s.name}: too weakly excited to diagnose: position_m moves {np.std(s.y) * 1e9:.3g} nm rms, under "
                         f"{WEAK_COUNTS} encoder counts; nothing can be told from quantisation noise (drive it harder)")
    f_n = model.linear.characteristic_rate_rad_s / (2 * math.pi)
    what = "periods of the {:.3g} Hz mode" if model.linear.stiffness_N_per_m > 0 else "time constants m/c ({:.3g} Hz)"
    if s.u.size / fs < 5 / f_n or s.u.size < MIN_SAMPLES:
        raise InputError(f"{s.name}: {s.u.size} samples ({s.u.size / fs:.3g} s) is too short to diagnose: at least "
                         f"{MIN_SAMPLES} samples and five {what.format(f_n)} are needed")
