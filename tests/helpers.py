"""Helpers shared by the test files (import as ``from tests.helpers import ...``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

#: the repository (the folder with pyproject.toml) and the test data copied into it
REPO = Path(__file__).resolve().parents[1]
TEST_DATA = REPO / "tests" / "data"
RESOURCES = REPO / "nanocal" / "resources"

# a guard against a hung run, far beyond any run's time on the slowest machine we use
CLI_TIMEOUT_S = 1800


def run_cli(args, cwd=None, *, check_rc: int | None = None, fresh: bool = False, **kw) -> subprocess.CompletedProcess:
    """`nanocal ARGS...` as a user runs it, output captured as text.

    By default the command runs in this process (nanocal.cli.main.main with ARGS, stdout and stderr
    captured, the working directory and sys.argv set as a fresh process has them): the CLI's own code
    from argument parsing to exit code, without the 2-3 s of imports a new interpreter pays. A fresh
    process instead where that is what the test is about: ``fresh=True``, any subprocess option
    (``env``, ``input``, ...), or NANOCAL_TESTS_FRESH=1 in the environment (every CLI test then as
    before). ``check_rc``: assert this exit code (the output is shown if it differs).
    """
    if fresh or set(kw) - {"timeout"} or os.environ.get("NANOCAL_TESTS_FRESH"):
        kw.setdefault("timeout", CLI_TIMEOUT_S)
        kw.setdefault("env", dict(os.environ))
        p = subprocess.run([sys.executable, "-m", "nanocal", *map(str, args)], cwd=cwd, capture_output=True,
                           text=True, **kw)
    else:
        p = _run_in_process([str(a) for a in args], cwd)
    if check_rc is not None:
        assert p.returncode == check_rc, (p.returncode, p.stdout, p.stderr)
    return p


def _run_in_process(args: list[str], cwd) -> subprocess.CompletedProcess:
    import contextlib
    import io

    import matplotlib.pyplot as plt

    from nanocal.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    here, argv = os.getcwd(), sys.argv
    try:
        os.chdir(cwd or here)
        sys.argv = ["nanocal", *args]
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(args)
            except SystemExit as exc:  # --help, --version: click exits
                rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        os.chdir(here)
        sys.argv = argv
        plt.close("all")
    return subprocess.CompletedProcess([sys.executable, "-m", "nanocal", *args], rc, out.getvalue(), err.getvalue())


def snapshot(folder: Path) -> list[tuple[str, bool, int]]:
    """Every path under ``folder`` with whether it is a folder and its size (to see what a run wrote)."""
    return sorted((str(p.relative_to(folder)), p.is_dir(), p.stat().st_size if p.is_file() else 0)
                  for p in Path(folder).rglob("*"))
