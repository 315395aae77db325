"""The diagnosis on data nanocal did not make (issue 13): the development set of an independent truth
simulator and a real measured system, through the CLI in the normal workflow

    nanocal identify identify.csv --out m.toml
    nanocal diagnose measured.csv --model m.toml

Each case must be named exactly (no extra effect), its parameters recovered within 5 % and the final
fit within 0.5 point of the floor: the fit of the true model of truth.json itself on the same record.
The true model is built here from truth.json alone (not by the code under test) and simulated by
nanocal's simulator, except the end mass (the case "resonance"), whose floor is the exact two-mass system,
discretised by scipy; it is named ``coupled_mass`` (CONTRACT revision 4), which the modal sum
``resonance`` could not follow (issue 24). The records are in tests/data/devset
(see its README for their origin).
"""

from __future__ import annotations

import gzip
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.helpers import TEST_DATA, run_cli

DEVSET = TEST_DATA / "devset"
CASES = ["none", "cubic_stiffness", "asymmetric_stiffness", "resonance", "time_delay", "actuator_lag",
         "coulomb_friction", "saturation", "time_delay+cubic_stiffness"]
TOL = 0.05  # relative, on every recovered effect parameter
FLOOR_MARGIN = 0.5  # points of fit %


def unpack(name: str, folder: Path) -> Path:
    """The original CSV of a gzipped development record, in a folder of the user's."""
    src = DEVSET / name
    dst = folder / src.name.replace("/", "_")[: -len(".gz")]
    with gzip.open(src, "rb") as a, open(dst, "wb") as b:
        shutil.copyfileobj(a, b)
    return dst


def fit_percent(y, yhat):  # MATLAB compare's NRMSE fit, written here once more on purpose (an independent check)
    return 100.0 * (1.0 - np.linalg.norm(y - yhat) / np.linalg.norm(y - np.mean(y)))


def truth_model(truth: dict):
    """nanocal's model of the plant truth.json describes (all cases but the end mass)."""
    from nanocal.model import Effect, default_model

    p = truth["plant"]
    assert p["kf_N_per_V"] == 35.14 and p["m_e_kg"] == 0.0
    effects = []
    if p["k_pos_N_per_m"] != p["k_neg_N_per_m"]:
        effects.append(Effect("asymmetric_stiffness", {"stiffness_positive_N_per_m": p["k_pos_N_per_m"],
                                                       "stiffness_negative_N_per_m": p["k_neg_N_per_m"]}))
    if p["errorN_pos"]:
        assert p["errorN_pos"] == p["errorN_neg"]
        c = truth["constants"]
        assert (c["EI"], c["d"], c["L"]) == (0.23, 30000.0, 0.05)  # the flexure constants nanocal's rig has
        effects.append(Effect("cubic_stiffness", {"errorN": p["errorN_pos"]}))
    if p["delay_s"]:
        effects.append(Effect("time_delay", {"delay_s": p["delay_s"]}))
    if p["tau_lag_s"]:
        effects.append(Effect("actuator_lag", {"time_constant_s": p["tau_lag_s"]}))
    if p["Fc_N"]:
        effects.append(Effect("coulomb_friction", {"force_N": p["Fc_N"]}))
    if p["Fmax_N"]:
        effects.append(Effect("saturation", {"limit_A": p["Fmax_N"] / p["kf_N_per_V"]}))
    model = default_model().replace(spring="linear", effects=())
    return model.with_linear(mass_kg=p["m_kg"], damping_Ns_per_m=p["c_Ns_per_m"],
                             stiffness_N_per_m=p["k_pos_N_per_m"]).with_effects(effects)


