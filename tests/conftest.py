"""pytest configuration; the shared helpers are in tests/helpers.py."""

from tests.helpers import CLI_TIMEOUT_S, run_cli  # noqa: F401  (kept importable from here)
