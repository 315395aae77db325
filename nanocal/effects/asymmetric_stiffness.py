"""asymmetric_stiffness: the linear spring differs by direction (chapter 5's asymmetric force law:
errorL per direction)."""

from __future__ import annotations

import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "asymmetric_stiffness",
    "the linear spring differs by direction: k+ for x > 0, k- for x < 0",
    (
        ParamSpec("stiffness_positive_N_per_m", "stiffness for x > 0 [N/m]", 0.0, 1e12),
        ParamSpec("stiffness_negative_N_per_m", "stiffness for x < 0 [N/m]", 0.0, 1e12),
    ),
    meaning="a spring stiffer on one side than the other: beams of unequal thickness, a preload, a "
            "misaligned flexure (chapter 5's errorL per direction)",
)
ORDER = 70
COMPILE_RANK = 1  # it replaces the stiffness


def compile(plant, params: dict) -> None:
    plant.set("stiffness_positive_N_per_m", params["stiffness_positive_N_per_m"])
    plant.set("stiffness_negative_N_per_m", params["stiffness_negative_N_per_m"])


def candidates(generic: bool, ev, kit) -> list:
    """k+ and k- by their logarithms relative to the model's k; m and c refit, k replaced."""

    def build(base, z):
        k = kit.plant_stiffness(base)
        m = kit.lin_build(base, np.array([z[0], z[1], 0.0]))
        return kit.with_effect(m, kit.Effect(SPEC.name, {"stiffness_positive_N_per_m": k * math.exp(kit.clamp(z[2])),
                                                         "stiffness_negative_N_per_m": k * math.exp(kit.clamp(z[3]))}))

    def starts(ev, m):
        k = kit.plant_stiffness(m)
        x = ev.x
        pos, neg = x > 0, x < 0
        # the residual force's slope on either side added to the model's k
        kp = ev.k_small + kit.regression(ev, x[pos], pos) if pos.sum() > 10 else None
        kn = ev.k_small + kit.regression(ev, x[neg], neg) if neg.sum() > 10 else None
        kp, kn = kp or k, kn or k
        return [np.array([0, 0, math.log(max(kp, 1e-9) / k), math.log(max(kn, 1e-9) / k)]), np.zeros(4)]

    def precondition(ev, m):
        if kit.plant_stiffness(m) <= 0:
            return "cannot decide on asymmetric stiffness: the model has no spring (k = 0)"
        if ev.frac_positive < 0.1 or ev.frac_positive > 0.9:
            return "cannot decide on asymmetric stiffness: the record hardly moves in one of the directions"
        return None

    def restart(orig, current):
        k0 = kit.plant_stiffness(orig)
        e = current.effect(SPEC.name)
        return np.array([math.log(e.params["stiffness_positive_N_per_m"] / k0),
                         math.log(e.params["stiffness_negative_N_per_m"] / k0)])

    return [kit.Candidate(SPEC.name, 4, build, starts, lambda b, z: dict(build(b, z).effects[-1].params),
                          precondition, 2, lambda p, ev: abs(p["stiffness_positive_N_per_m"] - p["stiffness_negative_N_per_m"]),
                          "k+ - k-", state_force=True,
                          signature=lambda ev, params: "the residual force against position has different slopes "
                                                       "for x > 0 and x < 0",
                          restart=restart)]
