"""The plant simulator: a StageModel driven through the rig's instruments at the sample rate.

Signal chain (chapter 2): command voltage -> DAC (16 bit over +-10 V, zero-order hold) ->
amplifier (input-referred white noise, gain kd, optional first-order lag, current limit) ->
voice coil (F = kf * i, eq. 2.2; optional pure delay) -> stage (m x'' + c x' + F_spring(x)
+ friction = F, eq. 3.2 with the spring of eq. 5.3 or k*x) -> optional extra modes (modal sum)
-> encoder (5 nm quantisation, speed limit 0.135 m/s flagged).

Between samples the input is held (ZOH, the DAC) or ramped (FOH, for generator records).
Linear plants are propagated with the exact matrix exponential; plants with a nonlinear
element (eq. 5.3 spring, asymmetry, friction, an active current limit) are integrated with
fixed-step RK4 on a substep small against the fastest time scale. Both paths are compiled
with numba and share one treatment of the input (hold, ramp and fractional delay).
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from nanocal.sim.kernels import (  # noqa: F401  (re-exported for tests and tools)
    N_P, P_C, P_EI, P_FRIC, P_ILIM, P_K3, P_KD, P_KF, P_KNEG, P_KPOS, P_LDEN, P_LX2, P_M, P_NNEG, P_NPOS, P_TAU,
    P_BWA, P_BWB, P_BWD, P_BWG, P_CMC, P_CMK, P_CMM, P_FSX, P_IXE, P_IZ, P_KFA1, P_KFA2, P_VS,
    FT_WIDTH, KICK_KNOWN_SLOTS, MAX_FT, P_FT, P_NFT, P_XCK, P_XCS, P_XCT2, P_XCY, PARAM_KICK_SLOTS, _open_loop_kernel,
    _param_kicks,
)
from nanocal.effects import CATALOGUE, MODULES
from nanocal.effects.base import SLOT_NAMES
from nanocal.errors import InputError
from nanocal.model import StageModel

__all__ = ["Plant", "PlantBuilder", "SLOTS", "COMPILE_STEPS", "compile_plant", "linear_state_space", "ACCURACY_OMEGA_H", "SimResult", "dac",
           "encoder", "amplifier_noise", "split_delay", "Integration", "integration_setup", "propagate",
           "required_substeps", "propagate_many", "kick_linearisable", "velocity_kick", "ParamChange",
           "param_kick_change", "param_kicks", "measurement_row", "measured_point",
           "simulate_open_loop"]

@dataclass(frozen=True)
class Plant:
    """A StageModel compiled to numbers for the kernels."""

    p: np.ndarray  # shape (N_P,)
    modes: np.ndarray  # shape (n_modes, 3): omega [rad/s], zeta [-], weight [-]
    delay_s: float
    linear: bool  # no nonlinear element other than the current limit

    @property
    def n_state(self) -> int:
        """x, v, the coil current, (q, q') per extra mode, then the states with memory: a coupled body's
        (r, r') = (x_e - x, its rate) and the hysteretic force z."""
        return 3 + 2 * self.modes.shape[0] + len(self.memory_states)

    @property
    def memory_states(self) -> tuple[tuple[int, str], ...]:
        """(index, kind) of the states with memory: "body_offset_m", "body_rate_mps", "hysteresis_N"."""
        p, out = self.p, []
        if p[P_IXE] > 0:
            out += [(int(p[P_IXE]), "body_offset_m"), (int(p[P_IXE]) + 1, "body_rate_mps")]
        if p[P_IZ] > 0:
            out.append((int(p[P_IZ]), "hysteresis_N"))
        return tuple(out)

    @property
    def extra_mode_frequencies_hz(self) -> list[float]:
        """The frequencies of the modes beyond the stage's own [Hz]: the modal sum's, and a coupled body's (of
        the two bodies' undamped modes with the stage's spring, the one farther from the stage's own)."""
        out = [float(w) / (2 * math.pi) for w in self.modes[:, 0]]
        p = self.p
        if p[P_IXE] > 0:
            m, me, k, ke = p[P_M], p[P_CMM], 0.5 * (p[P_KPOS] + p[P_KNEG]), p[P_CMK]
            # m me w^4 - (m ke + me (k + ke)) w^2 + k ke = 0
            b = m * ke + me * (k + ke)
            disc = math.sqrt(max(b * b - 4.0 * m * me * k * ke, 0.0))
            roots = [(b + disc) / (2 * m * me), (b - disc) / (2 * m * me)]
            own = k / (m + me)
            out.append(math.sqrt(max(max(roots, key=lambda r: abs(r - own)), 0.0)) / (2 * math.pi))
        return out

    @property
    def current_is_state(self) -> bool:
        """True when the coil current is a state of its own (an actuator lag), not the amplifier's input x kd."""
        return bool(self.p[P_TAU] > 0.0)

    @property
    def position_free(self) -> bool:
        """True when no force depends on the position (no spring, no position in a force term): a start
        moved by dx then moves the whole trajectory by dx (the modes feel the actuator force alone)."""
        p = self.p
        terms = p[P_FT: P_FT + FT_WIDTH * int(p[P_NFT])].reshape(-1, FT_WIDTH)
        return bool(p[P_KPOS] == 0.0 and p[P_KNEG] == 0.0 and p[P_NPOS] == 0.0 and p[P_NNEG] == 0.0
                    and p[P_K3] == 0.0 and p[P_XCS] == 0.0 and not np.any(terms[:, :2])
                    and p[P_KFA1] == 0.0 and p[P_KFA2] == 0.0)

    @property
    def amplifier_gain_A_per_V(self) -> float:
        """kd: the coil current per volt at the amplifier's input [A/V]."""
        return float(self.p[P_KD])


#: the named slots of nanocal.effects.base.SLOT_NAMES -> the kernels' parameter vector
SLOTS = {"mass_kg": P_M, "damping_Ns_per_m": P_C, "stiffness_positive_N_per_m": P_KPOS,
         "stiffness_negative_N_per_m": P_KNEG, "errorN_positive": P_NPOS, "errorN_negative": P_NNEG,
         "cubic_coefficient": P_K3, "friction_N": P_FRIC, "lag_time_constant_s": P_TAU, "current_limit_A": P_ILIM,
         "force_constant_slope_per_m": P_KFA1, "force_constant_curvature_per_m2": P_KFA2,
         "static_friction_excess_N": P_FSX, "stribeck_velocity_m_per_s": P_VS,
         "hysteresis_alpha_N_per_m": P_BWA, "hysteresis_beta_per_m": P_BWB, "hysteresis_gamma": P_BWG,
         "hysteresis_delta": P_BWD, "body_mass_kg": P_CMM, "body_stiffness_N_per_m": P_CMK,
         "body_damping_Ns_per_m": P_CMC}
assert set(SLOTS) == set(SLOT_NAMES), "every named slot of nanocal.effects.base maps to the kernels' vector"


class PlantBuilder:
    """A plant being compiled: what an effect's compile step may set (nanocal.effects.base): the named
    slots of the kernels' parameter vector, the extra modes, the force terms, the delay."""

    def __init__(self, model: StageModel):
        self.model = model
        self.p = np.zeros(N_P)
        self.modes: list[list[float]] = []
        self.delay_s = 0.0

    def set(self, slot: str, value: float) -> None:
        self.p[SLOTS[slot]] = value

    def add(self, slot: str, value: float) -> None:
        self.p[SLOTS[slot]] += value

    def get(self, slot: str) -> float:
        return float(self.p[SLOTS[slot]])

    def add_mode(self, omega_rad_s: float, zeta: float, weight: float) -> None:
        self.modes.append([omega_rad_s, zeta, weight])

    def add_force_term(self, exponents, coefficient: float) -> None:
        """coefficient * x^a |x|^b v^c |v|^d on the spring's side; a term given twice adds."""
        expo = [float(k) for k in exponents]
        p = self.p
        for j in range(int(p[P_NFT])):
            o = P_FT + FT_WIDTH * j
            if list(p[o: o + 4]) == expo:
                p[o + 4] += coefficient
                return
        j = int(p[P_NFT])
        if j >= MAX_FT:
            raise ValueError(f"a model holds at most {MAX_FT} distinct force terms")
        o = P_FT + FT_WIDTH * j
        p[o: o + 4] = expo
        p[o + 4] = coefficient
        p[P_NFT] = j + 1


def _stage(c: PlantBuilder) -> None:
    """The stage without any effect: the linear part, the spring (eq. 5.3's law or k x), the rig's
    amplifier and current limit, the flexure's constants."""
    model, p = c.model, c.p
    lin, fx, law = model.linear, model.flexure, model.force_law
    p[P_M], p[P_C], p[P_KD], p[P_KF] = lin.mass_kg, lin.damping_Ns_per_m, lin.amplifier_gain_A_per_V, lin.force_constant_N_per_A
    if model.spring == "law":
        k0 = fx.k_cbpm_N_per_m + fx.k_xyz_N_per_m  # eq. 5.3, linear term
        p[P_KPOS], p[P_KNEG] = k0 + law.positive.errorL_N_per_m, k0 + law.negative.errorL_N_per_m
        p[P_NPOS], p[P_NNEG] = law.positive.errorN, law.negative.errorN
    else:
        p[P_KPOS] = p[P_KNEG] = lin.stiffness_N_per_m
    p[P_EI], p[P_LDEN], p[P_LX2] = fx.EI_Nm2, fx.cubic_denominator_m5, fx.cubic_x2_coefficient_m3
    p[P_ILIM] = model.rig.amplifier_current_limit_A


#: effect name -> its compile step (the effect module's compile), in the order they are applied: an
#: effect that sets the linear part first, one that replaces the stiffness next, then those that add
#: (each module's COMPILE_RANK, then the catalogue's order)
COMPILE_STEPS: dict[str, Callable[[PlantBuilder, dict], None]] = {
    name: mod.compile for name, mod in sorted(MODULES.items(), key=lambda kv: getattr(kv[1], "COMPILE_RANK", 2))
}


def compile_plant(model: StageModel, *, cross_coupling: tuple[float, float] | None = None) -> Plant:
    """cross_coupling: (y displacement [m], scale of eq. 7.5) of a second axis held still."""
    c = PlantBuilder(model)
    _stage(c)
    for name, step in COMPILE_STEPS.items():
        for e in model.effects:
            if e.name == name:
                step(c, e.params)
                if not CATALOGUE[name].repeatable:
                    break  # (a model holds it once; the first entry counts)
    p = c.p
    if cross_coupling is not None:
        fx = model.flexure
        p[P_XCY], p[P_XCS] = cross_coupling
        p[P_XCK] = fx.youngs_modulus_Pa * fx.xyz_second_moment_m4 / fx.xyz_beam_length_m**3
        p[P_XCT2] = fx.xyz_beam_thickness_m**2
    modes = np.array(c.modes, dtype=float).reshape(-1, 3)
    # the states with memory after the modes: a coupled body's (r, r'), then the hysteretic force
    p[P_IXE] = p[P_IZ] = 0.0
    at = 3 + 2 * modes.shape[0]
    if p[P_CMM] > 0.0:
        p[P_IXE] = at
        at += 2
    if p[P_BWA] > 0.0:
        p[P_IZ] = at
    linear = (p[P_NPOS] == 0 and p[P_NNEG] == 0 and p[P_K3] == 0 and p[P_KPOS] == p[P_KNEG] and p[P_FRIC] == 0
              and p[P_XCS] == 0 and p[P_NFT] == 0 and p[P_KFA1] == 0 and p[P_KFA2] == 0 and p[P_FSX] == 0
              and p[P_IZ] == 0)  # (a coupled body is linear)
    return Plant(p, modes, float(c.delay_s), bool(linear))


# --- linear state space for the exact path -----------------------------------------------------


def linear_state_space(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of a linear plant, state [x, v, i, q1, q1', ...], input u [V]."""
    p, modes = plant.p, plant.modes
    n = plant.n_state
    A = np.zeros((n, n))
    B = np.zeros(n)
    m, c, k, kd, kf, tau = p[P_M], p[P_C], p[P_KPOS], p[P_KD], p[P_KF], p[P_TAU]
    # force row: F = kf*i (lag) or kf*kd*u
    fa = np.zeros(n)
    fb = 0.0
    if tau > 0:
        fa[2] = kf
        A[2, 2] = -1.0 / tau
        B[2] = kd / tau
    else:
        fb = kf * kd
    A[0, 1] = 1.0
    A[1] = fa / m
    A[1, 0] -= k / m
    A[1, 1] -= c / m
    B[1] = fb / m
    for j, (w, z, wt) in enumerate(modes):
        iq = 3 + 2 * j
        A[iq, iq + 1] = 1.0
        A[iq + 1] = wt * fa / m
        A[iq + 1, iq] -= w * w
        A[iq + 1, iq + 1] -= 2 * z * w
        B[iq + 1] = wt * fb / m
    if p[P_IXE] > 0:  # a coupled body, r = x_e - x: r'' = -(k_e r + c_e r') / m_e - x''
        ir = int(p[P_IXE])
        me, ke, ce = p[P_CMM], p[P_CMK], p[P_CMC]
        A[1, ir] += ke / m
        A[1, ir + 1] += ce / m
        A[ir, ir + 1] = 1.0
        A[ir + 1] = -A[1]
        A[ir + 1, ir] -= ke / me
        A[ir + 1, ir + 1] -= ce / me
        B[ir + 1] = -B[1]
    return A, B


def _part_matrices(A: np.ndarray, B: np.ndarray, T: float) -> np.ndarray:
    """[Phi | G1 | G2] for a part of duration T with a linearly ramping input (ZOH: G2 unused)."""
    from nanocal.sim.discretise import hold_ramp

    Phi, g1, g2 = hold_ramp(A, B, T)
    return np.column_stack([Phi, g1, g2])


# RK4 substep: omega*h at most this for the fastest time scale (phase error ~ (omega h)^5/120 a step)
ACCURACY_OMEGA_H = 0.1
#: a model needing more RK4 sub-steps per sample than this is refused (a rate the sample rate cannot resolve:
#: errorN = 1e14 asks for 3.8e7 per sample, a simulation of days)
MAX_SUBSTEPS_PER_SAMPLE = 4096
#: RK4 sub-steps per call of the open-loop kernel: a long simulation is run in pieces this size, so that it
#: returns to Python (where Ctrl-C and SIGTERM are answered) well within a second
CHUNK_STEPS = 200_000
#: set while a caller winds down simulations it runs in other threads (the diagnosis's Jacobian columns on
#: Ctrl-C): each stops at its next piece with Stopped, so none outlives the interrupt by more than a piece
STOP = threading.Event()


class Stopped(Exception):
    """A simulation stopped between two pieces because STOP was set."""


class SampleMeter:
    """The samples the open-loop kernel has simulated in this process, from every thread: what a diagnosis
    reports as its cost (in simulations of its records, a count no machine's speed changes)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.samples = 0

    def add(self, n: int) -> None:
        with self._lock:
            self.samples += int(n)


#: every open-loop simulation's samples (propagate, propagate_many)
SIMULATED = SampleMeter()


def _substeps(plant: Plant, Ts: float, with_modes: bool = True, max_abs_input_V: float = 0.0) -> int:
    p = plant.p
    rates = [math.sqrt(max(p[P_KPOS], p[P_KNEG], 1e-30) / p[P_M]), p[P_C] / p[P_M]]
    if with_modes:
        rates += [w for w in plant.modes[:, 0]]
    # (an actuator lag sets no rate: the kernels advance the coil current exactly)
    # hardening spring: stiffness at ~2 mm is at most ~4x the linear one for the thesis law
    if p[P_NPOS] or p[P_NNEG]:
        x = 2e-3
        kn = max(p[P_NPOS], p[P_NNEG]) * p[P_EI] * 3 * x * x / p[P_LDEN]
        rates.append(math.sqrt((max(p[P_KPOS], p[P_KNEG]) + kn) / p[P_M]))
    if p[P_K3]:
        # Duffing spring: its stiffness k + 3 k3 x^2 at three times the static deflection of the largest input
        k = max(min(p[P_KPOS], p[P_KNEG]), 1e-30)
        x = 3.0 * p[P_KF] * min(p[P_KD] * max_abs_input_V, p[P_ILIM]) / k
        rates.append(math.sqrt(max(k + 3.0 * abs(p[P_K3]) * x * x, 0.0) / p[P_M]))
    if p[P_CMM] > 0:  # a coupled body: its relative mode's frequency and damping rate
        rates += [math.sqrt(p[P_CMK] * (1.0 / p[P_CMM] + 1.0 / p[P_M])), p[P_CMC] * (1.0 / p[P_CMM] + 1.0 / p[P_M])]
    if p[P_BWA] > 0:  # hysteresis: its initial stiffness alpha (z's relaxation rate, beta (|gamma| + |delta|) |v|,
        # sets the sub-steps of each sample at its own speed: kernels._advance_rk4)
        rates.append(math.sqrt((max(p[P_KPOS], p[P_KNEG]) + p[P_BWA]) / p[P_M]))
    if p[P_FSX] > 0:  # Stribeck: the friction's slope over the velocity, (Fs - Fc) / vs, over the mass
        rates.append(p[P_FSX] / p[P_VS] / p[P_M])
    n = max(2, int(math.ceil(Ts * max(rates) / ACCURACY_OMEGA_H)))
    if n > MAX_SUBSTEPS_PER_SAMPLE:  # checked before any kernel runs (a kernel cannot be interrupted)
        raise InputError(
            f"the stage's fastest rate, {max(rates):.3g} rad/s (its stiffness k, errorN or a mode, over the mass), needs "
            f"{n} RK4 sub-steps per sample at {1.0 / Ts:g} Hz, more than the simulator's {MAX_SUBSTEPS_PER_SAMPLE}: the "
            "sample rate cannot resolve it; check the values in model (a unit slip?)", parameter="model")
    return n


# --- public API --------------------------------------------------------------------------------


@dataclass
class SimResult:
    """A simulated open-loop run: the command [V], the encoder and true positions [m], the
    velocity [m/s] and force [N] against time [s]; ``to_columns()`` gives an open-loop record's columns."""

    time_s: np.ndarray
    voltage_V: np.ndarray  # the command at the amplifier input (DAC output), as recorded
    position_m: np.ndarray  # encoder reading
    true_position_m: np.ndarray  # x + modal contributions, before quantisation
    velocity_mps: np.ndarray  # true velocity of the measured point
    force_N: np.ndarray  # actuator force at the start of each sample interval
    overspeed: np.ndarray  # bool: |velocity| above the encoder's limit

    def to_columns(self) -> dict[str, np.ndarray]:
        """Columns of an open-loop record (CONTRACT) plus simulator extras."""
        return {
            "time_s": self.time_s,
            "voltage_V": self.voltage_V,
            "position_m": self.position_m,
            "velocity_mps": self.velocity_mps,
            "force_N": self.force_N,
            "encoder_overspeed": self.overspeed.astype(float),
        }


def dac(voltage_V: np.ndarray, model: StageModel) -> np.ndarray:
    """Clip to the DAC range and quantise to its step (16 bit over +-10 V)."""
    r = model.rig
    v = np.clip(np.asarray(voltage_V, dtype=float), -r.dac_range_V, r.dac_range_V)
    return np.round(v / r.dac_step_V) * r.dac_step_V


def encoder(position_m: np.ndarray, model: StageModel) -> np.ndarray:
    res = model.rig.encoder_resolution_m
    return np.round(np.asarray(position_m) / res) * res


def amplifier_noise(n: int, model: StageModel, seed: int | None) -> np.ndarray:
    sigma = model.rig.amplifier_noise_V_rms
    if sigma == 0 or seed is None:
        return np.zeros(n)
    return np.random.default_rng(seed).normal(0.0, sigma, n)


def split_delay(plant: Plant, Ts: float) -> tuple[int, float]:
    """The plant's delay as (whole samples, fraction of a sample)."""
    nd = int(math.floor(plant.delay_s / Ts + 1e-12))
    frac = plant.delay_s / Ts - nd
    return nd, (0.0 if frac < 1e-12 else frac)


_NO_MODES = np.zeros((0, 3))


@dataclass(frozen=True)
class Integration:
    """How the kernels integrate a plant: exactly, or by RK4 with the extra modes apart."""

    exact: bool
    mats: np.ndarray  # exact path: [Phi | G1 | G2] per part
    substeps: int  # RK4 substeps per sample
    stage_modes: np.ndarray  # the modes RK4 integrates with the stage (none when split off)
    mode_mats: np.ndarray  # (2, n_modes, 3, 5): modes advanced exactly, apart from the stage


def _mode_matrices(plant: Plant, Ts: float, frac: float) -> np.ndarray:
    """Per part and mode: the exact update of (q, q') and of the current i (see _advance_modes)."""
    p = plant.p
    tau = p[P_TAU]
    out = np.zeros((2, plant.modes.shape[0], 3, 5))
    for j, (w, z, wt) in enumerate(plant.modes):
        if tau > 0:  # state (q, q', i), input u [V]: q'' = weight kf i / m - ..., i' = (kd u - i) / tau
            A = np.array([[0.0, 1.0, 0.0], [-w * w, -2.0 * z * w, wt * p[P_KF] / p[P_M]], [0.0, 0.0, -1.0 / tau]])
            B = np.array([0.0, 0.0, p[P_KD] / tau])
        else:  # state (q, q'), input F [N]
            A = np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]])
            B = np.array([0.0, wt / p[P_M]])
        n = A.shape[0]
        for part, T in enumerate((frac * Ts, (1.0 - frac) * Ts)):
            M = _part_matrices(A, B, T)  # [Phi | G1 | G2]
            for row in range(n):
                out[part, j, row, :2] = M[row, :2]
                if n == 3:
                    out[part, j, row, 2] = M[row, 2]
                out[part, j, row, 3:] = M[row, n:]
    return out


def integration_setup(plant: Plant, Ts: float, frac: float, max_abs_input_V: float,
                      substeps: int | None = None, foh: bool = False) -> Integration:
    """How to integrate a plant driven with inputs up to max_abs_input_V.

    The exact path (matrix exponential) serves linear plants whose current limit the input cannot
    reach; everything else is integrated by RK4. The extra modes are driven by the actuator force
    alone; when that force is algebraic in the input (no actuator lag; with FOH also no clipping
    within a sample) they are advanced exactly and the RK4 substeps follow the stage alone.
    """
    reach_limit = max_abs_input_V * plant.p[P_KD] > plant.p[P_ILIM]
    n = plant.n_state
    if plant.linear and not reach_limit:
        A, B = linear_state_space(plant)
        mats = np.stack([_part_matrices(A, B, frac * Ts), _part_matrices(A, B, (1 - frac) * Ts)])
        return Integration(True, mats, 1, plant.modes, np.zeros((2, 0, 3, 5)))
    no_mats = np.zeros((2, n, n + 2))
    # the modes are linear in the input when the force is (no clipping) or is algebraic in it (no lag, ZOH)
    split = plant.modes.shape[0] > 0 and (not reach_limit or (plant.p[P_TAU] == 0.0 and not foh))
    if split:
        return Integration(False, no_mats, substeps or _substeps(plant, Ts, False, max_abs_input_V), _NO_MODES,
                           _mode_matrices(plant, Ts, frac))
    return Integration(False, no_mats, substeps or _substeps(plant, Ts, True, max_abs_input_V), plant.modes,
                       np.zeros((2, 0, 3, 5)))


def propagate(
    plant: Plant, u_V: np.ndarray, Ts: float, *, intersample: str = "zoh", substeps: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the plant from rest with amplifier input u (V at the samples).

    Returns (states at the sample times, shape (N, n_state); force at each sample [N]).
    """
    from nanocal.signals import check_samples

    u = np.ascontiguousarray(u_V, dtype=float)
    check_samples(u.size, "the simulation", "voltage_V")
    nd, frac = split_delay(plant, Ts)
    if nd:
        u = np.concatenate([np.zeros(nd), u[:-nd]]) if nd < u.size else np.zeros_like(u)
    foh = intersample == "foh"
    s0 = np.zeros(plant.n_state)
    ig = integration_setup(plant, Ts, frac, float(np.max(np.abs(u))) if u.size else 0.0, substeps, foh)
    return _chunked(plant, u, s0, Ts, frac, foh, ig)


def _chunked(plant: Plant, u: np.ndarray, s0: np.ndarray, Ts: float, frac: float, foh: bool, ig: Integration):
    """The open-loop kernel over u from s0, in pieces of at most CHUNK_STEPS sub-steps, so that a signal is
    answered between them. A piece starts one input sample early (a fractional delay's part 1 and a ramp's
    previous value read it) and ends one late (a ramped input's next value), and hands its last state to the
    next piece: the result is the one call's, sample for sample."""
    n = u.size
    per = max(1, CHUNK_STEPS // max(int(ig.substeps), 1))
    args = (Ts, frac, foh, ig.substeps, plant.p, ig.stage_modes, ig.exact, ig.mats, ig.mode_mats)
    SIMULATED.add(n)
    if n <= per:
        return _open_loop_kernel(u, s0, 0, *args)
    states, forces = [], []
    s, a = s0, 0
    while a < n:
        if STOP.is_set():
            raise Stopped("the simulation was stopped")
        b = min(n, a + per)
        lo = max(a - 1, 0)
        st, f = _open_loop_kernel(u[lo: min(n, b + 1)], s, a - lo, *args)
        if b < n:  # the row at b is the next piece's start
            s = st[-1].copy()
            st, f = st[:-1], f[:-1]
        states.append(st)
        forces.append(f)
        a = b
    return np.vstack(states), np.concatenate(forces)


def required_substeps(plant: Plant, Ts: float, max_abs_input_V: float, intersample: str = "zoh") -> int:
    """The RK4 substeps per sample the plant needs for inputs up to max_abs_input_V (1 on the exact path)."""
    _, frac = split_delay(plant, Ts)
    return integration_setup(plant, Ts, frac, max_abs_input_V, None, intersample == "foh").substeps


def propagate_many(plant: Plant, pieces: list[tuple[np.ndarray, np.ndarray]], Ts: float, *,
                   intersample: str = "zoh", substeps: int | None = None, with_force: bool = False) -> list:
    """Several pieces of input, each from its own initial state: [(u [V], s0), ...] -> the states of each
    (``with_force``: (states, the actuator force [N] at the samples) of each).

    One integration setup serves all pieces (the diagnosis simulates windows of a record this way).
    The plant's delay shifts each piece's own input (rest before the piece's start).
    """
    nd, frac = split_delay(plant, Ts)
    foh = intersample == "foh"
    umax = max((float(np.max(np.abs(u))) for u, _ in pieces if u.size), default=0.0)
    ig = integration_setup(plant, Ts, frac, umax, substeps, foh)
    out = []
    for u, s0 in pieces:
        u = np.ascontiguousarray(u, dtype=float)
        if nd:
            u = np.concatenate([np.zeros(nd), u[:-nd]]) if nd < u.size else np.zeros_like(u)
        got = _chunked(plant, u, np.array(s0, dtype=float), Ts, frac, foh, ig)
        out.append(got if with_force else got[0])
    return out


def kick_linearisable(plant: Plant) -> bool:
    """Can velocity_kick give this plant's response to a change of its starting velocity? When no force
    depends on the position and every element of the plant is one the linearisation knows."""
    return plant.position_free and not np.any(plant.p[KICK_KNOWN_SLOTS:])  # (no slot of revision 4 set)


def velocity_kick(plant: Plant, states: np.ndarray, force: np.ndarray, Ts: float) -> np.ndarray:
    """The measured position's response to a unit change [m/s] of the starting velocity of a trajectory
    (states and actuator force at its samples, as propagate_many gives them with_force), from the
    trajectory's variational equation (kernels._param_kicks from a unit velocity change, no parameter
    changed) instead of a second simulation: [m per m/s]
    at each sample. Only for a plant that kick_linearisable accepts (the modes feel the actuator force alone,
    so a velocity change moves the stage's own position only). The force is taken to move linearly between
    the samples (as the kick was measured against simulations)."""
    start = np.array([[1.0, 0.0]])
    return _kicks(plant, states, force, Ts, np.zeros((1, plant.p.shape[0])), False, start)[:, 0]


def _kicks(plant: Plant, states: np.ndarray, force: np.ndarray, Ts: float, dp: np.ndarray, held: bool,
           state: np.ndarray) -> np.ndarray:
    """kernels._param_kicks over a trajectory in pieces of at most CHUNK_STEPS samples x changes, the state
    carried from piece to piece (the result the one pass's), so that a signal is answered between them."""
    v = np.ascontiguousarray(states[:, 1])
    f = np.ascontiguousarray(force, dtype=float)
    n = v.size
    out = np.zeros((n, dp.shape[0]))
    if n == 0:
        return out
    per = max(2, CHUNK_STEPS // max(dp.shape[0], 1))
    a = 0
    while True:
        if STOP.is_set():
            raise Stopped("the simulation was stopped")
        b = min(n, a + per)
        out[a:b] = _param_kicks(v[a:b], f[a:b], float(Ts), plant.p, dp, held, state)
        if b >= n:
            return out
        a = b - 1  # the next piece starts at this one's last sample


@dataclass(frozen=True)
class ParamChange:
    """A parameter's change of a plant as param_kicks follows it: the parameter vector's change per unit (dp)
    and, where the parameter moves the extra modes, the modes it moves them to by ``step``."""

    dp: np.ndarray
    modes: np.ndarray | None = None
    step: float = 0.0


def param_kick_change(plant: Plant, other: Plant, step: float, Ts: float) -> ParamChange | None:
    """How a parameter that moves ``plant`` to ``other`` by ``step`` changes it, when param_kicks can follow
    it: both position-free and kick-linearisable with the same delay, the change only in the mass, damping,
    Coulomb friction, the current limit or the force terms' coefficients (kernels.PARAM_KICK_SLOTS), or in
    the extra modes (as many, no coil lag, no fraction of a sample's delay); else None."""
    if not (kick_linearisable(plant) and kick_linearisable(other)) or plant.delay_s != other.delay_s \
            or plant.modes.shape != other.modes.shape or not step:
        return None
    with np.errstate(invalid="ignore"):
        d = np.where(other.p == plant.p, 0.0, other.p - plant.p)  # an unlimited current on both: no change
    rest = np.ones(d.size, dtype=bool)
    rest[PARAM_KICK_SLOTS] = False
    if np.any(d[rest] != 0.0) or not np.all(np.isfinite(d)):
        return None
    if np.array_equal(plant.modes, other.modes):
        if plant.modes.shape[0] and d[P_ILIM] != 0.0:  # the modes would feel the clipped force's change too
            return None
        return ParamChange(d / step)
    if plant.current_is_state or split_delay(plant, Ts)[1] != 0.0 or np.any(d != 0.0):
        return None
    return ParamChange(d / step, np.array(other.modes, dtype=float), float(step))


@functools.lru_cache(maxsize=64)
def _mode_filters(w: float, z: float, wt: float, m: float, Ts: float) -> tuple:
    """A mode's displacement as filters of the force held over an interval and of its ramp to the next
    sample: (numerator held, numerator ramp, denominator) of its exact discretisation."""
    from scipy.signal import ss2tf

    M = _part_matrices(np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]]), np.array([0.0, wt / m]), Ts)
    C, D = np.array([[1.0, 0.0]]), np.zeros((1, 1))
    out = []
    for g in (M[:, 2:3], M[:, 3:4]):
        # ss2tf's numerator is poly(A - B C) - poly(A): with B of order wt Ts^2 / m it would keep only the
        # digits of B's size; a unit B, then scaled, keeps them all
        scale = float(np.max(np.abs(g))) or 1.0
        num, den = ss2tf(M[:, :2], g / scale, C, D)
        out.append(num[0] * scale)
    return out[0], out[1], den


def _modes_displacement(modes: np.ndarray, m: float, force: np.ndarray, Ts: float, foh: bool) -> np.ndarray:
    """The extra modes' summed displacement from rest under the actuator force at the samples (held over each
    interval, or ramping to the next sample's with ``foh``), by each mode's exact discretisation (as the
    kernels advance them without a coil lag)."""
    from scipy.signal import lfilter

    out = np.zeros(force.size)
    ramp = np.append(np.diff(force), 0.0) if foh else None
    for w, z, wt in modes:
        num1, num2, den = _mode_filters(float(w), float(z), float(wt), float(m), float(Ts))
        out += lfilter(num1, den, force)
        if foh:
            out += lfilter(num2, den, ramp)
    return out


def param_kicks(plant: Plant, states: np.ndarray, force: np.ndarray, Ts: float, changes: list[ParamChange],
                intersample: str = "zoh") -> np.ndarray:
    """The measured position's response [m per unit] at each sample of a trajectory (states and actuator force
    at its samples, from propagate_many with_force; the changes' effect zero at its first sample, the extra
    modes at rest there) to each change (param_kick_change), from the
    trajectory's variational equation (kernels._param_kicks): (samples, changes), instead of a simulation per
    change. The modes feel the actuator force over the mass alone: their displacement changes as 1/m, and
    a change of the modes themselves by the difference of their responses to the trajectory's force."""
    held = intersample != "foh" and not plant.current_is_state and split_delay(plant, Ts)[1] == 0.0
    dp = np.array([c.dp for c in changes], dtype=float).reshape(len(changes), -1)
    out = _kicks(plant, states, force, Ts, dp, held, np.zeros((dp.shape[0], 2)))
    if out.shape[0] and plant.modes.shape[0]:
        f = np.ascontiguousarray(force, dtype=float)
        q = states[:, 3::2].sum(axis=1)
        out -= np.outer(q / plant.p[P_M], dp[:, P_M])
        moved = [j for j, c in enumerate(changes) if c.modes is not None]
        if moved:
            foh = intersample == "foh"
            q0 = _modes_displacement(plant.modes, plant.p[P_M], f, Ts, foh)
            for j in moved:
                c = changes[j]
                out[:, j] += (_modes_displacement(c.modes, plant.p[P_M], f, Ts, foh) - q0) / c.step
    return out


def measurement_row(plant: Plant) -> np.ndarray:
    """C of the encoder's point: x + the modal displacements, over the state [x, v, i, q1, q1', ...]."""
    c = np.zeros(plant.n_state)
    c[0] = 1.0
    c[3: 3 + 2 * plant.modes.shape[0]: 2] = 1.0  # (the encoder is on the stage: a coupled body is not seen)
    return c


def measured_point(plant: Plant, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity of the encoder's point: x + sum of modal displacements."""
    x = states[:, 0].copy()
    v = states[:, 1].copy()
    for j in range(plant.modes.shape[0]):
        x += states[:, 3 + 2 * j]
        v += states[:, 4 + 2 * j]
    return x, v


def simulate_open_loop(
    model: StageModel,
    voltage_V: np.ndarray,
    *,
    seed: int | None = 0,
    ideal: bool = False,
    intersample: str = "zoh",
    substeps: int | None = None,
) -> SimResult:
    """Drive the model open loop with a commanded voltage sequence at the rig's sample rate.

    ideal=True bypasses the instruments (no DAC quantisation or clipping, no amplifier noise,
    no encoder quantisation) — the bare plant, for tests against closed forms.
    """
    Ts = model.rig.sample_time_s
    v_cmd = np.asarray(voltage_V, dtype=float) if ideal else dac(voltage_V, model)
    u = v_cmd if ideal else v_cmd + amplifier_noise(v_cmd.size, model, seed)
    plant = compile_plant(model)
    states, force = propagate(plant, u, Ts, intersample=intersample, substeps=substeps)
    y, v = measured_point(plant, states)
    pos = y if ideal else encoder(y, model)
    t = np.arange(v_cmd.size) * Ts
    return SimResult(
        time_s=t,
        voltage_V=v_cmd,
        position_m=pos,
        true_position_m=y,
        velocity_mps=v,
        force_N=force,
        overspeed=np.abs(v) > model.rig.encoder_max_speed_m_per_s,
    )
