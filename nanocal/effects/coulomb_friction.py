"""coulomb_friction: a force of constant magnitude against the velocity's sign (a bearing, a rail, a
cable's drag), with the simulator's Karnopp stick at rest."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates", "force_shape"]

SPEC = EffectSpec(
    "coulomb_friction",
    "a force of constant magnitude opposing the sign of the velocity",
    (ParamSpec("force_N", "friction force [N]", 0.0, 1e4),),
    meaning="dry friction: a rubbing contact (a bearing, a rail, a cable or a seal)",
)
ORDER = 40


def compile(plant, params: dict) -> None:
    plant.set("friction_N", params["force_N"])


def force_shape(params: dict):
    return "force_N", lambda x, v: np.sign(v)


def _guess(ev) -> float:
    """The median residual force along the velocity's sign while the stage moves."""
    v, rf = ev.v, ev.residual_force_N
    moving = np.abs(v) > 0.05 * np.max(np.abs(v)) if np.max(np.abs(v)) > 0 else np.zeros_like(v, bool)
    fric = float(np.median(rf[moving] * np.sign(v[moving]))) if moving.any() else 0.0
    return max(fric, 0.0)


def candidates(generic: bool, ev, kit) -> list:
    """The friction force [N] by its square root."""

    def signature(ev, params):
        return (f"the residual force follows the velocity's sign (mean {ev.by_velocity['mean_residual_force_positive_v_N']:+.3g} N "
                f"for v > 0, {ev.by_velocity['mean_residual_force_negative_v_N']:+.3g} N for v < 0)")

    cand = kit.simple(SPEC.name, "force_N", lambda b, z: z * z, lambda ev, m: [math.sqrt(max(_guess(ev), 1e-6))],
                      lambda p, ev: p["force_N"], "the friction force", signature, diff_step=1e-4)
    return [dataclasses.replace(cand, shape=lambda x, v: np.sign(v), from_value=lambda b, f: math.sqrt(max(f, 0.0)),
                                state_force=True)]
