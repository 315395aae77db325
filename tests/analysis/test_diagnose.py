"""nanocal diagnose on data in which an effect is hidden from the model (issue 6).

Each case simulates a stage with one effect (or two) switched on, with the rig's noise and
quantisation, and gives the diagnosis the stage's model without it. The generating values and
the excitation are chosen here and differ from every starting point of the effect modules (nanocal/effects/)
(delay 0.5/1.5/3 samples, lag 0.5/3 samples, saturation 0.5/0.8 of the largest current; the
others start from the data).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal as ss

from nanocal.analysis import diagnose as D
from nanocal.records import record_from_arrays, write_record
from nanocal.errors import InputError
from nanocal.model import Effect, default_model
from nanocal.sim.plant import simulate_open_loop

FS = 1000.0


def stage():
    """A stage unlike the shipped rig: its own m, c, k, a linear spring."""
    return default_model().replace(spring="linear").with_linear(mass_kg=2.1, damping_Ns_per_m=41.0,
                                                                 stiffness_N_per_m=121000.0)


def excitation(n, seed, slow_V=3.0, noise_V=0.6, slow_Hz=1.7):
    """A slow sine (the wide range) plus noise low-passed at 180 Hz (the band)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    w = ss.lfilter(*ss.butter(3, 180 / (FS / 2)), rng.normal(0, 1, n))
    return slow_V * np.sin(2 * np.pi * slow_Hz * t) + noise_V * w / np.std(w)


def measured(truth, n=30000, seed=5, **kw):
    r = simulate_open_loop(truth, excitation(n, seed, **kw), seed=seed + 100)
    return record_from_arrays({"time_s": r.time_s, "voltage_V": r.voltage_V, "position_m": r.position_m},
                              kind="open", source=f"hidden-effect record (seed {seed})")


LINEAR_TRUTH = dict(mass_kg=2.1 * 1.12, damping_Ns_per_m=41.0 * 0.8, stiffness_N_per_m=121000.0 * 0.93)
HIDDEN = {
    "resonance": ([Effect("resonance", {"frequency_hz": 123.0, "damping_ratio": 0.015, "weight": 0.04})],
                  {"frequency_hz": 0.02, "damping_ratio": 0.10, "weight": 0.10}),
    "time_delay": ([Effect("time_delay", {"delay_s": 2.6e-3})], {"delay_s": "sample"}),
    "actuator_lag": ([Effect("actuator_lag", {"time_constant_s": 1.3e-3})], {"time_constant_s": 0.10}),
    "coulomb_friction": ([Effect("coulomb_friction", {"force_N": 0.7})], {"force_N": 0.20}),
    "saturation": ([Effect("saturation", {"limit_A": 2.9})], {"limit_A": 0.10}),
    "cubic_stiffness": ([Effect("cubic_stiffness", {"errorN": 2.2})], {"errorN": 0.10}),
    "asymmetric_stiffness": ([Effect("asymmetric_stiffness", {"stiffness_positive_N_per_m": 135000.0,
                                                             "stiffness_negative_N_per_m": 112000.0})],
                             {"stiffness_positive_N_per_m": 0.10, "stiffness_negative_N_per_m": 0.10}),
    "linear_mismatch": ("linear", {k: 0.10 for k in LINEAR_TRUTH}),
    # revision 4: a force with memory, a force constant that varies with position, a second body, Stribeck
    "hysteresis": ([Effect("hysteresis", {"alpha_N_per_m": 30000.0, "beta_per_m": 15000.0, "gamma": 0.6,
                                          "delta": 0.4})],
                   {"alpha_N_per_m": 0.10, "beta_per_m": 0.10, "gamma": 0.10, "delta": 0.10}),
    "force_constant_variation": ([Effect("force_constant_variation", {"slope_per_m": 40.0, "curvature_per_m2": -6.0e4})],
                                 {"slope_per_m": 0.10, "curvature_per_m2": 0.10}),
}
#: effects whose round trip is a case of their own elsewhere, on an independent simulator's records: Stribeck
#: friction is a drive's (a carriage on a rail, --generic, closed loop: tests/analysis/test_devset_revision4.py's
#: stribeck_drive); a coupled body is tested as what a resonance found first may be (the end mass of
#: tests/analysis/test_devset.py: a body of 0.22 kg named exactly at its floor; a small, lightly damped body here,
#: 0.05 kg, stayed the modal sum's resonance, which follows it within the noise)
ROUND_TRIP_ELSEWHERE = {"stribeck_friction", "coupled_mass"}


