"""The controller of Fig. 4.5 and its closed loop with the plant simulator (chapters 4 and 5).

Per sample (1 kHz), from the encoder reading y_k:
- velocity estimate v^: backward difference (derivative) or the discrete observer of Fig. 4.12
  (trapezoidal outer integrator, one-sample delay in the error path, feedforward input F/m:
  the reference acceleration, "commanded", or the force of the DAC code that reaches the
  amplifier during the sample (the sample before's without a computation delay), "applied" -- a
  rounded code, so the observer sees the DAC's quantisation, which removes the medium observer's
  limit cycle; README "Velocity estimate");
- feedforward force (Fig. 4.9 / 5.2): none, linear m A + c V + k X (eq. 3.2) or nonlinear
  m A + c V + F_el(X) with the model's law (eq. 5.3, per direction);
- Newton block (Fig. 4.7 / 5.1): newton_gain * (k e_x + c e_v), k constant or k(y) (eq. 3.19,
  Appendix C);
- PID (Fig. 4.8): pid_unit * (kp e_x + ki int(e_x) + kd e_v), anti-windup by conditional
  integration while the output saturates;
- u = (F_ff + F_N) / (kf kd) + u_PID, clipped to the DAC's +-10 V and quantised; applied after
  `computation_delay_samples` samples.

Readings of the thesis that nanocal chooses (the thesis does not state them; see README):
- Table 4.2's gains are in an unstated unit. One unit is PID_UNIT_V_PER_M = 411.93 V/m (error
  in metres, output in volts at the amplifier input): the factor that maps the thesis's
  Ku = 1.0639 onto the ultimate gain of the P-only loop of eq. 3.3 with a ZOH and one sample of
  computation delay, 438.26 V/m. That loop's ultimate period is 22.4 ms, the thesis measured
  23 ms; without the delay it would be 20.4 ms, which is why the delay is modelled.
- The Newton block with the model's own k (129 460 N/m) as a proportional gain makes that loop
  unstable (gain margin 0.14), so the block is scaled by newton_gain (default 0.02, phase
  margin about 60 deg with the Table 4.2 PID).
- The PID's derivative term acts on the velocity error V - v^, so the velocity estimate
  (derivative or observer) feeds both the Newton block and the PID, as in section 4.1.3.
- The feedforward is evaluated at the references the command will meet (looked ahead by the
  computation delay): the references are known in advance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nanocal.errors import Failure, InputError
from nanocal.model import CONTROLLER_CHOICES, Controller, StageModel
from nanocal.sim.kernels import (
    C_DACSTEP, C_DELAY, C_EI, C_ELN, C_ELP, C_ENC, C_ENN, C_ENP, C_FFMODE, C_GAIN, C_K, C_K0, C_KD, C_KI, C_KP,
    C_L1, C_L2, C_LDEN, C_OBSF, C_LOOKAHEAD, C_LX2, C_M, C_C, C_NEWTON, C_NSTIFF, C_VEL, C_VMAX, N_C,
    _closed_loop_kernel, _observe,
)
from nanocal.sim import plant as _plant  # (its CHUNK_STEPS read at run time)
from nanocal.sim.plant import Plant, amplifier_noise, compile_plant, integration_setup, split_delay

__all__ = ["OBSERVER_GAINS", "VELOCITY_MODES", "OBSERVER_FORCES", "FEEDFORWARD_MODES", "NEWTON_STIFFNESS",
           "ZN_RULES", "zn_gains", "References", "step_references", "references_from_position", "observe",
           "ClosedLoopResult", "controller_vector", "simulate_closed_loop", "require_stable", "require_held_command",
           "ultimate_by_simulation", "ultimate_by_margin"]

# Table 4.3 (L1, L2)
OBSERVER_GAINS = {"low": (0.01125, 0.10), "medium": (0.024726, 0.1715728), "high": (0.035, 0.3)}
VELOCITY_MODES = ("derivative", "observer-low", "observer-medium", "observer-high")
#: the observer's force input (the kernel's C_OBSF): the feedforward's (the thesis) or the DAC's
OBSERVER_FORCES = CONTROLLER_CHOICES["observer_force"]
FEEDFORWARD_MODES = ("none", "linear", "nonlinear")
NEWTON_STIFFNESS = ("constant", "position")

# Ziegler-Nichols rules of Table 4.1: (Kp/Ku, Ti/Tu, Td/Tu)
ZN_RULES = {
    "pi": (0.45, 1 / 1.2, 0.0),
    "classic": (0.6, 0.5, 0.125),
    "pessen": (0.7, 0.4, 0.15),
    "no-overshoot": (0.2, 0.5, 1 / 3),
}


def zn_gains(ku: float, tu_s: float, rule: str) -> tuple[float, float, float]:
    """(kp, ki, kd) of the parallel PID from Ku and Tu by a rule of Table 4.1 (ki = kp/Ti, kd = kp Td)."""
    if rule not in ZN_RULES:
        raise InputError(f"rule must be one of {', '.join(ZN_RULES)}, got {rule!r}", parameter="rule")
    a, ti, td = ZN_RULES[rule]
    kp = a * ku
    return kp, kp / (ti * tu_s), kp * td * tu_s


# ---- references ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class References:
    """The references of a closed-loop run: position [m], velocity [m/s], acceleration [m/s^2] against time [s]."""

    time_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray


def step_references(target_m: float, rise_s: float, duration_s: float, fs_Hz: float, start_s: float = 0.05,
                    rate_limit_mps: float | None = None) -> References:
    """An s-curve step (eq. 4.1) from 0 to target, held to `duration_s`; derivatives as Fig. 4.4."""
    from nanocal import signals

    if not math.isfinite(duration_s) or duration_s <= 0:
        raise InputError(f"duration_s must be > 0 s, got {duration_s:g}", parameter="duration_s")
    if not math.isfinite(target_m) or target_m == 0:
        raise InputError(f"target_m must be a non-zero distance in metres, got {target_m:g}", parameter="target_m")
    if duration_s < start_s + rise_s:
        raise InputError(f"duration_s {duration_s:g} s is shorter than the start delay plus the rise "
                         f"({start_s + rise_s:g} s)", parameter="duration_s")
    hold = round((duration_s - start_s - rise_s) * fs_Hz) / fs_Hz
    sc = signals.s_curve(target_m, rise_s, fs_Hz, start_s=start_s, hold_s=hold)
    x = sc.position_m
    if rate_limit_mps is not None:
        x = signals.rate_limit(x, rate_limit_mps, fs_Hz)
    return references_from_position(x, fs_Hz)


def references_from_position(x: np.ndarray, fs_Hz: float) -> References:
    """Velocity and acceleration references by backward differences, last samples zeroed (Fig. 4.4)."""
    T = 1.0 / fs_Hz
    x = np.asarray(x, dtype=float)
    v = np.zeros_like(x)
    a = np.zeros_like(x)
    v[1:] = np.diff(x) / T
    v[-1] = 0.0
    a[1:] = np.diff(v) / T
    a[-2:] = 0.0
    return References(np.arange(x.size) * T, x, v, a)


# ---- closed-loop kernel -------------------------------------------------------------------------

def observe(position_m: np.ndarray, gains: str = "medium", fs_Hz: float = 1000.0,
            acceleration_mps2: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run the observer of Fig. 4.12 over a position record: (x^ [m], v^ [m/s]) per sample.

    x^[k] is the estimate held at sample k (computed from samples up to k-1).
    """
    L1, L2 = OBSERVER_GAINS[gains]
    y = np.ascontiguousarray(position_m, dtype=float)
    a = np.zeros_like(y) if acceleration_mps2 is None else np.ascontiguousarray(acceleration_mps2, dtype=float)
    return _observe(y, a, L1, L2, 1.0 / fs_Hz)


