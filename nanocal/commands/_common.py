"""What every command shares: the model and records it reads, the output checks, and the
rewording of library errors into the CLI's option names.

Library functions name their parameters (``amplitude_V must be > 0 V``, with
``InputError.parameter = "amplitude_V"``); :func:`command` rewords such an error with the option
the user typed (``--amplitude must be > 0 V``). ``PARAMETER_FLAGS`` is the one table of those
names; a command adds its own where a parameter is spelled differently on its command line.
"""

from __future__ import annotations

import functools
import inspect
from pathlib import Path
from typing import Callable, Iterable

from nanocal.errors import InputError

#: library parameter name -> CLI option, for the rewording of library errors
PARAMETER_FLAGS: dict[str, str] = {
    "offset": "--offset",
    "keep_stiffness": "--keep-stiffness",
    "observer_force": "--observer-force",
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
    "data": "--data",
    "rig": "--rig",
    # base layer (signals, records, flexure)
    "amplitude": "--amplitude",
    "f_min_Hz": "--f0",
    "f_max_Hz": "--f1",
    "levels": "--levels",
    "max_rate": "--rate-limit",
    "law_name": "--law",
    "generic": "--generic",
    "mat_columns": "--mat-columns",
    "columns": "--columns",
    "time_unit": "--time-unit",
    "position_unit": "--position-unit",
    "voltage_unit": "--voltage-unit",
    "window": "--window",
    "detrend": "--detrend",
    "unusual_stage": "--unusual-stage",
    "accept_low_snr": "--accept-low-snr",
    "resample": "--resample",
    "comment": "--comment",
    "skip_rows": "--skip-rows",
    "sep": "--sep",
    "decimal": "--decimal",
}


def reword(exc: InputError, flags: dict[str, str]) -> InputError:
    """The same error with its library parameter names replaced by the CLI options (if they have one)."""
    import re

    names = exc.parameter if isinstance(exc.parameter, tuple) else (exc.parameter,)
    names = [n for n in names if n and n in flags]
    if not names:
        return exc
    text = str(exc)
    for name in names:
        # the name as a word of its own, never inside a path or file name ("generic_dir/generic.csv")
        if f"{name}=True" in text:  # "pass generic=True" -> "pass --generic"
            text = text.replace(f"{name}=True", flags[name])
            continue
        pattern = rf"(?<![\w.\\-])(?<![A-Za-z_]/){re.escape(name)}(?![\w-]|\.\w|/)"
        # every hint, wherever a message of several problems names it: "pass generic", "map with columns",
        # and a second option with its value after a first ("pass sep ';' and decimal ','")
        hints = (rf"(?<=\bpass ){pattern}|(?<=\bwith ){pattern}"
                 rf"|(?<=\band ){pattern}(?= '[^']*'| N\b| {_VALUE_WORDS}\b)")  # "pass sep ';' and decimal ','"
        if re.search(hints, text):
            text = re.sub(hints, flags[name], text)
        elif re.search(pattern, text):
            text = re.sub(pattern, flags[name], text, count=1)
        else:
            text = f"{flags[name]}: {text}"
    return InputError(text)


#: the values of the reading options a hint may give after the option's name (what makes the name a hint)
_VALUE_WORDS = "(?:s|ms|us|m|mm|um|nm|V|mV)"


#: arguments of a command's run that are not part of what it computes (not recorded for a re-run)
UNRECORDED_ARGUMENTS = ("argv", "progress")


def command(extra_flags: dict[str, str] | None = None) -> Callable:
    """Decorator of a command's ``run`` (keyword arguments only).

    Library InputErrors leave it worded for the CLI, and the call (the command's name and its
    arguments) is recorded in the run.json of the report it writes, so that ``nanocal rerun``
    replays it through this layer.
    """
    flags = {**PARAMETER_FLAGS, **(extra_flags or {})}

    def wrap(fn: Callable) -> Callable:
        name = fn.__module__.rpartition(".")[2].replace("_", "-")

        @functools.wraps(fn)
        def run(**kwargs):
            from nanocal.fileio import to_jsonable
            from nanocal.report.run import CALL

            try:  # the call as it runs: the defaults too, so that a re-run does not depend on them
                bound = inspect.signature(fn).bind(**kwargs)
                bound.apply_defaults()
                called = bound.arguments
            except TypeError:
                called = kwargs  # the call itself raises the TypeError below
            args = {k: v for k, v in called.items() if k not in UNRECORDED_ARGUMENTS}
            token = CALL.set({"command": name, "arguments": to_jsonable(args)})
            try:
                return fn(**kwargs)
            except InputError as exc:
                new = reword(exc, flags)
                if new is exc:
                    raise
                raise new from None
            finally:
                CALL.reset(token)

        run.command_name = name
        return run

    return wrap


def model_input(model_file: Path | None):
    """(the model of ``--model`` or the thesis rig, [its path] as a run input)."""
    from nanocal.model import load_or_default

    model = load_or_default(model_file)
    return model, ([Path(model_file)] if model_file is not None else [])


