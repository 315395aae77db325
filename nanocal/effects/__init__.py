"""The effect catalogue: the extra physics a stage model can carry, one module per effect.

Every module of this package but ``base`` defines one effect of the CONTRACT vocabulary (what it
defines: ``nanocal.effects.base``); an installed package may add its own through the entry-point group
``nanocal.effects``. The registries below are built from the modules found, so the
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
           "module_names", "ENTRY_POINT_GROUP", "PLUGIN_FAILURES"]


def module_names() -> list[str]:
    """The effect modules of this package, as found on disk (not the registry)."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if m.name != "base" and not m.name.startswith("_"))


#: the entry-point group through which another package adds effects (CONTRACT revision 4): ``name =
#: "package.module"``, the module defining what ``nanocal.effects.base`` says an effect module defines
ENTRY_POINT_GROUP = "nanocal.effects"


def _plugins(known: set[str]) -> tuple[list[ModuleType], dict[str, str]]:
    """The effect modules installed packages add through ENTRY_POINT_GROUP, and for each entry point that
    could not be used, why (it does not load, is not an effect module, or names an effect nanocal has)."""
    from importlib.metadata import entry_points

    mods, failed = [], {}
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        where = f"the effect {ep.name!r} of entry point {ep.value!r} (group {ENTRY_POINT_GROUP!r})"
        try:
            mod = importlib.import_module(ep.value)
            check_module(mod)
        except Exception as exc:  # a broken package must not break nanocal: a model naming it is refused
            failed[ep.name] = f"{where} does not load: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            continue
        if mod.SPEC.name in known:
            failed[ep.name] = f"{where} is not loaded: nanocal has an effect {mod.SPEC.name!r} already"
            continue
        known.add(mod.SPEC.name)
        mods.append(mod)
    return mods, failed


def _load() -> tuple[dict[str, ModuleType], dict[str, str]]:
    mods = []
    for name in module_names():
        mod = importlib.import_module(f"{__name__}.{name}")
        check_module(mod)
        mods.append(mod)
    added, failed = _plugins({m.SPEC.name for m in mods})
    mods += added
    mods.sort(key=lambda m: (m.ORDER, m.SPEC.name))
    return {m.SPEC.name: m for m in mods}, failed


#: effect name -> its module, in the catalogue's order (the order of the diagnosis's screening): the modules
#: of this package and those installed packages add (ENTRY_POINT_GROUP)
MODULES: dict[str, ModuleType]
#: entry-point name -> why it could not be used
PLUGIN_FAILURES: dict[str, str]
MODULES, PLUGIN_FAILURES = _load()
CATALOGUE: dict[str, EffectSpec] = {name: m.SPEC for name, m in MODULES.items()}
EFFECT_NAMES: tuple[str, ...] = tuple(CATALOGUE)


def validate_effect(name: object, params: object, where: str) -> dict[str, float | str]:
    """Check one effect entry; return its parameters as floats (text for a choice).

    Raises ValueError with a message that names `where` (e.g. "effects[2]") and the problem: an effect
    that is neither nanocal's nor added by an installed package is "not installed".
    """
    if isinstance(name, str) and name in PLUGIN_FAILURES:
        raise ValueError(f"{where}: {PLUGIN_FAILURES[name]}")
    if not isinstance(name, str) or name not in CATALOGUE:
        raise ValueError(f"{where}: unknown effect {name!r} (not nanocal's, and no installed package adds it "
                         f"through the entry-point group {ENTRY_POINT_GROUP!r}); known effects: {', '.join(EFFECT_NAMES)}")
    return validate_params(CATALOGUE[name], params, where)
