"""Identification (section 6.3): output-error fit of b0/(s^2 + a1 s + a0) on simulated records.

The records come from nanocal's plant simulator (an independent code path: it propagates the
stage's own state space, not the identifier's discretisation) with 10 nm of white measurement
noise and the encoder's 5 nm quantisation, or with the rig's amplifier noise.
"""

import json
import math

import numpy as np
import pytest

from nanocal import records as data
from nanocal.analysis import identify as idf
from nanocal.commands import identify as identify_command
from nanocal.errors import InputError
from nanocal.model import default_model, load
from nanocal.fileio import to_jsonable
from nanocal.signals import chirp, multisine, prbs
from nanocal.sim.plant import simulate_open_loop

FS = 1000.0
GAIN = 35.14  # kf kd of the thesis rig [N/V]
THESIS = dict(mass_kg=2.4746, damping_Ns_per_m=75.35, stiffness_N_per_m=138457.0)  # eq. 6.4
OTHER = dict(mass_kg=0.9, damping_Ns_per_m=15.0, stiffness_N_per_m=60000.0)


def plant(**lin):
    return default_model().replace(spring="linear").with_linear(**lin)


def tf_truth(lin, gain=GAIN):
    m = lin["mass_kg"]
    return np.array([gain / m, lin["damping_Ns_per_m"] / m, lin["stiffness_N_per_m"] / m])


def prbs_u(seed=1, amplitude=0.02, periods=5):
    return prbs(10, 0.002, amplitude, FS, periods=periods, seed=seed).signal


def measured(model, u, seed, noise_m=10e-9, intersample="zoh"):
    """Ideal plant + white measurement noise, read by the 5 nm encoder."""
    sim = simulate_open_loop(model, u, ideal=True, intersample=intersample)
    rng = np.random.default_rng(seed)
    res = model.rig.encoder_resolution_m
    y = np.round((sim.position_m + noise_m * rng.standard_normal(u.size)) / res) * res
    return sim.voltage_V, y


def write_open(path, u, y, fs=FS):
    data.write_record(path, {"time_s": np.arange(u.size) / fs, "voltage_V": u, "position_m": y})
    return path


# ---- the exact simulation ------------------------------------------------------------------


@pytest.mark.parametrize("intersample", ["zoh", "foh"])
def test_simulate_tf_matches_the_plant_simulator(intersample):
    m = plant(**OTHER)
    u = multisine(1, 150, 4, 0.05, FS, seed=4).signal if intersample == "foh" else prbs_u(periods=1)
    sim = simulate_open_loop(m, u, ideal=True, intersample=intersample)
    b0, a1, a0 = tf_truth(OTHER)
    y = idf.simulate_tf(b0, a1, a0, u, FS, intersample)
    assert y[0] == 0.0
    np.testing.assert_allclose(y, sim.position_m, rtol=0, atol=1e-12 * np.max(np.abs(sim.position_m)))


def test_fit_percent_is_matlab_compare():
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert idf.fit_percent(y, y) == 100.0
    assert idf.fit_percent(y, np.full(4, y.mean())) == pytest.approx(0.0)
    assert idf.fit_percent(y, y + 0.1) == pytest.approx(100 * (1 - 0.2 / math.sqrt(5)))


# ---- accuracy --------------------------------------------------------------------------------


