"""excursion_damping: a user's own effect, written as nanocal's built-ins are (nanocal/effects/base.py):
a damping force that grows with the distance from the rest position, F = b |x| v (a seal or a bellows
whose contact grows with the stroke), not a term of nanocal's force-term library."""

from __future__ import annotations

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

SPEC = EffectSpec(
    "excursion_damping",
    "a damping force b |x| v that grows with the distance from rest",
    (ParamSpec("coefficient_Ns_per_m2", "b [N s/m^2]", -1e12, 1e12),),
    meaning="a seal or bellows whose rubbing contact grows with the stroke",
)
ORDER = 95
EXPONENTS = (0, 1, 1, 0)  # x^0 |x|^1 v^1 |v|^0


def _shape(x, v):
    return np.abs(x) * v


def compile(plant, params: dict) -> None:
    plant.add_force_term(EXPONENTS, params["coefficient_Ns_per_m2"])


def force_shape(params: dict):
    return "coefficient_Ns_per_m2", _shape


def candidates(generic: bool, ev, kit) -> list:
    """b in units of the residual force's rms over |x| v's rms on the record."""
    unit = 1.0
    if ev is not None:
        g = _shape(ev.x, ev.v)
        g_rms, f_rms = float(np.sqrt(np.mean(g * g))), float(np.sqrt(np.mean(ev.residual_force_N ** 2)))
        unit = f_rms / g_rms if g_rms > 0 and f_rms > 0 else 1.0

    def starts(ev, m):
        g = kit.regression(ev, _shape(ev.x, ev.v)) / unit
        return [g] + ([0.5 * g] if g else [0.1, -0.1])

    def signature(ev, params):
        return f"the residual force follows |x| v (b = {params['coefficient_Ns_per_m2']:.4g} N s/m^2)"

    cand = kit.simple(SPEC.name, "coefficient_Ns_per_m2", lambda b, z: z * unit, starts,
                      lambda p, ev: abs(p["coefficient_Ns_per_m2"]), "the coefficient b", signature)
    import dataclasses

    return [dataclasses.replace(cand, shape=_shape, from_value=lambda b, c: c / unit, state_force=True)]
