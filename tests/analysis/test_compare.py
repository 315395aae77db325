"""nanocal.compare (MATLAB's compare) against independent numbers: python-control's exact
discretisation of a linear model, scipy's ODE solver for a Duffing model, the fit identify reports on
its own working record, and the fit diagnose uses for a record that does not start at rest."""

from __future__ import annotations

import math

import numpy as np
import pytest

import nanocal
from nanocal.model import Effect
from tests.analysis.test_devset import fit_percent, unpack


def _generic_model(m=2.0e-4, c=8e-3, k=36.0, gain=1.0):
    """A Silverbox-like system in its own units (the default model's kf kd replaced by ``gain``)."""
    base = nanocal.default_model()
    lin = base.linear
    return base.replace(spring="linear").with_linear(
        mass_kg=m, damping_Ns_per_m=c, stiffness_N_per_m=k,
        force_constant_N_per_A=gain / lin.amplifier_gain_A_per_V).with_rig(sample_rate_Hz=610.35)


def _record(u, y, fs, generic=True, **extra):
    t = np.arange(u.size) / fs
    return nanocal.record_from_arrays({"time_s": t, "voltage_V": u, "position_m": y, **extra},
                                      kind="closed" if "reference_m" in extra else "open", generic=generic)


def test_linear_model_against_python_control_zoh_and_foh():
    import control

    fs = 610.35
    model = _generic_model()
    rng = np.random.default_rng(3)
    u = np.convolve(rng.normal(0, 0.05, 6000), np.ones(4) / 4, mode="same")
    u[:8] = 0.0  # at rest at the start: python-control's FOH state is the hold's, not the plant's, where u != 0
    lin = model.linear
    sys = control.tf([lin.gain_N_per_V / lin.mass_kg], [1, lin.damping_Ns_per_m / lin.mass_kg,
                                                         lin.stiffness_N_per_m / lin.mass_kg])
    for method in ("zoh", "foh"):
        d = control.sample_system(sys, 1 / fs, method=method)
        y_ref = control.forced_response(d, U=u).outputs
        noise = rng.normal(0, 1e-4, u.size)
        res = nanocal.compare(_record(u, y_ref + noise, fs), model, generic=True, intersample=method)
        sim = res.records[0].simulated
        assert np.max(np.abs(sim - y_ref)) < 1e-9 * np.max(np.abs(y_ref)), method
        assert res.fit_percent == pytest.approx(fit_percent(y_ref + noise, y_ref), abs=1e-6)
        assert res.rms_error == pytest.approx(math.sqrt(np.mean(noise**2)), rel=1e-5)
        assert res.records[0].max_abs_error == pytest.approx(np.max(np.abs(noise)), rel=1e-4)