def _check_params(found: dict, truth: dict, tol: dict):
    for key, t in tol.items():
        if t == "sample":
            assert abs(found[key] - truth[key]) <= 1.0 / FS, key
        else:
            assert found[key] == pytest.approx(truth[key], rel=t), key


def test_every_effect_module_has_its_round_trip_case():
    """A new effect module (nanocal/effects/) fails here until it has its case: model file -> simulator ->
    diagnose names it (force_term: one case per term of its library, below)."""
    from nanocal.effects import EFFECT_NAMES, module_names

    assert set(HIDDEN) | {"force_term"} | ROUND_TRIP_ELSEWHERE == set(EFFECT_NAMES) == set(module_names())


@pytest.mark.parametrize("name", list(HIDDEN))
def test_hidden_effect_is_named_first_and_recovered(name, tmp_path):
    """Model file -> simulator -> diagnose: the stage with the effect, written to a model file and read back,
    simulated; diagnosed with the stage's model without it, the effect alone is named with its reading."""
    from nanocal.effects import CATALOGUE
    from nanocal.model import load

    effects, tol = HIDDEN[name]
    base = stage()
    if effects == "linear":
        truth = base.with_linear(**LINEAR_TRUTH)
        truth_params = LINEAR_TRUTH
    else:
        truth = base.with_effects(effects)
        truth_params = effects[0].params
    truth.save(tmp_path / "truth.toml")
    d = D.diagnose([measured(load(tmp_path / "truth.toml"))], base)
    assert [e.name for e in d.effects] == [name]
    assert d.effects[0].meaning == CATALOGUE[name].meaning != ""
    _check_params(d.effects[0].params, truth_params, tol)
    assert d.fit_percent["after"] > d.fit_percent["before"] + 0.05
    assert d.fit_percent["after"] > 99.9
    # the report's figure of it (hysteresis: the loops; kf(x): the force constant against position)
    figure = {"hysteresis": "hysteresis_loops", "force_constant_variation": "force_constant"}.get(name)
    if figure is not None:
        assert figure in [f.name for f in d.figures()]
    # the model file holds it (the linear part, for a mismatch)
    if name == "linear_mismatch":
        assert d.model.linear.mass_kg == pytest.approx(LINEAR_TRUTH["mass_kg"], rel=0.1)
    else:
        assert d.model.effect(name) is not None


def test_two_hidden_effects_resonance_and_cubic_stiffness():
    base = stage()
    res = {"frequency_hz": 161.0, "damping_ratio": 0.02, "weight": 0.03}
    truth = base.with_effects([Effect("resonance", res), Effect("cubic_stiffness", {"errorN": 2.5})])
    d = D.diagnose([measured(truth, seed=8)], base)
    assert sorted(e.name for e in d.effects) == ["cubic_stiffness", "resonance"]
    found = {e.name: e.params for e in d.effects}
    assert found["cubic_stiffness"]["errorN"] == pytest.approx(2.5, rel=0.1)
    assert found["resonance"]["frequency_hz"] == pytest.approx(161.0, rel=0.02)
    assert found["resonance"]["weight"] == pytest.approx(0.03, rel=0.1)
    # each addition raised the fit
    for e in d.effects:
        assert e.fit_percent["after"] > e.fit_percent["before"]


