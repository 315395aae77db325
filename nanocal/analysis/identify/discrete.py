"""The exact discretisation of b0 / (s^2 + a1 s + a0) for a held (ZOH) or ramped (FOH) input, its simulation
and frequency response (nanocal.analysis.identify)."""

from __future__ import annotations

import numpy as np

from nanocal.errors import InputError
from nanocal.sim.discretise import INTERSAMPLE, input_generator, sample_matrices, split_exponential
from nanocal.sim.kernels import _simulate_kernel

__all__ = ["MIN_PERIODS", "MIN_SAMPLES", "MAX_RELATIVE_STD", "MIN_FIT_PERCENT", "check_intersample", "discretise",
           "free_response", "simulate_tf", "discrete_frequency_response"]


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
