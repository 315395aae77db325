"""cubic_stiffness: the flexure hardens, by eq. 5.3's cubic term (errorN) on the rig's models, by a
Duffing term k3 x^3 on any other system."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates", "force_shape"]

SPEC = EffectSpec(
    "cubic_stiffness",
    "flexure hardening: the CBPM law's cubic term errorN*E*I*x^3/(L^5/d + L^3 x^2/700) "
    "(eq. 5.3) added to the spring force in both directions; on any other system the Duffing "
    "term cubic_coefficient*x^3",
    (ParamSpec("errorN", "cubic-term factor of eq. 5.3 (dimensionless; theory 2.88)", 0.0, 1e3),),
    (ParamSpec("cubic_coefficient", "Duffing coefficient k3 of the spring force k3*x^3 [N/m^3; N per "
               "(record unit)^3 on a generic record]; negative for a softening spring", -1e30, 1e30),),
    meaning="a spring whose stiffness grows (or falls) with the square of the excursion: the flexure's "
            "beams stretching at large deflection (eq. 5.3), or a Duffing spring",
)
ORDER = 60

LINEAR_RANGE_M = 0.2e-3  # section 3.1: within this the cubic term of eq. 5.3 is negligible
MAX_ERROR_N = 100.0  # the range of errorN: 35 times the theory's 2.88
MAX_DUFFING = 100.0  # ... on other systems: k3 up to 100 times what doubles the stiffness at the rms position


def compile(plant, params: dict) -> None:
    if "errorN" in params:  # eq. 5.3's cubic term, in both directions
        plant.add("errorN_positive", params["errorN"])
        plant.add("errorN_negative", params["errorN"])
    else:  # a Duffing term k3 x^3
        plant.set("cubic_coefficient", params["cubic_coefficient"])


def force_shape(params: dict):
    """k3 x^3 is a force linear in k3; eq. 5.3's errorN is not (its denominator holds x)."""
    return ("cubic_coefficient", lambda x, v: x**3) if "cubic_coefficient" in params else None


def _signature(ev, params: dict) -> str:
    return "the residual force grows with the cube of the position (hardening beyond 0.2 mm)"


def _with_duffing_form(params: dict, unc: dict, model) -> tuple[dict, dict]:
    """eq. 5.3's errorN also as the Duffing coefficient it equals at small x (errorN E I d / L^5), so that
    both forms of the vocabulary are there."""
    params, unc = dict(params), dict(unc)
    per_errorN = model.flexure.EI_Nm2 / model.flexure.cubic_denominator_m5
    params["cubic_coefficient"] = params["errorN"] * per_errorN
    if "errorN" in unc:
        unc["cubic_coefficient"] = unc["errorN"] * per_errorN
    return params, unc


def candidates(generic: bool, ev, kit) -> list:
    """On the rig's models errorN of eq. 5.3 added to both directions, by the square root; on any other
    system (generic) the Duffing term k3 x^3, signed (hardening or softening), in units of the coefficient
    that doubles the stiffness at the record's rms amplitude."""
    if generic:
        return [_duffing(ev, kit)]

    def precondition(ev, m):
        if ev.max_abs_x < LINEAR_RANGE_M:
            return (f"cannot decide on cubic stiffness: the record stays within {ev.max_abs_x * 1e3:.3g} mm, inside the "
                    f"{LINEAR_RANGE_M * 1e3:g} mm where the cubic term of eq. 5.3 is negligible")
        return None

    def start(ev, m):
        fx = m.flexure
        x = ev.x
        g = fx.EI_Nm2 * x**3 / (fx.cubic_denominator_m5 + fx.cubic_x2_coefficient_m3 * x**2)  # eq. 5.3's shape
        return [math.sqrt(max(max(kit.regression(ev, g), 0.0), 1e-3))]

    return [dataclasses.replace(
        kit.simple(SPEC.name, "errorN", lambda b, z: min(z * z, MAX_ERROR_N), start, lambda p, ev: p["errorN"],
                   "errorN", _signature, precondition, other_form=_with_duffing_form), state_force=True)]


def _duffing(ev, kit):
    if ev is not None:  # what doubles the stiffness at the rms position (no spring: the residual force's scale)
        k_ref = ev.k_small if ev.k_small > 0 else float(np.sqrt(np.mean(ev.residual_force_N**2))) / max(ev.rms_x, 1e-300)
        unit = max(k_ref, 1e-300) / max(ev.rms_x, 1e-300) ** 2
    else:
        unit = 1.0

    def value(base, z):
        return max(-MAX_DUFFING, min(MAX_DUFFING, z)) * unit

    def starts(ev, m):
        g = kit.regression(ev, ev.x**3) / unit
        return [g, 0.1] if abs(g) > 1e-6 else [0.1, -0.1]

    cand = kit.simple(SPEC.name, "cubic_coefficient", value, starts,
                      lambda p, ev: abs(p["cubic_coefficient"]), "the cubic coefficient", _signature)
    return dataclasses.replace(cand, shape=lambda x, v: x**3, from_value=lambda b, k3: k3 / unit, state_force=True)
