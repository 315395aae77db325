"""Output conventions (CONTRACT "Output conventions (revision 2)"), through the CLI:

- human results on stdout, not wrapped and without ANSI codes when piped; --json alone on stdout;
  warnings and errors on stderr;
- --no-report on every command that writes a report: no report folder (no reports/ either);
- PID gains in SI (V/m, V/(m s), V s/m), the thesis's Table 4.2 units as extra fields;
- every model nanocal writes says where it came from (command, inputs by SHA-256, version, time).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import subprocess
import sys

import pytest

from tests.helpers import TEST_DATA, run_cli, snapshot

# Table 4.2 of the thesis, as printed (Ku, Tu and the no-overshoot gains) and the digits it shows
TABLE_4_2 = {"ultimate_gain": 1.0639, "ultimate_period_s": 0.023, "kp": 0.213, "ki": 18.5, "kd": 0.0016}
TABLE_4_2_HALF_DIGIT = {"kp": 5e-4, "ki": 0.05, "kd": 5e-5}
ANSI = "\x1b["


def _unit() -> float:
    from nanocal.model import default_model

    return default_model().controller.pid_unit_V_per_m


def _record(tmp_path, name="working.csv", case="none", which="identify"):
    """A devset record (written by the truth simulator, not by the code under test) as a plain CSV."""
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.decompress((TEST_DATA / "devset" / case / f"{which}.csv.gz").read_bytes()))
    return path


# ---- streams ---------------------------------------------------------------------------------


def test_range_redirected_to_a_file_holds_the_results(tmp_path):
    """`nanocal range > out.txt`: the file holds the table (units intact), stderr is empty."""
    env = dict(os.environ, COLUMNS="40", FORCE_COLOR="", TERM="xterm-256color")
    env.pop("FORCE_COLOR")
    with open(tmp_path / "out.txt", "w") as out:
        p = subprocess.run([sys.executable, "-m", "nanocal", "range"], cwd=tmp_path, stdout=out,
                           stderr=subprocess.PIPE, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""
    text = (tmp_path / "out.txt").read_text()
    values = json.loads(run_cli(["range", "--json", "--no-report"], tmp_path, check_rc=0).stdout)
    assert f"{values['mechanical_range_m'] * 1e3:.4f}" in text and f"{values['safe_range_m'] * 1e3:.4f}" in text
    assert "positive [mm]" in text and "negative [mm]" in text  # "[mm]" is not taken for markup
    assert ANSI not in text
    report = next(ln for ln in text.splitlines() if ln.startswith("report: "))
    assert os.path.isdir(report[len("report: "):])  # the whole path on one line despite COLUMNS=40


def test_a_long_path_is_not_broken_when_piped(tmp_path):
    """identify's output names a 200+ character path on one line (a pipe is not a terminal)."""
    deep = tmp_path / ("d" * 60) / ("e" * 60) / ("f" * 60)
    working = _record(deep, "working_record.csv")
    out = deep / "identified_model_with_a_long_name.toml"
    assert len(str(out)) > 200
    p = run_cli(["identify", str(working), "--out", str(out), "--no-report"], tmp_path, check_rc=0,
                env=dict(os.environ, COLUMNS="50"))
    lines = p.stdout.splitlines()
    assert f"model file: {out}" in lines, p.stdout
    assert all(ANSI not in ln for ln in lines)
    assert any(ln.startswith("m = ") and "kg" in ln and "N/m" in ln for ln in lines)  # one line, not folded


def test_json_alone_on_stdout_and_warnings_on_stderr(tmp_path):
    """A run with a warning: with --json stdout is the one JSON object, the warning is on stderr;
    without --json the results are on stdout and the warning still only on stderr."""
    args = ["prbs-test", "--order", "8", "--periods", "2", "--no-report"]
    p = run_cli([*args, "--json", "--out", "a.csv"], tmp_path, check_rc=0)
    assert p.stdout.count("\n") == 1
    r = json.loads(p.stdout)
    assert r["warnings"] and r["report"] is None
    two_periods = next(w for w in r["warnings"] if "two periods" in w)
    assert f"warning: {two_periods}" in p.stderr.splitlines()
    h = run_cli([*args, "--out", "b.csv"], tmp_path, check_rc=0)
    assert "resonances" in h.stdout and "b.csv" in h.stdout
    assert "warning:" not in h.stdout and f"warning: {two_periods}" in h.stderr.splitlines()


