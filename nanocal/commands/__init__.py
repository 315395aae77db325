"""Command layer: one module per command; options in, report folder out.

Each module has ``run(**options)`` (decorated with ``_common.command``); ``COMMANDS`` maps the
command's name on the command line to its module, for the CLI and for ``rerun``.
"""

__all__ = ["COMMANDS", "command_module"]

COMMANDS = {
    "range": "range", "simulate": "simulate", "check": "check", "step": "step", "tune-pid": "tune_pid",
    "tune-feedforward": "tune_feedforward", "cross-coupling": "cross_coupling", "chirp-test": "chirp_test",
    "prbs-test": "prbs_test", "identify": "identify", "diagnose": "diagnose", "calibrate": "calibrate",
    "bench": "bench", "rerun": "rerun", "compare": "compare", "batch": "batch",
}


def command_module(name: str):
    """The module of command ``name`` (imported on demand: the CLI's --help stays fast)."""
    import importlib

    return importlib.import_module(f"nanocal.commands.{COMMANDS[name]}")