def two_mass_response(truth: dict, u: np.ndarray, fs: float) -> np.ndarray:
    """The end-mass truth exactly: m x'' = F - c x' - k x - k_e (x - x_e) - c_e (x' - x_e'),
    m_e x_e'' = k_e (x - x_e) + c_e (x' - x_e'), F = kf u held over each sample; the encoder reads x."""
    from scipy.signal import cont2discrete, dlsim

    p = truth["plant"]
    m, c, k, me, ke, ce = (p[n] for n in ("m_kg", "c_Ns_per_m", "k_pos_N_per_m", "m_e_kg", "k_e_N_per_m", "c_e_Ns_per_m"))
    A = np.array([[0, 1, 0, 0], [-(k + ke) / m, -(c + ce) / m, ke / m, ce / m], [0, 0, 0, 1], [ke / me, ce / me, -ke / me, -ce / me]])
    B = np.array([[0], [p["kf_N_per_V"] / m], [0], [0]])
    Ad, Bd, Cd, Dd, _ = cont2discrete((A, B, np.array([[1.0, 0, 0, 0]]), np.zeros((1, 1))), 1.0 / fs, method="zoh")
    _, y, _ = dlsim((Ad, Bd, Cd, Dd, 1.0 / fs), u)
    return y[:, 0]


def best_modal_sum_fit(truth: dict, u: np.ndarray, y: np.ndarray, fs: float) -> float:
    """The fit on the record of the best model the vocabulary's ``resonance`` can express for the end mass:
    the main mode m, c, k plus one mode in parallel (modal sum, a real weight), fitted by scipy's
    least_squares to the exact two-mass response (noise-free), from the truth's small-signal modes."""
    from scipy.optimize import least_squares
    from scipy.signal import cont2discrete, lfilter, ss2tf

    p = truth["plant"]
    kf, target = p["kf_N_per_V"], two_mass_response(truth, u, fs)

    def response(z):
        m, c, k, f, zeta, w = np.exp(z)
        om = 2 * np.pi * f
        A = np.array([[0, 1, 0, 0], [-k / m, -c / m, 0, 0], [0, 0, 0, 1], [0, 0, -om**2, -2 * zeta * om]])
        B = np.array([[0], [kf / m], [0], [w * kf / m]])
        Ad, Bd, Cd, Dd, _ = cont2discrete((A, B, np.array([[1.0, 0, 1, 0]]), np.zeros((1, 1))), 1.0 / fs, method="zoh")
        num, den = ss2tf(Ad, Bd, Cd, Dd)
        return lfilter(num[0], den, u)

    z0 = np.log([p["m_kg"] + p["m_e_kg"], p["c_Ns_per_m"], p["k_pos_N_per_m"], p["small_signal_modes_hz"][1],
                 p["small_signal_damping"][1], p["m_e_kg"] / p["m_kg"]])
    scale = 1.0 / np.std(target)
    z = least_squares(lambda z: (response(z) - target) * scale, z0, diff_step=1e-6).x
    return fit_percent(y, response(z))


def floor(case: str, measured: Path) -> float:
    from nanocal.sim.plant import simulate_open_loop

    truth = json.loads((DEVSET / case / "truth.json").read_text())
    rec = pd.read_csv(measured)
    u, y = rec["voltage_V"].to_numpy(), rec["position_m"].to_numpy()
    if truth["plant"]["m_e_kg"] > 0:
        return fit_percent(y, two_mass_response(truth, u, 1000.0))
    return fit_percent(y, simulate_open_loop(truth_model(truth), u, ideal=True).position_m)


def expected(case: str) -> dict[str, dict[str, float]]:
    """The truth's effects in nanocal's vocabulary: {name: {param: value}}."""
    truth = json.loads((DEVSET / case / "truth.json").read_text())
    out = {}
    for e in truth["effects"]:
        p = e["params"]
        if e["effect"] == "none":
            continue
        out[e["effect"]] = {
            "cubic_stiffness": lambda: {"errorN": p["errorN"]},
            "asymmetric_stiffness": lambda: {"stiffness_positive_N_per_m": p["k_pos"], "stiffness_negative_N_per_m": p["k_neg"]},
            # the end mass on a spring and a damper: coupled_mass (CONTRACT revision 4), exactly
            "resonance": lambda: ({"coupled_mass": {"mass_kg": truth["plant"]["m_e_kg"],
                                                    "stiffness_N_per_m": truth["plant"]["k_e_N_per_m"],
                                                    "damping_Ns_per_m": truth["plant"]["c_e_Ns_per_m"]}}),
            "time_delay": lambda: {"delay_s": p["delay_s"]},
            "actuator_lag": lambda: {"time_constant_s": p["tau_s"]},
            "coulomb_friction": lambda: {"force_N": p["Fc_N"]},
            "saturation": lambda: {"limit_A": p["I_max_A"]},
        }[e["effect"]]()
    if "resonance" in out:
        out = out.pop("resonance")
    return out