# ---- public API ---------------------------------------------------------------------------------


@dataclass
class ClosedLoopResult:
    """A simulated closed-loop run (Fig. 4.5): the reference, the encoder and true positions [m],
    the command voltages [V], velocities [m/s] and the controller's signals against time [s];
    ``to_columns()`` gives a closed-loop record's columns."""

    time_s: np.ndarray
    reference_m: np.ndarray
    position_m: np.ndarray  # encoder
    voltage_V: np.ndarray  # the command at the amplifier input during each sample (CONTRACT's voltage_V)
    command_V: np.ndarray  # the command as computed at each sample (reaches the amplifier d samples later)
    true_position_m: np.ndarray
    velocity_mps: np.ndarray  # true
    velocity_estimate_mps: np.ndarray
    force_N: np.ndarray
    unstable_at: int  # sample where the loop diverged, -1 if stable

    def to_columns(self) -> dict[str, np.ndarray]:
        return {
            "time_s": self.time_s,
            "reference_m": self.reference_m,
            "position_m": self.position_m,
            "voltage_V": self.voltage_V,
            "velocity_mps": self.velocity_mps,
            "velocity_estimate_mps": self.velocity_estimate_mps,
            "force_N": self.force_N,
        }


def controller_vector(model: StageModel, ctrl: Controller, law=None) -> np.ndarray:
    """Numbers of the controller for the kernel; `model` is what the controller believes."""
    lin, fx = model.linear, model.flexure
    law = model.force_law if law is None else law
    c = np.zeros(N_C)
    c[C_M], c[C_C], c[C_K], c[C_GAIN] = lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m, lin.gain_N_per_V
    c[C_FFMODE] = FEEDFORWARD_MODES.index(ctrl.feedforward)
    c[C_NEWTON] = ctrl.newton_gain
    c[C_NSTIFF] = NEWTON_STIFFNESS.index(ctrl.newton_stiffness)
    u = ctrl.pid_unit_V_per_m
    c[C_KP], c[C_KI], c[C_KD] = ctrl.kp * u, ctrl.ki * u, ctrl.kd * u
    if ctrl.velocity == "derivative":
        c[C_VEL] = 0.0
    else:
        c[C_VEL] = 1.0
        c[C_L1], c[C_L2] = OBSERVER_GAINS[ctrl.velocity.split("-", 1)[1]]
        c[C_OBSF] = OBSERVER_FORCES.index(ctrl.observer_force)
    c[C_VMAX] = model.rig.dac_range_V
    c[C_DACSTEP] = model.rig.dac_step_V
    c[C_ENC] = model.rig.encoder_resolution_m
    c[C_K0] = fx.k_cbpm_N_per_m + fx.k_xyz_N_per_m
    c[C_ELP], c[C_ENP] = law.positive.errorL_N_per_m, law.positive.errorN
    c[C_ELN], c[C_ENN] = law.negative.errorL_N_per_m, law.negative.errorN
    c[C_EI], c[C_LDEN], c[C_LX2] = fx.EI_Nm2, fx.cubic_denominator_m5, fx.cubic_x2_coefficient_m3
    c[C_DELAY] = ctrl.computation_delay_samples
    c[C_LOOKAHEAD] = ctrl.computation_delay_samples
    return c


