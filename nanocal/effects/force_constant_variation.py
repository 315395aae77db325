"""force_constant_variation: the actuator's force constant varies with position, kf(x) = kf (1 + a1 x + a2 x^2)
(a voice coil leaving its magnet's gap: the flux through the coil falls at the ends of the stroke)."""

from __future__ import annotations

import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "force_constant_variation",
    "the actuator's force constant varies with position: F_act = kf (1 + a1 x + a2 x^2) u",
    (
        ParamSpec("slope_per_m", "a1, the force constant's relative slope [1/m; 1/(record unit) on a generic "
                  "record]", -1e12, 1e12),
        ParamSpec("curvature_per_m2", "a2, its relative curvature [1/m^2; 1/(record unit)^2 on a generic record]; "
                  "negative when the force falls at both ends of the stroke", -1e24, 1e24),
    ),
    meaning="the actuator's force per volt changes along the stroke: a voice coil leaving its magnet's gap "
            "(the flux through the coil falls towards the ends), or a coil off the magnet's centre (a slope)",
)
ORDER = 65
#: the share of the equation error's RSS that the static forces leave (a constant, x, x^2, x|x|, x^3, v, sign(v),
#: v|v|, v^3, x^2 v, the input's rate) and the input times x and x^2 must remove for a simulation fit: half (the
#: development set: 65 % for its kf(x), at most 40 % for every other case, the saturation's)
GATE = math.log(0.5)


def compile(plant, params: dict) -> None:
    plant.set("force_constant_slope_per_m", params["slope_per_m"])
    plant.set("force_constant_curvature_per_m2", params["curvature_per_m2"])


def _scale(ev) -> float:
    return max(ev.max_abs_x, 1e-300) if ev is not None else 1.0


def _regression(ev, gain_N_per_V: float) -> tuple[float, float]:
    """(a1 xs, a2 xs^2) by least squares of the residual force on the force the variation removes,
    -kf kd u (a1 x + a2 x^2): the force the model misses is on the spring's side."""
    xs = _scale(ev)
    f = gain_N_per_V * ev.u
    X = np.column_stack([-f * ev.x / xs, -f * (ev.x / xs) ** 2])
    ok = np.all(np.isfinite(X), axis=1) & np.isfinite(ev.residual_force_N)
    if ok.sum() < 3 or not np.any(X[ok]):
        return 0.0, 0.0
    coef, *_ = np.linalg.lstsq(X[ok], ev.residual_force_N[ok], rcond=None)
    return float(coef[0]), float(coef[1])


def candidates(generic: bool, ev, kit) -> list:
    """a1 and a2 in units of the record's largest excursion xs (a1 xs and a2 xs^2: the relative change of the
    force constant there), started from the residual force's regression on kf kd u x and kf kd u x^2."""
    xs = _scale(ev)

    def params_of(z):
        return {"slope_per_m": float(z[3]) / xs, "curvature_per_m2": float(z[4]) / xs**2}

    def build(base, z):
        zz = [max(-0.9, min(0.9, float(v))) for v in z[3:5]]  # within +-90 % of the force constant at xs
        return kit.with_effect(kit.lin_build(base, z[:3]), kit.Effect(SPEC.name, params_of([0, 0, 0] + zz)))

    def starts(ev, m):
        a, b = _regression(ev, m.linear.gain_N_per_V)
        return [np.array([0.0, 0.0, 0.0, a, b]), np.array([0.0, 0.0, 0.0, 0.0, 0.0])]

    def precondition(ev, m):
        if ev.u is None or not np.any(ev.u):
            return "cannot decide on a force constant that varies with position: the record has no input"
        r = kit.measured_rows(ev, m)
        x, f = r["x"], m.linear.gain_N_per_V * r["u"]
        gain = math.log(kit.rss(kit.static_columns(ev, m) + [f * x, f * x * x], r["target"]) / kit.memoryless_rss(ev, m))
        if not gain < GATE:
            return ("force_constant_variation not tested: the input times x and x^2 remove less than half of the "
                    "equation error the static forces (of x, v and the input's rate) leave")
        return None

    def contrast(p, ev):  # the force constant's largest relative change over the record's stroke
        return abs(p["slope_per_m"]) * xs + abs(p["curvature_per_m2"]) * xs * xs

    def signature(ev, params):
        a1, a2 = params["slope_per_m"], params["curvature_per_m2"]
        lo = 1 + a1 * (-xs) + a2 * xs * xs
        hi = 1 + a1 * xs + a2 * xs * xs
        return (f"the residual force follows the input times the position and its square: the force constant is "
                f"{lo:.4g} and {hi:.4g} times its value at x = 0 at x = -{xs:.3g} and +{xs:.3g}")

    return [kit.Candidate(SPEC.name, 5, build, starts, lambda b, z: params_of(z), precondition, 3, contrast,
                          "the force constant's relative change over the stroke", 1e-6, signature)]
