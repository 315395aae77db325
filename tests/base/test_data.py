"""Tests for nanocal.records: reading, validating and writing records."""

from __future__ import annotations

import re
import time

import numpy as np
import pandas as pd
import pytest
import scipy.io as sio
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nanocal import records as data
from nanocal.records import (
    CLOSED_COLUMNS,
    OPEN_COLUMNS,
    Record,
    read_record,
    record_from_arrays,
    sha256_file,
    write_record,
)
from nanocal.errors import InputError


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def open_frame(n: int = 50, fs: float = 1000.0, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    v = rng.uniform(-5, 5, n)
    x = rng.uniform(-1e-4, 1e-4, n)
    return pd.DataFrame({"time_s": t, "voltage_V": v, "position_m": x})


def closed_frame(n: int = 50, fs: float = 1000.0, seed: int = 0) -> pd.DataFrame:
    f = open_frame(n, fs, seed)
    return pd.DataFrame(
        {"time_s": f.time_s, "reference_m": np.full(n, 5e-5), "position_m": f.position_m, "voltage_V": f.voltage_V}
    )


def csv_text(frame: pd.DataFrame) -> str:
    lines = [",".join(frame.columns)]
    for row in frame.itertuples(index=False):
        lines.append(",".join(repr(float(v)) for v in row))
    return "\n".join(lines) + "\n"


def put(tmp_path, name: str, content) -> str:
    p = tmp_path / name
    if isinstance(content, str):
        p.write_bytes(content.encode("utf-8"))
    else:
        p.write_bytes(content)
    return str(p)


def refused(path, phrase: str, **kw) -> str:
    with pytest.raises(InputError) as exc:
        read_record(path, **kw)
    msg = str(exc.value)
    assert "\n" not in msg, msg
    assert msg.startswith(str(path)), msg
    assert phrase in msg, msg
    assert exc.value.exit_code == 2
    return msg


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".csv", ".parquet"])
@pytest.mark.parametrize("kind", ["open", "closed"])
def test_round_trip_exact_and_byte_identical(tmp_path, ext, kind):
    frame = open_frame() if kind == "open" else closed_frame()
    frame["force_N"] = np.linspace(-1, 1, len(frame)) * np.pi  # an extra column survives
    p1 = write_record(tmp_path / f"a{ext}", frame)
    rec = read_record(p1, kind="auto")
    assert rec.kind == kind
    assert list(rec.frame.columns) == list(frame.columns)
    for c in frame.columns:
        assert rec.frame[c].dtype == np.float64
        np.testing.assert_array_equal(rec.column(c), frame[c].to_numpy())
    p2 = write_record(tmp_path / f"b{ext}", rec)
    assert p1.read_bytes() == p2.read_bytes()
    assert sha256_file(p1) == sha256_file(p2)
    assert rec.sample_rate_Hz == pytest.approx(1000.0, rel=1e-12)
    assert rec.n_samples == 50
    assert rec.duration_s == pytest.approx(0.049)
    assert rec.path == p1


def test_csv_format_is_plain(tmp_path):
    p = write_record(tmp_path / "a.csv", {"time_s": np.arange(10) / 1e3, "voltage_V": np.ones(10), "position_m": np.full(10, 0.1 + 0.2)})
    text = p.read_bytes().decode()
    assert "\r" not in text
    assert text.splitlines()[0] == "time_s,voltage_V,position_m"
    assert text.splitlines()[1] == "0.0,1.0,0.30000000000000004"


def test_write_never_overwrites(tmp_path):
    frame = open_frame()
    p = write_record(tmp_path / "a.csv", frame)
    before = p.read_bytes()
    with pytest.raises(InputError):
        write_record(p, frame.assign(voltage_V=0.0))
    assert p.read_bytes() == before
    write_record(p, frame.assign(voltage_V=0.0), overwrite=True)
    assert read_record(p).voltage_V.tolist() == [0.0] * 50


def test_write_unknown_extension(tmp_path):
    with pytest.raises(InputError, match=r"unknown extension '\.xyz'"):
        write_record(tmp_path / "a.xyz", open_frame())


def test_mat_default_names(tmp_path):
    f = open_frame()
    p = tmp_path / "a.mat"
    sio.savemat(p, {"time_s": f.time_s.to_numpy(), "voltage_V": f.voltage_V.to_numpy()[:, None],
                    "position_m": f.position_m.to_numpy(), "fs": 1000.0, "note": "rig 1",
                    "position_y_m": np.zeros(50)})
    rec = read_record(p)
    assert rec.kind == "open"
    np.testing.assert_array_equal(rec.voltage_V, f.voltage_V.to_numpy())
    np.testing.assert_array_equal(rec.position_m, f.position_m.to_numpy())
    assert "position_y_m" in rec.columns and "fs" not in rec.columns and "note" not in rec.columns


def test_mat_with_mapping_closed_auto(tmp_path):
    f = closed_frame()
    p = tmp_path / "b.mat"
    sio.savemat(p, {"t": f.time_s.to_numpy(), "u": f.voltage_V.to_numpy(), "y": f.position_m.to_numpy(),
                    "r": f.reference_m.to_numpy()})
    rec = read_record(p, kind="auto", mat_columns={"time_s": "t", "voltage_V": "u", "position_m": "y", "reference_m": "r"})
    assert rec.kind == "closed"
    assert set(CLOSED_COLUMNS) <= set(rec.columns)
    np.testing.assert_array_equal(rec.reference_m, f.reference_m.to_numpy())
    np.testing.assert_array_equal(rec.time_s, f.time_s.to_numpy())
    # without the mapping the vectors are missing, and they are named
    msg = refused(p, "missing")
    assert "'time_s'" in msg and "'voltage_V'" in msg and "'position_m'" in msg


