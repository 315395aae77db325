"""chirp-test and prbs-test (nanocal.commands.chirp_test and prbs_test): resonances on the simulated
rig, warnings, export for Simulink (Appendix B), analysis of measured records, the JSON of the CONTRACT.

Every test runs in its own tmp folder (monkeypatch.chdir), so simulated records and reports land there.
"""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.io

from nanocal.cli import render
from nanocal.commands import chirp_test, prbs_test
from nanocal import signals
from nanocal.errors import InputError
from nanocal.model import Effect, default_model
from nanocal.fileio import to_jsonable

RES107 = Effect("resonance", {"frequency_hz": 107.0, "damping_ratio": 0.02, "weight": 0.05})
FAST = dict(f0=1.0, f1=200.0, rate=10.0, direction="up")  # a 20 s sweep
CONTRACT_KEYS = {"data_file", "resonances_hz", "frf_file"}


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def model107(tmp_path):
    path = tmp_path / "model107.toml"
    default_model().with_effects([RES107]).save(path)
    return path


def chirp(tmp, name, **kw):
    args = dict(measured=None, closed_loop=False, amplitude=None, out=None, export_only=None, generic=False,
                mat_columns=None, model_file=None, seed=0, report_dir=tmp / name, argv=["nanocal", "chirp-test"])
    args.update(FAST)
    args.update(kw)
    return chirp_test.run(**args)


def prbs(tmp, name, **kw):
    args = dict(measured=None, order=10, bit_period=0.002, amplitude=0.1, periods=4, out=None, export_only=None,
                generic=False, mat_columns=None, model_file=None, seed=0, report_dir=tmp / name,
                argv=["nanocal", "prbs-test"])
    args.update(kw)
    return prbs_test.run(**args)


def near(values, target, tol):
    return [v for v in values if abs(v - target) <= tol]


def check_contract(r, loop):
    assert CONTRACT_KEYS <= set(r)
    assert r["loop"] == loop
    assert isinstance(r["warnings"], list)
    hz = r["resonances_hz"]
    assert all(isinstance(v, float) for v in hz) and hz == sorted(hz)
    assert [q["frequency_Hz"] for q in r["resonances"]] == hz
    for q in r["resonances"]:
        assert {"frequency_Hz", "peak_gain", "damping_ratio"} <= set(q)
    json.dumps(to_jsonable(r), allow_nan=False)  # what --json prints
    run = json.loads((Path(r["report"]) / "run.json").read_text())
    assert run["complete"] and run["results"]["resonances_hz"] == hz


# ---- resonances --------------------------------------------------------------------------------------


@pytest.mark.parametrize("closed", [False, True], ids=["open", "closed"])
def test_chirp_finds_the_107_hz_mode_and_the_main_mode(here, model107, closed):
    r = chirp(here, "rep", closed_loop=closed, model_file=model107)
    check_contract(r, "closed" if closed else "open")
    hz = r["resonances_hz"]
    assert len(near(hz, 107.0, 2.0)) == 1, hz
    assert len(near(hz, 42.0, 1.5)) == 1, hz
    assert len(hz) == 2, hz  # nothing spurious
    mode = r["resonances"][hz.index(near(hz, 107.0, 2.0)[0])]
    assert 0.01 < mode["damping_ratio"] < 0.04  # the effect's 0.02
    if closed:  # the closed loop's own peaks too, the main one shifted by the controller
        assert near(r["closed_loop_resonances_hz"], 107.0, 2.0)
        df = pd.read_csv(r["plant_frf_file"])
        assert list(df.columns) == ["frequency_Hz", "magnitude_m_per_V", "phase_deg", "coherence"]


@pytest.mark.parametrize("closed", [False, True], ids=["open", "closed"])
def test_chirp_without_the_effect_lists_only_the_main_mode(here, closed):
    r = chirp(here, "rep", closed_loop=closed, amplitude=(3e-6 if closed else 0.02))
    assert len(r["resonances_hz"]) == 1, r["resonances_hz"]
    assert abs(r["resonances_hz"][0] - 42.0) < 1.0
    assert 0.01 < r["resonances"][0]["damping_ratio"] < 0.05


def test_prbs_finds_the_modes_and_nothing_else(here, model107):
    r = prbs(here, "rep_with", model_file=model107)
    check_contract(r, "open")
    assert len(r["resonances_hz"]) == 2, r["resonances_hz"]
    assert near(r["resonances_hz"], 107.0, 2.0) and near(r["resonances_hz"], 42.0, 1.5)
    assert "periodic" in r["estimator"]
    r0 = prbs(here, "rep_without", amplitude=0.05)
    assert len(r0["resonances_hz"]) == 1 and abs(r0["resonances_hz"][0] - 42.0) < 1.0


