"""Identification of the linear second-order model (section 6.3, eq. 6.2-6.4).

The model is the continuous transfer function without zeros

    X(s)/V(s) = b0 / (s^2 + a1 s + a0)        (eq. 6.3; eq. 6.4 is the same with m = kf kd / b0)

fitted by the output-error criterion (the simulation error, as MATLAB's tfest with Focus
"simulation"): the sum of squares of y - yhat, where yhat is the model's exact response to the
recorded input from rest. "Exact" means for the input's intersample behaviour: the continuous
state space (A, B) is discretised with the matrix exponential for a held input (ZOH, the rig's
DAC) or for an input that ramps linearly between samples (FOH, a triangle hold: smooth generator
signals), with nanocal.sim.discretise, and the recursion is run sample by sample (a compiled loop
of nanocal.sim.kernels).

The output is linear in b0, so b0 (and an optional constant output offset) is solved by linear
least squares for every (a1, a0) (variable projection, with the exact Golub-Pereyra Jacobian).
The nonlinear parameters are log(omega_n) and log(zeta) (a0 = omega_n^2, a1 = 2 zeta omega_n):
positive by construction and well scaled whatever the units of the data. The sensitivities
d yhat / d a1, d yhat / d a0 are simulated with the model (the Frechet derivative of the matrix
exponential gives the derivatives of the discrete matrices), so the Jacobian costs one pass over
the data, not finite differences of whole simulations. Initial values need no guesses: an
equation-error (ARX) fit of a discrete second-order model converted to continuous time, and the
peak of the empirical frequency response as a fallback; the candidate with the lower
simulation error is the start.

All passes over the data (simulation with sensitivities, the Gram sums, the residual) are compiled
loops; scipy.optimize.least_squares works on the compressed problem (a (p+1)-vector and matrix
with the same J^T J, J^T r and r^T r as the N residuals, so its steps are the same), which keeps
a fit of 300 000 samples well under a second even where BLAS calls on long vectors are slow.

The covariance of the estimates is sigma^2 (J^T J)^-1 with J the Jacobian of yhat with respect to
(b0, a1, a0[, offset]) at the optimum and sigma^2 the residual variance with the degrees-of-freedom
correction; it assumes white residuals (see ``residual_analysis``). ``covariance_coloured`` is the
sandwich (J^T J)^-1 J^T R J (J^T J)^-1 with R the residuals' estimated autocovariance, which stays
honest when the noise entered before the plant (the rig's amplifier noise) and is then several
times larger.

``fit_physical`` gives the same fit in the stage's terms, m = kf kd / b0, c = a1 m, k = a0 m, or,
with the stiffness kept (the thesis's "new model with original stiffness", section 6.3), m and c
estimated with k fixed.

A record that does not start at rest (cut mid-motion) is simulated from an estimated initial state,
as MATLAB's compare does: the output is y_forced(u, from rest) + O x0 with O the free response of
(position, velocity) (``free_response``), linear in x0. Whether a record starts at rest is decided
by nanocal.analysis.metrics.rest_test (a Wald test of the least-squares x0 against 0 that allows for
the residual's colour); a record at rest keeps the fit from rest. A working record that is not is
refitted with x0 as two more linear parameters of the variable projection (not with the stiffness
kept: then b0 = kf kd/m is tied to a0 = k/m; m and c are fitted from rest and the state is estimated
for the fit % and the residuals only).

``identify(record, model, validation)`` is the whole identification of a record: the fit, the
residual test, the check on a validation record and the model with the identified linear part,
as an :class:`IdentifyResult` (its ``to_dict()`` and ``figures()`` are what ``nanocal identify``
reports).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nanocal.analysis.metrics import InitialStateTest, fit_percent, hac_covariance, rest_test
from nanocal.errors import Failure, InputError
from nanocal.sim.discretise import INTERSAMPLE, input_generator, sample_matrices, split_exponential
from nanocal.sim.kernels import _gram_kernel, _residual_kernel, _simulate_kernel

if TYPE_CHECKING:
    from nanocal.model import StageModel
    from nanocal.plotting import FigureItem
    from nanocal.records import Record

__all__ = [
    "INTERSAMPLE",
    "Fit",
    "IdentifyResult",
    "PhysicalFit",
    "check_excitation",
    "check_intersample",
    "discrete_frequency_response",
    "discretise",
    "fit_percent",
    "fit_physical",
    "fit_second_order",
    "free_response",
    "identify",
    "initial_state_entry",
    "residual_analysis",
    "simulate_tf",
]

#: a record must last at least this many periods of the identified natural frequency
MIN_PERIODS = 5.0
#: fewest samples a record may have for a fit of 3 parameters
MIN_SAMPLES = 50
#: a parameter whose standard deviation exceeds this fraction of its value is not determined
MAX_RELATIVE_STD = 1.0 / 3.0
#: a model that explains less than this (MATLAB fit, %) of the working output is no model
MIN_FIT_PERCENT = 5.0
_TF_NAMES = ("b0", "a1", "a0")


# ============================================================================================
# Discretisation and simulation
# ============================================================================================


def check_intersample(intersample: str) -> str:
    """``intersample`` if it is one of INTERSAMPLE; InputError (parameter "intersample") if not."""
    if intersample not in INTERSAMPLE:
        raise InputError(f"intersample must be zoh or foh, got {intersample!r}", parameter="intersample")
    return intersample


def _state_space(a1: float, a0: float) -> tuple[np.ndarray, np.ndarray]:
    """A = [[0, 1], [-a0, -a1]], B = [0, 1]: the states of 1/(s^2 + a1 s + a0) (b0 = 1)."""
    return np.array([[0.0, 1.0], [-a0, -a1]]), np.array([0.0, 1.0])


def discretise(a1: float, a0: float, fs_Hz: float, intersample: str = "zoh", *, derivatives: bool = False):
    """Exact discrete matrices of 1/(s^2 + a1 s + a0) for the given intersample behaviour.

    Returns (Phi, H0, H1) with x[k+1] = Phi x[k] + H0 u[k] + H1 u[k+1], y[k] = x[k][0]
    (ZOH: H1 = 0), from the exponential of nanocal.sim.discretise's input generator M. With
    ``derivatives=True`` also (dPhi, dH0, dH1), each stacked over (a1, a0): the Frechet
    derivatives of the matrix exponential, from the exponential of the block matrix
    [[M, dM/da1, dM/da0], [0, M, 0], [0, 0, M]] (its first block row is [exp M, d/da1, d/da0]).
    """
    from nanocal.sim.discretise import expm

    T = 1.0 / fs_Hz
    intersample = check_intersample(intersample)
    M = input_generator(*_state_space(a1, a0), T)

    def split(E):
        return sample_matrices(*split_exponential(E, 2), intersample)

    if not derivatives:
        return split(expm(M))
    big = np.zeros((12, 12))
    for i in range(3):
        big[4 * i:4 * i + 4, 4 * i:4 * i + 4] = M
    big[1, 5] = -T  # d(M[1, 1])/d a1
    big[1, 8] = -T  # d(M[1, 0])/d a0
    E = expm(big)
    Phi, H0, H1 = split(E[:4, :4])
    parts = [split(E[:4, 4:8]), split(E[:4, 8:12])]
    dPhi = np.stack([p[0] for p in parts])
    dH0 = np.stack([p[1] for p in parts])
    dH1 = np.stack([p[2] for p in parts])
    return (Phi, H0, H1), (dPhi, dH0, dH1)


_NO_D = (np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros((0, 2)))


def _unit_columns(u: np.ndarray, a1: float, a0: float, fs_Hz: float, intersample: str, sens: bool) -> np.ndarray:
    """[g, dg/da1, dg/da0] (or [g]) as one (N, 3) (or (N, 1)) array."""
    if sens:
        (Phi, H0, H1), (dPhi, dH0, dH1) = discretise(a1, a0, fs_Hz, intersample, derivatives=True)
        return _simulate_kernel(u, Phi, H0, H1, dPhi, dH0, dH1)
    Phi, H0, H1 = discretise(a1, a0, fs_Hz, intersample)
    return _simulate_kernel(u, Phi, H0, H1, *_NO_D)


def _impulse_columns(n: int, a1: float, a0: float, fs_Hz: float, intersample: str, sens: bool) -> list[np.ndarray]:
    """The output's response (with sens: and its derivatives, as _unit_columns) to a unit input at the
    second and at the first sample before the record, over the record's n samples: two free responses
    whose initial states (``_impulse_states``) span the state space."""
    out = []
    for j in (0, 1):
        imp = np.zeros(n + 2)
        imp[j] = 1.0
        out.append(_unit_columns(imp, a1, a0, fs_Hz, intersample, sens)[2:])
    return out


def _impulse_states(a1: float, a0: float, fs_Hz: float, intersample: str) -> np.ndarray:
    """(2, 2): the states (y, y') at the record's first sample that the two unit inputs of
    ``_impulse_columns`` leave (x[k+1] = Phi x[k] + H0 u[k] + H1 u[k+1], from rest)."""
    Phi, H0, H1 = discretise(a1, a0, fs_Hz, intersample)
    return np.column_stack([Phi @ H0, Phi @ H1 + H0])


def free_response(a1: float, a0: float, fs_Hz: float, n: int, intersample: str = "zoh") -> np.ndarray:
    """(n, 2): the output of b0/(s^2 + a1 s + a0) with no input from a unit initial position [m]
    (first column) and a unit initial velocity [m/s] (second), y[k] = [1, 0] Phi^k x0: the state of
    the model is (y, y') whatever b0, so the output is y_forced(u, from rest) + free_response @ x0."""
    Z = _impulse_columns(int(n), float(a1), float(a0), float(fs_Hz), intersample, False)
    R = np.column_stack([Z[0][:, 0], Z[1][:, 0]])
    return R @ np.linalg.inv(_impulse_states(float(a1), float(a0), float(fs_Hz), intersample))


def simulate_tf(b0: float, a1: float, a0: float, u, fs_Hz: float, intersample: str = "zoh") -> np.ndarray:
    """Exact response of b0/(s^2 + a1 s + a0) to the sampled input u, from rest (y[0] = 0).

    ``intersample`` "zoh": u held over each sample (DAC); "foh": u linear between samples.
    """
    u = np.ascontiguousarray(u, dtype=float)
    return b0 * _unit_columns(u, float(a1), float(a0), float(fs_Hz), intersample, False)[:, 0]


def discrete_frequency_response(b0: float, a1: float, a0: float, fs_Hz: float, f_Hz, intersample: str = "zoh"):
    """H(e^{j w T}) of the sampled model (what an FRF estimated from the samples shows)."""
    Phi, H0, H1 = discretise(a1, a0, fs_Hz, intersample)
    z = np.exp(2j * np.pi * np.asarray(f_Hz, dtype=float) / fs_Hz)
    # C (zI - Phi)^-1 (H0 + H1 z), C = [1, 0]; adj(zI - Phi) first row = [z - p11, p01]
    det = (z - Phi[0, 0]) * (z - Phi[1, 1]) - Phi[0, 1] * Phi[1, 0]
    v0 = H0[0] + H1[0] * z
    v1 = H0[1] + H1[1] * z
    return b0 * ((z - Phi[1, 1]) * v0 + Phi[0, 1] * v1) / det


# ============================================================================================
# Results
# ============================================================================================


@dataclass
class Fit:
    """An output-error fit of b0/(s^2 + a1 s + a0) (+ offset)."""

    b0: float
    a1: float
    a0: float
    covariance: np.ndarray  # 3x3 over (b0, a1, a0), one sigma^2 (J^T J)^-1
    offset: float  # constant output offset (0 unless estimated)
    offset_std: float  # its standard deviation (0 unless estimated)
    fit_percent: float
    yhat: np.ndarray = field(repr=False)
    residuals: np.ndarray = field(repr=False)
    converged: bool
    n_iterations: int
    message: str
    intersample: str = "zoh"
    sample_rate_Hz: float = float("nan")
    sigma: float = float("nan")  # residual standard deviation (dof-corrected)
    n_parameters: int = 3
    fixed: tuple[str, ...] = ()  # parameters held fixed (their variance is 0)
    #: 3x3 over (b0, a1, a0) allowing for coloured residuals (see _coloured_covariance)
    covariance_coloured: np.ndarray | None = field(default=None, repr=False)
    #: the initial state (position [m], velocity [m/s]) fitted with the model; None: from rest
    initial_state: np.ndarray | None = None

    @property
    def std(self) -> dict[str, float]:
        d = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        return dict(zip(_TF_NAMES, map(float, d)))

    @property
    def std_coloured(self) -> dict[str, float] | None:
        if self.covariance_coloured is None:
            return None
        d = np.sqrt(np.clip(np.diag(self.covariance_coloured), 0.0, None))
        return dict(zip(_TF_NAMES, map(float, d)))

    @property
    def natural_frequency_rad_s(self) -> float:
        """sqrt(a0) [rad/s]; 0 for an integrating plant (a0 = 0, no spring)."""
        return math.sqrt(max(self.a0, 0.0))

    @property
    def natural_frequency_Hz(self) -> float:
        return self.natural_frequency_rad_s / (2 * math.pi)

    @property
    def damping_ratio(self) -> float:
        """a1 / (2 sqrt(a0)); infinite for an integrating plant (no spring)."""
        return self.a1 / (2.0 * math.sqrt(self.a0)) if self.a0 > 0 else math.inf

    @property
    def static_gain(self) -> float:
        return self.b0 / self.a0 if self.a0 > 0 else math.inf

    def to_tf(self):
        import control

        return control.TransferFunction([self.b0], [1.0, self.a1, self.a0])


@dataclass
class PhysicalFit:
    """The fit in the stage's terms: m x'' + c x' + k x = kf kd v."""

    mass_kg: float
    damping_Ns_per_m: float
    stiffness_N_per_m: float
    covariance: np.ndarray  # 3x3 over (m, c, k); the row/column of a fixed k is 0
    gain_N_per_V: float
    stiffness_fixed: bool
    tf: Fit  # the same model as b0, a1, a0 with their (propagated) covariance
    covariance_coloured: np.ndarray | None = field(default=None, repr=False)

    @staticmethod
    def _std(cov) -> dict[str, float]:
        d = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        return {"mass_kg": float(d[0]), "damping_Ns_per_m": float(d[1]), "stiffness_N_per_m": float(d[2])}

    @property
    def std(self) -> dict[str, float]:
        return self._std(self.covariance)

    @property
    def std_coloured(self) -> dict[str, float] | None:
        return None if self.covariance_coloured is None else self._std(self.covariance_coloured)


# ============================================================================================
# Input checks and initial values
# ============================================================================================


def check_excitation(u, y, fs_Hz: float, source: str = "record") -> None:
    """Refuse (InputError naming ``source``) a record that cannot identify anything: too short, or
    an output that does not respond to its input (nanocal.analysis.response.check_response)."""
    from nanocal.analysis.response import check_arrays, check_response

    u, y = check_arrays(u, y, source)
    if not (np.isfinite(fs_Hz) and fs_Hz > 0):
        raise InputError(f"{source}: the sample rate must be > 0 Hz, got {fs_Hz!r}")
    if u.size < MIN_SAMPLES:
        raise InputError(f"{source}: {u.size} samples are too few to identify a second-order model "
                         f"(at least {MIN_SAMPLES})")
    check_response(u, y, fs_Hz, source)


def _check_length(omega_n: float, n: int, fs_Hz: float, source: str) -> None:
    duration = n / fs_Hz
    periods = duration * omega_n / (2 * math.pi)
    if periods < MIN_PERIODS:
        raise InputError(
            f"{source}: the record lasts {duration:.4g} s, {periods:.3g} periods of the main mode "
            f"({omega_n / (2 * math.pi):.4g} Hz); at least {MIN_PERIODS:g} periods "
            f"({MIN_PERIODS * 2 * math.pi / omega_n:.4g} s) are needed"
        )


def _arx_start(u: np.ndarray, y: np.ndarray, fs_Hz: float, intersample: str) -> tuple[float, float] | None:
    """(omega_n, zeta) from an equation-error fit of a discrete second-order model, or None."""
    n = y.size
    cols = [-y[1:n - 1], -y[0:n - 2], u[1:n - 1], u[0:n - 2]]
    if intersample == "foh":
        cols.append(u[2:n])
    X = np.stack(cols, axis=1)
    target = y[2:n]
    try:
        theta, *_ = np.linalg.lstsq(X, target, rcond=None)
    except np.linalg.LinAlgError:
        return None
    d1, d2 = theta[0], theta[1]
    z = np.roots([1.0, d1, d2])
    if not np.all(np.isfinite(z)) or np.any(np.abs(z) >= 1.0) or np.any(np.abs(z) == 0):
        return None
    if np.iscomplexobj(z) and abs(z[0].imag) > 0:
        s = np.log(z[0]) * fs_Hz
        wn = abs(s)
        zeta = -s.real / wn
    else:
        zr = np.real(z)
        if np.any(zr <= 0):
            return None
        s1, s2 = np.log(zr) * fs_Hz
        a1, a0 = -(s1 + s2), s1 * s2
        if a0 <= 0 or a1 <= 0:
            return None
        wn = math.sqrt(a0)
        zeta = a1 / (2 * wn)
    if not (np.isfinite(wn) and np.isfinite(zeta) and wn > 0 and zeta > 0):
        return None
    return float(wn), float(zeta)


def _frf_starts(u: np.ndarray, y: np.ndarray, fs_Hz: float) -> list[tuple[float, float]]:
    """(omega_n, zeta) candidates from the peak of the empirical FRF (H1, Welch)."""
    from nanocal.analysis.frequency import h1_estimate

    try:
        frf = h1_estimate(u, y, fs_Hz, segment_s=max(256, y.size // 8) / fs_Hz)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError):  # a degenerate spectrum: no candidate
        return []
    mag = frf.magnitude
    ok = np.isfinite(mag) & (frf.coherence > 0.3) & (frf.frequency_Hz < 0.45 * fs_Hz)
    if not ok.any():
        ok = np.isfinite(mag)
    if not ok.any():
        return []
    i = int(np.argmax(np.where(ok, mag, -np.inf)))
    f_peak = float(frf.frequency_Hz[i])
    half = mag[i] / math.sqrt(2)
    lo, hi = i, i
    while lo > 0 and mag[lo] > half:
        lo -= 1
    while hi < mag.size - 1 and mag[hi] > half:
        hi += 1
    zeta_bw = max((frf.frequency_Hz[hi] - frf.frequency_Hz[lo]) / (2 * f_peak), 1e-3)
    wn = 2 * math.pi * f_peak
    return [(wn, z) for z in (zeta_bw, 0.02, 0.1, 0.4)]


# ============================================================================================
# The output-error fit
# ============================================================================================


class _Problem:
    """Normalised data and the simulation of one record."""

    def __init__(self, u, y, fs_Hz, intersample, offset, state=False):
        self.state = state  # the initial state (y, y') estimated as two more linear parameters
        self.su = float(np.sqrt(np.mean(np.square(u)))) or 1.0
        self.sy = float(np.sqrt(np.mean(np.square(y - (y.mean() if offset else 0.0))))) or 1.0
        self.u = np.ascontiguousarray(u / self.su)
        self.y = np.ascontiguousarray(y / self.sy)
        self.fs = fs_Hz
        self.intersample = intersample
        self.offset = offset
        self.n = y.size

    def columns(self, a1, a0):
        """X = [g, dg/da1, dg/da0] and its Gram statistics against y."""
        X = _unit_columns(self.u, a1, a0, self.fs, self.intersample, True)
        return X, _gram_kernel(X, self.y)


def _wz_to_a(theta):
    """(log omega_n, log zeta) -> (a1, a0) and d(a1, a0)/d theta."""
    wn, zeta = math.exp(theta[0]), math.exp(theta[1])
    a1, a0 = 2 * zeta * wn, wn * wn
    D = np.array([[a1, a1], [2 * a0, 0.0]])  # rows a1, a0; columns theta
    return a1, a0, D


def _compress(A: np.ndarray, b: np.ndarray, rr: float):
    """A (p+1)-vector f and (p+1) x p matrix J with J^T J = A, J^T f = b, |f|^2 = rr.

    least_squares then takes exactly the steps it would take on the N residuals (its steps depend
    only on J^T J, J^T r and r^T r), without passing N-vectors around.
    """
    p = A.shape[0]
    A = 0.5 * (A + A.T)
    lam, V = np.linalg.eigh(A)
    lam_max = max(float(lam.max()), 0.0)
    keep = lam > 1e-15 * lam_max if lam_max > 0 else np.zeros(p, dtype=bool)
    sq = np.sqrt(np.clip(lam, 0.0, None))
    R = sq[:, None] * V.T
    z = np.zeros(p)
    z[keep] = (V.T @ b)[keep] / sq[keep]
    rest = math.sqrt(max(rr - float(z @ z), 0.0))
    return np.append(z, rest), np.vstack([R, np.zeros((1, p))])


class _VarPro:
    """Variable projection over the nonlinear parameters theta, b0 (and offset) linear."""

    def __init__(self, prob: _Problem, mapping):
        self.prob = prob
        self.mapping = mapping  # theta -> (a1, a0, d(a1, a0)/d theta)
        self._key = None

    def _eval(self, theta):
        key = tuple(np.asarray(theta, dtype=float))
        if key == self._key:
            return self._cache
        if self.prob.state:
            self._cache = self._eval_state(theta)
            self._key = key
            return self._cache
        prob = self.prob
        y, n, off = prob.y, prob.n, prob.offset
        a1, a0, D = self.mapping(theta)
        X, (XtX, Xty, sx, sy) = prob.columns(a1, a0)
        p = D.shape[1]
        q = 2 if off else 1
        S = np.array([[XtX[0, 0], sx[0]], [sx[0], float(n)]]) if off else np.array([[XtX[0, 0]]])
        Phy = np.array([Xty[0], sy]) if off else np.array([Xty[0]])
        finite = bool(np.all(np.isfinite(XtX)) and np.all(np.isfinite(sx)))
        well = finite and XtX[0, 0] > 0 and (not off or np.linalg.det(S) > 1e-12 * XtX[0, 0] * n)
        if well:
            coef = np.linalg.solve(S, Phy)
            b0 = float(coef[0])
            r, rr, Xtr, sr = _residual_kernel(X, y, b0, float(coef[1]) if off else 0.0)
            # G = [dg/da1, dg/da0] D; Golub-Pereyra Jacobian J = -(b0 G - Phi K),
            # K = S^-1 (b0 W - v), W = Phi^T G, v = [G^T r; 0]
            GtG = D.T @ XtX[1:, 1:] @ D
            Gtr = D.T @ Xtr[1:]
            W = np.vstack([XtX[0, 1:] @ D, sx[1:] @ D]) if off else (XtX[0, 1:] @ D)[None, :]
            v = np.zeros((q, p))
            v[0] = Gtr
            K = np.linalg.solve(S, b0 * W - v)
            A = b0 * b0 * GtG - b0 * (W.T @ K + K.T @ W) + K.T @ S @ K
            Phr = np.array([Xtr[0], sr]) if off else np.array([Xtr[0]])
            b = -(b0 * Gtr - K.T @ Phr)
        else:  # degenerate model response (all zero or overflow): nothing explained
            coef = np.zeros(q)
            if off:
                coef[1] = float(np.mean(y))
            r = y - coef[-1] if off else y.copy()
            rr = float(r @ r)
            A, b = np.zeros((p, p)), np.zeros(p)
        if not (math.isfinite(rr) and np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            rr, A, b = math.inf, np.zeros((p, p)), np.zeros(p)
        f, J = _compress(A, b, rr if math.isfinite(rr) else 1e300)
        self._key = key
        self._cache = dict(f=f, J=J, rr=rr, coef=coef, a1=a1, a0=a0, X=X, r=r, XtX=XtX, sx=sx)
        return self._cache

    def _eval_state(self, theta) -> dict:
        """The same with the initial state as linear parameters: the columns are g (b0), [1 (offset),]
        and the two free responses of _impulse_columns (their weights give the state, see
        ``_state_of``). Kaufman's Jacobian -P (dPhi/dtheta) beta, P the projection off the columns:
        the exact gradient J^T r (the Golub-Pereyra term it drops is orthogonal to r), so the same
        optimum; a record that is not at rest is the rare case, so N-vectors are formed here."""
        prob = self.prob
        y, n, off = prob.y, prob.n, prob.offset
        a1, a0, D = self.mapping(theta)
        X = _unit_columns(prob.u, a1, a0, prob.fs, prob.intersample, True)
        Z = _impulse_columns(n, a1, a0, prob.fs, prob.intersample, True)
        ones = [np.ones(n)] if off else []
        Phi = np.column_stack([X[:, 0]] + ones + [Z[0][:, 0], Z[1][:, 0]])
        dPhi = [np.column_stack([X[:, j]] + ([np.zeros(n)] if off else []) + [Z[0][:, j], Z[1][:, j]])
                for j in (1, 2)]
        p = D.shape[1]
        norms = np.linalg.norm(Phi, axis=0)
        if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(dPhi[0])) and np.all(np.isfinite(dPhi[1]))
                and np.all(norms > 0)):
            r = y - (np.mean(y) if off else 0.0)
            f, J = _compress(np.zeros((p, p)), np.zeros(p), 1e300)
            return dict(f=f, J=J, rr=math.inf, coef=np.zeros(Phi.shape[1]), a1=a1, a0=a0, X=X, Z=Z, r=r)
        Q, _ = np.linalg.qr(Phi / norms)
        coef = np.linalg.lstsq(Phi / norms, y, rcond=None)[0] / norms
        r = y - Phi @ coef
        rr = float(r @ r)
        M = np.column_stack([dPhi[0] @ coef, dPhi[1] @ coef]) @ D  # d(Phi beta)/d theta
        J = -(M - Q @ (Q.T @ M))
        A, b = J.T @ J, J.T @ r
        if not (math.isfinite(rr) and np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            rr, A, b = math.inf, np.zeros((p, p)), np.zeros(p)
        f, Jc = _compress(A, b, rr if math.isfinite(rr) else 1e300)
        return dict(f=f, J=Jc, rr=rr, coef=coef, a1=a1, a0=a0, X=X, Z=Z, r=r)

    def fun(self, theta):
        return self._eval(theta)["f"]

    def jac(self, theta):
        return self._eval(theta)["J"]

    def cost(self, theta) -> float:
        return float(self._eval(theta)["rr"])


def _least_squares(fun, jac, x0):
    from scipy.optimize import least_squares

    return least_squares(fun, x0, jac=jac, method="trf", x_scale=1.0, ftol=1e-12, xtol=1e-12, gtol=1e-12,
                         max_nfev=200)


def _gram_inverse(A: np.ndarray) -> np.ndarray:
    """A^-1 of a Gram matrix (scaled to unit diagonal first); inf where it is singular."""
    d = np.sqrt(np.clip(np.diag(A), 0.0, None))
    d[d == 0] = 1.0
    As = A / np.outer(d, d)
    lam, V = np.linalg.eigh(0.5 * (As + As.T))
    if not np.all(np.isfinite(lam)) or lam.min() <= 1e-14 * max(lam.max(), 1e-300):
        return np.full(A.shape, np.inf)
    return (V / lam) @ V.T / np.outer(d, d)


def _covariance(gram: np.ndarray, rr: float, n: int, n_free: int) -> tuple[np.ndarray, float]:
    """sigma^2 (J^T J)^-1 with sigma^2 = r^T r / (N - p), and sigma."""
    sigma2 = rr / max(n - n_free, 1)
    return sigma2 * _gram_inverse(gram), math.sqrt(sigma2)


def _coloured_covariance(J: np.ndarray, r: np.ndarray, n_free: int, max_lag: int, inv: np.ndarray) -> np.ndarray:
    """(J^T J)^-1 J^T R J (J^T J)^-1 with R the residuals' autocovariance (Bartlett window to max_lag).

    The covariance of the least-squares estimate when the residuals are not white (noise that
    entered before the plant, unmodelled dynamics); about sigma^2 (J^T J)^-1 for white ones.
    ``inv`` is (J^T J)^-1.
    """
    if not np.all(np.isfinite(inv)):
        return inv
    return hac_covariance(J, r, max_lag, inv=inv, n_free=n_free)


def _correlation_lags(a1: float, a0: float, fs_Hz: float, n: int) -> int:
    """Lag window for the coloured-noise covariance: 10 decay times of the mode, 25 .. n/10 samples."""
    decay_samples = 2.0 / a1 * fs_Hz if a1 > 0 else n  # 1/(zeta omega_n) = 2/a1
    return int(min(max(25, math.ceil(10 * decay_samples)), max(n // 10, 1)))


def _combine(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """X @ M for a thin (N, 3) X and a small M, by columns (no BLAS call on the long axis)."""
    out = np.zeros((X.shape[0], M.shape[1]))
    for j in range(M.shape[1]):
        for i in range(M.shape[0]):
            if M[i, j] != 0.0:
                out[:, j] += X[:, i] * M[i, j]
    return out


def _candidates(prob: _Problem, keep_a0: float | None) -> list[tuple[float, float]]:
    u, y = prob.u, prob.y
    y0 = y - y.mean() if prob.offset else y
    out = []
    arx = _arx_start(u, y0, prob.fs, prob.intersample)
    if arx is not None:
        out.append(arx)
    out += _frf_starts(u, y0, prob.fs)
    if keep_a0 is not None:
        wn = math.sqrt(keep_a0)
        zetas = sorted({min(max(z, 1e-3), 5.0) for _, z in out} | {0.02, 0.1, 0.4})
        out = [(wn, z) for z in zetas]
    nyq = math.pi * prob.fs
    return [(w, z) for w, z in out if 0 < w < nyq and 0 < z < 50]


def _optimise_free(prob: _Problem, source: str, keep_a0: float | None):
    """Variable-projection OE fit; returns (theta, sol, varpro, mapping)."""
    if keep_a0 is None:
        mapping = _wz_to_a
    else:
        def mapping(theta, a0=float(keep_a0)):
            a1 = math.exp(theta[0])
            return a1, a0, np.array([[a1], [0.0]])
    vp = _VarPro(prob, mapping)
    if keep_a0 == 0.0:  # no spring (a drive): b0 / (s^2 + a1 s), a1 = c/m from a grid of time constants
        return _optimise_integrating(prob, vp, mapping)
    starts = _candidates(prob, keep_a0)
    if not starts:
        # no data-driven start: a coarse grid of natural frequencies up to Nyquist
        wns = np.geomspace(2 * math.pi * MIN_PERIODS * prob.fs / prob.n, 0.9 * math.pi * prob.fs, 12)
        starts = [(w, z) for w in wns for z in (0.05, 0.5)]
        if keep_a0 is not None:
            starts = [(math.sqrt(keep_a0), z) for z in (0.02, 0.1, 0.4)]

    def theta_of(wz):
        w, z = wz
        return np.array([math.log(2 * z * w)]) if keep_a0 is not None else np.array([math.log(w), math.log(z)])

    thetas = [theta_of(s) for s in starts]
    costs = [vp.cost(t) for t in thetas]
    order = np.argsort(costs)
    if not math.isfinite(costs[order[0]]):
        raise Failure(f"{source}: no initial model gives a finite simulation; the fit cannot start")
    # the record must show a few periods of the main mode (the best start's natural frequency)
    _, a0s, _ = mapping(thetas[order[0]])
    _check_length(math.sqrt(a0s), prob.n, prob.fs, source)
    # refine the best start, and the runner-up too when it is a different model (another local
    # minimum of the simulation error) or when the best one fails; keep the lowest error
    best = None
    for rank, idx in enumerate(order[:2]):
        if rank == 1 and best[1].status > 0 and np.max(np.abs(thetas[idx] - thetas[order[0]])) < 0.1:
            break
        if not math.isfinite(costs[idx]):
            break
        sol = _least_squares(vp.fun, vp.jac, thetas[idx])
        if best is None or (sol.status > 0, -sol.cost) > (best[1].status > 0, -best[1].cost):
            best = (sol.x, sol)
    theta, sol = best
    return theta, sol, vp, mapping


def _optimise_integrating(prob: _Problem, vp: "_VarPro", mapping):
    """The variable-projection fit of b0 / (s^2 + a1 s) (a0 = 0: an integrating plant, no spring):
    a1 started from the best of a grid of mechanical time constants 1/a1 from the record's length
    down to two samples; returns (theta, sol, varpro, mapping) as _optimise_free."""
    duration = prob.n / prob.fs
    a1s = np.geomspace(0.2 / duration, 0.5 * prob.fs, 24)
    thetas = [np.array([math.log(a)]) for a in a1s]
    costs = [vp.cost(t) for t in thetas]
    best = int(np.argmin(costs))
    if not math.isfinite(costs[best]):
        raise Failure("no initial integrating model gives a finite simulation; the fit cannot start")
    sol = _least_squares(vp.fun, vp.jac, thetas[best])
    return sol.x, sol, vp, mapping


def _validate_tf(b0, a1, a0, cov, fs_Hz, n, source, converged, message, fixed=(), fit=100.0):
    """Failure for a fit that did not converge or is not physical; InputError for too short a record."""
    vals = {"b0": b0, "a1": a1, "a0": a0}
    if not converged:
        raise Failure(f"{source}: the output-error fit did not converge ({message})")
    if not all(math.isfinite(v) for v in vals.values()):
        raise Failure(f"{source}: the fit gave non-finite parameters ({', '.join(f'{k}={v}' for k, v in vals.items())})")
    if not fit >= MIN_FIT_PERCENT:
        raise Failure(
            f"{source}: the fit did not find a model: it explains {fit:.3g} % of the output (fit below "
            f"{MIN_FIT_PERCENT:g} %); the output does not respond to the input measurably (noise only?)"
        )
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    rel = {k: (std[i] / abs(v) if v != 0 else math.inf) for i, (k, v) in enumerate(vals.items()) if k not in fixed}
    if not (rel["b0"] <= MAX_RELATIVE_STD):
        raise Failure(
            f"{source}: the fit did not find a model: the output does not respond to the input measurably "
            f"(gain b0 = {b0:.4g} with relative standard deviation {rel['b0']:.3g}); noise only?"
        )
    wn = math.sqrt(a0) if a0 > 0 else float("nan")
    if a0 > 0 and wn >= math.pi * fs_Hz:
        raise Failure(
            f"{source}: the fit put the natural frequency at {wn / 2 / math.pi:.4g} Hz, at or above the Nyquist "
            f"frequency {fs_Hz / 2:.4g} Hz; the record does not determine the mode"
        )
    loose = {k: r for k, r in rel.items() if not (r <= MAX_RELATIVE_STD)}
    if loose:
        raise Undetermined(
            f"{source}: the fit did not converge to a determined model: the data do not determine "
            + ", ".join(f"{k} (relative standard deviation {r:.3g})" for k, r in loose.items())
        )
    bad = [k for k, v in vals.items() if v <= 0 and k not in fixed]
    if bad:
        raise Failure(
            f"{source}: the fit gave a non-physical model ({', '.join(f'{k} = {vals[k]:.4g}' for k in bad)} <= 0: "
            "unstable or inverted); check the signs and columns of the record"
        )
    if a0 > 0:
        _check_length(wn, n, fs_Hz, source)


def fit_second_order(
    u,
    y,
    fs_Hz: float,
    *,
    intersample: str = "zoh",
    keep_stiffness_a0: float | None = None,
    offset: bool = False,
    source: str = "record",
    initial_state: bool = False,
) -> Fit:
    """Output-error fit of b0/(s^2 + a1 s + a0) to input u and output y sampled at fs_Hz.

    The model starts from rest at the first sample (y[0] = 0, plus ``offset`` if estimated) and is
    simulated exactly for ``intersample`` ("zoh" or "foh"). ``keep_stiffness_a0`` fixes a0 (then
    b0 and a1 are estimated). ``offset=True`` also estimates a constant output offset.
    ``initial_state=True`` also estimates the state (y, y') at the first sample (a record that does
    not start at rest): two more linear parameters of the variable projection, started from the fit
    from rest.

    Raises InputError (naming ``source``) for a record that cannot identify the model (constant
    input or output, fewer than MIN_PERIODS periods of the mode) and Failure for a fit that does
    not converge or gives a non-physical or undetermined model.
    """
    intersample = check_intersample(intersample)
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    fs_Hz = float(fs_Hz)
    check_excitation(u, y, fs_Hz, source)
    if keep_stiffness_a0 is not None and not (math.isfinite(keep_stiffness_a0) and keep_stiffness_a0 >= 0):
        raise InputError(f"keep_stiffness_a0 must be >= 0, got {keep_stiffness_a0!r}", parameter="keep_stiffness_a0")
    prob = _Problem(u, y, fs_Hz, intersample, offset)
    theta, sol, vp, mapping = _optimise_free(prob, source, keep_stiffness_a0)
    if initial_state:
        return _fit_with_state(u, y, fs_Hz, intersample, offset, keep_stiffness_a0, theta, mapping, source)
    e = vp._eval(theta)
    coef, a1, a0, X, r, XtX, sx = e["coef"], e["a1"], e["a0"], e["X"], e["r"], e["XtX"], e["sx"]
    b0n = float(coef[0])
    off_n = float(coef[1]) if offset else 0.0
    # Jacobian of yhat (normalised units) w.r.t. (b0, a1, a0[, offset]) = [g, b0 dg/da1, b0 dg/da0, 1]
    T = np.array([1.0, b0n, b0n])
    gram = np.zeros((4, 4)) if offset else np.zeros((3, 3))
    gram[:3, :3] = XtX * np.outer(T, T)
    if offset:
        gram[3, :3] = gram[:3, 3] = sx * T
        gram[3, 3] = prob.n
    free = [0, 1] + ([] if keep_stiffness_a0 is not None else [2]) + ([3] if offset else [])
    gfree = gram[np.ix_(free, free)]
    cov_free, sigma_n = _covariance(gfree, float(e["rr"]), prob.n, len(free))
    Jfree = _combine(X, np.diag(T)[:, [i for i in free if i < 3]])
    if offset:
        Jfree = np.column_stack([Jfree, np.ones(prob.n)])
    cov_col = _coloured_covariance(Jfree, r, len(free), _correlation_lags(a1, a0, fs_Hz, prob.n),
                                   _gram_inverse(gfree))
    # back to the data's units: b0 = b0n sy/su, offset = off_n sy
    S = np.array([prob.sy / prob.su, 1.0, 1.0] + ([prob.sy] if offset else []))

    def embed(c):
        out = np.zeros((gram.shape[0],) * 2)
        out[np.ix_(free, free)] = c
        return out * np.outer(S, S)

    cov_all = embed(cov_free)
    cov_col = embed(cov_col)
    b0 = b0n * prob.sy / prob.su
    off = off_n * prob.sy
    yhat = y - r * prob.sy
    converged = bool(sol.status > 0)
    fixed = ("a0",) if keep_stiffness_a0 is not None else ()
    fp = fit_percent(y, yhat)
    _validate_tf(b0, a1, a0, cov_all[:3, :3], fs_Hz, y.size, source, converged, sol.message, fixed, fp)
    return Fit(
        b0=float(b0), a1=float(a1), a0=float(a0), covariance=cov_all[:3, :3],
        offset=float(off), offset_std=float(math.sqrt(max(cov_all[3, 3], 0.0))) if offset else 0.0,
        fit_percent=fp, yhat=yhat, residuals=y - yhat, converged=converged,
        n_iterations=int(sol.nfev), message=str(sol.message), intersample=intersample, sample_rate_Hz=fs_Hz,
        sigma=sigma_n * prob.sy, n_parameters=len(free), fixed=fixed, covariance_coloured=cov_col[:3, :3],
    )


def _fit_with_state(u, y, fs_Hz, intersample, offset, keep_a0, theta0, mapping, source) -> Fit:
    """fit_second_order with the initial state estimated too, from theta0 (the fit from rest).

    The covariance of (b0, a1, a0[, offset]) allows for the two state parameters (nuisance columns
    of the Jacobian)."""
    prob = _Problem(u, y, fs_Hz, intersample, offset, state=True)
    vp = _VarPro(prob, mapping)
    sol = _least_squares(vp.fun, vp.jac, theta0)
    e = vp._eval(sol.x)
    coef, a1, a0, X, Z, r = e["coef"], e["a1"], e["a0"], e["X"], e["Z"], e["r"]
    n = prob.n
    b0n, gam = float(coef[0]), coef[-2:]
    # Jacobian of yhat (normalised units) w.r.t. (b0, a1, a0[, offset], g1, g2)
    J = np.column_stack([X[:, 0]] + [b0n * X[:, j] + gam[0] * Z[0][:, j] + gam[1] * Z[1][:, j] for j in (1, 2)]
                        + ([np.ones(n)] if offset else []) + [Z[0][:, 0], Z[1][:, 0]])
    free = [i for i in range(J.shape[1]) if not (i == 2 and keep_a0 is not None)]
    Jf = J[:, free]
    gram = Jf.T @ Jf
    cov_f, sigma_n = _covariance(gram, float(e["rr"]), n, len(free))
    cov_c = _coloured_covariance(Jf, r, len(free), _correlation_lags(a1, a0, fs_Hz, n), _gram_inverse(gram))
    S = np.array([prob.sy / prob.su, 1.0, 1.0] + ([prob.sy] if offset else []) + [prob.sy, prob.sy])

    def embed(c):
        out = np.zeros((J.shape[1],) * 2)
        out[np.ix_(free, free)] = c
        return out * np.outer(S, S)

    cov_all, cov_col = embed(cov_f), embed(cov_c)
    b0 = b0n * prob.sy / prob.su
    yhat = y - r * prob.sy
    fp = fit_percent(y, yhat)
    converged = bool(sol.status > 0)
    fixed = ("a0",) if keep_a0 is not None else ()
    _validate_tf(b0, a1, a0, cov_all[:3, :3], fs_Hz, y.size, source, converged, sol.message, fixed, fp)
    x0 = _impulse_states(a1, a0, fs_Hz, intersample) @ gam * prob.sy  # (y, y') at the first sample
    return Fit(
        b0=float(b0), a1=float(a1), a0=float(a0), covariance=cov_all[:3, :3],
        offset=float(coef[1]) * prob.sy if offset else 0.0,
        offset_std=float(math.sqrt(max(cov_all[3, 3], 0.0))) if offset else 0.0,
        fit_percent=fp, yhat=yhat, residuals=y - yhat, converged=converged,
        n_iterations=int(sol.nfev), message=str(sol.message), intersample=intersample, sample_rate_Hz=fs_Hz,
        sigma=sigma_n * prob.sy, n_parameters=len(free), fixed=fixed, covariance_coloured=cov_col[:3, :3],
        initial_state=np.asarray(x0, dtype=float),
    )


def _tf_to_physical(b0, a1, a0, cov_tf, gain):
    """(m, c, k) = (G/b0, a1 G/b0, a0 G/b0) with first-order propagation of the covariance."""
    m = gain / b0
    D = np.array([
        [-gain / b0**2, 0.0, 0.0],
        [-a1 * gain / b0**2, gain / b0, 0.0],
        [-a0 * gain / b0**2, 0.0, gain / b0],
    ])
    return m, a1 * m, a0 * m, D @ cov_tf @ D.T


def fit_physical(
    u,
    y,
    fs_Hz: float,
    gain_N_per_V: float,
    *,
    stiffness_N_per_m: float | None = None,
    intersample: str = "zoh",
    offset: bool = False,
    source: str = "record",
    initial_state: bool = False,
) -> PhysicalFit:
    """The OE fit in the stage's terms: m x'' + c x' + k x = gain * v (gain = kf kd [N/V]).

    Without ``stiffness_N_per_m``: (m, c, k) from the free fit (m = gain/b0, c = a1 m, k = a0 m),
    covariance by first-order propagation. With it: k is kept and (m, c) are estimated (the
    thesis's new model with the original stiffness), covariance from the Jacobian in (m, c).
    ``initial_state``: the record does not start at rest; its state is estimated with the model.
    """
    if not (math.isfinite(gain_N_per_V) and gain_N_per_V > 0):
        raise InputError(f"gain_N_per_V, the force constant kf*kd, must be > 0 N/V, got {gain_N_per_V!r}",
                         parameter="gain_N_per_V")
    if stiffness_N_per_m is not None:
        if initial_state:  # k kept: b0 = gain/m is tied to a0 = k/m, not a linear parameter
            raise InputError("initial_state: the fit with the stiffness kept starts from rest",
                             parameter="initial_state")
        return _fit_keep_stiffness(u, y, fs_Hz, gain_N_per_V, float(stiffness_N_per_m), intersample, offset, source)
    free = fit_second_order(u, y, fs_Hz, intersample=intersample, offset=offset, source=source,
                            initial_state=initial_state)
    m, c, k, cov = _tf_to_physical(free.b0, free.a1, free.a0, free.covariance, gain_N_per_V)
    cov_col = _tf_to_physical(free.b0, free.a1, free.a0, free.covariance_coloured, gain_N_per_V)[3]
    return PhysicalFit(m, c, k, cov, gain_N_per_V, False, free, cov_col)


def _fit_keep_stiffness(u, y, fs_Hz, gain, k, intersample, offset, source) -> PhysicalFit:
    if not (math.isfinite(k) and k > 0):
        raise InputError(f"stiffness_N_per_m, the kept stiffness, must be > 0 N/m, got {k!r}",
                         parameter="stiffness_N_per_m")
    intersample = check_intersample(intersample)
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    fs_Hz = float(fs_Hz)
    check_excitation(u, y, fs_Hz, source)
    prob = _Problem(u, y, fs_Hz, intersample, offset)
    n = prob.n
    G = gain * prob.su / prob.sy  # the gain in normalised units: b0n = G / m, m in kg
    # starts: the free fit's model matched on the resonance (m = k/a0) or on the gain (m = G/b0)
    theta_f, _, vp, _ = _optimise_free(prob, source, None)
    ef = vp._eval(theta_f)
    b0f, a1f, a0f = float(ef["coef"][0]), ef["a1"], ef["a0"]
    starts = [k / a0f] + ([G / b0f] if b0f > 0 else [])
    cache: dict = {}

    def ev(theta):
        key = tuple(theta)
        if cache.get("key") == key:
            return cache
        m, c = math.exp(theta[0]), math.exp(theta[1])
        b0, a1, a0 = G / m, c / m, k / m
        X, (XtX, _, sx, sy) = prob.columns(a1, a0)
        T = np.array([1.0, b0, b0])
        D = np.array([[-b0, 0.0], [-a1, a1], [-a0, 0.0]])  # d(b0, a1, a0)/d(log m, log c)
        TD = T[:, None] * D
        A = TD.T @ XtX @ TD
        c0 = (sy - b0 * sx[0]) / n if offset else 0.0
        r, rr, Xtr, _ = _residual_kernel(X, prob.y, b0, c0)
        if offset:  # the residual is centred: J = -(J_yhat - mean(J_yhat))
            mbar = (sx @ TD) / n
            A = A - n * np.outer(mbar, mbar)
        b = -(TD.T @ Xtr)
        if not (math.isfinite(rr) and np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            rr, A, b = math.inf, np.zeros((2, 2)), np.zeros(2)
        f, J = _compress(A, b, rr if math.isfinite(rr) else 1e300)
        cache.update(key=key, f=f, J=J, rr=rr, m=m, c=c, b0=b0, a1=a1, a0=a0, X=X, XtX=XtX, sx=sx, r=r, c0=c0)
        return cache

    thetas = [np.log([m0, max(a1f * m0, 1e-12 * m0)]) for m0 in starts if m0 > 0 and math.isfinite(m0)]
    costs = [ev(t)["rr"] for t in thetas]
    sol = _least_squares(lambda t: ev(t)["f"], lambda t: ev(t)["J"], thetas[int(np.argmin(costs))])
    e = ev(sol.x)
    m, c, b0n, a1, a0, X, XtX, sx, r = (e[key] for key in ("m", "c", "b0", "a1", "a0", "X", "XtX", "sx", "r"))
    # covariance over (m, c[, offset]) in physical m, c and normalised offset
    T = np.array([1.0, b0n, b0n])
    Dp = np.array([[-b0n / m, 0.0], [-a1 / m, 1.0 / m], [-a0 / m, 0.0]])  # d(b0n, a1, a0)/d(m, c)
    TD = T[:, None] * Dp
    p = 3 if offset else 2
    gram = np.zeros((p, p))
    gram[:2, :2] = TD.T @ XtX @ TD
    if offset:
        gram[2, :2] = gram[:2, 2] = sx @ TD
        gram[2, 2] = n
    cov, sigma_n = _covariance(gram, float(e["rr"]), n, p)
    Jmc = _combine(X, TD)
    if offset:
        Jmc = np.column_stack([Jmc, np.ones(n)])
    cov_c = _coloured_covariance(Jmc, r, p, _correlation_lags(a1, a0, fs_Hz, n), _gram_inverse(gram))
    cov_mc, cov_mc_col = cov[:2, :2], cov_c[:2, :2]
    off = e["c0"] * prob.sy
    off_std = math.sqrt(max(cov[2, 2], 0.0)) * prob.sy if offset else 0.0
    b0 = gain / m
    D = np.array([[-gain / m**2, 0.0], [-c / m**2, 1.0 / m], [-k / m**2, 0.0]])  # d(b0, a1, a0)/d(m, c)
    cov_tf = D @ cov_mc @ D.T
    cov_tf_col = D @ cov_mc_col @ D.T
    converged = bool(sol.status > 0)
    yhat = y - r * prob.sy
    fp = fit_percent(y, yhat)
    _validate_tf(b0, a1, a0, cov_tf, fs_Hz, y.size, source, converged, sol.message, ("a0",), fp)
    tf = Fit(
        b0=float(b0), a1=float(a1), a0=float(a0), covariance=cov_tf, offset=float(off), offset_std=off_std,
        fit_percent=fp, yhat=yhat, residuals=y - yhat, converged=converged,
        n_iterations=int(sol.nfev), message=str(sol.message), intersample=intersample, sample_rate_Hz=fs_Hz,
        sigma=sigma_n * prob.sy, n_parameters=p, fixed=("k",), covariance_coloured=cov_tf_col,
    )
    cov_phys = np.zeros((3, 3))
    cov_phys[:2, :2] = cov_mc
    cov_phys_col = np.zeros((3, 3))
    cov_phys_col[:2, :2] = cov_mc_col
    return PhysicalFit(float(m), float(c), float(k), cov_phys, gain, True, tf, cov_phys_col)


# ============================================================================================
# Residual analysis (MATLAB resid)
# ============================================================================================


def residual_analysis(u, e, max_lag: int = 25) -> dict[str, Any]:
    """Whiteness of the residuals e and their independence of the input u, as MATLAB's resid.

    Autocorrelation r_ee(tau)/r_ee(0) for tau = 0..max_lag and cross-correlation
    r_eu(tau)/sqrt(r_ee(0) r_uu(0)) for tau = -max_lag..max_lag (tau > 0: e against past inputs),
    with the 99 % bounds +-2.58/sqrt(N); the lags outside them are listed. Pointwise 99 % bounds
    over 3 max_lag + 1 values are exceeded somewhere about half of the time even by a perfect
    model, so ``passed`` is decided by the portmanteau statistics (Ljung-Box for the
    autocorrelation, the sum of squared cross-correlations for the input): both p-values >= 0.01.
    """
    from scipy.stats import chi2

    u = np.asarray(u, dtype=float)
    e = np.asarray(e, dtype=float)
    n = e.size
    max_lag = int(max(1, min(max_lag, n // 4)))
    ec = e - e.mean()
    uc = u - u.mean()
    ree0 = float(ec @ ec) / n
    ruu0 = float(uc @ uc) / n
    lags = np.arange(0, max_lag + 1)
    auto = np.array([float(ec[t:] @ ec[: n - t]) / n for t in lags]) / (ree0 if ree0 > 0 else 1.0)
    xlags = np.arange(-max_lag, max_lag + 1)
    cross = []
    for t in xlags:
        v = float(ec[t:] @ uc[: n - t]) if t >= 0 else float(ec[: n + t] @ uc[-t:])
        cross.append(v / n)
    den = math.sqrt(ree0 * ruu0) if ree0 > 0 and ruu0 > 0 else 1.0
    cross = np.array(cross) / den
    bound = 2.58 / math.sqrt(n)
    bad_auto = [int(t) for t in lags[1:] if abs(auto[t]) > bound]
    bad_cross = [int(t) for t, v in zip(xlags, cross) if abs(v) > bound]
    q_auto = float(n * (n + 2) * np.sum(auto[1:] ** 2 / (n - lags[1:])))
    q_cross = float(n * np.sum(cross**2))
    return {
        "passed": bool(chi2.sf(q_auto, max_lag) >= 0.01 and chi2.sf(q_cross, xlags.size) >= 0.01),
        "all_lags_within_bounds": not bad_auto and not bad_cross,
        "max_lag": max_lag,
        "bound": bound,
        "confidence": 0.99,
        "lags": lags,
        "autocorrelation": auto,
        "cross_lags": xlags,
        "cross_correlation": cross,
        "failed_autocorrelation_lags": bad_auto,
        "failed_cross_correlation_lags": bad_cross,
        "ljung_box_Q": q_auto,
        "ljung_box_p": float(chi2.sf(q_auto, max_lag)),
        "cross_Q": q_cross,
        "cross_p": float(chi2.sf(q_cross, xlags.size)),
    }


# ============================================================================================
# The identification of a record: identify() and its result
# ============================================================================================


@dataclass
class IdentifyResult:
    """What ``identify`` found: the fit, the updated model, the residual test and the validation.

    ``model`` is the input model with the identified linear part (see ``identify``);
    ``input_model`` the model it started from. ``to_dict()`` holds the keys of the JSON output of
    ``nanocal identify`` but for the files the command writes (``model_file``, ``report``);
    ``figures()`` the report's figures.
    """

    model: StageModel
    input_model: StageModel
    physical: PhysicalFit
    residual_test: dict[str, Any] = field(repr=False)
    record: Record = field(repr=False)  # the working record
    validation_record: Record | None = field(default=None, repr=False)
    validation_yhat: np.ndarray | None = field(default=None, repr=False)
    validation_fit_percent: float | None = None
    intersample: str = "zoh"
    generic: bool = False
    keep_stiffness: bool = False
    offset: bool = False
    keep_law: bool = False
    #: the plant spring was the input model's force law and is now linear (k x)
    spring_linearised: bool = False
    #: how far errorL of both directions moved for the law's small-signal stiffness to be k [N/m]
    #: (None unless the identified model's plant spring is the force law and k was identified)
    law_errorL_shift_N_per_m: float | None = None
    #: the warnings by topic ("start", "initial_state", "model", "residuals"), in the order they arose
    warnings_by_topic: dict[str, str] = field(default_factory=dict)
    #: per record ("working", "validation"): "rest" or "estimated", the state simulated from and the test
    initial_state: dict[str, dict | None] = field(default_factory=dict)

    @property
    def fit(self) -> Fit:
        """The fit as b0, a1, a0 (the physical fit's transfer function)."""
        return self.physical.tf

    @property
    def fit_percent(self) -> dict[str, float | None]:
        """MATLAB compare's fit [%] on the working record and on the validation record (None without)."""
        return {"working": self.fit.fit_percent, "validation": self.validation_fit_percent}

    @property
    def uncertainty(self) -> dict[str, float]:
        """One standard deviation of b0, a1, a0, m, c, k allowing for coloured residuals.

        The rig's amplifier noise is input-side, so the output error is coloured by the resonance;
        this equals the white-noise formula sigma^2 (J^T J)^-1 when the residuals are white.
        """
        return {**self.fit.std_coloured, **self.physical.std_coloured}

    @property
    def uncertainty_white_noise(self) -> dict[str, float]:
        """One standard deviation from sigma^2 (J^T J)^-1 (white residuals assumed)."""
        std_tf = self.fit.std
        return {"b0": std_tf["b0"], "a1": std_tf["a1"], "a0": std_tf["a0"], **self.physical.std}

    @property
    def warnings(self) -> list[str]:
        return list(self.warnings_by_topic.values())

    def to_dict(self) -> dict[str, Any]:
        """The keys of ``nanocal identify``'s JSON output, in its order, but for those the command adds
        (``model_file``, the model it wrote, and ``report``, its report folder)."""
        fit, phys, resid = self.fit, self.physical, self.residual_test
        return {
            "transfer_function": {"num": [fit.b0], "den": [1.0, fit.a1, fit.a0]},
            "physical": {"mass_kg": phys.mass_kg, "damping_Ns_per_m": phys.damping_Ns_per_m,
                         "stiffness_N_per_m": phys.stiffness_N_per_m},
            "fit_percent": self.fit_percent,
            "uncertainty": self.uncertainty,
            "uncertainty_white_noise": self.uncertainty_white_noise,
            "natural_frequency_Hz": fit.natural_frequency_Hz,
            "damping_ratio": fit.damping_ratio,
            "residual_test": {key: resid[key] for key in (
                "passed", "all_lags_within_bounds", "max_lag", "bound", "failed_autocorrelation_lags",
                "failed_cross_correlation_lags", "ljung_box_p", "cross_p")},
            "intersample": self.intersample,
            "sample_rate_Hz": self.record.sample_rate_Hz,
            "keep_stiffness": self.keep_stiffness,
            "spring": self.model.spring,
            "gain_N_per_V": phys.gain_N_per_V,
            "offset": {"value": fit.offset, "std": fit.offset_std} if self.offset else None,
            "initial_state": {k: (None if v is None else dict(v)) for k, v in self.initial_state.items()},
            "residual_std": fit.sigma,
            "n_samples": int(fit.yhat.size),
            "iterations": fit.n_iterations,
            "generic": self.generic,
            "warnings": self.warnings,
        }

    def figures(self) -> list[FigureItem]:
        """The fits on the working (and validation) record, the residual test and the Bode plot,
        as nanocal.plotting.FigureItem."""
        return _figures(self)


_MISMATCH_WARNING = ("the input model's linear_mismatch effect was removed: the identified linear part "
                     "replaces it")


RESIDUAL_WARN_P = 1e-6  # the input cross-correlation test warns when its p-value is below this


UNIT_SLIP_FACTOR = 100.0  # a mass or stiffness this many times the model's (either way) is a unit slip


def _check_unit_slip(phys: "PhysicalFit", model, source: str) -> None:
    """Refuse a stage whose m or k is UNIT_SLIP_FACTOR times the model's or more, either way: the physical
    values scale with the units of the record's columns (m, c, k = kf kd / b0 x ...: a voltage recorded in
    mV makes them 1000 times larger, a position in mm 1000 times smaller)."""
    lin = model.linear
    pairs = [("m", phys.mass_kg, lin.mass_kg, "kg")]
    if phys.stiffness_N_per_m > 0 and lin.stiffness_N_per_m > 0:
        pairs.append(("k", phys.stiffness_N_per_m, lin.stiffness_N_per_m, "N/m"))
    far = [(n, v, v0, u) for n, v, v0, u in pairs
           if v > 0 and v0 > 0 and not (1 / UNIT_SLIP_FACTOR < v / v0 < UNIT_SLIP_FACTOR)]
    if not far:
        return
    ratio = far[0][1] / far[0][2]
    values = ", ".join(f"{n} = {v:.4g} {u} against the model's {v0:.4g} {u}" for n, v, v0, u in far)
    likely = ("voltage_V holds numbers too large for volts (millivolts?) or position_m too small for metres"
              if ratio > 1 else "position_m holds numbers too large for metres (millimetres, micrometres?) or "
              "voltage_V too small for volts")
    raise InputError(
        f"{source}: the identified stage is {ratio:.3g} times the model's ({values}): a unit slip until shown "
        f"otherwise: {likely}; convert the column, or if the stage really is that different, say so with "
        "unusual_stage", parameter="unusual_stage")


def _refuse_unfitted(failed: Exception, offset: bool, u, y) -> None:
    """Raise what a record that gave no model is told: an offset or drift that the model (from rest) cannot
    follow (the detrend hint), too little excitation (exit 2), or the fit's own failure."""
    from nanocal.analysis.response import offset_drift_hint

    hint = None if offset or getattr(failed, "parameter", None) == "detrend" else offset_drift_hint(u, y)
    if hint is None and isinstance(failed, Undetermined):  # the record's fault, not the fit's: exit 2
        raise InputError(
            f"{failed}: the record does not excite the stage enough to identify it (a step, a slow move or "
            "a single tone holds too little of its dynamics); record a broadband excitation instead: a PRBS "
            "or a chirp (prbs-test, chirp-test)") from None
    if hint is None:
        raise failed
    raise InputError(f"{failed}; {hint}", parameter="detrend") from None


class Undetermined(Failure):
    """The fit converged but the record does not determine a parameter: too little excitation."""


def _residual_warning(resid: dict) -> str | None:
    """A one-line warning when the residual test changes what the user should do: the residuals still follow
    the input (the model misses dynamics that nanocal diagnose can look for). Residuals that are only
    coloured are not warned of: the rig's amplifier noise enters at the input and the stage filters it,
    which colours the output error of even a perfect model, and the uncertainties allow for that. The
    whole test is in the JSON (residual_test) and the report's table."""
    if not resid["cross_p"] < RESIDUAL_WARN_P:  # (a coloured residual crosses the white bounds by chance)
        return None
    return (f"the residuals still follow the input (cross-correlation p = {resid['cross_p']:.2g}): the model misses "
            "some dynamics; nanocal diagnose tests which")


def _updated_model(model, phys: PhysicalFit, *, generic: bool, keep_stiffness: bool, keep_law: bool):
    """(the input model with the identified linear part, spring linearised?, errorL shift, mismatch removed?).

    A second-order fit is linear: the force law's errorL/errorN were not estimated from the record,
    so the plant spring becomes linear (k x) unless ``keep_law`` (never for a generic record). With
    k identified and the law kept, errorL of both directions moves so that the law's small-signal
    stiffness is k. A linear_mismatch effect is dropped: the identified linear part replaces it.
    """
    new = model.with_linear(mass_kg=phys.mass_kg, damping_Ns_per_m=phys.damping_Ns_per_m)
    linearised = new.spring == "law" and (generic or not keep_law)
    if linearised:
        new = new.replace(spring="linear")
    shift = None
    if not keep_stiffness:
        new = new.with_stiffness(phys.stiffness_N_per_m)
        if new.spring == "law":
            shift = new.force_law.positive.errorL_N_per_m - model.force_law.positive.errorL_N_per_m
    mismatch = new.effect("linear_mismatch") is not None
    if mismatch:
        new = new.with_effects([e for e in new.effects if e.name != "linear_mismatch"])
    return new, linearised, shift, mismatch


def initial_state_entry(test: InitialStateTest, state=None) -> dict:
    """The JSON of a record's initial state: "rest" or "estimated", the state the model was simulated
    from (position [m], velocity [m/s]; 0 at rest) and the test that decided."""
    x = (0.0, 0.0) if state is None else (float(state[0]), float(state[1]))
    return {"state": "estimated" if test.estimated else "rest", "position_m": x[0], "velocity_mps": x[1],
            **test.summary()}


def _state_warning(source: str, entry: dict, how: str) -> str:
    return (f"{source}: does not start at rest (Wald test p = {entry['p_value']:.3g} < {entry['level']:g}); "
            f"{how} from an estimated initial state, position {entry['position_m']:.4g} m, velocity "
            f"{entry['velocity_mps']:.4g} m/s (as MATLAB's compare)")


def _validation_fit(fit: Fit, validation, intersample: str):
    """(simulated output, fit %, initial-state entry) of the fit on the validation record: from rest,
    or from its estimated initial state when the record does not start at rest."""
    uv, yv, fsv = validation.voltage_V, validation.position_m, validation.sample_rate_Hz
    check_excitation(uv, yv, fsv, validation.source)
    yv_rest = simulate_tf(fit.b0, fit.a1, fit.a0, uv, fsv, intersample) + fit.offset
    test = rest_test(yv - yv_rest, free_response(fit.a1, fit.a0, fsv, yv.size, intersample),
                     max_lag=_correlation_lags(fit.a1, fit.a0, fsv, yv.size))
    yv_hat = yv_rest + test.free_response if test.estimated else yv_rest
    return yv_hat, fit_percent(yv, yv_hat), initial_state_entry(test, test.coefficients if test.estimated else None)


def _working_state(phys: PhysicalFit, record, fit_again, keep_stiffness: bool):
    """(physical fit, initial-state entry, warning or None) of the working record: the fit from rest
    kept when the record starts at rest, else refitted with the initial state (fit_again())."""
    fit, fs = phys.tf, record.sample_rate_Hz
    n = fit.residuals.size
    test = rest_test(fit.residuals, free_response(fit.a1, fit.a0, fs, n, fit.intersample),
                     max_lag=_correlation_lags(fit.a1, fit.a0, fs, n))
    if not test.estimated:
        return phys, initial_state_entry(test), None
    if keep_stiffness:  # k kept: b0 = gain/m is tied to a0 = k/m, the state is not a linear parameter
        from dataclasses import replace

        yhat = fit.yhat + test.free_response
        y = record.position_m
        tf = replace(fit, yhat=yhat, residuals=y - yhat, fit_percent=fit_percent(y, yhat),
                     initial_state=np.array(test.coefficients, dtype=float))
        entry = initial_state_entry(test, test.coefficients)
        return replace(phys, tf=tf), entry, _state_warning(
            record.source, entry, "with the stiffness kept m and c are fitted from rest (biased by the start's "
            "transient) and the fit % is")
    phys = fit_again()
    entry = initial_state_entry(test, phys.tf.initial_state)
    return phys, entry, _state_warning(record.source, entry, "the model was fitted")


def _integrating_fit(u, y, fs_Hz: float, gain: float, intersample: str, source: str) -> PhysicalFit:
    """b0 / (s^2 + a1 s): an integrating plant (no spring, k = 0). The output-error fit from rest when it
    explains the record and determines b0 and a1 (_determined_integrator); otherwise, since an integrator's simulation from rest
    drifts with every force the linear model lacks (friction, a constant force), the equation-error
    estimate on the measured motion: the acceleration (second difference) regressed on the input held
    over the sample and the velocity (central difference), b0 u - a1 v. Its fit % is still the
    simulation's from rest, as for every model."""
    try:
        free = fit_second_order(u, y, fs_Hz, intersample=intersample, keep_stiffness_a0=0.0, source=source)
    except Failure:
        free = None
    if free is None or not _determined_integrator(free):
        try:
            free = _equation_error_integrating(u, y, fs_Hz, intersample)
        except Failure:
            if free is None:
                raise
    m, c, k, cov = _tf_to_physical(free.b0, free.a1, 0.0, free.covariance, gain)
    cov_col = _tf_to_physical(free.b0, free.a1, 0.0, free.covariance_coloured, gain)[3]
    return PhysicalFit(m, c, 0.0, cov, gain, True, free, cov_col)


#: an integrator's output-error fit from rest is kept when it explains this much of the record and its
#: b0 and a1 are determined allowing for the residual's colour; below, the simulation drifts with forces
#: the linear model lacks and its b0 and a1 are whatever best bends that drift
INTEGRATOR_MIN_FIT_PERCENT = 50.0


def _determined_integrator(fit: Fit) -> bool:
    if not fit.fit_percent >= INTEGRATOR_MIN_FIT_PERCENT or fit.covariance_coloured is None:
        return False
    std = np.sqrt(np.clip(np.diag(fit.covariance_coloured)[:2], 0.0, None))
    return bool(std[0] <= MAX_RELATIVE_STD * abs(fit.b0) and std[1] <= MAX_RELATIVE_STD * abs(fit.a1))


def _equation_error_integrating(u, y, fs_Hz: float, intersample: str) -> Fit:
    T = 1.0 / fs_Hz
    acc = (y[2:] - 2.0 * y[1:-1] + y[:-2]) / T**2
    vel = (y[2:] - y[:-2]) / (2.0 * T)
    u_held = 0.5 * (u[1:-1] + u[:-2])  # the input over the two intervals the second difference spans
    X = np.column_stack([u_held, -vel])
    theta, *_ = np.linalg.lstsq(X, acc, rcond=None)
    b0, a1 = float(theta[0]), float(theta[1])
    if not (b0 > 0 and a1 > 0):
        raise Failure(f"the equation-error fit of an integrating plant gave b0 = {b0:.4g}, a1 = {a1:.4g}: not a "
                      "physical drive (check the signs and columns of the record)")
    r = acc - X @ theta
    inv = np.linalg.pinv(X.T @ X)
    s2 = float(r @ r) / max(r.size - 2, 1)
    cov = np.zeros((3, 3))
    cov[:2, :2] = s2 * inv
    cov_col = np.zeros((3, 3))
    cov_col[:2, :2] = hac_covariance(X, r, max(25, int(10 * fs_Hz / a1)) if a1 > 0 else 25, inv=inv)
    yhat = simulate_tf(b0, a1, 0.0, u, fs_Hz, intersample)
    return Fit(b0=b0, a1=a1, a0=0.0, covariance=cov, offset=0.0, offset_std=0.0, fit_percent=fit_percent(y, yhat),
               yhat=yhat, residuals=y - yhat, converged=True, n_iterations=0, message="equation error",
               intersample=intersample, sample_rate_Hz=fs_Hz, sigma=float(np.std(y - yhat)), n_parameters=2,
               fixed=("a0",), covariance_coloured=cov_col)


def _integrating_choice(u, y, fs_Hz, gain, intersample, source):
    """(the integrating fit (k = 0), a note) for a record the fit with a spring failed on (a free fit that
    succeeds has a determined a0 > 0, and nests the integrator), or (None, None) when it fails too."""
    try:
        integ = _integrating_fit(u, y, fs_Hz, gain, intersample, source)
    except (Failure, InputError):  # not an integrator either: the free fit's error stands
        return None, None
    how = ("the equation-error estimate on the measured motion (the simulation from rest of a linear integrator "
           f"drifts here: fit {integ.tf.fit_percent:.3g} %; the forces it lacks, e.g. friction or a constant force, "
           "are what nanocal diagnose looks for)") if integ.tf.message == "equation error" else "the output-error fit"
    return integ, (f"{source}: no spring (k = 0): the data are those of an integrating plant, b0 / (s^2 + a1 s) "
                   "(the fit with a spring failed); "
                   f"m and c are {how}")


def identify(
    record,
    model=None,
    validation=None,
    *,
    intersample: str = "zoh",
    generic: bool = False,
    keep_stiffness: bool = False,
    offset: bool = False,
    keep_law: bool = False,
    unusual_stage: bool = False,
) -> IdentifyResult:
    """Identify the linear model from an open-loop working record (a nanocal.records.Record, or a record
    file's path) and check it on a ``validation`` record (fit % only).

    ``model`` (default: nanocal.model.default_model()) gives kf kd for the physical values and,
    with ``keep_stiffness``, the stiffness k that is kept (m and c estimated, section 6.3).
    ``offset`` also estimates a constant output offset. The result's ``model`` is the input model
    with the identified m, c (and k): its plant spring is linear (k x), since a second-order fit
    says nothing of the flexure law's errorL/errorN, which the model keeps for the controller's
    feedforward; ``keep_law`` keeps the input model's law as the plant's spring (a model whose law
    was tuned), except for a ``generic`` record (not from the rig).

    On the rig's records (not ``generic``), a mass or stiffness more than UNIT_SLIP_FACTOR times the
    model's either way is refused as a unit slip (a voltage in mV, a position in mm) unless
    ``unusual_stage`` says that the stage really is that different.

    Raises InputError (naming the record) for a record that cannot identify the model and
    Failure for a fit that does not converge or gives no physical model.
    """
    from nanocal.model import as_model
    from nanocal.records import as_record

    intersample = check_intersample(str(getattr(intersample, "value", intersample)))
    model = as_model(model, default=True)
    record = as_record(record, kind="open", generic=generic)
    if validation is not None:
        validation = as_record(validation, "validation", kind="open", generic=generic)
    warnings: dict[str, str] = {}
    u, y, fs = record.voltage_V, record.position_m, record.sample_rate_Hz
    if not offset and np.ptp(y) > 0 and abs(y[0]) > 0.05 * np.ptp(y):
        warnings["start"] = (
            f"{record.source}: position_m starts at {y[0]:.4g}, not at rest at 0; the model starts from rest, "
            "so a constant offset of the encoder biases the fit (estimate an offset)"
        )
    kept_k = model.linear.stiffness_N_per_m if keep_stiffness else None
    def fit_once(initial_state=False):
        return fit_physical(u, y, fs, model.linear.gain_N_per_V, stiffness_N_per_m=kept_k, intersample=intersample,
                            offset=offset, source=record.source, initial_state=initial_state)

    states: dict = {}
    try:
        phys, failed = fit_once(), None
    except (Failure, InputError) as exc:
        phys, failed = None, exc
    if phys is None and generic and not keep_stiffness and not offset:
        # a system that may have no spring (a drive on a rail): b0 / (s^2 + a1 s) when the data say k = 0
        phys, spring_note = _integrating_choice(u, y, fs, model.linear.gain_N_per_V, intersample, record.source)
        if spring_note:
            warnings["spring"] = spring_note
    if phys is None:
        _refuse_unfitted(failed, offset, u, y)
    if not generic and not unusual_stage:
        _check_unit_slip(phys, model, record.source)
    # a record that does not start at rest (cut mid-motion) is fitted from its estimated initial state
    if phys.stiffness_N_per_m == 0.0:  # no spring: a position offset never decays, so no rest test is made
        states["working"] = {"state": "rest", "position_m": 0.0, "velocity_mps": 0.0,
                             "test": "not made: without a spring the initial position's response never decays"}
        state_warning = None
    else:
        phys, states["working"], state_warning = _working_state(phys, record, lambda: fit_once(True), keep_stiffness)
    if state_warning is not None:
        warnings.pop("start", None)  # the start is the estimated state, not an encoder offset
        warnings["initial_state"] = state_warning
    fit = phys.tf
    resid = residual_analysis(u, fit.residuals)
    yv_hat = fit_v = states["validation"] = None
    if validation is not None:
        yv_hat, fit_v, states["validation"] = _validation_fit(fit, validation, intersample)
        if states["validation"]["state"] == "estimated":
            warnings["validation_state"] = _state_warning(validation.source, states["validation"],
                                                          "the validation fit is simulated")
    try:
        new, linearised, shift, mismatch = _updated_model(model, phys, generic=generic,
                                                          keep_stiffness=keep_stiffness, keep_law=keep_law)
    except ValueError as exc:  # e.g. a natural frequency beyond what the model's sample rate can simulate
        raise InputError(
            f"{record.source}: the identified model does not fit the model's rig: {exc}; the record is sampled at "
            f"{fs:.6g} Hz: if its time column is not in seconds, give its time_unit", parameter="time_unit") from None
    if mismatch:
        warnings["model"] = _MISMATCH_WARNING
    if not resid["passed"] and _residual_warning(resid) is not None:
        warnings["residuals"] = _residual_warning(resid)
    return IdentifyResult(
        model=new, input_model=model, physical=phys, residual_test=resid, record=record,
        validation_record=validation, validation_yhat=yv_hat, validation_fit_percent=fit_v,
        intersample=intersample, generic=generic, keep_stiffness=keep_stiffness, offset=offset, keep_law=keep_law,
        spring_linearised=linearised, law_errorL_shift_N_per_m=shift, warnings_by_topic=warnings,
        initial_state=states,
    )


# ---- figures ---------------------------------------------------------------------------------


def _envelope(t: np.ndarray, y: np.ndarray, buckets: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """A long trace reduced for plotting: the minimum and maximum of each of ``buckets`` slices
    (what a screen would show of it); short traces are returned as they are."""
    n = y.size
    if n <= 4 * buckets:
        return t, y
    edges = np.linspace(0, n, buckets + 1).astype(int)
    lo = np.minimum.reduceat(y, edges[:-1])
    hi = np.maximum.reduceat(y, edges[:-1])
    tt = np.repeat(t[edges[:-1]], 2)
    yy = np.column_stack([lo, hi]).ravel()
    return tt, yy


def _record_figure(name, title, t, u, y, yhat, fp, generic):
    """Input, measured and simulated output and the simulation error of one record."""
    from nanocal.plotting import FigureItem, length_unit, new_figure

    # the rig's records are in m and V, shown in nm, µm or mm by their scale; a generic record keeps its units
    if generic:
        ys, yunit, es, eunit = 1.0, "record units", 1.0, "record units"
    else:
        (ys, yunit), (es, eunit) = length_unit(y), length_unit(y - yhat)
    fig, axes = new_figure(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(*_envelope(t, u), lw=0.6)
    axes[0].set_ylabel("voltage [V]")
    axes[1].plot(*_envelope(t, y * ys), "b-", lw=0.7, label="measured")
    axes[1].plot(*_envelope(t, yhat * ys), "r--", lw=0.7, label="simulated (identified model)")
    axes[1].set_ylabel(f"position [{yunit}]")
    axes[1].legend(fontsize=8)
    axes[2].plot(*_envelope(t, (y - yhat) * es), "k-", lw=0.5)
    axes[2].set_ylabel(f"residual [{eunit}]")
    axes[2].set_xlabel("time [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[0].set_title(f"{title}: fit {fp:.2f} %")
    return FigureItem(name, title, "Input, measured and simulated output (the model's own simulation) and the "
                                   f"simulation error, in {eunit}.", fig)


def _residual_figure(resid: dict):
    """Autocorrelation of the residuals and their cross-correlation with the input, 99 % bounds."""
    from nanocal.plotting import FigureItem, new_figure

    fig, (a1, a2) = new_figure(2, 1, figsize=(8, 6))
    b = resid["bound"]
    a1.stem(resid["lags"], resid["autocorrelation"], basefmt=" ")
    a1.axhspan(-b, b, color="c", alpha=0.25, label="99 % bounds")
    a1.set_xlabel("lag [samples]")
    a1.set_ylabel("r_ee(τ) / r_ee(0)")
    a1.set_title("Autocorrelation of the residuals")
    a1.legend(fontsize=8)
    a2.stem(resid["cross_lags"], resid["cross_correlation"], basefmt=" ")
    a2.axhspan(-b, b, color="c", alpha=0.25, label="99 % bounds")
    a2.set_xlabel("lag [samples]")
    a2.set_ylabel("normalised r_eu(τ)")
    a2.set_title("Cross-correlation of the residuals with the input")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    return FigureItem("residuals", "Residual analysis",
                      "As MATLAB's resid: residuals white and independent of the input when inside the bounds "
                      f"({'passed' if resid['passed'] else 'failed'}).", fig)


def bode_band(b0: float, a1: float, a0: float, covariance, f_Hz):
    """Magnitude [dB] and phase [deg] of b0/(s^2 + a1 s + a0) at ``f_Hz`` with one standard
    deviation of each, propagated from the 3x3 ``covariance`` of (b0, a1, a0) by the delta method:
    with g = ln H, dg/db0 = 1/b0, dg/da1 = -s/D, dg/da0 = -1/D (D = s^2 + a1 s + a0), and
    20 log10|H| = (20/ln 10) Re g, phase = Im g, so var = Jr C Jr^T with Jr the real (or
    imaginary) part of dg/dtheta. Returns (h, magnitude_dB, magnitude_std_dB, phase_deg, phase_std_deg)."""
    f = np.asarray(f_Hz, dtype=float)
    s = 2j * np.pi * f
    d = s**2 + a1 * s + a0
    h = b0 / d
    grad = np.stack([np.full(s.shape, 1.0 / b0, dtype=complex), -s / d, -1.0 / d], axis=-1)
    cov = np.asarray(covariance, dtype=float)
    jm = (20.0 / math.log(10.0)) * grad.real
    jp = np.degrees(grad.imag)
    std_m = np.sqrt(np.clip(np.einsum("ni,ij,nj->n", jm, cov, jm), 0.0, None))
    std_p = np.sqrt(np.clip(np.einsum("ni,ij,nj->n", jp, cov, jp), 0.0, None))
    return h, 20.0 * np.log10(np.abs(h)), std_m, np.degrees(np.unwrap(np.angle(h))), std_p


def _bode_figure(result: IdentifyResult):
    """Bode plot: old model vs new (Fig. 6.14) with the new model's ±2σ band, the empirical FRF overlaid."""
    from nanocal.analysis.frequency import h1_estimate
    from nanocal.plotting import FigureItem, bode_axes, magnitude_db, new_figure

    rec, fit, intersample = result.record, result.fit, result.intersample
    mag_unit = "output unit / input unit" if result.generic else "m/V"
    fs = rec.sample_rate_Hz
    f = np.geomspace(max(fs / rec.n_samples, 0.1), fs / 2, 800)
    s = 2j * np.pi * f
    lin = result.input_model.linear
    h_old = lin.gain_N_per_V / (lin.mass_kg * s**2 + lin.damping_Ns_per_m * s + lin.stiffness_N_per_m)
    cov = fit.covariance_coloured if fit.covariance_coloured is not None else fit.covariance
    h_new, m_new, sm, p_new, sp = bode_band(fit.b0, fit.a1, fit.a0, cov, f)
    h_dis = discrete_frequency_response(fit.b0, fit.a1, fit.a0, fs, f, intersample)
    frf = h1_estimate(rec.voltage_V, rec.position_m, fs)
    fig, (am, ap) = new_figure(2, 1, figsize=(8, 7), sharex=True)
    good = (frf.coherence > 0.5) & (frf.frequency_Hz > 0)
    ef, eh = frf.frequency_Hz, frf.response
    new_label = "new model" + (" (kept stiffness)" if result.keep_stiffness else "")
    band_label = f"{new_label} ±2σ (parameter covariance, delta method)"
    am.plot(ef[ef > 0], magnitude_db(eh)[ef > 0], ".", color="0.6", ms=2, label="empirical FRF (H1, measured)")
    am.plot(f, magnitude_db(h_old), "b-", lw=1.2, label="old model (input model file)")
    am.fill_between(f, m_new - 2 * sm, m_new + 2 * sm, color="r", alpha=0.25, lw=0, label=band_label)
    am.plot(f, m_new, "r-", lw=1.2, label=new_label)
    am.plot(f, magnitude_db(h_dis), "r:", lw=1.0, label=f"new model as sampled ({intersample})")
    am.legend(fontsize=8)
    ap.plot(ef[good], np.degrees(np.unwrap(np.angle(eh)))[good], ".", color="0.6", ms=2)
    ap.plot(f, np.degrees(np.unwrap(np.angle(h_old))), "b-", lw=1.2)
    ap.fill_between(f, p_new - 2 * sp, p_new + 2 * sp, color="r", alpha=0.25, lw=0, label=band_label)
    ap.plot(f, p_new, "r-", lw=1.2)
    ap.plot(f, np.degrees(np.unwrap(np.angle(h_dis))), "r:", lw=1.0)
    bode_axes(am, ap, mag_unit)
    am.set_title("Bode plot: old vs new model (Fig. 6.14)")
    i = int(np.argmax(sm))
    return FigureItem("bode", "Bode plot",
                      f"Magnitude (dB re 1 {mag_unit}) and phase of the old model (eq. 6.2 form, the input model) and "
                      "the identified one, with the measured frequency response (H1 estimate; phase where coherence "
                      "> 0.5). The shaded band is ±2 standard deviations of the identified model, propagated from "
                      "the covariance of b0, a1, a0 (the one of the reported uncertainties) by the delta method: at "
                      f"most ±{2 * sm[i]:.3g} dB (at {f[i]:.4g} Hz) and ±{2 * sp.max():.3g}°. The dotted line is the "
                      "identified model as seen through the sampling (hold and sampling delay).", fig)


def _figures(result: IdentifyResult) -> list:
    rec, fit = result.record, result.fit
    t = rec.time_s - rec.time_s[0]
    items = [_record_figure("working_fit", "Working data", t, rec.voltage_V, rec.position_m, fit.yhat,
                            fit.fit_percent, result.generic)]
    val = result.validation_record
    if val is not None:
        yv = val.position_m
        tv = np.arange(yv.size) / val.sample_rate_Hz
        items.append(_record_figure("validation_fit", "Validation data", tv, val.voltage_V, yv,
                                    result.validation_yhat, result.validation_fit_percent, result.generic))
    items.append(_residual_figure(result.residual_test))
    items.append(_bode_figure(result))
    return items
