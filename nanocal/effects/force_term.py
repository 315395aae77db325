"""force_term: a force ``coefficient * term(x, v)`` from the force-term library, what the rest of the
catalogue does not hold.

A stage model may carry any of these as the effect ``force_term`` (CONTRACT revision 3), on the same
side of the equation of motion as the spring and the damping::

    m x'' = F_act - c x' - F_spring(x) - ... - coefficient * term(x, v)

so a damping term has a positive coefficient and a force pushing towards +x a negative one. Every
term is a monomial ``x^a |x|^b v^c |v|^d``: the table below is all the simulator needs (its kernels
evaluate the exponents generically), and the diagnosis proposes one candidate per term. A new term is
one more row. The coefficient is in SI (N per m^(a+b) (m/s)^(c+d)); on a generic system in the model's
force unit per the record's units. ``x^3`` and ``sign(v)`` are the catalogue's ``cubic_stiffness`` and
``coulomb_friction``, not terms here.

The library follows pysindy's and SysIdentPy's candidate functions; the selection among them is the
diagnosis's (simulation error, held-out blocks, one noise model), as for the catalogue's effects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["ForceTerm", "TERMS", "TERM_NAMES", "MAX_TERMS", "term_values", "coefficient_unit", "SPEC"]


@dataclass(frozen=True)
class ForceTerm:
    """One term of the library: its name as the model file spells it, its exponents of
    (x, |x|, v, |v|) and what a force of that shape usually is on a stage or drive."""

    name: str
    exponents: tuple[int, int, int, int]  # powers of x, |x|, v, |v|
    meaning: str

    def __call__(self, x, v):
        """term(x, v) for positions x [m] and velocities v [m/s] (arrays or floats)."""
        a, b, c, d = self.exponents
        x = np.asarray(x, dtype=float)
        v = np.asarray(v, dtype=float)
        return x**a * np.abs(x) ** b * v**c * np.abs(v) ** d

    @property
    def depends_on_velocity(self) -> bool:
        return self.exponents[2] + self.exponents[3] > 0

    @property
    def depends_on_position(self) -> bool:
        return self.exponents[0] + self.exponents[1] > 0


TERMS: dict[str, ForceTerm] = {t.name: t for t in (
    ForceTerm("1", (0, 0, 0, 0), "a constant force (an offset of the amplifier or the encoder's zero, a cable's "
                                 "pull, gravity on an incline); a negative coefficient pushes towards +x"),
    ForceTerm("x^2", (2, 0, 0, 0), "a quadratic stiffness: a spring stiffer on one side (k + 2 q x)"),
    ForceTerm("x|x|", (1, 1, 0, 0), "a stiffness that grows with the excursion in both directions (k + 2 q |x|): "
                                    "a progressive spring"),
    ForceTerm("v|v|", (0, 0, 1, 1), "quadratic damping: air or fluid drag (rho C_d A / 2 v|v|)"),
    ForceTerm("v^3", (0, 0, 3, 0), "cubic damping: a damping force that grows with the cube of the velocity "
                                   "(squeeze film, eddy currents at speed, a nonlinear damper)"),
    ForceTerm("x^2*v", (2, 0, 1, 0), "damping that grows with the excursion (van der Pol-like: flexure or "
                                     "joint damping that rises with the deflection)"),
)}
TERM_NAMES: tuple[str, ...] = tuple(TERMS)
#: distinct terms a model may carry at once (the kernels' slots)
MAX_TERMS = 8


def term_values(name: str, x, v) -> np.ndarray:
    """The library term ``name`` evaluated at x [m] and v [m/s]."""
    return TERMS[name](x, v)


def coefficient_unit(name: str) -> str:
    """The SI unit of a term's coefficient: N per m^p (m/s)^q."""
    a, b, c, d = TERMS[name].exponents
    p, q = a + b, c + d
    parts = []
    if p:
        parts.append("m" if p == 1 else f"m^{p}")
    if q:
        parts.append("(m/s)" if q == 1 else f"(m/s)^{q}")
    return "N" if not parts else "N/" + (parts[0] if len(parts) == 1 else "(" + " ".join(parts) + ")")


SPEC = EffectSpec(
    "force_term",
    "a force coefficient * term(x, v) from the force-term library (nanocal.effects.force_term), on the side of "
    "the spring and the damping: m x'' = F - c x' - F_spring(x) - ... - coefficient * term(x, v)",
    (
        ParamSpec("term", "the library term: " + ", ".join(TERM_NAMES), 0.0, 0.0, choices=TERM_NAMES),
        ParamSpec("coefficient", "its coefficient [N per m^a (m/s)^b of the term; the model's force unit on "
                  "a generic system]; a damping term has a positive one, a force towards +x a negative one",
                  -1e30, 1e30),
    ),
    repeatable=True,
    meaning="a force of the position and velocity the catalogue has no name for (each term's own reading: TERMS)",
)
ORDER = 100
#: tested by a stage of its own after the catalogue's, while the held-out residual is still structured
AFTER_CATALOGUE = True


def compile(plant, params: dict) -> None:
    """coefficient * x^a |x|^b v^c |v|^d on the spring's side; the kernels evaluate the exponents."""
    plant.add_force_term(TERMS[params["term"]].exponents, params["coefficient"])


def force_shape(params: dict):
    return "coefficient", TERMS[params["term"]]


def _candidate(term: str, ev, kit):
    """coefficient * term(x, v) with m, c, k refitted; the coefficient in units of the residual force's rms
    over the term's rms on the record (so that 1 is a force of the gap's size)."""
    spec = TERMS[term]
    unit = 1.0
    if ev is not None:
        g = spec(ev.x, ev.v)
        g_rms = float(np.sqrt(np.mean(g * g)))
        f_rms = float(np.sqrt(np.mean(ev.residual_force_N**2)))
        unit = f_rms / g_rms if g_rms > 0 and f_rms > 0 else 1.0

    def value(base, z):
        return float(z) * unit

    def starts(ev, m):
        g = kit.regression(ev, spec(ev.x, ev.v)) / unit
        return [g] + ([0.5 * g] if g else [0.1, -0.1])

    def precondition(ev, m):
        if spec.depends_on_velocity and not np.any(ev.v):
            return f"cannot decide on the force term {term}: the stage does not move"
        both = 0.1 <= ev.frac_positive <= 0.9
        if term == "x|x|" and not both:
            return ("cannot tell the force terms x^2 and x|x| apart: the record stays on one side of x = 0 "
                    "(x^2 is tested)")
        return None

    def signature(ev, params):
        return (f"the residual force follows {term} (a force {params['coefficient']:.4g} {coefficient_unit(term)} x "
                f"{term} on the spring's side)")

    def build(base, z):
        return kit.with_effect(kit.lin_build(base, z[:3]),
                               kit.Effect(SPEC.name, {"term": term, "coefficient": value(base, z[3])}))

    return kit.Candidate(SPEC.name, 4, build, lambda ev, m: [np.array([0.0, 0.0, 0.0, z]) for z in starts(ev, m)],
                         lambda b, z: {"term": term, "coefficient": value(b, float(z[3]))}, precondition, 3,
                         lambda p, ev: abs(p["coefficient"]), f"the coefficient of {term}", 1e-6, signature,
                         variant=term, meaning=spec.meaning, shape=spec, from_value=lambda b, c: c / unit,
                         state_force=True)


def candidates(generic: bool, ev, kit) -> list:
    """One candidate per term of the library, in the library's order."""
    return [_candidate(t, ev, kit) for t in TERM_NAMES]
