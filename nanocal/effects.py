"""The effect catalogue: the extra physics a stage model can carry.

Each entry names one effect of the CONTRACT vocabulary, its parameters (SI units in the name)
and their admissible ranges. The simulator gives every effect its dynamics (nanocal.sim.plant's
compile step, one function per effect); the diagnosis tests each by its candidate
(nanocal.analysis.diagnose.CANDIDATES); this module only describes and validates them, so that the
model file, the simulator and the diagnosis share one definition.

A new effect: its EffectSpec here, its compile step in nanocal/sim/plant.py (and, for new dynamics,
its slot in the kernels), its candidate in nanocal/analysis/diagnose.py. Both registries are keyed
by these names and checked against CATALOGUE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from nanocal.force_terms import TERM_NAMES

__all__ = ["ParamSpec", "EffectSpec", "CATALOGUE", "EFFECT_NAMES", "validate_effect"]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of an effect: its name, unit and allowed bounds."""

    name: str
    description: str
    lower: float  # exclusive lower bound unless lower_inclusive
    upper: float
    lower_inclusive: bool = False
    #: a text parameter: one of these names (bounds unused), e.g. force_term's term
    choices: tuple[str, ...] = ()


@dataclass(frozen=True)
class EffectSpec:
    """An effect of the catalogue: its name, its parameters (ParamSpec), whether it may repeat."""

    name: str
    description: str
    params: tuple[ParamSpec, ...]
    # another set of parameters the effect may be given instead (cubic stiffness: eq. 5.3's errorN on
    # the rig's models, a Duffing coefficient on any other system)
    alternative: tuple[ParamSpec, ...] = ()
    # a model may hold it more than once (an extra mode each)
    repeatable: bool = False
    # linear dynamics (the plant keeps a frequency response): a mode, a delay, a lag
    linear: bool = False

    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def forms(self) -> tuple[tuple[ParamSpec, ...], ...]:
        return (self.params, self.alternative) if self.alternative else (self.params,)


CATALOGUE: dict[str, EffectSpec] = {
    spec.name: spec
    for spec in (
        EffectSpec(
            "cubic_stiffness",
            "flexure hardening: the CBPM law's cubic term errorN*E*I*x^3/(L^5/d + L^3 x^2/700) "
            "(eq. 5.3) added to the spring force in both directions; on any other system the Duffing "
            "term cubic_coefficient*x^3",
            (ParamSpec("errorN", "cubic-term factor of eq. 5.3 (dimensionless; theory 2.88)", 0.0, 1e3),),
            (ParamSpec("cubic_coefficient", "Duffing coefficient k3 of the spring force k3*x^3 [N/m^3; N per "
                       "(record unit)^3 on a generic record]; negative for a softening spring", -1e30, 1e30),),
        ),
        EffectSpec(
            "asymmetric_stiffness",
            "the linear spring differs by direction: k+ for x > 0, k- for x < 0",
            (
                ParamSpec("stiffness_positive_N_per_m", "stiffness for x > 0 [N/m]", 0.0, 1e12),
                ParamSpec("stiffness_negative_N_per_m", "stiffness for x < 0 [N/m]", 0.0, 1e12),
            ),
        ),
        EffectSpec(
            "resonance",
            "an extra lightly damped mode in parallel with the main one (modal sum): the measured "
            "position gains q with q'' + 2 zeta w q' + w^2 q = weight * F / m",
            (
                ParamSpec("frequency_hz", "modal frequency [Hz]", 0.0, 1e6),
                ParamSpec("damping_ratio", "modal damping ratio [-]", 0.0, 10.0),
                ParamSpec("weight", "modal participation relative to the main mass [-]", 0.0, 1e3),
            ),
            repeatable=True,
            linear=True,
        ),
        EffectSpec(
            "time_delay",
            "pure delay between the voltage command and the force",
            (ParamSpec("delay_s", "delay [s]", 0.0, 1.0, lower_inclusive=True),),
            linear=True,
        ),
        EffectSpec(
            "actuator_lag",
            "first-order lag of the coil current (electrical time constant; datasheet 1.12 ms)",
            (ParamSpec("time_constant_s", "time constant [s]", 0.0, 1.0),),
            linear=True,
        ),
        EffectSpec(
            "coulomb_friction",
            "a force of constant magnitude opposing the sign of the velocity",
            (ParamSpec("force_N", "friction force [N]", 0.0, 1e4),),
        ),
        EffectSpec(
            "saturation",
            "the amplifier's output current clips at +-limit",
            (ParamSpec("limit_A", "current limit [A]", 0.0, 1e4),),
        ),
        EffectSpec(
            "force_term",
            "a force coefficient * term(x, v) from the force-term library (nanocal.force_terms), on the side of "
            "the spring and the damping: m x'' = F - c x' - F_spring(x) - ... - coefficient * term(x, v)",
            (
                ParamSpec("term", "the library term: " + ", ".join(TERM_NAMES), 0.0, 0.0, choices=TERM_NAMES),
                ParamSpec("coefficient", "its coefficient [N per m^a (m/s)^b of the term; the model's force unit on "
                          "a generic system]; a damping term has a positive one, a force towards +x a negative one",
                          -1e30, 1e30),
            ),
            repeatable=True,
        ),
        EffectSpec(
            "linear_mismatch",
            "the structure is right but the true m, c, k differ from the model's linear part",
            (
                ParamSpec("mass_kg", "true mass [kg]", 0.0, 1e6),
                ParamSpec("damping_Ns_per_m", "true viscous damping [N s/m]", 0.0, 1e9, lower_inclusive=True),
                ParamSpec("stiffness_N_per_m", "true stiffness [N/m]", 0.0, 1e12, lower_inclusive=True),
            ),
        ),
    )
}

