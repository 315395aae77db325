"""Figures of merit shared by every analysis: MATLAB compare's fit %, the test whether a record
starts at rest, and the step-test errors.

One implementation of each; identification, diagnosis, tuning, calibration and the reports use
these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["REST_LEVEL", "InitialStateTest", "fit_percent", "max_transient_error", "max_transient_error_percent",
           "rest_test", "step_metrics", "target_key"]

#: level of the test "the record starts at rest": below this p-value the initial state is estimated
REST_LEVEL = 1e-3


def fit_percent(y, yhat) -> float:
    """MATLAB compare's fit: 100 (1 - ||y - yhat|| / ||y - mean(y)||) [%] (NaN for a constant y)."""
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    den = float(np.linalg.norm(y - y.mean()))
    if den == 0:
        return float("nan")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


@dataclass
class InitialStateTest:
    """Does a record start at rest? The least-squares initial state and the Wald test that decides.

    ``coefficients`` multiply the columns of the free response the test was given (for a linear
    model: the output's response to a unit initial position and a unit initial velocity);
    ``free_response`` is their weighted sum, what the simulation from rest lacks (zeros when at rest).
    """

    estimated: bool  # True: the record is not at rest at its start (p_value < level)
    coefficients: np.ndarray
    statistic: float  # the Wald statistic, chi-square with len(coefficients) degrees of freedom at rest
    p_value: float
    level: float
    max_lag: int  # samples of the residual's autocovariance the test allows for
    free_response: np.ndarray = field(repr=False)

    def summary(self) -> dict:
        return {"test": "Wald test of the initial state (chi-square, Newey-West covariance of the residual)",
                "statistic": self.statistic, "p_value": self.p_value, "level": self.level,
                "dof": int(self.coefficients.size), "max_lag": self.max_lag}


def hac_covariance(X: np.ndarray, r: np.ndarray, max_lag: int, *, inv: np.ndarray | None = None,
                   n_free: int | None = None) -> np.ndarray:
    """(X^T X)^-1 X^T R X (X^T X)^-1, R the autocovariance of r with a Bartlett window to max_lag (Newey-West):
    the covariance of a least-squares estimate whose residual is coloured (noise filtered by the plant, and
    the model's own error). ``inv``: (X^T X)^-1 if known; ``n_free``: the estimated parameters (default
    the columns of X) for the residual's degrees of freedom."""
    from scipy.fft import irfft, next_fast_len, rfft

    n, q = X.shape
    n_free = q if n_free is None else n_free
    L = int(max(0, min(max_lag, n - 1)))
    nfft = next_fast_len(n + L + 1, real=True)
    Er = rfft(r, nfft)
    gamma = irfft(Er.real**2 + Er.imag**2, nfft)[: L + 1] / max(n - n_free, 1)
    w = (1.0 - np.arange(L + 1) / (L + 1.0)) * gamma
    F = rfft(X, nfft, axis=0)
    B = np.empty((q, q))
    for j in range(q):
        for k in range(j, q):
            c = irfft(np.conj(F[:, j]) * F[:, k], nfft)
            v = w[0] * c[0]
            if L:
                v += float(np.sum(w[1:] * (c[1: L + 1] + c[nfft - 1: nfft - L - 1: -1])))
            B[j, k] = B[k, j] = v
    inv = np.linalg.pinv(X.T @ X) if inv is None else inv
    return inv @ B @ inv


