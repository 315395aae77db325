"""Diagnosis: where do the model and the measurements disagree, which effect is missing, and how
much does adding it close the gap (the workflow the thesis did by hand in chapters 5 and 6).

1. The model is simulated with each record's measured input (ideal instruments: the record already
   holds the DAC's and the encoder's quantisation) and the gap is measured (fit %).
2. The gap is located: by frequency (residual spectrum), by position and direction (residual
   force against x), by velocity sign and by time. These figures are the evidence in the report
   and give each candidate its starting values.
3. Every effect of the vocabulary is fitted together with the linear parameters (m, c, k) by
   simulation error on the first 70 % of each record (the training part): screened on its first
   samples, the best refitted on the whole training part. The candidate with the lowest
   BIC = N ln(RSS/N) + p ln N wins if it also lowers the held-out last 30 %'s error enough. RSS is
   that of the innovations of an AR noise model fitted to the residual (the rig's noise enters at
   the input and is coloured by the stage; BIC on raw output errors would count fitted noise as
   evidence). The winner is added, every added effect and m, c, k are refitted together, and the
   loop repeats until no candidate helps: then `[]` means the remaining residual is what the data
   cannot tell from noise.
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

READY = True  # nanocal bench measures the diagnosis when it is ready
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
    own_from: int = 3  # z[own_from:] are the effect's own parameters (z[:3] scale m, c, k)


def _plant_stiffness(base: StageModel) -> float:
    """The small-signal stiffness the model's plant really has (the law's slope for spring = law)."""
    return base.law_small_signal_stiffness() if base.spring == "law" else base.linear.stiffness_N_per_m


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
    keep = [e for e in model.effects if e.name != effect.name or effect.name == "resonance"]
    return model.with_effects(keep + [effect])


def _make_candidates(generic: bool, ev: "Evidence | None" = None) -> list[Candidate]:
    cands: list[Candidate] = []
    peaks = list(ev.residual_peaks_Hz) if ev is not None else []

    def lin_only(base, z):
        return _lin_build(base, z[:3])

    cands.append(Candidate("linear_mismatch", 3, lin_only, lambda ev, m: [np.zeros(3)], _lin_report,
                           lambda ev, m: None))

    # resonance: frequency, damping ratio, weight (log)
    def res_build(base, z):
        m = _lin_build(base, z[:3])
        fs_nyq = base.rig.sample_rate_Hz / 2
        f = min(math.exp(min(z[3], 30.0)), 0.9 * fs_nyq)
        if peaks:  # the mode stays by the residual peak that pointed to it (within a factor 1.4)
            near = min(peaks, key=lambda pk: abs(math.log(f / pk)))
            f = min(max(f, near / 1.4), near * 1.4)
        return _with_effect(m, Effect("resonance", {"frequency_hz": f, "damping_ratio": min(math.exp(min(z[4], 30.0)), 5.0),
                                                   "weight": min(math.exp(min(z[5], 30.0)), 100.0)}))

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
    # a lag shorter than a fifth of the sample time looks, at the sample rate, like a pure delay of
    # the same length (which time_delay covers, fractions of a sample included); the bound also
    # keeps the RK4 substeps of a stiff current equation few
    def lag_tau(base, z):
        return 0.2 / base.rig.sample_rate_Hz + float(z[3]) ** 2

    def lag_build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("actuator_lag", {"time_constant_s": lag_tau(base, z)}))

    cands.append(Candidate("actuator_lag", 4, lag_build,
                           lambda ev, m: [np.array([0, 0, 0, math.sqrt(q / m.rig.sample_rate_Hz)]) for q in (0.5, 3.0)],
                           lambda b, z: {"time_constant_s": lag_tau(b, z)}, lambda ev, m: None))

    # Coulomb friction [N], by the square root
    def fric_build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("coulomb_friction", {"force_N": float(z[3]) ** 2}))

    cands.append(Candidate("coulomb_friction", 4, fric_build,
                           lambda ev, m: [np.array([0, 0, 0, math.sqrt(max(ev.friction_guess_N, 1e-6))])],
                           lambda b, z: {"force_N": float(z[3]) ** 2}, lambda ev, m: None))

    # saturation [A] (log)
    def sat_build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("saturation", {"limit_A": math.exp(_clamp_exp(z[3]))}))

    def sat_starts(ev, m):
        return [np.array([0, 0, 0, math.log(q * ev.max_current_A)]) for q in (0.5, 0.8)]

    def sat_pre(ev, m):
        if ev.max_current_A <= 0:
            return "the input never drives any current"
        return None

    cands.append(Candidate("saturation", 4, sat_build, sat_starts, lambda b, z: {"limit_A": math.exp(_clamp_exp(z[3]))}, sat_pre))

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
        return _with_effect(m, Effect("asymmetric_stiffness", {"stiffness_positive_N_per_m": k * math.exp(_clamp(z[2])),
                                                               "stiffness_negative_N_per_m": k * math.exp(_clamp(z[3]))}))

    def asym_starts(ev, m):
        k = m.linear.stiffness_N_per_m
        kp, kn = ev.k_positive_guess or k, ev.k_negative_guess or k
        return [np.array([0, 0, math.log(max(kp, 1e-9) / k), math.log(max(kn, 1e-9) / k)]), np.zeros(4)]

    def asym_pre(ev, m):
        if ev.frac_positive < 0.1 or ev.frac_positive > 0.9:
            return "cannot decide on asymmetric stiffness: the record hardly moves in one of the directions"
        return None

    cands.append(Candidate("asymmetric_stiffness", 4, asym_build, asym_starts,
                           lambda b, z: dict(asym_build(b, z).effects[-1].params), asym_pre, own_from=2))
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

    fs = segs[0].fs
    lin = model.linear
    # frequency: residual spectrum against the output spectrum (Welch), excited band of the input
    e_all = np.concatenate([s.y - yh for s, yh in zip(segs, yhat)])
    u_all = np.concatenate([s.u for s in segs])
    nper = int(min(max(256, e_all.size // 16), 8192))
    f, pe = signal.welch(e_all, fs, nperseg=min(nper, e_all.size))
    _, pu = signal.welch(u_all, fs, nperseg=min(nper, u_all.size))
    # excited band: where the input's spectrum is within 30 dB of its typical level (a strong slow
    # sine must not hide the broadband part)
    ref = np.quantile(pu[f > 1.0], 0.75) if (f > 1.0).any() else np.max(pu)
    band = pu > 1e-3 * ref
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
    # position / velocity: the force the residual stands for, -(m e'' + c e' + k e) with e = y - yhat
    # (the model's own dynamics applied to the output error: the force missing from the model,
    # to first order), binned by the measured position and the velocity's sign
    k_small = _plant_stiffness(model)
    xs, vs, res_f = [], [], []
    for s, yh in zip(segs, yhat):
        T = 1.0 / s.fs
        e = s.y - yh
        ve = np.gradient(e, T)
        ae = np.gradient(ve, T)
        # m y'' + c y' + F_s(y) + F_extra = F for the truth, the same without F_extra for the model:
        # m e'' + c e' + k e = -F_extra to first order; r is F_extra (spring excess, friction, ...)
        r = -(lin.mass_kg * ae + lin.damping_Ns_per_m * ve + k_small * e)
        xs.append(s.y)
        vs.append(np.gradient(s.y, T))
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
    k = k_small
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


AR_ORDER = 24  # the noise model: residuals are whitened by an AR fit of this order before the BIC


def whitened_rss(e: np.ndarray, order: int = AR_ORDER) -> tuple[float, int]:
    """Sum of squares of the one-step prediction errors of an AR(order) fit to the residual e.

    The rig's noise enters at the amplifier input, so the output-error residual of a right model is
    coloured (shaped by the plant's resonance). BIC on the raw residual then mistakes fitted noise
    for evidence; on the innovations of an AR noise model (a prediction-error criterion) it does not.
    Returns (innovation sum of squares, number of innovations).
    """
    e = np.asarray(e, dtype=float)
    n = e.size
    if n <= 4 * order:
        return float(e @ e), n
    from numpy.lib.stride_tricks import sliding_window_view

    lags = sliding_window_view(e[:-1], order)[:, ::-1]  # row t: e[t+order-1], ..., e[t]
    target = e[order:]
    coef, *_ = np.linalg.lstsq(lags, target, rcond=None)
    w = target - lags @ coef
    return float(w @ w), int(target.size)


def _bic(e: np.ndarray, p: int) -> float:
    rss, n = whitened_rss(e)
    return n * math.log(max(rss, 1e-300) / n) + p * math.log(n)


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
    return float(rt @ rt), float(rv @ rv), fit_percent(yt, ft), fit_percent(yv, fv), full, rt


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
        except (ValueError, InputError, OverflowError):
            return np.full(n_total, 1e3)
        r = _residuals(m, segs, n_use, intersample) / scale
        return np.where(np.isfinite(r), r, 1e3)

    best = None
    best_r = None
    for z0 in ([z_start] if z_start is not None else cand.starts(ev, base)):
        try:
            sol = least_squares(resid, z0, method="trf", diff_step=1e-4, max_nfev=max_nfev, ftol=1e-7, xtol=1e-7)
        except (ValueError, FloatingPointError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
            best_r = sol.fun * scale
    if best is None:
        return None
    z = best.x
    model = cand.build(base, z)
    p = cand.n_params
    if screen_samples is not None:
        rss = 2 * best.cost * scale**2
        bic = _bic(best_r, p)
        return CandidateFit(cand.name, cand.report(base, z), {}, rss, float("nan"), n_total, p, bic,
                            float("nan"), float("nan"), model), z
    rss_t, rss_v, ft, fv, _, rt = _scores(model, segs, intersample)
    bic = _bic(rt, p)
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
CLEAR_SCREEN_MARGIN = 200.0  # screening BIC lead beyond which the runner-up is not refitted
MIN_SAMPLES = 2000
SCREEN_NFEV = 20  # function evaluations per starting point when screening (a ranking, not the answer)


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
                     math.log(_plant_stiffness(cur) / _plant_stiffness(orig))])


class _Composite:
    """The model with every accepted effect, as one function of one parameter vector
    w = [free linear log-scales] + [each effect's own parameters], for the joint refit."""

    def __init__(self, orig: StageModel, accepted: list[_Accepted]):
        self.orig = orig
        self.accepted = accepted
        # an effect that sets the stiffness itself (asymmetric) leaves the common k-scale free of meaning
        self.lin_free = [0, 1] if any(a.cand.own_from < 3 for a in accepted) else [0, 1, 2]
        self.sizes = [a.cand.n_params - a.cand.own_from for a in accepted]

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
            if a.cand.own_from < 3:  # asymmetric: relative to the model's k, now the original one
                k0 = self.orig.linear.stiffness_N_per_m
                e = current.effect("asymmetric_stiffness")
                z = np.array([math.log(e.params["stiffness_positive_N_per_m"] / k0),
                              math.log(e.params["stiffness_negative_N_per_m"] / k0)])
            own.append(z)
        return np.concatenate([zl] + own)

    def reported(self, model: StageModel) -> list[dict]:
        """Each accepted effect's parameters as the model holds them (in acceptance order)."""
        out, seen = [], {}
        for a in self.accepted:
            if a.cand.name == "linear_mismatch":
                out.append({"mass_kg": model.linear.mass_kg, "damping_Ns_per_m": model.linear.damping_Ns_per_m,
                            "stiffness_N_per_m": _plant_stiffness(model)})
                continue
            same = [e for e in model.effects if e.name == a.cand.name]
            j = seen.get(a.cand.name, 0)
            seen[a.cand.name] = j + 1
            # resonances were appended in order after the ones the model had before the diagnosis
            n_before = sum(1 for e in self.orig.effects if e.name == a.cand.name)
            out.append(dict(same[n_before + j].params if a.cand.name == "resonance" else same[-1].params))
        return out


def _joint_refit(orig: StageModel, accepted: list[_Accepted], current: StageModel, segs: list[Segment],
                 intersample: str, max_nfev: int = 60):
    """Refit the linear part and every accepted effect together (an effect fitted before the next one
    was found has absorbed part of it). Returns (model, params per effect, uncertainty per effect)."""
    from scipy.optimize import least_squares

    comp = _Composite(orig, accepted)
    n_use = [s.n_train for s in segs]
    scale = float(np.std(np.concatenate([s.y_train for s in segs]))) or 1.0
    n_total = sum(n_use)

    def resid(w):
        try:
            m = comp.build(w)
        except (ValueError, InputError, OverflowError):
            return np.full(n_total, 1e3)
        r = _residuals(m, segs, n_use, intersample) / scale
        return np.where(np.isfinite(r), r, 1e3)

    w0 = comp.start(current)
    sol = least_squares(resid, w0, method="trf", diff_step=1e-4, max_nfev=max_nfev, ftol=1e-8, xtol=1e-8)
    r_cur = _residuals(current, segs, n_use, intersample) / scale
    if not np.all(np.isfinite(r_cur)) or sol.cost <= 0.5 * float(r_cur @ r_cur):
        w = sol.x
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
    unc = _uncertainty(sol.jac, sol.cost, n_total, lambda ww: comp.reported(comp.build(ww)), sol.x)
    return model, params, unc


def _uncertainty(J: np.ndarray, cost: float, n: int, report, w: np.ndarray) -> list[dict]:
    """One standard deviation of every reported parameter, from the Jacobian at the optimum
    (white-residual formula; the residual here is the scaled one the fit used)."""
    p = w.size
    try:
        s2 = 2 * cost / max(n - p, 1)
        cov = np.linalg.pinv(J.T @ J) * s2
        base = report(w)
        grads = []
        for i in range(p):
            dw = np.zeros(p)
            dw[i] = 1e-6
            grads.append(report(w + dw))
        out = []
        for k, eff in enumerate(base):
            d = {}
            for key, val in eff.items():
                g = np.array([(grads[i][k][key] - val) / 1e-6 for i in range(p)])
                d[key] = float(math.sqrt(max(g @ cov @ g, 0.0)))
            out.append(d)
        return out
    except (np.linalg.LinAlgError, ValueError, KeyError, IndexError):
        return [{} for _ in report(w)]


def run_diagnosis(records, model: StageModel, *, generic: bool = False, intersample: str = "zoh",
                  max_effects: int = 4, progress=None) -> Diagnosis:
    """Find the effects the model misses in the records (see the module docstring).

    progress: called with a short text after each candidate fit (for a progress bar).
    """
    segs = segments_from_records(records if isinstance(records, (list, tuple)) else [records])
    fs = segs[0].fs
    if any(abs(s.fs - fs) > 1e-9 * fs for s in segs):
        rates = ", ".join(f"{s.name}: {s.fs:.6g} Hz" for s in segs)
        raise InputError(f"all records of one diagnosis must have the same sample rate ({rates})")
    if abs(model.rig.sample_rate_Hz - fs) > 1e-9 * fs:
        try:
            model = model.with_rig(sample_rate_Hz=fs)
        except ValueError as exc:
            raise InputError(f"--model (sampled at {model.rig.sample_rate_Hz:.6g} Hz) does not fit {segs[0].name} at "
                             f"{fs:.6g} Hz: {exc}") from None
    undecidable: list[str] = []
    for s in segs:
        check_record(s, model, generic)
    if generic:
        undecidable.append("cubic_stiffness is the CBPM flexure's term of eq. 5.3; it is not tested on a --generic record")
    _, _, _, _, yhat0, _ = _scores(model, segs, intersample)
    y_all = np.concatenate([s.y for s in segs])
    fit0 = fit_percent(y_all, np.concatenate(yhat0))
    ev0 = gather_evidence(model, segs, yhat0)
    current = model
    rss_t, rss_v, _, _, yhat, rt = _scores(current, segs, intersample)
    bic_cur = _bic(rt, 0)
    p_cur = 0  # parameters of the current model (m, c, k and the added effects' own), for its BIC
    p_prev = 0  # the added effects' own parameters: a candidate's BIC counts m, c, k and its own already
    accepted: list[_Accepted] = []
    params: list[dict] = []
    unc: list[dict] = []
    iterations: list[dict] = []
    ev = ev0
    tried_statements = set()
    for it in range(max_effects):
        cands = _make_candidates(generic, ev)
        screened = []
        for cand in cands:
            if any(a.cand.name == cand.name for a in accepted) and cand.name != "resonance":
                continue
            why = cand.precondition(ev, current)
            if why is not None:
                if why not in tried_statements:
                    undecidable.append(why)
                    tried_statements.add(why)
                continue
            got = fit_candidate(cand, current, ev, segs, intersample, screen_samples=SCREEN_SAMPLES,
                                max_nfev=SCREEN_NFEV)
            if progress is not None:
                progress(f"screened {cand.name}")
            if got is not None:
                screened.append((got[0].bic, cand, got[1]))
        screened.sort(key=lambda t: t[0])
        fits = []
        # refit the best on the whole training part; the runner-up too unless screening left no doubt
        n_ref = N_REFINE if len(screened) < 2 or screened[1][0] - screened[0][0] < CLEAR_SCREEN_MARGIN else 1
        refit = screened[:n_ref]
        # re-fitting m, c, k alone is the simplest explanation: always a contender (every other
        # candidate nests it, so it decides when an effect's own parameters add nothing)
        refit += [t for t in screened[n_ref:] if t[1].name == "linear_mismatch"]
        for _, cand, z in refit:
            got = fit_candidate(cand, current, ev, segs, intersample, z_start=z)
            if progress is not None:
                progress(f"refitted {cand.name}")
            if got is not None:
                fits.append((got[0], cand, got[1]))
        if not fits:
            iterations.append({"iteration": it + 1, "candidates": [], "chosen": None})
            break
        fits.sort(key=lambda t: t[0].bic)
        best, best_cand, best_z = fits[0]
        simplest = [t for t in fits if t[1].name == "linear_mismatch"]
        if simplest and best_cand.name != "linear_mismatch" and simplest[0][0].bic - best.bic < MIN_BIC_GAIN:
            best, best_cand, best_z = simplest[0]  # not significantly worse, and fewer parameters
        # the BIC of the current model carries its own parameters: compare like with like
        delta_bic = best.bic + p_prev * math.log(best.n_train) - bic_cur
        val_gain = 1.0 - best.rss_val / rss_v if rss_v > 0 else 0.0
        accepted_now = -delta_bic > MIN_BIC_GAIN and val_gain > MIN_VALIDATION_GAIN
        iterations.append({
            "iteration": it + 1,
            "screened": [{"effect": cd.name, "bic_screen": b, "params": cd.report(current, z)} for b, cd, z in screened],
            "candidates": [{"effect": c.name, "delta_bic": c.bic + p_prev * math.log(c.n_train) - bic_cur,
                            "fit_train_percent": c.fit_train, "fit_validation_percent": c.fit_val,
                            "validation_gain": 1.0 - c.rss_val / rss_v if rss_v > 0 else 0.0, "params": c.params}
                           for c, _, _ in fits],
            "chosen": best.name if accepted_now else None,
        })
        if not accepted_now:
            break
        before_fit = fit_percent(y_all, np.concatenate(yhat))
        accepted.append(_Accepted(best_cand, np.asarray(best_z[best_cand.own_from:], dtype=float),
                                  _signature(best.name, ev, best.params), before_fit, float("nan")))
        current, params, unc = _joint_refit(model, accepted, best.model, segs, intersample)
        if progress is not None:
            progress("joint refit")
        rss_t, rss_v, _, _, yhat, rt = _scores(current, segs, intersample)
        comp = _Composite(model, accepted)
        p_prev = sum(comp.sizes)
        p_cur = len(comp.lin_free) + p_prev
        bic_cur = _bic(rt, p_cur)
        accepted[-1].fit_after = fit_percent(y_all, np.concatenate(yhat))
        iterations[-1]["after_joint_refit"] = {"fit_percent": accepted[-1].fit_after, "params": params}
        ev = gather_evidence(current, segs, yhat)
    effects = [{"effect": a.cand.name, "params": pr, "uncertainty": un,
                "fit_percent": {"before": a.fit_before, "after": a.fit_after}, "signature": a.signature}
               for a, pr, un in zip(accepted, params, unc)]
    fit1 = fit_percent(y_all, np.concatenate(yhat))
    return Diagnosis(model, current, effects, fit0, fit1, iterations, ev0, ev, undecidable, segs, yhat0, yhat)


WEAK_COUNTS = 20  # a record whose position moves less than this many encoder counts rms is too weak


def check_record(s: Segment, model: StageModel, generic: bool = False) -> None:
    """Refuse records from which nothing can be decided."""
    fs = s.fs
    if np.ptp(s.u) == 0:
        raise InputError(f"{s.name}: the input is constant; nothing can be decided from a record that does not excite the stage")
    if not generic and np.std(s.y) < WEAK_COUNTS * model.rig.encoder_resolution_m:
        raise InputError(f"{s.name}: too weakly excited to diagnose: position_m moves {np.std(s.y) * 1e9:.3g} nm rms, under "
                         f"{WEAK_COUNTS} encoder counts; nothing can be told from quantisation noise (drive it harder)")
    f_n = model.linear.natural_frequency_rad_s / (2 * math.pi)
    if s.u.size / fs < 5 / f_n or s.u.size < MIN_SAMPLES:
        raise InputError(f"{s.name}: {s.u.size} samples ({s.u.size / fs:.3g} s) is too short to diagnose: at least "
                         f"{MIN_SAMPLES} samples and five periods of the {f_n:.3g} Hz mode are needed")


def _signature(name: str, ev: Evidence, params: dict) -> str:
    if name == "resonance":
        f = params["frequency_hz"]
        near = min(ev.residual_peaks_Hz, key=lambda pk: abs(pk - f)) if ev.residual_peaks_Hz else f
        return f"a peak in the residual spectrum near {near:.4g} Hz (the mode was fitted at {f:.4g} Hz)"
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


# ---- the command -------------------------------------------------------------------------------


def diagnose_command(*, files: list, out, generic: bool, intersample: str, mat_columns: str | None,
                     model_file, max_effects: int, report_dir, argv: list[str], show_progress: bool = True) -> dict:
    """`nanocal diagnose`: read the records, run the diagnosis, write the model file and the report.

    show_progress: a progress bar on stderr (off inside `nanocal calibrate`, which has its own).
    """
    from pathlib import Path

    from nanocal.pipeline import _model_input, _progress_console, read_records
    from nanocal.runs import Run

    intersample = str(getattr(intersample, "value", intersample))
    if intersample not in ("zoh", "foh"):
        raise InputError(f"--intersample must be zoh or foh, got {intersample!r}")
    if not isinstance(max_effects, int) or max_effects < 1 or max_effects > 8:
        raise InputError(f"--max-effects must be a whole number from 1 to 8, got {max_effects!r}")
    if out is not None and Path(out).exists():
        raise InputError(f"--out {out}: already exists; nanocal never overwrites files — choose another name")
    model, inputs = _model_input(model_file)
    if not files:
        raise InputError("give at least one measured record (time_s, voltage_V, position_m)")
    records = read_records([Path(f) for f in files], "auto", generic=generic, mat_columns=mat_columns)
    run = Run("diagnose", argv, report_dir=report_dir, model=model, model_file=model_file,
              inputs=[Path(f) for f in files] + inputs,
              options=dict(files=[str(f) for f in files], generic=generic, intersample=intersample,
                           max_effects=max_effects, out=None if out is None else str(out)),
              outputs=[("--out", out)])
    with run:
        if show_progress:
            from rich.progress import Progress

            with Progress(transient=True, console=_progress_console()) as prog:
                task = prog.add_task("diagnose", total=None)
                d = run_diagnosis(records, model, generic=generic, intersample=intersample, max_effects=max_effects,
                                  progress=lambda text: prog.update(task, description=f"diagnose: {text}", advance=1))
        else:
            d = run_diagnosis(records, model, generic=generic, intersample=intersample, max_effects=max_effects)
        if out is not None and not Path(out).exists():
            d.model_after.save(out)
            run.add_output(out, "diagnosed stage model")
            model_path = Path(out)
        else:
            if out is not None:  # it appeared during the run: keep the work, say where the model is
                run.add_warning(f"--out {out}: appeared during the run and was not overwritten; the diagnosed model "
                                "is diagnosed_model.toml in the report folder")
            d.model_after.save(run.path_for("diagnosed_model.toml"))
            run.add_output(run.path_for("diagnosed_model.toml"), "diagnosed stage model")
            model_path = run.final_path_for("diagnosed_model.toml")
        results = diagnosis_results(d)
        results["model_file"] = str(model_path)
        _tables(run, d, results)
        diagnosis_figures(run, d, generic)
        run.results = results
        folder = run.finish()
    return dict(results, report=str(folder), warnings=list(run.warnings))


def diagnosis_results(d: Diagnosis) -> dict:
    return {
        "effects": [{"effect": e["effect"], "params": e["params"], "uncertainty": e["uncertainty"],
                     "fit_percent": e["fit_percent"], "signature": e["signature"]} for e in d.effects],
        "fit_percent": {"before": d.fit_before, "after": d.fit_after},
        "iterations": [dict(it) for it in d.iterations],
        "undecidable": list(d.undecidable),
        "evidence": {
            "residual_peaks_Hz": d.evidence_before.residual_peaks_Hz,
            "excited_band_Hz": list(d.evidence_before.excited_band_Hz),
            "max_abs_position_m": d.evidence_before.max_abs_x,
            "residual_force_by_velocity_sign_N": d.evidence_before.by_velocity,
            "residual_rms_by_time_m": d.evidence_before.by_time["segment_rms_m"],
        },
        "records": [{"name": s.name, "n_samples": int(s.y.size), "n_train": s.n_train} for s in d.segments],
        "criterion": {"bic": "N ln(innovation RSS / N) + p ln N, residuals whitened by an AR(%d) noise model" % AR_ORDER,
                      "min_bic_gain": MIN_BIC_GAIN, "min_validation_gain": MIN_VALIDATION_GAIN,
                      "train_fraction": TRAIN_FRACTION},
    }


def _tables(run, d: Diagnosis, r: dict) -> None:
    rows = []
    for e in d.effects:
        for k, v in e["params"].items():
            rows.append([e["effect"], k, v, e["uncertainty"].get(k, float("nan")), e["fit_percent"]["before"],
                         e["fit_percent"]["after"]])
    if rows:
        run.add_table("Effects added (in the order found)", ["effect", "parameter [SI]", "estimate", "standard deviation",
                                                             "fit before [%]", "fit after [%]"], rows,
                      note="all parameters refitted together with m, c, k after each addition; standard deviations "
                           "from the Jacobian with white residuals (a lower bound when the noise is coloured)")
    else:
        run.add_text("Effects added", "none: no candidate explains the gap better than noise (by BIC on whitened "
                                      "residuals, confirmed on the held-out part) — the model explains the data.")
    for e in d.effects:
        run.add_text(f"Why {e['effect']}", e["signature"])
    run.add_table("Fit (MATLAB compare, all records)", ["", "fit [%]"],
                  [["model as given", d.fit_before], ["diagnosed model", d.fit_after]])
    for it in d.iterations:
        cand_rows = [[c["effect"], c["delta_bic"], c["fit_train_percent"], c["fit_validation_percent"],
                      c["validation_gain"]] for c in it.get("candidates", [])]
        scr = ", ".join(f"{s['effect']} ({s['bic_screen']:.0f})" for s in it.get("screened", []))
        run.add_table(f"Iteration {it['iteration']}: chosen {it['chosen'] or 'none'}",
                      ["candidate (refitted)", "ΔBIC", "fit training [%]", "fit validation [%]", "validation gain"],
                      cand_rows, note=f"screening BIC on the first {SCREEN_SAMPLES} samples: {scr}")
    if d.undecidable:
        run.add_text("What these records cannot decide", " ".join(f"- {u}" for u in d.undecidable))


def diagnosis_figures(run, d: Diagnosis, generic: bool) -> None:
    from scipy import signal

    from nanocal.runs import new_figure

    ys, yunit = (1.0, "record units") if generic else (1e6, "µm")
    s0 = d.segments[0]
    t = np.arange(s0.y.size) / s0.fs
    yb, ya = d.yhat_before[0], d.yhat_after[0]
    fig, axes = new_figure(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(t, s0.y * ys, "b-", lw=0.6, label="measured")
    axes[0].plot(t, yb * ys, "r--", lw=0.6, label="model as given")
    axes[0].plot(t, ya * ys, "g:", lw=0.8, label="diagnosed model")
    axes[0].set_ylabel(f"position_m [{yunit}]")
    axes[0].legend(fontsize=8)
    axes[1].plot(t, (s0.y - yb) * ys, "r-", lw=0.5)
    axes[1].set_ylabel(f"residual before [{yunit}]")
    axes[2].plot(t, (s0.y - ya) * ys, "g-", lw=0.5)
    axes[2].set_ylabel(f"residual after [{yunit}]")
    axes[2].set_xlabel("time_s [s]")
    for ax in axes:
        ax.axvline(s0.n_train / s0.fs, color="k", lw=0.5, ls=":")
    run.add_figure(fig, "measured_vs_simulated", "Measured and simulated, before and after",
                   f"{s0.name}: the dotted line separates the training part (first {TRAIN_FRACTION:.0%}) from the "
                   f"held-out part. Fit {d.fit_before:.3f} % before, {d.fit_after:.3f} % after.")
    # by frequency: the measured FRF against the model's (the same H1 estimate of the simulated output)
    from nanocal.frequency import h1_estimate

    meas = h1_estimate(s0.u, s0.y, s0.fs)
    band = (meas.frequency_Hz > 1.0) & (meas.coherence > 0.8)
    if band.sum() > 3:
        fig, axes = new_figure(2, 1, figsize=(8, 6), sharex=True)
        f = meas.frequency_Hz[band]
        for resp, style, label in ((meas.response, "k-", "measured"),
                                   (h1_estimate(s0.u, yb, s0.fs).response, "r--", "model as given"),
                                   (h1_estimate(s0.u, ya, s0.fs).response, "g:", "diagnosed model")):
            axes[0].loglog(f, np.abs(resp[band]), style, lw=0.9, label=label)
            axes[1].semilogx(f, np.degrees(np.unwrap(np.angle(resp[band]))), style, lw=0.9)
        axes[0].set_ylabel("|Y/U| [record units]" if generic else "|X/V| [m/V]")
        axes[1].set_ylabel("phase [deg]")
        axes[1].set_xlabel("frequency [Hz]")
        axes[0].legend(fontsize=8)
        run.add_figure(fig, "frf", "Measured FRF against the model's, before and after",
                       f"{s0.name}: H1 estimates of voltage_V -> position_m, measured and simulated with the same input "
                       "(coherence above 0.8 shown).")
    fig, ax = new_figure(1, 1, figsize=(8, 4))
    eb = np.concatenate([s.y - yh for s, yh in zip(d.segments, d.yhat_before)])
    ea = np.concatenate([s.y - yh for s, yh in zip(d.segments, d.yhat_after)])
    nper = int(min(max(256, eb.size // 16), 8192))
    f, pb = signal.welch(eb * ys, s0.fs, nperseg=min(nper, eb.size))
    _, pa = signal.welch(ea * ys, s0.fs, nperseg=min(nper, ea.size))
    ax.semilogy(f, pb, "r-", lw=0.7, label="before")
    ax.semilogy(f, pa, "g-", lw=0.7, label="after")
    for pk in d.evidence_before.residual_peaks_Hz:
        ax.axvline(pk, color="r", lw=0.4, ls=":")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"residual PSD [{yunit}²/Hz]")
    ax.legend(fontsize=8)
    run.add_figure(fig, "residual_spectrum", "Residual spectrum before and after",
                   "Welch estimate; dotted lines: the peaks that pointed to resonance candidates.")
    fig, axes = new_figure(1, 2, figsize=(9, 4))
    for ev, colour, label in ((d.evidence_before, "r", "before"), (d.evidence_after, "g", "after")):
        bp = ev.by_position
        axes[0].plot(np.array(bp["x_centres_m"]) * (1.0 if generic else 1e3), bp["mean_residual_force_N"], colour + "o-",
                     ms=3, lw=0.8, label=label)
        bv = ev.by_velocity
        axes[1].bar([0 if label == "before" else 0.35, 1 if label == "before" else 1.35],
                    [bv["mean_residual_force_negative_v_N"], bv["mean_residual_force_positive_v_N"]], width=0.3,
                    color=colour, label=label)
    axes[0].set_xlabel("position [record units]" if generic else "position [mm]")
    axes[0].set_ylabel("mean residual force [N]")
    axes[0].legend(fontsize=8)
    axes[1].set_xticks([0.17, 1.17], ["v < 0", "v > 0"])
    axes[1].set_ylabel("mean residual force [N]")
    axes[1].legend(fontsize=8)
    run.add_figure(fig, "residual_vs_position_velocity", "Residual force against position and velocity sign",
                   "The force the residual stands for, −(m e'' + c e' + k e) with e = measured − simulated and the "
                   "model's m, c and small-signal k (numerical derivatives): the force the model misses, to first "
                   "order. Mean in ten position bins and by the velocity's sign: a slope means a stiffness error, "
                   "a cubic shape hardening, different slopes either side asymmetry, a step between v < 0 and "
                   "v > 0 friction; flat and zero when the model explains the data.")


def render_diagnose(console, r: dict) -> None:
    if not r["effects"]:
        console.print("effects: [] (no candidate explains the gap better than noise)")
    for e in r["effects"]:
        ps = ", ".join(f"{k} = {v:.6g} ± {e['uncertainty'].get(k, float('nan')):.2g}" for k, v in e["params"].items())
        console.print(f"{e['effect']}: {ps}   (fit {e['fit_percent']['before']:.3f} % -> {e['fit_percent']['after']:.3f} %)")
    fp = r["fit_percent"]
    console.print(f"fit: {fp['before']:.3f} % -> {fp['after']:.3f} %")
    for u in r.get("undecidable", []):
        console.print(f"cannot decide: {u}")
    for w in r.get("warnings", []):
        console.print(f"[yellow]warning:[/yellow] {w}")
    console.print(f"model file: {r['model_file']}")
    console.print(f"report: {r['report']}")
