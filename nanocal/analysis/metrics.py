"""Figures of merit shared by every analysis: MATLAB compare's fit % and the step-test errors.

One implementation of each; identification, diagnosis, tuning, calibration and the reports use
these.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fit_percent", "max_transient_error", "max_transient_error_percent", "step_metrics", "target_key"]


def fit_percent(y, yhat) -> float:
    """MATLAB compare's fit: 100 (1 - ||y - yhat|| / ||y - mean(y)||) [%] (NaN for a constant y)."""
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    den = float(np.linalg.norm(y - y.mean()))
    if den == 0:
        return float("nan")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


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