def test_errors_stay_on_stderr(tmp_path):
    p = run_cli(["range", "--no-report", "--report-dir", "r"], tmp_path, check_rc=2)
    assert p.stdout == "" and p.stderr.startswith("error: ") and len(p.stderr.strip().splitlines()) == 1
    assert "--no-report" in p.stderr and not (tmp_path / "r").exists()


# ---- --no-report -----------------------------------------------------------------------------

REPORT_COMMANDS = ["range", "simulate", "step", "tune-pid", "tune-feedforward", "cross-coupling", "chirp-test", "batch",
                   "prbs-test", "identify", "diagnose", "calibrate", "bench", "compare"]


def test_the_list_of_report_commands_is_complete():
    """Every command with --report-dir (except rerun, whose output is the comparison folder) is listed."""
    import typer

    from nanocal.cli.app import app

    group = typer.main.get_command(app)
    with_report = sorted(name for name, cmd in group.commands.items()
                         if any("--report-dir" in p.opts for p in cmd.params) and name != "rerun")
    assert with_report == sorted(REPORT_COMMANDS)


@pytest.mark.parametrize("name", REPORT_COMMANDS)
def test_every_report_command_has_no_report(name, tmp_path):
    p = run_cli([name, "--help"], tmp_path, check_rc=0, env=dict(os.environ, COLUMNS="200"))
    assert "--no-report" in p.stdout


def test_range_with_no_report_writes_nothing(tmp_path):
    before = snapshot(tmp_path)
    p = run_cli(["range", "--no-report", "--json"], tmp_path, check_rc=0)
    r = json.loads(p.stdout)
    assert r["report"] is None and r["mechanical_range_m"] > 0
    assert snapshot(tmp_path) == before
    h = run_cli(["range", "--no-report"], tmp_path, check_rc=0)
    assert "stress limit" in h.stdout and "report:" not in h.stdout
    assert snapshot(tmp_path) == before


def test_identify_with_no_report_writes_only_out(tmp_path):
    _record(tmp_path)
    before = snapshot(tmp_path)
    p = run_cli(["identify", "working.csv", "--no-report", "--json"], tmp_path, check_rc=0)
    r = json.loads(p.stdout)
    assert r["report"] is None and r["model_file"] is None and r["physical"]["mass_kg"] > 0
    assert snapshot(tmp_path) == before  # no reports/, no model file
    q = run_cli(["identify", "working.csv", "--no-report", "--json", "--out", "m.toml"], tmp_path, check_rc=0)
    r2 = json.loads(q.stdout)
    assert r2["model_file"] == "m.toml" and r2["physical"] == r["physical"]
    assert sorted(p[0] for p in snapshot(tmp_path)) == sorted([p[0] for p in before] + ["m.toml"])
    assert not (tmp_path / "reports").exists()


# ---- PID gains in SI -------------------------------------------------------------------------


def test_tune_pid_gains_in_si_against_table_4_2(tmp_path):
    """Ku = 1.0639 Table 4.2 units given in V/m; the gains in SI are Table 4.2's x pid_unit_V_per_m."""
    u = _unit()
    ku_si = TABLE_4_2["ultimate_gain"] * u
    p = run_cli(["tune-pid", "--ultimate-gain", repr(ku_si), "--ultimate-period", "0.023", "--rule",
                 "no-overshoot", "--json", "--no-report"], tmp_path, check_rc=0)
    r = json.loads(p.stdout)
    assert r["ultimate_gain_V_per_m"] == pytest.approx(ku_si, rel=1e-12)
    assert r["ultimate_gain"] == pytest.approx(TABLE_4_2["ultimate_gain"], rel=1e-12)
    for key, si in (("kp", "kp_V_per_m"), ("ki", "ki_V_per_m_s"), ("kd", "kd_V_s_per_m")):
        assert r[key] == pytest.approx(TABLE_4_2[key], abs=TABLE_4_2_HALF_DIGIT[key]), key
        assert r[si] == pytest.approx(TABLE_4_2[key] * u, abs=TABLE_4_2_HALF_DIGIT[key] * u), si
        assert r[si] == pytest.approx(r[key] * u, rel=1e-12)
    # the human output: SI first, Table 4.2 units beside
    h = run_cli(["tune-pid", "--ultimate-gain", repr(ku_si), "--ultimate-period", "0.023", "--no-report"], tmp_path,
                check_rc=0)
    line = next(ln for ln in h.stdout.splitlines() if "proportional kp" in ln)
    assert line.index(f"{r['kp_V_per_m']:.5g}") < line.index("V/m") < line.index(f"{r['kp']:.5g}")
    help_text = run_cli(["tune-pid", "--help"], tmp_path, check_rc=0, env=dict(os.environ, COLUMNS="200")).stdout
    assert "V/m" in help_text and "Table 4.2" in help_text


