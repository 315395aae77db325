"""coupled_mass: a second body on a spring and a damper (an end effector, a loose payload), the encoder on
the stage:

    m x'' = F - ... + k_e (x_e - x) + c_e (x_e' - x'),    m_e x_e'' = k_e (x - x_e) + c_e (x' - x_e')

exact where ``resonance`` (a modal sum with proportional damping) cannot follow a damper between the bodies.
"""

from __future__ import annotations

import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates", "mode_frequency_hz"]

SPEC = EffectSpec(
    "coupled_mass",
    "a second body of mass m_e on a spring k_e and a damper c_e to the stage (its states: the body's offset "
    "from the stage and its rate); the encoder is on the stage",
    (
        ParamSpec("mass_kg", "m_e, the second body's mass [kg; the model's mass unit on a generic system]", 0.0, 1e6),
        ParamSpec("stiffness_N_per_m", "k_e, the spring between the bodies [N/m]", 0.0, 1e15),
        ParamSpec("damping_Ns_per_m", "c_e, the damper between the bodies [N s/m]", 0.0, 1e12, lower_inclusive=True),
    ),
    linear=True,
    meaning="a second body the model lacks, on a spring and a damper to the stage: an end effector, a loose "
            "payload or a part of the base frame (chapter 6's extra resonances)",
)
ORDER = 11


def compile(plant, params: dict) -> None:
    plant.set("body_mass_kg", params["mass_kg"])
    plant.set("body_stiffness_N_per_m", params["stiffness_N_per_m"])
    plant.set("body_damping_Ns_per_m", params["damping_Ns_per_m"])


def mode_frequency_hz(params: dict, stage_mass_kg: float) -> float:
    """The frequency of the bodies' relative mode with the stage free, sqrt(k_e (1/m_e + 1/m)) / 2 pi [Hz]."""
    return math.sqrt(params["stiffness_N_per_m"] * (1.0 / params["mass_kg"] + 1.0 / stage_mass_kg)) / (2 * math.pi)


def candidates(generic: bool, ev, kit) -> list:
    """The mass ratio m_e / m, the relative mode's frequency and its damping ratio, each by its logarithm;
    seeded by the residual's spectral peaks (as resonance is)."""
    peaks = list(ev.residual_peaks_Hz) if ev is not None else []

    def params_of(base, z):
        m = base.linear.mass_kg * math.exp(kit.clamp(z[0]))
        mu = math.exp(min(float(z[3]), 5.0))
        f = math.exp(min(float(z[4]), 30.0))
        zeta = min(math.exp(min(float(z[5]), 30.0)), 5.0)
        me = mu * m
        w2 = (2 * math.pi * f) ** 2
        ke = w2 / (1.0 / me + 1.0 / m)
        mred = 1.0 / (1.0 / me + 1.0 / m)
        return {"mass_kg": me, "stiffness_N_per_m": ke, "damping_Ns_per_m": 2.0 * zeta * math.sqrt(ke * mred)}

    def build(base, z):
        zz = np.array(z, dtype=float)
        if peaks:  # the mode stays by the residual peak that pointed to it (within a factor 1.4)
            f = math.exp(min(zz[4], 30.0))
            near = min(peaks, key=lambda pk: abs(math.log(f / pk)))
            zz[4] = math.log(min(max(f, near / 1.4), near * 1.4))
        return kit.with_effect(kit.lin_build(base, z[:3]), kit.Effect(SPEC.name, params_of(base, zz)))

    def starts(ev, m):
        return [np.array([0.0, 0.0, 0.0, math.log(mu), math.log(f), math.log(0.03)])
                for f in ev.residual_peaks_Hz[:2] for mu in (0.03, 0.15)]

    def precondition(ev, m):
        if not ev.residual_peaks_Hz:
            return "no peak stands out in the residual spectrum within the excited band"
        if any(e.name == SPEC.name for e in m.effects):
            return "the model holds a coupled body already"
        return None

    def signature(ev, params):
        return "a peak in the residual spectrum: a second body's mode against the stage"

    return [kit.Candidate(SPEC.name, 6, build, starts, params_of, precondition, 3,
                          lambda p, ev: p["mass_kg"], "the second body's mass", 1e-6, signature)]
