"""The report folder of one command run (used by the command layer only).

``Run`` builds a report folder in a hidden ``.<name>.partial`` sibling and renames it to its
final name only in ``finish()``. A folder under its final name is therefore always complete
(``run.json`` says ``"complete": true``); an interrupted run (or one stopped by an unexpected error) leaves
only the ``.partial`` folder, with a file ``INCOMPLETE`` that says why; a refused input, a reported failure or a
write the file system refused (a full disk) leave nothing. SIGTERM/SIGHUP become :class:`Terminated` so that they
unwind like Ctrl-C.

matplotlib and numpy are imported lazily: importing this module costs the CLI nothing.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import platform
import re
import secrets
import traceback
from pathlib import Path
from typing import Any, Iterable

from nanocal.errors import InputError
from nanocal.fileio import (OWNER_FILE, _fsync_dir, atomic_write_bytes, atomic_write_text, owner_tag, package_versions,
                            remove_stale, sha256_file, to_jsonable)
from nanocal.plotting import FIGURE_DPI, close_figure

__all__ = ["Run", "Terminated", "install_signal_handlers", "received_signal", "CALL"]

import contextvars

#: the command-layer call being run ({"command": name, "arguments": {...}}): recorded in run.json so
#: that ``nanocal rerun`` can replay it through the command layer (set by commands._common.command)
CALL: contextvars.ContextVar[dict | None] = contextvars.ContextVar("nanocal_call", default=None)

# Files that Run itself writes into a report folder; callers may not use these names.
RESERVED_NAMES = ("run.json", "report.html", "INCOMPLETE", OWNER_FILE)

#: (work folder, final folder) while ``nanocal rerun`` replays a run inside its hidden work folder: a
#: report made inside it records the paths it will have once the re-run's folder is published
PUBLISH_AS: contextvars.ContextVar[tuple[Path, Path] | None] = contextvars.ContextVar("nanocal_publish_as",
                                                                                      default=None)


# ---- interruption ----------------------------------------------------------------------------


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived: raised in the main thread and handled exactly like Ctrl-C.

    Being a KeyboardInterrupt, it unwinds through ``Run.__exit__`` (the ``.partial`` folder gets
    its ``INCOMPLETE`` file) and ``atomic_write_bytes`` (the temporary file is removed), which a
    process killed by the default SIGTERM action never does. ``exit_code`` is 128 + the signal
    number, as a shell reports a process killed by that signal.
    """

    def __init__(self, signum: int) -> None:
        import signal

        try:
            self.signal_name = signal.Signals(signum).name
        except ValueError:
            self.signal_name = f"signal {signum}"
        self.signum = signum
        self.exit_code = 128 + signum
        super().__init__(f"received {self.signal_name}")


_RECEIVED: int | None = None  # the signal the handler turned into Terminated


def received_signal() -> int | None:
    """The number of the SIGTERM/SIGHUP that interrupted this process (None if none did).

    typer turns any KeyboardInterrupt into exit code 130; the CLI uses this to report
    128 + the signal number instead (143 for SIGTERM), as a shell does.
    """
    return _RECEIVED


def _raise_terminated(signum: int, frame: Any) -> None:
    """The handler: the first signal raises Terminated; a second one while the first unwinds
    falls back to the default action (the process ends at once, as a double Ctrl-C would)."""
    global _RECEIVED
    import signal

    if _RECEIVED is not None:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    if _inside_numba(frame):
        # raised inside numba's dispatcher (compiling, or loading a kernel from its cache) the
        # exception is swallowed or breaks numba's state (seen: exit 0, a segfault): deliver the
        # signal again in 50 ms, until the kernel runs
        import threading

        threading.Timer(0.05, os.kill, (os.getpid(), signum)).start()
        return
    _RECEIVED = signum
    raise Terminated(signum)


def _raise_interrupt(signum: int, frame: Any) -> None:
    """Ctrl-C: KeyboardInterrupt as Python's own handler raises it, but never inside numba's
    dispatcher (see _raise_terminated): there it is delivered again in 50 ms."""
    if _inside_numba(frame):
        import threading

        threading.Timer(0.05, os.kill, (os.getpid(), signum)).start()
        return
    raise KeyboardInterrupt


def _inside_numba(frame: Any) -> bool:
    """Whether the interrupted Python code is numba's or llvmlite's (or called from it)."""
    while frame is not None:
        name = frame.f_code.co_filename.replace("\\", "/")
        if "/numba/" in name or "/llvmlite/" in name:
            return True
        frame = frame.f_back
    return False


