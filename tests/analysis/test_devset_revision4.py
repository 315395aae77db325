"""The diagnosis beyond static forces on the development set's revision-4 cases (issue 33), through the CLI
in the normal workflow (identify identify.csv, diagnose measured.csv with that model): the records come from
an independent truth simulator (tests/data/devset/README.md), their floors from its truth.json."""

from __future__ import annotations

import json

import pytest

from tests.analysis.test_devset import DEVSET, unpack
from tests.helpers import run_cli

PARAM_TOL = 0.10  # relative, the acceptance on every recovered parameter
FLOOR_POINTS = 0.1  # the fit within this many points of the truth's floor


def _run(case: str, tmp_path, generic: bool = False) -> tuple[dict, dict]:
    truth = json.loads((DEVSET / case / "truth.json").read_text())
    g = ["--generic"] if generic else []
    ident, meas = unpack(f"{case}/identify.csv.gz", tmp_path), unpack(f"{case}/measured.csv.gz", tmp_path)
    run_cli(["identify", ident, *g, "--out", tmp_path / "m.toml", "--no-report"], check_rc=0)
    r = run_cli(["diagnose", meas, *g, "--model", tmp_path / "m.toml", "--out", tmp_path / "d.toml", "--no-report",
                 "--json"], check_rc=0)
    return json.loads(r.stdout), truth


def _at_floor(out: dict, truth: dict) -> None:
    floor = truth["floor_fit_percent"]
    assert out["fit_percent"]["after"] >= floor - FLOOR_POINTS, (out["fit_percent"], floor)
    assert out["remaining"]["structured"] is False, out["remaining"]
    assert out["cost"]["simulations"] <= 400, out["cost"]  # issue 27's bound


def test_hysteresis_is_named_with_its_stiffness_and_saturation(tmp_path):
    """A Bouc-Wen force: `hysteresis` alone, alpha and the saturation force alpha / (beta (gamma + delta))
    within 10 %, the elastic stiffness refitted to the spring's (small-signal stiffness less alpha)."""
    out, truth = _run("hysteresis", tmp_path)
    assert [e["effect"] for e in out["effects"]] == ["hysteresis"], out["effects"]
    p, t = out["effects"][0]["params"], truth["effects"][0]["params"]
    assert p["alpha_N_per_m"] == pytest.approx(t["alpha_N_per_m"], rel=PARAM_TOL)
    sat = p["alpha_N_per_m"] / (p["beta_per_m"] * (p["gamma"] + p["delta"]))
    assert sat == pytest.approx(t["saturation_force_N"], rel=PARAM_TOL)
    from nanocal.model import load

    assert load(tmp_path / "d.toml").linear.stiffness_N_per_m == pytest.approx(truth["plant"]["k_elastic_N_per_m"],
                                                                               rel=PARAM_TOL)
    _at_floor(out, truth)


def test_force_constant_variation_is_named_with_its_slope_and_curvature(tmp_path):
    """kf(x) = kf (1 + a1 x + a2 x^2): `force_constant_variation` alone (not a stiffness), a1 and a2 within 10 %."""
    out, truth = _run("force_constant_variation", tmp_path)
    assert [e["effect"] for e in out["effects"]] == ["force_constant_variation"], out["effects"]
    p, t = out["effects"][0]["params"], truth["effects"][0]["params"]
    assert p["slope_per_m"] == pytest.approx(t["slope_per_m"], rel=PARAM_TOL)
    assert p["curvature_per_m2"] == pytest.approx(t["curvature_per_m2"], rel=PARAM_TOL)
    _at_floor(out, truth)


def test_sensor_drift_is_a_disturbance_and_no_plant_effect(tmp_path):
    """A drift of the measured position: no plant effect, one `sensor_drift` disturbance with the truth's rate,
    settling amplitude and time constant within 10 %; not stored in the model file."""
    out, truth = _run("sensor_drift", tmp_path)
    assert out["effects"] == [], out["effects"]
    assert [d["kind"] for d in out["disturbances"]] == ["sensor_drift"], out["disturbances"]
    p, t = out["disturbances"][0]["params"], truth["effects"][0]["params"]
    for key in ("rate_m_per_s", "settling_amplitude_m", "settling_time_constant_s"):
        assert p[key] == pytest.approx(t[key], rel=PARAM_TOL), key
    assert "sensor_drift" not in (tmp_path / "d.toml").read_text()
    _at_floor(out, truth)


def test_stribeck_drive_is_named_stribeck_friction(tmp_path):
    """A drive with Stribeck friction (--generic, closed loop): `stribeck_friction` alone (it replaces the
    Coulomb friction found first), Fs / Fc and vs within 10 % (Fc and Fs themselves are in the model's force
    units: their ratio and the speed are the truth's whatever the units)."""
    out, truth = _run("stribeck_drive", tmp_path, generic=True)
    assert [e["effect"] for e in out["effects"]] == ["stribeck_friction"], out["effects"]
    p, t = out["effects"][0]["params"], truth["effects"][0]["params"]
    assert p["static_force_N"] / p["coulomb_force_N"] == pytest.approx(t["static_force_N"] / t["coulomb_force_N"],
                                                                      rel=PARAM_TOL)
    assert p["stribeck_velocity_m_per_s"] == pytest.approx(t["stribeck_velocity_m_per_s"], rel=PARAM_TOL)


def test_the_drift_is_drawn_and_left_out_of_the_diagnosed_model(tmp_path):
    """In-process on the same records: the report's drift figure is there, and the diagnosed model simulates the
    plant alone (the fit after holds the drift, the model without it falls back to the drift-free fit)."""
    import nanocal
    from nanocal.analysis.diagnose.fit import model_fit_percent
    from nanocal.records import read

    ident, meas = unpack("sensor_drift/identify.csv.gz", tmp_path), unpack("sensor_drift/measured.csv.gz", tmp_path)
    model = nanocal.identify(read(ident)).model
    d = nanocal.diagnose([read(meas)], model)
    assert "sensor_drift" in [f.name for f in d.figures()]
    truth = json.loads((DEVSET / "sensor_drift" / "truth.json").read_text())
    assert model_fit_percent(d.model, [read(meas)]) < truth["fit_without_drift_percent"] + 0.5 < d.fit_percent["after"]
