"""Re-run a finished report from its run.json and say whether the results are the same.

``nanocal rerun RUN_JSON`` (the CLI calls :func:`rerun_command`):

1. reads the report's ``run.json`` (the command line, the inputs with their SHA-256, the seed,
   the results) and refuses it (InputError, exit 2) if it is not a complete nanocal run record;
2. checks that every recorded input still exists with the recorded SHA-256 (InputError naming the
   file that is missing or has changed);
3. replays the recorded call (``call`` in run.json: the command and its arguments, as the command
   layer received them) in-process through that command's ``run`` inside a new folder
   (``--report-dir`` or ``reports/<UTC time>-rerun-<id>/``): the re-run's report is its
   ``report/`` sub-folder and every output the call names (``out``, ``export_only``) gets the same
   file name inside the new folder, so nothing is overwritten and nothing is written outside it
   (the inputs are passed by absolute path; the working directory is not changed). A refusal of the
   replayed command (InputError) is a refusal of the re-run; any other failure is a Failure;
4. compares the new results and output files with the recorded ones: numbers equal within 1e-12
   relative, everything else equal, output files byte-identical (SHA-256), after mapping the old
   output paths onto the new ones. The comparison is written to ``rerun.json`` in the new folder
   (last: its presence means the re-run is complete) and returned.

A run.json is treated as untrusted: it chooses which command runs and which files are read, but
never where anything is written.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from pathlib import Path
from typing import Any

from nanocal.errors import Failure, InputError

__all__ = ["rerun_command", "compare_results", "REL_TOL"]

#: numbers agree when |a - b| <= REL_TOL * max(|a|, |b|)
REL_TOL = 1e-12
#: result keys that are measurements of the machine, not results (wall-clock time): not compared
UNCOMPARED_KEYS = frozenset({"wall_time_s", "wall_s", "simulation_s",  # (diagnose's cost: its times)
                             "store"})  # (a batch's store: where the re-run kept its own)

# Options whose value is a file or folder the command writes (replaced by fresh names) ...
_OUTPUT_OPTIONS = ("--out", "--export-only")
# ... and options dropped from the recorded command line (the re-run chooses its own).
_DROPPED_FLAGS = ("--json",)
_DROPPED_OPTIONS = ("--report-dir",)
# Commands that write a simulated record to a default name in the working directory when no --out is given.
_DEFAULT_RECORD_COMMANDS = ("chirp-test", "prbs-test")


# ---- reading and checking the record --------------------------------------------------------------


#: the largest run.json read [bytes] (a report's is some kB; its results, a few MB at most)
MAX_RUN_JSON_BYTES = 64 << 20


def _load_run_json(run_json: Path) -> dict[str, Any]:
    from nanocal.fileio import not_a_regular_file

    why = not_a_regular_file(run_json)
    if why is not None and not run_json.is_dir():
        raise InputError(f"{run_json}: {why}; give the run.json inside a report folder")
    if run_json.is_file() and run_json.stat().st_size > MAX_RUN_JSON_BYTES:
        raise InputError(f"{run_json}: {run_json.stat().st_size} bytes, more than a run record's limit of "
                         f"{MAX_RUN_JSON_BYTES} bytes; is it the right file?")
    try:
        text = run_json.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{run_json}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{run_json}: is a folder; give the run.json inside a report folder") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{run_json}: cannot read the run record ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{run_json}: not a JSON run record ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{run_json}: not a nanocal run record (expected a JSON object)")
    for key, kind in (("argv", list), ("command", str), ("inputs", list), ("results", dict)):
        if not isinstance(meta.get(key), kind):
            raise InputError(f"{run_json}: not a nanocal run record (no '{key}' {kind.__name__})")
    if meta.get("complete") is not True:
        raise InputError(f"{run_json}: the run did not complete; only complete reports can be re-run")
    options = meta.get("options")
    if isinstance(options, dict) and isinstance(options.get("stage_of"), str):
        raise InputError(f"{run_json}: a stage of a {options['stage_of']} report; re-run that report's run.json "
                         "(its stages are re-run with it)")
    argv = meta["argv"]
    if not argv or not all(isinstance(a, str) for a in argv):
        raise InputError(f"{run_json}: 'argv' must be the command line as a list of strings")
    if len(argv) < 2 or argv[1] != meta["command"]:
        raise InputError(f"{run_json}: 'argv' does not run the recorded command {meta['command']!r}")
    if meta["command"] == "rerun":
        raise InputError(f"{run_json}: a re-run record; re-run the original report's run.json instead")
    return meta


def _recorded_cwd(meta: dict[str, Any], run_json: Path) -> Path:
    cwd = meta.get("cwd")
    return Path(cwd) if isinstance(cwd, str) and cwd else run_json.absolute().parent


def _check_inputs(meta: dict[str, Any], run_json: Path) -> dict[str, Path]:
    """{recorded path: absolute path} of every input, each checked against its SHA-256."""
    from nanocal.fileio import sha256_file

    cwd = _recorded_cwd(meta, run_json)
    out: dict[str, Path] = {}
    for entry in meta["inputs"]:
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str) or not isinstance(entry.get("sha256"), str):
            raise InputError(f"{run_json}: an entry of 'inputs' has no path and sha256")
        recorded = entry["path"]
        path = Path(recorded)
        if not path.is_absolute():
            path = cwd / path
        try:
            digest = sha256_file(path)
        except FileNotFoundError:
            raise InputError(f"{path}: input of {run_json} is missing; it cannot be re-run") from None
        except IsADirectoryError:
            raise InputError(f"{path}: input of {run_json} is now a folder; it cannot be re-run") from None
        except OSError as exc:
            raise InputError(f"{path}: cannot read the input of {run_json} ({exc.strerror or exc})") from None
        if digest != entry["sha256"]:
            raise InputError(
                f"{path}: input of {run_json} has changed since the run (SHA-256 {digest[:12]}… instead of "
                f"{entry['sha256'][:12]}…); the results cannot be reproduced from it"
            )
        out[recorded] = path.absolute()
    return out


# ---- the new command line -------------------------------------------------------------------------


def _safe_name(value: str, fallback: str) -> str:
    """A plain file name for an output: the recorded name's last component, never a path."""
    name = Path(value).name if value else ""
    return name if name not in ("", ".", "..") else fallback


