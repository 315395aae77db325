"""Exceptions that map to the exit codes of the contract.

InputError  -> exit 2: bad input or usage; the message names the file or option.
Failure     -> exit 1: the computation failed (no convergence, unstable loop, ...).
"""


class NanocalError(Exception):
    exit_code = 1


class InputError(NanocalError):
    """Bad input or usage. The message must name the culprit (file, column or option)."""

    exit_code = 2


class Failure(NanocalError):
    """A computation that did not succeed (it is reported, never hidden)."""

    exit_code = 1
