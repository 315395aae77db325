"""Tests of nanocal.signals against independent numbers (thesis eq. 4.1, Listing B.1, Fig. 4.4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.io
from hypothesis import given, settings
from hypothesis import strategies as st

from nanocal import signals as sg
from nanocal.errors import InputError

FS = 1000.0  # the thesis rig's 1 kHz
TS = 1.0 / FS


# ------------------------------------------------------------------------------------------
# s-curve


def matlab_listing_b1(s_des, t_des, t_start, sample):
    """Listing B.1 transcribed literally (0-based arrays instead of MATLAB's)."""
    t_interval = np.arange(0, round(t_des / sample) + 1) * sample  # 0:sample:t_des
    f = 1 / (2 * t_des)
    c = (2 * s_des) / (1 - np.cos(f * 2 * np.pi * t_des))
    S = c * ((1 - np.cos(f * 2 * np.pi * t_interval)) / 2)
    START = np.zeros(round(t_start / sample))
    TIME = np.arange(0, round((t_start + t_des) / sample) + 1) * sample
    values = np.concatenate([START, S])
    return TIME, values


@pytest.mark.parametrize(
    "s_des,t_des,t_start", [(1e-3, 0.1, 3.0), (-2e-4, 0.05, 0.5), (1.0, 0.15, 0.0)]
)
def test_s_curve_matches_listing_b1(s_des, t_des, t_start):
    TIME, values = matlab_listing_b1(s_des, t_des, t_start, TS)
    r = sg.s_curve(s_des, t_des, FS, start_s=t_start)
    assert r.time_s.shape == TIME.shape == r.position_m.shape
    np.testing.assert_allclose(r.time_s, TIME, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.position_m, values, rtol=1e-12, atol=1e-15 * abs(s_des))
    assert r.position_m.dtype == np.float64


def test_s_curve_reaches_target_exactly_and_holds():
    r = sg.s_curve(1e-3, 0.1, FS, start_s=0.2, hold_s=0.3)
    i_end = round((0.2 + 0.1) * FS)
    assert r.time_s[i_end] == pytest.approx(0.3, abs=1e-12)
    assert r.position_m[i_end] == 1e-3
    assert np.all(r.position_m[i_end:] == 1e-3)
    assert np.all(r.position_m[: round(0.2 * FS) + 1] == 0.0)
    assert r.position_m.size == round(0.6 * FS) + 1
    # midpoint of the rise is half the target (eq. 4.1 at t = t_des/2)
    assert r.position_m[round(0.25 * FS)] == pytest.approx(0.5e-3, rel=1e-12)


def test_s_curve_velocity_is_backward_difference_close_to_analytic():
    s, rise, start = 1e-3, 0.1, 0.05
    r = sg.s_curve(s, rise, FS, start_s=start, hold_s=0.05)
    t = r.time_s
    tau = t - start
    inside = (tau >= 0) & (tau <= rise)
    v_exact = np.where(inside, np.pi * s / (2 * rise) * np.sin(np.pi * tau / rise), 0.0)
    a_max = np.pi**2 * s / (2 * rise**2)
    err = np.abs(r.velocity_mps - v_exact)[:-1]
    # backward difference = derivative at t - Ts/2: error <= a_max * Ts/2 (+ rounding)
    assert err.max() <= a_max * TS / 2 * 1.01
    assert err.max() >= a_max * TS / 2 * 0.5  # it really is O(Ts), not exact
    # the same against the module's own analytic version
    an = sg.s_curve_analytic(s, rise, FS, start_s=start, hold_s=0.05)
    np.testing.assert_allclose(an.velocity_mps, v_exact, atol=1e-15)
    np.testing.assert_array_equal(an.position_m, r.position_m)
    # velocity at mid-rise interval: pi s/(2 rise) * sin(pi (tau - Ts/2)/rise) exactly to O(Ts^2)
    v_mid = np.where(inside, np.pi * s / (2 * rise) * np.sin(np.pi * (tau - TS / 2) / rise), 0.0)
    assert np.abs(r.velocity_mps - v_mid)[1:-1][inside[1:-1]].max() < a_max * TS  # much smaller
    # acceleration against the analytic one, away from its jumps at the ends of the rise
    a_exact = an.acceleration_mps2
    core = (tau > 3 * TS) & (tau < rise - 3 * TS)
    assert np.abs(r.acceleration_mps2 - a_exact)[core].max() <= 2 * a_max * (np.pi / rise) * TS


def test_s_curve_velocity_integrates_back_to_position():
    r = sg.s_curve(-7e-4, 0.1, FS, start_s=0.1, hold_s=0.0)
    x_int = np.cumsum(r.velocity_mps) * TS
    # all but the zeroed last sample
    np.testing.assert_allclose(x_int[:-1], r.position_m[:-1], rtol=0, atol=1e-15)
    v_int = np.cumsum(r.acceleration_mps2) * TS
    np.testing.assert_allclose(v_int[:-2], r.velocity_mps[:-2], rtol=0, atol=1e-12)


def test_s_curve_last_samples_zero():
    for hold in (0.0, 0.01):
        r = sg.s_curve(1e-3, 0.1, FS, hold_s=hold)
        assert r.velocity_mps[-1] == 0.0
        assert r.acceleration_mps2[-1] == 0.0 and r.acceleration_mps2[-2] == 0.0
        assert r.velocity_mps[0] == 0.0 and r.acceleration_mps2[0] == 0.0
    # without hold the velocity was not already zero there: the zeroing is real
    r = sg.s_curve(1e-3, 0.1, FS)
    assert r.velocity_mps[-2] != 0.0
    assert np.array_equal(r.signal, r.position_m)


@settings(max_examples=50, deadline=None)
@given(
    target=st.floats(min_value=-2e-3, max_value=2e-3, allow_nan=False).filter(lambda v: v != 0.0),
    n_rise=st.integers(min_value=1, max_value=400),
    n_start=st.integers(min_value=0, max_value=50),
    n_hold=st.integers(min_value=0, max_value=50),
    fs=st.sampled_from([100.0, 1000.0, 5000.0, 20000.0]),
)
def test_s_curve_monotone_property(target, n_rise, n_start, n_hold, fs):
    r = sg.s_curve(target, n_rise / fs, fs, start_s=n_start / fs, hold_s=n_hold / fs)
    d = np.diff(r.position_m) * math.copysign(1.0, target)
    assert np.all(d >= 0.0)
    assert r.position_m[0] == 0.0 and r.position_m[-1] == target
    assert r.position_m.size == n_start + n_rise + n_hold + 1
    assert np.all(np.abs(r.position_m) <= abs(target))
    assert np.all(r.velocity_mps * math.copysign(1.0, target) >= 0.0)


# ------------------------------------------------------------------------------------------
# rate limiter


def test_rate_limit_ramps_a_step_at_the_limit():
    u = np.r_[np.zeros(5), np.ones(20) * 1e-3]
    y = sg.rate_limit(u, 0.135, FS)  # encoder limit, section 6.1
    step = 0.135 * TS
    np.testing.assert_allclose(np.diff(y)[4:11], step, rtol=1e-12)
    assert y[-1] == 1e-3 and y[0] == 0.0
    assert not sg.exceeds_rate(y, 0.135, FS)
    assert sg.exceeds_rate(u, 0.135, FS)
    # a slow signal passes unchanged
    slow = sg.sine(1.0, 1e-6, 1.0, FS).signal
    np.testing.assert_array_equal(sg.rate_limit(slow, 0.135, FS), slow)
    assert not sg.exceeds_rate(slow, 0.135, FS)


def test_rate_limit_of_fast_sine_respects_limit():
    x = sg.sine(200.0, 10e-6, 0.5, FS).signal  # 4*dx*f = 8e-3 m/s peak slope ~ 2 pi A f
    assert sg.exceeds_rate(x, 0.005, FS)
    y = sg.rate_limit(x, 0.005, FS)
    assert not sg.exceeds_rate(y, 0.005, FS)


# ------------------------------------------------------------------------------------------
# chirp


@pytest.mark.parametrize("direction", ["up", "down"])
def test_chirp_frequency_law_and_zero_crossings(direction):
    f0, f1, rate = 0.0, 300.0, 1.0
    c = sg.chirp(f0, f1, rate, 3e-7, FS, direction=direction)
    n = round((f1 - f0) / rate * FS) + 1
    assert c.time_s.shape == c.signal.shape == c.frequency_Hz.shape == (n,)
    t = np.arange(n) / FS
    np.testing.assert_allclose(c.time_s, t, atol=1e-12)
    if direction == "up":
        f_law = f0 + rate * t
        phase = 2 * np.pi * (f0 * t + rate * t**2 / 2)
    else:
        f_law = f1 - rate * t
        phase = 2 * np.pi * (f1 * t - rate * t**2 / 2)
    np.testing.assert_allclose(c.frequency_Hz, f_law, atol=1e-9)
    assert c.frequency_Hz[0] == pytest.approx(f0 if direction == "up" else f1)
    assert c.frequency_Hz[-1] == pytest.approx(f1 if direction == "up" else f0)
    np.testing.assert_allclose(c.signal, 3e-7 * np.sin(phase), atol=1e-15)
    assert np.abs(c.signal).max() <= 3e-7

    # zero crossings (where the signal changes sign) found by linear interpolation on the
    # low-frequency part, where the sampled waveform resolves them well
    x = c.signal
    low = c.frequency_Hz < 40.0
    idx = np.nonzero((np.sign(x[:-1]) * np.sign(x[1:]) < 0) & low[:-1] & low[1:])[0]
    assert idx.size > 1000
    tz = t[idx] - x[idx] * (t[idx + 1] - t[idx]) / (x[idx + 1] - x[idx])
    if direction == "up":
        ph_z = 2 * np.pi * (f0 * tz + rate * tz**2 / 2)
    else:
        ph_z = 2 * np.pi * (f1 * tz - rate * tz**2 / 2)
    k = ph_z / np.pi
    assert np.abs(k - np.round(k)).max() < 0.02  # each crossing sits at phase = k pi
    # consecutive crossings are consecutive multiples of pi: no crossing missing or spurious
    assert np.all(np.abs(np.diff(np.round(k))) == 1)
    # local frequency from crossing spacing agrees with the instantaneous frequency
    f_zc = 1.0 / (2.0 * np.diff(tz))
    f_mid = np.interp(0.5 * (tz[1:] + tz[:-1]), t, c.frequency_Hz)
    sel = f_mid > 5.0
    np.testing.assert_allclose(f_zc[sel], f_mid[sel], rtol=0.02)


def test_chirp_duration_from_rate():
    c = sg.chirp(10.0, 50.0, 4.0, 1.0, FS)
    assert c.time_s[-1] == pytest.approx(10.0)
    c = sg.chirp(50.0, 10.0, 4.0, 1.0, FS)  # f0 > f1: "up" goes f0 -> f1 (downward sweep)
    assert c.frequency_Hz[0] == 50.0 and c.frequency_Hz[-1] == pytest.approx(10.0)


# ------------------------------------------------------------------------------------------
# PRBS


@pytest.mark.parametrize("order", [2, 3, 5, 7, 10])
def test_prbs_maximal_length_balance_autocorrelation(order):
    p = sg.prbs(order, 0.003, 2.5, FS, periods=2, seed=11)
    N = 2**order - 1
    assert p.bits_per_period == N and p.samples_per_bit == 3
    assert p.signal.size == 2 * N * 3
    bits = p.signal[::3] / 2.5
    assert set(np.unique(bits)) <= {-1.0, 1.0}
    # bit hold: each group of 3 samples is constant
    held = np.repeat(2.5 * bits[:, None], 3, axis=1)
    np.testing.assert_array_equal(p.signal.reshape(-1, 3), held)
    one = bits[:N]
    np.testing.assert_array_equal(bits[N:], one)  # periodic
    assert abs(int(one.sum())) == 1  # one more +1 than -1 (or vice versa)
    # circular autocorrelation is two-valued: N at lag 0, -1 elsewhere
    R = np.array([np.dot(one, np.roll(one, k)) for k in range(N)])
    assert R[0] == N
    np.testing.assert_array_equal(R[1:], -np.ones(N - 1))
    # maximal length: no shorter period
    for d in range(1, N):
        if N % d == 0:
            assert not np.array_equal(one, np.roll(one, d))
    np.testing.assert_allclose(p.time_s, np.arange(p.signal.size) / FS, atol=1e-12)


def test_prbs_seed_reproducible():
    a = sg.prbs(9, 0.002, 1.0, FS, seed=5)
    b = sg.prbs(9, 0.002, 1.0, FS, seed=5)
    c = sg.prbs(9, 0.002, 1.0, FS, seed=6)
    assert np.array_equal(a.signal, b.signal) and np.array_equal(a.time_s, b.time_s)
    assert not np.array_equal(a.signal, c.signal)
    # a different seed only shifts the same MLS (same register taps)
    ba, bc = a.signal[::2], c.signal[::2]
    assert any(np.array_equal(ba, np.roll(bc, k)) for k in range(ba.size))


@settings(max_examples=50, deadline=None)
@given(
    order=st.integers(min_value=2, max_value=12),
    n_bit=st.integers(min_value=1, max_value=8),
    amplitude=st.floats(min_value=1e-6, max_value=10.0, allow_nan=False),
    periods=st.integers(min_value=1, max_value=3),
    fs=st.sampled_from([100.0, 1000.0, 4096.0, 10000.0]),
    seed=st.integers(min_value=0, max_value=2**32),
)
def test_prbs_property(order, n_bit, amplitude, periods, fs, seed):
    p = sg.prbs(order, n_bit / fs, amplitude, fs, periods=periods, seed=seed)
    assert p.signal.dtype == np.float64
    assert p.signal.size == periods * (2**order - 1) * n_bit == p.time_s.size
    assert set(np.unique(p.signal)) <= {-amplitude, amplitude}
    assert abs(np.sum(np.sign(p.signal[: (2**order - 1) * n_bit]))) == n_bit


# ------------------------------------------------------------------------------------------
# multisine


@pytest.mark.parametrize("odd_only", [True, False])
def test_multisine_spectrum_only_on_excited_lines(odd_only):
    duration, f_min, f_max = 2.0, 3.0, 120.0
    m = sg.multisine(f_min, f_max, duration, 1e-6, FS, seed=3, odd_only=odd_only)
    n = round(duration * FS)
    assert m.signal.size == n
    assert np.abs(m.signal).max() == 1e-6
    k_expected = np.arange(math.ceil(f_min * duration), math.floor(f_max * duration) + 1)
    if odd_only:
        k_expected = k_expected[k_expected % 2 == 1]
    np.testing.assert_allclose(m.excited_frequencies_Hz, k_expected / duration, rtol=1e-12)
    X = np.fft.rfft(m.signal)
    mag = np.abs(X)
    excited = np.zeros(mag.size, dtype=bool)
    excited[k_expected] = True
    assert mag[~excited].max() <= 1e-9 * mag.max()
    # equal amplitudes on the excited lines
    np.testing.assert_allclose(mag[excited], mag[excited].mean(), rtol=1e-9)


def test_multisine_seed_and_periods():
    a = sg.multisine(1.0, 50.0, 1.0, 1.0, FS, seed=1)
    b = sg.multisine(1.0, 50.0, 1.0, 1.0, FS, seed=1)
    c = sg.multisine(1.0, 50.0, 1.0, 1.0, FS, seed=2)
    assert np.array_equal(a.signal, b.signal)
    assert not np.array_equal(a.signal, c.signal)
    r = sg.multisine(1.0, 50.0, 1.0, 1.0, FS, seed=1, periods=3)
    np.testing.assert_array_equal(r.signal, np.tile(a.signal, 3))
    # phases: a random-phase multisine has a crest factor far below the K of equal phases
    K = a.excited_frequencies_Hz.size
    rms = np.sqrt(np.mean(a.signal**2))
    assert 1.0 / rms < 0.5 * math.sqrt(2 * K)


@settings(max_examples=50, deadline=None)
@given(
    fs=st.sampled_from([200.0, 1000.0, 2048.0]),
    n=st.integers(min_value=16, max_value=4000),
    lo=st.floats(min_value=0.0, max_value=0.45),
    width=st.floats(min_value=0.0, max_value=0.45),
    amplitude=st.floats(min_value=1e-9, max_value=100.0),
    seed=st.integers(min_value=0, max_value=1000),
    odd_only=st.booleans(),
)
def test_multisine_peak_property(fs, n, lo, width, amplitude, seed, odd_only):
    duration = n / fs
    f_min = lo * fs
    f_max = min(f_min + width * fs, 0.49 * fs)
    df = fs / n
    k = np.arange(max(1, math.ceil(f_min / df - 1e-9)), math.floor(f_max / df + 1e-9) + 1)
    k = k[k < n / 2]
    if odd_only:
        k = k[k % 2 == 1]
    if f_max <= 0 or k.size == 0:
        with pytest.raises(InputError):
            sg.multisine(f_min, f_max, duration, amplitude, fs, seed=seed, odd_only=odd_only)
        return
    m = sg.multisine(f_min, f_max, duration, amplitude, fs, seed=seed, odd_only=odd_only)
    assert np.abs(m.signal).max() == amplitude
    assert m.signal.size == n
    assert m.excited_frequencies_Hz.size == k.size
    fe = m.excited_frequencies_Hz
    assert np.all((fe >= f_min - 1e-9) & (fe <= f_max + 1e-9))


# ------------------------------------------------------------------------------------------
# steps, sine, export


def test_step_sequence_jumps_and_s_curves():
    levels = [0.0, 1e-4, -2e-4, -2e-4]
    s = sg.step_sequence(levels, 0.5, FS)
    assert s.signal.size == 2000
    np.testing.assert_array_equal(s.signal, np.repeat(levels, 500))
    r = sg.step_sequence(levels, 0.5, FS, rise_s=0.1)
    assert r.signal.size == 2000
    # each transition is the eq. 4.1 s-curve between consecutive levels
    for i in range(1, 4):
        seg = r.signal[i * 500 : i * 500 + 101]
        ref = sg.s_curve(levels[i] - levels[i - 1], 0.1, FS).position_m + levels[i - 1]
        np.testing.assert_allclose(seg, ref, rtol=0, atol=1e-18)
        assert np.all(r.signal[i * 500 + 100 : (i + 1) * 500] == levels[i])
    assert np.all(r.signal[:500] == 0.0)


def test_sine():
    s = sg.sine(43.0, 2.0, 1.0, FS, phase_rad=0.3)
    t = np.arange(1000) / FS
    np.testing.assert_allclose(s.signal, 2.0 * np.sin(2 * np.pi * 43.0 * t + 0.3), atol=1e-13)
    np.testing.assert_allclose(s.time_s, t, atol=1e-15)


def test_export_matlab_struct_roundtrip(tmp_path):
    r = sg.s_curve(1.0, 0.1, FS, start_s=3.0)
    d = sg.export_matlab_struct(r.time_s, r.position_m)
    n = r.time_s.size
    assert d["time"].shape == (n, 1) and d["signals"]["values"].shape == (n, 1)
    assert d["signals"]["dimensions"] == 1
    path = tmp_path / "x.mat"
    scipy.io.savemat(path, {"X": d})
    X = scipy.io.loadmat(path, squeeze_me=False, struct_as_record=False)["X"][0, 0]
    np.testing.assert_array_equal(X.time, d["time"])
    sig = X.signals[0, 0]
    np.testing.assert_array_equal(sig.values, d["signals"]["values"])
    assert int(sig.dimensions.ravel()[0]) == 1
    with pytest.raises(InputError, match="samples"):
        sg.export_matlab_struct(r.time_s, r.position_m[:-1])


# ------------------------------------------------------------------------------------------
# argument validation


# Each case: the call, the parameter it is about, the message's phrase in the library's terms and
# the same phrase as the command line shows it (commands._common.reword with PARAMETER_FLAGS).
# hold_s, fs_Hz have no CLI option (step derives the hold, the model file gives the rate).
@pytest.mark.parametrize(
    "call,parameter,phrase,cli_phrase",
    [
        (lambda: sg.s_curve(1e-3, 0, FS), "rise_s", "rise_s must be > 0 s, got 0", "--rise must be > 0 s, got 0"),
        (lambda: sg.s_curve(1e-3, 0.1005, FS), "rise_s", "rise_s = 0.1005 s is not a whole number of samples",
         "--rise = 0.1005 s is not a whole number of samples"),
        (lambda: sg.s_curve(1e-3, 0.1, FS, start_s=-1), "start_s", "start_s must be >= 0 s", "--start must be >= 0 s"),
        (lambda: sg.s_curve(1e-3, 0.1, FS, hold_s=0.0001), "hold_s", "hold_s = 0.0001 s", "hold_s = 0.0001 s"),
        (lambda: sg.s_curve(float("nan"), 0.1, FS), "target_m", "target_m must be a finite number",
         "--target must be a finite number"),
        (lambda: sg.s_curve(1e-3, 0.1, 0), "fs_Hz", "fs_Hz must be > 0 Hz, got 0", "fs_Hz must be > 0 Hz, got 0"),
        (lambda: sg.chirp(0, 600, 1, 1, FS), "f1_Hz", "f1_Hz = 600 Hz is above the Nyquist frequency 500 Hz",
         "--f1 = 600 Hz is above the Nyquist frequency 500 Hz"),
        (lambda: sg.chirp(501, 100, 1, 1, FS), "f0_Hz", "f0_Hz = 501 Hz is above the Nyquist",
         "--f0 = 501 Hz is above the Nyquist"),
        (lambda: sg.chirp(10, 10, 1, 1, FS), "f1_Hz", "f1_Hz must differ from f0_Hz, both are 10 Hz",
         "--f1 must differ from --f0, both are 10 Hz"),
        (lambda: sg.chirp(0, 300, 0, 1, FS), "rate_Hz_per_s", "rate_Hz_per_s must be > 0 Hz/s, got 0",
         "--rate must be > 0 Hz/s, got 0"),
        (lambda: sg.chirp(0, 300, -1, 1, FS), "rate_Hz_per_s", "rate_Hz_per_s must be > 0 Hz/s, got -1",
         "--rate must be > 0 Hz/s, got -1"),
        (lambda: sg.chirp(0, 300, 1, 1, FS, direction="sideways"), "direction", "direction must be 'up' or 'down'",
         "--direction must be 'up' or 'down'"),
        (lambda: sg.chirp(-1, 300, 1, 1, FS), "f0_Hz", "f0_Hz must be >= 0 Hz, got -1", "--f0 must be >= 0 Hz, got -1"),
        (lambda: sg.prbs(1, 0.001, 1, FS), "order", "order must be between 2 and 31, got 1",
         "--order must be between 2 and 31, got 1"),
        (lambda: sg.prbs(32, 0.001, 1, FS), "order", "order must be between 2 and 31, got 32",
         "--order must be between 2 and 31, got 32"),
        (lambda: sg.prbs(2.5, 0.001, 1, FS), "order", "order must be an integer, got 2.5", "--order must be an integer"),
        (lambda: sg.prbs(5, 0.0004, 1, FS), "bit_period_s", "bit_period_s = 0.0004 s is shorter than one sample",
         "--bit-period = 0.0004 s is shorter than one sample"),
        (lambda: sg.prbs(5, 0.0015, 1, FS), "bit_period_s", "bit_period_s = 0.0015 s is not a whole number of samples",
         "--bit-period = 0.0015 s is not a whole number of samples"),
        (lambda: sg.prbs(5, 0.001, 0, FS), "amplitude", "amplitude must be > 0, got 0", "--amplitude must be > 0, got 0"),
        (lambda: sg.prbs(5, 0.001, 1, FS, periods=0), "periods", "periods must be >= 1, got 0",
         "--periods must be >= 1, got 0"),
        (lambda: sg.prbs(5, 0.001, 1, FS, seed=-3), "seed", "seed must be a non-negative integer, got -3",
         "--seed must be a non-negative integer, got -3"),
        (lambda: sg.prbs(31, 0.01, 1, FS), "order", "; lower order, periods or bit_period_s",
         "; lower --order, --periods or --bit-period"),
        (lambda: sg.multisine(1, 100, 0, 1, FS), "duration_s", "duration_s must be > 0 s", "--duration must be > 0 s"),
        (lambda: sg.multisine(1, 100, 1.0005, 1, FS), "duration_s", "duration_s = 1.0005 s is not a whole number",
         "--duration = 1.0005 s is not a whole number"),
        (lambda: sg.multisine(1, 600, 1, 1, FS), "f_max_Hz", "f_max_Hz = 600 Hz is above the Nyquist",
         "--f1 = 600 Hz is above the Nyquist"),
        (lambda: sg.multisine(1, 500, 1, 1, FS), "f_max_Hz", "f_max_Hz = 500 Hz must be below the Nyquist",
         "--f1 = 500 Hz must be below the Nyquist"),
        (lambda: sg.multisine(100, 10, 1, 1, FS), "f_min_Hz", "f_min_Hz = 100 Hz is above f_max_Hz = 10 Hz",
         "--f0 = 100 Hz is above --f1 = 10 Hz"),
        (lambda: sg.multisine(2.1, 2.9, 1, 1, FS), "duration_s",
         "of 1/duration_s = 1 Hz lies in [f_min_Hz, f_max_Hz] = [2.1, 2.9] Hz",
         "of 1/--duration = 1 Hz lies in [--f0, --f1] = [2.1, 2.9] Hz"),
        (lambda: sg.step_sequence([], 0.1, FS), "levels", "levels must hold at least one level",
         "--levels must hold at least one level"),
        (lambda: sg.step_sequence([0, 1], 0, FS), "dwell_s", "dwell_s must be > 0 s, got 0", "--dwell must be > 0 s, got 0"),
        (lambda: sg.step_sequence([0, 1], 0.1, FS, rise_s=0.1), "rise_s",
         "rise_s = 0.1 s must be shorter than dwell_s = 0.1 s", "--rise = 0.1 s must be shorter than --dwell = 0.1 s"),
        (lambda: sg.sine(600, 1, 1, FS), "frequency_Hz", "frequency_Hz = 600 Hz is above the Nyquist",
         "--frequency = 600 Hz is above the Nyquist"),
        (lambda: sg.sine(10, 1, 0, FS), "duration_s", "duration_s must be > 0 s", "--duration must be > 0 s"),
        (lambda: sg.rate_limit([0.0, 1.0], 0, FS), "max_rate", "max_rate must be > 0 per s, got 0",
         "--rate-limit must be > 0 per s, got 0"),
        (lambda: sg.exceeds_rate([0.0, 1.0], -1, FS), "max_rate", "max_rate must be > 0 per s, got -1",
         "--rate-limit must be > 0 per s, got -1"),
    ],
)
def test_invalid_arguments_name_the_parameter(call, parameter, phrase, cli_phrase):
    from nanocal.commands._common import PARAMETER_FLAGS, reword

    with pytest.raises(InputError) as info:
        call()
    msg = str(info.value)
    assert phrase in msg, msg
    assert "--" not in msg, msg  # the library speaks in its own terms, not the CLI's
    named = info.value.parameter if isinstance(info.value.parameter, tuple) else (info.value.parameter,)
    assert named[0] == parameter
    assert "\n" not in msg
    assert info.value.exit_code == 2
    cli = str(reword(info.value, PARAMETER_FLAGS))
    assert cli_phrase in cli, cli


def test_sine_at_nyquist_is_refused():
    # sampled at fs/2 with zero phase, a sine is all zeros: refuse it rather than write nothing
    with pytest.raises(InputError, match="frequency_Hz = 500 Hz must be below the Nyquist"):
        sg.sine(500.0, 1.0, 1.0, FS)