def _new_argv(meta: dict[str, Any], folder: Path, inputs: dict[str, Path]) -> tuple[list[str], dict[str, str]]:
    """(argv for cli.main, {old output path text: new}) for a re-run inside ``folder``."""
    old = meta["argv"][1:]
    args: list[str] = []
    mapping: dict[str, str] = {}
    used: set[str] = set()

    def fresh(value: str, fallback: str) -> str:
        name = _safe_name(value, fallback)
        stem, suffix, k = Path(name).stem, Path(name).suffix, 1
        while name in used or name == "report" or name == "rerun.json":
            k += 1
            name = f"{stem}-{k}{suffix}"
        used.add(name)
        new = str(folder / name)
        mapping[value] = new
        return new

    i = 0
    while i < len(old):
        a = old[i]
        opt, eq, val = a.partition("=")
        if a in _DROPPED_FLAGS:
            i += 1
            continue
        if opt in _DROPPED_OPTIONS:
            i += 1 if eq else 2
            continue
        if opt in _OUTPUT_OPTIONS:
            if eq:
                args.append(f"{opt}={fresh(val, 'output')}")
                i += 1
            else:
                if i + 1 >= len(old):
                    raise InputError(f"{opt}: the recorded command line ends without its value")
                args += [opt, fresh(old[i + 1], "output")]
                i += 2
            continue
        if eq and opt.startswith("--") and val in inputs:
            args.append(f"{opt}={inputs[val]}")
        elif a in inputs:
            args.append(str(inputs[a]))
        else:
            args.append(a)
        i += 1

    command = meta["command"]
    has = {a.partition("=")[0] for a in old}
    if command in _DEFAULT_RECORD_COMMANDS and not has & {"--out", "--export-only", "--measured"}:
        recorded = meta["results"].get("data_file")
        recorded = recorded if isinstance(recorded, str) else "record.csv"
        args += ["--out", fresh(recorded, "record.csv")]
    for recorded, new in list(mapping.items()):  # --export-only X.mat also writes X.csv (and the reverse)
        for ext in (".mat", ".csv"):
            mapping.setdefault(str(Path(recorded).with_suffix(ext)), str(Path(new).with_suffix(ext)))
    for recorded, path in inputs.items():
        mapping.setdefault(recorded, str(path))
    args += ["--report-dir", str(folder / "report")]
    return args, mapping