EFFECT_NAMES: tuple[str, ...] = tuple(CATALOGUE)


def validate_effect(name: object, params: object, where: str) -> dict[str, float | str]:
    """Check one effect entry; return its parameters as floats.

    Raises ValueError with a message that names `where` (e.g. "effects[2]") and the problem.
    """
    if not isinstance(name, str) or name not in CATALOGUE:
        raise ValueError(
            f"{where}: unknown effect {name!r}; known effects: {', '.join(EFFECT_NAMES)}"
        )
    spec = CATALOGUE[name]
    if not isinstance(params, dict):
        raise ValueError(f"{where}: 'params' of effect {name!r} must be a table")
    form = spec.params
    for f in spec.forms():
        if set(params) & {p.name for p in f}:
            form = f
            break
    names = tuple(p.name for p in form)
    unknown = set(params) - set(names)
    if unknown:
        expected = " or ".join(", ".join(p.name for p in f) for f in spec.forms())
        raise ValueError(
            f"{where}: effect {name!r} has unknown parameter(s) {', '.join(sorted(unknown))}; "
            f"expected {expected}"
        )
    out: dict[str, float] = {}
    for p in form:
        if p.name not in params:
            raise ValueError(f"{where}: effect {name!r} is missing parameter {p.name!r} ({p.description})")
        value = params[p.name]
        if p.choices:
            if value not in p.choices:
                raise ValueError(f"{where}: {name}.{p.name} must be one of {', '.join(p.choices)}, got {value!r}")
            out[p.name] = value
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: {name}.{p.name} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{where}: {name}.{p.name} must be finite, got {value!r}")
        low_ok = value >= p.lower if p.lower_inclusive else value > p.lower
        if not low_ok or value > p.upper:
            bound = "[" if p.lower_inclusive else "("
            raise ValueError(
                f"{where}: {name}.{p.name} = {value!r} is outside {bound}{p.lower:g}, {p.upper:g}] "
                f"({p.description})"
            )
        out[p.name] = value
    return out