@pytest.mark.parametrize("lin", [THESIS, OTHER], ids=["thesis-eq6.4", "other-plant"])
def test_prbs_identifies_the_plant_within_1_percent_and_3_sigma(lin):
    model = plant(**lin)
    u, y = measured(model, prbs_u(seed=2), seed=11)
    fit = idf.fit_physical(u, y, FS, GAIN)
    tf = fit.tf
    est = np.array([tf.b0, tf.a1, tf.a0])
    truth = tf_truth(lin)
    std = np.array([tf.std[k] for k in ("b0", "a1", "a0")])
    np.testing.assert_allclose(est, truth, rtol=0.01)
    assert np.all(np.abs(est - truth) <= 3 * std), (est - truth) / std
    phys = np.array([fit.mass_kg, fit.damping_Ns_per_m, fit.stiffness_N_per_m])
    ptruth = np.array([lin["mass_kg"], lin["damping_Ns_per_m"], lin["stiffness_N_per_m"]])
    pstd = np.array(list(fit.std.values()))
    np.testing.assert_allclose(phys, ptruth, rtol=0.01)
    assert np.all(np.abs(phys - ptruth) <= 3 * pstd), (phys - ptruth) / pstd
    assert tf.converged and tf.fit_percent > 95
    # validation on a separate chirp record (another noise realisation)
    uv, yv = measured(model, chirp(1, 120, 12, 0.02, FS).signal, seed=12)
    assert idf.fit_percent(yv, idf.simulate_tf(tf.b0, tf.a1, tf.a0, uv, FS)) >= 95
    # white measurement noise: the residuals pass MATLAB's whiteness/independence checks overall
    ra = idf.residual_analysis(u, tf.residuals)
    assert ra["ljung_box_p"] > 1e-3 and ra["cross_p"] > 1e-3


def test_rig_amplifier_noise_is_coloured_and_the_coloured_uncertainty_covers_it():
    # the rig's input-referred amplifier noise (~10 nm at the encoder) plus DAC and 5 nm encoder
    model = plant(**THESIS)
    sim0 = simulate_open_loop(model, np.zeros(20000), seed=5)
    assert 5e-9 < np.std(sim0.true_position_m[2000:]) < 20e-9
    sim = simulate_open_loop(model, prbs_u(seed=3), seed=21)
    tf = idf.fit_second_order(sim.voltage_V, sim.position_m, FS)
    est = np.array([tf.b0, tf.a1, tf.a0])
    truth = tf_truth(THESIS)
    np.testing.assert_allclose(est, truth, rtol=0.01)
    white = np.array(list(tf.std.values()))
    col = np.array(list(tf.std_coloured.values()))
    assert np.all(np.abs(est - truth) <= 3 * col)
    assert np.all(col > 2 * white)  # noise filtered by the resonance: sigma^2 (J^T J)^-1 is optimistic
    assert not idf.residual_analysis(sim.voltage_V, tf.residuals)["passed"]


def test_keep_stiffness_estimates_mass_and_damping_with_k_fixed():
    model = plant(**OTHER)
    u, y = measured(model, prbs_u(seed=4), seed=13)
    fit = idf.fit_physical(u, y, FS, GAIN, stiffness_N_per_m=OTHER["stiffness_N_per_m"])
    assert fit.stiffness_fixed and fit.stiffness_N_per_m == OTHER["stiffness_N_per_m"]
    assert fit.std["stiffness_N_per_m"] == 0.0
    for key in ("mass_kg", "damping_Ns_per_m"):
        assert fit.__getattribute__(key) == pytest.approx(OTHER[key], rel=0.01)
        assert abs(getattr(fit, key) - OTHER[key]) <= 3 * fit.std[key]
    assert fit.tf.a0 == pytest.approx(OTHER["stiffness_N_per_m"] / fit.mass_kg, rel=1e-12)
    # the TF form with a0 fixed (keep_stiffness_a0) gives the same model here
    a0 = OTHER["stiffness_N_per_m"] / OTHER["mass_kg"]
    f2 = idf.fit_second_order(u, y, FS, keep_stiffness_a0=a0)
    assert f2.a0 == a0 and f2.std["a0"] == 0.0
    assert f2.b0 == pytest.approx(GAIN / OTHER["mass_kg"], rel=0.01)


def test_offset_is_estimated_when_asked():
    model = plant(**THESIS)
    u, y = measured(model, prbs_u(seed=5), seed=14)
    f = idf.fit_second_order(u, y + 3e-6, FS, offset=True)
    assert f.offset == pytest.approx(3e-6, abs=3 * f.offset_std + 1e-9)
    np.testing.assert_allclose([f.b0, f.a1, f.a0], tf_truth(THESIS), rtol=0.01)


