"""saturation: the amplifier's output current clips (its current limit, or a lower one than the rig's)."""

from __future__ import annotations

import math

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "saturation",
    "the amplifier's output current clips at +-limit",
    (ParamSpec("limit_A", "current limit [A]", 0.0, 1e4),),
    meaning="the amplifier runs out of current (or of voltage across the coil) on the largest commands",
)
ORDER = 50


def compile(plant, params: dict) -> None:
    plant.set("current_limit_A", min(plant.get("current_limit_A"), params["limit_A"]))


def candidates(generic: bool, ev, kit) -> list:
    """The current limit [A] by its logarithm: it must clip the record, i.e. lie below the largest
    current the record asks for."""

    def precondition(ev, m):
        if ev.max_current_A <= 0:
            return "the input never drives any current"
        return None

    return [kit.simple(SPEC.name, "limit_A", lambda b, z: math.exp(kit.clamp_exp(z)),
                       lambda ev, m: [math.log(q * ev.max_current_A) for q in (0.5, 0.8)],
                       lambda p, ev: ev.max_current_A - p["limit_A"],
                       "the largest current the record asks for minus the limit",
                       lambda ev, params: "the residual is largest where the command is largest", precondition)]
