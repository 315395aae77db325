"""Records as a lab has them (issue 15, items 1, 2, 4, 5 and the CLI conventions): a time column in
ms, an encoder offset and a drift, jittered and epoch time stamps, other column names, windows.

Every case is made from one clean record that `nanocal simulate` wrote (the simulator's truth, not
chosen by the code under test), written as CSV text, and run through the CLI as a user would. The
identified mass of each repaired case is compared with the clean record's (within 1 %, the issue's
acceptance) and each refusal is one `error:` line naming the option that fixes it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from nanocal.model import default_model
from tests.helpers import run_cli, snapshot

#: the CLI runs of this file are short (identify on a 6 s record: a few seconds)
TIMEOUT_S = 600


def nanocal(args, cwd, rc=None):
    return run_cli(args, cwd, check_rc=rc, timeout=TIMEOUT_S)


def refused(args, cwd: Path, *culprits: str) -> str:
    """Exit 2, one `error:` line naming every culprit, nothing on stdout, nothing written."""
    before = snapshot(cwd)
    p = nanocal(args, cwd)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, (args, p.returncode, p.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error:"), (args, p.stderr)
    for c in culprits:
        assert c in lines[0], (args, c, lines[0])
    assert p.stdout == "" and "Traceback" not in p.stderr
    assert snapshot(cwd) == before, (args, sorted(set(snapshot(cwd)) - set(before)))
    return lines[0]


def as_json(args, cwd) -> dict:
    p = nanocal([*args, "--json"], cwd)
    assert p.returncode == 0, (args, p.stderr[-3000:])
    return json.loads(p.stdout)


def write_csv(path: Path, columns: dict[str, np.ndarray], formats: dict[str, str] | None = None) -> Path:
    """CSV text as a logger writes it: a header row, then each row's numbers (``formats``: a
    printf-style format per column, e.g. "%.3f" for time stamps with ms resolution)."""
    formats = formats or {}
    names = list(columns)
    cells = [[(formats[n] % v) if n in formats else repr(float(v)) for v in columns[n]] for n in names]
    path.write_text(",".join(names) + "\n" + "".join(",".join(row) + "\n" for row in zip(*cells)))
    return path


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """(folder, the clean record's columns, the clean record's identified mass [kg])."""
    d = tmp_path_factory.mktemp("lab")
    nanocal(["simulate", "--signal", "prbs", "--duration", "8", "--amplitude", "0.05", "--seed", "3",
             "--out", "clean.csv", "--no-report"], d, rc=0)
    frame = pd.read_csv(d / "clean.csv")
    cols = {c: frame[c].to_numpy() for c in ("time_s", "voltage_V", "position_m")}
    mass = as_json(["identify", "clean.csv", "--no-report"], d)["physical"]["mass_kg"]
    return d, cols, mass


def mass_of(args, cwd) -> tuple[float, dict]:
    r = as_json(["identify", *args], cwd)
    return r["physical"]["mass_kg"], r


def close(m: float, clean: float) -> bool:
    return abs(m / clean - 1) < 0.01


# ---- 1. time column in milliseconds ------------------------------------------------------------


def test_time_in_ms_is_refused_with_a_hint_and_read_with_time_unit_ms(lab):
    d, cols, clean = lab
    write_csv(d / "ms.csv", dict(cols, time_s=cols["time_s"] * 1e3), {"time_s": "%.0f"})
    for cmd in (["check", "ms.csv"], ["identify", "ms.csv"]):
        line = refused(cmd, d, "ms.csv", "1 Hz", "--time-unit ms")
        assert re.search(r"42\.\d+ Hz", line)  # the thesis rig's natural frequency is named
    r = as_json(["check", "ms.csv", "--time-unit", "ms"], d)
    assert r["sample_rate_Hz"] == pytest.approx(1000.0) and r["duration_s"] == pytest.approx(cols["time_s"][-1])
    assert r["rate_check"]["model"] == "default (thesis rig)"  # check has no model: it says which it used
    assert r["rate_check"]["minimum_rate_Hz"] == pytest.approx(5 * r["rate_check"]["lowest_natural_frequency_Hz"])
    assert "time_unit ms" in r["reading"][0]["processing"][0]
    m, r = mass_of(["ms.csv", "--time-unit", "ms", "--no-report"], d)
    assert close(m, clean), (m, clean)
    # us read as ms is still too slow; the hint names the unit that fits
    write_csv(d / "us.csv", dict(cols, time_s=cols["time_s"] * 1e6), {"time_s": "%.0f"})
    refused(["check", "us.csv", "--time-unit", "ms"], d, "us.csv", "--time-unit us")
    assert as_json(["check", "us.csv", "--time-unit", "us"], d)["sample_rate_Hz"] == pytest.approx(1000.0)


def test_the_rate_check_uses_the_model_and_spares_generic_records(lab):
    d, cols, _clean = lab
    write_csv(d / "ms2.csv", dict(cols, time_s=cols["time_s"] * 1e3), {"time_s": "%.0f"})
    assert as_json(["check", "ms2.csv", "--generic"], d)["sample_rate_Hz"] == pytest.approx(1.0)
    # a stage of 0.05 Hz (k/m = (2 pi 0.05)^2): a 1 Hz record is plausible for it
    m = default_model()
    slow = m.with_linear(stiffness_N_per_m=m.linear.mass_kg * (2 * np.pi * 0.05) ** 2)
    slow.save(d / "slow.toml")
    r = as_json(["check", "ms2.csv", "--model", "slow.toml"], d)
    assert r["rate_check"]["lowest_natural_frequency_Hz"] == pytest.approx(0.05)
    # an extra mode below the linear part's frequency is the lowest natural frequency
    from nanocal.model import Effect

    low_mode = m.with_effects([Effect("resonance", {"frequency_hz": 30.0, "damping_ratio": 0.05, "weight": 0.1})])
    low_mode.save(d / "mode.toml")
    line = refused(["check", "ms2.csv", "--model", "mode.toml"], d, "mode.toml", "30 Hz")
    assert "--time-unit ms" in line


# ---- 2. encoder offset and drift ---------------------------------------------------------------


def test_offset_and_drift_are_removed_with_detrend(lab):
    d, cols, clean = lab
    t, x = cols["time_s"], cols["position_m"]
    write_csv(d / "offset.csv", dict(cols, position_m=x + 2e-4))
    write_csv(d / "drift.csv", dict(cols, position_m=x + 2e-4 + 2e-5 * t))  # +0.2 mm, then 20 um/s
    assert nanocal(["identify", "offset.csv", "--no-report"], d).returncode != 0  # not fitted as it is
    m_off, r = mass_of(["offset.csv", "--detrend", "offset"], d)
    assert close(m_off, clean), (m_off, clean)
    steps = r["reading"][0]["processing"]
    mean = float(re.search(r"position_m \(mean (\S+) m\)", steps[0]).group(1))
    assert steps[0].startswith("detrend offset") and mean == pytest.approx(2e-4 + x.mean(), rel=1e-4)
    html = (Path(r["report"]) / "report.html").read_text("utf-8")
    assert "detrend offset" in html  # the report says what was done to the record
    run_json = json.loads((Path(r["report"]) / "run.json").read_text("utf-8"))
    assert run_json["call"]["arguments"]["reading"]["detrend"] == "offset"
    m_lin, r = mass_of(["drift.csv", "--detrend", "linear", "--no-report"], d)
    assert close(m_lin, clean), (m_lin, clean)
    slope = float(re.search(r"position_m \(mean \S+ m, slope (\S+) m/s\)", r["reading"][0]["processing"][0]).group(1))
    assert slope == pytest.approx(2e-5, rel=0.05)
    refused(["identify", "drift.csv", "--detrend", "quadratic"], d, "--detrend")


# ---- 4. jittered and epoch time stamps ---------------------------------------------------------


def test_jittered_time_stamps_are_refused_naming_resample_and_resampled_with_a_warning(lab):
    d, cols, clean = lab
    t = cols["time_s"]
    jitter = np.random.default_rng(15).uniform(-2e-6, 2e-6, t.size)  # 2 us at 1 kHz
    write_csv(d / "jitter.csv", dict(cols, time_s=t + jitter), {"time_s": "%.9f"})
    for cmd in (["check", "jitter.csv"], ["identify", "jitter.csv"]):
        refused(cmd, d, "jitter.csv", "--resample", "not uniformly sampled")
    p = nanocal(["identify", "jitter.csv", "--resample", "--json", "--no-report"], d, rc=0)
    r = json.loads(p.stdout)
    assert close(r["physical"]["mass_kg"], clean), (r["physical"]["mass_kg"], clean)
    assert "interpolated" in r["reading"][0]["processing"][0]
    assert any("jitter.csv: resample" in w for w in r["warnings"])
    assert "resample" in p.stderr and "warning" in p.stderr  # said on stderr, not only in the JSON
    # a dropped sample (a step of two periods) is no jitter: refused with or without --resample
    keep = np.ones(t.size, dtype=bool)
    keep[3000] = False
    write_csv(d / "gap.csv", {k: v[keep] for k, v in cols.items()}, {"time_s": "%.3f"})
    for extra in ([], ["--resample"]):
        refused(["check", "gap.csv", *extra], d, "gap.csv", "--window", "100 % of the period")


def test_uniform_epoch_time_stamps_are_accepted(lab):
    d, cols, clean = lab
    n = cols["time_s"].size
    epoch = 1.7e9 + np.arange(n) / 1000.0  # what a logger stamps at 1 kHz from 2023-11-14
    write_csv(d / "epoch.csv", dict(cols, time_s=epoch), {"time_s": "%.3f"})
    write_csv(d / "epoch6.csv", dict(cols, time_s=epoch), {"time_s": "%.6f"})
    assert (d / "epoch.csv").read_text().splitlines()[2].startswith("1700000000.001,")
    for name in ("epoch.csv", "epoch6.csv"):
        r = as_json(["check", name], d)
        # the end stamps are stored to within 1.2e-7 s of their text: the mean rate to ~4e-8 over 6 s
        assert r["sample_rate_Hz"] == pytest.approx(1000.0, rel=1e-7) and r["n_samples"] == n
    m, _r = mass_of(["epoch.csv", "--no-report"], d)
    assert close(m, clean), (m, clean)
    # the representation allowance does not hide real jitter at that magnitude (20 us)
    jittered = epoch + np.where(np.arange(n) == 500, 2e-5, 0.0)
    write_csv(d / "epoch_jitter.csv", dict(cols, time_s=jittered), {"time_s": "%.6f"})
    refused(["check", "epoch_jitter.csv"], d, "--resample")
    # a window in the record's own (epoch) time
    r = as_json(["check", "epoch.csv", "--window", "1700000001:1700000002"], d)
    assert r["n_samples"] == 1001


# ---- 5. other column names ---------------------------------------------------------------------


def test_other_column_names_are_mapped_with_columns(lab):
    d, cols, clean = lab
    write_csv(d / "renamed.csv", {"t": cols["time_s"], "u": cols["voltage_V"], "y": cols["position_m"]})
    refused(["check", "renamed.csv"], d, "renamed.csv", "--columns", "'time_s'")
    mapping = "time_s=t,voltage_V=u,position_m=y"
    r = as_json(["check", "renamed.csv", "--columns", mapping], d)
    assert set(r["columns"]) == {"time_s", "voltage_V", "position_m"}
    m, r = mass_of(["renamed.csv", "--columns", mapping, "--no-report"], d)
    assert close(m, clean), (m, clean)
    assert r["reading"][0]["processing"] == ["columns: time_s from 't', voltage_V from 'u', position_m from 'y'"]
    refused(["check", "renamed.csv", "--columns", "time_s=t,voltage_V"], d, "--columns")
    refused(["check", "renamed.csv", "--columns", "time_s=zz,voltage_V=u,position_m=y"], d, "'zz'", "--columns")
    refused(["check", "renamed.csv", "--columns", mapping, "--mat-columns", mapping], d, "--columns", "--mat-columns")


def test_window_option_and_its_errors(lab):
    d, cols, _clean = lab
    write_csv(d / "w.csv", cols)
    t = cols["time_s"]
    assert as_json(["check", "w.csv", "--window", "1:2"], d)["n_samples"] == np.sum((t >= 1) & (t <= 2)) > 990
    assert as_json(["check", "w.csv", "--window", ":0.5"], d)["n_samples"] == np.sum(t <= 0.5) > 490
    r = as_json(["check", "w.csv", "--window", "6:"], d)
    assert r["n_samples"] == np.sum(t >= 6) > 100
    assert r["reading"][0]["processing"][0].startswith("window [6, ] s")
    for bad in ("abc", "1", "1:2:3", "2:1", "nan:1", "100:200"):
        refused(["check", "w.csv", "--window", bad], d, "--window")


# ---- every reading command has the options -----------------------------------------------------


READING_COMMANDS = [["check"], ["identify"], ["diagnose"], ["tune-feedforward"], ["cross-coupling"],
                    ["chirp-test"], ["prbs-test"], ["calibrate"]]


@pytest.mark.parametrize("cmd", READING_COMMANDS, ids=[c[0] for c in READING_COMMANDS])
def test_every_reading_command_has_the_reading_options(tmp_path, cmd):
    p = nanocal([*cmd, "--help"], tmp_path, rc=0)
    for option in ("--columns", "--time-unit", "--window", "--detrend", "--resample"):
        assert option in p.stdout, (cmd, option)
    assert ("--mat-columns" in p.stdout) is (cmd != ["calibrate"])  # calibrate maps .mat names with --columns
    assert "<s|ms|us>" in p.stdout and "<none|offset|linear>" in p.stdout and "START:STOP" in p.stdout


def test_measured_records_of_the_tests_and_feedforward_are_read_with_the_options(lab):
    d, cols, _clean = lab
    write_csv(d / "ms3.csv", dict(cols, time_s=cols["time_s"] * 1e3), {"time_s": "%.0f"})
    refused(["prbs-test", "--measured", "ms3.csv"], d, "--time-unit ms")
    refused(["chirp-test", "--measured", "ms3.csv"], d, "--time-unit ms")
    r = as_json(["prbs-test", "--measured", "ms3.csv", "--time-unit", "ms", "--order", "10", "--no-report"], d)
    assert r["reading"][0]["processing"][0].startswith("time_unit ms")
    # closed-loop step records: tune-feedforward and cross-coupling refuse the ms record too
    steps = d / "steps"
    steps.mkdir()
    n = 1500
    t = np.arange(n) * 1.0  # ms
    ref = np.full(n, 1e-4)
    write_csv(steps / "s.csv", {"time_s": t, "reference_m": ref, "position_m": ref, "voltage_V": np.full(n, 0.5),
                                "position_y_m": np.zeros(n)}, {"time_s": "%.0f"})
    refused(["tune-feedforward", "steps/s.csv"], d, "steps/s.csv", "--time-unit ms")
    refused(["cross-coupling", "steps/s.csv"], d, "steps/s.csv", "--time-unit ms")


def test_calibrate_data_reads_with_the_options(tmp_path):
    """calibrate --data: the folder's records in ms are refused with the hint; the reading options
    apply to every record of the folder (a reference_m mapping to the closed-loop ones only); they
    do not go with the virtual rig."""
    from nanocal.workflows.calibrate import theory_model
    from nanocal.workflows.rig import scan_record_folder

    n = 3000
    t_ms = np.arange(n) * 1.0
    d = tmp_path / "data"
    (d / "steps").mkdir(parents=True)
    for name in ("prbs.csv", "chirp.csv"):
        write_csv(d / name, {"ms": t_ms, "u": 0.01 * (np.arange(n) % 7), "y": 1e-7 * (np.arange(n) % 5)},
                  {"ms": "%.0f"})
    write_csv(d / "steps" / "step_1.csv", {"ms": t_ms[:1500], "r": np.full(1500, 1e-4), "y": np.full(1500, 1e-4),
                                           "u": np.full(1500, 0.5)}, {"ms": "%.0f"})
    mapping = "time_s=ms,voltage_V=u,position_m=y,reference_m=r"
    refused(["calibrate", "--data", "data", "--columns", mapping], tmp_path, "prbs.csv", "--time-unit ms")
    refused(["calibrate", "--time-unit", "ms"], tmp_path, "--data")
    recs = scan_record_folder(d).read(theory_model(), columns={"time_s": "ms", "voltage_V": "u", "position_m": "y",
                                                               "reference_m": "r"}, time_unit="ms")
    assert recs["prbs"].sample_rate_Hz == pytest.approx(1000.0) and recs["steps"][0].kind == "closed"
    assert recs["steps"][0].sample_rate_Hz == pytest.approx(1000.0)


# ---- one diagnose run, and a re-run with reading options ----------------------------------------


def test_diagnose_reads_a_short_ms_record_with_the_options(lab):
    d, cols, _clean = lab
    short = cols["time_s"] < 2.046
    write_csv(d / "short_ms.csv", {k: (v * 1e3 if k == "time_s" else v)[short] for k, v in cols.items()},
              {"time_s": "%.0f"})
    refused(["diagnose", "short_ms.csv"], d, "short_ms.csv", "--time-unit ms")
    r = as_json(["diagnose", "short_ms.csv", "--time-unit", "ms", "--detrend", "offset", "--max-effects", "1"], d)
    steps = r["reading"][0]["processing"]
    assert steps[0].startswith("time_unit ms") and steps[1].startswith("detrend offset")
    html = (Path(r["report"]) / "report.html").read_text("utf-8")
    assert "time_unit ms" in html and "detrend offset" in html


def test_a_run_with_reading_options_is_rerun_identically(lab):
    d, cols, _clean = lab
    write_csv(d / "rr.csv", {"t": cols["time_s"] * 1e3, "u": cols["voltage_V"], "y": cols["position_m"] + 1e-4},
              {"t": "%.0f"})
    text = (d / "rr.csv").read_text()
    (d / "rr.csv").write_text("# from the lab's logger\n" + text.replace(",", ";"))
    r = as_json(["identify", "rr.csv", "--columns", "time_s=t,voltage_V=u,position_m=y", "--time-unit", "ms",
                 "--window", "0.5:", "--detrend", "offset", "--comment", "#", "--sep", ";"], d)
    run_json = Path(r["report"]) / "run.json"
    assert json.loads(run_json.read_text())["call"]["arguments"]["reading"] == {
        "columns": "time_s=t,voltage_V=u,position_m=y", "time_unit": "ms", "window": "0.5:", "detrend": "offset",
        "resample": False, "comment": "#", "skip_rows": 0, "sep": ";", "decimal": ".", "position_unit": None,
        "voltage_unit": None}
    again = as_json(["rerun", str(run_json)], d)
    assert again["identical"] is True, again["differences"]


# ---- conventions: --version, help summaries, metavars, --direction -------------------------------


def test_version(tmp_path):
    from nanocal import __version__

    p = nanocal(["--version"], tmp_path, rc=0)
    assert p.stdout == f"nanocal {__version__}\n"


def test_help_summaries_are_whole_and_metavars_plain(tmp_path):
    p = nanocal(["--help"], tmp_path, rc=0)
    body = p.stdout.split("Commands:")[1]
    summaries = re.split(r"\n  (?=[a-z])", "\n" + body.strip("\n"))
    assert len([s for s in summaries if s.strip()]) >= 14
    for s in summaries:
        text = " ".join(s.split())
        if not text:
            continue
        assert text.count("(") == text.count(")"), text  # never cut inside a parenthesis
        assert not text.endswith("...") and not text.endswith("(eq."), text
    assert "eq. 3.14" in body and "eq. 5.3" in body  # the citations stay readable
    for cmd in ("range", "simulate", "check", "step", "tune-pid", "tune-feedforward", "cross-coupling", "chirp-test",
                "prbs-test", "identify", "diagnose", "compare", "calibrate", "bench", "rerun", "new-model"):
        h = nanocal([cmd, "--help"], tmp_path, rc=0).stdout
        assert not re.search(r"<(list\[|\w+ range>|int>|float>|str>|path>|file>)", h), (cmd, h)
    assert "FILE..." in nanocal(["diagnose", "--help"], tmp_path).stdout


@pytest.mark.parametrize("cmd", [["simulate", "--out", "x.csv"], ["chirp-test"]], ids=["simulate", "chirp-test"])
def test_direction_is_a_choice(tmp_path, cmd):
    refused([*cmd, "--direction", "sideways"], tmp_path, "--direction")
    assert "<up|down>" in nanocal([cmd[0], "--help"], tmp_path).stdout