def test_generic_record_in_volts_at_610_hz(tmp_path):
    # 2e4 / (s^2 + 40 s + 1.6e5), input +-1 V, output in volts of order 0.1, 610 Hz sampling
    fs = 610.0
    bench = (default_model().replace(spring="linear").with_rig(sample_rate_Hz=fs)
             .with_linear(mass_kg=1.0, damping_Ns_per_m=40.0, stiffness_N_per_m=1.6e5,
                          force_constant_N_per_A=2e4, amplifier_gain_A_per_V=1.0))
    u = prbs(10, 1 / fs, 1.0, fs, periods=4, seed=3).signal
    y = simulate_open_loop(bench, u, ideal=True).position_m
    y = y + 2e-3 * np.random.default_rng(7).standard_normal(y.size)
    assert 0.05 < np.std(y) < 1.0
    path = write_open(tmp_path / "bench.csv", u, y, fs)
    with pytest.raises(InputError, match="bench.csv"):  # not a rig record: refused without --generic
        data.read_record(path, "open")
    rec = data.read_record(path, "open", generic=True)
    assert rec.sample_rate_Hz == pytest.approx(fs)
    f = idf.fit_second_order(rec.voltage_V, rec.position_m, rec.sample_rate_Hz)
    est = np.array([f.b0, f.a1, f.a0])
    truth = np.array([2e4, 40.0, 1.6e5])
    np.testing.assert_allclose(est, truth, rtol=0.01)
    assert np.all(np.abs(est - truth) <= 3 * np.array(list(f.std.values())))
    r = identify_command.run(working=path, validation=None, keep_stiffness=False, out=None, intersample="zoh",
                             generic=True, mat_columns=None, model_file=None, report_dir=tmp_path / "rep",
                             argv=["nanocal", "identify"])
    assert r["transfer_function"]["num"][0] == pytest.approx(2e4, rel=0.01)
    assert r["physical"]["mass_kg"] == pytest.approx(GAIN / r["transfer_function"]["num"][0])
    assert "kf kd" in (tmp_path / "rep" / "report.html").read_text("utf-8")


def test_foh_record_needs_the_foh_model():
    model = plant(**THESIS)
    u = multisine(0.5, 120, 8, 0.05, FS, seed=6).signal
    y = simulate_open_loop(model, u, ideal=True, intersample="foh").position_m
    foh = idf.fit_second_order(u, y, FS, intersample="foh")
    zoh = idf.fit_second_order(u, y, FS, intersample="zoh")
    np.testing.assert_allclose([foh.b0, foh.a1, foh.a0], tf_truth(THESIS), rtol=1e-3)
    assert foh.fit_percent > 99.9
    assert zoh.fit_percent < foh.fit_percent - 2.0
    assert max(abs(zoh.b0 / tf_truth(THESIS)[0] - 1), abs(zoh.a1 / tf_truth(THESIS)[1] - 1)) > 3e-3


def test_records_that_do_not_excite_are_refused_naming_the_file(tmp_path):
    model = plant(**THESIS)
    n = 5000
    kw = dict(validation=None, keep_stiffness=False, out=None, intersample="zoh", generic=False, mat_columns=None,
              model_file=None, argv=["nanocal", "identify"])
    cases = {
        "zero.csv": (np.zeros(n), np.zeros(n), "zero throughout"),
        "constant.csv": (np.full(n, 0.02), simulate_open_loop(model, np.full(n, 0.02), ideal=True).position_m,
                         "constant"),
    }
    u, y = measured(model, prbs_u(seed=7), seed=15)
    cases["short.csv"] = (u[:80], y[:80], "periods")
    for i, (name, (uu, yy, what)) in enumerate(cases.items()):
        path = write_open(tmp_path / name, uu, yy)
        with pytest.raises(InputError, match=what) as exc:
            identify_command.run(working=path, report_dir=tmp_path / f"rep{i}", **kw)
        assert str(path) in str(exc.value)
    with pytest.raises(InputError, match="short.csv"):
        idf.fit_second_order(u[:80], y[:80], FS, source="short.csv")


