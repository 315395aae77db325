"""Excitation and reference signals: plain functions over arrays (SI units).

Every generator takes the sample rate ``fs_Hz`` and returns float64 arrays of shape ``(N,)``
sampled at ``t = n / fs_Hz``, ``n = 0 .. N-1``. Random signals take ``seed: int`` and draw from
``numpy.random.default_rng(seed)`` only, so equal arguments give bit-identical arrays.

Durations (rise, start, hold, dwell, bit period, multisine period, sine duration) must be a whole
number of samples (to 1e-9 of a sample): nothing is rounded silently.

Bad arguments raise :class:`nanocal.errors.InputError` with a one-line message that names the
parameter as this module spells it (``rise_s``, ``f1_Hz``, ``order``, ...) and carries that name
in ``InputError.parameter``; the command layer rewords it with the CLI's option.

Thesis references: s-curve eq. 4.1 and Appendix B; velocity/acceleration references Fig. 4.4;
chirp 0 -> 300 Hz at 1 Hz/s (chapter 6, Fig. 6.1/6.2); rate limiter section 6.1; PRBS section 6.3.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from scipy.signal import max_len_seq

from nanocal.errors import InputError

__all__ = [
    "Signal",
    "SCurve",
    "Chirp",
    "PRBS",
    "Multisine",
    "s_curve",
    "s_curve_analytic",
    "rate_limit",
    "exceeds_rate",
    "chirp",
    "prbs",
    "multisine",
    "step_sequence",
    "sine",
    "export_matlab_struct",
    "MAX_SAMPLES",
    "check_samples",
]

#: Largest signal any generator builds or any simulation runs (5 million samples: 83 min at 1 kHz, 40 MB
#: per float64 column); beyond this a typo in an option or a model's sample rate is far more likely than a real
#: need, and the user gets a message, not a MemoryError (one limit for every command, issue 26).
MAX_SAMPLES = 5_000_000

_WHOLE_TOL = 1e-9  # tolerance, in samples (relative for long durations), of "whole number"


# --------------------------------------------------------------------------------------------
# result types


@dataclass(frozen=True)
class Signal:
    """A sampled signal. ``time_s``: (N,) s; ``signal``: (N,) in the caller's unit."""

    time_s: np.ndarray
    signal: np.ndarray


@dataclass(frozen=True)
class SCurve:
    """An s-curve reference (eq. 4.1) and its derivatives, all of shape (N,).

    ``time_s`` s, ``position_m`` m, ``velocity_mps`` m/s, ``acceleration_mps2`` m/s^2.
    """

    time_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray

    @property
    def signal(self) -> np.ndarray:
        """The position reference (alias of ``position_m``, so any result has ``.signal``)."""
        return self.position_m


@dataclass(frozen=True)
class Chirp(Signal):
    """Linear chirp. ``frequency_Hz``: (N,) instantaneous frequency at each sample (Hz),
    the equivalent-frequency axis of Fig. 6.2."""

    frequency_Hz: np.ndarray


@dataclass(frozen=True)
class PRBS(Signal):
    """Maximum-length binary sequence at ±amplitude.

    ``bits_per_period`` = 2**order - 1; ``samples_per_bit`` = bit period * fs.
    """

    bits_per_period: int
    samples_per_bit: int


@dataclass(frozen=True)
class Multisine(Signal):
    """Random-phase multisine. ``excited_frequencies_Hz``: (K,) excited lines, ascending (Hz)."""

    excited_frequencies_Hz: np.ndarray


# --------------------------------------------------------------------------------------------
# argument checks (each message names the parameter; InputError.parameter carries it)