def install_signal_handlers() -> None:
    """Turn SIGTERM and SIGHUP into :class:`Terminated` (a KeyboardInterrupt) for the CLI.

    Python raises KeyboardInterrupt for SIGINT, but SIGTERM (``kill``, a batch system's time limit,
    a closing terminal's SIGHUP) ends the process without unwinding: a report under construction
    stays ``.partial`` without its ``INCOMPLETE`` note and temporary files stay behind. With these
    handlers an interrupted run cleans up as for Ctrl-C. Only in the main thread; signals that are
    ignored or already handled by the embedding program are left alone; calling it again is harmless.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _raise_interrupt)
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None:  # SIGHUP does not exist on Windows
            continue
        if signal.getsignal(sig) in (signal.SIG_DFL, None):
            signal.signal(sig, _raise_terminated)


# ---- the report folder -----------------------------------------------------------------------


def _model_dict(model: Any) -> Any:
    to_dict = getattr(model, "to_dict", None)
    return to_dict() if callable(to_dict) else model


def _utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _short_id() -> str:
    return secrets.token_hex(3)


def _iso(t: _dt.datetime) -> str:
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _safe_component(text: str) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-")
    return cleaned or "run"


class Run:
    """One report folder of one command run.

    ``Run(...)`` checks the destination and hashes the inputs before anything is created, then
    makes the hidden work folder ``.<final name>.partial``. Files go in with ``path_for`` and the
    ``add_*`` methods; ``finish()`` writes ``run.json`` and ``report.html`` and renames the work
    folder to its final name (``final_dir``), which it returns.

    Used as a context manager, the run is finished only by an explicit ``finish()``; if the body
    raises (or returns without finishing) the ``.partial`` folder stays, with a file
    ``INCOMPLETE`` holding the reason, and the exception propagates.

    Paths of files inside the folder change at ``finish()``: use ``final_path_for(name)`` for the
    path to print or to put in results.
    """

    def __init__(
        self,
        command: str,
        argv: list[str],
        *,
        report_dir: str | Path | None = None,
        seed: int | None = None,
        model: Any = None,
        model_file: str | Path | None = None,
        inputs: Iterable[str | Path] = (),
        options: dict[str, Any] | None = None,
        outputs: Iterable[tuple[str, str | Path | None]] = (),
        no_report: bool = False,
    ) -> None:
        if no_report and report_dir is not None:
            raise InputError("--report-dir and --no-report exclude each other: give one of them")
        self.command = command
        #: False with no_report: no folder is made, figures are dropped, finish() returns None; files
        #: a command still writes with path_for go to a private temporary folder, removed at the end
        self.writes_report = not no_report
        self._scratch: Path | None = None
        self.argv = [str(a) for a in argv]
        self.seed = seed
        self.model = model
        self.model_file = None if model_file is None else Path(model_file)
        self.options = dict(options or {})
        self.results: dict[str, Any] = {}
        self.warnings: list[str] = []
        self.items: list[dict[str, Any]] = []
        self.outputs: list[dict[str, Any]] = []
        self.cwd = Path.cwd()
        self.call = CALL.get()
        self.finished = False
        self._keep = False  # set when finish() is refused after the work: the partial folder stays
        self._started = _utc_now()
        self.started_utc = _iso(self._started)
        self.finished_utc: str | None = None

        # 1. the destination, checked before any work
        if report_dir is not None:
            given = Path(report_dir)
            if os.path.lexists(given):
                raise InputError(f"--report-dir {given}: already exists; nanocal never overwrites a report")
            final = given.absolute()
            if not final.name or final.name in (".", ".."):
                raise InputError(f"--report-dir {given}: not a usable folder name")
            # files the command writes beside the report must not go into it: the report folder
            # has to be new when the run publishes it
            for option, out in outputs:
                if out is not None and final in (Path(out).absolute(), *Path(out).absolute().parents):
                    raise InputError(
                        f"{option} {out}: lies inside the report folder --report-dir {given}, which the run "
                        "creates itself; write it elsewhere"
                    )

        # 2. the inputs, hashed now (what the run actually read)
        self.inputs: list[dict[str, str]] = []
        for p in inputs:
            p = Path(p)
            try:
                digest = sha256_file(p)
            except FileNotFoundError:
                raise InputError(f"{p}: input file not found") from None
            except IsADirectoryError:
                raise InputError(f"{p}: is a folder, not an input file") from None
            except OSError as exc:
                raise InputError(f"{p}: cannot read input file ({exc.strerror or exc})") from None
            self.inputs.append({"path": str(p), "sha256": digest})

        # 3. the work folder
        self._created: list[Path] = []  # folders this run made (removed again if the input is refused)
        if no_report:
            self.final_dir = self.work_dir = None  # type: ignore[assignment]
        elif report_dir is not None:
            for parent in final.parents:
                if (parent / "run.json").is_file():
                    raise InputError(
                        f"--report-dir {given}: lies inside the finished report {parent}; nanocal never changes a report"
                    )
            self.final_dir = final
            self.work_dir = final.parent / f".{final.name}.partial"
            self._mkdir_parent(final.parent, f"--report-dir {given}", self._created)
            try:
                self.work_dir.mkdir()
            except FileExistsError:
                raise InputError(
                    f"--report-dir {given}: the work folder {self.work_dir} of another or an interrupted "
                    "run exists; remove it or choose another folder"
                ) from None
            except OSError as exc:
                raise InputError(f"--report-dir {given}: cannot create {self.work_dir} ({exc.strerror or exc})") from None
        else:
            self.final_dir, self.work_dir = self._default_folder(command)
        self._claim(outputs)

    def _claim(self, outputs: Iterable[tuple[str, str | Path | None]]) -> None:
        """Mark the work folder as this process's (OWNER) and remove what dead runs left beside it, beside
        the files this run writes (a killed run's temporary files and unfinished work
        folders, nanocal.fileio.remove_stale), saying so in the report.

        Why on the next run and not with a separate command: what is removed can never be finished or
        used (a temporary file is never complete; a work folder without run.json never becomes a report),
        only a process that is certainly dead is a file's owner, and a user who never learns of a clean
        command keeps the 374 MB record of an interrupted run forever. Work folders holding finished
        results (run.json: the publication was refused) and files of unknown owner are kept."""
        folders = [Path(out).absolute().parent for _, out in outputs if out is not None]
        if self.work_dir is not None:
            atomic_write_text(self.work_dir / OWNER_FILE, owner_tag() + "\n")
            folders.insert(0, self.work_dir.parent)
        removed = []
        for folder in dict.fromkeys(folders):
            removed += [str(folder / name) for name in remove_stale(folder)]
        if removed:  # a note in the report (not a warning: it says nothing about this run's results)
            self.add_text("Files of killed runs removed",
                          f"{len(removed)} temporary file(s) or unfinished report folder(s) whose process had ended: "
                          + ", ".join(removed[:20]) + (" ..." if len(removed) > 20 else ""))

    def _default_folder(self, command: str) -> tuple[Path, Path]:
        """(final, work) of a new folder reports/<UTC time>-<command>-<id>/ (the work folder made)."""
        root = self.cwd / "reports"
        self._mkdir_parent(root, "reports folder", self._created)
        stamp = self._started.strftime("%Y%m%dT%H%M%SZ")
        for _ in range(1000):
            name = f"{stamp}-{_safe_component(command)}-{_short_id()}"
            final = root / name
            work = root / f".{name}.partial"
            if os.path.lexists(final):
                continue
            try:
                work.mkdir()
            except FileExistsError:
                continue
            except OSError as exc:
                raise InputError(f"{root}: cannot create a report folder ({exc.strerror or exc})") from None
            return final, work
        raise RuntimeError(f"{root}: could not find a free report folder name")  # pragma: no cover - 16 M ids/s

    @staticmethod
    def _mkdir_parent(folder: Path, what: str, created: list[Path] | None = None) -> None:
        missing = [p for p in [folder, *folder.parents] if not p.exists()]
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if created is not None:
                created.extend(missing)  # deepest first
        except OSError as exc:
            raise InputError(f"{what}: cannot create the folder {folder} ({exc.strerror or exc})") from None

    @property
    def report(self) -> str | None:
        """The published report folder as the results name it (None before finish() or without a report)."""
        return str(self.final_dir) if self.finished and self.writes_report else None

    def provenance(self) -> dict[str, Any]:
        """Where a model this run writes comes from (StageModel.with_provenance): the command, the
        inputs by file name and SHA-256, the nanocal version and the run's start (UTC)."""
        from nanocal import __version__

        model_file = None if self.model_file is None else self.model_file.absolute()

        def role(path: Path) -> str:  # model files (--model, a rig's truth) are TOML; records are not
            return "model" if model_file == path.absolute() or path.suffix.lower() == ".toml" else "record"

        return {"command": self.command, "nanocal_version": __version__, "created_utc": self.started_utc,
                "inputs": [{"file": Path(i["path"]).name, "sha256": i["sha256"], "role": role(Path(i["path"]))}
                           for i in self.inputs]}

    @property
    def recorded_dir(self) -> Path:
        """The folder's name in run.json and report.html: its final place, or, for a stage of an
        enclosing run, the place it will have once the enclosing run is published."""
        return getattr(self, "_recorded_dir", None) or self.final_dir

    def stage(self, name: str, command: str, **kw: Any) -> "Run":
        """A report of its own inside this one (``stages/<name>/``), e.g. one stage of calibrate.

        It is written and published inside this run's work folder, and names the place it will have
        when this run is published (so no path in it has to be rewritten later).
        """
        if not self.writes_report:
            return Run(command, self.argv, no_report=True, **kw)
        child = Run(command, self.argv, report_dir=self.path_for(f"stages/{name}"), **kw)
        child._recorded_dir = self.final_dir / "stages" / name
        child.call = None  # a stage is not a command line of its own: it is re-run with its parent
        return child

    # ---- files ----------------------------------------------------------------------------

    def _relative(self, filename: str | Path) -> Path:
        rel = Path(filename)
        if rel.is_absolute() or not rel.parts or ".." in rel.parts or rel.parts[0] in ("", "."):
            raise ValueError(f"{filename!s}: a report file name must be a plain relative name")
        if str(rel) in RESERVED_NAMES:
            raise ValueError(f"{filename!s}: this name is reserved for the run record")
        return rel

    def path_for(self, filename: str | Path) -> Path:
        """Where to write ``filename`` now (inside the work folder; sub-folders are created)."""
        rel = self._relative(filename)
        if not self.writes_report:  # a private temporary folder, removed when the run ends
            import tempfile

            if self._scratch is None:
                self._scratch = Path(tempfile.mkdtemp(prefix="nanocal-no-report-"))
            path = self._scratch / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            return path
        if self.finished:
            return self.final_dir / rel  # after finish: where the files are now
        path = self.work_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def final_path_for(self, filename: str | Path) -> Path | None:
        """Where ``filename`` will be once the run is finished (None: the run writes no report)."""
        rel = self._relative(filename)
        return self.recorded_dir / rel if self.writes_report else None

    def add_figure(self, fig: Any, name: str, title: str, caption: str = "") -> Path | None:
        """Save ``fig`` as ``<name>.png`` (dpi 110), close it, and show it in the report (without a
        report: only close it; None)."""
        filename = name if name.lower().endswith(".png") else f"{name}.png"
        if any(it.get("file") == filename for it in self.items):
            close_figure(fig)
            raise ValueError(f"{filename}: a figure with this name was already added")
        if not self.writes_report:  # no report: the figure is not drawn into a file
            close_figure(fig)
            self.items.append({"kind": "figure", "file": filename, "title": title, "caption": caption})
            return None
        path = self.path_for(filename)
        import io

        buf = io.BytesIO()
        try:
            fig.savefig(buf, dpi=FIGURE_DPI, format="png")
        finally:
            close_figure(fig)
        atomic_write_bytes(path, buf.getvalue())
        self.items.append({"kind": "figure", "file": filename, "title": title, "caption": caption})
        return path

    def add_table(self, title: str, columns: list[str], rows: list[list[Any]], note: str = "") -> None:
        """A table for the report (floats are shown with 6 significant digits)."""
        columns = [str(c) for c in columns]
        rows = [list(r) for r in rows]
        for i, r in enumerate(rows):
            if len(r) != len(columns):
                raise ValueError(f"table {title!r}: row {i} has {len(r)} cells for {len(columns)} columns")
        self.items.append({"kind": "table", "title": title, "columns": columns, "rows": rows, "note": note})

    def add_text(self, title: str, text: str) -> None:
        """A block of preformatted text for the report."""
        self.items.append({"kind": "text", "title": title, "text": str(text)})

    def add_links(self, title: str, links: list[tuple[str, str]]) -> None:
        """Links to files inside the report folder (relative paths, e.g. a stage's report.html)."""
        for _, href in links:
            self._relative(href)  # plain relative names only
        self.items.append({"kind": "links", "title": title, "links": [[str(a), str(b)] for a, b in links]})

    def add_warning(self, message: str, *, inline: bool = True) -> None:
        """A warning: listed in run.json and in the report's summary of warnings, and highlighted where it was
        added (``inline``; False when the report states it in a section of its own already). A warning given
        again is not repeated."""
        message = str(message)
        if message in self.warnings:
            return
        self.warnings.append(message)
        if inline:
            self.items.append({"kind": "warning", "message": message})

    def add_output(self, path: str | Path, description: str) -> None:
        """Record a data or model file that the run wrote (its SHA-256 is taken at finish)."""
        self.outputs.append({"path": Path(path), "description": description})

    def stage_output(self, path: str | Path, description: str) -> Path:
        """A file the run writes beside the report (a simulated record) that must not exist
        under its name before the run is complete: returns the hidden temporary name to write it to
        (``.<name>.<random>.<owner>.tmp``, removed by a later run if this process is killed). finish()
        publishes it under ``path`` (never replacing a file); a run that does not finish removes it."""
        from nanocal.fileio import temp_name

        path = Path(path)
        tmp = path.parent / temp_name(path.name)
        self.outputs.append({"path": path, "description": description, "staged": tmp})
        return tmp

    def _publish_staged(self) -> None:
        """Give every staged output its name (the last step before the report folder's)."""
        from nanocal.fileio import _publish_no_replace

        for entry in self.outputs:
            tmp = entry.pop("staged", None)
            if tmp is None or not os.path.lexists(tmp):
                continue
            try:
                _publish_no_replace(tmp, entry["path"])
            except InputError:
                kept = entry["path"].with_name(f"{entry['path'].stem}-{_short_id()}{entry['path'].suffix}")
                os.replace(tmp, kept)
                self._keep = True
                raise InputError(f"{entry['path']}: appeared while the run was working; nanocal never overwrites "
                                 f"files — the run's file is {kept}") from None

    def _remove_staged(self) -> None:
        for entry in self.outputs:
            tmp = entry.get("staged")
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass

    # ---- finishing ------------------------------------------------------------------------

    def _output_record(self, entry: dict[str, Any]) -> dict[str, Any]:
        path: Path = entry["path"]
        shown = path
        try:  # files inside the report are recorded by their final path
            rel = path.absolute().relative_to(self.work_dir)
        except ValueError:
            pass
        else:
            shown = self.recorded_dir / rel
        try:
            digest = sha256_file(entry.get("staged") or path)  # a staged file is hashed where it is written
        except OSError:
            digest = None
        return {"path": str(shown), "description": entry["description"], "sha256": digest}

    def _relocated(self, obj: Any) -> Any:
        """``obj`` (JSON) with the re-run's work folder replaced by its final place (PUBLISH_AS)."""
        reloc = PUBLISH_AS.get()
        if reloc is None or self.final_dir is None or reloc[0] not in self.final_dir.parents:
            return obj
        old, new = str(reloc[0]), str(reloc[1])

        def walk(x: Any) -> Any:
            if isinstance(x, str):
                return new if x == old else x.replace(old + os.sep, new + os.sep)
            if isinstance(x, list):
                return [walk(v) for v in x]
            if isinstance(x, dict):
                return {k: walk(v) for k, v in x.items()}
            return x

        return walk(obj)

    def metadata(self, *, complete: bool = True) -> dict[str, Any]:
        """The run.json content (JSON types only)."""
        from nanocal import __version__

        meta = {
            "nanocal_version": __version__,
            "command": self.command,
            "argv": list(self.argv),
            "call": self.call,
            "cwd": str(self.cwd),
            "started_utc": self.started_utc,
            "finished_utc": self.finished_utc,
            "seed": self.seed,
            "inputs": [dict(i) for i in self.inputs],
            "model": None if self.model is None else _model_dict(self.model),
            "model_file": None if self.model_file is None else str(self.model_file),
            "report_dir": str(self.recorded_dir),
            "options": self.options,
            "python": platform.python_version(),
            "packages": package_versions(),
            "warnings": list(self.warnings),
            "outputs": [self._output_record(o) for o in self.outputs],
            "results": self.results,
            "complete": complete,
        }
        return self._relocated(to_jsonable(meta))

    def finish(self) -> Path:
        """Write run.json and report.html, publish the folder under its final name, return it.

        Without a report (no_report): nothing is written and None is returned."""
        if self.finished:
            return self.final_dir
        if not self.writes_report:
            self.finished_utc = _iso(_utc_now())
            self._publish_staged()
            self.finished = True
            self._remove_scratch()
            return None
        try:
            from nanocal.report.html import render_html

            self.finished_utc = _iso(_utc_now())
            meta = self.metadata(complete=True)
            run_json = json.dumps(meta, indent=2, sort_keys=False, allow_nan=False) + "\n"
            items = []
            for it in self.items:
                it = self._relocated(dict(it))
                if it["kind"] == "figure":
                    it = dict(it, png=(self.work_dir / it["file"]).read_bytes())
                items.append(it)
            page = render_html(self._relocated(dict(meta, report_dir=str(self.recorded_dir))), items)
            atomic_write_text(self.work_dir / "report.html", page)
            atomic_write_text(self.work_dir / "run.json", run_json)  # last: its presence means done
            self._publish_staged()
            try:
                os.unlink(self.work_dir / OWNER_FILE)
            except OSError:
                pass
            if os.path.lexists(self.final_dir):
                self._keep = True  # the results are complete: keep them in the work folder
                raise InputError(
                    f"{self.final_dir}: appeared while the run was working; nanocal never overwrites a "
                    f"report — the results are in {self.work_dir}"
                )
            try:
                os.rename(self.work_dir, self.final_dir)
            except OSError as exc:
                if exc.errno in (errno.EEXIST, errno.ENOTEMPTY) or os.path.lexists(self.final_dir):
                    self._keep = True
                    raise InputError(
                        f"{self.final_dir}: appeared while the run was working; nanocal never overwrites "
                        f"a report — the results are in {self.work_dir}"
                    ) from None
                raise
        except BaseException as exc:
            self._mark_incomplete(exc)
            raise
        self.finished = True
        _fsync_dir(self.final_dir.parent)
        return self.final_dir

    def _mark_incomplete(self, exc: BaseException | None) -> None:
        if exc is None:
            text = "The run ended without finish(); its results are not complete.\n"
        elif isinstance(exc, Terminated):
            text = f"The run was interrupted ({exc.signal_name}).\n"
        elif _RECEIVED is not None:  # the signal surfaced as another exception (e.g. from inside a kernel)
            text = f"The run was interrupted (signal {_RECEIVED}: {type(exc).__name__}).\n"
        elif isinstance(exc, KeyboardInterrupt):
            text = "The run was interrupted (KeyboardInterrupt).\n"
        else:
            text = (
                f"The run failed: {type(exc).__name__}: {exc}\n\n"
                + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            )
        text = f"nanocal {self.command}, started {self.started_utc}\n{text}"
        try:
            if self.work_dir.is_dir():
                atomic_write_text(self.work_dir / "INCOMPLETE", text, overwrite=True)
        except Exception:  # never mask the original error
            pass

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if not self.finished:
            self._remove_staged()  # nothing unfinished under a name that looks finished
        if not self.writes_report:
            self._remove_scratch()
            return False
        if not self.finished and not self._keep and self._discardable(exc):
            # refused input (nothing was computed), a run that failed and said so in its one line (Failure),
            # or the file system refused a write (a full disk: an unfinished folder would only take its room):
            # nothing is left behind
            self._discard()
        elif not self.finished and not (self.work_dir / "INCOMPLETE").exists():
            self._mark_incomplete(exc)
        return False

    @staticmethod
    def _discardable(exc: BaseException | None) -> bool:
        """Whether a run that ends with ``exc`` leaves nothing behind: bad input, a reported failure (Failure) or
        an error of the file system; an interrupt and an unexpected error (a bug) keep the hidden folder with
        its INCOMPLETE note (what was done, the traceback)."""
        from nanocal.errors import NanocalError

        if _RECEIVED is not None or not isinstance(exc, (NanocalError, OSError)):
            return False
        return True

    def _remove_scratch(self) -> None:
        import shutil

        if self._scratch is not None:
            shutil.rmtree(self._scratch, ignore_errors=True)
            self._scratch = None

    def _discard(self) -> None:
        import shutil

        shutil.rmtree(self.work_dir, ignore_errors=True)
        for folder in self._created:
            try:
                folder.rmdir()  # only if empty
            except OSError:
                break

    def __repr__(self) -> str:
        state = "finished" if self.finished else "working"
        if not self.writes_report:
            return f"<Run {self.command} {state}, no report>"
        return f"<Run {self.command} {state} {self.final_dir if self.finished else self.work_dir}>"
