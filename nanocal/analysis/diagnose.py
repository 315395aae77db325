"""Diagnosis: where do the model and the measurements disagree, which effect is missing, and how
much does adding it close the gap (the workflow the thesis did by hand in chapters 5 and 6).

1. The model is simulated with each record's measured input (ideal instruments: the record already
   holds the DAC's and the encoder's quantisation) and the gap is measured (fit %).
2. The gap is located: by frequency (residual spectrum), by position and direction (residual
   force against x), by velocity sign and by time. These figures are the evidence in the report
   and give each candidate its starting values.
3. Each record is cut into ten blocks; blocks 3, 6 and 9 are held out (30 %, spread over the
   record, so that the held-out part sees the small and the large motion alike). Every effect of
   the vocabulary is fitted together with the linear parameters (m, c, k) by simulation error on the
   training blocks: first screened on short windows spread over the whole training part (each
   simulated from a state estimated from the data), then the best refitted on all the training
   samples, each record simulated from rest over its whole length (a record that does not start at rest,
   by the test of nanocal.analysis.metrics.rest_test with the model as given, from an initial state
   estimated for each model, as MATLAB's compare does: fit % before and after, every candidate).
4. One noise model for all candidates of an iteration: an AR model of the residual of the best
   refitted candidate. Every candidate and the current model are judged with that same filter
   (prediction-error criterion): BIC = N ln(innovation RSS / N) + p ln N on the training blocks and
   the log-likelihood gain on the held-out blocks. An effect is accepted when it lowers the BIC by
   more than MIN_BIC_GAIN, raises the held-out log-likelihood by more than MIN_HELD_OUT_GAIN, its
   own parameter lies beyond SIGNIFICANCE standard deviations of zero (the sandwich covariance of
   the output-error estimate under that noise model; e.g. k+ - k- for asymmetry, a mode's weight),
   and it raises the held-out fit by at least MIN_FIT_GAIN points (a size that matters).
5. The winner is added, every added effect and m, c, k are refitted together, and the loop repeats
   until no candidate passes: then `[]` means the remaining residual is what the data cannot tell
   from noise.
`linear_mismatch` is the answer when re-fitting m, c and k alone closes the gap; it updates the
model's linear part (it is not stored as an effect, since the model then is right).

``diagnose(records, model)`` runs it and returns a :class:`DiagnoseResult` (``.effects``, ``.model``,
``.fit_percent``, ``.to_dict()``, ``.figures()``). Each effect of the vocabulary is tested by its entry
in ``CANDIDATES`` (section "candidates"): a new effect goes into ``nanocal.effects.CATALOGUE``, its
physics into ``nanocal.sim.plant``'s compile step, and its candidate there.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from nanocal.analysis.metrics import fit_percent  # noqa: F401  (one fit %, re-exported for the diagnosis's users)
from nanocal.effects import CATALOGUE, EFFECT_NAMES
from nanocal.errors import InputError
from nanocal.model import Effect, StageModel
from nanocal.plotting import FigureItem, new_figure
from nanocal.progress import Progress, notify, part
from nanocal.sim.discretise import INTERSAMPLE

__all__ = ["DiagnoseResult", "diagnose", "check_options", "check_record", "responds", "model_fit_percent",
           "fit_percent", "simulate", "Segment", "segments_from_records", "held_out_mask", "runs_of", "NoiseModel",
           "sandwich_covariance", "Evidence", "gather_evidence", "Candidate", "CandidateFit", "missing_candidates",
           "CANDIDATES", "LINEAR", "HELD_OUT_BLOCKS", "N_BLOCKS", "TRAIN_FRACTION", "READY", "term_candidates",
           "remaining", "equation_error_base"]

READY = True  # nanocal bench measures the diagnosis when it is ready
N_BLOCKS = 10
HELD_OUT_BLOCKS = (2, 5, 8)  # 0-based: the 3rd, 6th and 9th tenth of each record
TRAIN_FRACTION = 1.0 - len(HELD_OUT_BLOCKS) / N_BLOCKS
MIN_BIC_GAIN = 10.0  # strong evidence on the BIC scale (training blocks)
MIN_HELD_OUT_GAIN = 10.0  # log-likelihood gain on the held-out blocks (nothing there was fitted)
MIN_FIT_GAIN = 0.05  # points of held-out fit % an effect must add (its size: 1/2000 of the output's variation)
LINEAR_TOLERANCE = 0.01  # linear_mismatch: m, c or k must move by more than this fraction
SIGNIFICANCE = 3.0  # an effect's own parameter must lie this many standard deviations from zero
AR_ORDER = 24  # the noise model's order
LINEAR_RANGE_M = 0.2e-3  # section 3.1
MAIN_MODE_BAND = math.log(1.2)  # residual peaks within a factor 1.2 of the main mode seed no resonance
MAX_ERROR_N = 100.0  # the cubic candidate's range: 35 times the theory's 2.88
MAX_DUFFING = 100.0  # ... on other systems: k3 up to 100 times what doubles the stiffness at the rms position
MAX_SUBSTEP_GROWTH = 16  # a candidate needing this many times the substeps of a fit's start is not simulated
MAX_SUBSTEPS = 4096  # ... nor one that needs more RK4 substeps per sample than this


# ---- data --------------------------------------------------------------------------------------


def held_out_mask(n: int) -> np.ndarray:
    """True on the held-out blocks of a record of n samples."""
    edges = np.linspace(0, n, N_BLOCKS + 1).astype(int)
    mask = np.zeros(n, dtype=bool)
    for b in HELD_OUT_BLOCKS:
        mask[edges[b]: edges[b + 1]] = True
    return mask


def runs_of(mask: np.ndarray) -> list[tuple[int, int]]:
    """The contiguous runs [start, stop) where mask is True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


@dataclass
class Segment:
    """One record: measured input and output, and which samples are held out."""

    name: str
    u: np.ndarray  # V at the amplifier input
    y: np.ndarray  # m (or the record's own unit, for a generic record)
    fs: float
    held_out: np.ndarray  # bool per sample

    @property
    def train(self) -> np.ndarray:
        return ~self.held_out

    @property
    def n_train(self) -> int:
        return int(np.count_nonzero(self.train))


def segments_from_records(records) -> list[Segment]:
    return [Segment(str(r.path or r.source), r.voltage_V, r.position_m, r.sample_rate_Hz, held_out_mask(r.n_samples))
            for r in records]


def simulate(model: StageModel, seg: Segment, n: int | None = None, intersample: str = "zoh",
             substeps: int | None = None) -> np.ndarray:
    """The model's encoder-point position for the segment's input, from rest (ideal instruments)."""
    from nanocal.sim.plant import compile_plant, measured_point, propagate

    plant = compile_plant(model)
    u = seg.u if n is None else seg.u[:n]
    states, _ = propagate(plant, u, 1.0 / seg.fs, intersample=intersample, substeps=substeps)
    y, _ = measured_point(plant, states)
    return y


def model_fit_percent(model: StageModel, records, *, intersample: str = "zoh",
                      decided_with: StageModel | None = None) -> float:
    """Fit % (MATLAB compare) of the model on the records, all samples together: each record simulated
    with its measured voltage_V (ideal instruments), the model at the records' sample rate, from rest or,
    for a record that does not start at rest, from its estimated initial state (``_FullData``).

    ``decided_with``: the model that decides whether each record starts at rest (default ``model``);
    models compared on the same records pass the same one, so that each record is taken alike."""
    segs = segments_from_records(records if isinstance(records, (list, tuple)) else [records])
    y = np.concatenate([s.y for s in segs])
    m = model.with_rig(sample_rate_Hz=segs[0].fs)
    judge = m if decided_with is None else decided_with.with_rig(sample_rate_Hz=segs[0].fs)
    return fit_percent(y, np.concatenate(_FullData(segs, intersample, judge).simulate(m)))


# ---- the initial state of a record that does not start at rest -----------------------------------

STATE_DECAY_TIMES = 20  # the free response of an initial state is followed for this many decay times 2m/c


def _state_span(model: StageModel, seg: Segment) -> int:
    """Samples over which an initial state's response is followed (it has decayed after them)."""
    lin = model.linear
    decay_s = 2.0 * lin.mass_kg / max(lin.damping_Ns_per_m, 1e-300)
    periods_s = 20.0 * 2 * math.pi / max(lin.characteristic_rate_rad_s, 1e-300)
    return int(min(seg.y.size, max(200, math.ceil(max(STATE_DECAY_TIMES * decay_s, periods_s) * seg.fs))))


def _state_guess(plant, seg: Segment) -> np.ndarray:
    """A start for the states the test does not estimate: the coil current at its steady state for the
    first input (without an actuator lag the kernels take it from the input), the extra modes at rest."""
    s0 = np.zeros(plant.n_state)
    s0[2] = plant.amplifier_gain_A_per_V * float(seg.u[0])  # (x, v, i): i as the amplifier drives it
    return s0


def _state_response(model: StageModel, seg: Segment, s0: np.ndarray, intersample: str, substeps: int | None):
    """(the output from s0 over the whole record, the columns of the linearised response to a change of
    the initial position, velocity (and coil current, with an actuator lag) over the first samples,
    the perturbed indices): the stage's response by simulating perturbed starts, so a nonlinear spring
    is included (one Gauss-Newton step of the initial state, as the screening windows do)."""
    from nanocal.sim.plant import compile_plant, measurement_row, propagate_many

    plant = compile_plant(model)
    span = _state_span(model, seg)
    scale = float(np.std(seg.y)) or 1.0
    dx = 1e-4 * scale
    perturb = [(0, dx), (1, dx * model.linear.characteristic_rate_rad_s)]
    if plant.current_is_state:  # (actuator_lag)
        perturb.append((2, 1e-4 * (float(np.max(np.abs(seg.u))) * plant.amplifier_gain_A_per_V or 1.0)))
    pieces = [(seg.u, s0)]
    for j, d in perturb:
        sp = np.array(s0, dtype=float)
        sp[j] += d
        pieces.append((seg.u[:span], sp))
    states = propagate_many(plant, pieces, 1.0 / seg.fs, intersample=intersample, substeps=substeps)
    C = measurement_row(plant)
    y0 = states[0] @ C
    O = np.column_stack([(st @ C - y0[:span]) / d for st, (_, d) in zip(states[1:], perturb)])
    return y0, O, perturb