def _num(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{name} must be a number, got {value!r}", parameter=name)
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{name} must be a finite number, got {v:g}", parameter=name)
    return v


def _positive(value: Any, name: str, unit: str) -> float:
    v = _num(value, name)
    if v <= 0.0:
        raise InputError(f"{name} must be > 0 {unit}, got {v:g}".replace(" ,", ","), parameter=name)
    return v


def _non_negative(value: Any, name: str, unit: str) -> float:
    v = _num(value, name)
    if v < 0.0:
        raise InputError(f"{name} must be >= 0 {unit}, got {v:g}".replace(" ,", ","), parameter=name)
    return v


def _integer(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"{name} must be an integer, got {value!r}", parameter=name)
    return int(value)


def _seed(seed: Any) -> int:
    s = _integer(seed, "seed")
    if s < 0:
        raise InputError(f"seed must be a non-negative integer, got {s}", parameter="seed")
    return s


def _periods(periods: Any) -> int:
    p = _integer(periods, "periods")
    if p < 1:
        raise InputError(f"periods must be >= 1, got {p}", parameter="periods")
    return p


def _fs(fs_Hz: Any) -> float:
    return _positive(fs_Hz, "fs_Hz", "Hz")


def _samples(duration_s: float, fs_Hz: float, name: str) -> int:
    """Number of samples in ``duration_s`` (already validated >= 0); refuse a fraction."""
    n = duration_s * fs_Hz
    if not math.isfinite(n) or n > MAX_SAMPLES:
        raise InputError(
            f"{name} = {duration_s:g} s at {fs_Hz:g} Hz is more than the limit of {MAX_SAMPLES} samples",
            parameter=name,
        )
    r = round(n)
    if abs(n - r) > _WHOLE_TOL * max(1.0, abs(n)):
        raise InputError(
            f"{name} = {duration_s:g} s is not a whole number of samples at {fs_Hz:g} Hz "
            f"({n:.6g} samples)",
            parameter=name,
        )
    return int(r)


def _shorter_than_a_sample(name: str, value_s: float, fs_Hz: float) -> InputError:
    return InputError(
        f"{name} = {value_s:g} s is shorter than one sample (1/fs = {1 / fs_Hz:g} s)", parameter=name
    )


def _count(n: int) -> str:
    """A sample count for a message: exact up to 10**15, else as d.dde+N (any size of int)."""
    digits = str(int(n))
    return digits if len(digits) <= 15 else f"{digits[0]}.{digits[1:3]}e+{len(digits) - 1}"


def check_samples(n: float, what: str, parameter=None) -> None:
    """Refuse a run of more than MAX_SAMPLES samples before anything is allocated: ``what`` says what would have
    that many (e.g. "the step test, 1 s at 1e+08 Hz"), ``parameter`` names what sized it."""
    if not math.isfinite(n) or n > MAX_SAMPLES:
        raise InputError(f"{what} would have {_count(int(n)) if math.isfinite(n) else 'infinitely many'} samples, more "
                         f"than the limit of {MAX_SAMPLES}", parameter=parameter)


def _check_size(n: int, hint: str, parameter: tuple[str, ...]) -> None:
    """Refuse more than MAX_SAMPLES; ``hint`` names the parameters to change (``parameter``)."""
    if n > MAX_SAMPLES:
        raise InputError(
            f"the signal would have {_count(n)} samples, more than the limit {MAX_SAMPLES}; {hint}",
            parameter=parameter,
        )


def _below_nyquist(f_Hz: float, fs_Hz: float, name: str, strict: bool = False) -> None:
    nyq = fs_Hz / 2.0
    if f_Hz > nyq:
        raise InputError(f"{name} = {f_Hz:g} Hz is above the Nyquist frequency {nyq:g} Hz", parameter=name)
    if strict and f_Hz == nyq:
        raise InputError(f"{name} = {f_Hz:g} Hz must be below the Nyquist frequency {nyq:g} Hz", parameter=name)


def _time(n: int, fs_Hz: float) -> np.ndarray:
    return np.arange(n, dtype=np.float64) / fs_Hz


# --------------------------------------------------------------------------------------------
# s-curve (eq. 4.1, Appendix B) and its derivatives (Fig. 4.4)


def _harmonic_rise(s_des: float, n_rise: int, fs_Hz: float) -> np.ndarray:
    """Eq. 4.1 sampled at k*Ts, k = 0..n_rise: c*(1 - cos(2 pi f t))/2, (n_rise+1,) samples.

    Same expression and order of operations as Listing B.1 (``S = c*((1-cos(f*2*pi*t))/2)``);
    the last sample is set to ``s_des`` exactly (eq. 4.1 gives it up to rounding).
    """
    t_des = n_rise / fs_Hz
    f = 1.0 / (2.0 * t_des)  # eq. 4.1: f = 1/(2 t_des)
    c = (2.0 * s_des) / (1.0 - math.cos(f * 2.0 * math.pi * t_des))  # eq. 4.1: c (= s_des)
    t = np.arange(n_rise + 1, dtype=np.float64) / fs_Hz
    s = c * ((1.0 - np.cos(f * 2.0 * np.pi * t)) / 2.0)
    s[-1] = s_des
    return s


def _s_curve_grid(target_m, rise_s, fs_Hz, start_s, hold_s):
    target = _num(target_m, "target_m")
    fs = _fs(fs_Hz)
    rise = _positive(rise_s, "rise_s", "s")
    start = _non_negative(start_s, "start_s", "s")
    hold = _non_negative(hold_s, "hold_s", "s")
    n_rise = _samples(rise, fs, "rise_s")
    if n_rise < 1:
        raise _shorter_than_a_sample("rise_s", rise, fs)
    n_start = _samples(start, fs, "start_s")
    n_hold = _samples(hold, fs, "hold_s")
    n = n_start + n_rise + n_hold + 1  # the sample at start+rise is included, as in Listing B.1
    _check_size(n, "shorten start_s/hold_s or lower fs_Hz", ("start_s", "hold_s", "fs_Hz"))
    return target, fs, n_start, n_rise, n


def s_curve(
    target_m: float,
    rise_s: float,
    fs_Hz: float,
    start_s: float = 0.0,
    hold_s: float = 0.0,
) -> SCurve:
    """Harmonic s-curve position reference of eq. 4.1 with the Fig. 4.4 derivative references.

    Parameters
    ----------
    target_m : float
        Desired displacement s_des (m), either sign (0 gives a flat reference).
    rise_s : float
        Rise time t_des (s), > 0; a whole number of samples (0.1 s in the thesis).
    fs_Hz : float
        Sample rate (Hz); 1 kHz on the thesis rig.
    start_s : float
        Delay t_start before the rise (s), >= 0; the position is 0 until then (Appendix B).
    hold_s : float
        Time the target is held after the rise (s), >= 0. With the default 0 the samples are
        exactly those of Listing B.1 (``X.time = 0:Ts:t_start+t_des``).

    Returns
    -------
    SCurve
        Arrays of shape (N,), N = (start + rise + hold) * fs + 1, at t = n/fs:

        - ``position_m`` x[n]: 0 for t < start; eq. 4.1 ``c (1 - cos(2 pi f (t - start)))/2``
          with f = 1/(2 rise) and c = 2 s_des/(1 - cos(2 pi f rise)) (= s_des) on
          start <= t <= start + rise, equal to the target exactly at t = start + rise; then held.
        - ``velocity_mps`` v[n] = (x[n] - x[n-1]) / Ts (backward difference, Fig. 4.4), with
          v[0] = 0 (at rest before t = 0) and the **last sample v[N-1] set to 0**.
        - ``acceleration_mps2`` a[n] = (v[n] - v[n-1]) / Ts with a[0] = 0 and the **last two
          samples a[N-2], a[N-1] set to 0**.

        Zeroing the final samples (the step blocks of Fig. 4.4) makes the references end at rest,
        since the controller holds the last value of each vector indefinitely (Fig. 4.6).
        A backward difference is the derivative at t - Ts/2, so v and a lag the exact
        derivatives (:func:`s_curve_analytic`) by half a sample: they agree to O(Ts).
    """
    target, fs, n_start, n_rise, n = _s_curve_grid(target_m, rise_s, fs_Hz, start_s, hold_s)
    x = np.zeros(n, dtype=np.float64)
    x[n_start : n_start + n_rise + 1] = _harmonic_rise(target, n_rise, fs)
    x[n_start + n_rise :] = target

    # Fig. 4.4: discrete differentiation of the sampled position, then the last samples zeroed.
    v = np.diff(x, prepend=x[0]) * fs
    v[-1] = 0.0
    a = np.diff(v, prepend=v[0]) * fs
    a[-2:] = 0.0
    return SCurve(_time(n, fs), x, v, a)


def s_curve_analytic(
    target_m: float,
    rise_s: float,
    fs_Hz: float,
    start_s: float = 0.0,
    hold_s: float = 0.0,
) -> SCurve:
    """The s-curve of :func:`s_curve` with the exact derivatives of eq. 4.1 (for comparison).

    On start <= t <= start + rise, with tau = t - start:
    ``v = pi s_des / (2 rise) sin(pi tau / rise)`` (m/s) and
    ``a = pi^2 s_des / (2 rise^2) cos(pi tau / rise)`` (m/s^2); both are 0 outside that closed
    interval (the acceleration jumps at its two ends; the samples at the ends take the rise-side
    value). ``position_m`` is the same array as from :func:`s_curve`. Shapes (N,) as there.
    """
    target, fs, n_start, n_rise, n = _s_curve_grid(target_m, rise_s, fs_Hz, start_s, hold_s)
    rise = n_rise / fs
    x = np.zeros(n, dtype=np.float64)
    x[n_start : n_start + n_rise + 1] = _harmonic_rise(target, n_rise, fs)
    x[n_start + n_rise :] = target
    tau = np.arange(n_rise + 1, dtype=np.float64) / fs
    w = math.pi / rise  # 2 pi f with f = 1/(2 rise)
    v = np.zeros(n, dtype=np.float64)
    a = np.zeros(n, dtype=np.float64)
    v[n_start : n_start + n_rise + 1] = target * w / 2.0 * np.sin(w * tau)  # d/dt of eq. 4.1
    a[n_start : n_start + n_rise + 1] = target * w**2 / 2.0 * np.cos(w * tau)
    v[n_start + n_rise] = 0.0  # sin(pi) is 0 up to rounding; make the end exact
    return SCurve(_time(n, fs), x, v, a)


# --------------------------------------------------------------------------------------------
# rate limiter (section 6.1)


def _signal_1d(signal: Any, name: str = "signal") -> np.ndarray:
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim != 1:
        raise InputError(f"{name} must be a 1-D array, got shape {x.shape}", parameter=name)
    if not np.all(np.isfinite(x)):
        raise InputError(f"{name} holds non-finite values (NaN or inf)", parameter=name)
    return x


def rate_limit(signal: Any, max_rate: float, fs_Hz: float) -> np.ndarray:
    """Discrete rate limiter (the Simulink Rate Limiter block of section 6.1).

    ``y[0] = u[0]``; ``y[n] = y[n-1] + clip(u[n] - y[n-1], -R Ts, +R Ts)`` with R = max_rate,
    Ts = 1/fs. On the thesis rig R = 0.135 m/s, the encoder's speed limit.

    Parameters
    ----------
    signal : array_like, shape (N,)
        Input u (any unit, e.g. m).
    max_rate : float
        Largest allowed |slope| R (signal unit per second), > 0; the same for rising and falling.
    fs_Hz : float
        Sample rate (Hz).

    Returns
    -------
    ndarray, shape (N,)
        The limited signal y (float64).
    """
    u = _signal_1d(signal)
    rate = _positive(max_rate, "max_rate", "per s")
    fs = _fs(fs_Hz)
    if u.size == 0:
        return u.copy()
    step = rate / fs
    out = [0.0] * u.size
    y = float(u[0])
    out[0] = y
    # A per-sample recursion: plain Python on a list is ~0.1 s per 10^6 samples, fast enough here.
    for i, ui in enumerate(u.tolist()[1:], start=1):
        d = ui - y
        if d > step:
            y = y + step
        elif d < -step:
            y = y - step
        else:
            y = ui
        out[i] = y
    return np.asarray(out, dtype=np.float64)


def exceeds_rate(signal: Any, max_rate: float, fs_Hz: float) -> bool:
    """True if any sample-to-sample slope |x[n] - x[n-1]| * fs exceeds ``max_rate``.

    ``signal``: (N,) array; ``max_rate``: signal unit per second (> 0); ``fs_Hz``: Hz.
    A relative tolerance of 1e-9 absorbs rounding, so the output of :func:`rate_limit` with the
    same ``max_rate`` never exceeds it.
    """
    x = _signal_1d(signal)
    rate = _positive(max_rate, "max_rate", "per s")
    fs = _fs(fs_Hz)
    if x.size < 2:
        return False
    return bool(np.max(np.abs(np.diff(x))) * fs > rate * (1.0 + 1e-9))


# --------------------------------------------------------------------------------------------
# chirp (chapter 6)


def chirp(
    f0_Hz: float,
    f1_Hz: float,
    rate_Hz_per_s: float,
    amplitude: float,
    fs_Hz: float,
    direction: str = "up",
) -> Chirp:
    """Linear chirp (swept sine), as the 0 -> 300 Hz, 1 Hz/s test of chapter 6.

    The instantaneous frequency goes linearly from f0 to f1 (``direction="up"``) or from f1 to
    f0 (``"down"``) at |rate|; the duration is T = |f1 - f0| / rate and the samples cover
    0 <= t <= T (the end sample is included when T is a whole number of samples).

    Closed form, with f_a the start and f_b the end frequency, k = sign(f_b - f_a) * rate:
    ``f(t) = f_a + k t`` and ``signal = amplitude * sin(2 pi (f_a t + k t^2 / 2))``, so a sweep
    from 0 Hz starts at rest at 0.

    Parameters
    ----------
    f0_Hz, f1_Hz : float
        Band edges (Hz), >= 0, different, not above the Nyquist frequency fs/2.
    rate_Hz_per_s : float
        Sweep rate (Hz/s), > 0 (1 Hz/s in the thesis).
    amplitude : float
        Peak value (signal unit, e.g. m or V), > 0.
    fs_Hz : float
        Sample rate (Hz).
    direction : {"up", "down"}
        ``"up"``: f0 -> f1; ``"down"``: f1 -> f0.

    Returns
    -------
    Chirp
        ``time_s``, ``signal``, ``frequency_Hz``: arrays of shape (N,), N = floor(T fs) + 1.
    """
    fs = _fs(fs_Hz)
    f0 = _non_negative(f0_Hz, "f0_Hz", "Hz")
    f1 = _non_negative(f1_Hz, "f1_Hz", "Hz")
    _below_nyquist(f0, fs, "f0_Hz")
    _below_nyquist(f1, fs, "f1_Hz")
    if f1 == f0:
        raise InputError(f"f1_Hz must differ from f0_Hz, both are {f0:g} Hz", parameter=("f1_Hz", "f0_Hz"))
    rate = _positive(rate_Hz_per_s, "rate_Hz_per_s", "Hz/s")
    amp = _positive(amplitude, "amplitude", "")
    if direction not in ("up", "down"):
        raise InputError(f"direction must be 'up' or 'down', got {direction!r}", parameter="direction")

    fa, fb = (f0, f1) if direction == "up" else (f1, f0)
    k = math.copysign(rate, fb - fa)
    duration = abs(f1 - f0) / rate
    n_float = duration * fs
    _check_size(int(min(n_float, 2.0 * MAX_SAMPLES)) + 1, "raise rate_Hz_per_s or lower fs_Hz",
                ("rate_Hz_per_s", "fs_Hz"))
    n = int(math.floor(n_float + _WHOLE_TOL * max(1.0, n_float))) + 1
    if n < 2:
        raise InputError(
            f"rate_Hz_per_s = {rate:g} Hz/s sweeps {f0:g} -> {f1:g} Hz in less than one sample",
            parameter="rate_Hz_per_s",
        )
    t = _time(n, fs)
    freq = fa + k * t
    phase = 2.0 * np.pi * (fa * t + 0.5 * k * t * t)  # integral of 2 pi f(t)
    return Chirp(t, amp * np.sin(phase), freq)


# --------------------------------------------------------------------------------------------
# PRBS (section 6.3)


def prbs(
    order: int,
    bit_period_s: float,
    amplitude: float,
    fs_Hz: float,
    periods: int = 1,
    seed: int = 0,
) -> PRBS:
    """Pseudo-random binary sequence: a maximum-length sequence (MLS) at ±amplitude.

    The bits come from ``scipy.signal.max_len_seq(order)``; the seed picks its initial state
    (uniform over the 2**order - 1 non-zero states), which selects a circular shift of the MLS.
    Bit 1 maps to +amplitude and bit 0 to -amplitude, so a period has one more +amplitude bit
    than -amplitude bits. Each bit is held for ``bit_period_s * fs`` samples and the period is
    repeated ``periods`` times.

    Parameters
    ----------
    order : int
        Register length, 2..31; a period has 2**order - 1 bits.
    bit_period_s : float
        Duration of one bit (s), > 0, a whole number (>= 1) of samples.
    amplitude : float
        Level (signal unit, e.g. V), > 0.
    fs_Hz : float
        Sample rate (Hz).
    periods : int
        Number of repetitions, >= 1.
    seed : int
        Seed of ``numpy.random.default_rng``, >= 0.

    Returns
    -------
    PRBS
        ``time_s``, ``signal``: shape (N,), N = periods * (2**order - 1) * samples_per_bit;
        ``bits_per_period`` and ``samples_per_bit`` (int).
    """
    o = _integer(order, "order")
    if not 2 <= o <= 31:
        raise InputError(f"order must be between 2 and 31, got {o}", parameter="order")
    fs = _fs(fs_Hz)
    bit = _positive(bit_period_s, "bit_period_s", "s")
    amp = _positive(amplitude, "amplitude", "")
    p = _periods(periods)
    s = _seed(seed)
    n_bit_float = bit * fs
    if round(n_bit_float) < 1:
        raise _shorter_than_a_sample("bit_period_s", bit, fs)
    n_bit = _samples(bit, fs, "bit_period_s")
    bits = 2**o - 1
    _check_size(p * bits * n_bit, "lower order, periods or bit_period_s", ("order", "periods", "bit_period_s"))

    rng = np.random.default_rng(s)
    state_int = int(rng.integers(1, 2**o))  # never the all-zero state
    state = np.array([(state_int >> i) & 1 for i in range(o)], dtype=np.int8)
    seq, _ = max_len_seq(o, state=state)
    levels = np.where(seq.astype(bool), amp, -amp).astype(np.float64)
    x = np.tile(np.repeat(levels, n_bit), p)
    return PRBS(_time(x.size, fs), x, bits, n_bit)


# --------------------------------------------------------------------------------------------
# multisine


def multisine(
    f_min_Hz: float,
    f_max_Hz: float,
    duration_s: float,
    amplitude: float,
    fs_Hz: float,
    seed: int = 0,
    odd_only: bool = True,
    periods: int = 1,
) -> Multisine:
    """Random-phase multisine (Schoukens): equal-amplitude lines with random phases.

    One period lasts ``duration_s`` = N/fs, so the frequency resolution is f0 = 1/duration.
    The excited lines are the harmonics k f0 in [f_min, f_max] (k >= 1), odd k only when
    ``odd_only`` (an odd multisine: even lines stay free to detect even nonlinearities).
    Phases are uniform on [0, 2 pi) from ``default_rng(seed)``; the signal is
    ``sum_k cos(2 pi k f0 t + phi_k)``, built by an inverse FFT, scaled so that the peak
    max |x| over a period equals ``amplitude`` exactly. Each period is periodic in N samples,
    so the DFT of one period has energy only on the excited bins.

    Parameters
    ----------
    f_min_Hz, f_max_Hz : float
        Band (Hz), 0 <= f_min <= f_max < fs/2.
    duration_s : float
        Period (s), > 0, a whole number of samples.
    amplitude : float
        Peak value (signal unit), > 0.
    fs_Hz : float
        Sample rate (Hz).
    seed : int
        Seed (>= 0) of the phases.
    odd_only : bool
        Excite odd harmonics only (default) or every harmonic.
    periods : int
        Number of identical periods, >= 1 (N = periods * duration * fs samples).

    Returns
    -------
    Multisine
        ``time_s``, ``signal`` of shape (periods * duration * fs,) and
        ``excited_frequencies_Hz`` of shape (K,).
    """
    fs = _fs(fs_Hz)
    f_min = _non_negative(f_min_Hz, "f_min_Hz", "Hz")
    f_max = _positive(f_max_Hz, "f_max_Hz", "Hz")
    if f_min > f_max:
        raise InputError(f"f_min_Hz = {f_min:g} Hz is above f_max_Hz = {f_max:g} Hz",
                         parameter=("f_min_Hz", "f_max_Hz"))
    _below_nyquist(f_max, fs, "f_max_Hz", strict=True)
    duration = _positive(duration_s, "duration_s", "s")
    amp = _positive(amplitude, "amplitude", "")
    s = _seed(seed)
    if not isinstance(odd_only, (bool, np.bool_)):
        raise InputError(f"odd_only must be True or False, got {odd_only!r}", parameter="odd_only")
    p = _periods(periods)
    n = _samples(duration, fs, "duration_s")
    _check_size(n * p, "shorten duration_s, lower periods or fs_Hz", ("duration_s", "periods", "fs_Hz"))
    df = fs / n  # = 1/duration, exact on the sample grid

    k_lo = max(1, math.ceil(f_min / df - _WHOLE_TOL))
    k_hi = math.floor(f_max / df + _WHOLE_TOL)
    k_hi = min(k_hi, (n - 1) // 2)  # strictly below Nyquist
    k = np.arange(k_lo, k_hi + 1)
    if odd_only:
        k = k[k % 2 == 1]
    if k.size == 0:
        kind = "odd harmonic" if odd_only else "harmonic"
        raise InputError(
            f"no {kind} of 1/duration_s = {df:g} Hz lies in [f_min_Hz, f_max_Hz] = "
            f"[{f_min:g}, {f_max:g}] Hz; lengthen the period or widen the band",
            parameter=("duration_s", "f_min_Hz", "f_max_Hz"),
        )

    rng = np.random.default_rng(s)
    phi = rng.uniform(0.0, 2.0 * np.pi, size=k.size)
    spectrum = np.zeros(n // 2 + 1, dtype=np.complex128)
    spectrum[k] = (n / 2.0) * np.exp(1j * phi)  # irfft -> sum_k cos(2 pi k n/N + phi_k)
    x = np.fft.irfft(spectrum, n=n)
    i_peak = int(np.argmax(np.abs(x)))
    peak = abs(x[i_peak])
    x = np.clip(x * (amp / peak), -amp, amp)
    x[i_peak] = math.copysign(amp, x[i_peak])  # peak == amplitude exactly, not to 1 ulp
    x = np.tile(x, p)
    return Multisine(_time(x.size, fs), x, k.astype(np.float64) * df)


# --------------------------------------------------------------------------------------------
# step sequence and sine


def step_sequence(
    levels: Sequence[float],
    dwell_s: float,
    fs_Hz: float,
    rise_s: float | None = None,
) -> Signal:
    """Piecewise-constant steps through ``levels``, each segment lasting ``dwell_s``.

    Segment i covers i*dwell <= t < (i+1)*dwell. Without ``rise_s`` the signal jumps to
    levels[i] at t = i*dwell. With ``rise_s`` each transition (i >= 1) is an s-curve of eq. 4.1
    from levels[i-1] to levels[i] starting at t = i*dwell and reaching levels[i] exactly at
    i*dwell + rise, then held for the rest of the segment; the first segment is at levels[0].

    Parameters
    ----------
    levels : sequence of float, length L >= 1
        Levels (signal unit, e.g. m).
    dwell_s : float
        Segment duration (s), > 0, a whole number of samples.
    fs_Hz : float
        Sample rate (Hz).
    rise_s : float or None
        S-curve rise time (s), > 0, a whole number of samples, < dwell_s.

    Returns
    -------
    Signal
        ``time_s``, ``signal`` of shape (L * dwell * fs,).
    """
    fs = _fs(fs_Hz)
    if isinstance(levels, (str, bytes)):
        raise InputError(f"levels must be a list of numbers, got {levels!r}", parameter="levels")
    try:
        lv = [_num(v, "levels") for v in levels]
    except TypeError:
        raise InputError(f"levels must be a list of numbers, got {levels!r}", parameter="levels") from None
    if not lv:
        raise InputError("levels must hold at least one level", parameter="levels")
    dwell = _positive(dwell_s, "dwell_s", "s")
    n_dwell = _samples(dwell, fs, "dwell_s")
    if n_dwell < 1:
        raise _shorter_than_a_sample("dwell_s", dwell, fs)
    _check_size(n_dwell * len(lv), "fewer levels, shorter dwell_s or lower fs_Hz", ("levels", "dwell_s", "fs_Hz"))
    x = np.repeat(np.asarray(lv, dtype=np.float64), n_dwell)
    if rise_s is not None:
        rise = _positive(rise_s, "rise_s", "s")
        n_rise = _samples(rise, fs, "rise_s")
        if n_rise < 1:
            raise _shorter_than_a_sample("rise_s", rise, fs)
        if n_rise >= n_dwell:
            raise InputError(f"rise_s = {rise:g} s must be shorter than dwell_s = {dwell:g} s",
                             parameter=("rise_s", "dwell_s"))
        shape = _harmonic_rise(1.0, n_rise, fs)  # eq. 4.1 normalised to a unit step
        for i in range(1, len(lv)):
            i0 = i * n_dwell  # the rise ends at i0 + n_rise, inside segment i
            x[i0 : i0 + n_rise + 1] = lv[i - 1] + (lv[i] - lv[i - 1]) * shape
            x[i0 + n_rise : i0 + n_dwell] = lv[i]
    return Signal(_time(x.size, fs), x)


def sine(
    frequency_Hz: float,
    amplitude: float,
    duration_s: float,
    fs_Hz: float,
    phase_rad: float = 0.0,
) -> Signal:
    """``amplitude * sin(2 pi f t + phase)`` on 0 <= t < duration.

    Parameters
    ----------
    frequency_Hz : float
        f (Hz), 0 < f < fs/2.
    amplitude : float
        Peak (signal unit), > 0.
    duration_s : float
        Length (s), > 0, a whole number of samples; N = duration * fs samples.
    fs_Hz : float
        Sample rate (Hz).
    phase_rad : float
        Phase at t = 0 (rad).

    Returns
    -------
    Signal
        ``time_s``, ``signal`` of shape (N,).
    """
    fs = _fs(fs_Hz)
    f = _positive(frequency_Hz, "frequency_Hz", "Hz")  # (0 Hz would be an all-zero command, or a constant)
    _below_nyquist(f, fs, "frequency_Hz", strict=True)  # a sine at Nyquist samples as zeros
    amp = _positive(amplitude, "amplitude", "")
    duration = _positive(duration_s, "duration_s", "s")
    phase = _num(phase_rad, "phase_rad")
    n = _samples(duration, fs, "duration_s")
    if n < 1:
        raise _shorter_than_a_sample("duration_s", duration, fs)
    _check_size(n, "shorten duration_s or lower fs_Hz", ("duration_s", "fs_Hz"))
    t = _time(n, fs)
    return Signal(t, amp * np.sin(2.0 * np.pi * f * t + phase))


# --------------------------------------------------------------------------------------------
# MATLAB/Simulink export (Appendix B)


def export_matlab_struct(time_s: Any, values: Any) -> dict:
    """The Simulink "structure with time" of Listing B.1 (``X.time``, ``X.signals.values``).

    ``time_s``: (N,) s; ``values``: (N,) or (N, m). Returns
    ``{"time": (N, 1), "signals": {"values": (N, m), "dimensions": m}}`` (float64 arrays,
    m = 1 for a 1-D input), ready for ``scipy.io.savemat(path, {"X": d})``; no file is written.
    """
    t = np.asarray(time_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if t.ndim == 2 and t.shape[1] == 1:
        t = t[:, 0]
    if t.ndim != 1:
        raise InputError(f"time_s must be a 1-D array, got shape {t.shape}", parameter="time_s")
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2:
        raise InputError(f"values must be a 1-D or (N, m) array, got shape {v.shape}", parameter="values")
    if v.shape[0] != t.size:
        raise InputError(f"time_s has {t.size} samples but values has {v.shape[0]}", parameter=("time_s", "values"))
    return {
        "time": t.reshape(-1, 1).copy(),
        "signals": {"values": v.copy(), "dimensions": int(v.shape[1])},
    }
