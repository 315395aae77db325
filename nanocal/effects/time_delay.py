"""time_delay: a pure delay between the voltage command and the force (the controller board's
computation and output stage)."""

from __future__ import annotations

import math

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "time_delay",
    "pure delay between the voltage command and the force",
    (ParamSpec("delay_s", "delay [s]", 0.0, 1.0, lower_inclusive=True),),
    linear=True,
    meaning="a dead time between the command and the force: the board's computation, the DAC's output stage",
)
ORDER = 20


def compile(plant, params: dict) -> None:
    plant.delay_s = params["delay_s"]


def phase_lag_signature(ev, params: dict) -> str:
    return "a phase lag growing with frequency in the residual (the model leads the measurement)"


def candidates(generic: bool, ev, kit) -> list:
    """The delay [s] by its square root (0 is reachable smoothly); started at 0.5, 1.5 and 3 samples."""
    return [kit.simple(SPEC.name, "delay_s", lambda b, z: z * z,
                       lambda ev, m: [math.sqrt(max(q / ev.sample_rate_Hz, 0.0)) for q in (0.5, 1.5, 3.0)],
                       lambda p, ev: p["delay_s"], "the delay", phase_lag_signature)]