#: a force term of the library hidden from the model, each about 1.5 N rms on this excitation (2 % of the
#: actuator's force); the coefficient recovered within 10 %
HIDDEN_TERMS = {"1": 1.5, "x^2": 2.0e6, "x|x|": -2.0e6, "v|v|": 120.0, "v^3": 600.0, "x^2*v": 2.5e7}


# three terms in the default run, the other three with `pytest -m slow` (the CI's time)
_SLOW_TERMS = ("x^2", "v|v|", "x^2*v")


@pytest.mark.parametrize("term", [pytest.param(t, marks=pytest.mark.slow) if t in _SLOW_TERMS else t
                                  for t in HIDDEN_TERMS])
def test_hidden_force_term_is_named_with_its_meaning(term, tmp_path):
    """Model file -> simulator -> diagnose: a record of a stage whose model file holds the term (written and
    read back), diagnosed with the stage's model without it, names that term alone."""
    from nanocal.effects.force_term import TERMS
    from nanocal.model import load

    base = stage()
    base.with_effects([Effect("force_term", {"term": term, "coefficient": HIDDEN_TERMS[term]})]).save(tmp_path / "t.toml")
    truth = load(tmp_path / "t.toml")
    d = D.diagnose([measured(truth)], base)
    assert [(e.name, e.params.get("term")) for e in d.effects] == [("force_term", term)], d.effects
    assert d.effects[0].params["coefficient"] == pytest.approx(HIDDEN_TERMS[term], rel=0.10)
    assert d.effects[0].meaning == TERMS[term].meaning
    assert d.fit_percent["after"] > 99.9 and d.remaining["structured"] is False
    assert [f.name for f in d.figures()].count("force_terms") == 1


@pytest.mark.parametrize("seed", [11, 12])
def test_a_right_model_gets_no_effect(seed):
    base = stage()
    d = D.diagnose([measured(base, seed=seed)], base)
    assert d.effects == []
    assert d.fit_percent["after"] == d.fit_percent["before"]
    assert d.remaining["structured"] is False and d.to_dict()["remaining"]["statement"].startswith("nothing missing")


@pytest.mark.slow  # about 40 s (scipy's ODE solver in Python, then the whole diagnosis)
def test_an_effect_outside_every_list_is_said_to_remain():
    """A force no candidate holds (a dead zone of the spring: no force within +-0.2 mm, then k (|x| - 0.2 mm)
    added beyond), simulated here by scipy: effects may be named or not, but what is left is called
    structured, never "nothing missing"."""
    from scipy.integrate import solve_ivp

    base = stage()
    lin = base.linear
    u = excitation(12000, 7)
    t = np.arange(u.size) / FS
    kd = 0.25 * lin.stiffness_N_per_m

    def rhs(tt, s):
        i = min(int(tt * FS), u.size - 1)
        x = s[0]
        extra = kd * np.sign(x) * max(abs(x) - 2e-4, 0.0)
        return [s[1], (lin.gain_N_per_V * u[i] - lin.damping_Ns_per_m * s[1] - lin.stiffness_N_per_m * x - extra)
                / lin.mass_kg]

    sol = solve_ivp(rhs, (0, t[-1]), [0.0, 0.0], t_eval=t, max_step=1.0 / FS / 4, rtol=1e-8, atol=1e-12)
    y = sol.y[0] + np.random.default_rng(3).normal(0, 5e-9, t.size)
    rec = record_from_arrays({"time_s": t, "voltage_V": u, "position_m": y}, kind="open", source="dead zone")
    d = D.diagnose([rec], base)
    if d.fit_percent["after"] < 99.99:
        assert d.remaining["structured"] is True, (d.effects, d.remaining)


def test_a_right_law_model_gets_no_effect():
    """The shipped rig (the force law's spring): also nothing to add."""
    model = default_model()
    d = D.diagnose([measured(model, seed=21, slow_V=2.5)], model)
    assert d.effects == []


