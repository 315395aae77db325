"""The stage model: thesis values, TOML round trip, validation, transfer function."""

import math

import numpy as np
import pytest

from nanocal.errors import InputError
from nanocal.model import Effect, default_model, load, loads
from tests.helpers import RESOURCES


def test_default_model_is_the_thesis_rig():
    m = default_model()
    lin = m.linear
    # Appendix A and sections 2.2 / 2.5
    assert (lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m) == (1.824, 22.353, 129460.0)
    assert (lin.force_constant_N_per_A, lin.amplifier_gain_A_per_V) == (35.14, 1.0)
    # chapter 5's tuned correction factors
    assert (m.force_law.positive.errorL_N_per_m, m.force_law.positive.errorN) == (2.5432e4, 1.6)
    assert (m.force_law.negative.errorL_N_per_m, m.force_law.negative.errorN) == (2.19e4, 1.18)
    # eq. 3.17 and Appendix C's Kt_CBPM = 4 E W T^3 / l^3
    assert m.flexure.k_xyz_N_per_m == pytest.approx(13248.0, rel=1e-12)
    assert m.flexure.k_cbpm_N_per_m == pytest.approx(4 * 69e9 * 0.04 * 1e-9 / 0.05**3, rel=1e-12)
    assert m.flexure.d == pytest.approx(3e4)  # Appendix A: d = 3E4
    assert m.flexure.second_moment_m4 == pytest.approx(3.33e-12, rel=2e-3)  # 3.33 mm^4


def test_transfer_function_is_eq_3_3_and_natural_frequency_42_4_hz():
    import control

    tf = default_model().to_tf()
    assert isinstance(tf, control.TransferFunction)
    num, den = tf.num[0][0], tf.den[0][0]
    np.testing.assert_allclose(num, [35.14])
    np.testing.assert_allclose(den, [1.824, 22.353, 129460.0])
    wn, zeta, _ = control.damp(tf, doprint=False)
    assert wn[0] / (2 * math.pi) == pytest.approx(42.40, abs=0.005)  # eq. 3.4
    assert wn[0] == pytest.approx(266.413, abs=1e-3)
    assert zeta[0] == pytest.approx(0.023, abs=5e-4)  # Appendix A damping factor
    assert control.dcgain(tf) == pytest.approx(35.14 / 129460.0)


def test_round_trip_is_lossless(tmp_path):
    m = default_model().with_linear(mass_kg=2.4746, damping_Ns_per_m=75.35).with_effects(
        [
            Effect("resonance", {"frequency_hz": 107.0, "damping_ratio": 0.013, "weight": 0.1}),
            Effect("resonance", {"frequency_hz": 163.1, "damping_ratio": 0.05, "weight": 0.02}),
            Effect("time_delay", {"delay_s": 1.7e-3}),
            Effect("saturation", {"limit_A": 3.3}),
        ]
    )
    path = m.save(tmp_path / "m.toml")
    again = load(path)
    assert again == m
    assert again.to_toml() == m.to_toml()
    # 1/3 survives exactly (shortest repr)
    m3 = m.with_linear(mass_kg=1 / 3)
    assert loads(m3.to_toml()).linear.mass_kg == 1 / 3


def test_observer_force_is_optional_in_a_model_file_and_round_trips():
    # a model file written before the key existed (the shipped thesis rig has none) means "commanded"
    assert "observer_force" not in (RESOURCES / "thesis_rig.toml").read_text()
    assert default_model().controller.observer_force == "commanded"
    # ... and a saved model with the default leaves the key out, so that nanocal 0.3.0 still reads it
    assert "observer_force" not in default_model().to_toml()
    m = default_model().with_controller(observer_force="applied")
    assert 'observer_force = "applied"' in m.to_toml()
    assert loads(m.to_toml()) == m