class _StartState:
    """How a record is simulated: from rest (``start`` None), or from an initial state estimated for each
    model: a start from the data refined by least squares on the linearised response (MATLAB compare's
    estimated initial state). ``test`` decided, with the model as given, whether the record is at rest;
    ``estimate`` estimates the state whatever the test says (compare's estimated initial state)."""

    def __init__(self, model: StageModel, seg: Segment, intersample: str, *, estimate: bool = False):
        from nanocal.analysis.metrics import rest_test
        from nanocal.sim.plant import compile_plant

        y_rest, O, perturb = _state_response(model, seg, np.zeros(compile_plant(model).n_state), intersample, None)
        full = np.zeros((seg.y.size, O.shape[1]))
        full[: O.shape[0]] = O
        lin = model.linear  # the residual's correlation: 10 decay times 2m/c, 25 samples to a tenth of the record
        lags = 10 * 2.0 * lin.mass_kg / max(lin.damping_Ns_per_m, 1e-300) * seg.fs
        self.test = rest_test(seg.y - y_rest, full, max_lag=int(min(max(25, math.ceil(lags)), max(seg.y.size // 10, 1))))
        #: without a spring an initial position or velocity never decays: any drift of a model that lacks a force
        #: would pass for one, so such a record is taken to start where its position starts, at rest (no test)
        self.no_spring = _plant_stiffness(model) <= 0
        if self.no_spring and not estimate:
            self.test = dataclasses.replace(self.test, estimated=False, coefficients=np.zeros_like(self.test.coefficients),
                                            free_response=np.zeros_like(self.test.free_response))
        self.start = None
        self.estimated = bool(estimate or self.test.estimated)
        if self.estimated:  # the state the test estimated (the response linearised about rest)
            self.start = _state_guess(compile_plant(model), seg)
            for (j, _), c in zip(perturb, self.test.coefficients):
                self.start[j] = c

    def simulate(self, model: StageModel, seg: Segment, intersample: str, substeps: int | None):
        """(the simulated output, the initial state it started from: None at rest)."""
        if self.start is None:
            return simulate(model, seg, None, intersample, substeps), None
        from nanocal.sim.plant import compile_plant

        s0 = self.start
        if s0.size != compile_plant(model).n_state:  # a candidate with more modes: they start at rest
            s0 = np.concatenate([s0[:3], np.zeros(compile_plant(model).n_state - 3)])
        y0, O, perturb = _state_response(model, seg, s0, intersample, substeps)
        r = seg.y[: O.shape[0]] - y0[: O.shape[0]]
        if not (np.all(np.isfinite(O)) and np.all(np.isfinite(r))):
            return y0, s0
        delta, *_ = np.linalg.lstsq(O, r, rcond=None)
        yhat = y0.copy()
        yhat[: O.shape[0]] += O @ delta
        state = np.array(s0, dtype=float)
        for (j, _), dj in zip(perturb, delta):
            state[j] += dj
        return yhat, state

    def entry(self, state, current: bool = False) -> dict:
        """The JSON of the record's initial state (for the model that gave ``state``; ``current``: the
        model has an actuator lag, the coil current was estimated too)."""
        x = (0.0, 0.0) if state is None else (float(state[0]), float(state[1]))
        out = {"state": "estimated" if self.estimated else "rest", "position_m": x[0], "velocity_mps": x[1]}
        if state is not None and current:
            out["coil_current_A"] = float(state[2])
        if self.no_spring and not self.estimated:
            return {**out, "test": "not made: without a spring the initial position's response never decays"}
        return {**out, **self.test.summary()}


class _Parts:
    """Which samples of each record a residual vector holds (the training or the held-out blocks),
    and where each contiguous run sits in the concatenated vector (the noise model filters runs)."""

    def __init__(self, segs: list[Segment], held_out: bool):
        self.masks = [s.held_out if held_out else s.train for s in segs]
        self.slices: list[slice] = []
        pos = 0
        for m in self.masks:
            for a, b in runs_of(m):
                self.slices.append(slice(pos, pos + b - a))
                pos += b - a
        self.n = pos

    def take(self, full: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([f[m] for f, m in zip(full, self.masks)])


# ---- the noise model ---------------------------------------------------------------------------


@dataclass(frozen=True)
class NoiseModel:
    """e = w / A(q): an AR model of the residual, w white. The rig's noise enters at the amplifier and
    is coloured by the stage, so a right model's output error is not white; one such model, held
    fixed, puts every candidate of an iteration on one footing (a prediction-error criterion)."""

    a: np.ndarray  # [1, a1, ..., ap]

    @classmethod
    def fit(cls, e: np.ndarray, slices: list[slice], order: int = AR_ORDER) -> "NoiseModel":
        """Yule-Walker over the runs (a stable A(q) by construction)."""
        from scipy.linalg import solve_toeplitz

        runs = [e[s] for s in slices if s.stop - s.start > 4 * order]
        n = sum(r.size for r in runs)
        if n == 0:
            return cls(np.ones(1))
        r = np.array([sum(float(x[: x.size - k] @ x[k:]) for x in runs) for k in range(order + 1)]) / n
        if r[0] <= 0:
            return cls(np.ones(1))
        phi = solve_toeplitz(r[:order], r[1: order + 1])
        return cls(np.concatenate([[1.0], -phi]))

    @property
    def order(self) -> int:
        return self.a.size - 1

    def innovations(self, e: np.ndarray, slices: list[slice]) -> np.ndarray:
        from scipy.signal import lfilter

        p = self.order
        return np.concatenate([lfilter(self.a, [1.0], e[s])[p:] for s in slices if s.stop - s.start > p] or [np.zeros(0)])

    def colour_transpose(self, J: np.ndarray, slices: list[slice]) -> np.ndarray:
        """H^T J with H = 1/A(q) (the noise's colouring, as a matrix; per run, anti-causal)."""
        from scipy.signal import lfilter

        out = np.empty_like(J)
        for s in slices:
            out[s] = lfilter([1.0], self.a, J[s][::-1], axis=0)[::-1]
        return out

    def log_rss(self, e: np.ndarray, slices: list[slice]) -> tuple[float, int]:
        w = self.innovations(e, slices)
        return math.log(max(float(w @ w), 1e-300) / max(w.size, 1)), int(w.size)


def sandwich_covariance(J: np.ndarray, e: np.ndarray, noise: NoiseModel, slices: list[slice]) -> np.ndarray:
    """Covariance of an output-error (unweighted least-squares) estimate when the residual is the
    noise model's coloured noise: (J^T J)^-1 J^T Sigma J (J^T J)^-1, Sigma = sigma_w^2 H H^T."""
    w = noise.innovations(e, slices)
    s2 = float(w @ w) / max(w.size - J.shape[1], 1)
    inv = np.linalg.pinv(J.T @ J)
    HJ = noise.colour_transpose(J, slices)
    return inv @ (s2 * (HJ.T @ HJ)) @ inv


# ---- evidence: where the gap lies ----------------------------------------------------------------


@dataclass
class Evidence:
    """Where the residual lies: by frequency, by position and velocity, by time. The candidates take
    their starting values from it (each its own regression on x, v and the residual force)."""

    residual_peaks_Hz: list[float]
    max_current_A: float
    max_abs_x: float
    rms_x: float
    k_small: float  # the model's small-signal stiffness the evidence was computed with
    frac_positive: float
    excited_band_Hz: tuple[float, float]
    sample_rate_Hz: float
    x: np.ndarray  # the measured position of every record, concatenated
    v: np.ndarray  # its numerical derivative
    residual_force_N: np.ndarray  # -(m e'' + c e' + k e), e = measured - simulated: the force the model misses
    by_frequency: dict = field(default_factory=dict)
    by_position: dict = field(default_factory=dict)
    by_velocity: dict = field(default_factory=dict)
    by_time: dict = field(default_factory=dict)


def _welch_size(n: int) -> int:
    return int(min(max(256, n // 16), 8192))


def _residual_peaks(model: StageModel, f: np.ndarray, pe: np.ndarray, pu: np.ndarray, fs: float):
    """(the peaks of the residual spectrum within the excited band, strongest first; the band)."""
    from scipy import signal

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
        # a peak at the main mode is that mode's own mismatch (m, c, k), not a second mode
        f_main = model.linear.characteristic_rate_rad_s / (2 * math.pi)
        peaks = [float(f[idx[i]]) for i in order if abs(math.log(f[idx[i]] / f_main)) > MAIN_MODE_BAND][:5]
    return peaks, (f_lo, f_hi)


def _residual_force(model: StageModel, segs: list[Segment], yhat: list[np.ndarray]):
    """(x, v, the residual force) over all records: -(m e'' + c e' + k e) with e = y - yhat, the model's
    own dynamics applied to the output error (the force missing from the model, to first order)."""
    lin = model.linear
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
    return np.concatenate(xs), np.concatenate(vs), np.concatenate(res_f)


def _by_position(x: np.ndarray, rf: np.ndarray) -> dict:
    """The mean residual force in ten position bins (equal counts)."""
    edges = np.quantile(x, np.linspace(0, 1, 11)) if x.size > 20 else np.array([x.min(), x.max()])
    centres, mean = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel_b = (x >= lo) & (x <= hi)
        if sel_b.any():
            centres.append(float(0.5 * (lo + hi)))
            mean.append(float(np.mean(rf[sel_b])))
    return {"x_centres_m": centres, "mean_residual_force_N": mean}


def gather_evidence(model: StageModel, segs: list[Segment], yhat: list[np.ndarray]) -> Evidence:
    """Where the residual lies, and what the candidates start from."""
    from scipy import signal

    fs = segs[0].fs
    # frequency: residual spectrum against the output spectrum (Welch), excited band of the input
    e_all = np.concatenate([s.y - yh for s, yh in zip(segs, yhat)])
    u_all = np.concatenate([s.u for s in segs])
    nper = _welch_size(e_all.size)
    f, pe = signal.welch(e_all, fs, nperseg=min(nper, e_all.size))
    _, pu = signal.welch(u_all, fs, nperseg=min(nper, u_all.size))
    peaks, band = _residual_peaks(model, f, pe, pu, fs)
    # position / velocity: the residual force, binned by the measured position and the velocity's sign
    x, v, rf = _residual_force(model, segs, yhat)
    e_rms_t = [float(np.sqrt(np.mean(c**2))) for c in np.array_split(e_all, 10)]
    return Evidence(
        residual_peaks_Hz=peaks, max_current_A=float(np.max(np.abs(u_all)) * model.linear.amplifier_gain_A_per_V),
        max_abs_x=float(np.max(np.abs(x))), rms_x=float(np.sqrt(np.mean(x**2))), k_small=_plant_stiffness(model),
        frac_positive=float(np.mean(x > 0)), excited_band_Hz=band, sample_rate_Hz=fs, x=x, v=v, residual_force_N=rf,
        by_frequency={"frequency_Hz": f, "residual_psd": pe, "peaks_Hz": peaks},
        by_position=_by_position(x, rf),
        by_velocity={"mean_residual_force_positive_v_N": float(np.mean(rf[v > 0])) if (v > 0).any() else 0.0,
                     "mean_residual_force_negative_v_N": float(np.mean(rf[v < 0])) if (v < 0).any() else 0.0},
        by_time={"segment_rms_m": e_rms_t},
    )


def _regression(ev: Evidence, g: np.ndarray, where: np.ndarray | None = None) -> float:
    """The least-squares factor of the residual force on g (over `where`): the size of a force shaped g."""
    rf = ev.residual_force_N if where is None else ev.residual_force_N[where]
    return float(np.dot(rf, g) / np.dot(g, g)) if np.dot(g, g) > 0 else 0.0


# ---- candidates ----------------------------------------------------------------------------------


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

    @property
    def key(self) -> str:
        """The candidate's name in the iterations' records ("force_term v^3"; else the effect's name)."""
        return f"{self.name} {self.variant}" if self.variant else self.name

    @property
    def repeatable(self) -> bool:
        """May the model hold it more than once (one resonance after the other)?"""
        return CATALOGUE[self.name].repeatable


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


#: effect name -> make(generic, evidence): the candidate that tests the effect in one iteration (its
#: starts and bounds may follow the evidence). Every effect of the vocabulary (nanocal.effects) has one;
#: the order is the order of screening. A new effect: its entry in effects.CATALOGUE, its physics in
#: sim/plant.py's compile step (and the kernel's slot), and its candidate here, with the @_candidate
#: decorator: its internal parameters, starts, what the records must hold to decide on it, the size that
#: must stand out of noise, and the evidence that points to it.
CANDIDATES: dict[str, Callable[[bool, "Evidence | None"], Candidate]] = {}


def _candidate(name: str):
    def register(make):
        if name not in CATALOGUE:
            raise ValueError(f"{name}: not an effect of the vocabulary (nanocal.effects.CATALOGUE)")
        CANDIDATES[name] = make
        return make

    return register


def _make_candidates(generic: bool, ev: Evidence | None = None) -> list[Candidate]:
    """The catalogue's candidates, in screening order (the force-term library is a stage of its own)."""
    return [make(generic, ev) for name, make in CANDIDATES.items() if name not in CATALOGUE_STAGE_SKIPS]


LINEAR = "linear_mismatch"  # the simplest explanation: m, c and k re-fitted, nothing added


@_candidate(LINEAR)
def _linear_mismatch(generic: bool, ev: Evidence | None) -> Candidate:
    return Candidate(LINEAR, 3, lambda base, z: _lin_build(base, z[:3]), lambda ev, m: [np.zeros(3)], _lin_report,
                     _no_precondition,
                     signature=lambda ev, params: "a broadband residual that re-fitting m, c and k removes",
                     read_back=lambda model: {"mass_kg": model.linear.mass_kg,
                                              "damping_Ns_per_m": model.linear.damping_Ns_per_m,
                                              "stiffness_N_per_m": _plant_stiffness(model)})


def _mode_contrast(p: dict, ev) -> float:
    """A resonance is a lightly damped mode: its weight counts only while it is underdamped (zeta < 1); an
    overdamped "mode" is a slow drift of the residual, not a resonance."""
    return p["weight"] if p["damping_ratio"] < 1.0 else 0.0


@_candidate("resonance")
def _resonance(generic: bool, ev: Evidence | None) -> Candidate:
    """Frequency, damping ratio and weight, each by its logarithm; seeded by the residual's peaks."""
    peaks = list(ev.residual_peaks_Hz) if ev is not None else []

    def build(base, z):
        m = _lin_build(base, z[:3])
        fs_nyq = base.rig.sample_rate_Hz / 2
        f = min(math.exp(min(z[3], 30.0)), 0.9 * fs_nyq)
        if peaks:  # the mode stays by the residual peak that pointed to it (within a factor 1.4)
            near = min(peaks, key=lambda pk: abs(math.log(f / pk)))
            f = min(max(f, near / 1.4), near * 1.4)
        return _with_effect(m, Effect("resonance", {"frequency_hz": f, "damping_ratio": min(math.exp(min(z[4], 30.0)), 5.0),
                                                   "weight": min(math.exp(min(z[5], 30.0)), 100.0)}))

    def starts(ev, m):
        return [np.array([0, 0, 0, math.log(f), math.log(0.03), math.log(w)])
                for f in ev.residual_peaks_Hz[:3] for w in (0.02, 0.2)]

    def precondition(ev, m):
        if not ev.residual_peaks_Hz:
            return "no peak stands out in the residual spectrum within the excited band"
        return None

    def signature(ev, params):
        f = params["frequency_hz"]
        near = min(ev.residual_peaks_Hz, key=lambda pk: abs(pk - f)) if ev.residual_peaks_Hz else f
        return f"a peak in the residual spectrum near {near:.4g} Hz (the mode was fitted at {f:.4g} Hz)"

    return Candidate("resonance", 6, build, starts, lambda base, z: dict(build(base, z).effects[-1].params),
                     precondition, 3, _mode_contrast, "the mode's weight (0 unless it is underdamped)",
                     signature=signature)


def _phase_lag_signature(ev: Evidence, params: dict) -> str:
    return "a phase lag growing with frequency in the residual (the model leads the measurement)"


@_candidate("time_delay")
def _time_delay(generic: bool, ev: Evidence | None) -> Candidate:
    """The delay [s] by its square root (0 is reachable smoothly); started at 0.5, 1.5 and 3 samples."""
    return _simple("time_delay", "delay_s", lambda b, z: z * z,
                   lambda ev, m: [math.sqrt(max(q / ev.sample_rate_Hz, 0.0)) for q in (0.5, 1.5, 3.0)],
                   lambda p, ev: p["delay_s"], "the delay", _phase_lag_signature)


@_candidate("actuator_lag")
def _actuator_lag(generic: bool, ev: Evidence | None) -> Candidate:
    """The time constant [s] beyond a floor, by the square root. A lag shorter than a fifth of the sample
    time looks, at the sample rate, like a pure delay of the same length (which time_delay covers,
    fractions of a sample included); the floor also keeps the RK4 substeps of a stiff current equation few."""

    def floor(base):
        return 0.2 / base.rig.sample_rate_Hz

    return _simple("actuator_lag", "time_constant_s", lambda b, z: floor(b) + z * z,
                   lambda ev, m: [math.sqrt(q / m.rig.sample_rate_Hz) for q in (0.5, 1.5, 3.0)],
                   lambda p, ev: p["time_constant_s"] - 0.2 / ev.sample_rate_Hz,
                   "the time constant beyond a fifth of a sample", _phase_lag_signature)


def _friction_guess(ev: Evidence) -> float:
    """The median residual force along the velocity's sign while the stage moves."""
    v, rf = ev.v, ev.residual_force_N
    moving = np.abs(v) > 0.05 * np.max(np.abs(v)) if np.max(np.abs(v)) > 0 else np.zeros_like(v, bool)
    fric = float(np.median(rf[moving] * np.sign(v[moving]))) if moving.any() else 0.0
    return max(fric, 0.0)


@_candidate("coulomb_friction")
def _coulomb_friction(generic: bool, ev: Evidence | None) -> Candidate:
    """The friction force [N] by its square root."""

    def signature(ev, params):
        return (f"the residual force follows the velocity's sign (mean {ev.by_velocity['mean_residual_force_positive_v_N']:+.3g} N "
                f"for v > 0, {ev.by_velocity['mean_residual_force_negative_v_N']:+.3g} N for v < 0)")

    cand = _simple("coulomb_friction", "force_N", lambda b, z: z * z,
                   lambda ev, m: [math.sqrt(max(_friction_guess(ev), 1e-6))],
                   lambda p, ev: p["force_N"], "the friction force", signature, diff_step=1e-4)
    return dataclasses.replace(cand, shape=lambda x, v: np.sign(v), from_value=lambda b, f: math.sqrt(max(f, 0.0)),
                               state_force=True)


@_candidate("saturation")
def _saturation(generic: bool, ev: Evidence | None) -> Candidate:
    """The current limit [A] by its logarithm: it must clip the record, i.e. lie below the largest
    current the record asks for."""

    def precondition(ev, m):
        if ev.max_current_A <= 0:
            return "the input never drives any current"
        return None

    return _simple("saturation", "limit_A", lambda b, z: math.exp(_clamp_exp(z)),
                   lambda ev, m: [math.log(q * ev.max_current_A) for q in (0.5, 0.8)],
                   lambda p, ev: ev.max_current_A - p["limit_A"],
                   "the largest current the record asks for minus the limit",
                   lambda ev, params: "the residual is largest where the command is largest", precondition)


def _cubic_signature(ev: Evidence, params: dict) -> str:
    return "the residual force grows with the cube of the position (hardening beyond 0.2 mm)"


def _with_duffing_form(params: dict, unc: dict, model: StageModel) -> tuple[dict, dict]:
    """eq. 5.3's errorN also as the Duffing coefficient it equals at small x (errorN E I d / L^5), so that
    both forms of the vocabulary are there."""
    params, unc = dict(params), dict(unc)
    per_errorN = model.flexure.EI_Nm2 / model.flexure.cubic_denominator_m5
    params["cubic_coefficient"] = params["errorN"] * per_errorN
    if "errorN" in unc:
        unc["cubic_coefficient"] = unc["errorN"] * per_errorN
    return params, unc


@_candidate("cubic_stiffness")
def _cubic_stiffness(generic: bool, ev: Evidence | None) -> Candidate:
    """On the rig's models errorN of eq. 5.3 added to both directions, by the square root; on any other
    system (generic) the Duffing term k3 x^3, signed (hardening or softening), in units of the coefficient
    that doubles the stiffness at the record's rms amplitude."""
    if generic:
        return _duffing(ev)

    def precondition(ev, m):
        if ev.max_abs_x < LINEAR_RANGE_M:
            return (f"cannot decide on cubic stiffness: the record stays within {ev.max_abs_x * 1e3:.3g} mm, inside the "
                    f"{LINEAR_RANGE_M * 1e3:g} mm where the cubic term of eq. 5.3 is negligible")
        return None

    def start(ev, m):
        fx = m.flexure
        x = ev.x
        g = fx.EI_Nm2 * x**3 / (fx.cubic_denominator_m5 + fx.cubic_x2_coefficient_m3 * x**2)
        return [math.sqrt(max(max(_regression(ev, g), 0.0), 1e-3))]

    return dataclasses.replace(
        _simple("cubic_stiffness", "errorN", lambda b, z: min(z * z, MAX_ERROR_N), start, lambda p, ev: p["errorN"],
                "errorN", _cubic_signature, precondition, other_form=_with_duffing_form), state_force=True)


def _duffing(ev: Evidence | None) -> Candidate:
    if ev is not None:  # what doubles the stiffness at the rms position (no spring: the residual force's scale)
        k_ref = ev.k_small if ev.k_small > 0 else float(np.sqrt(np.mean(ev.residual_force_N**2))) / max(ev.rms_x, 1e-300)
        unit = max(k_ref, 1e-300) / max(ev.rms_x, 1e-300) ** 2
    else:
        unit = 1.0

    def value(base, z):
        return max(-MAX_DUFFING, min(MAX_DUFFING, z)) * unit

    def starts(ev, m):
        g = _regression(ev, ev.x**3) / unit
        return [g, 0.1] if abs(g) > 1e-6 else [0.1, -0.1]

    cand = _simple("cubic_stiffness", "cubic_coefficient", value, starts,
                   lambda p, ev: abs(p["cubic_coefficient"]), "the cubic coefficient", _cubic_signature)
    return dataclasses.replace(cand, shape=lambda x, v: x**3, from_value=lambda b, k3: k3 / unit, state_force=True)


@_candidate("asymmetric_stiffness")
def _asymmetric_stiffness(generic: bool, ev: Evidence | None) -> Candidate:
    """k+ and k- by their logarithms relative to the model's k; m and c refit, k replaced."""

    def build(base, z):
        k = _plant_stiffness(base)
        m = _lin_build(base, np.array([z[0], z[1], 0.0]))
        return _with_effect(m, Effect("asymmetric_stiffness", {"stiffness_positive_N_per_m": k * math.exp(_clamp(z[2])),
                                                               "stiffness_negative_N_per_m": k * math.exp(_clamp(z[3]))}))

    def starts(ev, m):
        k = _plant_stiffness(m)
        x = ev.x
        pos, neg = x > 0, x < 0
        # the residual force's slope on either side added to the model's k
        kp = ev.k_small + _regression(ev, x[pos], pos) if pos.sum() > 10 else None
        kn = ev.k_small + _regression(ev, x[neg], neg) if neg.sum() > 10 else None
        kp, kn = kp or k, kn or k
        return [np.array([0, 0, math.log(max(kp, 1e-9) / k), math.log(max(kn, 1e-9) / k)]), np.zeros(4)]

    def precondition(ev, m):
        if _plant_stiffness(m) <= 0:
            return "cannot decide on asymmetric stiffness: the model has no spring (k = 0)"
        if ev.frac_positive < 0.1 or ev.frac_positive > 0.9:
            return "cannot decide on asymmetric stiffness: the record hardly moves in one of the directions"
        return None

    def restart(orig, current):
        k0 = _plant_stiffness(orig)
        e = current.effect("asymmetric_stiffness")
        return np.array([math.log(e.params["stiffness_positive_N_per_m"] / k0),
                         math.log(e.params["stiffness_negative_N_per_m"] / k0)])

    return Candidate("asymmetric_stiffness", 4, build, starts, lambda b, z: dict(build(b, z).effects[-1].params),
                     precondition, 2, lambda p, ev: abs(p["stiffness_positive_N_per_m"] - p["stiffness_negative_N_per_m"]),
                     "k+ - k-",
                     state_force=True,
                     signature=lambda ev, params: "the residual force against position has different slopes for x > 0 "
                                                  "and x < 0",
                     restart=restart)


# ---- the force-term library (what the catalogue does not hold) -------------------------------------


def _term_candidate(term: str, ev: Evidence | None) -> Candidate:
    """coefficient * term(x, v) (nanocal.force_terms) with m, c, k refitted; the coefficient in units of
    the residual force's rms over the term's rms on the record (so that 1 is a force of the gap's size)."""
    from nanocal.force_terms import TERMS, coefficient_unit

    spec = TERMS[term]
    unit = 1.0
    if ev is not None:
        g = spec(ev.x, ev.v)
        g_rms = float(np.sqrt(np.mean(g * g)))
        f_rms = float(np.sqrt(np.mean(ev.residual_force_N**2)))
        unit = f_rms / g_rms if g_rms > 0 and f_rms > 0 else 1.0

    def value(base, z):
        return float(z) * unit

    def starts(ev, m):
        g = _regression(ev, spec(ev.x, ev.v)) / unit
        return [g] + ([0.5 * g] if g else [0.1, -0.1])

    def precondition(ev, m):
        if spec.depends_on_velocity and not np.any(ev.v):
            return f"cannot decide on the force term {term}: the stage does not move"
        both = 0.1 <= ev.frac_positive <= 0.9
        if term == "x|x|" and not both:
            return ("cannot tell the force terms x^2 and x|x| apart: the record stays on one side of x = 0 "
                    "(x^2 is tested)")
        return None

    def signature(ev, params):
        return (f"the residual force follows {term} (a force {params['coefficient']:.4g} {coefficient_unit(term)} x "
                f"{term} on the spring's side)")

    def build(base, z):
        return _with_effect(_lin_build(base, z[:3]), Effect("force_term", {"term": term, "coefficient": value(base, z[3])}))

    return Candidate("force_term", 4, build, lambda ev, m: [np.array([0.0, 0.0, 0.0, z]) for z in starts(ev, m)],
                     lambda b, z: {"term": term, "coefficient": value(b, float(z[3]))}, precondition, 3,
                     lambda p, ev: abs(p["coefficient"]), f"the coefficient of {term}", 1e-6, signature,
                     variant=term, meaning=spec.meaning, shape=spec, from_value=lambda b, c: c / unit, state_force=True)


def term_candidates(generic: bool, ev: Evidence | None = None) -> list[Candidate]:
    """One candidate per term of the force-term library, in the library's order."""
    from nanocal.force_terms import TERM_NAMES

    return [_term_candidate(t, ev) for t in TERM_NAMES]


@_candidate("force_term")
def _force_term(generic: bool, ev: Evidence | None) -> Candidate:
    """The library's first term stands for the effect in the registry check; the search screens every
    term (term_candidates) after the catalogue, while the held-out residual is still structured."""
    return _term_candidate("1", ev)


CATALOGUE_STAGE_SKIPS = ("force_term",)  # tested by their own stage, not with the catalogue


# ---- the equation-error start ---------------------------------------------------------------------

#: effect -> (its parameter, its force shape (x, v)) for effects that are one force linear in one parameter
_FORCE_SHAPES = {
    "coulomb_friction": ("force_N", lambda x, v: np.sign(v)),
    "force_term": ("coefficient", None),  # the term's own shape
    "cubic_stiffness": ("cubic_coefficient", lambda x, v: x**3),
}


def _shape_of(e: Effect):
    from nanocal.force_terms import TERMS

    key, f = _FORCE_SHAPES[e.name]
    return key, (TERMS[e.params["term"]] if e.name == "force_term" else f)


def equation_error_base(current: StageModel, cand: Candidate, segs: list[Segment]) -> tuple[StageModel, float] | None:
    """(the current model with m, c, k and its force-shaped effects re-estimated by equation error, the
    candidate's own coefficient) from the measured motion: kf kd u = m x'' + c x' + k x + sum theta_j f_j(x, v),
    the acceleration and velocity by central differences, the input held over the two intervals. A start
    that does not drift: a simulation from rest of an integrating plant (no spring) wanders with every
    error of its forces, so a fit that starts from the current model may stay in its basin. None when the
    candidate or an effect of the model is not a force shape (a delay, a lag, a mode, a limit) or the
    estimate is not physical."""
    if cand.shape is None or any(e.name not in _FORCE_SHAPES or (e.name == "cubic_stiffness" and
                                                                 "cubic_coefficient" not in e.params)
                                 for e in current.effects):
        return None
    lin = current.linear
    spring = _plant_stiffness(current) > 0
    rows, target = [], []
    for seg in segs:
        y, u, T = seg.y, seg.u, 1.0 / seg.fs
        x, v = y[1:-1], (y[2:] - y[:-2]) / (2 * T)
        a = (y[2:] - 2 * y[1:-1] + y[:-2]) / T**2
        cols = [a, v] + ([x] if spring else []) + [_shape_of(e)[1](x, v) for e in current.effects] + [cand.shape(x, v)]
        rows.append(np.column_stack(cols))
        target.append(lin.gain_N_per_V * 0.5 * (u[1:-1] + u[:-2]))
    X, b = np.vstack(rows), np.concatenate(target)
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
        if e.name == "coulomb_friction" and th <= 0:
            return None
        effects.append(Effect(e.name, {**e.params, key: float(th)}))
    try:
        base = current.with_linear(mass_kg=m, damping_Ns_per_m=max(c, 1e-9 * m)).with_effects(effects)
        if spring and current.spring == "linear":  # (a law's stiffness stays the law's)
            base = base.with_stiffness(k)
    except ValueError:
        return None
    return base, float(theta[-1])


# ---- what remains --------------------------------------------------------------------------------

REMAINING_LEVEL = 1e-6  # the held-out residual's structure must be this unlikely under the noise model
#: force shapes the test for remaining structure looks for (beyond the library: x, v, x^3, sign(v), the input)
_REMAINING_FEATURES = ("1", "x", "v", "x^2", "x|x|", "x^3", "v|v|", "v^3", "x^2*v", "sign(v)", "input", "input rate")


def _feature(name: str, x: np.ndarray, v: np.ndarray, u: np.ndarray, gain: float, fs: float) -> np.ndarray:
    from nanocal.force_terms import TERMS

    if name in TERMS:
        return TERMS[name](x, v)
    if name == "x":
        return x
    if name == "v":
        return v
    if name == "x^3":
        return x**3
    if name == "sign(v)":
        return np.sign(v)
    if name == "input":
        return gain * u
    return gain * np.diff(u, prepend=u[:1]) * fs  # input rate: a lag or delay of the force


def _force_responses(model: StageModel, segs: list[Segment], x_all: np.ndarray, v_all: np.ndarray,
                     intersample: str) -> np.ndarray:
    """(samples of all records, features): the model's linear response m q'' + c q' + k q = f(x, v) to each
    force shape f along the measured trajectory (each record from rest)."""
    from nanocal.analysis.identify import simulate_tf

    lin = model.linear
    m, c, k = lin.mass_kg, lin.damping_Ns_per_m, _plant_stiffness(model)
    cols, i = [], 0
    for seg in segs:
        n = seg.y.size
        x, v = x_all[i: i + n], v_all[i: i + n]
        i += n
        rows = [simulate_tf(1.0 / m, c / m, k / m, _feature(f, x, v, seg.u, lin.gain_N_per_V, seg.fs), seg.fs,
                            intersample) for f in _REMAINING_FEATURES]
        cols.append(np.column_stack(rows))
    return np.vstack(cols)


def _region(values: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """The fifth of ``values`` (by quantiles) where the structured residual ``s`` is largest (rms)."""
    edges = np.quantile(values, np.linspace(0, 1, 6))
    best, where = -1.0, (float(edges[0]), float(edges[-1]))
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (values >= lo) & (values <= hi)
        if sel.any():
            r = float(np.sqrt(np.mean(s[sel] ** 2)))
            if r > best:
                best, where = r, (float(lo), float(hi))
    return where


def remaining(model: StageModel, segs: list[Segment], yhat: list[np.ndarray], ev: Evidence,
              intersample: str) -> dict:
    """Does the held-out residual of ``model`` still carry structure beyond the noise model, and where?

    The residual is regressed, on the held-out blocks and through the noise model (an AR model of the
    training residual, as the criterion), on the model's response to force shapes of x and v (the
    force-term library, x, v, x^3, sign(v)) and of the input and its rate. It is structured when that
    regression is significant (F-test, p < REMAINING_LEVEL) and worth a size that matters (MIN_FIT_GAIN
    points of held-out fit). Where: the band of the structured part's spectrum, the fifths of position
    and velocity where it is largest, and the force shape that carries most of it."""
    from scipy import signal, stats

    parts_t, parts_h = _Parts(segs, held_out=False), _Parts(segs, held_out=True)
    e = [s.y - yh for s, yh in zip(segs, yhat)]
    noise = NoiseModel.fit(parts_t.take(e), parts_t.slices)
    X = _force_responses(model, segs, ev.x, ev.v, intersample)
    held = np.concatenate([s.held_out for s in segs])
    Xh, eh = X[held], parts_h.take(e)
    yh_meas = parts_h.take([s.y for s in segs])
    scale = np.sqrt(np.mean(Xh**2, axis=0))
    use = scale > 0
    Xh = Xh[:, use] / scale[use]
    names = [f for f, u_ in zip(_REMAINING_FEATURES, use) if u_]
    we = noise.innovations(eh, parts_h.slices)
    WX = np.column_stack([noise.innovations(Xh[:, j], parts_h.slices) for j in range(Xh.shape[1])])
    beta, *_ = np.linalg.lstsq(WX, we, rcond=None)
    rss0, rss1 = float(we @ we), float(np.sum((we - WX @ beta) ** 2))
    q, n = WX.shape[1], we.size
    F = ((rss0 - rss1) / q) / max(rss1 / max(n - q, 1), 1e-300)
    p = float(stats.f.sf(F, q, max(n - q, 1))) if math.isfinite(F) else 0.0
    struct = Xh @ beta
    # its size in points of held-out fit: the share of the innovations it explains, of the fit still missing
    missing = 100.0 - fit_percent(yh_meas, yh_meas - eh)
    gain = max(missing, 0.0) * (1.0 - math.sqrt(max(rss1, 0.0) / max(rss0, 1e-300)))
    structured = bool(p < REMAINING_LEVEL and gain > MIN_FIT_GAIN)
    out = {"structured": structured, "p_value": p, "fit_gain_points": float(gain), "test":
           f"F-test of the held-out residual on {q} force shapes through the noise model (AR({noise.order}))"}
    if not structured:
        out["statement"] = ("nothing missing that these records can show: what force shapes of x, v and the input "
                            f"could still explain of the held-out residual beyond the noise model is {gain:.3g} points "
                            f"of fit, under the {MIN_FIT_GAIN:g} that count" + (f" (p = {p:.3g})" if p < REMAINING_LEVEL
                                                                                 else f" and no more than chance (p = {p:.3g})"))
        return out
    f, P = signal.welch(struct, segs[0].fs, nperseg=min(_welch_size(struct.size), struct.size))
    band = f[P >= 0.1 * P.max()]
    contrib = np.abs(beta) * np.sqrt(np.mean(Xh**2, axis=0))
    dominant = names[int(np.argmax(contrib))]
    xr, vr = _region(ev.x[held], struct), _region(np.abs(ev.v[held]), struct)
    out.update(band_Hz=[float(band.min()), float(band.max())], position_region=list(xr),
               speed_region=list(vr), dominant_shape=dominant)
    out["statement"] = (f"structure remains that nothing named explains: the held-out residual follows force shapes "
                        f"of x and v beyond the noise model (p = {p:.3g}; worth {gain:.3g} points of fit), mostly like "
                        f"{dominant}, in {band.min():.3g}-{band.max():.3g} Hz, largest for x in "
                        f"[{xr[0]:.3g}, {xr[1]:.3g}] and |v| in [{vr[0]:.3g}, {vr[1]:.3g}] (the record's units)")
    return out


def missing_candidates() -> list[str]:
    """The effects of the vocabulary the diagnosis has no candidate for (none, when complete)."""
    return [name for name in EFFECT_NAMES if name not in CANDIDATES]


# ---- what a fit is judged on ---------------------------------------------------------------------


class _FullData:
    """The training blocks of every record, each record simulated over its whole length: from rest, or
    (a record that does not start at rest, decided with ``model``) from its estimated initial state."""

    def __init__(self, segs: list[Segment], intersample: str, model: StageModel):
        self.segs = segs
        self.intersample = intersample
        self.starts = [_StartState(model, s, intersample) for s in segs]
        self.train = _Parts(segs, held_out=False)
        self.held = _Parts(segs, held_out=True)
        self.y_train = self.train.take([s.y for s in segs])
        self.y_held = self.held.take([s.y for s in segs])
        self.target = self.y_train
        self.n = self.train.n

    def simulate(self, model: StageModel, substeps: int | None = None) -> list[np.ndarray]:
        return [st.simulate(model, s, self.intersample, substeps)[0] for st, s in zip(self.starts, self.segs)]

    def initial_states(self, model: StageModel) -> list[dict]:
        """Each record's initial state for ``model`` ("rest" or "estimated", position, velocity, the test)."""
        from nanocal.sim.plant import compile_plant

        lag = compile_plant(model).current_is_state
        return [st.entry(st.simulate(model, s, self.intersample, None)[1] if st.start is not None else None, lag)
                for st, s in zip(self.starts, self.segs)]

    def residual(self, model: StageModel, substeps: int | None = None) -> np.ndarray:
        return self.y_train - self.train.take(self.simulate(model, substeps))


SCREEN_SAMPLES = 8000  # samples of all records together that screening ranks the candidates on
N_WINDOWS = 8  # ... in this many windows spread over the training blocks
WINDOW_PRE = 20  # samples simulated before each window's first counted one (delays, the input's history)


class _WindowData:
    """Short windows spread over the training blocks of every record. Each window is simulated from a
    state taken from the data (position and velocity by a local fit, the modes at rest) a few samples
    before it. What that state gets wrong shows in the window as the model's response to an initial
    state error, which is projected out: the initial state is estimated by least squares, as MATLAB's
    compare does. That response is linearised along the window's own trajectory (the stage's by
    simulating perturbed starts, a nonlinear spring included; the extra modes' exactly, since they are
    linear and the stage does not feed back into them)."""

    def __init__(self, segs: list[Segment], intersample: str, windows: list[tuple[int, int, int]]):
        self.segs = segs
        self.intersample = intersample
        self.windows = windows  # (segment, first counted sample, length)
        self.target = np.concatenate([segs[i].y[a: a + w] for i, a, w in windows])
        self.n = self.target.size
        self.x0 = []
        for i, a, _ in windows:
            s = segs[i]
            b = a - WINDOW_PRE
            lo, hi = max(b - 5, 0), min(b + 6, s.y.size)
            t = (np.arange(lo, hi) - b) / s.fs
            c = np.polyfit(t, s.y[lo:hi], 2)
            self.x0.append((float(c[2]), float(c[1]), float(s.u[b - 1]) if b > 0 else 0.0))
        scale = float(np.std(self.target)) or 1.0
        self.dx = 1e-4 * scale  # perturbations of the start for the stage's linearised response

    @classmethod
    def spread(cls, segs: list[Segment], intersample: str) -> "_WindowData | None":
        """N_WINDOWS windows at evenly spaced places of the training blocks; None when the training part
        is so short that screening on all of it costs little more."""
        n_train = sum(s.n_train for s in segs)
        if n_train <= 2 * SCREEN_SAMPLES:
            return None
        w = SCREEN_SAMPLES // N_WINDOWS
        runs = [(i, a, b) for i, s in enumerate(segs) for a, b in runs_of(s.train) if b - a >= w + WINDOW_PRE + 6]
        if not runs:
            return None
        total = sum(b - a for _, a, b in runs)
        windows = []
        for j in range(N_WINDOWS):
            target = (j + 0.5) / N_WINDOWS * total
            for i, a, b in runs:
                if target < b - a:
                    start = int(min(max(a + target - w / 2, a + WINDOW_PRE + 6), b - w))
                    windows.append((i, start, w))
                    break
                target -= b - a
        return cls(segs, intersample, windows)

    def _mode_responses(self, plant, w: int) -> np.ndarray:
        """(w, 2 n_modes): each mode's displacement after a unit q or q' at the window's start."""
        from nanocal.sim.discretise import hold_ramp

        Ts = 1.0 / self.segs[0].fs
        cols = []
        for om, z, _ in plant.modes:
            F, _, _ = hold_ramp(np.array([[0.0, 1.0], [-om * om, -2.0 * z * om]]), np.zeros(2), Ts)  # the free response
            out = np.empty((w, 2))
            row = np.array([1.0, 0.0])
            for k in range(w):
                out[k] = row
                row = row @ F
            cols.append(out)
        return np.hstack(cols) if cols else np.zeros((w, 0))

    def residual(self, model: StageModel, substeps: int | None = None) -> np.ndarray:
        from nanocal.sim.plant import compile_plant, measurement_row, propagate_many

        plant = compile_plant(model)
        n = plant.n_state
        dv = self.dx * model.linear.characteristic_rate_rad_s
        # x and v (an error of the coil current's start acts as a velocity kick: the v column holds it)
        perturb = [(0, self.dx), (1, dv)]
        pieces = []
        for (i, a, w), (x0, v0, u0) in zip(self.windows, self.x0):
            s0 = np.zeros(n)
            s0[0], s0[1], s0[2] = x0, v0, plant.amplifier_gain_A_per_V * u0  # (x, v, i); modes at rest
            u = self.segs[i].u[a - WINDOW_PRE: a + w]
            pieces.append((u, s0))
            for j, d in perturb:
                sp = s0.copy()
                sp[j] += d
                pieces.append((u, sp))
        Ts = 1.0 / self.segs[0].fs
        states = propagate_many(plant, pieces, Ts, intersample=self.intersample, substeps=substeps)
        C = measurement_row(plant)
        w_max = max(w for _, _, w in self.windows)
        modes = self._mode_responses(plant, w_max)
        out = []
        k = 1 + len(perturb)
        for j, (i, a, w) in enumerate(self.windows):
            ys = [st[WINDOW_PRE:] @ C for st in states[k * j: k * (j + 1)]]
            r = self.segs[i].y[a: a + w] - ys[0]
            cols = [(yp - ys[0]) / d for yp, (_, d) in zip(ys[1:], perturb)]
            Phi = np.column_stack(cols + [modes[:w]]) if modes.shape[1] else np.column_stack(cols)
            if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(r))):  # a candidate that diverged
                out.append(np.full(w, np.nan))
                continue
            out.append(r - _projection(Phi, r))
        return np.concatenate(out)


PROJECTION_RCOND = 1e-3  # directions of the initial-state response weaker than this (relative) are not fitted


def _projection(Phi: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The part of r in the span of Phi's columns, over the well-determined directions only: columns of
    nearly the same shape (a mode near the main one) would make the projection, and so the residual,
    jump with tiny changes of the parameters."""
    norms = np.linalg.norm(Phi, axis=0)
    keep = norms > 0
    if not keep.any():
        return np.zeros_like(r)
    U, sv, _ = np.linalg.svd(Phi[:, keep] / norms[keep], full_matrices=False)
    U = U[:, sv > PROJECTION_RCOND * sv[0]]
    return U @ (U.T @ r)


# ---- fitting one candidate -----------------------------------------------------------------------


@dataclass
class _Solution:
    z: np.ndarray
    cost: float  # 0.5 * sum of the scaled residual's squares
    jac: np.ndarray  # of the scaled residual
    scale: float


_POOL = None


def _pool():
    """Threads for the Jacobian's columns (the simulation kernels release the GIL)."""
    global _POOL
    if _POOL is None:
        import os
        from concurrent.futures import ThreadPoolExecutor

        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        _POOL = ThreadPoolExecutor(max_workers=max(1, min(n, 8)), thread_name_prefix="nanocal-jac")
    return _POOL


class _Problem:
    """The residual and its forward-difference Jacobian (scipy's '2-point' steps), the Jacobian's columns
    simulated in parallel; the residual at the point is the one least_squares evaluated just before."""

    def __init__(self, resid, diff_step: float):
        self.resid = resid
        self.diff_step = diff_step
        self._last = (None, None)

    def fun(self, z):
        r = self.resid(z)
        self._last = (np.array(z, dtype=float), r)
        return r

    def jac(self, z):
        z = np.asarray(z, dtype=float)
        zl, f0 = self._last
        if zl is None or not np.array_equal(zl, z):
            f0 = self.resid(z)
        steps = self.diff_step * np.where(z >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(z))

        def column(i):
            zi = z.copy()
            zi[i] += steps[i]
            return (self.resid(zi) - f0) / (zi[i] - z[i])

        return np.column_stack(list(_pool().map(column, range(z.size))))


def _least_squares(resid, starts: list[np.ndarray], scale: float, max_nfev: int, diff_step: float,
                   tol: float) -> _Solution | None:
    from scipy.optimize import least_squares

    best = None
    for z0 in starts:
        prob = _Problem(resid, diff_step)
        try:
            sol = least_squares(prob.fun, z0, jac=prob.jac, method="trf", x_scale="jac", max_nfev=max_nfev,
                                ftol=tol, xtol=tol, gtol=tol)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        return None
    return _Solution(best.x, float(best.cost), best.jac, scale)


def _objective(build: Callable[[np.ndarray], StageModel], data, scale: float):
    """The scaled residual as a function of a candidate's internal parameters. The RK4 substeps are held
    at what the first model evaluated needs (more only when a model needs more than twice that): a count
    that followed every parameter would make the residual jump where it changes, and a finite-difference
    Jacobian across such a jump is wrong (the fit then stalls short of its optimum). A model that needs
    MAX_SUBSTEP_GROWTH times the start's substeps gets the penalty residual instead of a slow simulation."""
    from nanocal.sim.plant import compile_plant, required_substeps

    held: dict[str, int] = {}
    Ts = 1.0 / data.segs[0].fs
    u_max = max(float(np.max(np.abs(s.u))) for s in data.segs)

    def resid(z):
        try:
            m = build(z)
            need = required_substeps(compile_plant(m), Ts, u_max, data.intersample)
        except (ValueError, InputError, OverflowError):
            return np.full(data.n, 1e3)
        if need > MAX_SUBSTEPS:  # a stiffness or rate far beyond what the sample rate resolves
            return np.full(data.n, 1e3)
        if "n" not in held:
            held["n"] = held["start"] = need
        if need > MAX_SUBSTEP_GROWTH * held["start"]:  # far from any plausible correction, and slow to simulate
            return np.full(data.n, 1e3)
        if need > 2 * held["n"]:
            held["n"] = need
        r = data.residual(m, max(need, held["n"])) / scale
        return np.where(np.isfinite(r), r, 1e3)

    return resid


def _fit(cand: Candidate, base: StageModel, data, starts: list[np.ndarray], max_nfev: int,
         tol: float) -> _Solution | None:
    scale = float(np.std(data.target)) or 1.0
    return _least_squares(_objective(lambda z: cand.build(base, z), data, scale), starts, scale, max_nfev,
                          cand.diff_step, tol)


@dataclass
class CandidateFit:
    """A candidate refitted on all the training samples, then judged with the iteration's noise model."""

    name: str
    cand: Candidate
    z: np.ndarray
    params: dict
    model: StageModel
    n_params: int  # parameters fitted on these records in all (m, c, k, earlier effects', its own)
    e_train: np.ndarray  # raw residuals
    e_held: np.ndarray
    fit_train: float
    fit_val: float
    sol: _Solution
    uncertainty: dict = field(default_factory=dict)
    delta_bic: float = float("nan")
    held_out_gain: float = float("nan")
    fit_gain: float = float("nan")  # held-out fit % over the current model's [points]
    significance: float | None = None  # contrast / its standard deviation
    linear_change: float = 0.0  # largest relative change of m, c, k against the current model
    #: the model the candidate was added to when that was not the current one (the equation-error start)
    base: StageModel | None = None


def _evaluate(model: StageModel, full: _FullData) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(training residual, held-out residual, simulated outputs) of a model."""
    sims = full.simulate(model)
    ys = [s.y for s in full.segs]
    e = [y - yh for y, yh in zip(ys, sims)]
    return full.train.take(e), full.held.take(e), sims


def _linear_change(base: StageModel, model: StageModel) -> float:
    """The largest relative change of m, c and the plant's stiffness from base to model."""
    lin0, lin1 = base.linear, model.linear
    return float(max(abs(lin1.mass_kg / lin0.mass_kg - 1),
                     abs(lin1.damping_Ns_per_m / max(lin0.damping_Ns_per_m, 1e-300) - 1),
                     abs(_plant_stiffness(model) / _plant_stiffness(base) - 1) if _plant_stiffness(base) > 0 else 0.0))


def _refit(cand: Candidate, base: StageModel, full: _FullData, z0: np.ndarray, n_params: int,
           max_nfev: int = 50) -> CandidateFit | None:
    sol = _fit(cand, base, full, [z0], max_nfev, 1e-10)
    if sol is None:
        return None
    model = cand.build(base, sol.z)
    e_t, e_h, _ = _evaluate(model, full)
    change = _linear_change(base, model)
    return CandidateFit(cand.name, cand, sol.z, cand.report(base, sol.z), model, n_params, e_t, e_h,
                        fit_percent(full.y_train, full.y_train - e_t), fit_percent(full.y_held, full.y_held - e_h), sol,
                        linear_change=float(change))


def _delta_std(values: Callable[[np.ndarray], dict], z: np.ndarray, cov: np.ndarray) -> dict:
    """One standard deviation of each of the named quantities values(z), by the delta method."""
    base = values(z)
    grads = []
    for i in range(z.size):
        h = 1e-6 * max(1.0, abs(z[i]))
        dz = np.zeros(z.size)
        dz[i] = h
        grads.append((values(z + dz), h))
    out = {}
    for key, val in base.items():
        if isinstance(val, str):  # a text parameter (force_term's term) has no spread
            continue
        g = np.array([(r[key] - val) / h for r, h in grads])
        out[key] = float(math.sqrt(max(g @ cov @ g, 0.0)))
    return out


def _param_std(report: Callable[[np.ndarray], dict], z: np.ndarray, cov: np.ndarray,
               extra: Callable[[dict], float] | None = None) -> tuple[dict, float | None]:
    """One standard deviation of each reported parameter (and of `extra` of them)."""
    if extra is None:
        return _delta_std(report, z, cov), None
    std = _delta_std(lambda zz: {**report(zz), None: extra(report(zz))}, z, cov)
    return {k: v for k, v in std.items() if k is not None}, std[None]


def _judge(fit: CandidateFit, base: StageModel, cur_train: np.ndarray, cur_held: np.ndarray, p_cur: int,
           noise: NoiseModel, full: _FullData, ev: Evidence) -> None:
    """Fill in the candidate's criterion values against the current model, with the fixed noise model."""
    lr_c, n_w = noise.log_rss(fit.e_train, full.train.slices)
    lr_0, _ = noise.log_rss(cur_train, full.train.slices)
    fit.delta_bic = n_w * (lr_c - lr_0) + (fit.n_params - p_cur) * math.log(max(n_w, 2))
    lh_c, n_h = noise.log_rss(fit.e_held, full.held.slices)
    lh_0, _ = noise.log_rss(cur_held, full.held.slices)
    fit.held_out_gain = 0.5 * n_h * (lh_0 - lh_c)  # log-likelihood gain on the held-out blocks
    fit.fit_gain = fit.fit_val - fit_percent(full.y_held, full.y_held - cur_held)
    try:
        cov_s = sandwich_covariance(fit.sol.jac, fit.e_train / fit.sol.scale, noise, full.train.slices)
        contrast = None if fit.cand.contrast is None else (lambda p: fit.cand.contrast(p, ev))
        fit.uncertainty, c_std = _param_std(lambda zz: fit.cand.report(base, zz), fit.sol.z, cov_s, contrast)
        if contrast is not None:
            c = contrast(fit.params)
            fit.significance = float(c / c_std) if c_std and c_std > 0 else 0.0  # no spread: nothing shown
    except (np.linalg.LinAlgError, ValueError):
        fit.uncertainty = {}
        fit.significance = 0.0 if fit.cand.contrast is not None else None


def _passes(fit: CandidateFit) -> bool:
    """The criterion (module docstring): evidence on the training blocks and on the held-out ones, an
    own parameter beyond noise, and a size that matters."""
    own = fit.linear_change > LINEAR_TOLERANCE if fit.cand.contrast is None else fit.significance > SIGNIFICANCE
    return (fit.delta_bic < -MIN_BIC_GAIN and fit.held_out_gain > MIN_HELD_OUT_GAIN and fit.fit_gain > MIN_FIT_GAIN
            and own)


N_REFINE = 2  # the best screened candidates refitted on all the training samples
CLEAR_SCREEN_MARGIN = 200.0  # screening BIC lead beyond which the runner-up is not refitted
MIN_SAMPLES = 2000
SCREEN_NFEV = 15  # function evaluations per starting point when screening (a ranking, not the answer)


# ---- the loop ----------------------------------------------------------------------------------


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
    sol = _least_squares(resid, [w0], scale, max_nfev, min(a.cand.diff_step for a in accepted) if accepted else 1e-6,
                         1e-10)
    r_cur = resid(w0)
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
        e_t = full.residual(model) / scale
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


def _screen(cands: list[Candidate], accepted: list[_Accepted], current: StageModel, ev: Evidence, screen_data,
            undecidable: list[str], p_cur: int, progress: Progress | None) -> list[tuple[float, Candidate, np.ndarray]]:
    """Fit every admissible candidate on the screening data. Returns (score, candidate, z), best first,
    of those whose score (N ln(RSS/N) + p ln N of the extra parameters) beats the current model's by
    more than MIN_BIC_GAIN: the others cannot pass the criterion on all the data either."""
    r0 = screen_data.residual(current)
    n = screen_data.n
    score0 = n * math.log(max(float(r0 @ r0), 1e-300) / n)
    screened = []
    for j, cand in enumerate(cands):
        if any(a.cand.key == cand.key for a in accepted) and (not cand.repeatable or cand.variant):
            continue
        if cand.name == LINEAR and accepted:
            continue  # the joint refit has re-fitted m, c and k already
        why = cand.precondition(ev, current)
        if why is not None:
            if why not in undecidable:
                undecidable.append(why)
            continue
        starts = cand.starts(ev, current)
        if len(starts) > 1:  # several starting points: screening goes on from the one that already fits best
            obj = _objective(lambda z: cand.build(current, z), screen_data, 1.0)
            starts = [min(starts, key=lambda z: float(np.sum(obj(z) ** 2)))]
        sol = _fit(cand, current, screen_data, starts, SCREEN_NFEV, 1e-8)
        notify(progress, f"screened {cand.name}", (j + 1) / len(cands))
        if sol is not None:
            rss = 2 * sol.cost * sol.scale**2
            score = n * math.log(max(rss, 1e-300) / n) + _extra_params(cand, p_cur) * math.log(n)
            if score < score0 - MIN_BIC_GAIN:
                screened.append((score - score0, cand, sol.z))
    screened.sort(key=lambda t: t[0])
    return screened


def _candidate_record(c: CandidateFit) -> dict:
    return {"effect": c.name, **({"term": c.cand.variant} if c.cand.variant else {}), "delta_bic": c.delta_bic, "held_out_log_likelihood_gain": c.held_out_gain,
            "fit_train_percent": c.fit_train, "fit_validation_percent": c.fit_val,
            "fit_gain_points": c.fit_gain, "linear_change": c.linear_change,
            "significance_sigma": c.significance, "significance_of": c.cand.contrast_text or None,
            "passes": _passes(c), "params": c.params, "uncertainty": c.uncertainty}


def _choose(fits: list[CandidateFit]) -> CandidateFit | None:
    """The best passing candidate, unless it is not significantly better than m, c, k alone."""
    passing = [f for f in fits if _passes(f)]
    best = passing[0] if passing else None
    simplest = [f for f in fits if f.name == LINEAR]
    if best is not None and simplest and best.name != LINEAR and simplest[0].delta_bic - best.delta_bic < MIN_BIC_GAIN:
        best = simplest[0] if _passes(simplest[0]) else None
    return best


def _prefer_catalogue(catalogue_best: "CandidateFit | None", best: "CandidateFit | None") -> "CandidateFit | None":
    """The catalogue's winner unless a force term is better by the BIC margin (m, c, k alone always yields
    to a better term: _choose decided that already)."""
    if (catalogue_best is None or catalogue_best.name == LINEAR or best is None or best.name != "force_term"
            or best.delta_bic < catalogue_best.delta_bic - MIN_BIC_GAIN):
        return best
    return catalogue_best


class _Search:
    """The state of the diagnosis between iterations: the model so far, its residuals and evidence."""

    def __init__(self, model: StageModel, segs: list[Segment], generic: bool, intersample: str):
        self.orig, self.segs, self.generic = model, segs, generic
        self.full = _FullData(segs, intersample, model)
        self.screen_data = _WindowData.spread(segs, intersample) or self.full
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

    def fit_now(self) -> float:
        return fit_percent(self.y_all, np.concatenate(self.yhat))

    def _refits(self, screened, progress: Progress | None, skip: int = 0) -> list[CandidateFit]:
        """The best screened candidates refitted on all the training samples: the runner-up too unless
        screening left no doubt; re-fitting m, c, k alone is the simplest explanation: always a contender
        while it is one. ``skip``: the first ``skip`` screened were refitted already; the next N_REFINE are."""
        if skip:
            refit = [t for t in screened[skip:] if t[1].name != LINEAR][:N_REFINE]
        else:
            n_ref = N_REFINE if len(screened) < 2 or screened[1][0] - screened[0][0] < CLEAR_SCREEN_MARGIN else 1
            refit = screened[:n_ref] + [t for t in screened[n_ref:] if t[1].name == LINEAR]
        fits: list[CandidateFit] = []
        for j, (_, cand, z) in enumerate(refit):
            got = _refit(cand, self.current, self.full, z, self.p_cur + _extra_params(cand, self.p_cur))
            notify(progress, f"refitted {cand.name}", (j + 1) / len(refit))
            if got is not None:
                fits.append(got)
        return fits

    def remaining_now(self) -> dict:
        """What remains in the current model's held-out residual (see ``remaining``; once per model)."""
        if getattr(self, "_remaining_of", None) is not self.current:
            self._remaining = remaining(self.current, self.segs, self.yhat, self.ev, self.full.intersample)
            self._remaining_of = self.current
        return self._remaining

    def _stage(self, cands: list[Candidate], noise: "NoiseModel | None", progress: Progress | None):
        """(screened, refitted and judged fits, the noise model) of one stage of candidates; the noise
        model is the one given, or (None) made from the best refitted candidate's residual."""
        screened = _screen(cands, self.accepted, self.current, self.ev, self.screen_data, self.undecidable,
                           self.p_cur, part(progress, 0.0, 0.7))
        fits = self._refits(screened, part(progress, 0.7, 0.9))
        if fits and noise is None:  # the noise model of this iteration, then held fixed for every candidate
            best_raw = min(fits, key=lambda f: float(f.e_train @ f.e_train))
            noise = NoiseModel.fit(best_raw.e_train, self.full.train.slices)
        for f in fits:
            _judge(f, self.current, self.cur_train, self.cur_held, self.p_cur, noise, self.full, self.ev)
        if noise is not None and not any(_passes(f) and f.name != LINEAR for f in fits) \
                and self.remaining_now()["structured"]:
            # screening ranks on short windows; what led there may not hold over whole records: the next ones
            done = {id(f.cand) for f in fits}
            n_done = next((i for i, t in enumerate(screened) if id(t[1]) not in done and t[1].name != LINEAR), len(screened))
            more = self._refits(screened, part(progress, 0.9, 0.95), skip=max(n_done, 1))
            for f in more:
                _judge(f, self.current, self.cur_train, self.cur_held, self.p_cur, noise, self.full, self.ev)
            fits += more
        if noise is not None and not any(_passes(f) and f.name != LINEAR for f in fits) \
                and self.remaining_now()["structured"]:
            fits += self._equation_error_refits(screened, noise)
        return screened, fits, noise

    def _equation_error_refits(self, screened, noise: "NoiseModel") -> list[CandidateFit]:
        """The best screened force-shaped candidates refitted once more, each added to the model re-estimated
        by equation error with it (equation_error_base): a start the simulation from rest cannot mislead."""
        out = []
        for _, cand, _z in [t for t in screened if t[1].shape is not None][:N_REFINE]:
            got = equation_error_base(self.current, cand, self.segs)
            if got is None:
                continue
            base, value = got
            z0 = np.zeros(cand.n_params)
            z0[cand.own_from] = cand.from_value(base, value)
            fit = _refit(cand, base, self.full, z0, self.p_cur + _extra_params(cand, self.p_cur))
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
        self.accepted.append(_Accepted(best.cand, np.asarray(best.z[best.cand.own_from:], dtype=float),
                                       best.cand.signature(self.ev, best.params), self.fit_now(), float("nan")))
        self.current, self.params, self.unc, self.p_cur = _joint_refit(self.orig, self.accepted, best.model, self.full,
                                                                      noise)
        self.cur_train, self.cur_held, self.yhat = _evaluate(self.current, self.full)
        self.accepted[-1].fit_after = self.fit_now()
        self.iterations[-1]["after_joint_refit"] = {"fit_percent": self.accepted[-1].fit_after, "params": self.params}
        self.ev = gather_evidence(self.current, self.segs, self.yhat)

    def effects(self) -> list[dict]:
        """The accepted effects as reported (the other form of the vocabulary added where there is one)."""
        out = []
        for a, pr, un in zip(self.accepted, self.params, self.unc):
            if a.cand.other_form is not None:
                pr, un = a.cand.other_form(pr, un, self.current)
            out.append({"effect": a.cand.name, "params": dict(pr), "uncertainty": dict(un),
                        "fit_percent": {"before": a.fit_before, "after": a.fit_after}, "signature": a.signature,
                        **({"meaning": a.cand.meaning} if a.cand.meaning else {})})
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
             progress: Progress | None = None) -> "DiagnoseResult":
    """Find the effects the model misses in the records (see the module docstring).

    records: nanocal.records.Record objects (open or closed loop: the model is driven with their
    voltage_V); generic: the records are not from the rig (any units; the cubic candidate is a
    Duffing term); progress: ``progress(text, fraction)`` as the work goes on.
    """
    from nanocal.analysis.response import check_record as check_responds

    check_options(intersample=intersample, max_effects=max_effects)
    segs, model = _prepare(records, model, generic)
    # a position that does not respond to its input holds nothing to diagnose
    for rec in (records if isinstance(records, (list, tuple)) else [records]):
        check_responds(rec)
    notify(progress, "simulating the model as given", 0.0)
    search = _Search(model, segs, generic, intersample)
    silent = [s.name for s in segs if not responds(s)]
    if silent:
        search.undecidable.append(f"{', '.join(silent)}: position_m does not respond to voltage_V (their coherence "
                                  f"stays below {MIN_COHERENCE:g} at every frequency): the record holds noise, nothing "
                                  "to diagnose")
        max_effects = 0
    for it in range(max_effects):
        step = part(progress, it / max_effects, (it + 1) / max_effects, f"effect {it + 1}: ")
        if not search.iteration(it, step):
            break
    notify(progress, "done", 1.0)
    fit0 = fit_percent(search.y_all, np.concatenate(search.yhat0))
    states = search.full.initial_states(search.current)
    notify(progress, "what remains", 1.0)
    rem = search.remaining_now()
    if not search.accepted and rem["structured"]:
        rem["statement"] = "no effect named, but " + rem["statement"]
    return DiagnoseResult(effects=search.effects(), model=search.current, remaining=rem,
                          fit_percent={"before": fit0, "after": search.fit_now()}, model_before=model,
                          iterations=search.iterations, undecidable=search.undecidable,
                          evidence_before=search.ev0, evidence_after=search.ev, segments=segs,
                          yhat_before=search.yhat0, yhat_after=search.yhat, generic=generic,
                          initial_states=states, warnings=_state_warnings(segs, states))


def _state_warnings(segs: list[Segment], states: list[dict]) -> list[str]:
    """A warning for each record that does not start at rest (simulated from an estimated state)."""
    return [f"{s.name}: does not start at rest (Wald test p = {st['p_value']:.3g} < {st['level']:g}); every model is "
            "simulated on it from an estimated initial state (as MATLAB's compare), for the diagnosed model "
            f"position {st['position_m']:.4g} m, velocity {st['velocity_mps']:.4g} m/s"
            for s, st in zip(segs, states) if st["state"] == "estimated"]


run_diagnosis = diagnose  # the name nanocal bench times (and earlier code called)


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


# ---- the result ----------------------------------------------------------------------------------


@dataclass
class DiagnoseResult:
    """What the diagnosis found: ``effects`` (in the order found, as `nanocal diagnose` reports them),
    ``model`` (the diagnosed StageModel), ``fit_percent`` ({"before", "after"} on all the samples), and
    what they rest on (the iterations, the evidence, the simulated outputs)."""

    effects: list[dict]  # {"effect", "params", "uncertainty", "fit_percent": {"before", "after"}, "signature"}
    model: StageModel
    fit_percent: dict
    model_before: StageModel
    iterations: list[dict]
    undecidable: list[str]
    evidence_before: Evidence
    evidence_after: Evidence
    segments: list[Segment]
    yhat_before: list[np.ndarray]
    yhat_after: list[np.ndarray]
    generic: bool = False
    #: per record: "rest" or "estimated", the diagnosed model's initial state, the test (see _StartState)
    initial_states: list[dict] = field(default_factory=list)
    #: after the last effect: does the held-out residual still carry structure beyond the noise model, and where
    remaining: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def held_out(self) -> dict:
        """The held-out blocks and how well the model as given and the diagnosed one simulate them."""
        segs = self.segments
        y = np.concatenate([s.y[s.held_out] for s in segs])

        def rms(yh):
            e = y - np.concatenate([h[s.held_out] for s, h in zip(segs, yh)])
            return float(np.sqrt(np.mean(e**2)))

        yb = np.concatenate([h[s.held_out] for s, h in zip(segs, self.yhat_before)])
        ya = np.concatenate([h[s.held_out] for s, h in zip(segs, self.yhat_after)])
        return {"blocks": f"the tenths {', '.join(str(b + 1) for b in HELD_OUT_BLOCKS)} of each record",
                "records": [{"name": s.name, "samples": [list(r) for r in runs_of(s.held_out)]} for s in segs],
                "rms_error_before": rms(self.yhat_before), "rms_error_after": rms(self.yhat_after),
                "fit_percent_before": fit_percent(y, yb), "fit_percent_after": fit_percent(y, ya)}

    def to_dict(self) -> dict:
        """The keys the diagnose command prints as JSON (the command adds "model_file", where it saved the model)."""
        ev = self.evidence_before
        return {
            "effects": [dict(e, params=dict(e["params"]), uncertainty=dict(e["uncertainty"]),
                             fit_percent=dict(e["fit_percent"])) for e in self.effects],
            "fit_percent": dict(self.fit_percent),
            "held_out": self.held_out(),
            "iterations": [dict(it) for it in self.iterations],
            "undecidable": list(self.undecidable),
            "evidence": {
                "residual_peaks_Hz": ev.residual_peaks_Hz,
                "excited_band_Hz": list(ev.excited_band_Hz),
                "max_abs_position_m": ev.max_abs_x,
                "residual_force_by_velocity_sign_N": ev.by_velocity,
                "residual_rms_by_time_m": ev.by_time["segment_rms_m"],
            },
            "records": [{"name": s.name, "n_samples": int(s.y.size), "n_train": s.n_train,
                         **({"initial_state": dict(st)} if st is not None else {})}
                        for s, st in zip(self.segments, self.initial_states or [None] * len(self.segments))],
            "criterion": {
                "noise_model": f"AR({AR_ORDER}) of the best refitted candidate's residual, fixed for every candidate "
                               "of an iteration",
                "bic": "N ln(innovation RSS / N) + p ln N on the training blocks",
                "min_bic_gain": MIN_BIC_GAIN, "min_held_out_log_likelihood_gain": MIN_HELD_OUT_GAIN,
                "min_fit_gain_points": MIN_FIT_GAIN, "significance_sigma": SIGNIFICANCE,
                "linear_tolerance": LINEAR_TOLERANCE, "train_fraction": TRAIN_FRACTION,
            },
            "remaining": dict(self.remaining),
        }

    def figures(self) -> list[FigureItem]:
        """Measured against simulated, the FRFs (when the record is coherent enough), the residual
        spectrum, and the residual force against position and velocity, before and after."""
        items = [_fig_measured_vs_simulated(self), _fig_frf(self), _fig_residual_spectrum(self),
                 _fig_residual_vs_position_velocity(self), _fig_force_terms(self)]
        return [it for it in items if it is not None]


def _units(r: DiagnoseResult, values_m=None) -> tuple[float, str]:
    """(factor, unit) of a length axis: nm, µm or mm by the scale of ``values_m``; record units if generic."""
    from nanocal.plotting import length_unit

    if r.generic:
        return 1.0, "record units"
    return length_unit(r.segments[0].y if values_m is None else values_m)


def _fig_measured_vs_simulated(r: DiagnoseResult) -> FigureItem:
    s0 = r.segments[0]
    t = np.arange(s0.y.size) / s0.fs
    yb, ya = r.yhat_before[0], r.yhat_after[0]
    ys, yunit = _units(r, s0.y)
    (bs, bunit), (as_, aunit) = _units(r, s0.y - yb), _units(r, s0.y - ya)
    fig, axes = new_figure(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(t, s0.y * ys, "b-", lw=0.6, label="measured")
    axes[0].plot(t, yb * ys, "r--", lw=0.6, label="model as given")
    axes[0].plot(t, ya * ys, "g:", lw=0.8, label="diagnosed model")
    axes[0].set_ylabel(f"position_m [{yunit}]")
    axes[1].plot(t, (s0.y - yb) * bs, "r-", lw=0.5)
    axes[1].set_ylabel(f"residual before [{bunit}]")
    axes[2].plot(t, (s0.y - ya) * as_, "g-", lw=0.5)
    axes[2].set_ylabel(f"residual after [{aunit}]")
    axes[2].set_xlabel("time_s [s]")
    for ax in axes:
        for j, (a, b) in enumerate(runs_of(s0.held_out)):
            ax.axvspan(a / s0.fs, b / s0.fs, color="0.85", lw=0, label="held out" if ax is axes[0] and j == 0 else None)
    axes[0].legend(fontsize=8)
    fp = r.fit_percent
    return FigureItem("measured_vs_simulated", "Measured and simulated, before and after",
                      f"{s0.name}: the grey blocks are held out (never fitted; {TRAIN_FRACTION:.0%} of the samples are "
                      f"training). Fit {fp['before']:.3f} % before, {fp['after']:.3f} % after.", fig)


def _fig_frf(r: DiagnoseResult) -> FigureItem | None:
    """By frequency: the measured FRF against the model's (the same H1 estimate of the simulated output)."""
    from nanocal.analysis.frequency import h1_estimate
    from nanocal.plotting import bode_axes, magnitude_db

    s0 = r.segments[0]
    meas = h1_estimate(s0.u, s0.y, s0.fs)
    band = (meas.frequency_Hz > 1.0) & (meas.coherence > 0.8)
    if band.sum() <= 3:
        return None
    fig, axes = new_figure(2, 1, figsize=(8, 6), sharex=True)
    f = meas.frequency_Hz[band]
    for resp, style, label in ((meas.response, "k-", "measured"),
                               (h1_estimate(s0.u, r.yhat_before[0], s0.fs).response, "r--", "model as given"),
                               (h1_estimate(s0.u, r.yhat_after[0], s0.fs).response, "g:", "diagnosed model")):
        axes[0].plot(f, magnitude_db(resp[band]), style, lw=0.9, label=label)
        axes[1].plot(f, np.degrees(np.unwrap(np.angle(resp[band]))), style, lw=0.9)
    bode_axes(axes[0], axes[1], "record unit / input unit" if r.generic else "m/V")
    axes[0].legend(fontsize=8)
    return FigureItem("frf", "Measured FRF against the model's, before and after",
                      f"{s0.name}: H1 estimates of voltage_V -> position_m, measured and simulated with the same input "
                      "(coherence above 0.8 shown).", fig)


def _fig_residual_spectrum(r: DiagnoseResult) -> FigureItem:
    from scipy import signal

    from nanocal.plotting import legend

    fs = r.segments[0].fs
    fig, ax = new_figure(1, 1, figsize=(8, 4))
    eb = np.concatenate([s.y - yh for s, yh in zip(r.segments, r.yhat_before)])
    ea = np.concatenate([s.y - yh for s, yh in zip(r.segments, r.yhat_after)])
    ys, yunit = _units(r, eb)
    nper = _welch_size(eb.size)
    f, pb = signal.welch(eb * ys, fs, nperseg=min(nper, eb.size))
    _, pa = signal.welch(ea * ys, fs, nperseg=min(nper, ea.size))
    pos = f > 0
    ax.loglog(f[pos], pb[pos], "r-", lw=0.7, label="before")
    ax.loglog(f[pos], pa[pos], "g-", lw=0.7, label="after")
    for pk in r.evidence_before.residual_peaks_Hz:
        ax.axvline(pk, color="r", lw=0.4, ls=":", label="residual peak (resonance candidate)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"residual PSD [{yunit}²/Hz]")
    legend(ax, fontsize=8)
    return FigureItem("residual_spectrum", "Residual spectrum before and after",
                      "Welch estimate; dotted lines: the peaks that pointed to resonance candidates.", fig)


def _binned(values: np.ndarray, force: np.ndarray, bins: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres, mean force) over equal-count bins of ``values``."""
    edges = np.unique(np.quantile(values, np.linspace(0, 1, bins + 1)))
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, max(edges.size - 2, 0))
    centres, means = [], []
    for j in range(edges.size - 1):
        sel = idx == j
        if sel.any():
            centres.append(0.5 * (edges[j] + edges[j + 1]))
            means.append(float(np.mean(force[sel])))
    return np.array(centres), np.array(means)


def _fig_force_terms(r: DiagnoseResult) -> FigureItem | None:
    """Where force terms were found: the residual force against position and against velocity, before and
    after, with each found term's force."""
    from nanocal.force_terms import TERMS

    found = [e for e in r.effects if e["effect"] == "force_term"]
    if not found:
        return None
    fig, axes = new_figure(1, 2, figsize=(9, 4))
    for ev, colour, label in ((r.evidence_before, "C3", "before"), (r.evidence_after, "C2", "after")):
        for ax, values in zip(axes, (ev.x, ev.v)):
            c, f = _binned(values, ev.residual_force_N)
            ax.plot(c, f, "o-", color=colour, ms=3, lw=0.8, label=f"residual force, {label}")
    ev = r.evidence_before
    for j, e in enumerate(found):
        term, coef = e["params"]["term"], e["params"]["coefficient"]
        for ax, values in zip(axes, (ev.x, ev.v)):
            c, f = _binned(values, coef * TERMS[term](ev.x, ev.v))
            ax.plot(c, f, "--", color=f"C{j + 4}", lw=1.2, label=f"found: {coef:.4g} × {term}")
    unit = "record units" if r.generic else "m"
    axes[0].set_xlabel(f"position [{unit}]")
    axes[1].set_xlabel(f"velocity [{unit}/s]")
    for ax in axes:
        ax.set_ylabel("mean residual force [N]" if not r.generic else "mean residual force [model's force unit]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return FigureItem("force_terms", "Force terms: residual force against position and velocity",
                      "The force the model misses, −(m e'' + c e' + k e), in twenty equal-count bins of the measured "
                      "position and velocity, before and after the diagnosis, beside the force of each term found "
                      "(on the spring's side: what the model gained). Flat and zero after: the terms explain it.", fig)


def _fig_residual_vs_position_velocity(r: DiagnoseResult) -> FigureItem:
    fig, axes = new_figure(1, 2, figsize=(9, 4))
    for ev, colour, label in ((r.evidence_before, "r", "before"), (r.evidence_after, "g", "after")):
        bp = ev.by_position
        axes[0].plot(np.array(bp["x_centres_m"]) * (1.0 if r.generic else 1e3), bp["mean_residual_force_N"],
                     colour + "o-", ms=3, lw=0.8, label=label)
        bv = ev.by_velocity
        axes[1].bar([0 if label == "before" else 0.35, 1 if label == "before" else 1.35],
                    [bv["mean_residual_force_negative_v_N"], bv["mean_residual_force_positive_v_N"]], width=0.3,
                    color=colour, label=label)
    axes[0].set_xlabel("position [record units]" if r.generic else "position [mm]")
    axes[0].set_ylabel("mean residual force [N]")
    axes[0].legend(fontsize=8)
    axes[1].set_xticks([0.17, 1.17], ["v < 0", "v > 0"])
    axes[1].set_ylabel("mean residual force [N]")
    axes[1].legend(fontsize=8)
    return FigureItem("residual_vs_position_velocity", "Residual force against position and velocity sign",
                      "The force the residual stands for, −(m e'' + c e' + k e) with e = measured − simulated and the "
                      "model's m, c and small-signal k (numerical derivatives): the force the model misses, to first "
                      "order. Mean in ten position bins and by the velocity's sign: a slope means a stiffness error, "
                      "a cubic shape hardening, different slopes either side asymmetry, a step between v < 0 and "
                      "v > 0 friction; flat and zero when the model explains the data.", fig)