def test_small_amplitude_record_cannot_decide_cubic_stiffness():
    """Within 0.2 mm the cubic term cannot show: a statement, and no cubic effect named."""
    base = stage()
    truth = base.with_effects([Effect("cubic_stiffness", {"errorN": 2.2})])
    rec = measured(truth, seed=9, slow_V=0.3, noise_V=0.03)
    assert np.max(np.abs(rec.position_m)) < 0.2e-3
    d = D.diagnose([rec], base)
    assert "cubic_stiffness" not in [e.name for e in d.effects]
    assert any("cannot decide on cubic stiffness" in u for u in d.undecidable)


def test_one_sided_record_cannot_decide_asymmetry():
    base = stage()
    u = np.abs(excitation(20000, 3, slow_V=3.0, noise_V=0.2)) + 0.5
    r = simulate_open_loop(base, u, seed=4)
    rec = record_from_arrays({"time_s": r.time_s, "voltage_V": r.voltage_V, "position_m": r.position_m}, kind="open")
    d = D.diagnose([rec], base)
    assert any("asymmetric stiffness" in u for u in d.undecidable)
    assert "asymmetric_stiffness" not in [e.name for e in d.effects]


def test_too_short_and_too_weak_records_are_refused():
    base = stage()
    with pytest.raises(InputError, match="too short"):
        D.diagnose([measured(base, n=500)], base)
    weak = measured(base, seed=2, slow_V=0.0, noise_V=1e-4)
    with pytest.raises(InputError, match="too weakly excited"):
        D.diagnose([weak], base)


def test_generic_other_system_identified_then_diagnosed(tmp_path):
    """Another system (volts out, 610 Hz, a hidden 95 Hz mode): identify --generic on one record,
    diagnose --generic on a second; it names the mode."""
    from nanocal.commands.diagnose import run as diagnose_run
    from nanocal.commands.identify import run as identify_run

    fs = 610.0
    other = (default_model().replace(spring="linear").with_rig(sample_rate_Hz=fs)
             .with_linear(mass_kg=1.0, damping_Ns_per_m=30.0, stiffness_N_per_m=9.0e4,
                          force_constant_N_per_A=1.5e4, amplifier_gain_A_per_V=1.0)
             .with_effects([Effect("resonance", {"frequency_hz": 95.0, "damping_ratio": 0.03, "weight": 0.08})]))
    paths = []
    for i, seed in enumerate((31, 32)):
        rng = np.random.default_rng(seed)
        n = 18000
        u = ss.lfilter(*ss.butter(2, 200 / (fs / 2)), rng.normal(0, 1.0, n))
        y = simulate_open_loop(other, u, ideal=True).position_m
        y = y + 1e-4 * np.std(y) * rng.standard_normal(n)
        t = np.arange(n) / fs
        p = tmp_path / f"other_{i}.csv"
        write_record(p, {"time_s": t, "voltage_V": u, "position_m": y} if False else
                     __import__("pandas").DataFrame({"time_s": t, "voltage_V": u, "position_m": y}))
        paths.append(p)
    r = identify_run(working=paths[0], validation=None, keep_stiffness=False, out=tmp_path / "lin.toml",
                     intersample="zoh", generic=True, mat_columns=None, model_file=None,
                     report_dir=tmp_path / "rep_id", argv=["nanocal", "identify"])
    from nanocal.model import load

    lin = load(r["model_file"])
    res = diagnose_run(files=[paths[1]], out=tmp_path / "diag.toml", generic=True, intersample="zoh",
                       mat_columns=None, model_file=tmp_path / "lin.toml", max_effects=3,
                       report_dir=tmp_path / "rep_dg", argv=["nanocal", "diagnose"])
    names = [e["effect"] for e in res["effects"]]
    assert names[0] == "resonance"
    assert res["effects"][0]["params"]["frequency_hz"] == pytest.approx(95.0, rel=0.02)
    assert res["fit_percent"]["after"] > res["fit_percent"]["before"]
    assert load(tmp_path / "diag.toml").effect("resonance") is not None
    assert lin.spring == "linear"