# ---- comparing ------------------------------------------------------------------------------------


def _numbers_equal(a: float, b: float, rel: float) -> bool:
    if a == b:
        return True
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return abs(a - b) <= rel * max(abs(a), abs(b))


def _map_text(text: str, mapping: list[tuple[str, str]]) -> str:
    """Replace each old path by the new one where it stands as a whole path or a path's leading
    folder (so 'a.csv' is not replaced inside 'data.csv', and '<report>/x.csv' is)."""
    import re

    for old, new in mapping:
        if old and old in text:
            pattern = r"(?<![\w.\-/])" + re.escape(old) + r"(?![\w\-]|\.\w)"
            text = re.sub(pattern, lambda _m: new, text)
    return text


def compare_results(recorded: Any, new: Any, *, mapping: dict[str, str] | None = None,
                    rel: float = REL_TOL, where: str = "results") -> list[dict[str, Any]]:
    """The differences between two JSON values: numbers within ``rel`` relative, the rest equal.

    Strings of ``recorded`` have every ``mapping`` key replaced by its value first (longest keys
    first), so that old output paths compare equal to the re-run's. Returns a list of
    ``{"where": "results.a.b[2]", "recorded": ..., "new": ...}`` (empty when they agree).
    """
    pairs = sorted((mapping or {}).items(), key=lambda kv: -len(kv[0]))
    out: list[dict[str, Any]] = []

    def walk(a: Any, b: Any, path: str) -> None:
        if isinstance(a, bool) or isinstance(b, bool):
            if a is not b:
                out.append({"where": path, "recorded": a, "new": b})
        elif isinstance(a, (int, float)) and isinstance(b, (int, float)):
            if not _numbers_equal(a, b, rel):
                out.append({"where": path, "recorded": a, "new": b})
        elif isinstance(a, str) and isinstance(b, str):
            if _map_text(a, pairs) != b:
                out.append({"where": path, "recorded": a, "new": b})
        elif isinstance(a, dict) and isinstance(b, dict):
            for k in a:
                if k in UNCOMPARED_KEYS:
                    continue
                if k not in b:
                    out.append({"where": f"{path}.{k}", "recorded": a[k], "new": "<missing>"})
                else:
                    walk(a[k], b[k], f"{path}.{k}")
            for k in b:
                if k not in a and k not in UNCOMPARED_KEYS:
                    out.append({"where": f"{path}.{k}", "recorded": "<missing>", "new": b[k]})
        elif isinstance(a, list) and isinstance(b, list):
            if len(a) != len(b):
                out.append({"where": f"{path}", "recorded": f"{len(a)} items", "new": f"{len(b)} items"})
            for j, (x, y) in enumerate(zip(a, b)):
                walk(x, y, f"{path}[{j}]")
        elif a is None and b is None:
            pass
        else:
            out.append({"where": path, "recorded": a, "new": b})

    walk(recorded, new, where)
    return out


def _same_model_file(a: Any, b: dict[str, Any], cwd: Path) -> bool:
    """Model files (TOML) equal but for the time in their provenance, which a re-run cannot reproduce."""
    from nanocal.model import without_provenance_times

    try:
        pa, pb = Path(a["path"]), Path(b["path"])
        if pa.suffix.lower() != ".toml" or pb.suffix.lower() != ".toml":
            return False
        pa = pa if pa.is_absolute() else cwd / pa
        texts = [without_provenance_times(p.read_text(encoding="utf-8")) for p in (pa, pb)]
    except (OSError, KeyError, TypeError, UnicodeDecodeError):
        return False
    return texts[0] == texts[1]


