"""What every command shares: the model and records it reads, the output checks, and the
rewording of library errors into the CLI's option names.

Library functions name their parameters (``amplitude_V must be > 0 V``, with
``InputError.parameter = "amplitude_V"``); :func:`command` rewords such an error with the option
the user typed (``--amplitude must be > 0 V``). ``PARAMETER_FLAGS`` is the one table of those
names; a command adds its own where a parameter is spelled differently on its command line.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable, Iterable

from nanocal.errors import InputError

#: library parameter name -> CLI option, for the rewording of library errors
PARAMETER_FLAGS: dict[str, str] = {
    "amplitude_V": "--amplitude",
    "amplitude_m": "--amplitude",
    "duration_s": "--duration",
    "rise_s": "--rise",
    "start_s": "--start",
    "target_m": "--target",
    "targets_m": "--targets",
    "levels_V": "--levels",
    "dwell_s": "--dwell",
    "f0_Hz": "--f0",
    "f1_Hz": "--f1",
    "rate_Hz_per_s": "--rate",
    "direction": "--direction",
    "frequency_Hz": "--frequency",
    "order": "--order",
    "bit_period_s": "--bit-period",
    "periods": "--periods",
    "seed": "--seed",
    "rate_limit_mps": "--rate-limit",
    "law": "--law",
    "rule": "--rule",
    "ultimate_gain": "--ultimate-gain",
    "ultimate_period_s": "--ultimate-period",
    "kp": "--kp",
    "ki": "--ki",
    "kd": "--kd",
    "newton_gain": "--newton-gain",
    "max_effects": "--max-effects",
    "intersample": "--intersample",
    "model": "--model",
    "validation": "--validation",
    "keep_stiffness": "--keep-stiffness",
    "coupling_scale": "--coupling-scale",
    "y_values_m": "--y-values",
    "x_targets_m": "--x-targets",
    "closed_loop": "--closed-loop",
    "rig_mass_kg": "--rig-mass",
    "rig_damping_Ns_per_m": "--rig-damping",
    "rig_resonance_Hz": "--rig-resonance",
}


def reword(exc: InputError, flags: dict[str, str]) -> InputError:
    """The same error with its library parameter name replaced by the CLI option (if it has one)."""
    name = exc.parameter
    if not name or name not in flags:
        return exc
    text = str(exc)
    new = InputError(text.replace(name, flags[name], 1) if name in text else f"{flags[name]}: {text}")
    new.__cause__ = exc.__cause__
    return new


def command(extra_flags: dict[str, str] | None = None) -> Callable:
    """Decorator of a command's ``run``: library InputErrors leave it worded for the CLI."""
    flags = {**PARAMETER_FLAGS, **(extra_flags or {})}

    def wrap(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def run(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except InputError as exc:
                new = reword(exc, flags)
                if new is exc:
                    raise
                raise new from None

        return run

    return wrap


def model_input(model_file: Path | None):
    """(the model of ``--model`` or the thesis rig, [its path] as a run input)."""
    from nanocal.model import load_or_default

    model = load_or_default(model_file)
    return model, ([Path(model_file)] if model_file is not None else [])


def parse_mat_columns(text: str | None) -> dict[str, str] | None:
    """`--mat-columns time_s=t,voltage_V=u` -> {"time_s": "t", "voltage_V": "u"}."""
    if not text:
        return None
    out = {}
    for item in text.split(","):
        name, sep, var = item.partition("=")
        if not sep or not name.strip() or not var.strip():
            raise InputError(f"--mat-columns: expected column=variable pairs separated by commas, got {item!r}")
        out[name.strip()] = var.strip()
    return out


def read_records(files: Iterable, kind: str, *, generic: bool, mat_columns: str | None):
    """Read and check every record (a refusal names the file); ``--mat-columns`` maps .mat variables."""
    from nanocal import records

    files = list(files)
    mapping = parse_mat_columns(mat_columns)
    if mapping and not any(Path(f).suffix.lower() == ".mat" for f in files):
        raise InputError("--mat-columns applies to .mat files only; none was given")
    return [records.read_record(f, kind, generic=generic,
                                mat_columns=mapping if Path(f).suffix.lower() == ".mat" else None)
            for f in files]


def check_out_path(out: Path, option: str = "--out") -> None:
    """A record to write: .csv or .parquet, and not there yet (nanocal never overwrites)."""
    out = Path(out)
    if out.suffix.lower() not in (".csv", ".parquet"):
        raise InputError(f"{option} {out}: unknown extension {out.suffix!r}; use .csv or .parquet")
    if out.exists():
        raise InputError(f"{option} {out}: already exists; nanocal never overwrites files — choose another name")