def test_noise_only_output_is_refused(tmp_path):
    """A position unrelated to the input is bad input (issue 15, item 6), refused before any fit."""
    u = prbs_u(seed=8)
    y = 20e-9 * np.random.default_rng(3).standard_normal(u.size)
    with pytest.raises(InputError, match="noise.csv: position_m does not respond to voltage_V"):
        idf.fit_second_order(u, y, FS, source="noise.csv")
    path = write_open(tmp_path / "noise.csv", u, y)
    with pytest.raises(InputError, match="noise.csv"):
        identify_command.run(working=path, validation=None, keep_stiffness=False, out=None, intersample="zoh",
                             generic=False, mat_columns=None, model_file=None, report_dir=tmp_path / "rep",
                             argv=["nanocal", "identify"])


def test_residual_analysis_flags_coloured_residuals():
    rng = np.random.default_rng(0)
    u = rng.standard_normal(20000)
    white = rng.standard_normal(20000)
    r = idf.residual_analysis(u, white, max_lag=25)
    assert r["bound"] == pytest.approx(2.58 / math.sqrt(20000))
    assert r["lags"].tolist() == list(range(26)) and r["cross_lags"].tolist() == list(range(-25, 26))
    assert r["autocorrelation"][0] == pytest.approx(1.0)
    assert r["ljung_box_p"] > 1e-3
    coloured = np.convolve(white, np.ones(5) / 5, mode="same")
    rc = idf.residual_analysis(u, coloured)
    assert not rc["passed"] and rc["failed_autocorrelation_lags"][:4] == [1, 2, 3, 4]
    leaky = white + 0.2 * np.concatenate([np.zeros(3), u[:-3]])  # depends on the input 3 samples back
    rl = idf.residual_analysis(u, leaky)
    assert 3 in rl["failed_cross_correlation_lags"]


def test_residual_warning_only_when_the_residuals_follow_the_input():
    """Issue 25 item 4: coloured residuals alone are no warning (the rig's amplifier noise colours even a right
    model's error); residuals that follow the input are, in one short line pointing to diagnose."""
    from nanocal.analysis.identify.record import _residual_warning as residual_warning

    rng = np.random.default_rng(0)
    u = rng.standard_normal(20000)
    white = rng.standard_normal(20000)
    coloured = idf.residual_analysis(u, np.convolve(white, np.ones(5) / 5, mode="same"))
    assert not coloured["passed"] and residual_warning(coloured) is None
    leaky = idf.residual_analysis(u, white + 0.2 * np.concatenate([np.zeros(3), u[:-3]]))
    w = residual_warning(leaky)
    assert w is not None and "diagnose" in w and len(w) < 160 and "\n" not in w


def test_identify_of_the_shipped_example_warns_in_short_lines_and_tables_the_test(tmp_path):
    """`nanocal identify data/example-rig/prbs.csv`: no 600-character lag list on stderr; the residual test is a
    table in the report."""
    from tests.helpers import REPO, run_cli

    r = run_cli(["identify", REPO / "data" / "example-rig" / "prbs.csv", "--out", tmp_path / "m.toml",
                 "--report-dir", tmp_path / "rep", "--json"], check_rc=0)
    out = json.loads(r.stdout)
    assert all(len(w) < 200 for w in out["warnings"]), out["warnings"]
    assert "lags outside" not in r.stderr
    html = (tmp_path / "rep" / "report.html").read_text("utf-8")
    assert "Residual test" in html and "whiteness (Ljung-Box)" in html


# ---- the command -------------------------------------------------------------------------------