def test_step_takes_the_gains_in_si(tmp_path):
    """The model's own gains given in SI give the run without gains; the JSON shows both units."""
    from nanocal.model import default_model

    c = default_model().controller
    u = c.pid_unit_V_per_m
    base = ["step", "--target", "0.0001", "--duration", "0.4", "--json", "--no-report"]
    plain = json.loads(run_cli(base, tmp_path, check_rc=0).stdout)
    given = json.loads(run_cli([*base, "--kp", repr(c.kp * u), "--ki", repr(c.ki * u), "--kd", repr(c.kd * u)],
                               tmp_path, check_rc=0).stdout)
    for key in ("max_transient_error_m", "steady_state_error_m", "noise_std_m"):
        assert given[key] == pytest.approx(plain[key], rel=1e-9), key
    assert given["controller"]["kp"] == pytest.approx(c.kp, rel=1e-12)
    assert given["controller"]["kp_V_per_m"] == pytest.approx(c.kp * u, rel=1e-12)
    # a gain of twice the model's, in V/m, changes the response
    other = json.loads(run_cli([*base, "--kp", repr(2 * c.kp * u)], tmp_path, check_rc=0).stdout)
    assert other["controller"]["kp"] == pytest.approx(2 * c.kp, rel=1e-12)
    assert other["max_transient_error_m"] != pytest.approx(plain["max_transient_error_m"], rel=1e-3)


# ---- provenance of model files ---------------------------------------------------------------


def test_identified_model_says_where_it_came_from(tmp_path):
    from nanocal import __version__
    from nanocal.model import load

    working = _record(tmp_path)
    validation = _record(tmp_path, "validation.csv", which="measured")
    run_cli(["identify", "working.csv", "--validation", "validation.csv", "--report-dir", "rep"], tmp_path,
            check_rc=0)
    text = (tmp_path / "rep" / "identified_model.toml").read_text()
    assert "thesis rig" not in text.split("[[model.provenance]]")[0]  # the name says what made it
    m = load(tmp_path / "rep" / "identified_model.toml")
    assert "identify" in m.name and "working.csv" in m.name
    (step,) = m.provenance
    assert step.command == "identify" and step.nanocal_version == __version__
    assert step.created_utc.endswith("Z") and step.created_utc[:2] == "20"
    assert step.based_on.startswith("thesis rig")
    files = {f: (h, role) for f, h, role in step.inputs}
    for path in (working, validation):
        assert files[path.name] == (hashlib.sha256(path.read_bytes()).hexdigest(), "record")
    run = json.loads((tmp_path / "rep" / "run.json").read_text())
    assert step.created_utc == run["started_utc"]


def test_a_model_written_from_a_model_keeps_its_history(tmp_path):
    """tune-pid --model identified.toml: one more provenance step, the earlier one kept; the file
    loads, saves and loads again unchanged; a file without provenance still loads."""
    from nanocal.model import default_model, load

    _record(tmp_path)
    run_cli(["identify", "working.csv", "--out", "identified.toml", "--no-report"], tmp_path, check_rc=0)
    run_cli(["tune-pid", "--model", "identified.toml", "--out", "pid.toml", "--no-report"], tmp_path, check_rc=0)
    m = load(tmp_path / "pid.toml")
    assert [s.command for s in m.provenance] == ["identify", "tune-pid"]
    assert m.provenance[1].based_on == load(tmp_path / "identified.toml").name
    assert m.provenance[1].inputs[0][0] == "identified.toml" and m.provenance[1].inputs[0][2] == "model"
    assert "identified.toml" in m.name
    again = m.save(tmp_path / "again.toml")
    assert load(again) == m and (tmp_path / "again.toml").read_text() == (tmp_path / "pid.toml").read_text()
    assert default_model().provenance == ()  # the shipped file has none and loads