def test_mat_mapped_variable_missing(tmp_path):
    f = open_frame()
    p = tmp_path / "c.mat"
    sio.savemat(p, {"time_s": f.time_s.to_numpy(), "voltage_V": f.voltage_V.to_numpy()})
    msg = refused(p, "missing", mat_columns={"position_m": "x"})
    assert "'x' (for column 'position_m')" in msg


def test_mat_length_mismatch(tmp_path):
    f = open_frame()
    p = tmp_path / "d.mat"
    sio.savemat(p, {"time_s": f.time_s.to_numpy(), "voltage_V": f.voltage_V.to_numpy()[:40],
                    "position_m": f.position_m.to_numpy()})
    refused(p, "has 40 samples")


# --------------------------------------------------------------------------------------------
# accepted variants
# --------------------------------------------------------------------------------------------


def test_bom_and_crlf_and_spaces_accepted(tmp_path):
    f = open_frame()
    text = csv_text(f)
    bom = put(tmp_path, "bom.csv", b"\xef\xbb\xbf" + text.encode())
    crlf = put(tmp_path, "crlf.csv", text.replace("\n", "\r\n"))
    both = put(tmp_path, "both.csv", b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode() + b"\r\n\r\n")
    spaced = put(tmp_path, "sp.csv", text.replace(",", ", ").replace("time_s", " time_s "))
    for p in (bom, crlf, both, spaced):
        rec = read_record(p)
        assert rec.columns == OPEN_COLUMNS
        np.testing.assert_array_equal(rec.position_m, f.position_m.to_numpy())
        np.testing.assert_array_equal(rec.time_s, f.time_s.to_numpy())


def test_extra_columns_kept(tmp_path):
    f = open_frame()
    f.insert(1, "position_y_m", 1e-6)
    f["velocity_mps"] = 3.0
    rec = read_record(put(tmp_path, "x.csv", csv_text(f)))
    assert rec.columns == ("time_s", "position_y_m", "voltage_V", "position_m", "velocity_mps")
    assert rec.column("velocity_mps").tolist() == [3.0] * 50
    with pytest.raises(InputError, match=r"x\.csv: column 'force_N' is missing"):
        rec.column("force_N")
    with pytest.raises(InputError, match="reference_m"):
        rec.reference_m
    # arrays are copies: the record cannot be changed by accident
    a = rec.position_m
    a += 1
    assert rec.position_m[0] == f.position_m[0]


def test_generic_record_in_volts_at_610_hz(tmp_path):
    n = 300
    t = np.arange(n) / 610.0
    f = pd.DataFrame({"time_s": t, "voltage_V": 20 * np.sin(t), "position_m": 3 * np.cos(t)})
    p = put(tmp_path, "bench.csv", csv_text(f))
    rec = read_record(p, generic=True)
    assert rec.generic
    assert rec.sample_rate_Hz == pytest.approx(610.0, rel=1e-12)
    np.testing.assert_array_equal(rec.position_m, f.position_m.to_numpy())
    refused(p, "metres")  # the same file without generic=True is a unit slip


def test_six_decimals_accepted_and_jitter_refused(tmp_path):
    n = 2000
    for fs in (1000.0, 610.0):
        t = 0.0003 + np.arange(n) / fs
        text = "time_s,voltage_V,position_m\n" + "".join(f"{ti:.6f},1.0,1e-6\n" for ti in t)
        rec = read_record(put(tmp_path, f"r{int(fs)}.csv", text))
        assert rec.sample_rate_Hz == pytest.approx(fs, rel=1e-6)
    rng = np.random.default_rng(3)
    for jitter in (1e-5, 2e-6):  # 1 % and 0.2 % of a 1 ms period
        t = np.arange(n) / 1000.0 + rng.uniform(-jitter, jitter, n)
        f = pd.DataFrame({"time_s": t, "voltage_V": 1.0, "position_m": 1e-6})
        refused(put(tmp_path, "jit.csv", csv_text(f)), "not uniformly sampled")
    # a single dropped sample
    t = np.delete(np.arange(n) / 1000.0, 700)
    f = pd.DataFrame({"time_s": t, "voltage_V": 1.0, "position_m": 1e-6})
    refused(put(tmp_path, "drop.csv", csv_text(f)), "step from row 700 to row 701 (line 702)")
    # times rounded far too coarsely for the period
    t = 100 + np.arange(n) / 610.0
    text = "time_s,voltage_V,position_m\n" + "".join(f"{ti:.3f},1.0,1e-6\n" for ti in t)
    refused(put(tmp_path, "coarse.csv", text), "resolution")


def test_record_from_arrays():
    f = closed_frame()
    rec = record_from_arrays({c: f[c].to_numpy() for c in f.columns}, kind="auto", source="virtual rig")
    assert isinstance(rec, Record) and rec.kind == "closed" and rec.path is None
    with pytest.raises(InputError, match=r"^virtual rig: column 'position_m' has NaN at row 3$|^virtual rig: column 'position_m' has NaN at row 3;"):
        x = f.position_m.to_numpy().copy()
        x[2] = np.nan
        record_from_arrays({"time_s": f.time_s, "voltage_V": f.voltage_V, "position_m": x}, kind="open", source="virtual rig")
    with pytest.raises(InputError, match="differ in length"):
        record_from_arrays({"time_s": f.time_s, "voltage_V": f.voltage_V[:10], "position_m": f.position_m}, kind="open")
    with pytest.raises(InputError, match=r"^<memory>: column 'reference_m' is missing \(closed-loop"):
        record_from_arrays({c: f[c] for c in OPEN_COLUMNS}, kind="closed")


# --------------------------------------------------------------------------------------------
# malformed files
# --------------------------------------------------------------------------------------------

GOOD = csv_text(open_frame(20))
GOOD_LINES = GOOD.splitlines()


