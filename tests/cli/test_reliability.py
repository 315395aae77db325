"""Reliability (issue 9): the complete bad-input battery, no data lost, reproducible runs, untrusted files.

Every battery case runs nanocal as a user does (``python -m nanocal ...`` in a fresh folder) and
must give exit code 2 and exactly one stderr line starting ``error:`` that names the culprit (the
file or the option), no traceback, nothing on stdout, and must write nothing: the folder is the
same before and after (no new file, no ``reports/`` folder).

tests/test_cli.py and tests/test_data.py hold earlier, smaller versions of parts of this battery
(and tests/test_data.py the reader's message details); this file is the complete one.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from nanocal import records as data
from nanocal.model import Effect, default_model
from tests import helpers
from tests.helpers import REPO, run_cli

TIMEOUT = 600


def nanocal(args, cwd, **kw):
    return run_cli(args, cwd, timeout=TIMEOUT, **kw)


snapshot = helpers.snapshot


def assert_refused(args, cwd: Path, culprit: str):
    """Exit 2, one `error:` line naming the culprit, no traceback, nothing written."""
    before = snapshot(cwd)
    had = {name: (cwd / name).exists() for name in ("reports", "data")}
    p = nanocal(args, cwd)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, (args, p.returncode, p.stderr[-2000:])
    assert len(lines) == 1, (args, p.stderr)
    assert lines[0].startswith("error:"), (args, p.stderr)
    assert culprit in lines[0], (args, culprit, lines[0])
    assert "Traceback" not in p.stderr and p.stdout == "", (args, p.stdout, p.stderr)
    assert snapshot(cwd) == before, (args, sorted(set(snapshot(cwd)) - set(before)))
    for name, existed in had.items():
        assert existed or not (cwd / name).exists(), name  # not even an empty reports/ or data/ folder
    return lines[0]


# ============================================================================================
# Files the cases are built from
# ============================================================================================

FS = 1000.0
OPEN_HEADER = "time_s,voltage_V,position_m"
CLOSED_HEADER = "time_s,reference_m,position_m,voltage_V"


def _prbs_like(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(np.sign(rng.standard_normal(n // 4 + 1)), 4)[:n] * 0.2


def open_rows(n: int = 400) -> list[str]:
    t = np.arange(n) / FS
    u = _prbs_like(n)
    x = 1e-6 * np.sin(2 * np.pi * 40 * t)
    return [f"{a!r},{b!r},{c!r}" for a, b, c in zip(t.tolist(), u.tolist(), x.tolist())]


def closed_rows(n: int = 400, target: float = 1e-4) -> list[str]:
    t = np.arange(n) / FS
    r = np.full(n, target)
    x = target * (1 - np.exp(-t / 0.02))
    v = np.full(n, 0.3)
    return [f"{a!r},{b!r},{c!r},{d!r}" for a, b, c, d in zip(t.tolist(), r.tolist(), x.tolist(), v.tolist())]


def csv(header: str, rows: list[str], nl: str = "\n") -> str:
    return nl.join([header, *rows]) + nl


GOOD_OPEN = csv(OPEN_HEADER, open_rows())
GOOD_CLOSED = csv(CLOSED_HEADER, closed_rows())
GOOD_COUPLING = csv(CLOSED_HEADER + ",position_y_m", [r + ",0.001" for r in closed_rows()])


def replace_cell(text: str, row: int, col: int, value: str) -> str:
    """Replace cell ``col`` of data row ``row`` (1-based, as nanocal's messages count)."""
    lines = text.split("\n")
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    return "\n".join(lines)


def time_text(times) -> str:
    return csv(OPEN_HEADER, [f"{t!r},0.2,1e-6" for t in times])


def parquet_bytes() -> bytes:
    frame = pd.read_csv(pd.io.common.StringIO(GOOD_OPEN))
    return data.record_bytes(frame, ".parquet")


def mat_without_vectors(path: Path) -> None:
    import scipy.io as sio

    sio.savemat(path, {"t": np.arange(50) / FS, "u": np.ones(50)})


def mat_with_cell(path: Path) -> None:
    import scipy.io as sio

    frame = pd.read_csv(pd.io.common.StringIO(GOOD_OPEN))
    sio.savemat(path, {**{c: frame[c].to_numpy() for c in frame.columns},
                       "notes": np.array([np.zeros(2), "x"], dtype=object)})


def mat_length_mismatch(path: Path) -> None:
    import scipy.io as sio

    sio.savemat(path, {"time_s": np.arange(50) / FS, "voltage_V": np.ones(40), "position_m": np.zeros(50)})


def write(folder: Path, name: str, content) -> None:
    p = folder / name
    if callable(content):
        content(p)
    elif isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_bytes(content.encode("utf-8"))


# ============================================================================================
# 1. Malformed data files — 48 cases (+ 2 named-culprit cases, 4 accepted variants, 10^6 rows)
#    (every rule of CONTRACT.md's "Data files" broken once, each through a command that reads
#    records: check, identify (working and --validation), tune-feedforward, cross-coupling,
#    chirp-test --measured, prbs-test --measured)
# ============================================================================================

O, C = GOOD_OPEN, GOOD_CLOSED
BAD_DATA = [
    # (case id, file name, content, command with {f} for the file, culprit in the message)
    # -- columns
    ("missing_column", "missing.csv", "time_s,voltage_V\n" + "".join(f"{i / FS!r},0.2\n" for i in range(50)),
     ["identify", "{f}"], "missing.csv"),
    ("wrong_case_column", "case.csv", O.replace("voltage_V", "Voltage_V", 1), ["check", "{f}", "--kind", "open"], "case.csv"),
    ("duplicate_column", "dup.csv", O.replace(OPEN_HEADER, OPEN_HEADER + ",voltage_V").replace("\n", ",1\n")
     .replace(OPEN_HEADER + ",voltage_V,1", OPEN_HEADER + ",voltage_V"), ["check", "{f}"], "dup.csv"),
    ("no_header", "noheader.csv", "\n".join(O.split("\n")[1:]), ["identify", "{f}"], "noheader.csv"),
    ("header_trailing_comma", "comma.csv", "\n".join(line + "," for line in O.split("\n")), ["check", "{f}"], "comma.csv"),
    ("open_record_for_closed_loop_command", "open.csv", O, ["tune-feedforward", "{f}"], "open.csv"),
    ("closed_record_for_prbs_test", "closed.csv", C, ["prbs-test", "--measured", "{f}"], "closed.csv"),
    ("no_second_axis_for_cross_coupling", "noy.csv", C, ["cross-coupling", "{f}"], "noy.csv"),
    # -- cells
    ("empty_cell", "emptycell.csv", replace_cell(C, 7, 2, ""), ["tune-feedforward", "{f}"], "emptycell.csv"),
    ("nan", "nan.csv", replace_cell(O, 9, 1, "NaN"), ["chirp-test", "--measured", "{f}"], "nan.csv"),
    ("plus_infinity", "inf.csv", replace_cell(O, 11, 2, "inf"), ["prbs-test", "--measured", "{f}"], "inf.csv"),
    ("minus_infinity", "minf.csv", replace_cell(O, 11, 1, "-Infinity"), ["check", "{f}"], "minf.csv"),
    ("overflowing_number", "overflow.csv", replace_cell(O, 3, 1, "1e999"), ["identify", "{f}"], "overflow.csv"),
    ("text_in_numbers", "text.csv", replace_cell(GOOD_COUPLING, 5, 3, "1.2e-6m"), ["cross-coupling", "{f}"], "text.csv"),
    ("decimal_comma", "decimalcomma.csv", replace_cell(O, 4, 1, '"0,2"'), ["check", "{f}"], "decimalcomma.csv"),
    ("ragged_row", "ragged.csv", O.replace(O.split("\n")[8] + "\n", O.split("\n")[8] + ",7\n"), ["check", "{f}"], "ragged.csv"),
    # -- size
    ("empty_file", "empty.csv", "", ["tune-feedforward", "{f}"], "empty.csv"),
    ("header_only", "header.csv", OPEN_HEADER + "\n", ["identify", "{f}"], "header.csv"),
    ("single_row", "one.csv", csv(OPEN_HEADER, open_rows(1)), ["check", "{f}"], "one.csv"),
    ("five_rows", "five.csv", csv(OPEN_HEADER, open_rows(5)), ["identify", "{f}"], "five.csv"),
    # -- time
    ("time_repeats", "repeat.csv", time_text([i / FS for i in range(20)] + [0.019] + [i / FS for i in range(20, 40)]),
     ["identify", "{f}"], "repeat.csv"),
    ("time_decreases", "decrease.csv", time_text([i / FS for i in range(20)] + [0.005] + [i / FS for i in range(21, 40)]),
     ["chirp-test", "--measured", "{f}"], "decrease.csv"),
    ("time_not_uniform", "jitter.csv", time_text([i / FS + (3e-4 if i == 17 else 0) for i in range(40)]),
     ["prbs-test", "--measured", "{f}"], "jitter.csv"),
    ("huge_time", "hugetime.csv", time_text([1e300 + i / FS for i in range(40)]), ["check", "{f}"], "hugetime.csv"),
    # -- separators and encodings
    ("semicolons", "semicolon.csv", O.replace(",", ";"), ["identify", "{f}"], "semicolon.csv"),
    ("semicolon_rows", "semirows.csv", OPEN_HEADER + "\n" + "\n".join(r.replace(",", ";") for r in open_rows(40)),
     ["check", "{f}"], "semirows.csv"),
    ("tabs", "tabs.csv", O.replace(",", "\t"), ["check", "{f}"], "tabs.csv"),
    ("cr_only_line_endings", "cr.csv", O.replace("\n", "\r"), ["check", "{f}"], "cr.csv"),
    ("cr_mixed_into_lf", "crmixed.csv", O.replace("\n", "\r", 30), ["check", "{f}"], "crmixed.csv"),
    ("lone_cr_in_the_body", "crbody.csv", O.replace("\n", "\r").replace("\r", "\n", 25), ["identify", "{f}"], "crbody.csv"),
    ("latin1", "latin1.csv", (OPEN_HEADER + ",temp_°C\n").encode("latin-1") + b"0,0.2,1e-6,20\n" * 20, ["check", "{f}"],
     "latin1.csv"),
    ("utf16", "utf16.csv", b"\xff\xfe" + O.encode("utf-16-le"), ["identify", "{f}"], "utf16.csv"),
    ("binary_garbage", "garbage.csv", bytes(np.random.default_rng(7).integers(0, 256, 4000, dtype=np.uint8)),
     ["check", "{f}"], "garbage.csv"),
    # -- units (the obvious unit slips)
    ("positions_in_micrometres", "um.csv", csv(OPEN_HEADER, [f"{i / FS!r},0.2,{25.0 + i}" for i in range(50)]),
     ["identify", "{f}"], "um.csv"),
    ("reference_in_millimetres", "mm.csv", csv(CLOSED_HEADER, [f"{i / FS!r},0.5,1e-6,0.3" for i in range(50)]),
     ["tune-feedforward", "{f}"], "mm.csv"),
    ("second_axis_in_millimetres", "ymm.csv", GOOD_COUPLING.replace(",0.001\n", ",2.0\n"), ["cross-coupling", "{f}"], "ymm.csv"),
    ("voltage_beyond_dac", "volts.csv", replace_cell(C, 6, 3, "50"), ["tune-feedforward", "{f}"], "volts.csv"),
    ("huge_voltage", "hugev.csv", replace_cell(O, 6, 1, "1e300"), ["identify", "{f}"], "hugev.csv"),
    ("huge_values_generic", "hugeg.csv", csv(OPEN_HEADER, [f"{i / FS!r},{0.2 * (-1) ** (i // 4)!r},{1e300 * math.sin(i / 9)!r}"
                                                          for i in range(400)]),
     ["identify", "--generic", "{f}"], "hugeg.csv"),
    # -- file names, formats
    ("unknown_extension", "record.xlsx", O, ["identify", "{f}"], "record.xlsx"),
    ("missing_file", None, None, ["identify", "nothere.csv"], "nothere.csv"),
    ("folder_not_file", "folder.csv", lambda p: p.mkdir(), ["check", "{f}"], "folder.csv"),
    ("truncated_parquet", "trunc.parquet", parquet_bytes()[:300], ["identify", "{f}"], "trunc.parquet"),
    ("csv_named_parquet", "text.parquet", O, ["chirp-test", "--measured", "{f}"], "text.parquet"),
    ("mat_without_named_vectors", "novec.mat", mat_without_vectors, ["identify", "{f}"], "novec.mat"),
    ("mat_with_cell_array", "cell.mat", mat_with_cell, ["check", "{f}"], "cell.mat"),
    ("mat_length_mismatch", "len.mat", mat_length_mismatch, ["check", "{f}"], "len.mat"),
    ("mat_garbage", "garbage.mat", O, ["prbs-test", "--measured", "{f}"], "garbage.mat"),
]


@pytest.mark.parametrize("case,name,content,args,culprit", BAD_DATA, ids=[c[0] for c in BAD_DATA])
def test_bad_data_file(tmp_path, case, name, content, args, culprit):
    if name is not None:
        write(tmp_path, name, content)
    assert_refused([a.replace("{f}", name or "") for a in args], tmp_path, culprit)


def test_bad_validation_record_is_named(tmp_path):
    """A good working record with a bad --validation record: the validation file is named."""
    write(tmp_path, "w.csv", GOOD_OPEN)
    write(tmp_path, "v.csv", replace_cell(GOOD_OPEN, 12, 2, "nan"))
    assert_refused(["identify", "w.csv", "--validation", "v.csv"], tmp_path, "v.csv")


def test_second_of_several_records_is_named(tmp_path):
    write(tmp_path, "a.csv", GOOD_CLOSED)
    write(tmp_path, "b.csv", replace_cell(GOOD_CLOSED, 12, 1, "abc"))
    assert_refused(["tune-feedforward", "a.csv", "b.csv"], tmp_path, "b.csv")


# Files that are valid and must be accepted (the contract: a BOM and CRLF are accepted; mixed
# LF/CRLF is unambiguous and accepted too).
GOOD_VARIANTS = [
    ("utf8_bom", b"\xef\xbb\xbf" + GOOD_OPEN.encode()),
    ("crlf", GOOD_OPEN.replace("\n", "\r\n").encode()),
    ("mixed_lf_crlf", GOOD_OPEN.replace("\n", "\r\n", 40).encode()),
    ("bom_and_crlf", b"\xef\xbb\xbf" + GOOD_OPEN.replace("\n", "\r\n").encode()),
]


@pytest.mark.parametrize("case,content", GOOD_VARIANTS, ids=[c[0] for c in GOOD_VARIANTS])
def test_accepted_variants(tmp_path, case, content):
    (tmp_path / "r.csv").write_bytes(content)
    p = nanocal(["check", "r.csv", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["n_samples"] == 400 and r["columns"] and list(r["columns"])[:3] == ["time_s", "voltage_V", "position_m"]
    assert r["sample_rate_Hz"] == pytest.approx(FS)


def test_million_identical_rows_valid_but_not_exciting(tmp_path):
    """10^6 identical samples are a valid record; identify refuses it as not exciting (exit 2)."""
    n = 1_000_000
    frame = pd.DataFrame({"time_s": np.arange(n) / FS, "voltage_V": np.full(n, 0.25), "position_m": np.full(n, 2e-6)})
    (tmp_path / "flat.csv").write_bytes(data.record_bytes(frame, ".csv"))
    p = nanocal(["check", "flat.csv", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["n_samples"] == n
    line = assert_refused(["identify", "flat.csv"], tmp_path, "flat.csv")
    assert "excite" in line


# ============================================================================================
# 2. Malformed model files — 26 cases (+ a missing model file)
#    (through every command that takes --model, and tune-feedforward's --rig)
# ============================================================================================

BASE = default_model().to_toml()
RESONANCE = '\n[[effects]]\neffect = "resonance"\n[effects.params]\nfrequency_hz = 107.0\ndamping_ratio = 0.02\nweight = 0.05\n'


def _sub(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new, 1)


BAD_MODELS = [
    # (case id, TOML text, command (the model file is m.toml), culprit besides the file name)
    ("unknown_key", _sub("[linear]\n", "[linear]\nwobble = 1.0\n"), ["range"], "wobble"),
    ("unknown_section", BASE + "\n[extras]\nx = 1\n", ["simulate", "--out", "x.csv"], "extras"),
    ("missing_section", BASE.split("[rig]")[0], ["step", "--target", "0.0001"], "rig"),
    ("missing_key", _sub("mass_kg = 1.824\n", ""), ["tune-pid"], "mass_kg"),
    ("nan_mass", _sub("mass_kg = 1.824", "mass_kg = nan"), ["chirp-test"], "mass_kg"),
    ("infinite_stiffness", _sub("stiffness_N_per_m = 129460.0", "stiffness_N_per_m = inf"), ["prbs-test"], "stiffness_N_per_m"),
    ("negative_mass", _sub("mass_kg = 1.824", "mass_kg = -1.824"), ["identify", "w.csv"], "mass_kg"),
    ("zero_mass", _sub("mass_kg = 1.824", "mass_kg = 0.0"), ["range"], "mass_kg"),
    ("negative_stiffness", _sub("stiffness_N_per_m = 129460.0", "stiffness_N_per_m = -129460.0"),
     ["simulate", "--out", "x.csv"], "stiffness_N_per_m"),
    # (k = 0 is a drive without a spring since CONTRACT revision 3; a negative k is no stage)
    ("negative_stiffness_step", _sub("stiffness_N_per_m = 129460.0", "stiffness_N_per_m = -1"),
     ["step", "--target", "0.0001"], "stiffness_N_per_m"),
    ("zero_force_constant", _sub("force_constant_N_per_A = 35.14", "force_constant_N_per_A = 0.0"), ["tune-pid"],
     "force_constant_N_per_A"),
    ("negative_force_constant", _sub("force_constant_N_per_A = 35.14", "force_constant_N_per_A = -35.14"),
     ["cross-coupling", "--table-7-1"], "force_constant_N_per_A"),
    ("negative_damping", _sub("damping_Ns_per_m = 22.353", "damping_Ns_per_m = -1.0"), ["chirp-test"], "damping_Ns_per_m"),
    ("unknown_effect", BASE + RESONANCE.replace('"resonance"', '"gremlins"'), ["simulate", "--out", "x.csv"], "gremlins"),
    ("effect_unknown_parameter", BASE + RESONANCE.replace("weight = 0.05", "weight = 0.05\nmood = 1.0"), ["prbs-test"], "mood"),
    ("effect_parameter_nan", BASE + RESONANCE.replace("damping_ratio = 0.02", "damping_ratio = nan"), ["range"],
     "damping_ratio"),
    ("effect_missing_parameter", BASE + RESONANCE.replace("weight = 0.05\n", ""), ["step", "--target", "0.0001"], "weight"),
    ("resonance_above_nyquist", BASE + RESONANCE.replace("frequency_hz = 107.0", "frequency_hz = 700.0"),
     ["chirp-test"], "Nyquist"),
    ("text_for_number", _sub("mass_kg = 1.824", 'mass_kg = "heavy"'), ["identify", "w.csv"], "mass_kg"),
    ("format_version", _sub("format_version = 1", "format_version = 2"), ["range"], "format_version"),
    ("fractional_dac_bits", _sub("dac_bits = 16", "dac_bits = 15.5"), ["simulate", "--out", "x.csv"], "dac_bits"),
    ("unknown_controller_choice", _sub('velocity = "observer-medium"', 'velocity = "telepathy"'),
     ["step", "--target", "0.0001"], "velocity"),
    ("unknown_observer_force", _sub('velocity = "observer-medium"', 'velocity = "observer-medium"\nobserver_force = "psychic"'),
     ["step", "--target", "0.0001"], "observer_force"),
    ("not_toml", "[[[ this is not toml", ["tune-pid"], "TOML"),
    ("not_utf8", b"[model]\nname = \"\xff\xfe\"\n", ["range"], "UTF-8"),
    ("truth_for_simulation", _sub("mass_kg = 1.824", "mass_kg = -2"), ["tune-feedforward", "--simulate", "--rig"], "mass_kg"),
]


@pytest.mark.parametrize("case,text,args,culprit", BAD_MODELS, ids=[c[0] for c in BAD_MODELS])
def test_bad_model_file(tmp_path, case, text, args, culprit):
    write(tmp_path, "m.toml", text)
    write(tmp_path, "w.csv", GOOD_OPEN)
    args = args + ["m.toml"] if args[-1] == "--rig" else args + ["--model", "m.toml"]
    line = assert_refused(args, tmp_path, "m.toml")
    assert culprit in line, line


def test_missing_model_file(tmp_path):
    assert_refused(["step", "--target", "0.0001", "--model", "gone.toml"], tmp_path, "gone.toml")


# ============================================================================================
# 3. Nonsense options — 62 cases
# ============================================================================================

BAD_OPTIONS = [
    # (case id, command, culprit)
    # -- negative and zero durations
    ("simulate_negative_duration", ["simulate", "--out", "x.csv", "--duration", "-1"], "--duration"),
    ("step_negative_duration", ["step", "--target", "0.0001", "--duration", "-1"], "--duration"),
    ("tune_feedforward_negative_duration", ["tune-feedforward", "--simulate", "--duration", "-1"], "--duration"),
    ("cross_coupling_negative_duration", ["cross-coupling", "--simulate", "--duration", "-0.5"], "--duration"),
    ("step_duration_zero", ["step", "--target", "0.0001", "--duration", "0"], "--duration"),
    ("step_negative_start", ["step", "--target", "0.0001", "--start", "-1"], "--start"),
    ("simulate_zero_dwell", ["simulate", "--out", "x.csv", "--signal", "step", "--dwell", "0"], "--dwell"),
    ("simulate_overflowing_dwell", ["simulate", "--out", "x.csv", "--signal", "step", "--dwell", "1e306"], "--dwell"),
    # -- frequencies above Nyquist (500 Hz at the rig's 1 kHz)
    ("simulate_chirp_above_nyquist", ["simulate", "--out", "x.csv", "--signal", "chirp", "--f1", "800"], "--f1"),
    ("chirp_test_above_nyquist", ["chirp-test", "--f1", "600"], "--f1"),
    ("chirp_test_observer_force_open_loop", ["chirp-test", "--observer-force", "applied"], "--observer-force"),
    ("chirp_test_observer_force_export", ["chirp-test", "--closed-loop", "--observer-force", "applied",
                                          "--export-only", "x.mat"], "--observer-force"),
    ("step_observer_force_unknown", ["step", "--target", "0.0001", "--observer-force", "psychic"], "--observer-force"),
    ("chirp_test_f0_above_nyquist", ["chirp-test", "--f0", "700", "--f1", "100"], "--f0"),
    ("simulate_sine_at_nyquist", ["simulate", "--out", "x.csv", "--signal", "sine", "--frequency", "500"], "--frequency"),
    ("simulate_multisine_above_nyquist", ["simulate", "--out", "x.csv", "--signal", "multisine", "--f1", "600"], "--f1"),
    ("chirp_test_negative_frequency", ["chirp-test", "--f0", "-5"], "--f0"),
    # -- rise times
    ("step_rise_zero", ["step", "--target", "0.0001", "--rise", "0"], "--rise"),
    ("tune_feedforward_rise_zero", ["tune-feedforward", "--simulate", "--rise", "0"], "--rise"),
    ("step_rise_negative", ["step", "--target", "0.0001", "--rise", "-0.1"], "--rise"),
    ("step_rise_not_whole_samples", ["step", "--target", "0.0001", "--rise", "0.1005"], "--rise"),
    # -- PRBS
    ("simulate_prbs_order_1", ["simulate", "--out", "x.csv", "--order", "1"], "--order"),
    ("prbs_test_order_1", ["prbs-test", "--order", "1"], "--order"),
    ("prbs_test_order_40", ["prbs-test", "--order", "40"], "--order"),
    ("prbs_test_bit_period_zero", ["prbs-test", "--bit-period", "0"], "--bit-period"),
    ("prbs_test_bit_period_below_sample", ["prbs-test", "--bit-period", "0.0001"], "--bit-period"),
    ("prbs_test_periods_zero", ["prbs-test", "--periods", "0"], "--periods"),
    ("prbs_test_amplitude_zero", ["prbs-test", "--amplitude", "0"], "--amplitude"),
    # -- chirp
    ("chirp_test_rate_zero", ["chirp-test", "--rate", "0"], "--rate"),
    ("chirp_test_rate_negative", ["chirp-test", "--rate", "-1"], "--rate"),
    ("chirp_test_negative_amplitude", ["chirp-test", "--amplitude", "-0.01"], "--amplitude"),
    ("chirp_test_closed_loop_amplitude_in_mm", ["chirp-test", "--closed-loop", "--amplitude", "1"], "--amplitude"),
    ("chirp_test_direction", ["chirp-test", "--direction", "sideways"], "--direction"),
    ("simulate_chirp_negative_rate", ["simulate", "--out", "x.csv", "--signal", "chirp", "--rate", "-2"], "--rate"),
    # -- huge values, infinities, NaN
    ("simulate_huge_duration", ["simulate", "--out", "x.csv", "--duration", "1e300"], "--duration"),
    ("simulate_huge_amplitude", ["simulate", "--out", "x.csv", "--amplitude", "1e300"], "--amplitude"),
    ("step_huge_duration", ["step", "--target", "0.0001", "--duration", "1e305"], "--duration"),
    ("tune_feedforward_huge_duration", ["tune-feedforward", "--simulate", "--duration", "1e305"], "--duration"),
    ("cross_coupling_huge_duration", ["cross-coupling", "--simulate", "--duration", "1e305"], "--duration"),
    ("prbs_test_huge_bit_period", ["prbs-test", "--bit-period", "1e305"], "--bit-period"),
    ("step_huge_target", ["step", "--target", "1e300"], "--target"),
    ("step_nan_target", ["step", "--target", "nan"], "--target"),
    ("chirp_test_infinite_rate", ["chirp-test", "--rate", "inf"], "--rate"),
    ("tune_pid_infinite_gain", ["tune-pid", "--ultimate-gain", "inf", "--ultimate-period", "0.02"], "--ultimate-gain"),
    ("tune_pid_zero_period", ["tune-pid", "--ultimate-gain", "1", "--ultimate-period", "0"], "--ultimate-period"),
    # -- numbers that are not numbers, choices that are not choices
    ("simulate_duration_text", ["simulate", "--out", "x.csv", "--duration", "ten"], "--duration"),
    ("simulate_levels_text", ["simulate", "--out", "x.csv", "--signal", "step", "--levels", "a,b"], "--levels"),
    ("step_negative_seed", ["step", "--target", "0.0001", "--seed", "-1"], "--seed"),
    ("step_negative_kp", ["step", "--target", "0.0001", "--kp", "-1"], "--kp"),
    ("step_unknown_velocity", ["step", "--target", "0.0001", "--velocity", "telepathy"], "--velocity"),
    ("tune_feedforward_zero_target", ["tune-feedforward", "--simulate", "--targets", "0.0001,0"], "--targets"),
    ("tune_feedforward_targets_text", ["tune-feedforward", "--simulate", "--targets", "one"], "--targets"),
    ("cross_coupling_y_in_mm", ["cross-coupling", "--simulate", "--y-values", "0,1"], "--y-values"),
    ("identify_intersample", ["identify", "w.csv", "--intersample", "cubic"], "--intersample"),
    ("check_kind", ["check", "w.csv", "--kind", "sideways"], "--kind"),
    ("mat_columns_for_csv", ["identify", "w.csv", "--mat-columns", "time_s=t"], "--mat-columns"),
    # -- destinations that exist (never overwritten)
    ("simulate_out_exists", ["simulate", "--out", "w.csv"], "w.csv"),
    ("report_dir_exists", ["range", "--report-dir", "existing"], "--report-dir"),
    ("export_only_exists", ["prbs-test", "--export-only", "w.mat"], "w.csv"),
    ("out_inside_the_new_report_dir", ["simulate", "--out", "rep/x.csv", "--report-dir", "rep"], "--out rep/x.csv"),
    ("export_only_inside_the_new_report_dir", ["chirp-test", "--export-only", "rep/x.mat", "--report-dir", "rep"],
     "--export-only rep/x"),
    ("tune_pid_out_inside_the_new_report_dir", ["tune-pid", "--ultimate-gain", "1", "--ultimate-period", "0.02",
                                                "--out", "r/m.toml", "--report-dir", "r"], "--out r/m.toml"),
]


@pytest.mark.parametrize("case,args,culprit", BAD_OPTIONS, ids=[c[0] for c in BAD_OPTIONS])
def test_nonsense_option(tmp_path, case, args, culprit):
    write(tmp_path, "w.csv", GOOD_OPEN)
    (tmp_path / "existing").mkdir()
    assert_refused(args, tmp_path, culprit)


def test_battery_size():
    """The issue asks for at least 40 cases; each category is counted in its heading comment."""
    assert len(BAD_DATA) == 48
    assert len(BAD_MODELS) == 26
    assert len(BAD_OPTIONS) == 62
    assert len(BAD_DATA) + len(BAD_MODELS) + len(BAD_OPTIONS) >= 40


# ============================================================================================
# Property-based tests of the data reader and the signal generators
# (tests/test_data.py already has: the write/read round trip of random frames and one corrupted
# cell refused with its row; tests/test_signals.py: s-curve monotonicity, PRBS levels and balance,
# multisine peak and lines. Added here: random valid *text* variants, random byte- and line-level
# corruption, time-stamp perturbation, and chirp / sine / step-sequence / rate-limiter properties
# plus "only InputError" for random arguments of every generator.)
# ============================================================================================

from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from nanocal import signals as sg  # noqa: E402
from nanocal.errors import InputError  # noqa: E402

PROPS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
finite = dict(allow_nan=False, allow_infinity=False)


def _valid_record_invariants(rec) -> None:
    t = rec.time_s
    assert rec.n_samples >= data.MIN_ROWS
    for c in rec.columns:
        assert np.all(np.isfinite(rec.column(c)))
    d = np.diff(t)
    assert np.all(d > 0)
    assert rec.sample_rate_Hz > 0 and math.isfinite(rec.sample_rate_Hz)
    assert np.max(np.abs(d - np.median(d))) <= 0.011 * np.median(d) + 1e-9


@st.composite
def csv_variants(draw):
    """A valid open-loop CSV written in one of the accepted styles, with the values it holds."""
    n = draw(st.integers(10, 60))
    fs = draw(st.sampled_from([100.0, 610.0, 1000.0, 4096.0]))
    t0 = draw(st.sampled_from([0.0, 1.5, -2.0]))
    t = t0 + np.arange(n) / fs
    v = np.array(draw(st.lists(st.floats(-10.0, 10.0, **finite), min_size=n, max_size=n)))
    x = np.array(draw(st.lists(st.floats(-0.01, 0.01, **finite), min_size=n, max_size=n)))
    extra = draw(st.booleans())
    time_fmt = draw(st.sampled_from(["repr", "%.9f", "%.12g"]))
    nl = draw(st.sampled_from(["\n", "\r\n"]))
    bom = draw(st.booleans())
    spaces = draw(st.booleans())
    trailing_blank = draw(st.booleans())
    sep = ", " if spaces else ","
    header = ["time_s", "voltage_V", "position_m"] + (["force_N"] if extra else [])
    lines = [sep.join(header)]
    for i in range(n):
        ts = repr(float(t[i])) if time_fmt == "repr" else time_fmt % t[i]
        cells = [ts, repr(float(v[i])), repr(float(x[i]))] + (["1.0"] if extra else [])
        lines.append(sep.join(cells))
    text = nl.join(lines) + nl + (nl if trailing_blank else "")
    raw = (b"\xef\xbb\xbf" if bom else b"") + text.encode()
    return raw, t, v, x, fs


@PROPS
@given(case=csv_variants())
def test_property_valid_csv_variants_are_read_exactly(tmp_path_factory, case):
    raw, t, v, x, fs = case
    p = tmp_path_factory.mktemp("ok") / "r.csv"
    p.write_bytes(raw)
    rec = data.read_record(p)
    _valid_record_invariants(rec)
    np.testing.assert_array_equal(rec.voltage_V, v)
    np.testing.assert_array_equal(rec.position_m, x)
    np.testing.assert_allclose(rec.time_s, t, rtol=0, atol=1e-9 * max(1.0, abs(t).max()))
    assert rec.sample_rate_Hz == pytest.approx(fs, rel=1e-6)


MUTATION_CHARS = [",", ";", "\r", "\n", "\t", "x", "-", ".", "e", "\x00", '"', " ", "9", "\xff", "n", "é"]


@st.composite
def corrupted_csv(draw):
    raw = GOOD_OPEN.encode()
    lines = raw.split(b"\n")
    kind = draw(st.sampled_from(["insert", "delete", "replace", "truncate", "dup_line", "drop_line", "swap_lines"]))
    if kind in ("insert", "delete", "replace"):
        i = draw(st.integers(0, len(raw) - 1))
        ch = draw(st.sampled_from(MUTATION_CHARS)).encode("utf-8") if kind != "delete" else b""
        if kind == "replace" and ch == b"\xc3\xbf":
            ch = b"\xff"  # a raw non-UTF-8 byte
        raw = raw[:i] + ch + raw[i + (0 if kind == "insert" else 1):]
    elif kind == "truncate":
        raw = raw[: draw(st.integers(0, len(raw)))]
    else:
        i = draw(st.integers(0, len(lines) - 2))
        j = draw(st.integers(0, len(lines) - 2))
        if kind == "dup_line":
            lines.insert(i, lines[i])
        elif kind == "drop_line":
            del lines[i]
        else:
            lines[i], lines[j] = lines[j], lines[i]
        raw = b"\n".join(lines)
    return kind, raw


@PROPS
@given(case=corrupted_csv(), generic=st.booleans())
def test_property_corrupted_csv_is_read_validly_or_refused_in_one_line(tmp_path_factory, case, generic):
    """Whatever is done to a good file, the reader returns a record that keeps every rule or
    raises InputError with one line that starts with the file's name; never anything else."""
    kind, raw = case
    p = tmp_path_factory.mktemp("bad") / "corrupt.csv"
    p.write_bytes(raw)
    try:
        rec = data.read_record(p, kind="auto", generic=generic)
    except InputError as exc:
        msg = str(exc)
        assert msg.startswith(str(p)) and "\n" not in msg and "\r" not in msg, msg
        return
    _valid_record_invariants(rec)
    if kind in ("dup_line", "drop_line", "swap_lines"):
        # a repeated, missing or moved sample breaks the time rules; what is accepted is the
        # original record or the original without its first or last sample
        good = pd.read_csv(pd.io.common.StringIO(GOOD_OPEN))
        t = rec.time_s
        k = int(round(t[0] * FS))
        assert rec.n_samples in (len(good), len(good) - 1) and k in (0, 1), (kind, rec.n_samples, k)
        for c in good.columns:
            np.testing.assert_array_equal(rec.column(c), good[c].to_numpy()[k:k + rec.n_samples])


@PROPS
@given(row=st.integers(1, 398), delta=st.floats(0.02, 5.0), sign=st.sampled_from([-1.0, 1.0]))
def test_property_moved_time_stamp_is_refused(tmp_path_factory, row, delta, sign):
    """Moving one time stamp by 2 % to 5 periods breaks uniform sampling (or the order)."""
    t = np.arange(400) / FS
    t[row] += sign * delta / FS
    assume(abs(t[row] - round(t[row] * FS) / FS) > 1e-9)  # not moved exactly onto another sample
    p = tmp_path_factory.mktemp("time") / "t.csv"
    p.write_text(csv(OPEN_HEADER, [f"{a!r},0.2,1e-6" for a in t.tolist()]))
    with pytest.raises(InputError) as exc:
        data.read_record(p)
    msg = str(exc.value)
    assert msg.startswith(str(p)) and "time" in msg and "\n" not in msg


# ---- signal generators ----------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    f0=st.floats(0.0, 450.0), f1=st.floats(0.0, 450.0), rate=st.floats(5.0, 500.0),
    amplitude=st.floats(1e-9, 10.0), fs=st.sampled_from([1000.0, 2048.0]), direction=st.sampled_from(["up", "down"]),
)
def test_property_chirp(f0, f1, rate, amplitude, fs, direction):
    assume(abs(f1 - f0) > 1e-3 and abs(f1 - f0) / rate * fs >= 2)
    c = sg.chirp(f0, f1, rate, amplitude, fs, direction=direction)
    n = c.signal.size
    assert c.time_s.size == n == c.frequency_Hz.size
    assert n == math.floor(abs(f1 - f0) / rate * fs + 1e-9 * max(1.0, abs(f1 - f0) / rate * fs)) + 1
    assert c.signal.dtype == np.float64 and np.all(np.isfinite(c.signal))
    assert np.max(np.abs(c.signal)) <= amplitude * (1 + 1e-12)
    fa, fb = (f0, f1) if direction == "up" else (f1, f0)
    assert c.frequency_Hz[0] == fa
    lo, hi = min(f0, f1), max(f0, f1)
    slack = 1e-9 * max(1.0, n) * rate / fs + 1e-9  # the end sample is kept to 1e-9 of a sample
    assert np.all(c.frequency_Hz >= lo - slack) and np.all(c.frequency_Hz <= hi + slack)
    assert np.all(np.diff(c.frequency_Hz) * np.sign(fb - fa) > 0)  # monotone sweep
    np.testing.assert_allclose(np.diff(c.frequency_Hz), math.copysign(rate, fb - fa) / fs, rtol=1e-6, atol=1e-9)
    assert c.signal[0] == 0.0  # sin(0): a sweep starts at rest
    again = sg.chirp(f0, f1, rate, amplitude, fs, direction=direction)
    assert np.array_equal(again.signal, c.signal)


@settings(max_examples=60, deadline=None)
@given(f=st.floats(1e-6, 499.0), amplitude=st.floats(1e-9, 10.0), n=st.integers(1, 3000), phase=st.floats(-7.0, 7.0))
def test_property_sine(f, amplitude, n, phase):
    """(0 Hz is refused: an all-zero or constant command, issue 26 item 12; see tests/cli/test_limits.py)"""
    s = sg.sine(f, amplitude, n / FS, FS, phase_rad=phase)
    assert s.signal.size == n == s.time_s.size
    assert np.max(np.abs(s.signal)) <= amplitude * (1 + 1e-12)
    np.testing.assert_array_equal(s.time_s, np.arange(n) / FS)


@settings(max_examples=60, deadline=None)
@given(
    levels=st.lists(st.floats(-1e-3, 1e-3, **finite), min_size=1, max_size=6),
    n_dwell=st.integers(2, 200), n_rise=st.one_of(st.none(), st.integers(1, 199)),
)
def test_property_step_sequence(levels, n_dwell, n_rise):
    assume(n_rise is None or n_rise < n_dwell)
    s = sg.step_sequence(levels, n_dwell / FS, FS, rise_s=None if n_rise is None else n_rise / FS)
    assert s.signal.size == len(levels) * n_dwell
    for i, level in enumerate(levels):
        seg = s.signal[i * n_dwell:(i + 1) * n_dwell]
        settled = seg if n_rise is None or i == 0 else seg[n_rise:]
        assert np.all(settled == level)
        if i > 0:  # the transition stays between the two levels
            lo, hi = sorted((levels[i - 1], level))
            assert np.all(seg >= lo - 1e-18) and np.all(seg <= hi + 1e-18)


@settings(max_examples=60, deadline=None)
@given(x=st.lists(st.floats(-1.0, 1.0, **finite), min_size=0, max_size=300), rate=st.floats(1e-3, 1e4))
def test_property_rate_limit(x, rate):
    y = sg.rate_limit(x, rate, FS)
    assert y.shape == (len(x),)
    if len(x):
        assert y[0] == x[0]
        assert not sg.exceeds_rate(y, rate, FS)
        np.testing.assert_array_equal(sg.rate_limit(y, rate, FS), y)  # idempotent
        if not sg.exceeds_rate(x, rate, FS):
            # slow signals pass unchanged (to the limiter's 1e-9 relative tolerance on the rate)
            np.testing.assert_allclose(y, np.asarray(x, dtype=float), rtol=0, atol=1e-8 * rate / FS * len(x))


ANY_NUMBER = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.sampled_from([0, 1, -1, 0.5, 1e300]),
)


@settings(max_examples=150, deadline=None)
@given(
    which=st.sampled_from(["s_curve", "chirp", "prbs", "multisine", "step_sequence", "sine", "rate_limit"]),
    a=ANY_NUMBER, b=ANY_NUMBER, c=ANY_NUMBER, d=ANY_NUMBER, fs=st.sampled_from([1000.0, 0.0, -1.0, float("nan"), 1e-3]),
)
def test_property_generators_accept_or_refuse_with_input_error(which, a, b, c, d, fs):
    """Random (mostly nonsensical) arguments: a finite float64 signal or InputError naming an option."""
    calls = {
        "s_curve": lambda: sg.s_curve(a, b, fs, start_s=c, hold_s=d),
        "chirp": lambda: sg.chirp(a, b, c, d, fs),
        "prbs": lambda: sg.prbs(int(a) if isinstance(a, int) else a, b, c, fs, periods=2),
        "multisine": lambda: sg.multisine(a, b, c, d, fs),
        "step_sequence": lambda: sg.step_sequence([a, b], c, fs, rise_s=None if d == 0 else d),
        "sine": lambda: sg.sine(a, b, c, fs),
        "rate_limit": lambda: sg.rate_limit([0.0, 1.0, a if isinstance(a, float) and math.isfinite(a) else 0.0], b, fs),
    }
    try:
        out = calls[which]()
    except InputError as exc:
        # in the library's terms it names the parameter; the command layer words it as the option
        from nanocal.commands._common import PARAMETER_FLAGS, reword

        msg = str(exc)
        names = exc.parameter if isinstance(exc.parameter, tuple) else (exc.parameter,)
        assert "\n" not in msg and any(n and n in msg for n in names), msg
        # (parameters the CLI has no option for, such as fs_Hz, the model's sample rate, stay as they are)
        assert "--" in str(reword(exc, PARAMETER_FLAGS)) or not set(names) & set(PARAMETER_FLAGS), (msg, names)
        return
    sig = out if isinstance(out, np.ndarray) else out.signal
    assert sig.dtype == np.float64 and sig.ndim == 1 and np.all(np.isfinite(sig))
    if not isinstance(out, np.ndarray):
        assert out.time_s.shape == sig.shape


# ============================================================================================
# No data lost: interrupted runs, concurrent runs, never overwriting
# ============================================================================================

# seconds: 16 closed-loop step simulations of 60 s each and their records (about a million rows): several
# seconds of work after the work folder appears. Only the slow cold-cache test below still signals such a
# run at a moment chosen by time (its subject is the compiler, which a held run would not reach).
LONG_COMMAND = ["tune-feedforward", "--simulate", "--duration", "60"]

# What cli.main is asked to call first (the lead wires it); the same call made by hand below.
WITH_HANDLERS = ("import sys; from nanocal.report.run import install_signal_handlers; install_signal_handlers(); "
                 "from nanocal.cli import main; sys.argv[0] = 'nanocal'; main()")

# A run that cannot finish before the signal, by construction (no timing): the test's own wrapper
# replaces one library function by one that first waits for a byte from a FIFO that the test opens
# for writing and never writes to. The run waits there, inside its report's work folder, until the
# signal arrives; the test knows it is blocked when a non-blocking open of the FIFO for writing
# succeeds (the reader is there). nanocal itself is not changed for the test.
HELD_COMMAND = ["tune-feedforward", "--simulate", "--duration", "0.5", "--targets", "0.0001,-0.0001"]
HELD_AT = "nanocal.analysis.feedforward:fit_feedforward"  # after the steps are simulated, in the report's work


def _holding_code(hold: str, fifo: Path, handlers: bool) -> str:
    # The wait is a loop of short selects, not one blocking read: a signal that arrives between the
    # open and a read would be noted by Python's C handler but run only when the read returned (never);
    # between selects Python runs it. The loop ends only on data or EOF, which the test never gives.
    # SIGINT as a terminal's Ctrl-C finds it: a shell starts a background job with SIGINT ignored, and a child
    # inherits that (the run would never see the test's signal)
    module, function = hold.split(":")
    return "\n".join([
        "import importlib, os, select, signal, sys",
        "signal.signal(signal.SIGINT, signal.default_int_handler)",
        *(["from nanocal.report.run import install_signal_handlers", "install_signal_handlers()"] if handlers else []),
        f"m = importlib.import_module({module!r}); f = getattr(m, {function!r})",
        "def held(*a, **k):",
        f"    fd = os.open({str(fifo)!r}, os.O_RDONLY)  # returns once the test opens the FIFO for writing",
        "    while not select.select([fd], [], [], 0.05)[0]:",
        "        pass",
        "    return f(*a, **k)",
        f"setattr(m, {function!r}, held)",
        "from nanocal.cli import main",
        "sys.argv[0] = 'nanocal'",
        "main()",
    ])


class Held:
    """A nanocal run held at ``hold`` (module:function) until the test signals it."""

    def __init__(self, cwd: Path, args, *, hold: str = HELD_AT, handlers: bool = False) -> None:
        self.fifo = Path(cwd).parent / f".{Path(cwd).name}-{len(list(Path(cwd).parent.iterdir()))}.fifo"
        os.mkfifo(self.fifo)
        self.proc = subprocess.Popen([sys.executable, "-c", _holding_code(hold, self.fifo, handlers), *map(str, args)],
                                     cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.fd: int | None = None

    def wait_until_held(self, timeout: float = 600.0) -> "Held":
        """Return once the run waits on the FIFO (it then cannot finish on its own)."""
        import errno

        end = time.monotonic() + timeout
        while self.fd is None:
            try:
                self.fd = os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as exc:
                if exc.errno != errno.ENXIO:  # ENXIO: no reader yet
                    raise
                if self.proc.poll() is not None:
                    pytest.fail(f"the run ended before it reached the hold: {self.proc.returncode} {self.proc.stderr.read()}")
                if time.monotonic() > end:
                    pytest.fail("the run never reached the hold")
                time.sleep(0.01)  # polling for a state, not a delay before the signal
        return self

    def signal(self, sig) -> "Held":
        self.proc.send_signal(sig)
        return self

    def communicate(self):
        try:
            return self.proc.communicate(timeout=TIMEOUT)
        finally:  # the write end stays open until the run has ended: it never sees an EOF that would release it
            if self.fd is not None:
                os.close(self.fd)
            self.fifo.unlink()


def _start(cwd: Path, args, *, handlers: bool) -> subprocess.Popen:
    cmd = [sys.executable, "-c", WITH_HANDLERS, *args] if handlers else [sys.executable, "-m", "nanocal", *args]
    return subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_partial(cwd: Path, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    """Wait until the run's hidden work folder exists (the run is computing), then a little more
    (only for the slow cold-cache test; the others hold their run, see Held)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            pytest.fail(f"the run ended before it could be interrupted: {proc.returncode} {proc.stderr.read()}")
        if (cwd / "reports").is_dir() and any(p.name.endswith(".partial") for p in (cwd / "reports").iterdir()):
            time.sleep(0.3)
            return
        time.sleep(0.02)
    pytest.fail("no .partial report folder appeared")


def _reports(cwd: Path):
    root = cwd / "reports"
    return sorted(root.iterdir()) if root.is_dir() else []


def _is_complete(folder: Path) -> bool:
    rj = folder / "run.json"
    return rj.is_file() and json.loads(rj.read_text()).get("complete") is True


def _assert_interrupted_cleanly(cwd: Path, proc, *, marked: bool = True) -> str:
    _out, err = proc.communicate() if isinstance(proc, Held) else proc.communicate(timeout=TIMEOUT)
    proc = proc.proc if isinstance(proc, Held) else proc
    assert proc.returncode != 0, err
    assert "Traceback" not in err, err
    folders = _reports(cwd)
    assert folders, "the interrupted run left no trace at all"
    for f in folders:
        # a folder under its final name would be a complete report: there must be none
        assert f.name.startswith(".") and f.name.endswith(".partial"), [x.name for x in folders]
        assert not _is_complete(f)
        if marked:
            assert (f / "INCOMPLETE").is_file(), sorted(p.name for p in f.iterdir())
            assert "interrupted" in (f / "INCOMPLETE").read_text()
        # no half-written file that looks complete: temporary files are removed
        assert not [p for p in f.rglob("*.tmp")], sorted(str(p) for p in f.rglob("*"))
    assert not [p for p in cwd.rglob("*.tmp")]
    return err


def test_sigint_leaves_only_a_partial_folder_marked_incomplete(tmp_path):
    run = Held(tmp_path, HELD_COMMAND).wait_until_held().signal(signal.SIGINT)
    err = _assert_interrupted_cleanly(tmp_path, run)
    assert run.proc.returncode == 130
    assert err.strip().splitlines()[-1] == "error: interrupted (SIGINT)"  # typer swallowed it once (issue 15, 9)


@pytest.mark.slow  # a cold numba cache: the run compiles every kernel first (about 1.5 min)
def test_sigterm_while_numba_compiles_or_loads_is_not_lost(tmp_path):
    """With an empty numba cache the run compiles its kernels after the work folder appears. A
    SIGTERM raised inside numba's dispatcher was swallowed there (the run went on to exit 0) or
    broke numba (a segfault, no INCOMPLETE); it is delivered again once the kernel runs. Whether
    it lands in the compiler or after, the outcome is the same: 143 and a folder marked INCOMPLETE."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    cwd = tmp_path / "run"
    cwd.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "nanocal", *LONG_COMMAND], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    _wait_for_partial(cwd, proc)
    proc.send_signal(signal.SIGTERM)
    _assert_interrupted_cleanly(cwd, proc)
    assert proc.returncode == 143


def test_sigterm_with_the_handlers_leaves_only_a_partial_folder_marked_incomplete(tmp_path):
    run = Held(tmp_path, HELD_COMMAND, handlers=True).wait_until_held().signal(signal.SIGTERM)
    err = _assert_interrupted_cleanly(tmp_path, run)
    assert run.proc.returncode == 143 and "error: interrupted (SIGTERM)" in err


def test_sigterm_as_a_user_sends_it(tmp_path):
    run = Held(tmp_path, HELD_COMMAND).wait_until_held().signal(signal.SIGTERM)
    _assert_interrupted_cleanly(tmp_path, run)
    assert run.proc.returncode == 143


def test_sigkill_leaves_nothing_complete_looking_and_the_next_run_cleans_it(tmp_path):
    """Killed outright (no unwinding), the work folder stays hidden (.partial) with no run.json; the
    next run in the folder removes it (its owner is dead) and says so in its report."""
    run = Held(tmp_path, HELD_COMMAND).wait_until_held().signal(signal.SIGKILL)
    run.communicate()
    folders = _reports(tmp_path)
    assert len(folders) == 1 and folders[0].name.startswith(".") and not _is_complete(folders[0])
    assert (folders[0] / "OWNER").is_file()
    p = nanocal(["range", "--json"], tmp_path, check_rc=0)
    report = Path(json.loads(p.stdout)["report"])
    assert _reports(tmp_path) == [report]  # the dead run's folder is gone, the new report is complete
    assert folders[0].name in (report / "report.html").read_text("utf-8")


def test_terminated_is_a_keyboard_interrupt_that_run_records():
    from nanocal.report.run import Terminated

    exc = Terminated(signal.SIGTERM)
    assert isinstance(exc, KeyboardInterrupt) and exc.exit_code == 128 + signal.SIGTERM
    assert exc.signal_name == "SIGTERM"


def test_terminated_marks_the_run_incomplete(tmp_path, monkeypatch):
    from nanocal.report.run import Run, Terminated

    monkeypatch.chdir(tmp_path)
    with pytest.raises(Terminated):
        with Run("step", ["nanocal", "step"], report_dir="rep") as run:
            (run.path_for("half.csv")).write_text("time_s\n")
            raise Terminated(signal.SIGTERM)
    assert not (tmp_path / "rep").exists()
    assert "interrupted (SIGTERM)" in (tmp_path / ".rep.partial" / "INCOMPLETE").read_text()


def test_install_signal_handlers_is_idempotent_and_respects_existing_handlers():
    from nanocal.report import run as runs

    old_term, old_hup = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGHUP)
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # e.g. started under nohup
        runs.install_signal_handlers()
        runs.install_signal_handlers()
        assert signal.getsignal(signal.SIGTERM) is runs._raise_terminated
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGHUP, old_hup)


@pytest.mark.slow  # two whole calibrations at once, about a minute (tests/cli/test_robustness.py starts three short runs together)
def test_two_calibrate_runs_started_together_both_finish_with_their_own_reports(tmp_path):
    """Two `nanocal calibrate` runs (the main job, with nested stage reports) started at the same moment."""
    procs = [_start(tmp_path, ["calibrate", "--json"], handlers=False) for _ in range(2)]
    outs = [p.communicate(timeout=TIMEOUT) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    reports = {Path(json.loads(out)["report"]) for out, _ in outs}
    assert len(reports) == 2
    folders = _reports(tmp_path)
    assert sorted(folders) == sorted(reports)  # nothing else: no partial folder, no temporary file
    for f in folders:
        assert _is_complete(f) and (f / "report.html").is_file() and (f / "calibrated_model.toml").is_file()
        for stage in ("1-identify", "2-tune-pid", "3-tune-feedforward", "4-chirp-test", "5-diagnose"):
            assert _is_complete(f / "stages" / stage), stage
        assert not list(f.rglob("*.tmp")) and not list(f.rglob("*.partial"))
    # same command, same seed: the same numbers (and the same calibrated model, byte for byte)
    a, b = (json.loads((f / "run.json").read_text())["results"] for f in folders)
    assert a.pop("model_file") != b.pop("model_file")  # each in its own report folder
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b
    # (but for the time each run wrote it, in its provenance)
    from nanocal.model import without_provenance_times

    texts = {without_provenance_times((f / "calibrated_model.toml").read_text("utf-8")) for f in folders}
    assert len(texts) == 1


def test_every_write_goes_through_the_atomic_writer():
    """No module writes files directly: open(..., 'w'), write_text/write_bytes, to_csv(path),
    savemat(path), savefig(path), write_table(path) appear only in nanocal.fileio's atomic writer."""
    import re

    root = REPO / "nanocal"
    pattern = re.compile(r"open\([^)]*['\"][wax]b?\+?['\"]|\.write_text\(|\.write_bytes\(|\.to_csv\((?!index)|"
                         r"\.to_parquet\(|savemat\((?!buf)|savefig\((?!buf)|write_table\((?!table, buf)|np\.save")
    allowed = {("fileio.py", 'with os.fdopen(fd, "wb") as f:')}  # the atomic writer's own temporary file
    offenders = []
    for py in sorted(root.rglob("*.py")):
        for i, line in enumerate(py.read_text().splitlines(), 1):
            code = re.sub(r"``.*?``", "", line)  # code quoted in docstrings
            if pattern.search(code) and not line.lstrip().startswith("#") and (py.name, line.strip()) not in allowed:
                offenders.append(f"{py.name}:{i}: {line.strip()}")
    assert offenders == [], offenders


# ============================================================================================
# Reproducible: same command, inputs and seed -> byte-identical data files, the same numbers
# ============================================================================================


def _normalise(obj, replacements):
    """Replace the run-specific paths (report folder, output names) by placeholders."""
    if isinstance(obj, dict):
        return {k: _normalise(v, replacements) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_normalise(v, replacements) for v in obj]
    if isinstance(obj, str):
        for old, new in replacements:
            obj = obj.replace(old, new)
    return obj


REPRODUCIBLE = [
    ("simulate", ["simulate", "--signal", "multisine", "--f0", "1", "--f1", "200", "--duration", "2",
                  "--amplitude", "0.2", "--seed", "11", "--out", "{out}.parquet"], "{out}.parquet"),
    ("step", ["step", "--target", "0.0005", "--seed", "3", "--out", "{out}.csv"], "{out}.csv"),
    ("chirp_test", ["chirp-test", "--f0", "2", "--f1", "150", "--rate", "15", "--amplitude", "0.05", "--seed", "5",
                    "--out", "{out}.csv"], "{out}.csv"),
    ("chirp_test_closed_loop", ["chirp-test", "--closed-loop", "--f0", "2", "--f1", "120", "--rate", "20", "--seed", "6",
                                "--out", "{out}.csv"], "{out}.csv"),
    ("prbs_test", ["prbs-test", "--order", "8", "--bit-period", "0.002", "--amplitude", "0.05", "--periods", "3",
                   "--seed", "9", "--out", "{out}.csv"], "{out}.csv"),
]


@pytest.mark.parametrize("case,args,out", REPRODUCIBLE, ids=[c[0] for c in REPRODUCIBLE])
def test_same_seed_gives_byte_identical_files_and_the_same_numbers(tmp_path, case, args, out):
    results, files, reports = [], [], []
    for name in ("first", "second"):
        a = [x.replace("{out}", name) for x in args] + ["--report-dir", f"rep_{name}", "--json"]
        p = nanocal(a, tmp_path)
        assert p.returncode == 0, p.stderr
        results.append(json.loads(p.stdout))
        files.append((tmp_path / out.replace("{out}", name)).read_bytes())
        reports.append(tmp_path / f"rep_{name}")
    assert files[0] == files[1]
    r1 = _normalise(results[0], [(str(reports[0].absolute()), "<report>"), ("rep_first", "<report>"),
                                 (out.replace("{out}", "first"), "<out>")])
    r2 = _normalise(results[1], [(str(reports[1].absolute()), "<report>"), ("rep_second", "<report>"),
                                 (out.replace("{out}", "second"), "<out>")])
    assert r1 == r2  # every number identical (not merely close)
    # the data files inside the reports (FRFs, records) too
    data1 = sorted(p.relative_to(reports[0]) for p in reports[0].rglob("*") if p.suffix in (".csv", ".parquet", ".toml"))
    data2 = sorted(p.relative_to(reports[1]) for p in reports[1].rglob("*") if p.suffix in (".csv", ".parquet", ".toml"))
    assert data1 == data2
    for rel in data1:
        assert (reports[0] / rel).read_bytes() == (reports[1] / rel).read_bytes(), rel
    m1, m2 = (json.loads((r / "run.json").read_text()) for r in reports)
    assert m1["outputs"][0]["sha256"] == m2["outputs"][0]["sha256"]


def test_run_json_records_what_a_re_run_needs(tmp_path):
    m = default_model().with_effects([Effect("resonance", {"frequency_hz": 107.0, "damping_ratio": 0.02, "weight": 0.05})])
    m.save(tmp_path / "m.toml")
    p = nanocal(["step", "--target", "0.0002", "--model", "m.toml", "--seed", "7", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    meta = json.loads((Path(json.loads(p.stdout)["report"]) / "run.json").read_text())
    assert meta["argv"] == ["nanocal", "step", "--target", "0.0002", "--model", "m.toml", "--seed", "7", "--json"]
    assert meta["command"] == "step" and meta["seed"] == 7 and meta["complete"] is True
    assert meta["cwd"] == str(tmp_path) and meta["report_dir"] == json.loads(p.stdout)["report"]
    assert meta["inputs"] == [{"path": "m.toml", "sha256": data.sha256_file(tmp_path / "m.toml")}]
    assert meta["model"]["effects"][0]["effect"] == "resonance"
    assert meta["model"]["linear"] == m.to_dict()["linear"]
    assert meta["nanocal_version"] and meta["python"]
    assert {"numpy", "scipy", "numba", "pandas"} <= set(meta["packages"]) and all(meta["packages"].values())


# ============================================================================================
# Re-running a report from its run.json (nanocal.rerun)
# ============================================================================================

from nanocal.commands.rerun import compare_results, rerun_command  # noqa: E402


def _made(tmp_path, args):
    p = nanocal(args + ["--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    return r, Path(r["report"]) / "run.json"


def test_rerun_of_simulate_is_identical_and_writes_only_in_its_new_folder(tmp_path, monkeypatch):
    r, rj = _made(tmp_path, ["simulate", "--signal", "prbs", "--order", "8", "--bit-period", "0.003", "--duration", "2",
                             "--amplitude", "0.3", "--seed", "4", "--out", "a.csv"])
    before = snapshot(tmp_path)
    monkeypatch.chdir(tmp_path)
    out = rerun_command(run_json=rj, report_dir=Path("again"), argv=["nanocal", "rerun", str(rj)])
    assert out["identical"] is True and out["differences"] == [], out["differences"]
    assert out["rerun_of"] == str(rj)
    folder = tmp_path / "again"
    assert Path(out["report"]) == folder / "report" and _is_complete(folder / "report")
    assert (folder / "a.csv").read_bytes() == (tmp_path / "a.csv").read_bytes()
    assert json.loads((folder / "rerun.json").read_text())["identical"] is True
    # nothing outside the new folder changed
    assert [x for x in snapshot(tmp_path) if not x[0].startswith("again")] == before
    new_meta = json.loads((folder / "report" / "run.json").read_text())
    assert "--report-dir" in new_meta["argv"] and new_meta["seed"] == 4
    # a second re-run into the same folder is refused: never overwritten
    with pytest.raises(InputError, match="--report-dir again: already exists"):
        rerun_command(run_json=rj, report_dir=Path("again"), argv=[])


def test_rerun_with_model_and_record_inputs_is_identical(tmp_path, monkeypatch):
    m = default_model().replace(spring="linear").with_linear(mass_kg=1.3, damping_Ns_per_m=40.0,
                                                              stiffness_N_per_m=95000.0)
    m.save(tmp_path / "truth.toml")
    _made(tmp_path, ["simulate", "--model", "truth.toml", "--signal", "prbs", "--order", "10", "--bit-period", "0.002",
                     "--amplitude", "0.2", "--periods", "2", "--out", "w.csv", "--seed", "3"])
    _r, rj = _made(tmp_path, ["identify", "w.csv", "--model", "truth.toml", "--out", "id.toml"])
    _r2, rj2 = _made(tmp_path, ["step", "--target", "0.0003", "--model", "truth.toml", "--out", "s.csv", "--seed", "2"])
    _r3, rj3 = _made(tmp_path, ["chirp-test", "--f0", "2", "--f1", "100", "--rate", "25", "--seed", "1"])
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the re-run does not depend on the current folder
    for run_json, out_name in ((rj, "id.toml"), (rj2, "s.csv"), (rj3, None)):
        out = rerun_command(run_json=run_json, report_dir=None, argv=[])
        assert out["identical"] is True, out["differences"]
        folder = Path(out["folder"])
        assert folder.parent == elsewhere / "reports"
        if out_name and out_name.endswith(".toml"):  # a model file: the same but for when it was written
            from nanocal.model import without_provenance_times

            new, old = ((f / out_name).read_text() for f in (folder, tmp_path))
            assert new != old and without_provenance_times(new) == without_provenance_times(old)
        elif out_name:
            assert (folder / out_name).read_bytes() == (tmp_path / out_name).read_bytes()
    chirp_files = [p for p in Path(out["folder"]).iterdir() if p.suffix == ".csv"]
    assert len(chirp_files) == 1  # the simulated record went into the new folder, not data/
    assert not (elsewhere / "data").exists()


def test_rerun_refuses_changed_or_missing_inputs(tmp_path, monkeypatch):
    (tmp_path / "m.toml").write_text(default_model().to_toml())
    _r, rj = _made(tmp_path, ["range", "--model", "m.toml"])
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m.toml").write_text(default_model().to_toml() + "\n# edited\n")
    with pytest.raises(InputError, match=r"m\.toml: input of .* has changed since the run"):
        rerun_command(run_json=rj, report_dir=None, argv=[])
    (tmp_path / "m.toml").unlink()
    with pytest.raises(InputError, match=r"m\.toml: input of .* is missing"):
        rerun_command(run_json=rj, report_dir=None, argv=[])
    assert not [p for p in (tmp_path / "reports").iterdir() if "rerun" in p.name]  # nothing written


def test_rerun_reports_differences(tmp_path, monkeypatch):
    _r, rj = _made(tmp_path, ["range"])
    meta = json.loads(rj.read_text())
    meta["results"]["safe_range_m"] *= 1 + 1e-9
    meta["results"]["mechanical_range_m"] *= 1 + 1e-14  # within the tolerance
    tampered = tmp_path / "tampered.json"
    tampered.write_text(json.dumps(meta))
    monkeypatch.chdir(tmp_path)
    out = rerun_command(run_json=tampered, report_dir=Path("check"), argv=[])
    assert out["identical"] is False
    assert [d["where"] for d in out["differences"]] == ["results.safe_range_m"]


def test_rerun_refuses_bad_run_records(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cases = {
        "missing.json": None,
        "text.json": "not json",
        "list.json": "[1, 2]",
        "noargv.json": json.dumps({"command": "range", "inputs": [], "results": {}, "complete": True}),
        "incomplete.json": json.dumps({"argv": ["nanocal", "range"], "command": "range", "inputs": [], "results": {},
                                       "complete": False}),
        "mismatch.json": json.dumps({"argv": ["nanocal", "simulate"], "command": "range", "inputs": [], "results": {},
                                     "complete": True}),
    }
    for name, text in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        with pytest.raises(InputError) as exc:
            rerun_command(run_json=Path(name), report_dir=None, argv=[])
        assert str(exc.value).startswith(name), exc.value
    assert not (tmp_path / "reports").exists()


def test_rerun_of_an_untrusted_record_writes_nowhere_else(tmp_path, monkeypatch):
    """A run.json chooses the command, never where it writes: --out and --report-dir are replaced."""
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.csv").write_text("keep me\n")
    meta = {"argv": ["nanocal", "simulate", "--duration", "1", "--out", str(victim / "precious.csv"),
                     f"--report-dir={victim / 'rep'}", "--json"],
            "command": "simulate", "cwd": str(victim), "inputs": [], "results": {"data_file": "x"},
            "complete": True, "report_dir": str(victim / "rep"),
            "call": {"command": "simulate", "arguments": {"duration": 1.0, "out": str(victim / "precious.csv"),
                                                          "report_dir": str(victim / "rep")}}}
    (tmp_path / "evil.json").write_text(json.dumps(meta))
    monkeypatch.chdir(tmp_path)
    out = rerun_command(run_json=tmp_path / "evil.json", report_dir=Path("safe"), argv=[])
    assert out["identical"] is False  # the recorded results were made up
    assert sorted(p.name for p in victim.iterdir()) == ["precious.csv"]
    assert (victim / "precious.csv").read_text() == "keep me\n"
    assert (tmp_path / "safe" / "precious.csv").is_file() and _is_complete(tmp_path / "safe" / "report")


def test_rerun_failure_of_the_recorded_command_is_an_input_error(tmp_path, monkeypatch):
    meta = {"argv": ["nanocal", "simulate", "--duration", "-1", "--out", "x.csv"], "command": "simulate",
            "cwd": str(tmp_path), "inputs": [], "results": {}, "complete": True,
            "call": {"command": "simulate", "arguments": {"duration": -1.0, "out": "x.csv"}}}
    (tmp_path / "r.json").write_text(json.dumps(meta))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match="refused now: --duration must be > 0 s"):
        rerun_command(run_json=Path("r.json"), report_dir=None, argv=[])
    assert not (tmp_path / "reports").exists()


def test_compare_results_tolerance_and_structure():
    a = {"x": 1.0, "n": 3, "s": "a.csv", "l": [1.0, 2.0], "b": True, "none": None}
    assert compare_results(a, dict(a, x=1.0 + 5e-13)) == []
    assert [d["where"] for d in compare_results(a, dict(a, x=1.0 + 1e-11))] == ["results.x"]
    assert [d["where"] for d in compare_results(a, dict(a, l=[1.0]))] == ["results.l"]
    assert [d["where"] for d in compare_results(a, dict(a, b=1))] == ["results.b"]
    assert compare_results(a, dict(a, s="/new/a.csv"), mapping={"a.csv": "/new/a.csv"}) == []
    assert compare_results({"z": 0.0}, {"z": 0.0}) == [] and compare_results({"z": 0.0}, {"z": 1e-300}) != []
    extra = compare_results(a, dict(a, extra=1))
    assert extra == [{"where": "results.extra", "recorded": "<missing>", "new": 1}]


def test_report_folder_appearing_at_finish_keeps_the_results(tmp_path, monkeypatch):
    """If the final folder appears while the run works, the finished work stays in .partial."""
    from nanocal.report.run import Run

    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match="appeared while the run was working"):
        with Run("step", ["nanocal", "step"], report_dir="rep") as run:
            run.path_for("step.csv").write_text("time_s\n")
            (tmp_path / "rep").mkdir()
            run.finish()
    partial = tmp_path / ".rep.partial"
    assert (partial / "step.csv").is_file() and (partial / "run.json").is_file() and (partial / "INCOMPLETE").is_file()
    assert list((tmp_path / "rep").iterdir()) == []


# ============================================================================================
# Safe with untrusted files
# ============================================================================================


def test_no_pickle_no_eval_and_no_object_arrays_from_mat_files():
    import re

    root = REPO / "nanocal"
    banned = re.compile(r"\bpickle\b|\beval\(|\bexec\(|allow_pickle\s*=\s*True|read_pickle|yaml\.load|marshal\.loads")
    hits = [f"{py.name}:{i}" for py in root.rglob("*.py") for i, line in enumerate(py.read_text().splitlines(), 1)
            if banned.search(line)]
    assert hits == []
    src = "".join(p.read_text() for p in (root / "records").glob("*.py"))
    assert "whosmat" in src and '"cell", "struct", "object"' in src  # classes refused before loadmat


def test_names_inside_files_never_become_output_paths(tmp_path):
    """Column names, .mat variable names and the model's name are data, never paths."""
    import scipy.io as sio

    from scipy.signal import lfilter

    evil = "../../escaped"
    frame = pd.read_csv(pd.io.common.StringIO(GOOD_OPEN))
    # a position that responds to the voltage (a 40 Hz mode, ZOH-like), as the analyses require (issue 15)
    frame["position_m"] = 1e-6 * lfilter([0.0, 0.06], [1.0, -1.85, 0.92], frame["voltage_V"].to_numpy())
    frame[evil] = 1.0
    (tmp_path / "work").mkdir()
    work = tmp_path / "work"
    (work / "r.csv").write_bytes(data.record_bytes(frame, ".csv"))
    sio.savemat(work / "r.mat", {**{c: frame[c].to_numpy() for c in OPEN_HEADER.split(",")}, "escaped": np.ones(400)})
    m = default_model().replace(name="<script>alert(1)</script> ../../escaped")
    m.save(work / "m.toml")
    for args in (["chirp-test", "--measured", "r.csv", "--model", "m.toml", "--f0", "1", "--f1", "200", "--rate", "500"],
                 ["prbs-test", "--measured", "r.mat", "--model", "m.toml"],
                 ["range", "--model", "m.toml"]):
        p = nanocal(args + ["--json"], work)
        assert p.returncode == 0, p.stderr
        report = Path(json.loads(p.stdout)["report"])
        assert report.parent == work / "reports"
        page = (report / "report.html").read_text()
        assert "<script>alert(1)</script>" not in page
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]
    assert not list(tmp_path.rglob("escaped*"))



def test_rerun_as_a_user_runs_it(tmp_path):
    (tmp_path / "m.toml").write_text(default_model().to_toml())
    _r, rj = _made(tmp_path, ["step", "--target", "0.0002", "--model", "m.toml", "--out", "a.csv", "--seed", "5"])
    p = nanocal(["rerun", str(rj), "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)  # exactly one JSON object on stdout
    assert out["identical"] is True and (Path(out["folder"]) / "a.csv").read_bytes() == (tmp_path / "a.csv").read_bytes()
    meta = json.loads(rj.read_text())
    meta["results"]["target_m"] = 1.0
    (tmp_path / "t.json").write_text(json.dumps(meta))
    p = nanocal(["rerun", "t.json"], tmp_path)
    assert p.returncode == 1 and p.stderr.strip().splitlines()[-1].startswith("error:")
    (tmp_path / "m.toml").write_text("# changed\n" + default_model().to_toml())
    assert_refused(["rerun", str(rj)], tmp_path, "m.toml")
