"""The effect catalogue: the extra physics a stage model can carry, one module per effect.

Every module of this package but ``base`` defines one effect of the CONTRACT vocabulary (what it
defines: ``nanocal.effects.base``). The registries below are built from the modules found here, so the
model file (validation), the simulator (``nanocal.sim.plant``'s compile steps) and the diagnosis
(``nanocal.analysis.diagnose``'s candidates) share one definition and no list of effect names is
written anywhere else.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType

from nanocal.effects.base import SLOT_NAMES, EffectSpec, ParamSpec, check_module, validate_params

__all__ = ["ParamSpec", "EffectSpec", "SLOT_NAMES", "MODULES", "CATALOGUE", "EFFECT_NAMES", "validate_effect",
           "module_names"]


def module_names() -> list[str]:
    """The effect modules of this package, as found on disk (not the registry)."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if m.name != "base" and not m.name.startswith("_"))


def _load() -> dict[str, ModuleType]:
    mods = []
    for name in module_names():
        mod = importlib.import_module(f"{__name__}.{name}")
        check_module(mod)
        mods.append(mod)
    mods.sort(key=lambda m: (m.ORDER, m.SPEC.name))
    return {m.SPEC.name: m for m in mods}


#: effect name -> its module, in the catalogue's order (the order of the diagnosis's screening)
MODULES: dict[str, ModuleType] = _load()
CATALOGUE: dict[str, EffectSpec] = {name: m.SPEC for name, m in MODULES.items()}
EFFECT_NAMES: tuple[str, ...] = tuple(CATALOGUE)


def validate_effect(name: object, params: object, where: str) -> dict[str, float | str]:
    """Check one effect entry; return its parameters as floats (text for a choice).

    Raises ValueError with a message that names `where` (e.g. "effects[2]") and the problem.
    """
    if not isinstance(name, str) or name not in CATALOGUE:
        raise ValueError(f"{where}: unknown effect {name!r}; known effects: {', '.join(EFFECT_NAMES)}")
    return validate_params(CATALOGUE[name], params, where)
