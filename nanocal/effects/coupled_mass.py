"""coupled_mass: a second body on a spring and a damper (an end effector, a loose payload), the encoder on
the stage:

    m x'' = F - ... + k_e (x_e - x) + c_e (x_e' - x'),    m_e x_e'' = k_e (x - x_e) + c_e (x' - x_e')

exact where ``resonance`` (a modal sum with proportional damping) cannot follow a damper between the bodies.
"""

from __future__ import annotations

import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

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


def candidates(generic: bool, ev, kit) -> list:
    """A second body in place of the model's one resonance (the modal sum's refinement: a body of its own where
    no mode was found would stand for any mode, and a modal sum's mode is the simpler reading): the mass ratio
    m_e / m, the frequency of the two bodies' mode (with the stage's spring) and the damping ratio of their
    relative motion, each by its logarithm."""

    def params_of(base, z):
        m = base.linear.mass_kg * math.exp(kit.clamp(z[0]))
        mu = math.exp(min(max(float(z[3]), -30.0), 5.0))
        f = math.exp(min(max(float(z[4]), -30.0), 30.0))
        zeta = min(math.exp(min(max(float(z[5]), -30.0), 30.0)), 5.0)
        me = mu * m
        w2 = (2 * math.pi * f) ** 2
        k = max(kit.plant_stiffness(base), 0.0) * math.exp(kit.clamp(z[2]))
        # f is a mode of the two bodies with the stage's spring (the peak the residual showed): the k_e for which
        # det([k + k_e - m w^2, -k_e], [-k_e, k_e - m_e w^2]) = 0 at w (without a spring: w^2 m_e m / (m_e + m))
        den = (m + me) * w2 - k
        ke = me * w2 * (m * w2 - k) / den if den != 0.0 else 0.0
        if not ke > 0.0:  # (no two-body mode there: the bodies' relative frequency instead)
            ke = w2 / (1.0 / me + 1.0 / m)
        mred = 1.0 / (1.0 / me + 1.0 / m)
        return {"mass_kg": me, "stiffness_N_per_m": ke, "damping_Ns_per_m": 2.0 * zeta * math.sqrt(ke * mred)}

    if ev is None:  # the candidate's structure only: in place of a nominal mode
        return [_in_place_of(kit.Effect("resonance", {"frequency_hz": 100.0, "damping_ratio": 0.02, "weight": 0.05}),
                             params_of, kit)]
    modes = [e for e in ev.model_effects if e.name == "resonance"]
    return [_in_place_of(modes[0], params_of, kit)] if len(modes) == 1 else []


def _start(model, w: float, f: float, zeta: float, kit) -> np.ndarray:
    """The two bodies whose stage receptance is the model's modal sum: its rigid mode w1^2 = k0/m0, a mode at
    f [Hz] of weight w (residues 1/m0 and w/m0). The residues sum to 1/m (so m = m0/(1 + w)); the second mode's
    residue (m_e w2^2 - k_e) / (m m_e (w2^2 - w1^2)) = w / (m (1 + w)) gives k_e/m_e = W^2 = w2^2 - (w2^2 - w1^2)
    w/(1 + w); the modes' product w1^2 w2^2 = k k_e/(m m_e) gives k = m w1^2 w2^2 / W^2, their sum
    (k + k_e)/m + k_e/m_e gives k_e = m (w1^2 + w2^2 - W^2) - k (without a spring: k = 0 and m_e = w m)."""
    k0, m0 = max(kit.plant_stiffness(model), 0.0), model.linear.mass_kg
    m = m0 / (1.0 + w)
    w1, w2 = k0 / m0, (2 * math.pi * f) ** 2
    big = w2 - (w2 - w1) * w / (1.0 + w)
    k = m * w1 * w2 / big if big > 0 else k0
    ke = m * (w1 + w2 - big) - k
    mu = ke / big / m if big > 0 and ke > 0 else w
    lk = kit.clamp(math.log(k / k0)) if k0 > 0 and k > 0 else 0.0
    return np.array([-math.log1p(w), 0.0, lk, math.log(mu), math.log(f), math.log(zeta)])


def _in_place_of(mode, params_of, kit):
    """A coupled body in place of the model's one resonance (a modal sum cannot follow a damper between two
    bodies: the end mass of chapter 6), its mode at the resonance's frequency, started from the resonance's
    damping and weight (the body's share of the mass about the modal weight)."""
    f0 = mode.params["frequency_hz"]

    def build(base, z):
        zz = np.array(z, dtype=float)
        f = math.exp(min(max(zz[4], -30.0), 30.0))
        zz[4] = math.log(min(max(f, f0 / 1.4), f0 * 1.4))
        m = base.with_effects([e for e in base.effects if e.name != "resonance"])
        return kit.with_effect(kit.lin_build(m, z[:3]), kit.Effect(SPEC.name, params_of(m, zz)))

    def starts(ev, model):
        w, zeta = mode.params["weight"], max(mode.params["damping_ratio"], 1e-4)
        m = model.with_effects([e for e in model.effects if e.name != "resonance"])
        return [_start(m, ww, f0, zeta, kit) for ww in (w, 0.5 * w, 2.0 * w)]

    def signature(ev, params):
        return (f"the resonance near {f0:.4g} Hz is a second body on a spring and a damper: the modal sum cannot "
                "follow a damper between the bodies")

    return kit.Candidate(SPEC.name, 6, build, starts, lambda b, z: params_of(b, z), kit.no_precondition, 3,
                         lambda p, ev: p["mass_kg"], "the second body's mass", 1e-6, signature,
                         replaces=("resonance",), variant="in place of the resonance")
