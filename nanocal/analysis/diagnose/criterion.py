"""The criterion: an effect is accepted when it lowers the BIC (training blocks), raises the held-out
log-likelihood, its own size stands beyond SIGNIFICANCE standard deviations, and it adds at least
MIN_FIT_GAIN points of held-out fit (a size that matters).
"""

from __future__ import annotations

import math

import numpy as np

from nanocal.analysis.diagnose.candidates import LINEAR, _after_catalogue
from nanocal.analysis.diagnose.evidence import Evidence
from nanocal.analysis.diagnose.fit import CandidateFit, _FullData
from nanocal.analysis.diagnose.noise import NoiseModel, _param_std, sandwich_covariance
from nanocal.analysis.metrics import fit_percent
from nanocal.model import StageModel

__all__ = ["LINEAR_TOLERANCE", "MIN_BIC_GAIN", "MIN_FIT_GAIN", "MIN_HELD_OUT_GAIN", "SIGNIFICANCE"]


MIN_BIC_GAIN = 10.0  # strong evidence on the BIC scale (training blocks)
MIN_HELD_OUT_GAIN = 10.0  # log-likelihood gain on the held-out blocks (nothing there was fitted)
MIN_FIT_GAIN = 0.05  # points of held-out fit % an effect must add (its size: 1/2000 of the output's variation)
LINEAR_TOLERANCE = 0.01  # linear_mismatch: m, c or k must move by more than this fraction
SIGNIFICANCE = 3.0  # an effect's own parameter must lie this many standard deviations from zero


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
    if (catalogue_best is None or catalogue_best.name == LINEAR or best is None or not _after_catalogue(best.name)
            or best.delta_bic < catalogue_best.delta_bic - MIN_BIC_GAIN):
        return best
    return catalogue_best
