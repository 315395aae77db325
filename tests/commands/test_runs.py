"""Atomic writes, JSON conversion and the report folder of a run (nanocal.runs, nanocal.report)."""

from __future__ import annotations

import base64
import dataclasses
import datetime as dt
import hashlib
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nanocal.report import run as runs
from nanocal.errors import InputError
from nanocal.report.html import format_cell, render_html
from nanocal.report.run import Run
from nanocal.fileio import atomic_write_bytes, atomic_write_text, sha256_file, to_jsonable
from nanocal.plotting import new_figure

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DATA_URI = re.compile(r"data:image/png;base64,([A-Za-z0-9+/=]+)")


def _no_nan(text: str) -> None:
    raise AssertionError(f"non-standard JSON constant {text}")


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ---- atomic writes -------------------------------------------------------------------------


def test_atomic_write_creates_parents_and_returns_path(tmp_path):
    target = tmp_path / "a" / "b" / "out.txt"
    assert atomic_write_text(target, "hello\n") == target
    assert target.read_text() == "hello\n"
    assert _listing(target.parent) == ["out.txt"]


def test_atomic_write_never_overwrites(tmp_path):
    target = tmp_path / "model.toml"
    target.write_text("original")
    with pytest.raises(InputError) as info:
        atomic_write_text(target, "new")
    assert str(target) in str(info.value)
    assert "already exists" in str(info.value)
    assert target.read_text() == "original"
    assert _listing(tmp_path) == ["model.toml"]  # no temp file left


def test_atomic_write_refuses_when_file_appears_during_write(tmp_path, monkeypatch):
    """The final check is the link itself: a file created after the early check is kept."""
    target = tmp_path / "x.bin"
    real_fsync = os.fsync

    def fsync_then_race(fd):
        real_fsync(fd)
        if not target.exists():
            target.write_bytes(b"theirs")

    monkeypatch.setattr(runs.os, "fsync", fsync_then_race)
    with pytest.raises(InputError, match="already exists"):
        atomic_write_bytes(target, b"ours")
    assert target.read_bytes() == b"theirs"
    assert _listing(tmp_path) == ["x.bin"]