def test_duffing_model_against_solve_ivp_with_a_ramped_input():
    from scipy.integrate import solve_ivp

    fs = 610.35
    k3 = 130.0
    model = _generic_model().with_effects([Effect("cubic_stiffness", {"cubic_coefficient": k3})])
    lin = model.linear
    rng = np.random.default_rng(4)
    u = np.convolve(rng.normal(0, 2.0, 2400), np.ones(6) / 6, mode="same")
    t = np.arange(u.size) / fs

    def rhs(tt, s):
        f = lin.gain_N_per_V * np.interp(tt, t, u)
        return [s[1], (f - lin.damping_Ns_per_m * s[1] - lin.stiffness_N_per_m * s[0] - k3 * s[0] ** 3) / lin.mass_kg]

    sol = solve_ivp(rhs, (0, t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-10, atol=1e-13, max_step=0.25 / fs)
    y_ref = sol.y[0]
    assert np.max(np.abs(y_ref)) > 0.05  # the cubic term matters: k3 x^2 / k above 1 %
    res = nanocal.compare(_record(u, y_ref, fs), model, generic=True, intersample="foh")
    assert np.max(np.abs(res.records[0].simulated - y_ref)) < 1e-5 * np.max(np.abs(y_ref))
    assert res.fit_percent > 99.99
    # the same model without the cubic term is visibly worse on the same record
    lin_only = nanocal.compare(_record(u, y_ref, fs), model.with_effects([]), generic=True, intersample="foh")
    assert lin_only.fit_percent < res.fit_percent - 1.0


def test_together_is_the_concatenation_and_several_models_keep_their_order():
    fs = 610.35
    m1, m2 = _generic_model(), _generic_model(k=40.0)
    rng = np.random.default_rng(5)
    recs, ys = [], []
    for n in (1500, 2500):
        u = np.convolve(rng.normal(0, 0.05, n), np.ones(4) / 4, mode="same")
        y = nanocal.simulate(m1, u, sample_rate_Hz=fs, generic=True).position_m + rng.normal(0, 2e-4, n)
        recs.append(_record(u, y, fs))
        ys.append(y)
    res = nanocal.compare(recs, [m1, m2], generic=True, names=["one", "two"])
    assert [m.name for m in res.models] == ["one", "two"]
    first = res.models[0]
    y_all = np.concatenate(ys)
    yhat_all = np.concatenate([r.simulated for r in first.records])
    assert first.fit_percent == pytest.approx(fit_percent(y_all, yhat_all), abs=1e-9)
    assert first.rms_error == pytest.approx(math.sqrt(np.mean((y_all - yhat_all) ** 2)), rel=1e-12)
    assert res.models[1].fit_percent < first.fit_percent  # the wrong stiffness follows worse
    for name in ("fit_percent", "rms_error", "records"):  # one model's scores are not the comparison's
        with pytest.raises(AttributeError, match=rf"holds 2 models: each model's {name} is \.models\[i\]"):
            getattr(res, name)
    d = res.to_dict()
    assert set(d) >= {"fit_percent", "rms_error", "records", "model"}
    assert d["model"] == "one" and [r["samples"] for r in d["records"]] == [1500, 2500]
    assert [f.name for f in res.figures()] == ["compare_time", "compare_residual", "compare_spectrum", "compare_fits"]


def test_closed_loop_record_is_driven_by_its_measured_voltage():
    """A closed-loop step of the simulated rig (the controller's own record): the model, driven with
    the voltage the loop applied (ideal instruments), follows the encoder to within its noise."""
    model = nanocal.default_model()
    from nanocal.workflows.rig import step_test

    res = step_test(model, 1e-4, duration_s=0.8, seed=3)
    rec = nanocal.record_from_arrays(res.result.to_columns(), kind="closed")
    cmp = nanocal.compare(rec, model)
    assert cmp.fit_percent > 99.0
    assert cmp.rms_error < 1e-7  # of the order of the amplifier noise's effect (tens of nm)


def test_a_record_the_model_cannot_follow_is_refused_not_scored():
    fs = 610.35
    model = _generic_model()
    u = np.random.default_rng(6).normal(0, 0.05, 3000)
    y = nanocal.simulate(model, u, sample_rate_Hz=fs, generic=True).position_m
    with pytest.raises(nanocal.InputError, match="does not match the record"):
        nanocal.compare(_record(u, y * 1e6, fs), model, generic=True)  # positions in µV read as V
    with pytest.raises(nanocal.InputError, match="initial_state must be one of"):
        nanocal.compare(_record(u, y, fs), model, generic=True, initial_state="guess")
    with pytest.raises(TypeError, match=r"StageModel \(nanocal.load_model\(path\), nanocal.default_model\(\)\) or the path"):
        nanocal.compare(_record(u, y, fs), 42)
    # a 42 Hz stage cannot be simulated at 1 Hz (a record whose time column was in ms)
    rig = nanocal.default_model()
    with pytest.raises(nanocal.InputError, match="cannot be simulated at the record's 1 Hz"):
        nanocal.compare(_record(u[:100] * 0.01, y[:100] * 1e-3, 1.0), rig)


def test_fit_equals_identify_on_its_working_record_and_diagnose_from_an_estimated_state(tmp_path):
    """On records of the independent truth simulator: compare's fit is identify's working fit (from rest)
    and, on a record cut mid-motion, the fit diagnose reports from its estimated initial state."""
    rec = nanocal.read_record(unpack("cubic_stiffness/identify.csv.gz", tmp_path))
    fit = nanocal.identify(rec)
    assert nanocal.compare(rec, fit.model).fit_percent == pytest.approx(fit.fit_percent["working"], abs=1e-6)
    none = unpack("none/identify.csv.gz", tmp_path)
    cut = nanocal.read_record(none, window=(3.0123, None))
    fit_cut = nanocal.identify(cut)
    assert fit_cut.initial_state["working"]["state"] == "estimated"
    est = nanocal.compare(cut, fit_cut.model, initial_state="estimate")
    assert est.fit_percent == pytest.approx(fit_cut.fit_percent["working"], abs=1e-6)
    assert est.records[0].initial_state["state"] == "estimated"
    zero = nanocal.compare(cut, fit_cut.model)
    assert zero.fit_percent < est.fit_percent and zero.records[0].initial_state is None
    meas = nanocal.read_record(unpack("none/measured.csv.gz", tmp_path), window=(10.0005, 25.0))
    dg = nanocal.diagnose([meas], nanocal.identify(nanocal.read_record(none)).model)
    assert dg.to_dict()["records"][0]["initial_state"]["state"] == "estimated"
    dcmp = nanocal.compare(meas, dg.model, initial_state="estimate")
    assert dcmp.fit_percent == pytest.approx(dg.fit_percent["after"], abs=1e-6)
