"""hysteresis: a restoring force with memory, the Bouc-Wen model with n = 1 (piezo stacks, a bearing's
pre-sliding, material hysteresis):

    m x'' = F - ... - z,    z' = alpha x' - beta (gamma |x'| z + delta x' |z|)

z is a state of the plant (its memory: the direction and distance moved since the last reversal). Its
initial stiffness is alpha (the small-signal stiffness is the spring's plus alpha); where gamma + delta > 0 it
saturates at alpha / (beta (gamma + delta)). Only beta gamma and beta delta act, so beta is reported with
|gamma| + |delta| = 1.
"""

from __future__ import annotations

import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates", "saturation_force"]

SPEC = EffectSpec(
    "hysteresis",
    "a Bouc-Wen hysteretic force z (n = 1) on the spring's side: z' = alpha x' - beta (gamma |x'| z + "
    "delta x' |z|)",
    (
        ParamSpec("alpha_N_per_m", "alpha, the hysteretic force's initial stiffness [N/m; force unit per record "
                  "unit on a generic system]", 0.0, 1e15),
        ParamSpec("beta_per_m", "beta, the rate at which it bends over with the distance moved [1/m]", 0.0, 1e15,
                  lower_inclusive=True),
        ParamSpec("gamma", "gamma, its shape on moving away from zero and back (either sign) [-]", -1e6, 1e6),
        ParamSpec("delta", "delta, its shape on the direction of motion (either sign) [-]", -1e6, 1e6),
    ),
    meaning="a restoring force with memory: the force depends on the direction and distance moved since the "
            "last reversal (a piezo stack's hysteresis, a bearing's pre-sliding friction, a material's "
            "internal friction)",
)
ORDER = 45


def compile(plant, params: dict) -> None:
    plant.set("hysteresis_alpha_N_per_m", params["alpha_N_per_m"])
    plant.set("hysteresis_beta_per_m", params["beta_per_m"])
    plant.set("hysteresis_gamma", params["gamma"])
    plant.set("hysteresis_delta", params["delta"])


def saturation_force(params: dict) -> float | None:
    """alpha / (beta (gamma + delta)): the largest hysteretic force, where gamma + delta > 0 (else None)."""
    s = params["beta_per_m"] * (params["gamma"] + params["delta"])
    return params["alpha_N_per_m"] / s if s > 0 else None


#: the grid the equation-error start searches: the distance over which z bends over, in units of the
#: record's largest excursion, and the direction (angle) of (beta gamma, beta delta)
_DISTANCES = np.geomspace(0.003, 3.0, 13)
_ANGLES = np.linspace(-math.pi, math.pi, 24, endpoint=False)
N_STARTS = 2
#: beta gamma and beta delta at most this over the record's largest excursion (z bends over within a
#: thousandth of it: a faster one is a friction, and its rate beyond what the sample rate resolves)
BEND_MAX = 1e3


def _equation_error_starts(ev, m, kit, xs: float) -> list[tuple[float, float, float, float]]:
    """(k, alpha, beta gamma, beta delta) of the best grid points of the equation error kf kd u = m x'' + c x'
    + k x + alpha zeta(x), zeta the Bouc-Wen path per alpha of the measured position (rate independent, so
    a function of the path alone), m and c the model's: a least-squares problem in k and alpha per point.
    Cached on the evidence with the memory test (_memory_gain)."""
    cache = getattr(ev, "_hysteresis", None)
    if cache is not None and cache[0] is m:
        return cache[1]
    r = kit.measured_rows(ev, m)
    b, xr = r["target"], r["x"]
    lengths = ev.lengths or (ev.x.size,)
    bounds = [(int(s0), int(n)) for s0, n in zip(np.cumsum((0,) + tuple(lengths[:-1])), lengths) if n >= 5]
    found = []
    for d in _DISTANCES:
        for th in _ANGLES:
            g, h = math.cos(th) / (d * xs), math.sin(th) / (d * xs)
            zeta = np.concatenate([kit.bouc_wen_path(ev.x[s0: s0 + n], g, h)[1:-1] for s0, n in bounds])
            if not np.all(np.isfinite(zeta)) or np.max(np.abs(zeta)) > 100.0 * xs:
                continue  # (gamma + delta < 0: a force that grows without bound over this path)
            A = np.column_stack([xr, zeta])
            coef, *_ = np.linalg.lstsq(A, b, rcond=None)
            k, alpha = float(coef[0]), float(coef[1])
            if not (alpha > 0 and k >= 0 and np.all(np.isfinite(coef))):
                continue
            res = b - A @ coef
            found.append((float(res @ res), k, alpha, g, h, zeta))
    found.sort(key=lambda t: t[0])
    got = [(k, alpha, g, h) for _, k, alpha, g, h, _ in found[:N_STARTS]]
    gain = -math.inf
    if found:  # the best path beside every static force the stage may have: what memory adds
        gain = math.log(kit.rss(kit.static_columns(ev, m) + [found[0][5]], b) / kit.memoryless_rss(ev, m))
    ev._hysteresis = (m, got, gain)
    return got


