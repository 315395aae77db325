"""Does a record's output respond to its input? The check every analysis of a measured record
makes before it fits or lists anything (a pure-noise position gave 41 "resonances" and a
"0.59 s actuator lag" at 0.13 % fit).

Open loop (time_s, voltage_V, position_m): the question is whether position_m depends linearly
on voltage_V beyond what chance gives for this many samples and these spectra. The statistic is
the share of the position's variance that the best causal FIR model of the input explains,

    E(s) = c_s^T R^-1 c_s / y^T y,    c_s[j] = sum_k y[k] u[k - s - j],  R[i, j] = sum_k u[k - i] u[k - j]

(lags j = 0..L-1, after removing the mean and the straight line in time from u and y). E(0) is
the record as it is. For the noise-only answer the input is shifted circularly by delays s far
from 0 (a quarter of the record or more): a shifted input has exactly the same spectrum and
autocorrelation as the input, but it cannot have caused the output, so E(s) is what noise alone
explains with the same number of samples and parameters (a circular-shift or "rotation" null
distribution, valid whenever either signal is stationary). Shifts at which the input resembles
itself (a periodic PRBS or multisine shifted by whole periods, a slowly varying input; the
autocorrelation of u above MAX_SELF_CORRELATION anywhere within L lags) are not used: they
are not independent of the input. With the circular convolution theorem every E(s) comes from
one FFT of the record, so the check costs a few FFTs even for millions of samples.

Both signals are first prewhitened by the autoregressive filter that whitens the output (Box and
Jenkins): otherwise a slowly wandering noise correlates with a slowly varying input by chance.
The record responds when E(0) exceeds MARGIN = 2 times the largest E(s) of the K shifts used (K up
to 999). In 2700 noise-only trials (white, AR(1) and random-walk outputs against a PRBS, a
low-pass input and a step reference) E(0) never exceeded 1.4 times that largest value; the devset
records and Silverbox explain 60 to 98 % (of the prewhitened variance) at s = 0, 27 to 500 times
the largest shifted value, nanocal's own PRBS, chirp, multisine and level-step records 11 to 3000
times. With fewer than MIN_SHIFTS usable shifts (a single sine, a few slow steps) the test cannot
decide and is not made.

An output that integrates its input (a drive without a spring, a very slow stage) is not a finite FIR
of it: its increments are (the velocity responds to the force like a first-order system). When the
position fails the test, its first difference is tested the same way against its own shifted-input
distribution; either passing is a response. Pure noise fails both (white, AR(1) and random-walk
outputs: a random walk's increments are white).

Closed loop (time_s, reference_m, position_m, voltage_V): the voltage is computed from the
position by the controller, so voltage and position are always related, noise or not; what
"responds" means there is that the position follows the reference. It does when either the
position carries the reference's motion (the least-squares gain from reference to position is
between 1/2 and 2 and explains at least half of the position's variance: a step test), or the
test above, with the reference as the input, passes (a closed-loop chirp, where the loop does not
follow at high frequencies).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nanocal.errors import InputError

__all__ = ["ResponseTest", "check_response", "low_snr_warning", "check_closed_loop", "check_record", "check_signals", "follows",
           "offset_drift_hint", "response_test"]

#: FIR lags of the statistic (at most; a sixteenth of the record for short ones)
MAX_LAGS = 128
#: the test is made only on records at least this long
MIN_SAMPLES = 64
#: at most this many shifted inputs form the noise-only distribution
MAX_SHIFTS = 999
#: fewer usable shifts than this: the test cannot decide (1 / (MIN_SHIFTS + 1) = 5 % chance level)
MIN_SHIFTS = 19
#: a shift is not used where the input correlates with itself more than this within the FIR lags
MAX_SELF_CORRELATION = 0.3
#: the record must explain more than MARGIN times the most that a shifted input explains (neighbouring
#: shifts give correlated values, so the largest of K is not the 1 / (K + 1) level by itself; noise-only
#: outputs reached 1.4 times it in 2700 trials, the devset and Silverbox 27 times or more)
MARGIN = 2.0
#: closed loop: the position follows the reference with a gain in [1/2, 2] explaining >= 1/2 of it
FOLLOW_GAIN = (0.5, 2.0)
FOLLOW_R2 = 0.5
#: order of the autoregressive prewhitening filter (estimated from the output)
PREWHITEN_ORDER = 16


@dataclass(frozen=True)
class ResponseTest:
    """The outcome of :func:`response_test` (fractions of the output's variance, 0..1)."""

    explained: float  # E(0): the record as it is
    noise_max: float | None  # the largest E(s) over the shifted inputs (None: not decidable)
    noise_median: float | None
    n_shifts: int
    lags: int

    @property
    def decided(self) -> bool:
        return self.noise_max is not None

    @property
    def responds(self) -> bool:
        """True unless the test was made and the record explains no more than noise alone."""
        return not self.decided or self.explained > MARGIN * self.noise_max


def _detrend(x: np.ndarray) -> np.ndarray:
    """x less its least-squares straight line in the sample index."""
    n = x.size
    t = np.arange(n, dtype=float) - (n - 1) / 2.0
    x = x - x.mean()
    return x - t * (t @ x) / (t @ t)


def _sliding_max(a: np.ndarray, half: int) -> np.ndarray:
    """max(a[i - half .. i + half]) for every i, circularly."""
    from scipy.ndimage import maximum_filter1d

    return maximum_filter1d(a, size=2 * half + 1, mode="wrap")


def _prewhiten(u: np.ndarray, y: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Both signals through the AR(p) filter that whitens y (Box and Jenkins): y = h * u + v stays
    y' = h * u' + v', and a slowly wandering noise v no longer correlates with u by chance (a
    "spurious regression"). The filter runs forwards (not circularly: the jump from the record's end
    back to its start would become a spike common to both signals) and its first p outputs are dropped."""
    from scipy import fft, linalg
    from scipy.signal import lfilter

    n = y.size
    ryy = fft.irfft(np.abs(fft.rfft(y, 2 * n)) ** 2, 2 * n)[:p + 1]  # linear autocorrelation
    try:
        a = linalg.solve_toeplitz(ryy[:p] * (1 + 1e-9 * (np.arange(p) == 0)), ryy[1:p + 1])
    except (linalg.LinAlgError, ValueError):
        return u, y
    if not np.all(np.isfinite(a)):
        return u, y
    A = np.concatenate([[1.0], -a])
    return lfilter(A, [1.0], u)[p:], lfilter(A, [1.0], y)[p:]


def response_test(u, y) -> ResponseTest | None:
    """The circular-shift test of the module docstring on input u and output y (1-D, same length);
    None when the record is too short or a signal has no variation left after the detrend."""
    from scipy import fft, linalg

    u = _detrend(np.asarray(u, dtype=float))
    y = _detrend(np.asarray(y, dtype=float))
    n = u.size
    yy = float(y @ y)
    if n < MIN_SAMPLES or not (yy > 0) or not (float(u @ u) > 0):
        return None
    lags = int(min(MAX_LAGS, max(4, n // 16)))
    u, y = _prewhiten(u, y, min(PREWHITEN_ORDER, lags))
    n = u.size
    U, Y = fft.rfft(u), fft.rfft(y)
    yy = float(y @ y)
    ruu = fft.irfft(np.abs(U) ** 2, n=n)  # circular autocorrelation, ruu[m] = sum_k u[k] u[k - m]
    cc = fft.irfft(Y * np.conj(U), n=n)  # cc[m] = sum_k y[k] u[k - m]
    if not (yy > 0 and ruu[0] > 0):
        return None
    R = linalg.toeplitz(ruu[:lags])
    R[np.diag_indices(lags)] += 1e-9 * ruu[0]  # a slowly varying input: keep R invertible
    # usable shifts: far from 0 (a quarter of the record or more) and the input not like itself there
    rho = np.abs(ruu) / ruu[0]
    unlike = _sliding_max(rho, lags) <= MAX_SELF_CORRELATION
    lo, hi = max(n // 4, 2 * lags), min(3 * n // 4, n - 2 * lags)
    cand = np.arange(lo, hi + 1)
    cand = cand[unlike[cand]] if cand.size else cand
    if cand.size > MAX_SHIFTS:
        cand = cand[np.linspace(0, cand.size - 1, MAX_SHIFTS).round().astype(int)]
    shifts = np.concatenate([[0], cand]).astype(int)
    C = cc[(shifts[:, None] + np.arange(lags)[None, :]) % n]  # row s: c_s
    try:
        W = linalg.solve(R, C.T, assume_a="pos")
    except (linalg.LinAlgError, ValueError):
        W = linalg.lstsq(R, C.T)[0]
    E = np.einsum("ij,ji->i", C, W) / yy
    E = np.clip(E, 0.0, 1.0)
    if cand.size < MIN_SHIFTS:
        return ResponseTest(float(E[0]), None, None, int(cand.size), lags)
    return ResponseTest(float(E[0]), float(E[1:].max()), float(np.median(E[1:])), int(cand.size), lags)


def offset_drift_hint(u, y) -> str | None:
    """A hint naming the detrend option when the output has a large offset or drift that the input
    does not have (an encoder not zeroed, a thermal drift), else None.

    Offset: |mean(y)| above 3 standard deviations of y about its straight line while the input's
    mean is under a tenth of its standard deviation. Drift: a straight line in time explains more
    than half of y's variance and under a tenth of u's.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.size < 3 or not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        return None
    yc, uc = y - y.mean(), u - u.mean()
    yd, ud = _detrend(y), _detrend(u)
    sy, su = float(np.std(yd)), float(np.std(uc))
    if not sy > 0:
        return None
    vy, vu = float(yc @ yc), float(uc @ uc)
    trend_y = 1.0 - float(yd @ yd) / vy if vy > 0 else 0.0
    trend_u = 1.0 - float(ud @ ud) / vu if vu > 0 else 0.0
    if trend_y > 0.5 and trend_u < 0.1:
        return (f"position_m drifts: a straight line in time explains {100 * trend_y:.3g} % of its variance and "
                f"{100 * trend_u:.2g} % of the input's; use detrend linear (or offset for a constant offset)")
    if abs(y.mean()) > 3 * sy and abs(u.mean()) < 0.1 * su:
        return (f"position_m has an offset: its mean {y.mean():.4g} (the record's unit) is {abs(y.mean()) / sy:.3g} times its variation "
                "about it, and the input has none; if the encoder was not zeroed, use detrend offset "
                "(or linear for a drift)")
    return None


def check_arrays(u, y, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(u, y) as float arrays; InputError (naming ``source``) unless both are 1-D, alike and finite."""
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise InputError(f"{source}: input and output must be 1-D arrays of the same length")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise InputError(f"{source}: the input or the output holds non-finite values")
    return u, y


def check_signals(u, y, source: str, *, input_name: str = "voltage_V", output_name: str = "position_m") -> None:
    """InputError (naming ``source``) for an input or output that is constant or non-finite."""
    u, y = check_arrays(u, y, source)
    umax = float(np.max(np.abs(u))) if u.size else 0.0
    if umax == 0.0:
        raise InputError(f"{source}: {input_name} is zero throughout; the input does not excite the system")
    if np.ptp(u) == 0.0 or float(np.std(u)) < 1e-12 * umax:
        raise InputError(f"{source}: {input_name} is constant ({u[0]:g}); the input does not excite the system "
                         "(use a PRBS, chirp or multisine record)")
    if np.ptp(y) == 0.0:
        raise InputError(f"{source}: {output_name} is constant ({y[0]:g}); the output does not respond to the input")


def _refusal(source: str, test: ResponseTest, u, y, input_name: str, output_name: str, what: str) -> InputError:
    hint = offset_drift_hint(u, y)
    text = (f"{source}: {output_name} does not respond to {input_name}{what}: the best linear (FIR, {test.lags} lags) "
            f"model of {input_name} explains {100 * test.explained:.3g} % of {output_name}'s (prewhitened) variance, not {MARGIN:g} times "
            f"more than the same input shifted in time explains ({test.n_shifts} shifts, up to "
            f"{100 * test.noise_max:.3g} %: what noise alone gives); check the columns and that the stage moved")
    if hint:
        return InputError(f"{text}; {hint}", parameter="detrend")
    return InputError(f"{text} (if the record is that noisy, pass accept_low_snr to analyse it anyway, with a "
                      "warning)", parameter="accept_low_snr")


def low_snr_warning(source: str, test: ResponseTest, input_name: str = "voltage_V",
                    output_name: str = "position_m") -> str:
    """The warning of a record accepted (accept_low_snr) although its output fails the response test."""
    return (f"{source}: accepted at a low signal-to-noise ratio, as asked: the best linear model of "
            f"{input_name} explains {100 * test.explained:.3g} % of {output_name}'s (prewhitened) variance, not "
            f"{MARGIN:g} times the {100 * test.noise_max:.3g} % that the input shifted in time explains (noise alone), "
            "so the results may be noise: read their uncertainties, and drive the stage harder or record longer")


def check_response(u, y, fs_Hz: float, source: str = "record", *, input_name: str = "voltage_V",
                   output_name: str = "position_m", accept_low_snr: bool = False) -> ResponseTest | None:
    """Refuse (InputError naming ``source``) an open-loop record whose output does not respond to
    its input: constant or non-finite signals, or an output that the input explains no better than
    noise (the test of the module docstring). Returns the test (None: too short to test).

    ``accept_low_snr``: an output that fails the test only (its signals are not constant) is not refused;
    the test is returned (``responds`` False) and the caller warns (:func:`low_snr_warning`)."""
    check_signals(u, y, source, input_name=input_name, output_name=output_name)
    if not (math.isfinite(fs_Hz) and fs_Hz > 0):
        raise InputError(f"{source}: the sample rate must be > 0 Hz, got {fs_Hz!r}")
    test = response_test(u, y)
    if test is not None and not test.responds:
        # an integrating (or very slow) plant: the position is the integral of what responds, so its
        # increments (the velocity) are tested too, against the same noise-only distribution
        rate = response_test(u[1:], np.diff(y))
        if rate is not None and rate.decided and rate.responds:
            return rate
        if accept_low_snr:
            return test
        raise _refusal(source, test, u, y, input_name, output_name, "")
    return test


def follows(r, y) -> tuple[bool, float, float]:
    """(the position follows the reference, gain, explained share): the least-squares gain from the
    reference to the position (both less their means) and the share of the position's variance
    it explains."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    y = np.asarray(y, dtype=float) - np.mean(y)
    rr, yy = float(r @ r), float(y @ y)
    if not (rr > 0 and yy > 0):
        return False, 0.0, 0.0
    gain = float(r @ y) / rr
    r2 = gain * float(r @ y) / yy
    return bool(FOLLOW_GAIN[0] <= gain <= FOLLOW_GAIN[1] and r2 >= FOLLOW_R2), gain, r2


def check_closed_loop(r, y, source: str = "record", accept_low_snr: bool = False) -> str | None:
    """Refuse a closed-loop record whose position does not follow its reference (module docstring);
    ``accept_low_snr``: not refused, the warning returned."""
    check_signals(r, y, source, input_name="reference_m", output_name="position_m")
    ok, gain, r2 = follows(r, y)
    if ok:
        return None
    test = response_test(r, y)
    if test is not None and test.decided and test.responds:
        return None
    if accept_low_snr:
        return (f"{source}: accepted at a low signal-to-noise ratio, as asked: position_m does not follow "
                f"reference_m (gain {gain:.3g}, explaining {100 * max(r2, 0.0):.3g} % of its variance), so the "
                "results may be noise")
    detail = (f"the gain from reference_m to position_m is {gain:.3g} (a following stage: about 1) and explains "
              f"{100 * max(r2, 0.0):.3g} % of position_m's variance")
    if test is not None and test.decided:
        detail += (f"; a linear (FIR) model of reference_m explains {100 * test.explained:.3g} %, not {MARGIN:g} times more than "
                   f"the reference shifted in time ({test.n_shifts} shifts, up to {100 * test.noise_max:.3g} %)")
    # no detrend hint: detrend is for open-loop records (in a closed loop the encoder's offset is the controller's)
    raise InputError(f"{source}: position_m does not follow reference_m (a closed-loop record whose position responds "
                     f"neither to the reference nor to noise-level chance): {detail}; check the columns and that the "
                     "loop ran (if the record is that noisy, pass accept_low_snr to analyse it anyway, with a warning)",
                     parameter="accept_low_snr")


def check_record(record, accept_low_snr: bool = False) -> str | None:
    """Refuse a nanocal.records.Record whose output does not respond: an open-loop record's
    position to its voltage, a closed-loop record's position to its reference. ``accept_low_snr``:
    such a record is not refused; the warning to give is returned (None: it responds)."""
    source = str(record.source)
    if record.kind == "closed" or record.has_column("reference_m"):
        return check_closed_loop(record.reference_m, record.position_m, source, accept_low_snr)
    test = check_response(record.voltage_V, record.position_m, record.sample_rate_Hz, source,
                          accept_low_snr=accept_low_snr)
    return low_snr_warning(source, test) if test is not None and not test.responds else None
