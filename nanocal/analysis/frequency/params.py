"""The tests' parameters (sweeps, amplitudes, PRBS options, the Nyquist check) and the checks of a record
(nanocal.analysis.frequency)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nanocal.errors import InputError
from nanocal.analysis.frequency.estimates import (ALIAS_WARN_FRACTION, DEFAULT_CLOSED_AMPLITUDE_M,
    DEFAULT_OPEN_AMPLITUDE_V, LINEAR_RANGE_M, MAX_CLOSED_AMPLITUDE_M)

__all__ = ["half_range", "Sweep", "chirp_sweep", "check_nyquist", "alias_risk", "chirp_amplitude",
           "check_prbs_options", "prbs_amplitude", "prbs_samples_per_bit", "RecordChecks", "record_checks"]


# ---- the tests' parameters ----------------------------------------------------------------------------


def _finite_positive(value, name: str, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}", parameter=name) from None
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be > 0 {unit}, got {v:g}", parameter=name)
    return v


def half_range(x: np.ndarray) -> float:
    """Amplitude of an excitation read from a record: (max - min) / 2 (offset-free)."""
    return float((np.max(x) - np.min(x)) / 2.0)


@dataclass(frozen=True)
class Sweep:
    """A linear sweep between f0_Hz and f1_Hz at rate_Hz_per_s, "up" (f0 -> f1) or "down"."""

    f0_Hz: float
    f1_Hz: float
    rate_Hz_per_s: float
    direction: str

    @property
    def start_Hz(self) -> float:
        return self.f0_Hz if self.direction == "up" else self.f1_Hz

    @property
    def slope_Hz_per_s(self) -> float:
        """Signed rate: the instantaneous frequency is start_Hz + slope_Hz_per_s t."""
        end = self.f1_Hz if self.direction == "up" else self.f0_Hz
        return math.copysign(self.rate_Hz_per_s, end - self.start_Hz)

    @property
    def f_lo(self) -> float:
        return min(self.f0_Hz, self.f1_Hz)

    @property
    def f_hi(self) -> float:
        return max(self.f0_Hz, self.f1_Hz)

    @property
    def duration_s(self) -> float:
        return abs(self.f1_Hz - self.f0_Hz) / self.rate_Hz_per_s


def chirp_sweep(f0_Hz: float, f1_Hz: float, rate_Hz_per_s: float, direction: str = "up") -> Sweep:
    """The checked sweep of a chirp test (frequencies >= 0 Hz and different, rate > 0 Hz/s)."""
    for name, v in (("f0_Hz", f0_Hz), ("f1_Hz", f1_Hz)):
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InputError(f"{name} must be a frequency >= 0 Hz, got {v!r}", parameter=name)
    if f0_Hz == f1_Hz:
        raise InputError(f"f1_Hz must differ from f0_Hz, both are {f0_Hz:g} Hz", parameter=("f1_Hz", "f0_Hz"))
    rate = _finite_positive(rate_Hz_per_s, "rate_Hz_per_s", "Hz/s")
    if direction not in ("up", "down"):
        raise InputError(f"direction must be up or down, got {direction!r}", parameter="direction")
    return Sweep(f0_Hz, f1_Hz, rate, direction)


def check_nyquist(fs: float, frequencies_Hz: dict[str, float]) -> None:
    """InputError naming the first parameter whose frequency is not below fs/2 (a sine at the Nyquist
    frequency is sampled at its zeros, or as a square wave: no response can be estimated there)."""
    nyq = fs / 2.0
    for name, f in frequencies_Hz.items():
        if f >= nyq:
            raise InputError(f"{name} = {f:g} Hz is not below the Nyquist frequency {nyq:g} Hz (sampling at {fs:g} Hz)",
                             parameter=name)


def alias_risk(fs: float, frequencies_Hz: dict[str, float]) -> tuple[str, float] | None:
    """(parameter, frequency) of the highest frequency when it is above 0.3 fs (rich in aliases), else None."""
    name, f = max(frequencies_Hz.items(), key=lambda kv: kv[1])
    return (name, f) if f > ALIAS_WARN_FRACTION * fs else None


def chirp_amplitude(model, closed_loop: bool, amplitude: float | None) -> float:
    """The amplitude of a simulated chirp: the reference [m] closed loop (default 3e-6 m, Fig. 6.3)
    or the command [V] open loop (default 0.02 V); None takes the default."""
    if closed_loop:
        amp = DEFAULT_CLOSED_AMPLITUDE_M if amplitude is None else _finite_positive(amplitude, "amplitude_m",
                                                                                    "m (closed loop)")
        if amp > MAX_CLOSED_AMPLITUDE_M:
            raise InputError(f"amplitude_m {amp:g} m is beyond 10 mm: a closed-loop chirp's amplitude is the reference "
                             "in metres (3e-6 = 3 µm, Fig. 6.3)", parameter="amplitude_m")
        return amp
    amp = DEFAULT_OPEN_AMPLITUDE_V if amplitude is None else _finite_positive(amplitude, "amplitude_V", "V (open loop)")
    if amp > model.rig.dac_range_V:
        raise InputError(f"amplitude_V {amp:g} V is beyond the DAC's ±{model.rig.dac_range_V:g} V",
                         parameter="amplitude_V")
    return amp


def check_prbs_options(order: int, bit_period_s: float, periods: int) -> None:
    """Order 2..31, bit period > 0 s, periods >= 1 (whole numbers)."""
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 2 <= order <= 31:
        raise InputError(f"order must be an integer between 2 and 31, got {order!r}", parameter="order")
    _finite_positive(bit_period_s, "bit_period_s", "s")
    if isinstance(periods, bool) or not isinstance(periods, (int, np.integer)) or periods < 1:
        raise InputError(f"periods must be an integer >= 1, got {periods!r}", parameter="periods")


def prbs_amplitude(model, amplitude_V: float) -> float:
    """The level [V] of a simulated PRBS: > 0 and within the DAC's range."""
    amp = _finite_positive(amplitude_V, "amplitude_V", "V")
    if amp > model.rig.dac_range_V:
        raise InputError(f"amplitude_V {amp:g} V is beyond the DAC's ±{model.rig.dac_range_V:g} V",
                         parameter="amplitude_V")
    return amp