def parse_mat_columns(text: str | None, option: str = "--mat-columns") -> dict[str, str] | None:
    """`--mat-columns time_s=t,voltage_V=u` -> {"time_s": "t", "voltage_V": "u"} (also `--columns`)."""
    if not text:
        return None
    out = {}
    for item in text.split(","):
        name, sep, var = item.partition("=")
        if not sep or not name.strip() or not var.strip():
            what = "variable" if option == "--mat-columns" else "NAME (a file column or .mat variable)"
            raise InputError(f"{option}: expected column={what} pairs separated by commas, e.g. "
                             f"time_s=t,voltage_V=u,position_m=y; got {item!r}")
        if name.strip() in out:
            raise InputError(f"{option}: column {name.strip()!r} is mapped twice")
        out[name.strip()] = var.strip()
    return out


def parse_window(text: str | None) -> tuple[float | None, float | None] | None:
    """`--window START:STOP` (seconds of the record's own time, either side may be empty) -> (start, stop)."""
    import math

    if text is None:
        return None
    shape = ("--window must be START:STOP in seconds of the record's own time, either side may be empty "
             f"(e.g. 2:10, :5 or 1.5:); got {text!r}")
    if not isinstance(text, str) or text.count(":") != 1:
        raise InputError(shape)
    bounds = []
    for side in text.split(":"):
        side = side.strip()
        if not side:
            bounds.append(None)
            continue
        try:
            v = float(side)
        except ValueError:
            raise InputError(shape) from None
        if not math.isfinite(v):
            raise InputError(shape)
        bounds.append(v)
    return bounds[0], bounds[1]


#: the reading options of every command that reads records (CONTRACT "Reading options") and their
#: defaults, as the CLI passes them in one JSON-serialisable bundle (``reading``): the texts of
#: --columns and --window, the choices of --time-unit, --position-unit, --voltage-unit (None: the units row's,
#: else m and V) and --detrend, the flag --resample
READING_DEFAULTS: dict = {"columns": None, "time_unit": "s", "window": None, "detrend": "none", "resample": False,
                          "comment": None, "skip_rows": 0, "sep": ",", "decimal": ".", "position_unit": None,
                          "voltage_unit": None}


def reading_options(reading: dict | None) -> dict:
    """The ``reading`` bundle checked and parsed into read_record's keyword arguments."""
    if reading is None:
        reading = {}
    if not isinstance(reading, dict) or set(reading) - set(READING_DEFAULTS):
        extra = sorted(set(reading) - set(READING_DEFAULTS)) if isinstance(reading, dict) else reading
        raise InputError(f"reading options must be {', '.join(READING_DEFAULTS)}; got {extra!r}")
    opts = {**READING_DEFAULTS, **reading}
    for key in ("columns", "window"):
        if opts[key] is not None and not isinstance(opts[key], str):
            raise InputError(f"{PARAMETER_FLAGS[key]} must be text, got {opts[key]!r}")
    if not isinstance(opts["resample"], bool):
        raise InputError(f"--resample must be true or false, got {opts['resample']!r}")
    return {"columns": parse_mat_columns(opts["columns"], "--columns"), "time_unit": opts["time_unit"],
            "window": parse_window(opts["window"]), "detrend": opts["detrend"], "resample": opts["resample"],
            "comment": opts["comment"], "skip_rows": opts["skip_rows"], "sep": opts["sep"], "decimal": opts["decimal"],
            "position_unit": opts["position_unit"], "voltage_unit": opts["voltage_unit"]}


def refuse_reading_options(reading: dict | None, mat_columns: str | None, why: str) -> None:
    """Refuse reading options (and --mat-columns) given to a run that reads no record: ``why`` says
    what the run does instead (e.g. "--simulate simulates the steps"); silently ignored they would
    look as if they had been applied."""
    given = [PARAMETER_FLAGS[k] for k, v in {**READING_DEFAULTS, **(reading or {})}.items()
             if k in READING_DEFAULTS and v != READING_DEFAULTS[k]]
    if mat_columns:
        given.append("--mat-columns")
    if given:
        raise InputError(f"{', '.join(given)}: reading options apply to measured records, and this run reads none "
                         f"({why})")


def with_observer_force(model, observer_force: str | None) -> tuple[object, str | None]:
    """(the model with the observer's force input the user chose, a warning or None).

    ``observer_force`` is "commanded", "applied" or None (keep the model's); the warning says when
    the choice changes nothing because the controller estimates the velocity by the derivative.
    """
    if observer_force is None:
        return model, None
    model = model.with_controller(observer_force=observer_force)  # refuses an unknown choice
    if model.controller.velocity == "derivative":
        return model, (f"--observer-force {observer_force} changes nothing: the controller estimates the velocity by "
                       "the backward difference (velocity = \"derivative\"), which has no force input")
    return model, None