def _compare_outputs(recorded: Any, new: Any, cwd: Path) -> list[dict[str, Any]]:
    """Output files (data and model files the run wrote) must be byte-identical (model files: but for
    the time they were written, in their provenance)."""
    rec = recorded if isinstance(recorded, list) else []
    out: list[dict[str, Any]] = []
    if len(rec) != len(new):
        out.append({"where": "outputs", "recorded": f"{len(rec)} files", "new": f"{len(new)} files"})
    for j, (a, b) in enumerate(zip(rec, new)):
        a_sha = a.get("sha256") if isinstance(a, dict) else None
        if a_sha != b.get("sha256") and not _same_model_file(a, b, cwd):
            out.append({"where": f"outputs[{j}] ({b.get('description')})", "recorded": a_sha, "new": b.get("sha256"),
                        "file": b.get("path")})
    return out


def _environment_changes(recorded: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    changes: dict[str, Any] = {}
    for key in ("nanocal_version", "python"):
        if recorded.get(key) != new.get(key):
            changes[key] = {"recorded": recorded.get(key), "new": new.get(key)}
    old_p = recorded.get("packages") if isinstance(recorded.get("packages"), dict) else {}
    for name, version in (new.get("packages") or {}).items():
        if old_p.get(name) != version:
            changes[name] = {"recorded": old_p.get(name), "new": version}
    return changes


# ---- running --------------------------------------------------------------------------------------


def _new_folder(report_dir: Path | None) -> tuple[Path, Path]:
    """(work, final): the re-run's folder is built as the hidden ``.<name>.partial`` (created here,
    with an OWNER file) and published under ``<name>`` (never an existing one) when it is complete."""
    from nanocal.fileio import OWNER_FILE, atomic_write_text, owner_tag, remove_stale
    from nanocal.report import run as runs

    def claim(work: Path) -> Path:
        atomic_write_text(work / OWNER_FILE, owner_tag() + "\n")
        remove_stale(work.parent)
        return work

    if report_dir is not None:
        folder = Path(report_dir).absolute()
        if os.path.lexists(folder):
            raise InputError(f"--report-dir {report_dir}: already exists; nanocal never overwrites a report")
        if not folder.name or folder.name in (".", ".."):
            raise InputError(f"--report-dir {report_dir}: not a usable folder name")
        work = folder.parent / f".{folder.name}.partial"
        try:
            folder.parent.mkdir(parents=True, exist_ok=True)
            work.mkdir()
        except FileExistsError:
            raise InputError(f"--report-dir {report_dir}: the work folder {work} of another or an interrupted run "
                             "exists; remove it or choose another folder") from None
        except OSError as exc:
            raise InputError(f"--report-dir {report_dir}: cannot create the folder ({exc.strerror or exc})") from None
        return claim(work), folder
    root = Path.cwd().absolute() / "reports"
    stamp = runs._utc_now().strftime("%Y%m%dT%H%M%SZ")
    for _ in range(1000):
        name = f"{stamp}-rerun-{runs._short_id()}"
        folder, work = root / name, root / f".{name}.partial"
        if os.path.lexists(folder):
            continue
        try:
            root.mkdir(parents=True, exist_ok=True)
            work.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise InputError(f"{root}: cannot create a report folder ({exc.strerror or exc})") from None
        return claim(work), folder
    raise RuntimeError(f"{root}: could not find a free report folder name")  # pragma: no cover


def _publish(work: Path, folder: Path) -> None:
    """The finished re-run under its name (the OWNER file removed first; never over an existing folder)."""
    from nanocal.fileio import OWNER_FILE, _fsync_dir

    with contextlib.suppress(OSError):
        os.unlink(work / OWNER_FILE)
    if os.path.lexists(folder):
        raise InputError(f"{folder}: appeared while the re-run was working; nanocal never overwrites a report — "
                         f"the re-run is in {work}")
    try:
        os.rename(work, folder)
    except OSError as exc:
        raise InputError(f"{folder}: cannot publish the re-run ({exc.strerror or exc}); it is in {work}") from None
    _fsync_dir(folder.parent)


def _mark_incomplete(work: Path, exc: BaseException) -> None:
    from nanocal.fileio import atomic_write_text

    why = "interrupted" if isinstance(exc, KeyboardInterrupt) else f"failed: {type(exc).__name__}: {exc}"
    with contextlib.suppress(Exception):
        if work.is_dir():
            atomic_write_text(work / "INCOMPLETE", f"nanocal rerun: the re-run was {why}\n", overwrite=True)


def _remove_if_empty(folder: Path) -> None:
    from nanocal.fileio import OWNER_FILE

    with contextlib.suppress(OSError):
        os.unlink(folder / OWNER_FILE)
    for p in sorted(folder.rglob("*"), key=lambda p: -len(p.parts)):
        if p.is_dir():
            with contextlib.suppress(OSError):
                p.rmdir()
    with contextlib.suppress(OSError):
        folder.rmdir()
    with contextlib.suppress(OSError):
        if folder.parent.name == "reports":
            folder.parent.rmdir()  # only if this run created it and left it empty


#: arguments of a call that name files the command writes (replaced by fresh names in the new folder)
_OUTPUT_ARGUMENTS = ("out", "export_only", "store")  # (a batch re-run computes every item anew, in a store of its own)


def _absolute(value: Any, inputs: dict[str, Path], cwd: Path) -> Any:
    """An argument with every recorded input path made absolute (relative paths: from the recorded cwd)."""
    if isinstance(value, list):
        return [_absolute(v, inputs, cwd) for v in value]
    if isinstance(value, str) and value:
        if value in inputs:
            return str(inputs[value])
        p = Path(value)
        if not p.is_absolute() and (cwd / p).exists():
            return str((cwd / p).absolute())
    return value


#: controller gains that nanocal 0.2 took in Table 4.2 units and 0.3 takes in SI: old name -> new name
_GAINS_IN_SI = {"step": {"kp": "kp_V_per_m", "ki": "ki_V_per_m_s", "kd": "kd_V_s_per_m"},
                "tune-pid": {"ultimate_gain": "ultimate_gain_V_per_m"}}


def _translate_old_arguments(command: str, arguments: dict[str, Any], inputs: dict[str, Path]) -> dict[str, Any]:
    """The arguments of a call that nanocal 0.2 recorded, in today's names: gains in Table 4.2 units
    become SI (times the pid_unit_V_per_m of the run's model), and ``no_report`` defaults to off."""
    names = _GAINS_IN_SI.get(command, {})
    if not any(old in arguments for old in names):
        return arguments
    from nanocal.model import load_or_default

    model_file = arguments.get("model_file")
    path = inputs.get(model_file, model_file) if isinstance(model_file, str) else None
    unit = load_or_default(path).controller.pid_unit_V_per_m
    out = {}
    for key, value in arguments.items():
        if key in names:
            out[names[key]] = value * unit if isinstance(value, (int, float)) and not isinstance(value, bool) else value
        else:
            out[key] = value
    return out


def _new_call(meta: dict[str, Any], run_json: Path, folder: Path, inputs: dict[str, Path], mapping: dict[str, str],
              argv: list[str]) -> tuple[Any, dict[str, Any]]:
    """(the command's run, its keyword arguments) for the re-run inside ``folder``."""
    import inspect

    from nanocal.commands import COMMANDS, command_module

    call = meta.get("call")
    if not isinstance(call, dict) or not isinstance(call.get("arguments"), dict):
        version = meta.get("nanocal_version")
        raise InputError(f"{run_json}: no 'call' (the command's arguments) in the run record, which nanocal "
                         f"{version if isinstance(version, str) else '?'} wrote: nanocal 0.2 re-runs the recorded call "
                         f"through its command layer; run its command line again instead ({' '.join(meta['argv'])})")
    if call.get("command") != meta["command"] or call["command"] not in COMMANDS or call["command"] == "rerun":
        raise InputError(f"{run_json}: 'call' does not run the recorded command {meta['command']!r}")
    run = command_module(call["command"]).run
    call = {**call, "arguments": _translate_old_arguments(call["command"], call["arguments"], inputs)}
    _check_argument_types(run, call["arguments"], run_json)
    cwd = _recorded_cwd(meta, run_json)
    kwargs = {}
    for key, value in call["arguments"].items():
        if key in _OUTPUT_ARGUMENTS and isinstance(value, str):
            kwargs[key] = mapping.get(value, str(folder / _safe_name(value, "output")))
        else:
            kwargs[key] = _absolute(value, inputs, cwd)
    if "out" in kwargs and kwargs["out"] is None and meta["command"] in _DEFAULT_RECORD_COMMANDS \
            and not kwargs.get("export_only") and not kwargs.get("measured"):
        recorded = meta["results"].get("data_file")
        kwargs["out"] = mapping.get(recorded if isinstance(recorded, str) else "", str(folder / "record.csv"))
    if meta["command"] == "batch" and kwargs.get("store") is None:  # (not the batch folder's own store)
        kwargs["store"] = str(folder / "nanocal-batch.sqlite")
    kwargs["report_dir"] = str(folder / "report")  # every command with a run.json writes a report
    kwargs["argv"] = ["nanocal", *argv]
    try:
        inspect.signature(run.__wrapped__).bind(**kwargs)
    except TypeError as exc:
        raise InputError(f"{run_json}: the recorded call does not fit the command {meta['command']!r} ({exc})") from None
    return run, kwargs


def _fits(value: Any, annotation: str) -> bool:
    """Whether a JSON value fits a command argument's annotation (the strings of ``from __future__
    import annotations``: "float | None", "list[Path]", "bool", ...); unknown types are not checked."""
    for alt in (a.strip() for a in annotation.split("|")):
        base, _, inner = alt.partition("[")
        inner = inner.rstrip("]").strip()
        if base == "None" and value is None:
            return True
        if base == "bool" and isinstance(value, bool):
            return True
        if base == "int" and isinstance(value, int) and not isinstance(value, bool):
            return True
        if base == "float" and isinstance(value, (int, float)) and not isinstance(value, bool):
            return True
        if base in ("str", "Path") and isinstance(value, str):
            return True
        if base == "list" and isinstance(value, list) and (not inner or all(_fits(v, inner) for v in value)):
            return True
        if base == "dict" and isinstance(value, dict):
            return True
        if base not in ("None", "bool", "int", "float", "str", "Path", "list", "dict"):
            return True  # a type this check does not know: the command checks it
    return False


def _check_argument_types(run, arguments: dict[str, Any], run_json: Path) -> None:
    """A forged or damaged call: an argument of the wrong JSON type is refused here, naming it, rather
    than failing inside the command as an internal error."""
    import inspect

    from nanocal.commands._common import UNRECORDED_ARGUMENTS

    params = inspect.signature(run.__wrapped__).parameters
    for key, value in arguments.items():
        if key in UNRECORDED_ARGUMENTS or key == "report_dir":
            if key != "report_dir":
                raise InputError(f"{run_json}: the recorded call names {key!r}, which a run record never holds")
            continue
        p = params.get(key)
        if p is None:
            continue  # the signature check below names it
        ann = p.annotation if isinstance(p.annotation, str) else getattr(p.annotation, "__name__", "")
        if ann and not _fits(value, ann):
            raise InputError(f"{run_json}: the recorded argument {key!r} = {json.dumps(value)[:80]} is not "
                             f"a {ann} (a damaged or edited run record)")


def _execute(run, kwargs: dict[str, Any], run_json: Path, meta: dict[str, Any], folder: Path) -> None:
    """The replay; a refusal is the re-run's refusal (nothing left behind), a failure a Failure."""
    from nanocal.errors import NanocalError

    try:
        run(**kwargs)
    except InputError as exc:
        _remove_if_empty(folder)
        raise InputError(f"{run_json}: the recorded command is refused now: {exc}") from None
    except NanocalError as exc:
        raise Failure(f"{run_json}: the re-run of '{meta['command']}' failed: {exc} (see {folder})") from None
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception as exc:  # a bug in the replayed command: still the re-run's failure, said so
        raise Failure(f"{run_json}: the re-run of '{meta['command']}' failed with an internal error "
                      f"({type(exc).__name__}: {exc}) (see {folder})") from exc


def rerun_command(*, run_json: Path, report_dir: Path | None, argv: list[str]) -> dict:
    """Re-run the report whose run.json is ``run_json`` and compare; see the module docstring.

    Returns ``{"rerun_of": str, "report": str (the re-run's report folder), "folder": str,
    "identical": bool, "differences": [...], "environment_changes": {...}, "argv": [...]}``.
    InputError (exit 2) for a bad run.json or changed inputs; Failure (exit 1) if the recorded
    command fails now.
    """
    from nanocal.fileio import atomic_write_text, to_jsonable
    from nanocal.report.run import PUBLISH_AS

    run_json = Path(run_json)
    meta = _load_run_json(run_json)
    inputs = _check_inputs(meta, run_json)
    work, folder = _new_folder(report_dir)
    try:  # the call names the final folder; it runs in the work folder (_in_work) and records the final one
        args, mapping = _new_argv(meta, folder, inputs)
        run, kwargs = _new_call(meta, run_json, folder, inputs, mapping, args)
        kwargs = {k: (_in_work(v, folder, work) if k != "argv" else v) for k, v in kwargs.items()}
    except InputError:
        _remove_if_empty(work)
        raise
    report = folder / "report"
    token = PUBLISH_AS.set((work, folder))
    try:
        _execute(run, kwargs, run_json, meta, work)
        new_meta = json.loads((work / "report" / "run.json").read_text(encoding="utf-8"))
    except InputError:
        raise
    except BaseException as exc:  # interrupted or failed: the folder stays hidden, marked
        _mark_incomplete(work, exc)
        raise
    finally:
        PUBLISH_AS.reset(token)
    old_report = meta.get("report_dir")
    if not isinstance(old_report, str):
        old_report = str(run_json.absolute().parent)
    mapping = {old_report: str(report), **mapping}
    differences = compare_results(meta["results"], new_meta["results"], mapping=mapping)
    differences += compare_results(meta.get("warnings", []), new_meta.get("warnings", []), mapping=mapping,
                                   where="warnings")
    # the new files are still in the work folder (their recorded paths name the final one)
    new_outputs = [dict(o, path=_in_work(o.get("path"), folder, work)) if isinstance(o, dict) else o
                   for o in new_meta.get("outputs", [])]
    for d in _compare_outputs(meta.get("outputs"), new_outputs, _recorded_cwd(meta, run_json)):
        differences.append(dict(d, file=_in_work(d["file"], work, folder)) if isinstance(d.get("file"), str) else d)
    result = {
        "rerun_of": str(run_json),
        "report": str(report),
        "folder": str(folder),
        "identical": not differences,
        "differences": differences,
        "environment_changes": _environment_changes(meta, new_meta),
        "argv": ["nanocal", *args],
        "relative_tolerance": REL_TOL,
    }
    record = dict(result, rerun_argv=[str(a) for a in argv])
    try:
        atomic_write_text(work / "rerun.json", json.dumps(to_jsonable(record), indent=2, allow_nan=False) + "\n")
        _publish(work, folder)
    except BaseException as exc:
        _mark_incomplete(work, exc)
        raise
    return result


def _in_work(value: Any, folder: Path, work: Path) -> Any:
    """An argument naming a path inside the re-run's final folder, moved into its work folder."""
    if isinstance(value, list):
        return [_in_work(v, folder, work) for v in value]
    if isinstance(value, str) and (value == str(folder) or value.startswith(str(folder) + os.sep)):
        return str(work) + value[len(str(folder)):]
    return value
