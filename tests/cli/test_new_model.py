"""`nanocal new-model` (CONTRACT rev. 4): a linear start model for another stage or drive, and identify's
note when it used the thesis rig's kf kd. The truth of the stage is built here from the thesis model's
parts (not by new_model), its record made by nanocal.simulate; the numbers checked are the truth's and
closed forms (the force law equals k x; m scales with kf kd)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import nanocal
from tests.helpers import run_cli

KF = 20.0  # N/V, the user's stage
M, C, K = 0.8, 12.0, 60000.0  # kg, N s/m, N/m


def _own_stage_record(tmp_path):
    """A PRBS record of a linear stage m 0.8 kg, c 12 N s/m, k 60 kN/m, kf kd 20 N/V, on the simulated rig."""
    truth = nanocal.default_model().replace(spring="linear").with_linear(
        mass_kg=M, damping_Ns_per_m=C, stiffness_N_per_m=K, force_constant_N_per_A=KF, amplifier_gain_A_per_V=1.0)
    bits = np.repeat(np.sign(np.random.default_rng(1).standard_normal(1200)), 5)
    rec = nanocal.simulate(truth, 0.05 * bits, seed=2)
    path = tmp_path / "own.csv"
    nanocal.write_record(path, rec)
    return path


def test_new_model_writes_a_linear_model_that_load_model_reads_and_says_its_defaults(tmp_path):
    p = run_cli(["new-model", "--force-constant", "20", "--mass", "0.8", "--out", "m.toml", "--json"], tmp_path,
                check_rc=0)
    out = json.loads(p.stdout)
    m = nanocal.load_model(tmp_path / "m.toml")
    thesis = nanocal.default_model()
    assert m.linear.gain_N_per_V == 20.0 and m.linear.mass_kg == 0.8 and m.spring == "linear"
    # not given: the thesis rig's values, and the output says so
    assert m.linear.damping_Ns_per_m == thesis.linear.damping_Ns_per_m
    assert m.linear.stiffness_N_per_m == thesis.linear.stiffness_N_per_m
    assert set(out["defaults"]) == {"--damping", "--stiffness", "--sample-rate", "--range"}
    assert "thesis rig" in out["defaults"]["--damping"] and out["model_file"] == "m.toml"
    # no thesis force law: no cubic term, and the law is k x (closed form) in both directions
    assert m.force_law.positive.errorN == 0.0 == m.force_law.negative.errorN
    from nanocal import flexure

    for x in (-1e-3, 2e-4, 1e-3):
        assert flexure.elastic_force(x, m.flexure, m.force_law) == pytest.approx(m.linear.stiffness_N_per_m * x,
                                                                                   rel=1e-12)
    assert m.controller.feedforward == "linear" and m.controller.newton_stiffness == "constant"
    assert [s.command for s in m.provenance] == ["new-model"]
    # the defaults the help states are those used
    h = run_cli(["new-model", "--help"], tmp_path, check_rc=0).stdout
    for text in ("1.824 kg", "22.353 N s/m", "129460 N/m", "1000 Hz"):
        assert text in " ".join(h.split()), text
    human = run_cli(["new-model", "--force-constant", "20", "--out", "h.toml"], tmp_path, check_rc=0).stdout
    assert "m = 1.824 kg  (default: the thesis rig's mass" in human and "next: nanocal identify" in human


def test_no_spring_range_and_refusals(tmp_path):
    run_cli(["new-model", "--force-constant", "5", "--no-spring", "--range", "0.005", "--out", "d.toml"], tmp_path,
            check_rc=0)
    d = nanocal.load_model(tmp_path / "d.toml")
    assert d.linear.stiffness_N_per_m == 0.0 and d.linear.damping_ratio == math.inf
    from nanocal import flexure

    assert flexure.mechanical_range(d.flexure).safe_range_m == pytest.approx(0.005, rel=1e-9)
    assert flexure.elastic_force(1e-3, d.flexure, d.force_law) == pytest.approx(0.0, abs=1e-9)
    assert d == nanocal.load_model(tmp_path / "d.toml")  # the round trip holds
    before = (tmp_path / "d.toml").read_bytes()
    cases = [
        (["--force-constant", "5", "--no-spring", "--stiffness", "100", "--out", "x.toml"], "--stiffness and --no-spring"),
        (["--force-constant", "5", "--out", "d.toml"], "--out d.toml: already exists"),
        (["--force-constant", "0", "--out", "y.toml"], "--force-constant must be a finite number > 0 N/V"),
        (["--force-constant", "5", "--mass", "-1", "--out", "y.toml"], "--mass must be"),
    ]
    for args, message in cases:
        p = run_cli(["new-model", *args], tmp_path)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], \
            (args, p.stderr)
    assert (tmp_path / "d.toml").read_bytes() == before  # never overwritten
    assert not (tmp_path / "x.toml").exists() and not (tmp_path / "y.toml").exists()
    with pytest.raises(nanocal.InputError, match="^stiffness_N_per_m must be a finite number >= 0 N/m"):
        nanocal.new_model(5.0, stiffness_N_per_m=-3.0)
    # a drive's model: range says why it has no flexure range, --keep-stiffness --offset names its option
    for args, message in [(["range", "--model", "d.toml", "--no-report"], "no spring"),
                          (["identify", str(_own_stage_record(tmp_path)), "--model", "d.toml", "--keep-stiffness",
                            "--offset", "--no-report"], "error: --offset cannot be estimated")]:
        p = run_cli(args, tmp_path)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and message in lines[0], (args, p.stderr)


def test_identify_with_a_new_model_recovers_the_mass_and_without_one_says_it_used_the_thesis_kf(tmp_path):
    rec = _own_stage_record(tmp_path)
    run_cli(["new-model", "--force-constant", str(KF), "--out", "m.toml"], tmp_path, check_rc=0)
    own = run_cli(["identify", "own.csv", "--model", "m.toml", "--json", "--no-report"], tmp_path, check_rc=0)
    d = json.loads(own.stdout)
    assert d["physical"]["mass_kg"] == pytest.approx(M, rel=0.03)
    assert d["physical"]["damping_Ns_per_m"] == pytest.approx(C, rel=0.03)
    assert d["physical"]["stiffness_N_per_m"] == pytest.approx(K, rel=0.03)
    assert not any("thesis rig's force constant" in w for w in d["warnings"]) and "new-model" not in own.stderr
    thesis = run_cli(["identify", "own.csv", "--json", "--no-report"], tmp_path, check_rc=0)
    t = json.loads(thesis.stdout)
    # m = kf kd / b0: with the thesis's 35.14 N/V the mass is 35.14 / 20 times the truth's
    assert t["physical"]["mass_kg"] == pytest.approx(M * 35.14 / KF, rel=0.03)
    note = [w for w in t["warnings"] if "thesis rig's force constant" in w]
    assert len(note) == 1 and "35.14 N/V" in note[0] and "nanocal new-model --force-constant" in note[0] \
        and "--model m.toml" in note[0]
    assert sum("35.14 N/V" in ln for ln in thesis.stderr.splitlines()) == 1  # one line on stderr
    human = run_cli(["identify", "own.csv", "--no-report"], tmp_path, check_rc=0)
    assert "warning: no --model: m, c and k use the thesis rig's force constant kf kd = 35.14 N/V" in human.stderr
    # in Python: the result carries the note (without printing), and not with a model given
    r = nanocal.read_record(rec)
    plain = nanocal.identify(r)
    assert plain.warnings_by_topic["thesis_gain"].startswith("no model given: m, c and k use the thesis rig's")
    assert "nanocal.new_model(force_constant_N_per_V=...)" in plain.warnings_by_topic["thesis_gain"]
    assert "--" not in plain.warnings_by_topic["thesis_gain"]  # the library names no CLI option
    with_own = nanocal.identify(r, model=nanocal.new_model(KF))
    assert "thesis_gain" not in with_own.warnings_by_topic
    assert with_own.physical.mass_kg == pytest.approx(M, rel=0.03)
