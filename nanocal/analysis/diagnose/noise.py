"""The noise model shared by all candidates of an iteration: an AR model of the residual, its
prewhitening, and the sandwich covariance of an output-error estimate under it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["AR_ORDER", "NoiseModel", "sandwich_covariance"]


AR_ORDER = 24  # the noise model's order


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