def rest_test(e, O, *, max_lag: int, level: float = REST_LEVEL) -> InitialStateTest:
    """Is the residual ``e`` of a simulation from rest explained by an initial state (columns ``O``)?

    The initial state is estimated by least squares (as MATLAB's compare does: it maximises the fit)
    and tested by a Wald test at ``level``: W = x0^T Cov^-1 x0, chi-square with q = O.shape[1] degrees
    of freedom, Cov the Newey-West covariance of the estimate (``max_lag`` samples of the residual's
    autocovariance). The plain F-test of the residual sums of squares assumes white residuals; on the
    rig's they are coloured (amplifier noise filtered by the stage) and hold the model's own error
    (a delay, an unmodelled stiffness), which at the record's start look like an initial state: that
    F-test calls records that start at rest not at rest.
    """
    from scipy.stats import chi2

    e = np.asarray(e, dtype=float)
    O = np.asarray(O, dtype=float).reshape(e.size, -1)
    n, q = O.shape
    norms = np.linalg.norm(O, axis=0)
    coef, stat, p = np.zeros(q), 0.0, 1.0
    if np.all(np.isfinite(O)) and np.all(np.isfinite(e)) and np.all(norms > 0) and n > q + 2:
        On = O / norms
        cn = np.linalg.lstsq(On, e, rcond=None)[0]
        coef = cn / norms
        r = e - On @ cn
        try:
            cov = hac_covariance(On, r, max_lag)
            stat = float(cn @ np.linalg.solve(cov, cn))
        except np.linalg.LinAlgError:
            stat = 0.0
        if not math.isfinite(stat) or stat < 0:  # a residual exactly explained: nothing left to compare
            stat = math.inf if float(r @ r) == 0.0 and float(e @ e) > 0 else 0.0
        p = float(chi2.sf(stat, q))
    estimated = bool(p < level)
    free = O @ coef if estimated else np.zeros(n)
    return InitialStateTest(estimated, coef if estimated else np.zeros(q), float(stat), float(p), float(level),
                            int(max_lag), free)


def max_transient_error(reference_m, position_m) -> tuple[float, int]:
    """(the largest-magnitude error reference - position [m], signed; its sample index)."""
    e = np.asarray(reference_m, dtype=float) - np.asarray(position_m, dtype=float)
    i = int(np.argmax(np.abs(e)))
    return float(e[i]), i


def max_transient_error_percent(reference_m, position_m, target_m: float) -> float:
    """The max transient error in % of |target| (Table 5.1's figure), signed."""
    return 100.0 * max_transient_error(reference_m, position_m)[0] / abs(float(target_m))


def target_key(target_m: float) -> str:
    """The JSON key of a step target: its signed value in mm ("+0.1", "-1")."""
    return f"{target_m * 1e3:+g}"


def step_metrics(time_s, reference_m, position_m, target_m: float, settle_from_s: float) -> dict:
    """Figures of a closed-loop step (errors are reference - position, signed, in m).

    max transient error: the largest-magnitude error over the record; steady-state error and
    noise: mean and standard deviation of the error over the last 20 % (the hold); overshoot:
    how far the position passes the target in the direction of motion; settling time: from
    `settle_from_s` (end of the rise) until the error stays within max(2 % of target, 3 noise std).
    """
    t = np.asarray(time_s, dtype=float)
    x = np.asarray(position_m, dtype=float)
    e = np.asarray(reference_m, dtype=float) - x
    n = e.size
    e_max, i = max_transient_error(reference_m, position_m)
    tail = e[int(0.8 * n):]
    noise = float(np.std(tail))
    sgn = 1.0 if target_m > 0 else -1.0
    over = float(max(0.0, np.max(sgn * (x - target_m))))
    band = max(0.02 * abs(target_m), 3 * noise)
    outside = np.nonzero((t >= settle_from_s) & (np.abs(e) > band))[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] >= n - 1:
        settling = float("nan")  # never settled within the record
    else:
        settling = float(t[outside[-1] + 1] - settle_from_s)
    return {
        "target_m": float(target_m),
        "max_transient_error_m": e_max,
        "max_transient_error_percent": float(100.0 * e_max / abs(target_m)),
        "time_of_max_error_s": float(t[i]),
        "steady_state_error_m": float(np.mean(tail)),
        "noise_std_m": noise,
        "overshoot_m": over,
        "overshoot_percent": 100.0 * over / abs(target_m),
        "settling_time_s": settling,
        "settling_band_m": band,
    }
