"""The pieces the diagnosis's criterion rests on, each against an independent number (issue 13):
the sandwich covariance under an AR noise model against Monte Carlo, the simulator's Duffing spring
and Coulomb friction against scipy's solve_ivp, the exact coil current against the exact linear path,
and what the method says of records it cannot decide on."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import lfilter

from tests.helpers import run_cli
from nanocal.analysis import diagnose as D
from nanocal.records import record_from_arrays, write_record
from nanocal.model import Effect, default_model
from nanocal.sim.plant import simulate_open_loop


def test_sandwich_covariance_matches_the_spread_of_estimates_under_coloured_noise():
    """Least squares on a regression with AR(1) noise (pole 0.9): the sandwich standard deviation
    agrees with the spread over 400 noise realisations; the white-noise formula is far too small."""
    rng = np.random.default_rng(1)
    n = 4000
    t = np.arange(n)
    J = np.column_stack([np.sin(2 * np.pi * t / 400), np.cos(2 * np.pi * t / 170), np.ones(n)])
    slices = [slice(0, n)]
    est, sand, white = [], [], []
    for _ in range(400):
        e = lfilter([1.0], [1.0, -0.9], rng.normal(0, 1.0, n))
        theta, *_ = np.linalg.lstsq(J, e, rcond=None)
        r = e - J @ theta
        est.append(theta)
        noise = D.NoiseModel.fit(r, slices, order=4)
        sand.append(np.sqrt(np.diag(D.sandwich_covariance(J, r, noise, slices))))
        white.append(np.sqrt(np.diag(np.linalg.inv(J.T @ J)) * (r @ r) / (n - 3)))
    spread = np.std(np.array(est), axis=0)
    assert np.mean(sand, axis=0) == pytest.approx(spread, rel=0.15)
    assert np.all(np.mean(white, axis=0) < 0.5 * spread)


def test_noise_model_whitens_an_ar_process():
    rng = np.random.default_rng(2)
    w = rng.normal(0, 1.0, 20000)
    e = lfilter([1.0], [1.0, -1.2, 0.5], w)
    nm = D.NoiseModel.fit(e, [slice(0, e.size)], order=6)
    assert nm.a[:3] == pytest.approx([1.0, -1.2, 0.5], abs=0.03)
    inn = nm.innovations(e, [slice(0, e.size)])
    assert np.std(inn) == pytest.approx(1.0, rel=0.03)


def _peer(model_rhs, u, fs, n_state=2):
    """solve_ivp (LSODA, tight tolerances) of x' = f(t, x) with u held over each sample."""
    T = 1.0 / fs
    x = np.zeros(n_state)
    out = np.empty(u.size)
    for k in range(u.size):
        out[k] = x[0]
        sol = solve_ivp(lambda t, s: model_rhs(s, u[k]), (0.0, T), x, method="LSODA", rtol=1e-10, atol=1e-14)
        x = sol.y[:, -1]
    return out


def _generic_stage():
    return (default_model().replace(spring="linear")
            .with_linear(mass_kg=1.3, damping_Ns_per_m=25.0, stiffness_N_per_m=60000.0))


def test_duffing_spring_against_solve_ivp():
    m = _generic_stage().with_effects([Effect("cubic_stiffness", {"cubic_coefficient": 3.0e11})])
    rng = np.random.default_rng(3)
    u = np.repeat(rng.normal(0, 1.2, 150), 4)
    ours = simulate_open_loop(m, u, ideal=True).position_m
    lin = m.linear
    gain = lin.force_constant_N_per_A * lin.amplifier_gain_A_per_V

    def rhs(s, uk):
        x, v = s
        return [v, (gain * uk - lin.damping_Ns_per_m * v - lin.stiffness_N_per_m * x - 3.0e11 * x**3) / lin.mass_kg]

    peer = _peer(rhs, u, 1000.0)
    # hard enough to matter: the cubic force is a good part of the linear one at the peaks
    assert 3.0e11 * np.max(np.abs(peer)) ** 2 > 0.3 * lin.stiffness_N_per_m
    assert np.max(np.abs(ours - peer)) < 1e-5 * np.max(np.abs(peer))


