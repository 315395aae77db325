"""WORK IN PROGRESS (issue 6, not yet wired into the CLI): the search below works but is too slow on
law-spring models (the RK4 path; the actuator_lag candidate forces many substeps) and is not yet
tested on every effect of the vocabulary.

Diagnosis: where do the model and the measurements disagree, which effect is missing, and how
much does adding it close the gap (the workflow the thesis did by hand in chapters 5 and 6).

1. The model is simulated with each record's measured input (ideal instruments: the record already
   holds the DAC's and the encoder's quantisation) and the gap is measured (fit %).
2. The gap is located: by frequency (residual spectrum), by position and direction (residual
   force against x), by velocity sign and by time. These figures are the evidence in the report
   and give each candidate its starting values.
3. Every effect of the vocabulary is fitted together with the linear parameters (m, c, k) by
   simulation error on the first 70 % of each record (the training part). The candidate with the
   lowest BIC = N ln(RSS/N) + p ln N wins if it also improves the held-out last 30 % enough.
   It is added and the loop repeats until no candidate helps: then `[]` means the remaining
   residual is what the data cannot tell from noise.
`linear_mismatch` is the answer when re-fitting m, c and k alone closes the gap; it updates the
model's linear part (it is not stored as an effect, since the model then is right).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from nanocal.errors import InputError
from nanocal.model import Effect, StageModel

READY = False  # set when the search is bounded and tested on every effect (issue 6); nanocal bench checks it
TRAIN_FRACTION = 0.7
# a candidate must lower the held-out residual sum of squares by this fraction to be accepted
MIN_VALIDATION_GAIN = 0.02
# and lower the BIC by at least this much (strong evidence on the BIC scale)
MIN_BIC_GAIN = 10.0
LINEAR_RANGE_M = 0.2e-3  # section 3.1


# ---- data --------------------------------------------------------------------------------------


@dataclass
class Segment:
    """One record: measured input and output, and the split between training and validation."""

    name: str
    u: np.ndarray  # V at the amplifier input
    y: np.ndarray  # m (or the record's unit with --generic)
    fs: float
    n_train: int

    @property
    def y_train(self) -> np.ndarray:
        return self.y[: self.n_train]

    @property
    def y_val(self) -> np.ndarray:
        return self.y[self.n_train:]


def segments_from_records(records) -> list[Segment]:
    out = []
    for r in records:
        n = r.n_samples
        out.append(Segment(str(r.path or r.source), r.voltage_V, r.position_m, r.sample_rate_Hz,
                           int(TRAIN_FRACTION * n)))
    return out


def simulate(model: StageModel, seg: Segment, n: int | None = None, intersample: str = "zoh") -> np.ndarray:
    """The model's encoder-point position for the segment's input (ideal instruments)."""
    from nanocal.simulate import compile_plant, measured_point, propagate

    plant = compile_plant(model)
    u = seg.u if n is None else seg.u[:n]
    states, _ = propagate(plant, u, 1.0 / seg.fs, intersample=intersample)
    y, _ = measured_point(plant, states)
    return y


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    den = float(np.linalg.norm(y - np.mean(y)))
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den)) if den > 0 else float("nan")


# ---- candidate catalogue -----------------------------------------------------------------------


@dataclass
class Candidate:
    """One effect to test: its parameters in an unconstrained internal form."""

    name: str
    n_params: int
    # (model, internal params) -> candidate model with the effect (and the linear part)
    build: Callable[[StageModel, np.ndarray], StageModel]
    # starting points (internal) from the data and the current model
    starts: Callable[["Evidence", StageModel], list[np.ndarray]]
    # internal -> reported params (SI, the names of the vocabulary)
    report: Callable[[StageModel, np.ndarray], dict]
    # None when the data can decide, else the statement why not
    precondition: Callable[["Evidence", StageModel], str | None]
    refit_linear: bool = True  # m, c, k are fitted with it


def _plant_stiffness(base: StageModel) -> float:
    """The small-signal stiffness the model's plant really has (the law's slope for spring = law)."""
    return base.law_small_signal_stiffness() if base.spring == "law" else base.linear.stiffness_N_per_m


# internal log-parameters are kept within +-Z_MAX (a factor of e^3 = 20 either way): beyond that a
# candidate is not a correction of the model any more, and the RK4 substeps would explode
Z_MAX = 3.0


def _clamp(z: float) -> float:
    return max(-Z_MAX, min(Z_MAX, float(z)))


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
    keep = [e for e in model.effects if e.name != effect.name or effect.name == "resonance"]
    return model.with_effects(keep + [effect])


def _make_candidates(generic: bool) -> list[Candidate]:
    cands: list[Candidate] = []

    def lin_only(base, z):
        return _lin_build(base, z[:3])

    cands.append(Candidate("linear_mismatch", 3, lin_only, lambda ev, m: [np.zeros(3)], _lin_report,
                           lambda ev, m: None, refit_linear=False))

    # resonance: frequency, damping ratio, weight (log)
    def res_build(base, z):
        m = _lin_build(base, z[:3])
        fs_nyq = base.rig.sample_rate_Hz / 2
        f = min(math.exp(z[3]), 0.9 * fs_nyq)
        return _with_effect(m, Effect("resonance", {"frequency_hz": f, "damping_ratio": min(math.exp(z[4]), 5.0),
                                                   "weight": min(math.exp(z[5]), 100.0)}))

    def res_starts(ev, m):
        out = []
        for f in ev.residual_peaks_Hz[:3]:
            for w in (0.02, 0.2):
                out.append(np.array([0, 0, 0, math.log(f), math.log(0.03), math.log(w)]))
        return out

    def res_report(base, z):
        e = res_build(base, z).effects[-1]
        return dict(e.params)

    def res_pre(ev, m):
        if not ev.residual_peaks_Hz:
            return "no peak stands out in the residual spectrum within the excited band"
        return None

    cands.append(Candidate("resonance", 6, res_build, res_starts, res_report, res_pre))

    # time delay [s], by the square root so that 0 is reachable smoothly
    def delay_build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("time_delay", {"delay_s": float(z[3]) ** 2}))

    def delay_starts(ev, m):
        return [np.array([0, 0, 0, math.sqrt(max(d, 0.0))]) for d in ev.delay_guesses_s]

    cands.append(Candidate("time_delay", 4, delay_build, delay_starts,
                           lambda b, z: {"delay_s": float(z[3]) ** 2}, lambda ev, m: None))

    # actuator lag [s] (log)
    tau_min = 0.2e-3  # a lag much shorter than the sample time is invisible at the sample rate

    def lag_build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("actuator_lag", {"time_constant_s": tau_min + math.exp(z[3])}))

    cands.append(Candidate("actuator_lag", 4, lag_build,
                           lambda ev, m: [np.array([0, 0, 0, math.log(t)]) for t in (3e-4, 1.5e-3, 5e-3)],
                           lambda b, z: {"time_constant_s": tau_min + math.exp(z[3])}, lambda ev, m: None))

    # Coulomb friction [N], by the square root
    def fric_build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("coulomb_friction", {"force_N": float(z[3]) ** 2}))

    cands.append(Candidate("coulomb_friction", 4, fric_build,
                           lambda ev, m: [np.array([0, 0, 0, math.sqrt(max(ev.friction_guess_N, 1e-6))])],
                           lambda b, z: {"force_N": float(z[3]) ** 2}, lambda ev, m: None))

    # saturation [A] (log)
    def sat_build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("saturation", {"limit_A": math.exp(z[3])}))

    def sat_starts(ev, m):
        return [np.array([0, 0, 0, math.log(q * ev.max_current_A)]) for q in (0.5, 0.8)]

    def sat_pre(ev, m):
        if ev.max_current_A <= 0:
            return "the input never drives any current"
        return None

    cands.append(Candidate("saturation", 4, sat_build, sat_starts, lambda b, z: {"limit_A": math.exp(z[3])}, sat_pre))

    if not generic:
        # cubic stiffness: errorN of eq. 5.3 added to both directions, by the square root
        def cub_build(base, z):
            return _with_effect(_lin_build(base, z[:3]), Effect("cubic_stiffness", {"errorN": float(z[3]) ** 2}))

        def cub_pre(ev, m):
            if ev.max_abs_x < LINEAR_RANGE_M:
                return (f"cannot decide on cubic stiffness: the record stays within {ev.max_abs_x * 1e3:.3g} mm, inside the "
                        f"{LINEAR_RANGE_M * 1e3:g} mm where the cubic term of eq. 5.3 is negligible")
            return None

        cands.append(Candidate("cubic_stiffness", 4, cub_build,
                               lambda ev, m: [np.array([0, 0, 0, math.sqrt(max(ev.cubic_guess, 1e-3))])],
                               lambda b, z: {"errorN": float(z[3]) ** 2}, cub_pre))

    # asymmetric stiffness: k+ and k- (log, relative to the model's k); m and c refit, k replaced
    def asym_build(base, z):
        k = base.linear.stiffness_N_per_m
        m = _lin_build(base, np.array([z[0], z[1], 0.0]))
        return _with_effect(m, Effect("asymmetric_stiffness", {"stiffness_positive_N_per_m": k * math.exp(z[2]),
                                                               "stiffness_negative_N_per_m": k * math.exp(z[3])}))

    def asym_starts(ev, m):
        k = m.linear.stiffness_N_per_m
        kp, kn = ev.k_positive_guess or k, ev.k_negative_guess or k
        return [np.array([0, 0, math.log(max(kp, 1e-9) / k), math.log(max(kn, 1e-9) / k)]), np.zeros(4)]

    def asym_pre(ev, m):
        if ev.frac_positive < 0.1 or ev.frac_positive > 0.9:
            return "cannot decide on asymmetric stiffness: the record hardly moves in one of the directions"
        return None

    cands.append(Candidate("asymmetric_stiffness", 4, asym_build, asym_starts,
                           lambda b, z: dict(asym_build(b, z).effects[-1].params), asym_pre))
    return cands


CANDIDATE_NAMES = ("linear_mismatch", "resonance", "time_delay", "actuator_lag", "coulomb_friction", "saturation",
                   "cubic_stiffness", "asymmetric_stiffness")


# ---- evidence: where the gap lies ----------------------------------------------------------------


@dataclass
class Evidence:
    residual_peaks_Hz: list[float]
    delay_guesses_s: list[float]
    friction_guess_N: float
    cubic_guess: float
    k_positive_guess: float | None
    k_negative_guess: float | None
    max_current_A: float
    max_abs_x: float
    frac_positive: float
    excited_band_Hz: tuple[float, float]
    by_frequency: dict = field(default_factory=dict)
    by_position: dict = field(default_factory=dict)
    by_velocity: dict = field(default_factory=dict)
    by_time: dict = field(default_factory=dict)


def gather_evidence(model: StageModel, segs: list[Segment], yhat: list[np.ndarray]) -> Evidence:
    """Where the residual lies, and starting values for the candidates."""
    from scipy import signal

    from nanocal.flexure import elastic_force

    fs = segs[0].fs
    lin = model.linear
    gain = lin.gain_N_per_V
    # frequency: residual spectrum against the output spectrum (Welch), excited band of the input
    e_all = np.concatenate([s.y - yh for s, yh in zip(segs, yhat)])
    u_all = np.concatenate([s.u for s in segs])
    nper = int(min(max(256, e_all.size // 16), 8192))
    f, pe = signal.welch(e_all, fs, nperseg=min(nper, e_all.size))
    _, pu = signal.welch(u_all, fs, nperseg=min(nper, u_all.size))
    band = pu > 1e-3 * np.max(pu)
    f_lo = float(f[band][0]) if band.any() else 0.0
    f_hi = float(f[band][-1]) if band.any() else fs / 2
    sel = band & (f > 1.0)
    peaks = []
    if sel.sum() > 5:
        db = 10 * np.log10(np.where(sel, pe, np.nan) + 1e-300)
        db_s = np.where(sel, db, np.nanmin(db[sel]))
        idx, prop = signal.find_peaks(db_s, prominence=6.0)
        order = np.argsort(-prop["prominences"])
        peaks = [float(f[idx[i]]) for i in order[:5]]
    # delay: a grid of whole samples plus the half, refined by the fit
    delays = [0.5 / fs, 1.5 / fs, 3.0 / fs]
    # position / velocity: the residual force F - m a - c v - F_s(x) of the model from the data
    xs, vs, res_f = [], [], []
    for s in segs:
        T = 1.0 / s.fs
        v = np.gradient(s.y, T)
        a = np.gradient(v, T)
        if model.spring == "law":
            fsp = elastic_force(s.y, model.flexure, model.force_law)
        else:
            fsp = lin.stiffness_N_per_m * s.y
        r = gain * s.u - lin.mass_kg * a - lin.damping_Ns_per_m * v - fsp
        xs.append(s.y)
        vs.append(v)
        res_f.append(r)
    x = np.concatenate(xs)
    v = np.concatenate(vs)
    rf = np.concatenate(res_f)
    moving = np.abs(v) > 0.05 * np.max(np.abs(v)) if np.max(np.abs(v)) > 0 else np.zeros_like(v, bool)
    fric = float(np.median(rf[moving] * np.sign(v[moving]))) if moving.any() else 0.0
    fx = model.flexure
    g = fx.EI_Nm2 * x**3 / (fx.cubic_denominator_m5 + fx.cubic_x2_coefficient_m3 * x**2)
    cub = float(np.dot(rf, g) / np.dot(g, g)) if np.dot(g, g) > 0 else 0.0
    pos, neg = x > 0, x < 0
    k = lin.stiffness_N_per_m
    kp = k + float(np.dot(rf[pos], x[pos]) / np.dot(x[pos], x[pos])) if pos.sum() > 10 else None
    kn = k + float(np.dot(rf[neg], x[neg]) / np.dot(x[neg], x[neg])) if neg.sum() > 10 else None
    # binned figures for the report
    edges = np.quantile(x, np.linspace(0, 1, 11)) if x.size > 20 else np.array([x.min(), x.max()])
    centres, rms = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel_b = (x >= lo) & (x <= hi)
        if sel_b.any():
            centres.append(float(0.5 * (lo + hi)))
            rms.append(float(np.mean(rf[sel_b])))
    n_t = 10
    e_rms_t = [float(np.sqrt(np.mean(c**2))) for c in np.array_split(e_all, n_t)]
    return Evidence(
        residual_peaks_Hz=peaks, delay_guesses_s=delays, friction_guess_N=max(fric, 0.0), cubic_guess=max(cub, 0.0),
        k_positive_guess=kp, k_negative_guess=kn,
        max_current_A=float(np.max(np.abs(u_all)) * lin.amplifier_gain_A_per_V),
        max_abs_x=float(np.max(np.abs(x))), frac_positive=float(np.mean(x > 0)),
        excited_band_Hz=(f_lo, f_hi),
        by_frequency={"frequency_Hz": f, "residual_psd": pe, "peaks_Hz": peaks},
        by_position={"x_centres_m": centres, "mean_residual_force_N": rms},
        by_velocity={"mean_residual_force_positive_v_N": float(np.mean(rf[v > 0])) if (v > 0).any() else 0.0,
                     "mean_residual_force_negative_v_N": float(np.mean(rf[v < 0])) if (v < 0).any() else 0.0},
        by_time={"segment_rms_m": e_rms_t},
    )


# ---- fitting one candidate -----------------------------------------------------------------------


@dataclass
class CandidateFit:
    name: str
    params: dict
    uncertainty: dict
    rss_train: float
    rss_val: float
    n_train: int
    n_params: int
    bic: float
    fit_train: float
    fit_val: float
    model: StageModel
    statement: str | None = None


def _residuals(model: StageModel, segs: list[Segment], n_use: list[int], intersample: str) -> np.ndarray:
    """Training residuals over the first n_use samples of each segment."""
    return np.concatenate([s.y[:n] - simulate(model, s, n, intersample) for s, n in zip(segs, n_use)])


def _scores(model, segs, intersample):
    full = [simulate(model, s, None, intersample) for s in segs]
    rt = np.concatenate([s.y_train - f[: s.n_train] for s, f in zip(segs, full)])
    rv = np.concatenate([s.y_val - f[s.n_train:] for s, f in zip(segs, full)])
    yt = np.concatenate([s.y_train for s in segs])
    yv = np.concatenate([s.y_val for s in segs])
    ft = np.concatenate([f[: s.n_train] for s, f in zip(segs, full)])
    fv = np.concatenate([f[s.n_train:] for s, f in zip(segs, full)])
    return float(rt @ rt), float(rv @ rv), fit_percent(yt, ft), fit_percent(yv, fv), full


def fit_candidate(cand: Candidate, base: StageModel, ev: Evidence, segs: list[Segment], intersample: str, *,
                  screen_samples: int | None = None, z_start: np.ndarray | None = None,
                  max_nfev: int = 40) -> tuple[CandidateFit, np.ndarray] | None:
    """Fit the candidate with m, c, k by simulation error on the training part.

    screen_samples: use only the first samples of each segment's training part (screening);
    z_start: start there instead of the candidate's own starting points (refinement).
    Returns the fit and its internal parameters.
    """
    from scipy.optimize import least_squares

    n_use = [s.n_train if screen_samples is None else min(s.n_train, screen_samples) for s in segs]
    scale = float(np.std(np.concatenate([s.y[:n] for s, n in zip(segs, n_use)]))) or 1.0
    n_total = sum(n_use)

    def resid(z):
        try:
            m = cand.build(base, z)
        except (ValueError, InputError):
            return np.full(n_total, 1e3)
        r = _residuals(m, segs, n_use, intersample) / scale
        return np.where(np.isfinite(r), r, 1e3)

    best = None
    for z0 in ([z_start] if z_start is not None else cand.starts(ev, base)):
        try:
            sol = least_squares(resid, z0, method="trf", diff_step=1e-4, max_nfev=max_nfev, ftol=1e-7, xtol=1e-7)
        except (ValueError, FloatingPointError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        return None
    z = best.x
    model = cand.build(base, z)
    p = cand.n_params
    if screen_samples is not None:
        rss = 2 * best.cost * scale**2
        bic = n_total * math.log(max(rss, 1e-300) / n_total) + p * math.log(n_total)
        return CandidateFit(cand.name, cand.report(base, z), {}, rss, float("nan"), n_total, p, bic,
                            float("nan"), float("nan"), model), z
    rss_t, rss_v, ft, fv, _ = _scores(model, segs, intersample)
    bic = n_total * math.log(max(rss_t, 1e-300) / n_total) + p * math.log(n_total)
    # one standard deviation of each reported parameter from the Jacobian at the optimum
    unc = {}
    try:
        J = best.jac
        s2 = 2 * best.cost / max(n_total - p, 1)
        cov = np.linalg.pinv(J.T @ J) * s2
        rep0 = cand.report(base, z)
        for key in rep0:
            grad = np.zeros(p)
            for i in range(p):
                dz = np.zeros(p)
                dz[i] = 1e-6
                grad[i] = (cand.report(base, z + dz)[key] - rep0[key]) / 1e-6
            unc[key] = float(math.sqrt(max(grad @ cov @ grad, 0.0)))
    except (np.linalg.LinAlgError, ValueError):
        unc = {}
    return CandidateFit(cand.name, cand.report(base, z), unc, rss_t, rss_v, n_total, p, bic, ft, fv, model), z


SCREEN_SAMPLES = 8000  # per record, for ranking the candidates
N_REFINE = 2  # the best candidates refitted on the whole training part


# ---- the loop ----------------------------------------------------------------------------------


@dataclass
class Diagnosis:
    model_before: StageModel
    model_after: StageModel
    effects: list[dict]
    fit_before: float
    fit_after: float
    iterations: list[dict]
    evidence_before: Evidence
    evidence_after: Evidence
    undecidable: list[str]
    segments: list[Segment]
    yhat_before: list[np.ndarray]
    yhat_after: list[np.ndarray]


def run_diagnosis(records, model: StageModel, *, generic: bool = False, intersample: str = "zoh",
                  max_effects: int = 4, progress=None) -> Diagnosis:
    """Find the effects the model misses in the records (see the module docstring)."""
    segs = segments_from_records(records if isinstance(records, (list, tuple)) else [records])
    fs = segs[0].fs
    if any(abs(s.fs - fs) > 1e-9 * fs for s in segs):
        raise InputError("all records of one diagnosis must have the same sample rate")
    if abs(model.rig.sample_rate_Hz - fs) > 1e-9 * fs:
        model = model.with_rig(sample_rate_Hz=fs)
    undecidable: list[str] = []
    for s in segs:
        if np.ptp(s.u) == 0:
            raise InputError(f"{s.name}: the input is constant; nothing can be decided from a record that does not excite the stage")
        f_n = model.linear.natural_frequency_rad_s / (2 * math.pi)
        if s.u.size / fs < 5 / f_n:
            raise InputError(f"{s.name}: {s.u.size / fs:.3g} s is shorter than five periods of the {f_n:.3g} Hz mode; too short to diagnose")
    _, _, _, _, yhat0 = _scores(model, segs, intersample)
    y_all = np.concatenate([s.y for s in segs])
    fit0 = fit_percent(y_all, np.concatenate(yhat0))
    ev0 = gather_evidence(model, segs, yhat0)
    cands = _make_candidates(generic)
    current = model
    rss_t, rss_v, _, _, yhat = _scores(current, segs, intersample)
    n_train = sum(s.n_train for s in segs)
    bic_cur = n_train * math.log(max(rss_t, 1e-300) / n_train)
    effects: list[dict] = []
    iterations: list[dict] = []
    ev = ev0
    tried_statements = set()
    for it in range(max_effects):
        screened = []
        for cand in cands:
            if any(e["effect"] == cand.name for e in effects) and cand.name != "resonance":
                continue
            why = cand.precondition(ev, current)
            if why is not None:
                if why not in tried_statements:
                    undecidable.append(why)
                    tried_statements.add(why)
                continue
            got = fit_candidate(cand, current, ev, segs, intersample, screen_samples=SCREEN_SAMPLES)
            if progress is not None:
                progress()
            if got is not None:
                screened.append((got[0].bic, cand, got[1]))
        screened.sort(key=lambda t: t[0])
        fits = []
        for _, cand, z in screened[:N_REFINE]:
            got = fit_candidate(cand, current, ev, segs, intersample, z_start=z)
            if got is not None:
                fits.append(got[0])
        if not fits:
            iterations.append({"iteration": it + 1, "candidates": [], "chosen": None})
            break
        fits.sort(key=lambda c: c.bic)
        best = fits[0]
        val_gain = 1.0 - best.rss_val / rss_v if rss_v > 0 else 0.0
        accepted = (bic_cur - best.bic) > MIN_BIC_GAIN and val_gain > MIN_VALIDATION_GAIN
        iterations.append({
            "iteration": it + 1,
            "screened": [{"effect": c.name, "bic_screen": b, "params": c2} for b, c, c2 in
                         [(b, cd, cd.report(current, z)) for b, cd, z in screened]],
            "candidates": [{"effect": c.name, "bic": c.bic, "delta_bic": c.bic - bic_cur, "fit_train_percent": c.fit_train,
                            "fit_validation_percent": c.fit_val,
                            "validation_gain": 1.0 - c.rss_val / rss_v if rss_v > 0 else 0.0, "params": c.params,
                            "uncertainty": c.uncertainty}
                           for c in fits],
            "chosen": best.name if accepted else None,
        })
        if not accepted:
            break
        before_fit = fit_percent(y_all, np.concatenate(yhat))
        current = best.model
        rss_t, rss_v, _, _, yhat = _scores(current, segs, intersample)
        bic_cur = best.bic
        after_fit = fit_percent(y_all, np.concatenate(yhat))
        effects.append({"effect": best.name, "params": best.params, "uncertainty": best.uncertainty,
                        "fit_percent": {"before": before_fit, "after": after_fit},
                        "signature": _signature(best.name, ev)})
        ev = gather_evidence(current, segs, yhat)
    fit1 = fit_percent(y_all, np.concatenate(yhat))
    return Diagnosis(model, current, effects, fit0, fit1, iterations, ev0, ev, undecidable, segs, yhat0, yhat)


def _signature(name: str, ev: Evidence) -> str:
    if name == "resonance":
        return f"a peak in the residual spectrum near {', '.join(f'{f:.4g} Hz' for f in ev.residual_peaks_Hz[:2])}"
    if name == "coulomb_friction":
        return (f"the residual force follows the velocity's sign (mean {ev.by_velocity['mean_residual_force_positive_v_N']:+.3g} N "
                f"for v > 0, {ev.by_velocity['mean_residual_force_negative_v_N']:+.3g} N for v < 0)")
    if name == "cubic_stiffness":
        return "the residual force grows with the cube of the position (hardening beyond 0.2 mm)"
    if name == "asymmetric_stiffness":
        return "the residual force against position has different slopes for x > 0 and x < 0"
    if name == "saturation":
        return "the residual is largest where the command is largest"
    if name in ("time_delay", "actuator_lag"):
        return "a phase lag growing with frequency in the residual (the model leads the measurement)"
    return "a broadband residual that re-fitting m, c and k removes"