def test_save_never_overwrites(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text("precious")
    with pytest.raises(InputError, match="already exists"):
        default_model().save(p)
    assert p.read_text() == "precious"


def _edit(text, old, new):
    assert old in text
    return text.replace(old, new, 1)


BASE = default_model().to_toml()


@pytest.mark.parametrize(
    "old,new,phrase",
    [
        ("mass_kg = 1.824", "mass_kg = -1.824", "linear.mass_kg must be > 0"),
        ("mass_kg = 1.824", "mass_kg = 0.0", "linear.mass_kg must be > 0"),
        ("stiffness_N_per_m = 129460.0", "stiffness_N_per_m = -1", "linear.stiffness_N_per_m must be >= 0"),
        ("force_constant_N_per_A = 35.14", "force_constant_N_per_A = -1", "force_constant_N_per_A must be > 0"),
        ("mass_kg = 1.824", "mass_kg = nan", "linear.mass_kg must be finite"),
        ("mass_kg = 1.824", "mass_kg = \"heavy\"", "linear.mass_kg must be a number"),
        ("mass_kg = 1.824", "mass_kg = 1.824\nmas_kg = 2.0", "unknown key(s) mas_kg"),
        ("[plant]", "[plantt]", "unknown section(s) plantt"),
        ('spring = "law"', 'spring = "rubber"', "plant.spring must be one of"),
        ("errorN = 1.6", "errorN = inf", "force_law.positive.errorN must be finite"),
        ("dac_bits = 16", "dac_bits = 16.5", "rig.dac_bits must be a whole number"),
        ("safety_factor = 0.3", "safety_factor = 1.5", "safety_factor must be below 1"),
        ('velocity = "observer-medium"', 'velocity = "observer-medium"\nobserver_force = "measured"',
         "controller.observer_force must be one of"),
    ],
)
def test_invalid_model_values_are_refused(old, new, phrase):
    with pytest.raises(InputError) as exc:
        loads(_edit(BASE, old, new), "bad.toml")
    assert "bad.toml" in str(exc.value)
    assert phrase in str(exc.value)


def test_missing_section_and_effects_errors():
    text = BASE.split("[rig]")[0]
    with pytest.raises(InputError, match=r"missing section \[rig\]"):
        loads(text, "x.toml")
    for effect, phrase in [
        ('[[effects]]\neffect = "wobble"\n[effects.params]\n', "unknown effect 'wobble'"),
        ('[[effects]]\neffect = "time_delay"\n[effects.params]\n', "missing parameter 'delay_s'"),
        ('[[effects]]\neffect = "time_delay"\n[effects.params]\ndelay_s = -1.0\n', "time_delay.delay_s = -1.0 is outside"),
        ('[[effects]]\neffect = "time_delay"\n[effects.params]\ndelay_s = 0.001\nextra = 1\n', "unknown parameter(s) extra"),
        ('[[effects]]\neffect = "resonance"\n[effects.params]\nfrequency_hz = 700.0\ndamping_ratio = 0.1\nweight = 0.1\n',
         "above the Nyquist"),
    ]:
        with pytest.raises(InputError) as exc:
            loads(BASE + "\n" + effect, "e.toml")
        assert phrase in str(exc.value), str(exc.value)


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(InputError, match="not a valid TOML"):
        loads("this is = = not toml", "junk.toml")
    with pytest.raises(InputError, match="not found"):
        load(tmp_path / "nope.toml")
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match="bin.toml"):
        load(p)


def test_with_stiffness_keeps_one_idea_of_the_stiffness():
    m = default_model()  # spring = law: the plant's stiffness comes from the force law
    new = m.with_stiffness(140000.0)
    assert new.linear.stiffness_N_per_m == 140000.0
    assert new.law_small_signal_stiffness() == pytest.approx(140000.0)
    # the direction asymmetry is kept
    d_old = m.force_law.positive.errorL_N_per_m - m.force_law.negative.errorL_N_per_m
    d_new = new.force_law.positive.errorL_N_per_m - new.force_law.negative.errorL_N_per_m
    assert d_new == pytest.approx(d_old)
    assert new.force_law.positive.errorN == m.force_law.positive.errorN
    lin = m.replace(spring="linear").with_stiffness(140000.0)
    assert lin.force_law == m.force_law  # a linear spring leaves the law alone


def test_with_controller_refuses_an_unknown_choice():
    with pytest.raises(InputError, match="observer_force must be one of commanded, applied, got 'psychic'"):
        default_model().with_controller(observer_force="psychic")
    with pytest.raises(InputError, match="velocity must be one of"):
        default_model().with_controller(velocity="telepathy")
    assert default_model().with_controller(observer_force="applied").controller.observer_force == "applied"