def test_thesis_default_sweep_closed_loop(here, model107):
    """0 -> 300 Hz at 1 Hz/s, 3 µm (Fig. 6.3): a 300 s record written in the working directory."""
    r = chirp(here, "rep", closed_loop=True, model_file=model107, f0=0.0, f1=300.0, rate=1.0)
    check_contract(r, "closed")
    assert len(r["resonances_hz"]) == 2
    assert near(r["resonances_hz"], 107.0, 1.0) and near(r["resonances_hz"], 42.0, 1.0)
    assert r["amplitude_m"] == 3e-6 and r["frequency_resolution_Hz"] <= 0.2
    data_file = Path(r["data_file"])
    assert data_file.parent == Path(".") and data_file.name.startswith("chirp-") and data_file.exists()
    rec = pd.read_csv(data_file)
    assert list(rec.columns[:4]) == ["time_s", "reference_m", "position_m", "voltage_V"]
    assert len(rec) == 300_001
    frf = pd.read_csv(r["frf_file"])
    assert list(frf.columns) == ["frequency_Hz", "magnitude_m_per_m", "phase_deg", "coherence"]
    assert not [w for w in r["warnings"] if "encoder" in w]
    assert not [w for w in r["warnings"] if "0.3 fs" in w]  # 300 Hz = 0.3 fs exactly: no aliasing warning
    for png in ("time_response.png", "frf.png", "plant_frf.png"):
        assert (Path(r["report"]) / png).exists()


# ---- warnings and refusals ---------------------------------------------------------------------------


def test_encoder_warning_for_a_large_amplitude_not_for_a_small_one(here):
    big = chirp(here, "big", amplitude=0.2)
    small = chirp(here, "small", amplitude=0.01)
    assert [w for w in big["warnings"] if "encoder" in w and "peak speed" in w]
    assert big["encoder"]["position"]["max_peak_speed_mps"] > 0.135
    assert not [w for w in small["warnings"] if "encoder" in w]
    assert small["encoder"]["position"]["max_peak_speed_mps"] < 0.135


def test_encoder_check_uses_the_peak_speed_not_eq_6_1s_mean(here):
    # 100 µm at 300 Hz: mean speed 4 dx f = 0.12 m/s passes eq. 6.1, the peak 2 pi f dx = 0.19 m/s does not
    r = chirp(here, "rep", closed_loop=True, amplitude=1e-4, f0=0.0, f1=300.0, rate=1.0, export_only=here / "x.mat")
    ref = r["encoder"]["reference"]
    assert ref["max_mean_speed_mps_eq_6_1"] == pytest.approx(4 * 1e-4 * 300)
    assert ref["max_peak_speed_mps"] == pytest.approx(2 * math.pi * 300 * 1e-4)
    assert [w for w in r["warnings"] if "encoder" in w]
    ok = chirp(here, "rep2", closed_loop=True, amplitude=3e-6, f0=0.0, f1=300.0, rate=1.0, export_only=here / "y.mat")
    assert not [w for w in ok["warnings"] if "encoder" in w]


def test_f1_above_nyquist_is_refused_and_above_0_3_fs_warned(here):
    with pytest.raises(InputError, match="--f1"):
        chirp(here, "rep", f1=600.0)
    assert not (here / "rep").exists() and not list(here.glob("chirp-*"))
    r = chirp(here, "rep2", f1=400.0, export_only=here / "c.mat")
    assert [w for w in r["warnings"] if "0.3 fs" in w and "--f1" in w]


def test_existing_out_is_never_overwritten(here):
    out = here / "mine.csv"
    out.write_text("precious\n")
    with pytest.raises(InputError, match="already exists"):
        chirp(here, "rep", out=out)
    assert out.read_text() == "precious\n"


def test_measured_open_record_refused_as_closed_loop_and_for_prbs_closed(here):
    r = chirp(here, "rep", closed_loop=True, amplitude=3e-6, f1=60.0)
    with pytest.raises(InputError, match="closed-loop"):
        prbs(here, "p", measured=Path(r["data_file"]))
    o = chirp(here, "rep2", amplitude=0.01, f1=60.0)
    with pytest.raises(InputError, match="--closed-loop"):
        chirp(here, "rep3", measured=Path(o["data_file"]), closed_loop=True, f1=60.0)


# ---- export for the rig (Appendix B) ----------------------------------------------------------------


def load_x(path):
    X = scipy.io.loadmat(path, squeeze_me=False, struct_as_record=False)["X"][0, 0]
    return X.time, X.signals[0, 0].values


