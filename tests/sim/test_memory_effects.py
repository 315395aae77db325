"""The simulator's effects of revision 4 against independent numbers: each written out here as its ODE
(CONTRACT revision 4's equations) and integrated by scipy's DOP853 sample by sample with the input held,
against nanocal's kernels; Stribeck friction's stick and breakaway against its static level."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nanocal.model import Effect, default_model
from nanocal.sim.plant import compile_plant, simulate_open_loop

T = 1e-3
M, C, K = 2.05, 31.0, 141000.0


def stage(k=K, m=M, c=C):
    return default_model().replace(spring="linear", effects=()).with_linear(mass_kg=m, damping_Ns_per_m=c) \
        .with_stiffness(k)


def held_input(n=600, seed=1, scale=0.5, hold=20):
    rng = np.random.default_rng(seed)
    return np.repeat(rng.normal(0.0, scale, n // hold + 1), hold)[:n]


def reference(rhs, n_state, u):
    """The position at the samples of the ODE rhs(s, u) from rest, the input held over each sample."""
    s = np.zeros(n_state)
    out = [0.0]
    for k in range(u.size - 1):
        sol = solve_ivp(lambda t, y: rhs(y, u[k]), (0.0, T), s, rtol=1e-10, atol=1e-15, method="DOP853")
        s = sol.y[:, -1]
        out.append(s[0])
    return np.array(out)


def rel_error(model, rhs, n_state, u):
    y = simulate_open_loop(model, u, ideal=True).position_m
    r = reference(rhs, n_state, u)
    return float(np.max(np.abs(y - r)) / np.max(np.abs(r)))


def test_force_constant_variation_follows_kf_of_x():
    a1, a2 = -180.0, -3.5e5
    model = stage().with_effects([Effect("force_constant_variation", {"slope_per_m": a1, "curvature_per_m2": a2})])
    G = model.linear.gain_N_per_V
    u = held_input()
    err = rel_error(model, lambda s, v: [s[1], (G * v * (1 + a1 * s[0] + a2 * s[0] ** 2) - C * s[1] - K * s[0]) / M], 2, u)
    assert err < 1e-5
    # and it is felt: at the largest excursion the force constant is several per cent off
    plain = simulate_open_loop(stage(), u, ideal=True).position_m
    assert np.max(np.abs(simulate_open_loop(model, u, ideal=True).position_m - plain)) > 1e-3 * np.max(np.abs(plain))


@pytest.mark.parametrize("gamma,delta", [(0.7, 0.3), (0.8, -1.1), (0.9, -0.2)])
def test_hysteresis_is_the_bouc_wen_state(gamma, delta):
    """m x'' = F - c x' - k x - z, z' = alpha x' - beta (gamma |x'| z + delta x' |z|), gamma and delta of
    either sign (the Bouc-Wen benchmark's 0.8 and -1.1 among them)."""
    alpha, beta, k_el = 40000.0, 11428.57, 101000.0
    model = stage(k_el).with_effects([Effect("hysteresis", {"alpha_N_per_m": alpha, "beta_per_m": beta,
                                                             "gamma": gamma, "delta": delta})])
    assert compile_plant(model).n_state == 4 and not compile_plant(model).linear
    G = model.linear.gain_N_per_V

    def rhs(s, v):
        return [s[1], (G * v - C * s[1] - k_el * s[0] - s[2]) / M,
                alpha * s[1] - beta * (gamma * abs(s[1]) * s[2] + delta * s[1] * abs(s[2]))]

    assert rel_error(model, rhs, 3, held_input()) < 2e-5


def test_coupled_mass_is_the_two_body_system():
    """m x'' = F - c x' - k x + k_e (x_e - x) + c_e (x_e' - x'), m_e x_e'' = k_e (x - x_e) + c_e (x' - x_e'),
    the encoder on the stage; a linear plant (exact path)."""
    me, ke, ce = 0.22, 0.22 * (2 * math.pi * 125.0) ** 2, 3.0
    model = stage().with_effects([Effect("coupled_mass", {"mass_kg": me, "stiffness_N_per_m": ke,
                                                           "damping_Ns_per_m": ce})])
    assert compile_plant(model).linear
    G = model.linear.gain_N_per_V

    def rhs(s, v):
        return [s[1], (G * v - C * s[1] - K * s[0] + ke * (s[2] - s[0]) + ce * (s[3] - s[1])) / M,
                s[3], (ke * (s[0] - s[2]) + ce * (s[1] - s[3])) / me]

    assert rel_error(model, rhs, 4, held_input()) < 1e-8
    # the RK4 path (a nonlinear element beside it) gives the same motion
    rk4 = model.with_effects(list(model.effects) + [Effect("force_term", {"term": "v^3", "coefficient": 1e-12})])
    u = held_input()
    y0, y1 = (simulate_open_loop(m, u, ideal=True).position_m for m in (model, rk4))
    assert np.max(np.abs(y0 - y1)) < 1e-6 * np.max(np.abs(y0))


DRIVE_M, DRIVE_C = 24.0, 60.0
FC, FS, VS = 5.0, 8.5, 0.012


def drive():
    return stage(0.0, DRIVE_M, DRIVE_C).with_effects([Effect("stribeck_friction", {
        "coulomb_force_N": FC, "static_force_N": FS, "stribeck_velocity_m_per_s": VS})])


def test_stribeck_friction_while_sliding():
    """A drive pushed one way by a force that dips towards the Coulomb level (so it slides slowly, where the
    friction rises towards Fs) but never reverses: (Fc + (Fs - Fc) exp(-(v/vs)^2)) against the motion."""
    model = drive()
    G = model.linear.gain_N_per_V
    t = np.arange(1500) * T
    u = (9.0 + 3.5 * np.sin(2 * np.pi * 2.0 * t)) / G

    def rhs(s, v):
        return [s[1], (G * v - DRIVE_C * s[1] - (FC + (FS - FC) * math.exp(-(s[1] / VS) ** 2))) / DRIVE_M]

    sim = simulate_open_loop(model, u, ideal=True)
    assert np.min(sim.velocity_mps[1:]) > 0.0 and np.min(sim.velocity_mps[300:]) < 3 * VS  # (the Stribeck region)
    assert rel_error(model, rhs, 2, u) < 1e-6


@pytest.mark.parametrize("force,moves", [(0.5 * (FC + FS), False), (FS + 0.3, True)])
def test_stribeck_friction_holds_up_to_the_static_level(force, moves):
    """At rest the stage is held up to Fs, not Fc: a force between them leaves it at rest; above Fs it breaks
    away."""
    model = drive()
    u = np.full(300, force / model.linear.gain_N_per_V)
    x = simulate_open_loop(model, u, ideal=True).position_m
    assert bool(np.max(np.abs(x)) > 1e-6) is moves


def test_a_coupled_bodys_mode_counts_as_an_extra_mode():
    """The coupled body's mode is an extra mode where resonance frequencies are reported: the two-body system's
    undamped mode beyond the stage's own, against scipy's generalised eigenvalues of (K, M)."""
    from scipy.linalg import eigh

    m, me, k, ke = 1.83, 0.22, 141000.0, 131244.87
    model = stage(k, m).with_effects([Effect("coupled_mass", {"mass_kg": me, "stiffness_N_per_m": ke,
                                                               "damping_Ns_per_m": 6.68})])
    w2 = eigh(np.array([[k + ke, -ke], [-ke, ke]]), np.diag([m, me]), eigvals_only=True)
    assert compile_plant(model).extra_mode_frequencies_hz == pytest.approx([math.sqrt(w2[1]) / (2 * math.pi)], rel=1e-9)


@pytest.mark.parametrize("g,h", [(600.0, 400.0), (800.0, -1100.0), (900.0, -200.0)])
def test_the_bouc_wen_path_is_the_ode_along_the_path(g, h):
    """The diagnosis's equation-error path (kernels.bouc_wen_path, exact per sample) against scipy integrating
    z' = x' - (g |x'| z + h x' |z|) in time along a smooth path through the samples."""
    from scipy.interpolate import CubicSpline

    from nanocal.sim.kernels import bouc_wen_path

    t = np.linspace(0.0, 4.0, 4001)
    x = 1e-3 * np.sin(2 * np.pi * t) * (1 + 0.5 * np.sin(3.1 * t))
    cs = CubicSpline(t, x)
    sol = solve_ivp(lambda tt, z: [cs(tt, 1) - (g * abs(cs(tt, 1)) * z[0] + h * cs(tt, 1) * abs(z[0]))], (0.0, 4.0),
                    [0.0], t_eval=t, rtol=1e-10, atol=1e-14, max_step=1e-3)
    z = bouc_wen_path(x, g, h)
    assert np.max(np.abs(z - sol.y[0])) < 1e-5 * np.max(np.abs(sol.y[0]))
