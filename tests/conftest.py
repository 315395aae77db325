"""Shared test helpers."""

from __future__ import annotations

import os
import subprocess
import sys

# a guard against a hung run, far beyond any run's time on the slowest machine we use
CLI_TIMEOUT_S = 1800


def run_cli(*args: str, cwd=None, **kw) -> subprocess.CompletedProcess:
    """`nanocal ARGS...` as a user runs it (a fresh process), output captured as text."""
    return subprocess.run([sys.executable, "-m", "nanocal", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=CLI_TIMEOUT_S, env=dict(os.environ), **kw)
