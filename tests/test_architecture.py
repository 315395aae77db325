"""The layering of nanocal (docs/architecture.md, README "Architecture"), checked on the source.

Layers, top to bottom: cli -> commands (and report, which only the commands use) -> workflows ->
analysis -> sim -> base (model, effects, flexure, signals, records, errors, fileio, plotting,
progress). A module imports only from its own layer or below; nothing below the commands imports
typer or rich, prints, or names a CLI flag in a string; no function is over 100 lines outside the
compiled kernels; no import cycle.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "nanocal"
RANKS = {"cli": 6, "commands": 5, "report": 5, "workflows": 4, "analysis": 3, "sim": 2}
BASE = {"model", "effects", "flexure", "signals", "records", "errors", "fileio", "plotting", "progress", "resources"}
COMMANDS_RANK = 5
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
MAX_LINES = 100


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


MODULES = _modules()


def rank(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "nanocal":
        return None
    if len(parts) == 1:
        return 7  # the package itself: the public API, imported lazily from every layer
    if parts[1] in RANKS:
        return RANKS[parts[1]]
    if parts[1] in BASE:
        return 1
    if parts[1] == "__main__":
        return 7
    raise AssertionError(f"{module}: not in any layer of docs/architecture.md")


def _resolve(module: str, node: ast.ImportFrom, is_pkg: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(module: str) -> set[str]:
    """Every nanocal module (or external top-level package) ``module`` imports, lazily or not."""
    path = MODULES[module]
    tree = ast.parse(path.read_text("utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node, path.name == "__init__.py")
            subs = {f"{target}.{a.name}" for a in node.names} & set(MODULES)
            # `from nanocal.analysis import identify` imports the module identify; names of the
            # package itself (`from nanocal.cli import app`) import the package
            out |= subs
            if len(subs) < len(node.names):
                out.add(target)
    return out


def test_every_module_is_in_a_layer():
    for m in MODULES:
        assert rank(m) is not None, m


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_go_only_downward(module):
    r = rank(module)
    for dep in imports_of(module):
        d = rank(dep)
        if d is None or dep == "nanocal":
            continue
        assert d <= r, f"{module} (layer {r}) imports {dep} (layer {d}): imports must go downward"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if rank(m) < COMMANDS_RANK))
def test_no_cli_below_the_commands(module):
    """No typer/rich import, no print, no flag name in any string of a module below the commands."""
    deps = imports_of(module)
    assert not {d.split(".")[0] for d in deps} & {"typer", "rich", "click"}, module
    assert "matplotlib.pyplot" not in deps, f"{module}: figures are plain matplotlib Figures (nanocal.plotting)"
    tree = ast.parse(MODULES[module].read_text("utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
            raise AssertionError(f"{module}:{node.lineno}: print() below the commands")
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            found = FLAG.findall(node.value)
            assert not found, f"{module}:{node.lineno}: names the CLI flag(s) {found} in a string"


def _compiled(node) -> bool:
    for d in node.decorator_list:
        f = d.func if isinstance(d, ast.Call) else d
        name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
        if name in ("njit", "jit", "vectorize", "guvectorize"):
            return True
    return False


def test_no_function_over_100_lines_outside_the_compiled_kernels():
    long = []
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text("utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _compiled(node):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_LINES:
                    long.append(f"{module}.{node.name}: {n} lines")
    assert not long, long


def test_no_import_cycle():
    graph = {m: {d for d in imports_of(m) if d in MODULES and d != "nanocal" and d != m} for m in MODULES}
    graph["nanocal"] = set()  # the API imports lazily, on first use of a name
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in graph[m]:
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)


def test_importing_the_api_and_the_cli_stays_light():
    """`import nanocal` and the CLI's module load neither numpy nor matplotlib (--help stays fast)."""
    code = ("import sys, nanocal, nanocal.cli; "
            "print(sorted(m for m in ('numpy', 'scipy', 'matplotlib', 'numba', 'pandas') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]", out


def test_the_layer_rules_can_fail(tmp_path):
    """The checks above find what they look for (on a made-up module)."""
    tree = ast.parse('def f():\n    raise ValueError("--amplitude must be > 0")\n')
    assert any(FLAG.findall(n.value) for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str))
    assert rank("nanocal.analysis.identify") < rank("nanocal.commands.identify") < rank("nanocal.cli.app")
    assert rank("nanocal.sim.kernels") > rank("nanocal.model")


def test_every_package_is_in_the_wheel():
    """pyproject.toml's [tool.setuptools] packages lists every package of nanocal/ (a folder with an
    __init__.py): a package left out installs without it, and only a non-editable install shows that."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib

    listed = set(tomllib.loads((ROOT.parent / "pyproject.toml").read_text("utf-8"))["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT.parent).parts) for p in ROOT.rglob("__init__.py")}
    assert found <= listed, sorted(found - listed)