def test_cli_json_report_and_model_file(tmp_path):
    from typer.testing import CliRunner

    from nanocal.cli import app

    base = stage()
    base.save(tmp_path / "base.toml")
    truth = base.with_effects([Effect("time_delay", {"delay_s": 1.8e-3})])
    write_record(tmp_path / "m.csv", measured(truth, n=12000, seed=41))
    res = CliRunner().invoke(app, ["diagnose", str(tmp_path / "m.csv"), "--model", str(tmp_path / "base.toml"),
                                   "--report-dir", str(tmp_path / "rep"), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert [e["effect"] for e in out["effects"]] == ["time_delay"]
    assert abs(out["effects"][0]["params"]["delay_s"] - 1.8e-3) <= 1e-3
    assert set(out) >= {"effects", "fit_percent", "iterations", "model_file"}
    assert out["fit_percent"]["after"] > out["fit_percent"]["before"]
    rep = tmp_path / "rep"
    for f in ("report.html", "run.json", "diagnosed_model.toml", "measured_vs_simulated.png", "residual_spectrum.png", "frf.png",
              "residual_vs_position_velocity.png"):
        assert (rep / f).is_file(), f
    from nanocal.model import load

    assert load(out["model_file"]).effect("time_delay").params["delay_s"] == pytest.approx(
        out["effects"][0]["params"]["delay_s"])


def test_model_and_record_that_do_not_fit_are_refused_by_name(tmp_path):
    from nanocal.commands.diagnose import run as diagnose_run

    base = stage()
    fast = base.with_rig(sample_rate_Hz=2000.0).with_effects(
        [Effect("resonance", {"frequency_hz": 600.0, "damping_ratio": 0.02, "weight": 0.01})])
    # the library names its parameter, the command its option
    with pytest.raises(InputError, match="^model .* does not fit") as exc:
        D.diagnose([measured(base, n=6000)], fast)
    assert exc.value.parameter == "model"
    fast.save(tmp_path / "fast.toml")
    write_record(tmp_path / "m.csv", measured(base, n=6000))
    with pytest.raises(InputError, match="--model .* does not fit"):
        diagnose_run(files=[tmp_path / "m.csv"], out=None, generic=False, intersample="zoh", mat_columns=None,
                     model_file=tmp_path / "fast.toml", max_effects=4, report_dir=tmp_path / "rep",
                     argv=["nanocal", "diagnose"])
    r = simulate_open_loop(base.with_rig(sample_rate_Hz=500.0), excitation(6000, 1), seed=1)
    other = record_from_arrays({"time_s": r.time_s, "voltage_V": r.voltage_V, "position_m": r.position_m},
                               kind="open", source="slow.csv")
    with pytest.raises(InputError, match="slow.csv: 500 Hz"):
        D.diagnose([measured(base, n=6000), other], base)


def test_three_hidden_effects_with_the_joint_refit():
    """Resonance, cubic stiffness and a delay at once: each found, the earlier ones refitted."""
    base = stage()
    truth = base.with_effects([Effect("resonance", {"frequency_hz": 137.0, "damping_ratio": 0.025, "weight": 0.035}),
                               Effect("cubic_stiffness", {"errorN": 1.9}), Effect("time_delay", {"delay_s": 1.3e-3})])
    d = D.diagnose([measured(truth, seed=13)], base)
    found = {e.name: e.params for e in d.effects}
    assert set(found) == {"resonance", "cubic_stiffness", "time_delay"}
    assert found["resonance"]["frequency_hz"] == pytest.approx(137.0, rel=0.02)
    assert found["cubic_stiffness"]["errorN"] == pytest.approx(1.9, rel=0.1)
    assert abs(found["time_delay"]["delay_s"] - 1.3e-3) <= 1e-3