def test_coulomb_friction_against_a_smooth_tanh_friction_not_ours():
    """Karnopp friction with the zero crossings located, against F_c tanh(v / v_s) with v_s small,
    integrated by LSODA: the same motion to a small fraction of its size."""
    fc, vs = 0.8, 1e-5
    m = _generic_stage().with_effects([Effect("coulomb_friction", {"force_N": fc})])
    rng = np.random.default_rng(4)
    u = np.repeat(rng.normal(0, 0.4, 120), 5) + 0.2 * np.sin(np.arange(600) * 2 * np.pi / 150)
    ours = simulate_open_loop(m, u, ideal=True).position_m
    lin = m.linear
    gain = lin.force_constant_N_per_A * lin.amplifier_gain_A_per_V

    def rhs(s, uk):
        x, v = s
        return [v, (gain * uk - lin.damping_Ns_per_m * v - lin.stiffness_N_per_m * x - fc * np.tanh(v / vs)) / lin.mass_kg]

    peer = _peer(rhs, u, 1000.0)
    free = simulate_open_loop(_generic_stage(), u, ideal=True).position_m
    size = np.max(np.abs(peer))
    assert np.max(np.abs(free - peer)) > 0.05 * size  # the friction matters here
    assert np.max(np.abs(ours - peer)) < 0.01 * size


def test_actuator_lag_on_the_rk4_path_matches_the_exact_linear_path():
    """The coil current is advanced exactly inside RK4, so its time constant sets no substeps: with a
    negligible friction forcing the RK4 path, a lag of a tenth of a sample converges to the exact
    linear path at RK4's fourth order in the stage's substeps alone."""
    from nanocal.sim.plant import _substeps, compile_plant

    base = _generic_stage().with_effects([Effect("actuator_lag", {"time_constant_s": 1e-4})])
    assert _substeps(compile_plant(base), 1e-3) == _substeps(compile_plant(_generic_stage()), 1e-3)
    rng = np.random.default_rng(5)
    u = np.repeat(rng.normal(0, 1.0, 200), 3)
    exact = simulate_open_loop(base, u, ideal=True).position_m
    rk4 = base.with_effects(list(base.effects) + [Effect("coulomb_friction", {"force_N": 1e-12})])
    errs = [np.max(np.abs(simulate_open_loop(rk4, u, ideal=True, substeps=n).position_m - exact)) for n in (8, 16, 32)]
    assert errs[2] < 1e-6 * np.max(np.abs(exact))
    assert errs[0] / errs[1] > 10 and errs[1] / errs[2] > 10


def test_cubic_effect_takes_either_form_in_the_model_file(tmp_path):
    import tomli_w

    from nanocal.model import load

    m = _generic_stage().with_effects([Effect("cubic_stiffness", {"cubic_coefficient": -2.0e9})])
    m.save(tmp_path / "a.toml")
    assert load(tmp_path / "a.toml").effect("cubic_stiffness").params == {"cubic_coefficient": -2.0e9}
    d = m.to_dict()
    d["effects"][0]["params"]["errorN"] = 2.0  # both forms at once: refused, the key named
    (tmp_path / "b.toml").write_text(tomli_w.dumps(d))
    r = run_cli(["range", "--model", tmp_path / "b.toml", "--json"])
    assert r.returncode == 2 and "cubic_stiffness" in r.stderr and "unknown parameter" in r.stderr, r.stderr


