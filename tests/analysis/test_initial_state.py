"""A record that does not start at rest (issue 15, item 3): its initial state is estimated (as MATLAB's
compare does) when a test says it is not at rest; a record that starts at rest keeps today's numbers.

The truth is the simulator's own state at the cut (simulate_open_loop's true_position_m and
velocity_mps), and the free response is checked against scipy.signal.dlsim, code nanocal does not own.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as sg

from nanocal.analysis import diagnose as dg
from nanocal.analysis.identify import fit_physical, free_response, identify, simulate_tf
from nanocal.analysis.metrics import fit_percent, rest_test
from nanocal.model import default_model
from nanocal.records import record_from_arrays
from nanocal.signals import chirp, prbs
from nanocal.sim.plant import simulate_open_loop

FS = 1000.0
CUT = 3000  # samples: the chirp is cut at 3 s, where it drives the stage at about 30 Hz


def _record(v, pos, name):
    t = np.arange(v.size) / FS
    return record_from_arrays({"time_s": t, "voltage_V": v, "position_m": pos}, kind="open", source=name)


@pytest.fixture(scope="module")
def rig():
    """The default stage: a PRBS working record, a 1 -> 60 Hz chirp validation record from rest, and that
    chirp cut at 3 s with the simulator's true state there."""
    model = default_model()
    work = simulate_open_loop(model, prbs(10, 0.002, 0.05, FS, periods=4, seed=2).signal, seed=3)
    u_v = chirp(1.0, 60.0, 59.0 / 6.0, 0.02, FS).signal
    val = simulate_open_loop(model, u_v, seed=1)
    return {
        "model": model,
        "work": _record(work.voltage_V, work.position_m, "work"),
        "val": _record(val.voltage_V, val.position_m, "val"),
        "cut": _record(val.voltage_V[CUT:], val.position_m[CUT:], "cut"),
        "true_state": (float(val.true_position_m[CUT]), float(val.velocity_mps[CUT])),
    }


@pytest.mark.parametrize("intersample", ["zoh", "foh"])
def test_free_response_is_dlsim_from_x0(intersample):
    # the free response depends on Phi only: scipy's discretisation of the same A, from x0, no input
    a1, a0 = 2 * 0.03 * 2 * np.pi * 42, (2 * np.pi * 42) ** 2
    O = free_response(a1, a0, FS, 800, intersample)
    A = np.array([[0.0, 1.0], [-a0, -a1]])
    d = sg.cont2discrete((A, np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]), np.zeros((1, 1))), 1 / FS)
    for j, x0 in enumerate(([1.0, 0.0], [0.0, 1.0])):
        _, yd, _ = sg.dlsim((*d[:4], 1 / FS), np.zeros(800), x0=x0)
        scale = np.max(np.abs(yd))
        assert np.max(np.abs(O[:, j] - yd[:, 0])) < 1e-10 * scale


def test_exact_free_response_gives_the_exact_state():
    # a linear model's output from (x0, v0) is forced + O x0: least squares recovers the state exactly
    a1, a0, b0 = 20.0, 7.0e4, 17.0
    rng = np.random.default_rng(0)
    u = rng.normal(0, 0.05, 3000)
    O = free_response(a1, a0, FS, u.size)
    x0 = np.array([3e-5, -2e-3])
    y = simulate_tf(b0, a1, a0, u, FS) + O @ x0
    t = rest_test(y - simulate_tf(b0, a1, a0, u, FS), O, max_lag=100)
    assert t.estimated
    np.testing.assert_allclose(t.coefficients, x0, rtol=1e-9)