#: the share of the equation error's RSS that the static forces leave (a constant, x, x^2, x|x|, x^3, v, sign(v),
#: v|v|, v^3, x^2 v, the input's rate) and the best Bouc-Wen path must remove for a simulation fit: half (the
#: development set: 99 % for its hysteresis, at most 22 % for every other case, a delay's)
MEMORY_GATE = math.log(0.5)


def _memory_gain(ev, m, kit, xs: float) -> float:
    _equation_error_starts(ev, m, kit, xs)
    return ev._hysteresis[2]


def candidates(generic: bool, ev, kit) -> list:
    """alpha by its logarithm relative to the model's stiffness, beta gamma and beta delta in units of one
    over the record's largest excursion; the spring's stiffness is refitted with them (the model's
    small-signal stiffness is the spring's plus alpha). Started from the equation error's best grid points."""
    xs = max(ev.max_abs_x, 1e-300) if ev is not None else 1.0
    if ev is not None:
        k_ref = ev.k_small if ev.k_small > 0 else float(np.sqrt(np.mean(ev.residual_force_N**2))) / max(ev.rms_x, 1e-300)
    else:
        k_ref = 1.0
    k_ref = max(k_ref, 1e-300)

    def params_of(base, z):
        g, h = (min(max(float(w), -BEND_MAX), BEND_MAX) / xs for w in z[4:6])
        beta = abs(g) + abs(h)
        return {"alpha_N_per_m": k_ref * math.exp(kit.clamp_exp(z[3])), "beta_per_m": beta,
                "gamma": g / beta if beta > 0 else 0.5, "delta": h / beta if beta > 0 else 0.5}

    def build(base, z):
        return kit.with_effect(kit.lin_build(base, z[:3]), kit.Effect(SPEC.name, params_of(base, z)))

    def starts(ev, m):
        k0 = kit.plant_stiffness(m)
        out = []
        for k, alpha, g, h in _equation_error_starts(ev, m, kit, xs):
            lk = math.log(k / k0) if k0 > 0 and k > 0 else 0.0
            out.append(np.array([0.0, 0.0, kit.clamp(lk), math.log(alpha / k_ref), g * xs, h * xs]))
        if not out:  # a quarter of the stiffness hysteretic, bending over within a tenth of the excursion
            out.append(np.array([0.0, 0.0, math.log(0.75), math.log(0.25), 5.0, 5.0]))
        return out

    def precondition(ev, m):
        if ev.u is None:
            return "cannot decide on hysteresis: the evidence has no input"
        if not np.any(np.diff(np.sign(ev.v[np.abs(ev.v) > 0])) != 0):
            return "cannot decide on hysteresis: the stage never reverses its motion"
        if not _memory_gain(ev, m, kit, xs) < MEMORY_GATE:
            return ("hysteresis not tested: a force with memory (a Bouc-Wen path of the measured position) removes "
                    "less than half of the equation error the static forces (of x, v and the input's rate) leave")
        return None

    def signature(ev, params):
        sat = saturation_force(params)
        tail = f", saturating at {sat:.4g}" if sat is not None else ""
        return (f"the residual force against position draws loops: it depends on the direction of motion since the "
                f"last reversal (an initial stiffness {params['alpha_N_per_m']:.4g}{tail})")

    return [kit.Candidate(SPEC.name, 6, build, starts, params_of, precondition, 3,
                          lambda p, ev: p["alpha_N_per_m"], "the hysteretic stiffness alpha", 1e-6, signature)]