def test_pure_noise_is_refused_and_says_why(tmp_path):
    """A position that is noise, unrelated to the input: refused (exit 2, issue 15 item 6), no effect guessed."""
    model = _generic_stage()
    rng = np.random.default_rng(6)
    n = 20000
    u = lfilter([1.0], [1.0, -0.9], rng.normal(0, 0.3, n))
    y = np.round(lfilter([1.0], [1.0, -0.95], rng.normal(0, 2e-7, n)) / 5e-9) * 5e-9
    write_record(tmp_path / "noise.csv", record_from_arrays({"time_s": np.arange(n) / 1000.0, "voltage_V": u,
                                                             "position_m": y}, kind="open"))
    model.save(tmp_path / "m.toml")
    r = run_cli(["diagnose", tmp_path / "noise.csv", "--model", tmp_path / "m.toml", "--json",
                 "--report-dir", tmp_path / "rep"])
    assert r.returncode == 2, r.stderr
    assert "noise.csv: position_m does not respond to voltage_V" in r.stderr and not (tmp_path / "rep").exists()


def test_every_effect_has_its_compile_step_and_its_candidate():
    """The effect modules (nanocal/effects/, one per effect) and the registries built from them agree: the
    model file's vocabulary, the simulator's compile steps and the diagnosis's candidates hold the same
    effects, and each module's candidates test its own effect."""
    from nanocal.effects import CATALOGUE, EFFECT_NAMES, MODULES, module_names
    from nanocal.effects.force_term import TERM_NAMES
    from nanocal.sim.plant import COMPILE_STEPS

    assert sorted(module_names()) == sorted(EFFECT_NAMES) == sorted(MODULES)
    assert set(COMPILE_STEPS) == set(EFFECT_NAMES) == set(D.CANDIDATES) == set(CATALOGUE)
    assert D.missing_candidates() == []
    for name, mod in MODULES.items():
        assert mod.SPEC is CATALOGUE[name] and COMPILE_STEPS[name] is mod.compile
        for generic in (False, True):
            cands = D.CANDIDATES[name](generic, None)
            assert cands and all(isinstance(c, D.Candidate) and c.name == name for c in cands)
    for generic in (False, True):  # the catalogue's stage, then the force-term library's (one per term)
        assert [c.name for c in D.term_candidates(generic)] == ["force_term"] * len(TERM_NAMES)
        assert [c.variant for c in D.term_candidates(generic)] == list(TERM_NAMES)
        assert "force_term" not in {c.name for c in D.CANDIDATES["linear_mismatch"](generic)}


def test_a_registry_that_disagrees_with_its_modules_fails(tmp_path, monkeypatch):
    """Planted disagreements: a module that lacks its compile step, one whose SPEC names another effect, and
    a registry that lost a module are refused (check_module; the comparison above)."""
    import types

    from nanocal.effects import MODULES, module_names
    from nanocal.effects.base import EffectSpec, ParamSpec, check_module

    broken = types.ModuleType("nanocal.effects.stiction")
    broken.SPEC = EffectSpec("stiction", "a breakaway force", (ParamSpec("force_N", "force [N]", 0.0, 1e4),))
    broken.ORDER = 45
    broken.candidates = lambda generic, ev, kit: []
    with pytest.raises(TypeError, match="must define compile"):
        check_module(broken)
    broken.compile = lambda plant, params: None
    check_module(broken)  # complete now
    misnamed = types.ModuleType("nanocal.effects.backlash")
    misnamed.__dict__.update({k: getattr(broken, k) for k in ("SPEC", "ORDER", "compile", "candidates")})
    with pytest.raises(TypeError, match="SPEC must be the EffectSpec of effect 'backlash'"):
        check_module(misnamed)
    # a module on disk that the registry does not hold is seen
    import nanocal.effects as effects_pkg

    (tmp_path / "stiction.py").write_text("")
    monkeypatch.setattr(effects_pkg, "__path__", list(effects_pkg.__path__) + [str(tmp_path)])
    assert "stiction" in module_names() and "stiction" not in MODULES


