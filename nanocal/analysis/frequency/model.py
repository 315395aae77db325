"""The model's predicted frequency response for the overlays, and the encoder speed check of eq. 6.1
(nanocal.analysis.frequency)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["model_linear_response", "model_effects_response", "encoder_speeds", "public_speeds", "SpeedCheck",
           "speed_check", "predicted_speed_check"]


# ---- the model's prediction --------------------------------------------------------------------------


def _sampled_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, f_Hz: np.ndarray, fs: float,
                      delay_s: float = 0.0) -> np.ndarray:
    """FRF from held input samples to output samples of dx = A x + B u(t - delay), y = C x.

    Exact for the DAC's zero-order hold, also for a fractional delay (the held input then
    switches inside the sample interval: x[n+1] = Phi x[n] + G_a u[n-d-1] + G_b u[n-d]).
    """
    from nanocal.sim.discretise import hold_ramp

    n = A.shape[0]
    T = 1.0 / fs
    nd = math.floor(delay_s / T + 1e-12)
    frac = delay_s / T - nd
    frac = 0.0 if frac < 1e-12 else frac
    Phi, _, _ = hold_ramp(A, B, T)
    Pb, Gb, _ = hold_ramp(A, B, (1.0 - frac) * T)  # the part of the interval after the switch
    _, Ga0, _ = hold_ramp(A, B, frac * T)
    Ga = Pb @ Ga0  # the part before the switch, propagated to the end of the interval
    z = np.exp(2j * np.pi * np.asarray(f_Hz, float) / fs)
    gam = Gb[None, :] + Ga[None, :] / z[:, None]
    mats = z[:, None, None] * np.eye(n)[None] - Phi[None]
    x = np.linalg.solve(mats, gam.astype(complex)[..., None])[..., 0]
    return (x @ C) * z ** (-nd)


def model_linear_response(model, f_Hz: np.ndarray, fs: float) -> np.ndarray:
    """kf kd / (m s^2 + c s + k) (eq. 3.3) [m/V], sampled through the DAC's hold as the record is."""
    lin = model.linear
    m, c, k = lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m
    A = np.array([[0.0, 1.0], [-k / m, -c / m]])
    B = np.array([0.0, lin.gain_N_per_V / m])
    return _sampled_response(A, B, np.array([1.0, 0.0]), f_Hz, fs)


def model_effects_response(model, f_Hz: np.ndarray, fs: float) -> np.ndarray | None:
    """The model's small-signal plant with its linear effects (modes, lag, delay), or None without them."""
    from nanocal.effects import CATALOGUE
    from nanocal.sim.plant import compile_plant, linear_state_space, measurement_row

    if not any(CATALOGUE[e.name].linear for e in model.effects):
        return None
    plant = compile_plant(model)
    A, B = linear_state_space(plant)
    return _sampled_response(A, B, measurement_row(plant), f_Hz, fs, plant.delay_s)


def _model_overlays(model, f_Hz: np.ndarray, fs: float) -> list[tuple[np.ndarray, str, str]]:
    """The model's responses as (response, line style, label) for an FRF figure."""
    out = [(model_linear_response(model, f_Hz, fs), "r--", "model eq. 3.3 kf kd/(m s²+c s+k)")]
    eff = model_effects_response(model, f_Hz, fs)
    if eff is not None:
        out.append((eff, "g-.", "model with its effects (small signal)"))
    return out


def _model_closed_loop(model, reference_m: np.ndarray, fs: float):
    """The model's own loop on the same reference, ideal instruments; None if the rates differ."""
    from nanocal.sim.controller import references_from_position, simulate_closed_loop

    if abs(fs - model.rig.sample_rate_Hz) > 1e-6 * fs:
        return None
    res = simulate_closed_loop(model, references_from_position(reference_m, fs), ideal=True)
    return None if res.unstable_at >= 0 else res


# ---- encoder speed (eq. 6.1) --------------------------------------------------------------------------


def encoder_speeds(freq_Hz: np.ndarray, displacement_m: np.ndarray) -> dict:
    """Peak speed 2 pi f dx and eq. 6.1's mean speed 4 dx f of sines of amplitude dx(f); the maxima.

    The "_peak" entry holds the peak speed per frequency (see public_speeds for the rest).
    """
    freq_Hz = np.atleast_1d(np.asarray(freq_Hz, float))
    dx = np.broadcast_to(np.asarray(displacement_m, float), freq_Hz.shape)
    peak = 2 * np.pi * freq_Hz * dx
    mean = 4 * dx * freq_Hz
    i = int(np.argmax(peak))
    return {"max_peak_speed_mps": float(peak[i]), "max_mean_speed_mps_eq_6_1": float(np.max(mean)),
            "at_frequency_Hz": float(freq_Hz[i]), "displacement_m": float(dx[i]), "_peak": peak}


def public_speeds(speeds: dict) -> dict:
    """encoder_speeds without its per-frequency array."""
    return {k: v for k, v in speeds.items() if not k.startswith("_")}


@dataclass(frozen=True)
class SpeedCheck:
    """Peak speeds of a sweep's motion (``what``) against the encoder's limit."""

    what: str  # "reference", "position (...)", ...
    speeds: dict  # encoder_speeds(...)
    limit_mps: float
    first_over_Hz: float | None  # the first frequency whose peak speed exceeds the limit

    @property
    def exceeded(self) -> bool:
        return self.speeds["max_peak_speed_mps"] > self.limit_mps


def speed_check(what: str, freq_Hz: np.ndarray, displacement_m, limit_mps: float) -> SpeedCheck:
    """encoder_speeds of sines of amplitude ``displacement_m`` [m] at ``freq_Hz`` against the limit."""
    sp = encoder_speeds(freq_Hz, displacement_m)
    first = None
    if sp["max_peak_speed_mps"] > limit_mps:
        first = float(np.atleast_1d(np.asarray(freq_Hz, float))[np.argmax(sp["_peak"] > limit_mps)])
    return SpeedCheck(what, sp, limit_mps, first)


def predicted_speed_check(model, loop: str, amplitude: float, fs: float, f_lo: float, f_hi: float) -> SpeedCheck:
    """Before a test: the reference's speeds (closed loop) or the position the model predicts (open loop)."""
    f = np.linspace(f_lo, f_hi, 2001)
    vmax = model.rig.encoder_max_speed_m_per_s
    if loop == "closed":
        return speed_check("reference", f, amplitude, vmax)
    h = model_effects_response(model, f, fs) if model.effects else None
    if h is None:  # no effect, or none that the small-signal response holds
        h = model_linear_response(model, f, fs)
    return speed_check("position the model predicts", f, np.abs(h) * amplitude, vmax)
