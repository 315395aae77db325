"""The layering of nanocal (docs/architecture.md, README "Architecture"), checked on the source.

Layers, top to bottom: cli -> commands -> report (the commands' reports; it imports only the base) -> workflows ->
analysis -> sim -> base (model, effects, flexure, signals, records, errors, fileio, plotting,
progress). A module imports only from its own layer or below; nothing of the library (workflows and below) imports
typer or rich, prints or writes to the terminal, or names a CLI flag (whole or in pieces); `from nanocal import X`
and importlib.import_module count as imports of their module; no function is over 100 lines outside the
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
#: report/ writes the commands' reports: the commands use it, and it uses only the base layer
RANKS = {"cli": 6, "commands": 5, "report": 4.5, "workflows": 4, "analysis": 3, "sim": 2}
BASE = {"model", "effects", "flexure", "signals", "records", "errors", "fileio", "plotting", "progress", "resources"}
COMMANDS_RANK = 5
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
MAX_LINES = 100
#: writes to the terminal that are not print()
TERMINAL_WRITES = {("sys", "stdout"), ("sys", "stderr"), ("sys", "__stdout__"), ("sys", "__stderr__")}


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


MODULES = _modules()


def _api_table() -> dict[str, str]:
    """The public API's names -> the module each comes from (nanocal/__init__.py's _API, read from the source)."""
    tree = ast.parse((ROOT / "__init__.py").read_text("utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(isinstance(t, ast.Name) and t.id == "_API" for t in targets):
                return {k: v[0] for k, v in ast.literal_eval(node.value).items()}
    raise AssertionError("nanocal/__init__.py has no _API table")


API = _api_table()


def rank(module: str) -> float | None:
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


def _dynamic_import(node: ast.Call) -> str | None:
    """The module of importlib.import_module("...") or __import__("...") with a constant name."""
    f = node.func
    name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
    if name in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant) \
            and isinstance(node.args[0].value, str):
        return node.args[0].value
    return None


def imports_in(module: str, source: str, is_pkg: bool = False) -> set[str]:
    """Every nanocal module (or external module) the source of ``module`` imports, lazily or not: plain and
    relative imports, ``from nanocal import X`` through the public API's table (X's own module),
    ``from matplotlib import pyplot`` as matplotlib.pyplot, and importlib.import_module("...")."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node, is_pkg)
            for a in node.names:
                full = f"{target}.{a.name}"
                if full in MODULES:  # `from nanocal.analysis import identify`: the module identify
                    out.add(full)
                elif target == "nanocal" and a.name in API:  # `from nanocal import calibrate`: where it comes from
                    out.add(API[a.name])
                elif not target.startswith("nanocal"):
                    out.update({target, full})  # `from matplotlib import pyplot`: matplotlib.pyplot too
                else:
                    out.add(target)  # a name of the package itself (`from nanocal.cli import app`)
        elif isinstance(node, ast.Call):
            dyn = _dynamic_import(node)
            if dyn:
                out.add(dyn)
    return out


def imports_of(module: str) -> set[str]:
    path = MODULES[module]
    return imports_in(module, path.read_text("utf-8"), path.name == "__init__.py")


def layer_violations(module: str, deps: set[str]) -> list[str]:
    r = rank(module)
    out = []
    for dep in deps:
        d = rank(dep) if dep.split(".")[0] == "nanocal" else None
        if d is None or dep == "nanocal":
            continue
        if d > r:
            out.append(f"{module} (layer {r}) imports {dep} (layer {d}): imports must go downward")
    return out


def _flag_pieces(node) -> bool:
    """A flag built from pieces: "--" + name, f"--{name}", "-" "-" ... (a string part that ends a dash run)."""
    if isinstance(node, ast.JoinedStr):
        first = node.values[0] if node.values else None
        return isinstance(first, ast.Constant) and isinstance(first.value, str) and first.value.endswith("--") \
            and first.value.strip("-") == ""
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        left = node.left
        return isinstance(left, ast.Constant) and isinstance(left.value, str) and left.value in ("--", "-")
    return False


def cli_violations(module: str, source: str, deps: set[str]) -> list[str]:
    """Below the commands: no typer/rich/click, no pyplot, no print or write to the terminal, no flag name."""
    out = []
    if {d.split(".")[0] for d in deps} & {"typer", "rich", "click"}:
        out.append(f"{module}: imports a CLI library")
    if "matplotlib.pyplot" in deps:
        out.append(f"{module}: imports matplotlib.pyplot (figures are plain matplotlib Figures, nanocal.plotting)")
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
            out.append(f"{module}:{node.lineno}: print() below the commands")
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute) \
                and isinstance(node.value.value, ast.Name) and (node.value.value.id, node.value.attr) in TERMINAL_WRITES:
            out.append(f"{module}:{node.lineno}: writes to {node.value.value.id}.{node.value.attr} below the commands")
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            found = FLAG.findall(node.value)
            if found:
                out.append(f"{module}:{node.lineno}: names the CLI flag(s) {found} in a string")
        if _flag_pieces(node):
            out.append(f"{module}:{node.lineno}: builds a CLI flag from pieces")
    return out