def test_identify_command_contract_keys_and_model_file(tmp_path):
    model = plant(**THESIS)
    model_file = model.save(tmp_path / "in.toml")
    u, y = measured(model, prbs_u(seed=9), seed=16)
    work = write_open(tmp_path / "work.csv", u, y)
    uv, yv = measured(model, chirp(1, 120, 12, 0.02, FS).signal, seed=17)
    val = write_open(tmp_path / "val.csv", uv, yv)
    r = identify_command.run(working=work, validation=val, keep_stiffness=False, out=None, intersample="zoh",
                             generic=False, mat_columns=None, model_file=model_file, report_dir=tmp_path / "rep",
                             argv=["nanocal", "identify", str(work)])
    json.dumps(to_jsonable(r), allow_nan=False)
    for key in ("transfer_function", "physical", "fit_percent", "uncertainty", "model_file", "report"):
        assert key in r
    assert set(r["transfer_function"]) == {"num", "den"}
    assert len(r["transfer_function"]["num"]) == 1 and r["transfer_function"]["den"][0] == 1.0
    assert set(r["physical"]) == {"mass_kg", "damping_Ns_per_m", "stiffness_N_per_m"}
    assert set(r["fit_percent"]) == {"working", "validation"}
    assert r["fit_percent"]["validation"] >= 95
    assert set(r["uncertainty"]) == {"b0", "a1", "a0", "mass_kg", "damping_Ns_per_m", "stiffness_N_per_m"}
    assert all(v > 0 for v in r["uncertainty"].values())
    for key, v in THESIS.items():
        assert r["physical"][key] == pytest.approx(v, rel=0.01)
    assert isinstance(r["residual_test"]["passed"], bool)
    assert r["intersample"] == "zoh" and r["sample_rate_Hz"] == pytest.approx(FS)
    _, a1, a0 = r["transfer_function"]["den"]
    assert r["natural_frequency_Hz"] == pytest.approx(math.sqrt(a0) / (2 * math.pi))
    assert r["damping_ratio"] == pytest.approx(a1 / (2 * math.sqrt(a0)))
    # the model file: linear part replaced, everything else kept; in the report folder by default
    mf = tmp_path / "rep" / "identified_model.toml"
    assert r["model_file"] == str(mf)
    new = load(mf)
    assert new.linear.mass_kg == r["physical"]["mass_kg"]
    assert new.linear.stiffness_N_per_m == r["physical"]["stiffness_N_per_m"]
    assert new.linear.force_constant_N_per_A == model.linear.force_constant_N_per_A
    assert (new.flexure, new.force_law, new.rig, new.controller, new.spring) == (
        model.flexure, model.force_law, model.rig, model.controller, model.spring)
    run = json.loads((tmp_path / "rep" / "run.json").read_text("utf-8"))
    assert {i["path"] for i in run["inputs"]} == {str(work), str(val), str(model_file)}
    for fig in ("working_fit.png", "validation_fit.png", "residuals.png", "bode.png"):
        assert (tmp_path / "rep" / fig).is_file()


def test_identify_command_keep_stiffness_and_out(tmp_path):
    model = plant(**OTHER)
    u, y = measured(model, prbs_u(seed=10), seed=18)
    work = write_open(tmp_path / "work.csv", u, y)
    model_file = model.save(tmp_path / "in.toml")
    out = tmp_path / "new.toml"
    kw = dict(working=work, validation=None, keep_stiffness=True, intersample="zoh", generic=False,
              mat_columns=None, model_file=model_file, argv=["nanocal", "identify"])
    r = identify_command.run(out=out, report_dir=tmp_path / "rep", **kw)
    assert r["model_file"] == str(out) and out.is_file()
    assert r["physical"]["stiffness_N_per_m"] == OTHER["stiffness_N_per_m"]
    assert r["uncertainty"]["stiffness_N_per_m"] == 0.0
    assert r["physical"]["mass_kg"] == pytest.approx(OTHER["mass_kg"], rel=0.01)
    assert r["fit_percent"]["validation"] is None
    assert load(out).linear.stiffness_N_per_m == OTHER["stiffness_N_per_m"]
    with pytest.raises(InputError, match="already exists"):
        identify_command.run(out=out, report_dir=tmp_path / "rep2", **kw)


