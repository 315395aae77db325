"""The one discretisation of a linear system whose input is held or ramped over a sample.

For dx/dt = A x + B u(t) with u(t) = u0 + (u1 - u0) t/T over [0, T] (a ramp; a held input has
u1 = u0), the exact solution is x(T) = Phi x0 + G_hold u0 + G_ramp (u1 - u0), and all three come
from one matrix exponential of the augmented generator (Van Loan's construction):

    exp([[A T, B T, 0], [0, 0, 1], [0, 0, 0]]) = [[Phi, G_hold, G_ramp], [0, 1, 1], [0, 0, 1]].

ZOH (the rig's DAC): x[k+1] = Phi x[k] + G_hold u[k].
FOH (MATLAB iddata's InterSample 'foh'): x[k+1] = Phi x[k] + (G_hold - G_ramp) u[k] + G_ramp u[k+1].

The plant's piecewise parts, identification's sensitivities, the model's sampled frequency
response and the diagnosis's mode responses all use these functions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["INTERSAMPLE", "expm", "input_generator", "split_exponential", "hold_ramp", "sample_matrices"]

INTERSAMPLE = ("zoh", "foh")


def expm(M: np.ndarray) -> np.ndarray:
    """exp(M) of a small matrix (compiled Taylor series with scaling and squaring, no BLAS).

    M is balanced first by a diagonal similarity of powers of two (scipy's matrix_balance; exact in
    floating point), exp(M) = D exp(D^-1 M D) D^-1: a system in other units (a mass of 1e-23, an input
    gain of 1e24 per second) has entries far apart, and the squarings that the largest one asks for
    would swamp the rest (a record in units of 1e19 was simulated 9.5 times too large)."""
    from scipy.linalg import matrix_balance

    from nanocal.sim.kernels import expm_small

    M = np.ascontiguousarray(M, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):  # scipy casts the (unused) permutation's floats to int
        bal, (scale, _perm) = matrix_balance(M, permute=False, separate=True)
    return expm_small(np.ascontiguousarray(bal)) / scale[None, :] * scale[:, None]


def input_generator(A: np.ndarray, B: np.ndarray, T: float) -> np.ndarray:
    """The (n+2)x(n+2) generator whose exponential holds Phi, G_hold and G_ramp over T."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    n = A.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = A * T
    M[:n, n] = np.asarray(B, dtype=float).reshape(n) * T
    M[n, n + 1] = 1.0  # the ramp (u1 - u0) t/T, time already scaled by T
    return M


def split_exponential(E: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, G_hold, G_ramp) from the exponential of ``input_generator`` (or a block of one)."""
    return E[:n, :n].copy(), E[:n, n].copy(), E[:n, n + 1].copy()


def hold_ramp(A: np.ndarray, B: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, G_hold, G_ramp) of dx/dt = A x + B u over a time T >= 0 (T = 0 gives (I, 0, 0))."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    n = A.shape[0]
    if T <= 0:
        return np.eye(n), np.zeros(n), np.zeros(n)
    return split_exponential(expm(input_generator(A, B, T)), n)


def sample_matrices(Phi: np.ndarray, G_hold: np.ndarray, G_ramp: np.ndarray, intersample: str):
    """(Phi, H0, H1) with x[k+1] = Phi x[k] + H0 u[k] + H1 u[k+1] for 'zoh' (H1 = 0) or 'foh'."""
    if intersample == "foh":
        return Phi, G_hold - G_ramp, G_ramp
    if intersample == "zoh":
        return Phi, G_hold, np.zeros_like(G_hold)
    raise ValueError(f"intersample must be one of {', '.join(INTERSAMPLE)}, got {intersample!r}")