def test_every_module_is_in_a_layer():
    for m in MODULES:
        assert rank(m) is not None, m


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_go_only_downward(module):
    assert not layer_violations(module, imports_of(module))


#: the library (workflows and below): what a notebook uses; report/ writes what the commands' user reads
LIBRARY_RANK = 4


@pytest.mark.parametrize("module", sorted(m for m in MODULES if rank(m) <= LIBRARY_RANK))
def test_no_cli_below_the_commands(module):
    """No typer/rich import, no print or terminal write, no flag name in any string of a module below the commands."""
    assert not cli_violations(module, MODULES[module].read_text("utf-8"), imports_of(module))


def _compiled(node) -> bool:
    for d in node.decorator_list:
        f = d.func if isinstance(d, ast.Call) else d
        name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
        if name in ("njit", "jit", "vectorize", "guvectorize"):
            return True
    return False


def long_functions(module: str, source: str) -> list[str]:
    long = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _compiled(node):
            n = node.end_lineno - node.lineno + 1
            if n > MAX_LINES:
                long.append(f"{module}.{node.name}: {n} lines")
    return long


def test_no_function_over_100_lines_outside_the_compiled_kernels():
    long = [f for module, path in MODULES.items() for f in long_functions(module, path.read_text("utf-8"))]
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


PLANTED = [  # (module it pretends to be, its source, what the checks must say)
    ("nanocal.sim.planted", "def f():\n    from nanocal import calibrate\n    return calibrate()\n",
     "imports nanocal.workflows.calibrate"),
    ("nanocal.analysis.planted", "def f():\n    from matplotlib import pyplot\n    return pyplot.figure()\n",
     "matplotlib.pyplot"),
    ("nanocal.workflows.planted", "import sys\n\ndef f(x):\n    sys.stdout.write(str(x))\n", "writes to sys.stdout"),
    ("nanocal.analysis.planted", "import importlib\n\ndef f():\n    return importlib.import_module('nanocal.cli.app')\n",
     "imports nanocal.cli.app"),
    ("nanocal.records", "def f(name):\n    raise ValueError('--' + name + ' must be > 0')\n", "builds a CLI flag from pieces"),
    ("nanocal.records", "def f(name):\n    raise ValueError(f'--{name} must be > 0')\n", "builds a CLI flag from pieces"),
    ("nanocal.analysis.planted", "def f():\n    raise ValueError('--amplitude must be > 0')\n", "names the CLI flag"),
    ("nanocal.analysis.planted", "def f():\n    print('done')\n", "print() below the commands"),
    ("nanocal.sim.planted", "from ..analysis import identify\n", "imports nanocal.analysis.identify"),
    ("nanocal.report.planted", "from nanocal.commands import identify\n", "imports nanocal.commands.identify"),
    ("nanocal.model", "import typer\n", "imports a CLI library"),
]


@pytest.mark.parametrize("module, source, said", PLANTED, ids=[f"{m}:{said}" for m, _, said in PLANTED])
def test_each_planted_violation_is_found(tmp_path, module, source, said):
    """The checks above find each violation planted in a made-up module (written to a file and read back,
    as the real modules are)."""
    path = tmp_path / "planted.py"
    path.write_text(source, "utf-8")
    text = path.read_text("utf-8")
    deps = imports_in(module, text)
    found = layer_violations(module, deps) + (cli_violations(module, text, deps) if rank(module) <= LIBRARY_RANK else [])
    assert any(said in f for f in found), (said, found)


def test_a_clean_planted_module_passes_and_a_long_function_is_found():
    clean = "import math\n\nfrom nanocal.model import load\n\ndef f(x):\n    return math.sqrt(x)\n"
    deps = imports_in("nanocal.analysis.planted", clean)
    assert not layer_violations("nanocal.analysis.planted", deps)
    assert not cli_violations("nanocal.analysis.planted", clean, deps)
    body = "def f():\n" + "    x = 1\n" * 101
    assert long_functions("nanocal.analysis.planted", body) == ["nanocal.analysis.planted.f: 102 lines"]
    assert rank("nanocal.analysis.identify") < rank("nanocal.report.run") < rank("nanocal.commands.identify") \
        < rank("nanocal.cli.app")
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