def test_validation_cut_mid_motion_is_simulated_from_its_true_state(rig):
    full = identify(rig["work"], rig["model"], rig["val"])
    res = identify(rig["work"], rig["model"], rig["cut"])
    st = res.initial_state["validation"]
    assert st["state"] == "estimated" and st["p_value"] < st["level"]
    x_true, v_true = rig["true_state"]
    assert st["position_m"] == pytest.approx(x_true, rel=0.02)
    assert st["velocity_mps"] == pytest.approx(v_true, rel=0.05)
    # from rest the cut record fits clearly worse than the whole chirp; from its state as well as it
    fit = res.fit
    y = rig["cut"].position_m
    from_rest = fit_percent(y, simulate_tf(fit.b0, fit.a1, fit.a0, rig["cut"].voltage_V, FS) + fit.offset)
    assert from_rest < full.validation_fit_percent - 2.0
    assert res.validation_fit_percent > full.validation_fit_percent - 0.5
    assert "validation_state" in res.warnings_by_topic
    assert res.to_dict()["initial_state"]["validation"]["state"] == "estimated"


def test_record_at_rest_keeps_todays_numbers(rig):
    res = identify(rig["work"], rig["model"], rig["val"])
    assert res.initial_state["working"]["state"] == "rest"
    assert res.initial_state["validation"]["state"] == "rest"
    assert res.initial_state["validation"]["position_m"] == 0.0
    # the same numbers as the fit from rest (nothing estimated)
    w = rig["work"]
    phys = fit_physical(w.voltage_V, w.position_m, FS, rig["model"].linear.gain_N_per_V, source="work")
    assert res.fit.b0 == phys.tf.b0 and res.fit.a1 == phys.tf.a1 and res.fit.a0 == phys.tf.a0
    assert res.fit.initial_state is None
    v = rig["val"]
    plain = fit_percent(v.position_m, simulate_tf(res.fit.b0, res.fit.a1, res.fit.a0, v.voltage_V, FS))
    assert abs(res.validation_fit_percent - plain) < 1e-12
    assert not res.warnings_by_topic.get("validation_state")


def test_working_record_cut_mid_motion_is_fitted_with_its_state(rig):
    whole = identify(rig["work"], rig["model"])
    w = rig["work"]
    k = 2000
    cut = _record(w.voltage_V[k:], w.position_m[k:], "work-cut")
    res = identify(cut, rig["model"])
    st = res.initial_state["working"]
    assert st["state"] == "estimated"
    assert res.fit.initial_state is not None
    assert res.physical.mass_kg == pytest.approx(whole.physical.mass_kg, rel=0.01)
    assert res.physical.stiffness_N_per_m == pytest.approx(whole.physical.stiffness_N_per_m, rel=0.01)
    assert res.fit.fit_percent > whole.fit.fit_percent - 0.5
    assert "start" not in res.warnings_by_topic and "initial_state" in res.warnings_by_topic


def test_diagnosis_fit_of_a_cut_record_uses_its_state(rig):
    # the nonlinear model (the default law spring) simulated from an estimated state: the model's own
    # noiseless output cut mid-motion fits almost exactly; from rest it does not
    model = rig["model"]
    sim = simulate_open_loop(model, chirp(1.0, 60.0, 59.0 / 6.0, 0.02, FS).signal, ideal=True)
    whole = _record(sim.voltage_V, sim.position_m, "whole")
    cut = _record(sim.voltage_V[CUT:], sim.position_m[CUT:], "cut")
    assert dg.model_fit_percent(model, [whole]) > 99.999  # at rest: simulated from rest as before
    seg = dg.segments_from_records([cut])[0]
    from nanocal.analysis.diagnose.data import _StartState

    st = _StartState(model, seg, "zoh")
    assert st.test.estimated
    yhat, state = st.simulate(model, seg, "zoh", None)
    assert state[0] == pytest.approx(sim.true_position_m[CUT], rel=1e-3)
    assert state[1] == pytest.approx(sim.velocity_mps[CUT], rel=1e-3)
    assert fit_percent(seg.y, yhat) > 99.99
    assert fit_percent(seg.y, dg.simulate(model, seg)) < 99.0
    assert dg.model_fit_percent(model, [cut]) > 99.99
