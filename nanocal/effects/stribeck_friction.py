"""stribeck_friction: friction that falls from a static to a Coulomb level as the speed grows (a lubricated
rail or bearing: boundary lubrication at rest, a fluid film at speed), with the simulator's Karnopp stick at
the static level."""

from __future__ import annotations

import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "stribeck_friction",
    "friction (Fc + (Fs - Fc) exp(-(v/vs)^2)) sign(v), held at rest up to Fs (replaces coulomb_friction)",
    (
        ParamSpec("coulomb_force_N", "Fc, the friction at speed [N; the model's force unit on a generic system]",
                  0.0, 1e4),
        ParamSpec("static_force_N", "Fs, the friction at rest, what breaks the stage away [N]", 0.0, 1e4),
        ParamSpec("stribeck_velocity_m_per_s", "vs, the speed over which the friction falls from Fs to Fc [m/s; "
                  "record unit/s on a generic system]", 0.0, 1e3),
    ),
    meaning="friction that is higher at rest than in motion (the Stribeck effect of a lubricated contact): "
            "the stage sticks and breaks away, then slides on a lower friction",
)
ORDER = 41
#: vs within these log-factors of the record's large speeds (a slower one is a Coulomb friction, a faster one
#: a viscous damping)
VS_LOG_RANGE = (math.log(1e-3), math.log(10.0))
#: the effects this one replaces in a model where both would be named
REPLACES = ("coulomb_friction",)


def compile(plant, params: dict) -> None:
    plant.set("friction_N", params["coulomb_force_N"])
    plant.set("static_friction_excess_N", params["static_force_N"] - params["coulomb_force_N"])
    plant.set("stribeck_velocity_m_per_s", params["stribeck_velocity_m_per_s"])


def _speed_scale(ev) -> float:
    if ev is None:
        return 1.0
    s = float(np.quantile(np.abs(ev.v), 0.9)) if ev.v.size else 0.0
    return s if s > 0 else 1.0


def _regression(ev, current_fc: float, vref: float):
    """Starts (Fc, Fs - Fc, vs) from the residual force's regression on sign(v) and exp(-(v/vs)^2) sign(v)
    over a grid of vs (the samples moving above a small speed), the current model's Coulomb level added."""
    v, rf = ev.v, ev.residual_force_N
    moving = np.abs(v) > 0.002 * vref
    best = []
    for ratio in (0.02, 0.05, 0.1, 0.2, 0.4):
        vs = ratio * vref
        X = np.column_stack([np.sign(v), np.exp(-(v / vs) ** 2) * np.sign(v)])[moving]
        if X.shape[0] < 3:
            continue
        coef, *_ = np.linalg.lstsq(X, rf[moving], rcond=None)
        r = rf[moving] - X @ coef
        fc, ex = current_fc + float(coef[0]), float(coef[1])
        if fc > 0 and ex > 0:
            best.append((float(r @ r), fc, ex, vs))
    best.sort()
    return [(fc, ex, vs) for _, fc, ex, vs in best[:2]]


def candidates(generic: bool, ev, kit) -> list:
    """Fc by its square root, Fs - Fc and vs by their logarithms (Fs - Fc relative to Fc, vs relative to the
    record's large speeds); the model's coulomb_friction, if any, is replaced and starts it."""
    vref = _speed_scale(ev)

    def own(base):
        fc = sum(e.params["force_N"] for e in base.effects if e.name == "coulomb_friction")
        return fc

    def params_of(base, z):
        fc = float(z[3]) ** 2
        return {"coulomb_force_N": fc, "static_force_N": fc * (1.0 + math.exp(kit.clamp_exp(z[4]))),
                "stribeck_velocity_m_per_s": vref * math.exp(min(max(float(z[5]), VS_LOG_RANGE[0]), VS_LOG_RANGE[1]))}

    def build(base, z):
        m = kit.lin_build(base, z[:3])
        m = m.with_effects([e for e in m.effects if e.name not in REPLACES])
        p = params_of(base, z)
        p["static_force_N"] = min(p["static_force_N"], 1e4)
        return kit.with_effect(m, kit.Effect(SPEC.name, p))

    def starts(ev, m):
        fc0 = own(m)
        out = [np.array([0.0, 0.0, 0.0, math.sqrt(max(fc, 1e-9)), math.log(ex / fc), math.log(vs / vref)])
               for fc, ex, vs in _regression(ev, fc0, vref)]
        if fc0 > 0:
            out.append(np.array([0.0, 0.0, 0.0, math.sqrt(fc0), math.log(0.5), math.log(0.1)]))
        return out or [np.array([0.0, 0.0, 0.0, 0.1, math.log(0.5), math.log(0.1)])]

    def precondition(ev, m):
        if not np.any(ev.v):
            return "cannot decide on Stribeck friction: the stage does not move"
        if not np.any(np.diff(np.sign(ev.v[np.abs(ev.v) > 0])) != 0):
            return "cannot decide on Stribeck friction: the stage never reverses"
        return None

    def signature(ev, params):
        return (f"the residual force opposes the velocity and is larger at low speed: the stage breaks away at "
                f"{params['static_force_N']:.4g} and slides at {params['coulomb_force_N']:.4g} above "
                f"{params['stribeck_velocity_m_per_s']:.3g} per second")

    if ev is not None and not generic and not any(e.name in REPLACES for e in getattr(ev, "model_effects", ())):
        return []  # a flexure stage of the rig: tested once its model has Coulomb friction
    return [kit.Candidate(SPEC.name, 6, build, starts, params_of, precondition, 3,
                          lambda p, ev: p["static_force_N"] - p["coulomb_force_N"],
                          "the static friction's excess over the Coulomb level", 1e-4, signature,
                          replaces=REPLACES)]