def lowest_natural_frequency_Hz(model) -> float | None:
    """The lowest natural frequency of ``model`` [Hz] (nanocal.records.lowest_natural_frequency_Hz)."""
    from nanocal.records import lowest_natural_frequency_Hz as lowest

    return lowest(model)


def read_records(files: Iterable, kind: str, *, generic: bool, mat_columns: str | None,
                 reading: dict | None = None, model=None, model_name: str = "the model"):
    """Read and check every record (a refusal names the file) with the reading options ``reading``
    (see READING_DEFAULTS); ``--mat-columns`` maps .mat variables (the older name of --columns).

    With ``model``, a record whose sample rate is implausible for it (below 5 times its lowest
    natural frequency; ``model_name`` names it in the message) is refused, unless ``generic``."""
    from nanocal import records

    files = list(files)
    opts = reading_options(reading)
    mapping = parse_mat_columns(mat_columns)
    if mapping and opts["columns"]:
        raise InputError("--columns and --mat-columns both given; --mat-columns is the older name of --columns "
                         "(for .mat files), give one of them")
    if mapping and not any(Path(f).suffix.lower() == ".mat" for f in files):
        raise InputError("--mat-columns applies to .mat files only; none was given")
    out = [records.read_record(f, kind, generic=generic,
                               mat_columns=mapping if Path(f).suffix.lower() == ".mat" else None, **opts)
           for f in files]
    if model is not None:
        f0 = records.lowest_natural_frequency_Hz(model)
        for rec in out:
            records.check_sample_rate(rec, f0, time_unit=opts["time_unit"], what=model_name)
    return out


def reading_report(run, recs) -> list[dict]:
    """What reading did to each record, in the report (a text per processed record, a warning for
    each of the records' warnings), and the same for the results: [{"file", "processing"}]."""
    out = []
    for rec in recs:
        if rec.processing:
            run.add_text(f"Reading {rec.source}", "\n".join(f"- {line}" for line in rec.processing))
        for w in rec.warnings:
            run.add_warning(f"{rec.source}: {w}")
        out.append({"file": rec.source, "processing": list(rec.processing)})
    return out


def place(d: dict, after: str | None, /, **items) -> dict:
    """A copy of d with ``items`` right after the key ``after`` (first when None; last when d has no
    such key): the command's own keys (the files it wrote, seed, report) where its JSON has them."""
    out = dict(items) if after is None else {}
    for key, value in d.items():
        if key not in items:
            out[key] = value
        if key == after:
            out.update(items)
    if after is not None and after not in d:
        out.update(items)
    return out


def place_before(d: dict, before: str, /, **items) -> dict:
    """A copy of d with ``items`` right before the key ``before`` (last when d has no such key)."""
    keys = [k for k in d if k not in items]
    if before not in keys:
        return place(d, keys[-1] if keys else None, **items)
    i = keys.index(before)
    return place(d, keys[i - 1] if i else None, **items)


#: the longest file name (one path component) the file systems nanocal writes to allow [bytes]
MAX_NAME_BYTES = 255


def check_new_file(out, option: str = "--out") -> None:
    """A file to write (any kind): a name the file system can hold, and not there yet (nanocal never overwrites)."""
    import os

    if out is None:
        return
    out = Path(out)
    n = len(os.fsencode(out.name))
    if n > MAX_NAME_BYTES:
        raise InputError(f"{option}: the file name is {n} bytes long, more than the {MAX_NAME_BYTES} a file name may "
                         f"have; choose a shorter one")
    if out.is_symlink() and not out.exists():
        raise InputError(f"{option} {out}: is a symbolic link to {os.readlink(out)}, which does not exist; nanocal "
                         "writes a new file under the name given, never through a link — choose another name")
    if out.is_dir():
        raise InputError(f"{option} {out}: is a folder; give the name of the file to write")
    if os.path.lexists(out):
        raise InputError(f"{option} {out}: already exists; nanocal never overwrites files — choose another name")
    check_writable_folder(out.parent, f"{option} {out}")


def check_writable_folder(folder, what: str) -> None:
    """Refuse, before any work, a destination whose folder cannot take a new file: the nearest folder that
    exists (the missing ones are created) must be a folder nanocal may write in (os.access: also a read-only
    file system for root)."""
    import os

    folder = Path(folder).absolute()
    existing = next((p for p in [folder, *folder.parents] if os.path.lexists(p)), None)
    if existing is None:
        return
    if not existing.is_dir():
        raise InputError(f"{what}: {existing} is not a folder, so nothing can be written under it")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"{what}: the folder {existing} is not writable (permission denied or a read-only file "
                         "system); choose another place")


def check_out_path(out: Path, option: str = "--out") -> None:
    """A record to write: .csv or .parquet, a name the file system can hold, and not there yet."""
    out = Path(out)
    if out.suffix.lower() not in (".csv", ".parquet"):
        raise InputError(f"{option} {out}: unknown extension {out.suffix!r}; use .csv or .parquet")
    check_new_file(out, option)
