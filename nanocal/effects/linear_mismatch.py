"""linear_mismatch: the structure is right but the true m, c and k differ from the model's linear part.

The simplest explanation of a gap (nothing added, m, c and k re-fitted), tested first.
"""

from __future__ import annotations

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "linear_mismatch",
    "the structure is right but the true m, c, k differ from the model's linear part",
    (
        ParamSpec("mass_kg", "true mass [kg]", 0.0, 1e6),
        ParamSpec("damping_Ns_per_m", "true viscous damping [N s/m]", 0.0, 1e9, lower_inclusive=True),
        ParamSpec("stiffness_N_per_m", "true stiffness [N/m]", 0.0, 1e12, lower_inclusive=True),
    ),
    meaning="the model's mass, damping or stiffness is off (a changed payload, a recalibrated amplifier, "
            "a different flexure)",
)
ORDER = 0
COMPILE_RANK = 0  # it sets the linear part; an asymmetric spring replaces its stiffness afterwards


def compile(plant, params: dict) -> None:
    """The true m, c, k replace the linear part's (the law's errorN stays)."""
    plant.set("mass_kg", params["mass_kg"])
    plant.set("damping_Ns_per_m", params["damping_Ns_per_m"])
    plant.set("stiffness_positive_N_per_m", params["stiffness_N_per_m"])
    plant.set("stiffness_negative_N_per_m", params["stiffness_N_per_m"])


def candidates(generic: bool, ev, kit) -> list:
    """m, c and k scaled by exp(z): z = 0 is the current model."""
    return [kit.Candidate(
        SPEC.name, 3, lambda base, z: kit.lin_build(base, z[:3]), lambda ev, m: [np.zeros(3)], kit.lin_report,
        kit.no_precondition,
        signature=lambda ev, params: "a broadband residual that re-fitting m, c and k removes",
        read_back=lambda model: {"mass_kg": model.linear.mass_kg, "damping_Ns_per_m": model.linear.damping_Ns_per_m,
                                 "stiffness_N_per_m": kit.plant_stiffness(model)})]
