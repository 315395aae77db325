"""The command line as a user runs it: subprocesses, exit codes, JSON, files written or not."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nanocal.model import default_model
from tests.helpers import run_cli


def run(args, cwd, check_rc=None):
    return run_cli(args, cwd, check_rc=check_rc, timeout=300)


def snapshot(folder: Path):
    return sorted((str(p.relative_to(folder)), p.stat().st_size) for p in folder.rglob("*"))


def test_help_lists_commands(tmp_path):
    p = run(["--help"], tmp_path, 0)
    for name in ("range", "simulate", "check"):
        assert name in p.stdout


def test_range_json_reproduces_thesis_limits(tmp_path):
    p = run(["range", "--json"], tmp_path, 0)
    r = json.loads(p.stdout)  # stdout holds exactly one JSON object
    cont, peak = r["actuator_range_m"]["continuous"], r["actuator_range_m"]["peak"]
    assert cont["positive"] == pytest.approx(0.8717e-3, rel=1e-3)
    assert cont["negative"] == pytest.approx(-0.9211e-3, rel=1e-3)
    assert peak["positive"] == pytest.approx(1.8473e-3, rel=1e-3)
    assert peak["negative"] == pytest.approx(-2.0074e-3, rel=1e-3)
    assert r["safe_range_m"] == pytest.approx(0.7 * r["mechanical_range_m"])
    rep = Path(r["report"])
    assert (rep / "run.json").is_file() and (rep / "report.html").is_file()
    assert list(rep.glob("*.png"))
    meta = json.loads((rep / "run.json").read_text())
    assert meta["complete"] is True and meta["command"] == "range"


def test_range_theoretical_law(tmp_path):
    r = json.loads(run(["range", "--law", "theoretical", "--json"], tmp_path, 0).stdout)
    for kind, value in (("continuous", 0.8867e-3), ("peak", 1.6577e-3)):
        assert r["actuator_range_m"][kind]["positive"] == pytest.approx(value, rel=1e-3)
        assert r["actuator_range_m"][kind]["negative"] == pytest.approx(-value, rel=1e-3)


def test_simulate_same_seed_byte_identical_other_seed_differs(tmp_path):
    args = ["simulate", "--signal", "prbs", "--duration", "2", "--order", "8", "--bit-period", "0.003",
            "--amplitude", "0.3"]
    a = run(args + ["--out", "a.csv", "--seed", "4", "--json"], tmp_path, 0)
    run(args + ["--out", "b.csv", "--seed", "4"], tmp_path, 0)
    run(args + ["--out", "c.csv", "--seed", "5"], tmp_path, 0)
    ra = json.loads(a.stdout)
    assert ra["data_file"] == "a.csv"
    A, B, C = ((tmp_path / n).read_bytes() for n in ("a.csv", "b.csv", "c.csv"))
    assert A == B
    assert A != C
    header = A.decode().splitlines()[0].split(",")
    assert header[:3] == ["time_s", "voltage_V", "position_m"]
    # the written record is valid under the contract's rules
    chk = json.loads(run(["check", "a.csv", "--json"], tmp_path, 0).stdout)
    assert chk["sample_rate_Hz"] == pytest.approx(1000.0)
    assert chk["kind"] == "open"


def test_simulate_never_overwrites(tmp_path):
    (tmp_path / "mine.csv").write_text("precious data\n")
    p = run(["simulate", "--out", "mine.csv", "--duration", "1"], tmp_path, 2)
    assert p.stderr.startswith("error:") and "mine.csv" in p.stderr
    assert (tmp_path / "mine.csv").read_text() == "precious data\n"
    assert not (tmp_path / "reports").exists()


def test_existing_report_dir_is_refused(tmp_path):
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "old.txt").write_text("earlier report")
    p = run(["range", "--report-dir", "rep"], tmp_path, 2)
    assert "--report-dir" in p.stderr and "already exists" in p.stderr
    assert (tmp_path / "rep" / "old.txt").read_text() == "earlier report"
    assert sorted(x.name for x in (tmp_path / "rep").iterdir()) == ["old.txt"]


def test_simulate_model_file_and_effect(tmp_path):
    from nanocal.model import Effect

    m = default_model().with_effects([Effect("resonance", {"frequency_hz": 107.0, "damping_ratio": 0.02, "weight": 0.05})])
    m.save(tmp_path / "m.toml")
    r = json.loads(run(["simulate", "--model", "m.toml", "--signal", "chirp", "--f0", "1", "--f1", "200",
                        "--rate", "20", "--amplitude", "0.2", "--out", "c.parquet", "--json"], tmp_path, 0).stdout)
    assert r["n_samples"] == 199 * 50 + 1
    meta = json.loads((Path(r["report"]) / "run.json").read_text())
    assert meta["inputs"][0]["path"].endswith("m.toml")
    assert meta["model"]["effects"][0]["effect"] == "resonance"


# ---- the malformed-input battery: exit 2, one `error:` line naming the file, nothing written ----

GOOD_ROWS = "\n".join(f"{k / 1000:.3f},{0.1 * np.sin(k / 7):.6f},{1e-6 * np.sin(k / 9):.9e}" for k in range(50))
HEADER = "time_s,voltage_V,position_m"

MALFORMED = {
    "missing_column.csv": "time_s,voltage_V\n" + "\n".join(",".join(r.split(",")[:2]) for r in GOOD_ROWS.splitlines()),
    "nan.csv": HEADER + "\n" + GOOD_ROWS.replace("0.010,", "0.010,nan,", 1).replace("nan,0.", "nan,", 1),
    "inf.csv": HEADER + "\n" + GOOD_ROWS.replace("\n0.020,", "\n0.020,inf,1e-9\n#", 1),
    "nonuniform.csv": HEADER + "\n" + GOOD_ROWS.replace("0.030,", "0.0305,", 1),
    "decreasing.csv": HEADER + "\n" + GOOD_ROWS.replace("0.030,", "0.010,", 1),
    "duplicate_time.csv": HEADER + "\n" + GOOD_ROWS.replace("0.030,", "0.029,", 1),
    "empty.csv": "",
    "header_only.csv": HEADER + "\n",
    "text_in_numbers.csv": HEADER + "\n" + GOOD_ROWS.replace("0.040,", "0.040,abc,", 1).replace("abc,0.", "abc,", 1),
    "micrometres.csv": HEADER + "\n" + "\n".join(f"{k / 1000:.3f},0.1,{5.0 + k}" for k in range(50)),
    "semicolons.csv": HEADER.replace(",", ";") + "\n" + GOOD_ROWS.replace(",", ";"),
    "too_few_rows.csv": HEADER + "\n" + "\n".join(GOOD_ROWS.splitlines()[:3]),
    "fifty_volts.csv": HEADER + "\n" + "\n".join(f"{k / 1000:.3f},50.0,1e-6" for k in range(50)),
    "unknown.xyz": HEADER + "\n" + GOOD_ROWS,
}


def _write_malformed(folder: Path):
    for name, text in MALFORMED.items():
        (folder / name).write_text(text)
    (folder / "garbage.csv").write_bytes(bytes(range(256)) * 8)
    (folder / "truncated.parquet").write_bytes(b"PAR1\x15\x04\x15\x00\x00\x00garbage")
    (folder / "latin1.csv").write_bytes("time_s,voltage_V,position_m,température\n".encode("latin-1") +
                                        b"0.0,0.1,1e-6,1\n" * 20)


def test_malformed_records_give_exit_2_and_one_error_line(tmp_path):
    _write_malformed(tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) >= 15
    before = snapshot(tmp_path)
    for name in names:
        p = run(["check", name], tmp_path)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2, (name, p.returncode, p.stderr)
        assert len(lines) == 1 and lines[0].startswith("error:"), (name, p.stderr)
        assert name in lines[0], (name, lines[0])
        assert "Traceback" not in p.stderr and p.stdout == ""
    assert snapshot(tmp_path) == before  # nothing written, not even a report folder


def test_missing_record_and_malformed_model_files(tmp_path):
    p = run(["check", "nothere.csv"], tmp_path, 2)
    assert "nothere.csv" in p.stderr
    base = default_model().to_toml()
    bad = {
        "neg_mass.toml": base.replace("mass_kg = 1.824", "mass_kg = -1.0"),
        "unknown_key.toml": base.replace("[rig]", "[rig]\nwobble = 1"),
        "missing_section.toml": base.split("[force_law.positive]")[0],
        "zero_kf.toml": base.replace("force_constant_N_per_A = 35.14", "force_constant_N_per_A = 0"),
        "not_toml.toml": "[[[",
    }
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
    before = snapshot(tmp_path)
    for name in bad:
        for cmd in (["range", "--model", name], ["simulate", "--model", name, "--out", "x.csv"]):
            p = run(cmd, tmp_path, 2)
            lines = p.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("error:") and name in lines[0], p.stderr
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    "args,phrase",
    [
        (["simulate", "--out", "x.csv", "--duration", "-1"], "--duration"),
        (["simulate", "--out", "x.csv", "--signal", "chirp", "--f1", "800"], "--f1"),
        (["simulate", "--out", "x.csv", "--order", "1"], "--order"),
        (["simulate", "--out", "x.csv", "--amplitude", "0"], "--amplitude"),
        (["simulate", "--out", "x.csv", "--amplitude", "20"], "--amplitude"),
        (["simulate", "--out", "x.csv", "--signal", "noise"], "--signal"),
        (["simulate", "--out", "x.txt"], "--out"),
        (["simulate", "--out", "x.csv", "--duration", "abc"], "--duration"),
        (["range", "--law", "tuned"], "--law"),
        (["simulate", "--out", "x.csv", "--bit-period", "nan"], "--bit-period"),
        (["simulate", "--out", "x.csv", "--signal", "sine", "--frequency", "500"], "--frequency"),
        (["simulate", "--out", "x.csv", "--signal", "step", "--levels", "11"], "--levels"),
        (["simulate", "--out", "x.csv", "--seed", "-1"], "--seed"),
        (["step", "--target", "0.0001", "--rise", "0"], "--rise"),
        (["step", "--target", "0.0001", "--start", "nan"], "--start"),
        (["step", "--target", "0.0001", "--seed", "-3"], "--seed"),
        (["step", "--target", "0.005"], "--target"),
        (["step", "--target", "0.0001", "--rate-limit", "-1"], "--rate-limit"),
        (["step", "--target", "0.0001", "--newton-gain", "-1"], "--newton-gain"),
        (["tune-pid", "--ultimate-gain", "1.0"], "--ultimate-gain"),
        (["tune-pid", "--ultimate-gain", "-1", "--ultimate-period", "0.02"], "--ultimate-gain"),
        (["cross-coupling", "--simulate", "--coupling-scale", "-1"], "--coupling-scale"),
        (["range", "--report-dir", "r", "--law", "model", "--model", "nofile.toml"], "nofile.toml"),
        (["nosuchcommand"], "nosuchcommand"),
    ],
)
def test_nonsense_options(tmp_path, args, phrase):
    p = run(args, tmp_path, 2)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and phrase in lines[0], p.stderr
    assert list(tmp_path.iterdir()) == []  # not even a reports/ folder


def test_no_arguments_prints_help(tmp_path):
    p = run([], tmp_path, 0)
    assert "Usage" in p.stdout and p.stderr == ""


def test_report_dir_inside_a_finished_report_is_refused(tmp_path):
    run(["range", "--report-dir", "r1"], tmp_path, 0)
    p = run(["range", "--report-dir", "r1/sub"], tmp_path, 2)
    assert "finished report" in p.stderr
    assert not (tmp_path / "r1" / "sub").exists()


def test_check_mat_file_with_mapped_variables(tmp_path):
    import scipy.io as sio

    t = np.arange(200) / 1000.0
    sio.savemat(tmp_path / "r.mat", {"t": t, "u": 0.1 * np.sin(50 * t), "y": 1e-6 * np.sin(50 * t)})
    p = run(["check", "r.mat"], tmp_path, 2)
    assert "--mat-columns" in p.stderr and "r.mat" in p.stderr
    r = json.loads(run(["check", "r.mat", "--mat-columns", "time_s=t,voltage_V=u,position_m=y", "--json"],
                       tmp_path, 0).stdout)
    assert r["n_samples"] == 200 and r["sample_rate_Hz"] == pytest.approx(1000.0)


def test_identify_chirp_and_prbs_commands_as_a_user_runs_them(tmp_path):
    m = default_model().replace(spring="linear").with_linear(mass_kg=1.3, damping_Ns_per_m=40.0,
                                                              stiffness_N_per_m=95000.0)
    m.save(tmp_path / "truth.toml")
    run(["simulate", "--model", "truth.toml", "--signal", "prbs", "--order", "11", "--bit-period", "0.002",
         "--amplitude", "0.2", "--periods", "2", "--out", "w.csv", "--seed", "3"], tmp_path, 0)
    run(["simulate", "--model", "truth.toml", "--signal", "chirp", "--f0", "2", "--f1", "150", "--rate", "5",
         "--amplitude", "0.05", "--out", "v.csv", "--seed", "4"], tmp_path, 0)
    r = json.loads(run(["identify", "w.csv", "--validation", "v.csv", "--out", "id.toml", "--json"], tmp_path, 0).stdout)
    assert set(r) >= {"transfer_function", "physical", "fit_percent", "uncertainty", "model_file"}
    assert r["physical"]["mass_kg"] == pytest.approx(1.3, rel=0.01)
    assert r["physical"]["stiffness_N_per_m"] == pytest.approx(95000.0, rel=0.01)
    assert r["fit_percent"]["validation"] >= 95.0
    assert r["model_file"] == "id.toml" or r["model_file"].endswith("id.toml")
    c = json.loads(run(["chirp-test", "--f0", "1", "--f1", "150", "--rate", "10", "--model", "id.toml", "--json"],
                       tmp_path, 0).stdout)
    assert set(c) >= {"data_file", "resonances_hz", "frf_file"}
    f_n = (95000.0 / 1.3) ** 0.5 / (2 * np.pi)
    assert any(abs(f - f_n) < 1.0 for f in c["resonances_hz"]), (c["resonances_hz"], f_n)
    assert (tmp_path / c["data_file"]).is_file()  # the simulated record under data/
    p = json.loads(run(["prbs-test", "--export-only", "ex.mat", "--json"], tmp_path, 0).stdout)
    assert p["export_only"] is True and (tmp_path / "ex.mat").is_file() and (tmp_path / "ex.csv").is_file()


@pytest.mark.parametrize("args", [[], ["identify"], ["diagnose"]])
def test_dash_h_is_help(args):
    """Issue 25 item 11: `nanocal -h` and `nanocal identify -h` print the help, as --help does."""
    short = subprocess.run([sys.executable, "-m", "nanocal", *args, "-h"], capture_output=True, text=True, timeout=120)
    long = subprocess.run([sys.executable, "-m", "nanocal", *args, "--help"], capture_output=True, text=True,
                          timeout=120)
    assert short.returncode == 0 == long.returncode, short.stderr
    assert short.stdout == long.stdout and short.stdout.startswith("Usage: nanocal")


def test_an_invalid_choice_is_said_in_nanocal_s_words(tmp_path):
    """Issue 25 item 11: "--intersample must be one of zoh, foh, got 'cubic'", not the parser's "Value error, ..."."""
    from tests.helpers import run_cli

    p = run_cli(["simulate", "--signal", "cubic", "--out", "x.csv"], tmp_path)
    assert p.returncode == 2
    assert p.stderr.strip() == "error: --signal must be one of prbs, chirp, multisine, sine, step, got 'cubic'"
    p = run_cli(["identify", "x.csv", "--detrend", "quadratic"], tmp_path)
    assert p.returncode == 2 and "error: --detrend must be one of none, offset, linear, got 'quadratic'" in p.stderr
    assert "Value error" not in p.stderr and not (tmp_path / "x.csv").exists()