def _replace_cell(text: str, row: int, col: int, value: str) -> str:
    lines = text.splitlines()
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    return "\n".join(lines) + "\n"


def _time_text(times) -> str:
    return "time_s,voltage_V,position_m\n" + "".join(f"{t!r},0.5,1e-6\n" for t in times)


def _parquet_bytes() -> bytes:
    return data.record_bytes(open_frame(20), ".parquet")


MALFORMED = [
    ("missing.csv", "time_s,voltage_V\n" + "".join(f"{i / 1e3},1.0\n" for i in range(20)),
     "column 'position_m' is missing (open-loop records need time_s, voltage_V, position_m)"),
    ("nan.csv", _replace_cell(GOOD, 5, 1, "NaN"), "column 'voltage_V' has NaN at row 5 (line 6)"),
    ("inf.csv", _replace_cell(GOOD, 7, 2, "-inf"), "column 'position_m' has an infinite value (-inf) at row 7 (line 8)"),
    ("empty_cell.csv", _replace_cell(GOOD, 3, 2, ""), "column 'position_m' has an empty cell at row 3 (line 4)"),
    ("nonuniform.csv", _time_text([0, 0.001, 0.002, 0.0035, 0.004, 0.005, 0.006, 0.007, 0.008, 0.009, 0.01]),
     "not uniformly sampled"),
    ("decreasing.csv", _time_text([i / 1e3 for i in range(10)] + [0.005] + [0.011, 0.012]), "time decreases at row 11 (line 12)"),
    ("duplicate_time.csv", _time_text([i / 1e3 for i in range(6)] + [0.005] + [i / 1e3 for i in range(6, 15)]),
     "duplicate time stamp at row 7 (line 8)"),
    ("empty.csv", "", "the file is empty"),
    ("blank.csv", "\n\n  \n", "the file is empty"),
    ("header_only.csv", "time_s,voltage_V,position_m\n", "has a header but no data rows"),
    ("text.csv", _replace_cell(GOOD, 9, 1, "1.2V"), "column 'voltage_V' has text '1.2V' at row 9 (line 10), not a number"),
    ("micrometres.csv", "time_s,voltage_V,position_m\n" + "".join(f"{i / 1e3},1.0,{25.0 + i}\n" for i in range(20)),
     "positions must be in metres; this looks like micrometres or millimetres: pass position_unit um (or mm, nm) "
     "to convert on reading, or pass generic"),
    ("fifty_volts.csv", _replace_cell(GOOD, 4, 1, "50"), "column 'voltage_V' reaches 50 V at row 4"),
    ("garbage.csv", bytes(np.random.default_rng(7).integers(0, 256, 3000, dtype=np.uint8)), "binary data"),
    ("data.xyz", GOOD, "unknown extension '.xyz'; use .csv (also gzipped, .csv.gz), .parquet or .mat"),
    ("truncated.parquet", _parquet_bytes()[:300], "not a readable Parquet file"),
    ("semicolon.csv", GOOD.replace(",", ";"), "columns must be separated by commas; this file uses ';'"),
    ("tabs.csv", GOOD.replace(",", "\t"), "this file uses tabs"),
    ("few_rows.csv", "\n".join(GOOD_LINES[:6]) + "\n", "only 5 data rows; a record needs at least 10 samples"),
    ("latin1.csv", "time_s,voltage_V,position_m,temp_°C\n".encode("latin-1") + b"0,1,1e-6,20\n" * 12,
     "is not UTF-8 text (byte 0xb0 on line 1)"),
    ("dup_names.csv", "time_s,voltage_V,position_m,voltage_V\n" + "".join(f"{i / 1e3},1,1e-6,2\n" for i in range(20)),
     "duplicate column name 'voltage_V' (columns 2 and 4)"),
    ("no_header.csv", "\n".join(GOOD_LINES[1:]) + "\n", "holds numbers, not column names"),
    ("text_in_a_signal.csv", "time_s,voltage_V,position_m,reference_m\n" + "".join(f"{i / 1e3},1,1e-6,ok\n" for i in range(20)),
     "column 'reference_m' has text 'ok' at row 1 (line 2), not a number"),
    ("semicolon_rows.csv", "time_s,voltage_V,position_m\n" + "".join(f"{i / 1e3};1;0\n" for i in range(20)),
     "this line uses ';'"),
    ("first_row_extra.csv", GOOD.replace(GOOD_LINES[1] + "\n", GOOD_LINES[1] + ",7\n"), "line 2 has 4 fields but the header has 3"),
    ("ragged.csv", GOOD.replace(GOOD_LINES[8] + "\n", GOOD_LINES[8] + ",7\n"), "line 9 has 4 fields but the header has 3 columns"),
    ("short_row.csv", GOOD.replace(GOOD_LINES[8] + "\n", GOOD_LINES[8].rsplit(",", 1)[0] + "\n"),
     "column 'position_m' has an empty cell at row 8 (line 9)"),
    ("blank_line.csv", GOOD.replace(GOOD_LINES[8] + "\n", GOOD_LINES[8] + "\n\n"), "has an empty cell at row 9 (line 10)"),
    ("trailing_comma.csv", "\n".join(line + "," for line in GOOD_LINES) + "\n", "column 4 of the header has no name (a trailing comma?)"),
    ("utf16.csv", b"\xff\xfe" + GOOD.encode("utf-16-le"), "UTF-16"),
    ("bool.csv", "time_s,voltage_V,position_m\n" + "".join(f"{i / 1e3},{'True' if i % 2 else 'False'},1e-6\n" for i in range(20)),
     "column 'voltage_V' has text 'False' at row 1"),
    ("not_parquet.parquet", GOOD, "not a readable Parquet file"),
    ("not_mat.mat", GOOD, "not a readable MATLAB .mat file"),
    ("reference_mm.csv", "time_s,reference_m,position_m,voltage_V\n" + "".join(f"{i / 1e3},0.5,1e-6,1\n" for i in range(20)),
     "column 'reference_m' reaches 0.5 at row 1"),
]