def prbs_samples_per_bit(bit_period_s: float, fs: float) -> tuple[int, bool]:
    """(samples per bit, whether the bit period is a whole number of samples at fs)."""
    n_bit_f = bit_period_s * fs
    n_bit = round(n_bit_f)
    if n_bit < 1:
        raise InputError(f"bit_period_s {bit_period_s:g} s is shorter than one sample at {fs:g} Hz",
                         parameter="bit_period_s")
    return int(n_bit), abs(n_bit_f - n_bit) <= 1e-6


# ---- checks of a record --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordChecks:
    """What a test record shows about the encoder's speed and the flexure's linear range."""

    limit_mps: float  # the encoder's
    max_speed_mps: float | None  # None for a generic record (not checked)
    speed_source: str  # "true velocity" or "encoder position's sample-to-sample speed"
    max_abs_position_m: float
    generic: bool

    @property
    def over_speed(self) -> bool:
        return self.max_speed_mps is not None and self.max_speed_mps > self.limit_mps

    @property
    def beyond_linear_range(self) -> bool:
        return not self.generic and self.max_abs_position_m > LINEAR_RANGE_M


def record_checks(rec, limit_mps: float, generic: bool) -> RecordChecks:
    """The record's largest speed (its velocity column, else the encoder's steps) and |position|."""
    xmax = float(np.max(np.abs(rec.position_m)))
    source = "true velocity" if rec.has_column("velocity_mps") else "encoder position's sample-to-sample speed"
    if generic:
        return RecordChecks(limit_mps, None, source, xmax, True)
    if rec.has_column("velocity_mps"):
        v = float(np.max(np.abs(rec.column("velocity_mps"))))
    else:
        x = rec.position_m
        v = float(np.max(np.abs(np.diff(x))) * rec.sample_rate_Hz) if x.size > 1 else 0.0
    return RecordChecks(limit_mps, v, source, xmax, False)
