"""actuator_lag: the coil current's first-order lag (its electrical time constant L/R; the datasheet's
1.12 ms, chapter 2)."""

from __future__ import annotations

import math

from nanocal.effects.base import EffectSpec, ParamSpec
from nanocal.effects.time_delay import phase_lag_signature

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "actuator_lag",
    "first-order lag of the coil current (electrical time constant; datasheet 1.12 ms)",
    (ParamSpec("time_constant_s", "time constant [s]", 0.0, 1.0),),
    linear=True,
    meaning="the coil's inductance: the current follows the amplifier's command with a time constant L/R",
)
ORDER = 30


def compile(plant, params: dict) -> None:
    plant.set("lag_time_constant_s", params["time_constant_s"])


def candidates(generic: bool, ev, kit) -> list:
    """The time constant [s] beyond a floor, by the square root. A lag shorter than a fifth of the sample
    time looks, at the sample rate, like a pure delay of the same length (which time_delay covers,
    fractions of a sample included); the floor also keeps the RK4 substeps of a stiff current equation few."""

    def floor(base):
        return 0.2 / base.rig.sample_rate_Hz

    return [kit.simple(SPEC.name, "time_constant_s", lambda b, z: floor(b) + z * z,
                       lambda ev, m: [math.sqrt(q / m.rig.sample_rate_Hz) for q in (0.5, 1.5, 3.0)],
                       lambda p, ev: p["time_constant_s"] - 0.2 / ev.sample_rate_Hz,
                       "the time constant beyond a fifth of a sample", phase_lag_signature)]
