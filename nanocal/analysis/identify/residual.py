"""The residual tests of an identified model (MATLAB resid): whiteness and independence of the input
(nanocal.analysis.identify)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["residual_analysis"]


# ============================================================================================
# Residual analysis (MATLAB resid)
# ============================================================================================


def _unit_rms(a: np.ndarray) -> np.ndarray:
    """a over its RMS (a itself when it is all zero), without squaring a value first."""
    peak = float(np.max(np.abs(a))) if a.size else 0.0
    if not peak > 0:
        return a
    a = a / peak
    return a / math.sqrt(float(a @ a) / a.size)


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
    # each scaled to unit RMS first (the correlations have no unit): a record in any units, up to the
    # reader's limit either way, keeps r_ee(0) r_uu(0) within double precision
    ec, uc = (_unit_rms(a - a.mean()) for a in (e, u))
    lags = np.arange(0, max_lag + 1)
    auto = np.array([float(ec[t:] @ ec[: n - t]) / n for t in lags])
    xlags = np.arange(-max_lag, max_lag + 1)
    cross = []
    for t in xlags:
        v = float(ec[t:] @ uc[: n - t]) if t >= 0 else float(ec[: n + t] @ uc[-t:])
        cross.append(v / n)
    cross = np.array(cross)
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
