"""Exceptions that map to the exit codes of the contract.

InputError  -> exit 2: bad input or usage; the message names the culprit (file, column or
               parameter) in the library's own terms.
Failure     -> exit 1: the computation failed (no convergence, unstable loop, ...).

An InputError about one argument of a library function carries its name in ``parameter`` (e.g.
``amplitude_V``) and the message uses that name; the command layer rewords it with the option's
name on the command line, so a notebook reads "amplitude_V must be > 0 V" and a shell user the
option they typed.
"""

__all__ = ["NanocalError", "InputError", "Failure", "clipped"]

#: the longest name or value an error message shows whole [characters]
SHOWN_CHARS = 60
#: the longest error message shown whole [characters]
MESSAGE_CHARS = 1000


def clipped(message: str, limit: int = SHOWN_CHARS, total: int = MESSAGE_CHARS) -> str:
    """``message`` with every run of more than ``limit`` characters without a blank (a name, a key, a value
    taken from a file) shortened to its start, an ellipsis and its length, and the whole cut in its middle
    beyond ``total`` characters: a 100 000-character key is named, not echoed."""
    import re

    def short(m: "re.Match[str]") -> str:
        word = m.group(0)
        return f"{word[:limit]}… ({len(word)} characters)"

    text = re.sub(rf"[^\s;,'\"]{{{limit + 1},}}", short, str(message))
    if len(text) > total:
        half = total // 2
        text = f"{text[:half]} … ({len(text) - 2 * half} characters left out) … {text[-half:]}"
    return text


class NanocalError(Exception):
    """The base of nanocal's errors (InputError: bad input; Failure: a computation that failed)."""

    exit_code = 1


class InputError(NanocalError):
    """Bad input or usage. The message must name the culprit (file, column or parameter)."""

    exit_code = 2

    def __init__(self, message: str, *, parameter: str | tuple[str, ...] | None = None) -> None:
        super().__init__(message)
        self.parameter = parameter  # the parameter (or parameters) the message names


class Failure(NanocalError):
    """A computation that did not succeed (it is reported, never hidden)."""

    exit_code = 1