def test_identified_model_has_a_linear_spring_unless_asked(tmp_path):
    rng = np.random.default_rng(7)
    u = np.repeat(rng.choice([-0.2, 0.2], 3000), 2)
    r = simulate_open_loop(default_model(), u, seed=1)
    write_record(tmp_path / "w.csv", record_from_arrays({"time_s": r.time_s, "voltage_V": r.voltage_V,
                                                         "position_m": r.position_m}, kind="open"))
    from nanocal.model import load

    a = run_cli(["identify", tmp_path / "w.csv", "--out", tmp_path / "a.toml", "--json",
                 "--report-dir", tmp_path / "ra"])
    assert a.returncode == 0, a.stderr
    assert json.loads(a.stdout)["spring"] == "linear" and load(tmp_path / "a.toml").spring == "linear"
    b = run_cli(["identify", tmp_path / "w.csv", "--keep-law", "--out", tmp_path / "b.toml", "--json",
                 "--report-dir", tmp_path / "rb"])
    assert b.returncode == 0, b.stderr
    kept = load(tmp_path / "b.toml")
    assert kept.spring == "law"
    # one idea of the stiffness: the law's small-signal slope is the identified k
    assert kept.law_small_signal_stiffness() == pytest.approx(json.loads(b.stdout)["physical"]["stiffness_N_per_m"], rel=1e-9)


def test_a_record_with_an_encoder_offset_is_refused_not_diagnosed(tmp_path):
    """Issue 25 item 2: `nanocal diagnose off.csv --model m.toml` on a record whose position carries a 2 mm
    offset (encoder not zeroed) exits 2 with one line naming the file and --detrend, instead of "no effects"
    at a fit of -5 000 %; `nanocal check off.csv --model m.toml` warns of both."""
    import pandas as pd

    from tests.helpers import REPO

    src = REPO / "data" / "example-rig" / "prbs.csv"
    d = pd.read_csv(src)
    d["position_m"] += 2e-3
    d.to_csv(tmp_path / "off.csv", index=False)
    run_cli(["identify", src, "--out", tmp_path / "m.toml", "--no-report"], check_rc=0)
    r = run_cli(["diagnose", tmp_path / "off.csv", "--model", tmp_path / "m.toml", "--out", tmp_path / "d.toml",
                 "--no-report"])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert "off.csv" in lines[0] and "--detrend offset" in lines[0] and not (tmp_path / "d.toml").exists()
    ok = run_cli(["diagnose", tmp_path / "off.csv", "--detrend", "offset", "--model", tmp_path / "m.toml",
                  "--out", tmp_path / "d.toml", "--no-report", "--json"], check_rc=0)
    assert json.loads(ok.stdout)["fit_percent"]["before"] > 90
    c = json.loads(run_cli(["check", tmp_path / "off.csv", "--model", tmp_path / "m.toml", "--json"],
                           check_rc=0).stdout)
    assert any("--detrend offset" in w for w in c["warnings"]) and any("diagnose refuses" in w for w in c["warnings"])


def test_the_cost_a_diagnosis_reports_is_the_samples_its_kernel_simulated(monkeypatch):
    """cost.simulations is every sample the open-loop kernel simulated during the diagnosis (counted here
    at the kernel itself, in every thread) over the record's samples; the times are the run's own."""
    import threading

    import nanocal.sim.plant as plant
    from tests.helpers import TEST_DATA
    from nanocal.analysis.identify import identify
    from nanocal.records import read

    folder = TEST_DATA / "devset" / "resonance"
    model = identify(read(folder / "identify.csv.gz"), default_model()).model
    rec = read(folder / "measured.csv.gz")
    counted, lock, kernel = [0], threading.Lock(), plant._open_loop_kernel

    def counting(u, s0, k0, *args):
        with lock:
            counted[0] += u.size - k0
        return kernel(u, s0, k0, *args)

    monkeypatch.setattr(plant, "_open_loop_kernel", counting)
    res = D.diagnose([rec], model, max_effects=1)
    cost = res.cost
    # the timing of cost.simulation_s (three simulations after the diagnosis) is counted by the kernel, not by cost
    assert cost["simulations"] == round((counted[0] - 3 * rec.n_samples) / rec.n_samples)
    assert 10 < cost["simulations"] < 2000
    assert 0 < cost["simulation_s"] < cost["wall_s"]
    assert res.to_dict()["cost"] == cost