@pytest.mark.parametrize("closed", [False, True], ids=["open", "closed"])
def test_export_only_writes_mat_struct_and_csv_never_overwriting(here, closed):
    mat = here / "out" / "sweep.mat"
    amp = 3e-6 if closed else 0.05
    r = chirp(here, "rep", closed_loop=closed, amplitude=amp, export_only=mat)
    assert r["export_only"] is True and r["frf_file"] is None and r["resonances_hz"] == []
    assert r["mat_file"] == str(mat) and r["data_file"] == str(mat.with_suffix(".csv"))
    ch = signals.chirp(1.0, 200.0, 10.0, amp, 1000.0)
    t, v = load_x(mat)
    assert t.shape == (ch.signal.size, 1) and v.shape == (ch.signal.size, 1)
    np.testing.assert_array_equal(t[:, 0], ch.time_s)
    np.testing.assert_array_equal(v[:, 0], ch.signal)
    df = pd.read_csv(r["data_file"])
    col = "reference_m" if closed else "voltage_V"
    assert list(df.columns) == ["time_s", col]
    np.testing.assert_array_equal(df[col].to_numpy(), ch.signal)
    assert not list(here.glob("chirp-*")) and not list(here.glob("prbs-*"))  # nothing simulated
    before = mat.read_bytes()
    with pytest.raises(InputError, match="already exists"):
        chirp(here, "rep2", closed_loop=closed, amplitude=amp, export_only=mat)
    assert mat.read_bytes() == before
    mat.unlink()  # the CSV alone also blocks
    with pytest.raises(InputError, match="already exists"):
        chirp(here, "rep3", closed_loop=closed, amplitude=amp, export_only=mat)
    assert not mat.exists()


def test_prbs_export_only(here):
    r = prbs(here, "rep", export_only=here / "prbs.mat", seed=5)
    p = signals.prbs(10, 0.002, 0.1, 1000.0, periods=4, seed=5)
    t, v = load_x(here / "prbs.mat")
    np.testing.assert_array_equal(t[:, 0], p.time_s)
    np.testing.assert_array_equal(v[:, 0], p.signal)
    np.testing.assert_array_equal(pd.read_csv(r["data_file"])["voltage_V"].to_numpy(), p.signal)
    assert r["frf_file"] is None and r["resonances_hz"] == [] and r["export_only"] is True


# ---- measured records --------------------------------------------------------------------------------


def simulate_record(here, model107, out, **kw):
    from nanocal.commands.simulate import run as simulate_command

    args = dict(out=out, signal="chirp", duration=10.0, amplitude=0.05, f0=1.0, f1=200.0, rate=10.0,
                direction="up", frequency=10.0, order=10, bit_period=0.002, periods=None, levels=[0.0],
                dwell=1.0, ideal=False, intersample="zoh", model_file=model107, seed=3,
                report_dir=here / f"sim-{out.stem}", argv=["nanocal", "simulate"])
    args.update(kw)
    return simulate_command(**args)


def test_measured_chirp_from_nanocal_simulate_gives_the_same_resonances(here, model107):
    simulate_record(here, model107, here / "sim.csv")
    measured = chirp(here, "rep_m", measured=here / "sim.csv", model_file=model107, seed=3)
    simulated = chirp(here, "rep_s", model_file=model107, seed=3, amplitude=0.05)
    check_contract(measured, "open")
    assert measured["data_file"] == str(here / "sim.csv") and measured["simulated"] is False
    assert measured["amplitude_V"] == pytest.approx(0.05, rel=1e-2)  # read from the record
    assert measured["resonances_hz"] == pytest.approx(simulated["resonances_hz"], abs=1e-9)
    assert len(near(measured["resonances_hz"], 107.0, 2.0)) == 1
    run = json.loads((Path(measured["report"]) / "run.json").read_text())
    assert run["inputs"][0]["path"] == str(here / "sim.csv")


def test_measured_closed_loop_record_is_recognised_by_its_columns(here, model107):
    sim = chirp(here, "rep_s", closed_loop=True, model_file=model107)
    again = chirp(here, "rep_m", measured=Path(sim["data_file"]), model_file=model107)  # no --closed-loop
    assert again["loop"] == "closed"
    assert again["resonances_hz"] == pytest.approx(sim["resonances_hz"], abs=1e-9)


def test_measured_prbs_from_nanocal_simulate_gives_the_same_resonances(here, model107):
    simulate_record(here, model107, here / "p.csv", signal="prbs", periods=4, amplitude=0.1)
    measured = prbs(here, "rep_m", measured=here / "p.csv", model_file=model107, seed=3)
    simulated = prbs(here, "rep_s", model_file=model107, seed=3)
    check_contract(measured, "open")
    assert measured["resonances_hz"] == pytest.approx(simulated["resonances_hz"], abs=1e-9)
    assert len(measured["resonances_hz"]) == 2


# ---- renderers ---------------------------------------------------------------------------------------


def test_renderers_print_the_resonances(here, model107):
    from rich.console import Console

    r = chirp(here, "rep", closed_loop=True, model_file=model107)
    console = Console(record=True, width=200)
    render.render_chirp_test(console, r)
    text = console.export_text()
    assert "106." in text or "107." in text
    assert r["report"] in text
    e = prbs(here, "rep2", export_only=here / "e.mat")
    console = Console(record=True, width=200)
    render.render_prbs_test(console, e)
    assert "e.mat" in console.export_text()