@pytest.mark.parametrize("name,content,phrase", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_csv_like_files(tmp_path, name, content, phrase):
    p = put(tmp_path, name, content)
    kind = "auto" if name.startswith("reference") else "open"
    msg = refused(p, phrase, kind=kind)
    assert name in msg


def test_missing_file(tmp_path):
    refused(tmp_path / "nope.csv", "file not found")
    refused(tmp_path, "unknown extension")  # a folder without extension
    d = tmp_path / "dir.csv"
    d.mkdir()
    refused(d, "is a folder")


def test_missing_columns_are_all_named(tmp_path):
    p = put(tmp_path, "c.csv", "time_s,Voltage_V\n" + "".join(f"{i / 1e3},1\n" for i in range(20)))
    msg = refused(p, "columns 'voltage_V', 'position_m' are missing", kind="open")
    assert "found 'Voltage_V'" in msg
    msg = refused(put(tmp_path, "o.csv", GOOD), "column 'reference_m' is missing (closed-loop records", kind="closed")


def test_mat_without_named_vectors(tmp_path):
    p = tmp_path / "novec.mat"
    sio.savemat(p, {"t": np.arange(20) / 1e3, "u": np.ones(20)})
    msg = refused(p, "variables 'time_s', 'voltage_V', 'position_m' are missing")
    assert "novec.mat" in msg and "the file has t, u" in msg


def test_mat_with_cell_array(tmp_path):
    f = open_frame()
    p = tmp_path / "cell.mat"
    sio.savemat(p, {"time_s": f.time_s.to_numpy(), "voltage_V": f.voltage_V.to_numpy(), "position_m": f.position_m.to_numpy(),
                    "notes": np.array([np.zeros(2), "x"], dtype=object)})
    refused(p, "variable 'notes' is a MATLAB cell array")
    p2 = tmp_path / "struct.mat"
    sio.savemat(p2, {"time_s": f.time_s.to_numpy(), "s": {"a": 1.0}})
    refused(p2, "variable 's' is a MATLAB struct array")


def test_mat_matrix_and_complex_refused(tmp_path):
    f = open_frame()
    p = tmp_path / "m.mat"
    sio.savemat(p, {"time_s": f.time_s.to_numpy(), "voltage_V": np.ones((50, 2)), "position_m": f.position_m.to_numpy()})
    refused(p, "variable 'voltage_V' has shape (50, 2); expected a vector")
    p = tmp_path / "z.mat"
    sio.savemat(p, {"time_s": f.time_s.to_numpy(), "voltage_V": f.voltage_V.to_numpy() + 1j, "position_m": f.position_m.to_numpy()})
    refused(p, "complex")


def test_parquet_nulls_and_text_and_index(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    f = open_frame(20)
    cols = {c: pa.array(f[c].to_numpy()) for c in f.columns}
    cols["position_m"] = pa.array([1e-6] * 4 + [None] + [1e-6] * 15, type=pa.float64())
    pq.write_table(pa.table(cols), tmp_path / "null.parquet")
    refused(tmp_path / "null.parquet", "column 'position_m' has an empty cell (null) at row 5")
    cols["position_m"] = pa.array(["a"] * 20)
    pq.write_table(pa.table(cols), tmp_path / "str.parquet")
    refused(tmp_path / "str.parquet", "column 'position_m' holds string values, not numbers")
    g = f.copy()
    g.index = np.arange(100, 120)
    g.to_parquet(tmp_path / "idx.parquet")  # pandas writes its index as a column: it is dropped
    assert read_record(tmp_path / "idx.parquet").columns == OPEN_COLUMNS
    t = pa.Table.from_arrays([pa.array(f[c].to_numpy()) for c in f.columns] + [pa.array(np.ones(20))],
                             names=list(f.columns) + ["time_s"])
    pq.write_table(t, tmp_path / "dup.parquet")
    refused(tmp_path / "dup.parquet", "duplicate column name 'time_s'")


def test_mat_columns_only_for_mat(tmp_path):
    refused(put(tmp_path, "a.csv", GOOD), ".mat files only", mat_columns={"time_s": "t"})


def test_bad_kind():
    with pytest.raises(ValueError):
        read_record("x.csv", kind="sideways")


# --------------------------------------------------------------------------------------------
# errors name the library's parameters; the command layer rewords them with the CLI's options
# --------------------------------------------------------------------------------------------


def _cli(exc: InputError) -> str:
    from nanocal.commands._common import PARAMETER_FLAGS, reword

    return str(reword(exc, PARAMETER_FLAGS))


def test_unit_slip_hint_names_generic(tmp_path):
    p = put(tmp_path, "um.csv", "time_s,voltage_V,position_m\n" + "".join(f"{i / 1e3},1.0,{25.0 + i}\n" for i in range(20)))
    with pytest.raises(InputError) as exc:
        read_record(p)
    assert exc.value.parameter == ("position_unit", "generic") and "--" not in str(exc.value)
    assert str(exc.value).endswith("pass position_unit um (or mm, nm) to convert on reading, or pass generic for a "
                                   "non-rig record")
    assert _cli(exc.value) == (str(exc.value).replace("pass generic", "pass --generic")
                               .replace("pass position_unit", "pass --position-unit"))
    v = put(tmp_path, "v.csv", _replace_cell(GOOD, 4, 1, "50"))
    with pytest.raises(InputError) as exc:
        read_record(v)
    assert exc.value.parameter == ("voltage_unit", "generic")
    assert _cli(exc.value).endswith("check the column's units (a column in millivolts: pass --voltage-unit mV), or "
                                    "pass --generic for a non-rig record")


def test_mat_missing_variables_hint_names_the_mapping(tmp_path):
    p = tmp_path / "r.mat"
    sio.savemat(p, {"t": np.arange(20) / 1e3, "u": np.ones(20), "y": np.zeros(20)})
    msg = refused(p, "map other names with mat_columns (column -> variable)")
    assert "--" not in msg
    with pytest.raises(InputError) as exc:
        read_record(p)
    assert exc.value.parameter == "mat_columns"
    assert "map other names with --mat-columns (column -> variable)" in _cli(exc.value)
    with pytest.raises(InputError) as exc:  # the same file through `columns`, one mapping short
        read_record(p, columns={"time_s": "t", "voltage_V": "u"})
    assert exc.value.parameter == "columns"
    assert "variable 'position_m' is missing" in str(exc.value)
    assert "map other names with --columns (column -> variable)" in _cli(exc.value)


def test_mat_columns_on_csv_names_the_option(tmp_path):
    with pytest.raises(InputError) as exc:
        read_record(put(tmp_path, "a.csv", GOOD), mat_columns={"time_s": "t"})
    assert exc.value.parameter == "mat_columns"
    assert "(--mat-columns) applies to .mat files only" in _cli(exc.value)


# --------------------------------------------------------------------------------------------
# reading options: columns, time_unit, window, detrend
# --------------------------------------------------------------------------------------------


def test_default_options_change_nothing(tmp_path):
    f = closed_frame(200)
    p = put(tmp_path, "c.csv", csv_text(f))
    plain = read_record(p, kind="auto")
    explicit = read_record(p, kind="auto", columns=None, time_unit="s", window=None, detrend="none")
    for rec in (plain, explicit):
        assert rec.processing == []
        assert rec.columns == tuple(f.columns)
        for c in f.columns:
            np.testing.assert_array_equal(rec.column(c), f[c].to_numpy())
    assert plain.sample_rate_Hz == explicit.sample_rate_Hz
    assert repr(plain) == repr(explicit) and "processing" not in repr(plain)


@pytest.mark.parametrize("ext", [".csv", ".parquet", ".mat"])
def test_columns_maps_names_in_every_format(tmp_path, ext):
    f = open_frame(60)
    cols = {"t": f.time_s.to_numpy(), "u": f.voltage_V.to_numpy(), "y": f.position_m.to_numpy(),
            "force_N": np.linspace(-1.0, 1.0, 60)}
    p = tmp_path / f"r{ext}"
    if ext == ".mat":
        sio.savemat(p, cols)
    else:
        write_record(p, cols)
    mapping = {"time_s": "t", "voltage_V": "u", "position_m": "y"}
    rec = read_record(p, columns=mapping)
    assert rec.kind == "open"
    assert rec.columns == ("time_s", "voltage_V", "position_m", "force_N")
    np.testing.assert_array_equal(rec.time_s, cols["t"])
    np.testing.assert_array_equal(rec.voltage_V, cols["u"])
    np.testing.assert_array_equal(rec.position_m, cols["y"])
    np.testing.assert_array_equal(rec.column("force_N"), cols["force_N"])
    assert rec.sample_rate_Hz == pytest.approx(1000.0, rel=1e-12)
    assert rec.processing == ["columns: time_s from 't', voltage_V from 'u', position_m from 'y'"]
    if ext == ".mat":  # the older name reads the same
        old = read_record(p, mat_columns=mapping)
        np.testing.assert_array_equal(old.position_m, rec.position_m)


def test_columns_mapping_wins_over_a_column_of_the_same_name(tmp_path):
    f = open_frame(30)
    g = f.assign(y=f.position_m.to_numpy() * 0.5)
    rec = read_record(put(tmp_path, "s.csv", csv_text(g)), columns={"position_m": "y"})
    assert rec.columns == ("time_s", "voltage_V", "position_m")
    np.testing.assert_array_equal(rec.position_m, f.position_m.to_numpy() * 0.5)


def test_columns_errors_name_the_parameter(tmp_path):
    p = put(tmp_path, "a.csv", csv_text(open_frame(30)))
    msg = refused(p, "'pos' (for 'position_m') named in columns is not in the file (it has time_s, voltage_V, position_m)",
                  columns={"position_m": "pos"})
    with pytest.raises(InputError) as exc:
        read_record(p, columns={"position_m": "pos", "voltage_V": "volts"})
    assert exc.value.parameter == "columns"
    assert "'pos' (for 'position_m'), 'volts' (for 'voltage_V') named in --columns are not in the file" in _cli(exc.value)
    assert msg.startswith(p)
    for bad, phrase in (({"position_m": "y", "reference_m": "y"}, "columns maps both 'position_m' and 'reference_m' to 'y'"),
                        ({"position_m": ""}, "columns must map column names"),
                        ("time_s=t", "columns must map record columns to file columns")):
        with pytest.raises(InputError) as exc:
            read_record(p, columns=bad)
        assert str(exc.value).startswith(phrase) and exc.value.parameter == "columns"
        assert _cli(exc.value).startswith("--columns")
    with pytest.raises(InputError, match="columns and mat_columns both given") as exc:
        read_record(p, columns={"time_s": "t"}, mat_columns={"time_s": "t"})
    assert exc.value.parameter == "columns"


@pytest.mark.parametrize("unit,scale", [("ms", 1000), ("us", 1000000)])
def test_time_unit_gives_the_record_in_seconds(tmp_path, unit, scale):
    n = 300
    k = np.arange(n)
    f = open_frame(n)
    in_s = put(tmp_path, "s.csv", csv_text(f.assign(time_s=k / 1000)))
    in_unit = put(tmp_path, f"{unit}.csv", csv_text(f.assign(time_s=(k * (scale // 1000)).astype(float))))
    a = read_record(in_s)
    b = read_record(in_unit, time_unit=unit)
    for c in OPEN_COLUMNS:
        np.testing.assert_array_equal(b.column(c), a.column(c))
    assert b.sample_rate_Hz == a.sample_rate_Hz == pytest.approx(1000.0, rel=1e-12)
    assert b.duration_s == pytest.approx(0.299, rel=1e-12)
    assert b.processing and b.processing[0].startswith(f"time_unit {unit}")
    # the checks run on seconds: a jitter of 2 % of the period is refused in any unit
    t = (k * (scale // 1000)).astype(float)
    t[100] += 0.02 * scale / 1000
    msg = refused(put(tmp_path, "j.csv", csv_text(f.assign(time_s=t))), "not uniformly sampled", time_unit=unit)
    assert "median step is 0.001 s" in msg


def test_time_unit_errors(tmp_path):
    p = put(tmp_path, "a.csv", GOOD)
    for bad in ("h", "S", None, 1000):
        with pytest.raises(InputError) as exc:
            read_record(p, time_unit=bad)
        assert str(exc.value).startswith("time_unit must be one of s, ms, us, got ")
        assert exc.value.parameter == "time_unit"
        assert _cli(exc.value).startswith("--time-unit must be one of s, ms, us")


def test_window_keeps_exactly_the_samples_in_it(tmp_path):
    n = 1000
    f = closed_frame(n)
    p = put(tmp_path, "w.csv", csv_text(f))
    t = [i / 1000 for i in range(n)]
    for start, stop in ((0.1, 0.2), (0.1005, 0.2), (None, 0.05), (0.95, None), (-5.0, 99.0), (0.3, 0.3095)):
        inside = [i for i, ti in enumerate(t) if (start is None or ti >= start) and (stop is None or ti <= stop)]
        rec = read_record(p, kind="closed", window=(start, stop))
        assert rec.n_samples == len(inside)
        for c in f.columns:
            np.testing.assert_array_equal(rec.column(c), f[c].to_numpy()[inside[0]:inside[-1] + 1])
        assert rec.sample_rate_Hz == pytest.approx(1000.0, rel=1e-9)
        assert rec.processing[-1].startswith("window [")
    assert read_record(p, window=(0.1, 0.2)).n_samples == 101
    assert read_record(p, window=[None, 0.05]).n_samples == 51
    assert read_record(p, window=(0.95, None)).n_samples == 50


def test_window_errors(tmp_path):
    p = put(tmp_path, "w.csv", csv_text(open_frame(100)))
    msg = refused(p, "the window [0.01, 0.015] s keeps 6 of the record's 100 samples", window=(0.01, 0.015))
    assert "a record needs at least 10" in msg
    with pytest.raises(InputError) as exc:
        read_record(p, window=(5.0, 6.0))
    assert exc.value.parameter == "window" and "the --window [5, 6] s keeps 0 of" in _cli(exc.value)
    for bad in ((0.2, 0.1), (0.1, 0.1), "0.1:0.2", (0.1,), (0.0, float("nan")), (True, 1.0), 0.5):
        with pytest.raises(InputError) as exc:
            read_record(p, window=bad)
        assert str(exc.value).startswith("window must ") and exc.value.parameter == "window"
        assert _cli(exc.value).startswith("--window must ")


def test_detrend_offset_and_linear(tmp_path):
    n = 400
    f = open_frame(n)
    t = f.time_s.to_numpy()
    f["position_m"] = 2e-5 + 3e-4 * t + 1e-6 * np.sin(2 * np.pi * 7 * t) + 1e-6 * t**2
    f["voltage_V"] = 0.5 - 0.2 * t + 0.1 * np.cos(2 * np.pi * 3 * t)
    p = put(tmp_path, "d.csv", csv_text(f))
    off = read_record(p, kind="open", detrend="offset")
    assert abs(off.position_m.mean()) < 1e-18 and abs(off.voltage_V.mean()) < 1e-14
    np.testing.assert_allclose(off.position_m, f.position_m - f.position_m.mean(), rtol=0, atol=1e-19)
    np.testing.assert_allclose(off.voltage_V, f.voltage_V - f.voltage_V.mean(), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(off.time_s, t)
    assert off.processing[-1].startswith("detrend offset: removed the mean from position_m")
    lin = read_record(p, kind="open", detrend="linear")
    for c in ("position_m", "voltage_V"):
        x = f[c].to_numpy()
        expected = x - np.polyval(np.polyfit(t, x, 1), t)  # an independent least-squares line
        np.testing.assert_allclose(lin.column(c), expected, rtol=0, atol=1e-12 * np.max(np.abs(x)))
        assert abs(np.polyfit(t, lin.column(c), 1)[0]) < 1e-9 * np.max(np.abs(x))
    assert lin.processing[-1].startswith("detrend linear: removed a straight line")
    # detrend acts on the window only
    w = read_record(p, kind="open", window=(0.1, 0.2), detrend="offset")
    inside = f[(t >= 0.1) & (t <= 0.2)]
    np.testing.assert_allclose(w.position_m, inside.position_m - inside.position_m.mean(), rtol=0, atol=1e-19)
    assert [s.split()[0] for s in w.processing] == ["window", "detrend"]
    # a closed-loop record is refused: its reference is in the encoder's frame, its voltage holds the stage
    fc = closed_frame(n)
    pc = put(tmp_path, "c.csv", csv_text(fc))
    with pytest.raises(InputError) as exc:
        read_record(pc, kind="closed", detrend="offset")
    assert "open-loop records only" in str(exc.value) and exc.value.parameter == "detrend"
    assert read_record(pc, kind="closed", detrend="none").position_m.size == n
    with pytest.raises(InputError) as exc:
        read_record(p, detrend="mean")
    assert str(exc.value) == "detrend must be one of none, offset, linear, got 'mean'"
    assert exc.value.parameter == "detrend" and _cli(exc.value).startswith("--detrend must be one of")


# --------------------------------------------------------------------------------------------
# property-based
# --------------------------------------------------------------------------------------------

finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def frames(draw):
    n = draw(st.integers(10, 40))
    kind = draw(st.sampled_from(["open", "closed"]))
    generic = draw(st.booleans())
    h = draw(st.floats(1e-5, 1.0, **finite))
    t0 = draw(st.floats(-1e3, 1e3, **finite))
    t = t0 + np.arange(n) * h
    if generic:
        val = st.floats(-data.MAX_ABS_VALUE, data.MAX_ABS_VALUE, **finite)  # beyond: refused, whatever the units
        v_el = p_el = val
    else:
        v_el = st.floats(-10.5, 10.5, **finite)
        p_el = st.floats(-0.01, 0.01, **finite)
    v = np.array(draw(st.lists(v_el, min_size=n, max_size=n)))
    x = np.array(draw(st.lists(p_el, min_size=n, max_size=n)))
    cols = {"time_s": t}
    if kind == "closed":
        cols["reference_m"] = np.array(draw(st.lists(p_el, min_size=n, max_size=n)))
    cols["position_m"] = x
    cols["voltage_V"] = v
    if draw(st.booleans()):
        cols["force_N"] = np.array(draw(st.lists(st.floats(-data.MAX_ABS_VALUE, data.MAX_ABS_VALUE, **finite), min_size=n, max_size=n)))
    return pd.DataFrame(cols), kind, generic


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=frames(), ext=st.sampled_from([".csv", ".parquet"]))
def test_property_round_trip(tmp_path_factory, case, ext):
    frame, kind, generic = case
    folder = tmp_path_factory.mktemp("rt")
    p = write_record(folder / f"r{ext}", frame)
    rec = read_record(p, kind="auto", generic=generic)
    assert rec.kind == kind
    assert list(rec.frame.columns) == list(frame.columns)
    for c in frame.columns:
        np.testing.assert_array_equal(rec.column(c), frame[c].to_numpy())
    p2 = write_record(folder / f"s{ext}", rec)
    assert p.read_bytes() == p2.read_bytes()


BAD_CELLS = ["NaN", "nan", "", "abc", "1..2", "--1", "0x1F", "1e", "inf", "-inf", "1,2"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    n=st.integers(10, 40),
    data_=st.data(),
    bad=st.sampled_from(BAD_CELLS),
)
def test_property_corrupted_cell_is_refused_with_its_row(tmp_path_factory, n, data_, bad):
    frame = open_frame(n, seed=n)
    row = data_.draw(st.integers(0, n - 1))
    col = data_.draw(st.integers(0, 2))
    text = _replace_cell(csv_text(frame), row + 1, col, bad)
    p = tmp_path_factory.mktemp("bad") / "corrupt.csv"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        read_record(p)
    msg = str(exc.value)
    assert msg.startswith(str(p)) and "\n" not in msg
    if bad == "1,2":  # an extra comma: the line has one field too many
        assert f"line {row + 2} has 4 fields" in msg
    else:
        assert f"column '{OPEN_COLUMNS[col]}'" in msg, msg
        assert re.search(rf"at row {row + 1} \(line {row + 2}\)", msg), msg


# --------------------------------------------------------------------------------------------
# size
# --------------------------------------------------------------------------------------------


def test_million_identical_rows_read_fast(tmp_path):
    n = 1_000_000
    t = np.arange(n) / 1000.0
    frame = pd.DataFrame({"time_s": t, "voltage_V": np.full(n, 2.5), "position_m": np.full(n, 1e-5)})
    p = tmp_path / "big.csv"
    p.write_bytes(data.record_bytes(frame, ".csv"))
    start = time.perf_counter()
    rec = read_record(p)
    elapsed = time.perf_counter() - start
    assert rec.n_samples == n
    assert rec.sample_rate_Hz == pytest.approx(1000.0, rel=1e-12)
    np.testing.assert_array_equal(rec.time_s, t)
    assert elapsed < 5.0, f"reading 10^6 rows took {elapsed:.2f} s"


def test_a_gzipped_csv_reads_as_the_csv_it_holds_and_a_broken_one_is_refused(tmp_path):
    import gzip

    from nanocal.errors import InputError
    from nanocal.records import read_record

    text = "time_s,voltage_V,position_m\n" + "".join(f"{i / 1000:.3f},{0.01 * (i % 7):.3f},{1e-6 * (i % 5):.6g}\n"
                                                     for i in range(200))
    (tmp_path / "r.csv").write_text(text)
    with gzip.open(tmp_path / "r.csv.gz", "wt") as f:
        f.write(text)
    a = read_record(tmp_path / "r.csv", "open")
    b = read_record(tmp_path / "r.csv.gz", "open")
    assert a.frame.equals(b.frame) and b.sample_rate_Hz == a.sample_rate_Hz
    (tmp_path / "bad.csv.gz").write_bytes(b"not gzip at all")
    with pytest.raises(InputError, match="bad.csv.gz: is not a readable gzip file"):
        read_record(tmp_path / "bad.csv.gz", "open")


# --------------------------------------------------------------------------------------------
# CSV files as a lab's logger writes them (issue 25 item 6): comments, a preamble, a units row,
# other separators and decimal marks, a text column


def _same_as_good(rec):
    ref = read_record(put_good_once(), "open")
    for col in OPEN_COLUMNS:
        np.testing.assert_array_equal(rec.column(col), ref.column(col))


_GOOD_PATH: list = []


def put_good_once():
    if not _GOOD_PATH:
        import tempfile
        from pathlib import Path

        d = Path(tempfile.mkdtemp())
        _GOOD_PATH.append(put(d, "good.csv", GOOD))
    return _GOOD_PATH[0]


def test_comment_lines_are_refused_with_the_option_and_read_with_it(tmp_path):
    text = "# logger v1.2, stage 3\n# 2026-12-20\n" + GOOD_LINES[0] + "\n# started\n" + "\n".join(GOOD_LINES[1:]) + "\n"
    p = put(tmp_path, "comments.csv", text)
    refused(p, "line 1 starts with '#', a comment; the first line must be the header row (to leave out comment "
               "lines, pass comment '#'")
    rec = read_record(p, comment="#")
    _same_as_good(rec)
    assert any("3 comment line(s) left out" in n for n in rec.processing)
    # a bad cell is named with its line in the file (comment lines counted)
    bad = text.replace(GOOD_LINES[5] + "\n", GOOD_LINES[5].rsplit(",", 1)[0] + ",x\n")
    refused(put(tmp_path, "bad.csv", bad), "column 'position_m' has text 'x' at row 5 (line 9)", comment="#")


def test_a_preamble_is_skipped_with_skip_rows_and_named_without(tmp_path):
    p = put(tmp_path, "pre.csv", "Logger XYZ\nDate 2026-12-20\n" + GOOD)
    refused(p, "line 3 has 3 fields but the header has 1 column; is the header a logger's preamble line? "
               "pass skip_rows N")
    rec = read_record(p, skip_rows=2)
    _same_as_good(rec)
    refused(p, "skip_rows 99: the file has only", skip_rows=99)


def test_a_units_row_is_read_as_units_and_checked_against_the_time_unit(tmp_path):
    rows = "\n".join(GOOD_LINES[1:]) + "\n"
    rec = read_record(put(tmp_path, "units.csv", GOOD_LINES[0] + "\n[s],[V],[m]\n" + rows))
    _same_as_good(rec)
    assert any("line 2 read as a units row (time_s: [s], voltage_V: [V], position_m: [m])" in n for n in rec.processing)
    ms = put(tmp_path, "ms.csv", GOOD_LINES[0] + "\nms,V,m\n" + rows)
    refused(ms, "the units row gives the time column 'time_s' in ms, but it is read in s; pass time_unit ms")


@pytest.mark.parametrize("sep, decimal", [(";", ","), ("tab", "."), ("tab", ","), ("|", ".")])
def test_other_separators_and_decimal_commas(tmp_path, sep, decimal):
    char = "\t" if sep == "tab" else sep
    text = "\n".join(line.replace(",", char) if decimal == "." else line.replace(",", char).replace(".", ",")
                     for line in GOOD_LINES) + "\n"
    p = put(tmp_path, f"sep{ord(char)}{decimal == ','}.csv", text)
    refused(p, "columns must be separated by commas; this file uses")
    rec = read_record(p, sep=sep, decimal=decimal)
    _same_as_good(rec)
    if decimal == ",":  # the separator right, the decimal mark not: named
        with pytest.raises(InputError, match=r"a decimal comma\? pass decimal ','"):
            read_record(p, sep=sep)


def test_dialect_options_are_checked_and_apply_to_csv_only(tmp_path):
    p = put(tmp_path, "good.csv", GOOD)
    for kw, phrase in (({"comment": "ab"}, "comment must be one character"), ({"skip_rows": -1}, "skip_rows must be"),
                       ({"sep": "x"}, "sep must be one of"), ({"decimal": ";"}, "decimal must be"),
                       ({"decimal": ","}, "sep and decimal are both ','")):
        with pytest.raises(InputError, match=re.escape(phrase)):
            read_record(p, **kw)
    q = tmp_path / "r.parquet"
    write_record(q, read_record(p))
    refused(str(q), "sep applies to CSV files only", sep=";")


def test_a_text_column_that_is_not_a_signal_is_left_out(tmp_path):
    text = GOOD_LINES[0] + ",status,position_y_m\n" + "".join(f"{line},OK,0\n" for line in GOOD_LINES[1:])
    rec = read_record(put(tmp_path, "status.csv", text))
    _same_as_good(rec)
    assert "status" not in rec.columns and "position_y_m" in rec.columns
    assert any("column 'status' holds text, not numbers: left out" in n for n in rec.processing)
    # a numeric extra column with one bad cell is still refused (it is data, not a text column)
    bad = GOOD_LINES[0] + ",temp_C\n" + "".join(f"{line},{'x' if i == 3 else 20}\n" for i, line in enumerate(GOOD_LINES[1:]))
    refused(put(tmp_path, "bad.csv", bad), "column 'temp_C' has text 'x' at row 4 (line 5)")


def test_the_reading_options_reach_every_command(tmp_path):
    """The CLI's one bundle of reading options: the dialect options on check, identify and diagnose."""
    from tests.helpers import run_cli

    text = "# a logger\n" + "\n".join(line.replace(",", ";").replace(".", ",") for line in GOOD_LINES) + "\n"
    put(tmp_path, "lab.csv", text)
    for cmd in ("check", "identify", "diagnose", "compare"):
        p = run_cli([cmd, "--help"], tmp_path)
        assert all(opt in p.stdout for opt in ("--comment", "--skip-rows", "--sep", "--decimal")), cmd
    p = run_cli(["check", "lab.csv", "--comment", "#", "--sep", ";", "--decimal", ",", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    import json

    out = json.loads(p.stdout)
    assert out["n_samples"] == len(GOOD_LINES) - 1
    assert any("decimal ','" in n for n in out["reading"][0]["processing"])
    p = run_cli(["check", "lab.csv", "--sep", ";"], tmp_path)
    assert p.returncode == 2 and "pass --comment '#'" in p.stderr and "Traceback" not in p.stderr
