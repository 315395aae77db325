"""What an effect module defines, and the types it defines it with.

An effect is one module of this package (``nanocal/effects/<name>.py``, the module named as the
CONTRACT's effect). The registry (``nanocal.effects``) is built from the modules it finds, so adding
an effect is adding one module (and, for new dynamics, a term in ``nanocal/sim/kernels.py``). A module
defines:

``SPEC``
    its ``EffectSpec``: name, parameters with units and bounds, repeatable, linear, physical reading.
``ORDER``
    its place in the catalogue and in the diagnosis's screening (smaller first).
``COMPILE_RANK`` (default 2)
    when the simulator applies it: 0 sets the linear part, 1 replaces the stiffness, 2 adds to the plant.
``compile(plant, params)``
    its simulator terms: it sets, adds to or reads the plant's named slots through ``plant``
    (a ``PlantBuilder`` of ``nanocal.sim.plant``): ``plant.set(slot, value)``, ``plant.add(slot, value)``,
    ``plant.get(slot)``, ``plant.add_mode(omega_rad_s, zeta, weight)``, ``plant.add_force_term(exponents,
    coefficient)`` and ``plant.delay_s``. The slots are named in ``SLOT_NAMES``.
``candidates(generic, evidence, kit)``
    the diagnosis's test(s) of it: a list of ``kit.Candidate`` (its internal parameters, starts from the
    evidence, bounds, what the records must hold to decide on it, the size that must stand out of the
    noise, the signature of the evidence that points to it). ``kit`` is the diagnosis's toolkit
    (``nanocal.analysis.diagnose.candidates.KIT``), handed in so that no effect imports upwards;
    ``evidence`` is ``None`` when only the candidates' structure is asked for.
``force_shape(params)`` (optional)
    ``(parameter, f(x, v))`` when the effect is one force linear in one parameter (an equation-error
    estimate can then re-fit it), else ``None``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType

__all__ = ["ParamSpec", "EffectSpec", "SLOT_NAMES", "check_module", "validate_params"]

#: the plant's named slots that an effect's compile step may set or add to (nanocal.sim.plant maps them
#: to the kernels' parameter vector)
SLOT_NAMES = ("mass_kg", "damping_Ns_per_m", "stiffness_positive_N_per_m", "stiffness_negative_N_per_m",
              "errorN_positive", "errorN_negative", "cubic_coefficient", "friction_N", "lag_time_constant_s",
              "current_limit_A",
              # revision 4: the force constant's variation kf (1 + a1 x + a2 x^2), Stribeck friction's static excess
              # Fs - Fc [N] and velocity [m/s], a Bouc-Wen hysteresis (a state z: alpha [N/m], beta [1/m], gamma,
              # delta) and a coupled body (states r = x_e - x and r': m_e [kg], k_e [N/m], c_e [N s/m])
              "force_constant_slope_per_m", "force_constant_curvature_per_m2", "static_friction_excess_N",
              "stribeck_velocity_m_per_s", "hysteresis_alpha_N_per_m", "hysteresis_beta_per_m", "hysteresis_gamma",
              "hysteresis_delta", "body_mass_kg", "body_stiffness_N_per_m", "body_damping_Ns_per_m")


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
    # what the effect is physically, in words (the report and the diagnosis's JSON give it)
    meaning: str = ""

    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def forms(self) -> tuple[tuple[ParamSpec, ...], ...]:
        return (self.params, self.alternative) if self.alternative else (self.params,)


_REQUIRED = ("SPEC", "ORDER", "compile", "candidates")


def check_module(module: ModuleType) -> None:
    """Raise TypeError unless `module` defines an effect as this module's docstring says."""
    name = module.__name__.rsplit(".", 1)[-1]
    missing = [a for a in _REQUIRED if not hasattr(module, a)]
    if missing:
        raise TypeError(f"{module.__name__}: an effect module must define {', '.join(missing)}")
    if not isinstance(module.SPEC, EffectSpec) or module.SPEC.name != name:
        raise TypeError(f"{module.__name__}: SPEC must be the EffectSpec of effect {name!r}")
    if not callable(module.compile) or not callable(module.candidates):
        raise TypeError(f"{module.__name__}: compile and candidates must be functions")


def validate_params(spec: EffectSpec, params: object, where: str) -> dict[str, float | str]:
    """Check the parameters of one entry of effect `spec`; return them as floats (text for a choice).

    Raises ValueError with a message that names `where` (e.g. "effects[2]") and the problem.
    """
    name = spec.name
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