def simulate_closed_loop(
    plant_model: StageModel,
    refs: References,
    *,
    controller_model: StageModel | None = None,
    controller: Controller | None = None,
    law=None,
    seed: int | None = 0,
    ideal: bool = False,
    cross_coupling: tuple[float, float] | None = None,
) -> ClosedLoopResult:
    """Run the controller of Fig. 4.5 against the simulated rig `plant_model`.

    controller_model: what the controller believes (its m, c, k, law); default the plant's model.
    controller: gains and modes; default controller_model.controller.
    law: override of the force law used by the feedforward and Newton block (e.g. THEORETICAL_LAW).
    ideal: no amplifier noise, no DAC or encoder quantisation.
    cross_coupling: (y [m], scale): a second axis held at y adds scale * eq. 7.5 to the x force.
    """
    from nanocal.signals import check_samples

    check_samples(refs.position_m.size, f"the closed-loop run at {plant_model.rig.sample_rate_Hz:g} Hz", "model")
    cm = plant_model if controller_model is None else controller_model
    ctrl = cm.controller if controller is None else controller
    c = controller_vector(cm, ctrl, law)
    if ideal:
        c[C_DACSTEP] = 0.0
        c[C_ENC] = 0.0
    Ts = plant_model.rig.sample_time_s
    plant: Plant = compile_plant(plant_model, cross_coupling=cross_coupling)
    N = refs.position_m.size
    noise = np.zeros(N) if ideal else amplifier_noise(N, plant_model, seed)
    nd, frac = split_delay(plant, Ts)
    # the DAC's range bounds the command (noise margin added): the exact path only where the
    # amplifier's current limit cannot be reached
    u_max = plant_model.rig.dac_range_V + 6 * plant_model.rig.amplifier_noise_V_rms
    ig = integration_setup(plant, Ts, frac, u_max)
    y, xt, vt, vh, u, f, unstable = _run_closed_loop(refs, noise, c, Ts, plant, ig, nd, frac)
    d = ctrl.computation_delay_samples
    at_amp = np.concatenate([np.zeros(d), u[: u.size - d]]) if d else u.copy()
    return ClosedLoopResult(refs.time_s, refs.position_m, y, at_amp, u, xt, vt, vh, f, int(unstable))


