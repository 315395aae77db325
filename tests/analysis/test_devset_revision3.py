"""The diagnosis beyond its catalogue on the development set (issue 24): the devset's cubic_damping (a
force term) and drive_friction_offset (a drive with no spring, in closed loop), through the CLI in the
normal workflow. Apart from test_devset.py so that the two modules run on different workers."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from tests.analysis.test_devset import DEVSET, TOL, fit_percent, unpack
from tests.helpers import run_cli




def _revision3_floor(model, meas: Path, generic: bool) -> float:
    """The fit of the true model of truth.json (built here, simulated by nanocal's simulator) on the record."""
    from nanocal.sim.plant import simulate_open_loop

    rec = pd.read_csv(meas)
    u, y = rec["voltage_V"].to_numpy(), rec["position_m"].to_numpy()
    return fit_percent(y, simulate_open_loop(model, u, ideal=True).position_m)


def test_cubic_damping_is_named_as_a_v3_force_term_at_the_floor(tmp_path):
    """A damping force c3 v^3 (outside the catalogue): the v^3 term of the force-term library, and
    nothing else (no linear_mismatch), with c3 within 5 % and the fit at its floor."""
    from nanocal.model import Effect, default_model

    truth = json.loads((DEVSET / "cubic_damping" / "truth.json").read_text())
    p = truth["plant"]
    ident, meas = unpack("cubic_damping/identify.csv.gz", tmp_path), unpack("cubic_damping/measured.csv.gz", tmp_path)
    run_cli(["identify", ident, "--out", tmp_path / "m.toml", "--no-report"], check_rc=0)
    r = run_cli(["diagnose", meas, "--model", tmp_path / "m.toml", "--out", tmp_path / "d.toml", "--no-report", "--json"],
                check_rc=0)
    out = json.loads(r.stdout)
    assert [(e["effect"], e["params"].get("term")) for e in out["effects"]] == [("force_term", "v^3")], out["effects"]
    term = out["effects"][0]
    assert term["params"]["coefficient"] == pytest.approx(p["c3_Ns3_per_m3"], rel=TOL)
    assert "cubic damping" in term["meaning"]
    true_model = default_model().replace(spring="linear", effects=()).with_linear(
        mass_kg=p["m_kg"], damping_Ns_per_m=p["c_Ns_per_m"], stiffness_N_per_m=p["k_N_per_m"]).with_effects(
        [Effect("force_term", {"term": "v^3", "coefficient": p["c3_Ns3_per_m3"]})])
    fl = _revision3_floor(true_model, meas, False)
    assert out["fit_percent"]["after"] >= fl - 0.1, (out["fit_percent"], fl)
    assert out["remaining"]["structured"] is False, out["remaining"]
    # the diagnosed model file holds the term and simulates it
    from nanocal.model import load

    assert [e.params["term"] for e in load(tmp_path / "d.toml").effects if e.name == "force_term"] == ["v^3"]


#: drives without a spring, in closed loop: the development set's, and one of another simulator of ours
#: (tests/data/independent_drive, its README) with other numbers in every respect
DRIVES = {"devset": "drive_friction_offset", "independent": "../independent_drive"}


@pytest.mark.parametrize("drive", ["devset", pytest.param("independent", marks=pytest.mark.slow)])  # (CI's time)
def test_drive_without_spring_in_closed_loop_names_friction_and_a_constant_force(drive, tmp_path):
    """A carriage on a rail (k = 0) run in a PD loop, --generic: identify gives b0 / (s^2 + a1 s), diagnose
    names coulomb_friction and a constant force_term (the cable's pull, negative: towards +x), both
    within 5 % of the truth in the model's force units (kf kd of the model against the drive's N/V),
    m and c too, and the fit at its floor."""
    from nanocal.model import Effect, default_model

    folder = DRIVES[drive]
    truth = json.loads((DEVSET / folder / "truth.json").read_text())
    p = truth["plant"]
    ident = unpack(f"{folder}/identify.csv.gz", tmp_path)
    meas = unpack(f"{folder}/measured.csv.gz", tmp_path)
    r = run_cli(["identify", ident, "--generic", "--out", tmp_path / "m.toml", "--no-report", "--json"], check_rc=0)
    ident_out = json.loads(r.stdout)
    assert ident_out["physical"]["stiffness_N_per_m"] == 0.0 and ident_out["transfer_function"]["den"][2] == 0.0
    r = run_cli(["diagnose", meas, "--generic", "--model", tmp_path / "m.toml", "--out", tmp_path / "d.toml",
                 "--no-report", "--json"], check_rc=0)
    out = json.loads(r.stdout)
    names = sorted((e["effect"], e["params"].get("term")) for e in out["effects"])
    assert names == [("coulomb_friction", None), ("force_term", "1")], out["effects"]
    from nanocal.model import load

    diagnosed = load(tmp_path / "d.toml")
    scale = diagnosed.linear.gain_N_per_V / p["kf_N_per_V"]  # the model's force unit per newton of the drive
    found = {e["effect"]: e["params"] for e in out["effects"]}
    assert found["coulomb_friction"]["force_N"] == pytest.approx(p["Fc_N"] * scale, rel=TOL)
    assert found["force_term"]["coefficient"] == pytest.approx(-p["F0_N"] * scale, rel=TOL)
    assert diagnosed.linear.mass_kg == pytest.approx(p["m_kg"] * scale, rel=TOL)
    assert diagnosed.linear.damping_Ns_per_m == pytest.approx(p["c_Ns_per_m"] * scale, rel=TOL)
    assert diagnosed.linear.stiffness_N_per_m == 0.0
    base = default_model().replace(spring="linear", effects=()).with_linear(
        mass_kg=p["m_kg"] * scale, damping_Ns_per_m=p["c_Ns_per_m"] * scale, stiffness_N_per_m=0.0)
    true_model = base.with_effects([Effect("coulomb_friction", {"force_N": p["Fc_N"] * scale}),
                                    Effect("force_term", {"term": "1", "coefficient": -p["F0_N"] * scale})])
    fl = _revision3_floor(true_model, meas, True)
    assert out["fit_percent"]["after"] >= fl - 0.1, (out["fit_percent"], fl)