def test_a_drive_without_spring_is_identified_with_k_zero():
    """An integrating plant (m x'' + c x' = G u, no spring), simulated here by scipy's exact ZOH
    discretisation with white noise on the position: identify (generic) returns k = 0 and m, c within 1 %;
    the same data with a spring added keep their spring."""
    from scipy.signal import cont2discrete, dlsim

    import nanocal
    from nanocal.records import record_from_arrays

    G, m, c, fs = 35.14, 87.85, 234.3, 1000.0
    rng = np.random.default_rng(4)
    u = np.repeat(rng.choice([-1.0, 1.0], 1500), 10) * 0.5
    t = np.arange(u.size) / fs
    for k in (0.0, 2.0e4):
        A = np.array([[0.0, 1.0], [-k / m, -c / m]])
        B = np.array([[0.0], [G / m]])
        Ad, Bd, Cd, Dd, _ = cont2discrete((A, B, np.array([[1.0, 0.0]]), np.zeros((1, 1))), 1 / fs, method="zoh")
        y = dlsim((Ad, Bd, Cd, Dd, 1 / fs), u)[1][:, 0] + rng.normal(0, 1e-6, u.size)
        rec = record_from_arrays({"time_s": t, "voltage_V": u, "position_m": y}, kind="open", generic=True)
        fit = nanocal.identify(rec, generic=True)
        phys = fit.to_dict()["physical"]
        assert phys["mass_kg"] == pytest.approx(m, rel=0.01) and phys["damping_Ns_per_m"] == pytest.approx(c, rel=0.01)
        if k == 0.0:
            assert phys["stiffness_N_per_m"] == 0.0 and fit.model.linear.stiffness_N_per_m == 0.0
            assert "no spring" in " ".join(fit.warnings)
            assert fit.fit_percent["working"] > 99.0
        else:
            assert phys["stiffness_N_per_m"] == pytest.approx(k, rel=0.02)


def test_a_closed_loop_step_record_is_refused_as_too_little_excitation(tmp_path):
    """Issue 25 item 9: `nanocal identify data/example-rig/steps/step_+1mm.csv` exits 2 with one line that says
    the record does not excite the stage enough and what would (a PRBS or a chirp), not exit 1 "the data do
    not determine a1"."""
    from tests.helpers import REPO, run_cli

    r = run_cli(["identify", REPO / "data" / "example-rig" / "steps" / "step_+1mm.csv", "--out", tmp_path / "m.toml",
                 "--no-report"])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "step_+1mm.csv" in lines[0] and "does not excite" in lines[0] and "PRBS" in lines[0]
    assert not (tmp_path / "m.toml").exists()


@pytest.mark.parametrize("slip", ["millivolts", "millimetres"])
def test_a_unit_slip_under_the_limits_is_refused_naming_the_unit(tmp_path, slip):
    """Issue 25 item 1: a record whose voltage is in mV (a 4.9 mV command read as volts through --columns
    voltage_V=voltage_mV) or whose position is in mm (a 6.7 um motion read as metres) stays within the rig's
    limits; `nanocal identify` refuses the 1000-fold mass and stiffness with exit 2, naming the likely unit and
    --unusual-stage, which accepts it."""
    import pandas as pd

    from tests.helpers import REPO, run_cli

    d = pd.read_csv(REPO / "data" / "example-rig" / "prbs.csv")
    if slip == "millivolts":
        s = 0.0049 / d["voltage_V"].abs().max()
        d["voltage_mV"], d["position_m"] = d["voltage_V"] * s * 1000, d["position_m"] * s
        d = d.drop(columns=["voltage_V"])
        extra = ["--columns", "voltage_V=voltage_mV"]
    else:
        s = 6.7e-6 / d["position_m"].abs().max()
        d["voltage_V"], d["position_m"] = d["voltage_V"] * s, d["position_m"] * s * 1000
        extra = []
    d.to_csv(tmp_path / "r.csv", index=False)
    r = run_cli(["identify", tmp_path / "r.csv", *extra, "--out", tmp_path / "m.toml", "--no-report"])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert slip in lines[0] and "--unusual-stage" in lines[0] and "r.csv" in lines[0]
    assert not (tmp_path / "m.toml").exists()
    run_cli(["identify", tmp_path / "r.csv", *extra, "--unusual-stage", "--out", tmp_path / "m.toml", "--no-report"],
            check_rc=0)
    assert (tmp_path / "m.toml").exists()
