"""The output-error fit of b0 / (s^2 + a1 s + a0) and its results (Fit, PhysicalFit): input checks, starts,
the variable-projection least squares, covariances and the physical m, c, k (nanocal.analysis.identify)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nanocal.analysis.metrics import fit_percent, hac_covariance
from nanocal.errors import Failure, InputError
from nanocal.sim.kernels import _gram_kernel, _residual_kernel
from nanocal.analysis.identify.discrete import (MAX_RELATIVE_STD, MIN_FIT_PERCENT, MIN_PERIODS, MIN_SAMPLES,


    _TF_NAMES, _impulse_columns, _impulse_states, _unit_columns, check_intersample)

__all__ = ["Undetermined", "Fit", "PhysicalFit", "check_excitation", "fit_second_order", "fit_physical"]


# ============================================================================================
# Results
# ============================================================================================


class Undetermined(Failure):
    """The fit converged but the record does not determine a parameter: too little excitation."""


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


def check_excitation(u, y, fs_Hz: float, source: str = "record", accept_low_snr: bool = False) -> str | None:
    """Refuse (InputError naming ``source``) a record that cannot identify anything: too short, or
    an output that does not respond to its input (nanocal.analysis.response.check_response; with
    ``accept_low_snr`` not refused for that, and the warning to give returned)."""
    from nanocal.analysis.response import check_arrays, check_response

    u, y = check_arrays(u, y, source)
    if not (np.isfinite(fs_Hz) and fs_Hz > 0):
        raise InputError(f"{source}: the sample rate must be > 0 Hz, got {fs_Hz!r}")
    if u.size < MIN_SAMPLES:
        raise InputError(f"{source}: {u.size} samples are too few to identify a second-order model "
                         f"(at least {MIN_SAMPLES})")
    test = check_response(u, y, fs_Hz, source, accept_low_snr=accept_low_snr)
    if test is not None and not test.responds:
        from nanocal.analysis.response import low_snr_warning

        return low_snr_warning(source, test)
    return None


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


def _validate_tf(b0, a1, a0, cov, fs_Hz, n, source, converged, message, fixed=(), fit=100.0,
                 min_fit=MIN_FIT_PERCENT):
    """Failure for a fit that did not converge or is not physical; InputError for too short a record.
    ``min_fit``: the least fit % (0 for a record accepted at a low signal-to-noise ratio, where even the
    true model explains little: its parameters' determinacy is then the test)."""
    vals = {"b0": b0, "a1": a1, "a0": a0}
    if not converged:
        raise Failure(f"{source}: the output-error fit did not converge ({message})")
    if not all(math.isfinite(v) for v in vals.values()):
        raise Failure(f"{source}: the fit gave non-finite parameters ({', '.join(f'{k}={v}' for k, v in vals.items())})")
    if not (fit >= min_fit and fit > 0):
        raise Failure(
            f"{source}: the fit did not find a model: it explains {fit:.3g} % of the output (fit below "
            f"{min_fit:g} %); the output does not respond to the input measurably (noise only?)"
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
    accept_low_snr: bool = False,
) -> Fit:
    """Output-error fit of b0/(s^2 + a1 s + a0) to input u and output y sampled at fs_Hz.

    The model starts from rest at the first sample (y[0] = 0, plus ``offset`` if estimated) and is
    simulated exactly for ``intersample`` ("zoh" or "foh"). ``keep_stiffness_a0`` fixes a0 (then
    b0 and a1 are estimated). ``offset=True`` also estimates a constant output offset.
    ``accept_low_snr``: an output that the response test cannot tell from noise is fitted anyway.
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
    check_excitation(u, y, fs_Hz, source, accept_low_snr)
    min_fit = 0.0 if accept_low_snr else MIN_FIT_PERCENT
    if keep_stiffness_a0 is not None and not (math.isfinite(keep_stiffness_a0) and keep_stiffness_a0 >= 0):
        raise InputError(f"keep_stiffness_a0 must be >= 0, got {keep_stiffness_a0!r}", parameter="keep_stiffness_a0")
    prob = _Problem(u, y, fs_Hz, intersample, offset)
    theta, sol, vp, mapping = _optimise_free(prob, source, keep_stiffness_a0)
    if initial_state:
        return _fit_with_state(u, y, fs_Hz, intersample, offset, keep_stiffness_a0, theta, mapping, source, min_fit)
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
    _validate_tf(b0, a1, a0, cov_all[:3, :3], fs_Hz, y.size, source, converged, sol.message, fixed, fp, min_fit)
    return Fit(
        b0=float(b0), a1=float(a1), a0=float(a0), covariance=cov_all[:3, :3],
        offset=float(off), offset_std=float(math.sqrt(max(cov_all[3, 3], 0.0))) if offset else 0.0,
        fit_percent=fp, yhat=yhat, residuals=y - yhat, converged=converged,
        n_iterations=int(sol.nfev), message=str(sol.message), intersample=intersample, sample_rate_Hz=fs_Hz,
        sigma=sigma_n * prob.sy, n_parameters=len(free), fixed=fixed, covariance_coloured=cov_col[:3, :3],
    )


def _fit_with_state(u, y, fs_Hz, intersample, offset, keep_a0, theta0, mapping, source,
                    min_fit=MIN_FIT_PERCENT) -> Fit:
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
    _validate_tf(b0, a1, a0, cov_all[:3, :3], fs_Hz, y.size, source, converged, sol.message, fixed, fp, min_fit)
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
    accept_low_snr: bool = False,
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
        return _fit_keep_stiffness(u, y, fs_Hz, gain_N_per_V, float(stiffness_N_per_m), intersample, offset, source,
                                   accept_low_snr)
    free = fit_second_order(u, y, fs_Hz, intersample=intersample, offset=offset, source=source,
                            initial_state=initial_state, accept_low_snr=accept_low_snr)
    m, c, k, cov = _tf_to_physical(free.b0, free.a1, free.a0, free.covariance, gain_N_per_V)
    cov_col = _tf_to_physical(free.b0, free.a1, free.a0, free.covariance_coloured, gain_N_per_V)[3]
    return PhysicalFit(m, c, k, cov, gain_N_per_V, False, free, cov_col)


def _fit_keep_stiffness(u, y, fs_Hz, gain, k, intersample, offset, source, accept_low_snr=False) -> PhysicalFit:
    if not (math.isfinite(k) and k > 0):
        raise InputError(f"stiffness_N_per_m, the kept stiffness, must be > 0 N/m, got {k!r}",
                         parameter="stiffness_N_per_m")
    intersample = check_intersample(intersample)
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    fs_Hz = float(fs_Hz)
    check_excitation(u, y, fs_Hz, source, accept_low_snr)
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
    _validate_tf(b0, a1, a0, cov_tf, fs_Hz, y.size, source, converged, sol.message, ("a0",), fp,
                 0.0 if accept_low_snr else MIN_FIT_PERCENT)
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