def _run_closed_loop(refs: References, noise: np.ndarray, c: np.ndarray, Ts: float, plant: Plant, ig, nd: int,
                     frac: float):
    """The closed-loop kernel over the whole run, in pieces of at most CHUNK_STEPS sub-steps (the loop's
    state is carried from piece to piece in its arrays): a signal is answered between pieces."""
    X, V, A = (np.ascontiguousarray(a, dtype=float) for a in (refs.position_m, refs.velocity_mps,
                                                             refs.acceleration_mps2))
    N = X.size
    nm = max(ig.stage_modes.shape[0], ig.mode_mats.shape[1])
    s, obs, carry = np.zeros(3 + 2 * nm), np.zeros(3), np.zeros(2)
    outs = [np.empty(N) for _ in range(6)]  # y, x true, v true, v estimate, command, force
    u_amp, u_cmd = np.zeros(N), np.zeros(N)
    per = max(1, _plant.CHUNK_STEPS // max(int(ig.substeps), 1))
    unstable, a = -1, 0
    while a < N and unstable < 0:
        if _plant.STOP.is_set():
            raise _plant.Stopped("the simulation was stopped")
        b = min(N, a + per)
        unstable = _closed_loop_kernel(X, V, A, noise, c, Ts, plant.p, ig.stage_modes, ig.exact, ig.mats,
                                       ig.substeps, nd, frac, ig.mode_mats, a, b, s, obs, carry, *outs, u_amp, u_cmd)
        a = b
    return (*outs, unstable)


def require_stable(res: ClosedLoopResult, what: str = "the closed loop") -> None:
    """Raise Failure when the loop diverged or keeps oscillating at the end."""
    if res.unstable_at >= 0:
        raise Failure(
            f"{what} is unstable: the position left ±10 mm at t = {res.time_s[res.unstable_at]:.3f} s "
            "(check the PID gains, the Newton gain and the velocity estimate)"
        )
    n = res.time_s.size
    tail = res.true_position_m[int(0.8 * n):] - res.reference_m[int(0.8 * n):]
    head = res.true_position_m[int(0.6 * n): int(0.8 * n)] - res.reference_m[int(0.6 * n): int(0.8 * n)]
    if tail.size > 20 and np.std(tail) > 2 * np.std(head) + 1e-6:
        raise Failure(f"{what} is unstable: its oscillation grows towards the end of the record")


def require_held_command(res: ClosedLoopResult, dac_range_V: float, what: str = "the closed loop") -> None:
    """Raise Failure when a step's loop ran away instead of holding its target: over the record's last fifth the
    command sits at the DAC's limit most of the time, or the position stays off the target, on average, by more
    than the step itself and by more than its scatter (the stage ends farther from the target than
    it started, not a step smaller than the noise). An integral that winds up or gains
    far too large do this without leaving ±10 mm (require_stable); a target that needs more than the DAC can
    give is refused before the run."""
    v = np.asarray(res.voltage_V, dtype=float)
    i0 = int(0.8 * v.size)
    tail = v[i0:]
    if tail.size < 10:
        return
    err = res.true_position_m[i0:] - res.reference_m[i0:]
    step_m = float(np.max(np.abs(res.reference_m - res.reference_m[0])))
    off = float(np.mean(np.abs(err)))
    bias = abs(float(np.mean(err)))  # an offset that stays, not the noise of a step smaller than the noise
    at_limit = float(np.mean(np.abs(tail) >= 0.999 * dac_range_V)) if dac_range_V > 0 else 0.0
    if at_limit > 0.5 or (step_m > 0 and off > step_m and bias > float(np.std(err))):
        where = (f"its command sits at the DAC's ±{dac_range_V:g} V limit over {100 * at_limit:.0f} % of the record's "
                 "last fifth" if at_limit > 0.5 else
                 f"over the record's last fifth the position is {off * 1e3:.3g} mm from the target on average, more "
                 f"than the step of {step_m * 1e3:.3g} mm itself")
        raise Failure(f"{what} ran away instead of holding its target: {where}; check the PID gains (an integral "
                      "gain far too large winds up)")


# ---- Ziegler-Nichols: the ultimate gain and period ----------------------------------------------


def _p_only(model: StageModel, kp_V_per_m: float) -> Controller:
    import dataclasses

    c = model.controller
    return dataclasses.replace(c, kp=kp_V_per_m / c.pid_unit_V_per_m, ki=0.0, kd=0.0, newton_gain=0.0,
                               feedforward="none", velocity="derivative")


def _zn_plant(model: StageModel) -> StageModel:
    """The linear model of eq. 3.3 with the model's rig (the thesis tuned on the linear model)."""
    return model.replace(spring="linear", effects=())


def _oscillation(model: StageModel, K: float, seconds: float = 3.0):
    from nanocal.signals import check_samples

    plant = _zn_plant(model)
    fs = model.rig.sample_rate_Hz
    check_samples(seconds * fs, f"the Ziegler-Nichols search ({seconds:g} s at the rig's sample_rate_Hz = {fs:g} Hz)",
                  "model")
    n = int(seconds * fs)
    X = np.full(n, 1e-6)
    refs = References(np.arange(n) / fs, X, np.zeros(n), np.zeros(n))
    res = simulate_closed_loop(plant, refs, controller=_p_only(model, K), ideal=True)
    lin = model.linear
    g = K * lin.gain_N_per_V
    den = lin.stiffness_N_per_m + g  # (a drive without a spring under no gain: no force, no steady state)
    x_ss = g * 1e-6 / den if den > 0 else 0.0
    dev = res.true_position_m - x_ss
    return res.time_s, dev


def _growth(model: StageModel, K: float) -> float:
    t, dev = _oscillation(model, K)
    if not np.all(np.isfinite(dev)) or np.max(np.abs(dev)) > 1e-4:
        return 1.0  # diverged (or grew until the DAC's range clipped it: 100 times the 1 um step)
    n = t.size
    a = np.max(np.abs(dev[n // 3: 2 * n // 3]))
    b = np.max(np.abs(dev[2 * n // 3:]))
    return float(np.log(b / a)) if a > 0 and b > 0 else (1.0 if b > 0 else -1.0)


def ultimate_by_simulation(model: StageModel) -> tuple[float, float]:
    """(Ku [V/m], Tu [s]) of the P-only loop on the linear model, by simulation and bisection.

    The gain is raised until a small step's oscillation neither decays nor grows (the
    Ziegler-Nichols experiment of section 4.1.1); Tu is the period of that oscillation.
    """
    lin = model.linear
    # start: the static stiffness in V/m; without a spring (a drive), the gain that puts the loop's natural
    # frequency at a hundredth of the sample rate (the doubling below finds the rest)
    w = 2 * np.pi * model.rig.sample_rate_Hz / 100.0
    lo, hi = 0.0, (lin.stiffness_N_per_m if lin.stiffness_N_per_m > 0 else lin.mass_kg * w * w) / lin.gain_N_per_V
    while _growth(model, hi) < 0:
        lo, hi = hi, 2 * hi
        if hi > 1e9:
            raise Failure("tune-pid: the P-only loop never became unstable; no ultimate gain")
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if _growth(model, mid) < 0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-7 * hi:
            break
    ku = 0.5 * (lo + hi)
    t, dev = _oscillation(model, ku)
    half = dev[t.size // 3:]
    s = np.signbit(half)
    idx = np.nonzero(s[1:] != s[:-1])[0]
    # interpolate the zero crossings; the period is twice the mean spacing
    tz = [t[t.size // 3 + i] + (t[1] - t[0]) * half[i] / (half[i] - half[i + 1]) for i in idx]
    tu = 2.0 * float(np.mean(np.diff(tz)))
    return float(ku), tu


def ultimate_by_margin(model: StageModel) -> tuple[float, float]:
    """(Ku [V/m], Tu [s]) from the gain margin of the discrete loop: ZOH plant (eq. 3.3) and the
    computation delay, via python-control."""
    import warnings

    import control

    T = model.rig.sample_time_s
    G = control.c2d(model.to_tf(), T, "zoh")
    z = control.tf([1, 0], [1], T)
    L = G * (1 / z) ** model.controller.computation_delay_samples
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, _pm, wcg, _wcp = control.margin(L)
    if not np.isfinite(gm) or not np.isfinite(wcg) or wcg <= 0:
        raise Failure("tune-pid: the discrete loop has no finite gain margin")
    return float(gm), float(2 * np.pi / wcg)