@pytest.mark.parametrize("case", CASES)
def test_devset_case_named_exactly_at_the_floor(case, tmp_path):
    ident = unpack(f"{case}/identify.csv.gz", tmp_path)
    meas = unpack(f"{case}/measured.csv.gz", tmp_path)
    r = run_cli(["identify", ident, "--out", tmp_path / "m.toml", "--report-dir", tmp_path / "rid", "--json"])
    assert r.returncode == 0, r.stderr
    r = run_cli(["diagnose", meas, "--model", tmp_path / "m.toml", "--out", tmp_path / "d.toml",
                 "--report-dir", tmp_path / "rdg", "--json"])
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    want = expected(case)
    found = {e["effect"]: e["params"] for e in out["effects"]}
    assert sorted(e["effect"] for e in out["effects"]) == sorted(want), out["effects"]
    for name, params in want.items():
        for key, value in params.items():
            assert found[name][key] == pytest.approx(value, rel=TOL), (name, key)
    fl = floor(case, meas)
    assert out["fit_percent"]["after"] >= fl - FLOOR_MARGIN, (out["fit_percent"], fl)
    if case == "resonance":  # the end mass: exactly, above the best the modal sum can do (issue 24's 99.815 %)
        truth = json.loads((DEVSET / case / "truth.json").read_text())
        rec = pd.read_csv(meas)
        best = best_modal_sum_fit(truth, rec["voltage_V"].to_numpy(), rec["position_m"].to_numpy(), 1000.0)
        assert out["fit_percent"]["after"] >= fl - 0.05 > best, (out["fit_percent"], best, fl)
    if not want:  # nothing missing: the model is left as it was
        assert out["fit_percent"]["after"] == out["fit_percent"]["before"]


def test_silverbox_names_the_cubic_stiffness_and_predicts_held_out_data(tmp_path):
    """The real Silverbox (an electronic Duffing oscillator): cubic_stiffness named, and the held-out
    blocks simulated with an RMS error under 2 mV (linear models reach about 13-14 mV)."""
    rec = unpack("silverbox/schroeder80mV.csv.gz", tmp_path)
    common = ("--generic", "--intersample", "foh", "--json")
    r = run_cli(["identify", rec, "--out", tmp_path / "m.toml", "--report-dir", tmp_path / "rid", *common])
    assert r.returncode == 0, r.stderr
    r = run_cli(["diagnose", rec, "--model", tmp_path / "m.toml", "--out", tmp_path / "d.toml",
                 "--report-dir", tmp_path / "rdg", *common])
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    names = [e["effect"] for e in out["effects"]]
    assert names[0] == "cubic_stiffness"
    held = out["held_out"]
    assert held["rms_error_after"] < 2e-3
    assert held["rms_error_before"] > 5 * held["rms_error_after"]
    # the same number from the model file, simulated on the held-out samples the JSON names
    from nanocal.model import load
    from nanocal.sim.plant import simulate_open_loop

    model = load(tmp_path / "d.toml")
    df = pd.read_csv(rec)
    y = df["position_m"].to_numpy()
    yhat = simulate_open_loop(model, df["voltage_V"].to_numpy(), ideal=True, intersample="foh").position_m
    mask = np.zeros(y.size, bool)
    for a, b in held["records"][0]["samples"]:
        mask[a:b] = True
    assert 0.25 < mask.mean() < 0.35
    assert math.sqrt(np.mean((y - yhat)[mask] ** 2)) == pytest.approx(held["rms_error_after"], rel=1e-6)

