"""The entry point of the nanocal command line: every outcome mapped to the contract's exit codes and one
`error:` line (nanocal.cli.app holds the commands)."""

from __future__ import annotations

import sys

import typer

from nanocal.cli.app import app
from nanocal.errors import NanocalError, clipped


# ---- entry point ---------------------------------------------------------------------------
def _click_exceptions():
    """The click exception module typer uses (recent typer vendors click as typer._click)."""
    try:
        from typer._click import exceptions
    except ImportError:  # older typer on top of click
        from click import exceptions
    return exceptions


def main(argv: list[str] | None = None) -> int:
    """Entry point: maps every outcome to the contract's exit codes and one `error:` line.

    NANOCAL_DEBUG=1 re-raises unexpected exceptions with their traceback.
    """

    from nanocal.report.run import install_signal_handlers

    install_signal_handlers()  # SIGTERM/SIGHUP unwind like Ctrl-C: partial reports get INCOMPLETE
    _displayable_streams()
    _say_when_kernels_compile()
    args = sys.argv[1:] if argv is None else argv
    click_exc = _click_exceptions()
    abort = getattr(click_exc, "Abort", None) or getattr(typer, "Abort", KeyboardInterrupt)
    if not args:
        args = ["--help"]
    try:
        rv = app(args=args, prog_name="nanocal", standalone_mode=False)
        code = rv if isinstance(rv, int) else 0
        if code == 130:  # typer turns a KeyboardInterrupt (Ctrl-C, or SIGTERM's Terminated) into 130, silently
            print(_interrupted(), file=sys.stderr)
    except NanocalError as exc:  # one line, and never a 100 kB one (a name taken from a file is shortened)
        print(f"error: {clipped(str(exc), 1000, 4000)}".replace("\n", " "), file=sys.stderr)
        code = exc.exit_code
    except click_exc.UsageError as exc:
        print(f"error: {_usage_message(exc.format_message())}".replace("\n", " "), file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, abort):
        print(_interrupted(), file=sys.stderr)
        code = 130
    except OSError as exc:  # the file system refused a write: say which and why, in one line
        said = _file_system_error(exc)
        if said is None:
            return _internal_error(exc, argv)
        print(f"error: {said[0]}", file=sys.stderr)
        code = said[1]
    except Exception as exc:  # a bug: say so in one line, never a traceback
        return _internal_error(exc, argv)
    return _exit(code, argv)


def _internal_error(exc: BaseException, argv) -> int:
    import os

    from nanocal.report.run import received_signal

    if received_signal() is not None:  # the signal surfaced as another exception
        print(_interrupted(), file=sys.stderr)
        return _exit(130, argv)
    if os.environ.get("NANOCAL_DEBUG"):
        raise exc
    print(f"error: internal error ({type(exc).__name__}: {exc}); rerun with NANOCAL_DEBUG=1 for the traceback"
          .replace("\n", " "), file=sys.stderr)
    return _exit(1, argv)


#: errors of the file system that are the place's, not nanocal's: (errno names, exit code, what to say)
_FILE_SYSTEM_ERRORS = (
    (("ENOSPC", "EDQUOT"), 1, "no space left on the device"),
    (("EROFS",), 2, "the file system is read-only"),
    (("EACCES", "EPERM"), 2, "permission denied"),
)


def _file_system_error(exc: OSError) -> tuple[str, int] | None:
    """(the one line, the exit code) for a write the file system refused (full, read-only, not permitted), or None."""
    import errno

    for names, code, what in _FILE_SYSTEM_ERRORS:
        if exc.errno in {getattr(errno, n) for n in names if hasattr(errno, n)}:
            where = f" ({exc.filename})" if exc.filename else ""
            return f"{what}{where}: the run stopped, and its report was not finished", code
    return None


#: what the first run after an install says when it builds the compiled kernels (measured: benchmarks and README)
COMPILE_NOTICE = ("nanocal: building the compiled simulation kernels (once after an install or upgrade; "
                  "about 1 min on a 2-core machine, each kernel when a command first needs it); later runs load them "
                  "in about a second")


def _say_when_kernels_compile() -> None:
    from nanocal.progress import on_kernel_compile

    on_kernel_compile(lambda name: print(COMPILE_NOTICE, file=sys.stderr, flush=True))


def _usage_message(text: str) -> str:
    """The parser's message in nanocal's wording: "--intersample must be one of zoh, foh, got 'cubic'"
    rather than "Invalid value for '--intersample': Value error, 'cubic' is not one of 'zoh', 'foh'."."""
    import re

    m = re.match(r"Invalid value for '([^']+)': (?:Value error, )?'(.*)' is not one of (.*?)\.?$", text.strip(), re.S)
    if m:
        choices = ", ".join(c.strip().strip("'") for c in m.group(3).split(","))
        return f"{m.group(1)} must be one of {choices}, got '{m.group(2)}'"
    return text.replace("Value error, ", "")


def _interrupted() -> str:
    """The one line of an interrupted run (Ctrl-C, or the SIGTERM/SIGHUP that became one)."""
    import signal

    from nanocal.report.run import received_signal

    sig = received_signal()
    try:
        name = signal.Signals(sig).name if sig is not None else "SIGINT"
    except ValueError:
        name = f"signal {sig}"
    return f"error: interrupted ({name})"


def _displayable_streams() -> None:
    """Let stdout and stderr print any file name: the bytes of a name that is not UTF-8 (held as
    lone surrogates by Python, e.g. b"\\xff") are written back as they were, instead of failing with
    UnicodeEncodeError after the run's files were written; other unencodable text is escaped."""
    import codecs

    def display(exc):
        if isinstance(exc, UnicodeEncodeError):
            bad = exc.object[exc.start:exc.end]
            name = "surrogateescape" if all("\udc80" <= c <= "\udcff" for c in bad) else "backslashreplace"
            return codecs.lookup_error(name)(exc)
        raise exc

    try:
        codecs.lookup_error("nanocal-display")
    except LookupError:
        codecs.register_error("nanocal-display", display)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.reconfigure(errors="nanocal-display")
        except (AttributeError, ValueError, OSError):  # not a text stream we may reconfigure (a test's capture)
            pass


def _exit(code: int, argv) -> int:
    from nanocal.report.run import received_signal

    if code == 130 and received_signal() is not None:
        code = 128 + received_signal()  # 143 for SIGTERM, as a shell reports it
    if argv is None:
        sys.exit(code)
    return code


__all__ = ["main", "COMPILE_NOTICE"]
