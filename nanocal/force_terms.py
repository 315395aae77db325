"""The force-term library: forces ``coefficient * term(x, v)`` that the effect catalogue does not hold.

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

__all__ = ["ForceTerm", "TERMS", "TERM_NAMES", "MAX_TERMS", "term_values", "coefficient_unit"]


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