def test_atomic_write_overwrite_replaces(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    atomic_write_bytes(target, b"new", overwrite=True)
    assert target.read_bytes() == b"new"
    assert _listing(tmp_path) == ["out.bin"]


def test_atomic_write_cleans_temp_file_on_failure(tmp_path, monkeypatch):
    def broken_fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(runs.os, "fsync", broken_fsync)
    with pytest.raises(OSError):
        atomic_write_bytes(tmp_path / "out.bin", b"data")
    assert _listing(tmp_path) == []

    (tmp_path / "keep.bin").write_bytes(b"old")
    with pytest.raises(OSError):
        atomic_write_bytes(tmp_path / "keep.bin", b"data", overwrite=True)
    assert _listing(tmp_path) == ["keep.bin"]
    assert (tmp_path / "keep.bin").read_bytes() == b"old"


def test_atomic_write_cleans_temp_file_when_writer_raises(tmp_path, monkeypatch):
    real_fdopen = os.fdopen

    class BadFile:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()
            return False

        def write(self, data):
            self.f.write(data[:2])
            raise RuntimeError("writer failed")

    monkeypatch.setattr(runs.os, "fdopen", lambda fd, mode: BadFile(real_fdopen(fd, mode)))
    with pytest.raises(RuntimeError, match="writer failed"):
        atomic_write_bytes(tmp_path / "out.bin", b"data")
    assert _listing(tmp_path) == []


def test_atomic_write_without_hard_links(tmp_path, monkeypatch):
    def no_link(src, dst):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(runs.os, "link", no_link)
    target = tmp_path / "out.txt"
    atomic_write_text(target, "first")
    assert target.read_text() == "first"
    with pytest.raises(InputError, match="already exists"):
        atomic_write_text(target, "second")
    assert target.read_text() == "first"
    assert _listing(tmp_path) == ["out.txt"]


def test_sha256_file_streams(tmp_path):
    data = os.urandom(3 * 1024 + 17)
    p = tmp_path / "blob"
    p.write_bytes(data)
    assert sha256_file(p, chunk_size=1000) == hashlib.sha256(data).hexdigest()


# ---- to_jsonable ---------------------------------------------------------------------------


@dataclasses.dataclass
class _Point:
    x: float
    where: Path


def test_to_jsonable_numpy_nan_and_friends():
    obj = {
        "f32": np.float32(1.5),
        "f64": np.float64(2.25),
        "i64": np.int64(7),
        "u8": np.uint8(3),
        "b": np.bool_(True),
        "arr": np.array([[1.0, np.nan], [np.inf, -np.inf]]),
        "iarr": np.arange(3),
        "scalar_arr": np.array(4.5),
        "nan": float("nan"),
        "inf": math.inf,
        "tuple": (1, (2, 3)),
        "path": Path("a/b.csv"),
        "point": _Point(np.float64(1.0), Path("p")),
        "complex": 1 + 2j,
        3: "int key",
        "when": dt.datetime(2024, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc),
    }
    out = to_jsonable(obj)
    assert out["f32"] == 1.5 and type(out["f32"]) is float
    assert out["f64"] == 2.25 and type(out["f64"]) is float
    assert out["i64"] == 7 and type(out["i64"]) is int
    assert out["u8"] == 3 and type(out["u8"]) is int
    assert out["b"] is True
    assert out["arr"] == [[1.0, None], [None, None]]
    assert out["iarr"] == [0, 1, 2] and all(type(v) is int for v in out["iarr"])
    assert out["scalar_arr"] == 4.5
    assert out["nan"] is None and out["inf"] is None
    assert out["tuple"] == [1, [2, 3]]
    assert out["path"] == str(Path("a/b.csv"))
    assert out["point"] == {"x": 1.0, "where": "p"}
    assert out["complex"] == {"real": 1.0, "imag": 2.0}
    assert out["3"] == "int key"
    assert out["when"] == "2024-01-02T03:04:05+00:00"
    json.dumps(out, allow_nan=False)  # must not raise


def test_to_jsonable_uses_to_dict_and_refuses_unknown():
    class M:
        def to_dict(self):
            return {"k": np.float64(np.nan)}

    assert to_jsonable(M()) == {"k": None}
    with pytest.raises(TypeError, match="object"):
        to_jsonable(object())


# ---- Run -----------------------------------------------------------------------------------


def test_existing_report_dir_is_refused_before_anything_is_created(in_tmp):
    target = in_tmp / "out"
    target.mkdir()
    (target / "mine.txt").write_text("keep")
    with pytest.raises(InputError) as info:
        Run("step", ["step"], report_dir=target)
    msg = str(info.value)
    assert msg.startswith("--report-dir") and str(target) in msg and "already exists" in msg
    assert _listing(in_tmp) == ["out"]
    assert _listing(target) == ["mine.txt"]


def test_missing_input_is_refused_before_anything_is_created(in_tmp):
    with pytest.raises(InputError, match="nope.csv"):
        Run("identify", ["identify", "nope.csv"], inputs=[in_tmp / "nope.csv"])
    assert _listing(in_tmp) == []


def _make_inputs(folder: Path) -> list[Path]:
    a = folder / "chirp.csv"
    a.write_text("time_s,voltage_V,position_m\n0,0,0\n0.001,0.1,1e-6\n")
    b = folder / "step.csv"
    b.write_bytes(os.urandom(2000))
    return [a, b]


class _FakeModel:
    def to_dict(self):
        return {"model": {"format_version": 1, "name": "test <rig>"}, "linear": {"mass_kg": 0.5}}


def test_finished_run_has_complete_record_and_self_contained_report(in_tmp):
    inputs = _make_inputs(in_tmp)
    target = in_tmp / "reports" / "my run"
    run = Run(
        "identify",
        ["nanocal", "identify", str(inputs[0]), "--seed", "3"],
        report_dir=target,
        seed=3,
        model=_FakeModel(),
        model_file=in_tmp / "m.toml",
        inputs=inputs,
        options={"order": 2, "ratio": np.float64(0.5)},
    )
    assert not target.exists()
    assert run.work_dir == target.parent / ".my run.partial" and run.work_dir.is_dir()

    for i in range(2):
        fig, ax = new_figure()
        ax.plot([0, 1, 2], [0, i, 4])
        run.add_figure(fig, f"fig{i}", f"Figure title {i}", caption="a caption with <b>")
    run.add_table("Parameters", ["name", "value"], [["mass", 0.123456789], ["nan", float("nan")], ["n", 3]],
                  note="one sigma")
    run.add_text("Log", "line 1\nline 2")
    run.add_warning("fit is only 50 %")
    data = run.path_for("data.csv")
    data.write_text("x\n1\n")
    run.add_output(data, "the recorded data")
    run.results = {"fit_percent": np.float64(97.5), "bad": float("nan"), "arr": np.array([1.0, 2.0])}

    final = run.finish()
    assert final == target.absolute()
    assert final.is_dir()
    assert _listing(target.parent) == ["my run"]  # no .partial left
    assert set(_listing(final)) == {"fig0.png", "fig1.png", "data.csv", "run.json", "report.html"}

    text = (final / "run.json").read_text()
    meta = json.loads(text, parse_constant=_no_nan)
    assert meta["complete"] is True
    assert meta["command"] == "identify"
    assert meta["argv"] == ["nanocal", "identify", str(inputs[0]), "--seed", "3"]
    assert meta["cwd"] == str(in_tmp)
    assert meta["seed"] == 3
    assert meta["started_utc"].endswith("Z") and meta["finished_utc"].endswith("Z")
    assert [i["path"] for i in meta["inputs"]] == [str(p) for p in inputs]
    for rec, p in zip(meta["inputs"], inputs):
        assert rec["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
    assert meta["model"]["model"]["name"] == "test <rig>"
    assert meta["model_file"] == str(in_tmp / "m.toml")
    assert meta["options"] == {"order": 2, "ratio": 0.5}
    assert set(meta["packages"]) == {"numpy", "scipy", "control", "numba", "pandas", "matplotlib", "typer"}
    assert meta["packages"]["numpy"] == np.__version__
    assert meta["warnings"] == ["fit is only 50 %"]
    assert meta["outputs"] == [{"path": str(final / "data.csv"), "description": "the recorded data",
                                "sha256": hashlib.sha256(b"x\n1\n").hexdigest()}]
    assert meta["results"] == {"fit_percent": 97.5, "bad": None, "arr": [1.0, 2.0]}
    from nanocal import __version__

    assert meta["nanocal_version"] == __version__
    assert list(meta)[:3] == ["nanocal_version", "command", "argv"] and list(meta)[-1] == "complete"

    page = (final / "report.html").read_text(encoding="utf-8")
    images = DATA_URI.findall(page)
    assert len(images) == 2
    for name, b64 in zip(["fig0.png", "fig1.png"], images):
        assert base64.b64decode(b64) == (final / name).read_bytes()
        assert base64.b64decode(b64).startswith(PNG_MAGIC)
    rest = DATA_URI.sub("", page)
    assert "http" not in rest.lower()
    assert "<script" not in rest.lower() and "<link" not in rest.lower()
    assert "Figure title 0" in rest and "a caption with &lt;b&gt;" in rest
    assert "0.1235" in rest and "0.123457" not in rest  # 4 significant digits in tables (issue 15)
    assert "fit is only 50 %" in rest and 'class="warning"' in rest
    assert "line 1\nline 2" in rest
    assert "test &lt;rig&gt;" in rest
    assert hashlib.sha256(inputs[1].read_bytes()).hexdigest() in rest
    assert "&quot;fit_percent&quot;: 97.5" in rest
    assert run.finish() == final  # idempotent
    assert run.final_path_for("data.csv") == final / "data.csv"


def test_failed_run_leaves_only_partial_with_incomplete(in_tmp):
    with pytest.raises(RuntimeError, match="fit diverged"):
        with Run("diagnose", ["diagnose"]) as run:
            fig, ax = new_figure()
            run.add_figure(fig, "before", "Before")
            raise RuntimeError("fit diverged")
    entries = _listing(in_tmp / "reports")
    assert len(entries) == 1
    name = entries[0]
    assert name.startswith(".") and name.endswith(".partial") and "-diagnose-" in name
    partial = in_tmp / "reports" / name
    assert (partial / "INCOMPLETE").read_text().count("fit diverged") >= 1
    assert not (partial / "run.json").exists()
    assert not run.final_dir.exists()


def test_run_left_without_finish_is_marked_incomplete(in_tmp):
    with Run("step", ["step"], report_dir="out") as run:
        pass
    assert _listing(in_tmp) == [".out.partial"]
    assert "without finish" in (run.work_dir / "INCOMPLETE").read_text()


def test_failure_inside_finish_leaves_partial_without_run_json(in_tmp):
    run = Run("step", ["step"], report_dir="out")
    run.results = {"bad": object()}
    with pytest.raises(TypeError):
        run.finish()
    assert _listing(in_tmp) == [".out.partial"]
    assert not (run.work_dir / "run.json").exists()
    assert (run.work_dir / "INCOMPLETE").exists()


def test_final_folder_appearing_meanwhile_is_not_replaced(in_tmp):
    run = Run("step", ["step"], report_dir="out")
    (in_tmp / "out").mkdir()
    with pytest.raises(InputError, match="appeared"):
        run.finish()
    assert _listing(in_tmp / "out") == []
    assert (in_tmp / ".out.partial").is_dir()


def test_two_runs_in_the_same_second_get_different_folders(in_tmp, monkeypatch):
    fixed = dt.datetime(2024, 5, 6, 7, 8, 9, tzinfo=dt.timezone.utc)
    monkeypatch.setattr(runs, "_utc_now", lambda: fixed)
    ids = iter(["aaaaaa", "aaaaaa", "bbbbbb"])  # the second run collides once, then retries
    monkeypatch.setattr(runs, "_short_id", lambda: next(ids))
    first = Run("step", ["step"])
    second = Run("step", ["step"])
    assert first.final_dir != second.final_dir
    assert first.final_dir.name == "20240506T070809Z-step-aaaaaa"
    assert second.final_dir.name == "20240506T070809Z-step-bbbbbb"
    assert first.finish() == in_tmp / "reports" / "20240506T070809Z-step-aaaaaa"
    second.finish()
    assert _listing(in_tmp / "reports") == ["20240506T070809Z-step-aaaaaa", "20240506T070809Z-step-bbbbbb"]


def test_two_real_runs_get_different_folders(in_tmp):
    a, b = Run("range", ["range"]), Run("range", ["range"])
    assert a.final_dir != b.final_dir and a.work_dir != b.work_dir
    assert re.fullmatch(r"\d{8}T\d{6}Z-range-[0-9a-f]{6}", a.final_dir.name)
    a.finish(), b.finish()
    assert len(_listing(in_tmp / "reports")) == 2


def test_path_for_rejects_escapes_and_reserved_names(in_tmp):
    run = Run("step", ["step"], report_dir="out")
    for bad in ["../x", "/abs/x", "run.json", "report.html", "INCOMPLETE"]:
        with pytest.raises(ValueError):
            run.path_for(bad)
    assert run.path_for("sub/x.csv").parent.is_dir()


def test_real_model_is_recorded(in_tmp):
    from nanocal.model import default_model

    model = default_model()
    run = Run("range", ["range"], report_dir="out", model=model)
    final = run.finish()
    meta = json.loads((final / "run.json").read_text(), parse_constant=_no_nan)
    assert meta["model"] == to_jsonable(model.to_dict())
    assert meta["model_file"] is None
    assert meta["seed"] is None and meta["inputs"] == []


# ---- report rendering ----------------------------------------------------------------------


def test_format_cell():
    assert format_cell(3.14159265358979) == ("3.142", "num")  # 4 significant digits in tables (issue 15)
    assert format_cell(np.float32(1e-9))[0] == "1e-09"
    assert format_cell(np.int64(12)) == ("12", "num")
    assert format_cell(None)[1] == "none"
    assert format_cell(float("nan"))[0] == "NaN"
    assert format_cell("<x>")[0] == "&lt;x&gt;"


def test_render_html_minimal_meta():
    page = render_html({"command": "range", "argv": [], "results": {}}, [])
    assert page.startswith("<!DOCTYPE html>") and "nanocal range" in page and "http" not in page


def test_importing_runs_does_not_import_matplotlib_or_numpy():
    code = "import sys, nanocal.report.run, nanocal.report.html; print('matplotlib' in sys.modules, 'numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
