"""Tests of nanocal.flexure against the thesis's printed numbers and closed forms."""

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nanocal import flexure as fl
from nanocal.errors import InputError
from nanocal.model import THEORETICAL_LAW, ForceLaw, LawSide, default_model
from tests.helpers import REPO

MODEL = default_model()
FX = MODEL.flexure
LAW = MODEL.force_law
MM = 1e-3


def rel(a, b):
    return abs(a - b) / abs(b)


# ---- force law --------------------------------------------------------------------------------


def test_appendix_a_constants():
    # Appendix A: d = 3e4, I = 3.33 mm^4, k_XYZ = 13248 N/m; 48 E I/L^3 = 88320 N/m by hand
    assert FX.d == pytest.approx(3e4)
    assert FX.second_moment_m4 == pytest.approx(3.333e-12, rel=1e-3)
    assert FX.k_xyz_N_per_m == pytest.approx(13248.0)
    assert FX.k_cbpm_N_per_m == pytest.approx(48 * 69e9 * 0.04e-9 / 12 / 0.05**3)


def test_elastic_force_closed_form_and_theoretical_law():
    # eq. 3.18 typed out independently with Appendix A numbers
    E, I, L, d, kxyz = 69e9, 0.04 * 1e-9 / 12, 0.05, 3e4, 13248.0
    x = np.array([-1.5e-3, -0.3e-3, 0.0, 0.2e-3, 1e-3])
    expected = (48 * E * I / L**3 + kxyz) * x + 2.88 * E * I * x**3 / (L**5 / d + L**3 / 700 * x**2)
    np.testing.assert_allclose(fl.elastic_force(x, FX, THEORETICAL_LAW), expected, rtol=1e-12)
    assert isinstance(fl.elastic_force(1e-3, FX, THEORETICAL_LAW), float)


def test_elastic_force_uses_side_of_law():
    x = 0.5e-3
    pos = fl.elastic_force(x, FX, LAW)
    neg = fl.elastic_force(-x, FX, LAW)
    k0 = FX.k_cbpm_N_per_m + FX.k_xyz_N_per_m
    cubic = FX.EI_Nm2 * x**3 / (FX.cubic_denominator_m5 + FX.cubic_x2_coefficient_m3 * x**2)
    assert pos == pytest.approx((k0 + 25432.0) * x + 1.6 * cubic)
    assert neg == pytest.approx(-((k0 + 21900.0) * x + 1.18 * cubic))


def test_printed_force_values_sec_5_1():
    # the misprinted 0.817 mm gives 122.8 N; 0.8717 mm gives the 133.8 N continuous force
    assert fl.elastic_force(0.817e-3, FX, LAW) == pytest.approx(122.8, abs=0.05)
    assert fl.elastic_force(0.8717e-3, FX, LAW) == pytest.approx(133.805, abs=0.01)
    assert fl.elastic_force(1.8473e-3, FX, LAW) == pytest.approx(445.00, abs=0.05)
    assert fl.elastic_force(-0.92115e-3, FX, LAW) == pytest.approx(-133.805, abs=0.01)
    assert fl.elastic_force(-2.0075e-3, FX, LAW) == pytest.approx(-445.03, abs=0.05)
    assert fl.elastic_force(0.8867e-3, FX, THEORETICAL_LAW) == pytest.approx(133.803, abs=0.01)
    assert fl.elastic_force(-1.6577e-3, FX, THEORETICAL_LAW) == pytest.approx(-445.01, abs=0.05)


@pytest.mark.parametrize("law", [LAW, THEORETICAL_LAW, ForceLaw(LawSide(-5e3, 0.4), LawSide(3e4, 5.0))])
def test_stiffness_is_derivative_of_force(law):
    x = np.concatenate([np.linspace(-3e-3, -1e-5, 40), np.linspace(1e-5, 3e-3, 40)])
    h = 1e-8
    numerical = (fl.elastic_force(x + h, FX, law) - fl.elastic_force(x - h, FX, law)) / (2 * h)
    np.testing.assert_allclose(fl.stiffness(x, FX, law), numerical, rtol=1e-6)


def test_stiffness_theoretical_is_eq_3_19():
    E, I, L, d, kxyz = 69e9, 0.04 * 1e-9 / 12, 0.05, 3e4, 13248.0
    X = 1.2e-3
    D = L**5 / d + L**3 / 700 * X**2
    printed = 48 * E * I / L**3 + kxyz + 8.64 * E * I * X**2 / D - 5.76 * E * I * L**3 * X**4 / (700 * D**2)
    assert fl.stiffness(X, FX, THEORETICAL_LAW) == pytest.approx(printed, rel=1e-12)
    assert fl.stiffness(0.0, FX, THEORETICAL_LAW) == pytest.approx(48 * E * I / L**3 + kxyz)


def test_natural_frequency_of_linear_model():
    # eq. 3.4: sqrt(129460/1.824) = 266.413 rad/s = 42.40 Hz
    wn = MODEL.linear.natural_frequency_rad_s
    assert wn == pytest.approx(266.413, abs=1e-3)
    assert wn / (2 * math.pi) == pytest.approx(42.40, abs=0.005)


# ---- stress limit -------------------------------------------------------------------------------


def test_max_stress_closed_form():
    # eq. 3.14 typed out: x = X/L
    E, T, L, U, d = 69e9, 1e-3, 0.05, 0.04, 3e4
    I, A = U * T**3 / 12, U * T
    X = 1.3e-3
    x = X / L
    den = 1 / d + x**2 / 700
    expected = (6 * x + 0.06 * x**3 / den) * E * T / (2 * L) + 0.6 * x**2 / den * E * I / (A * L**2)
    assert fl.max_stress(X, FX) == pytest.approx(expected, rel=1e-12)
    assert fl.max_stress(-X, FX) == pytest.approx(expected, rel=1e-12)
    # small displacements: pure bending of a guided beam, sigma = 3 E T X / L^2
    assert fl.max_stress(1e-7, FX) == pytest.approx(3 * E * T * 1e-7 / L**2, rel=1e-4)


def test_stress_limited_range():
    xs = fl.stress_limited_range(FX)
    assert fl.max_stress(xs, FX) == pytest.approx(276e6, rel=1e-9)
    assert xs == pytest.approx(1.8924e-3, rel=1e-4)  # eq. 3.14 with Appendix A (thesis: 3.1353 mm)
    # only the ratio T/L enters; U (and so W, H or the XYZ beam in its place) cancels
    import dataclasses

    assert fl.stress_limited_range(dataclasses.replace(FX, cbpm_sheet_width_m=0.06)) == pytest.approx(xs)
    mr = fl.mechanical_range(FX)
    assert mr.stress_limit_m == pytest.approx(xs)
    assert mr.safe_range_m == pytest.approx(0.7 * xs)
    # the thesis's own safety arithmetic: 3.1353 mm * 0.7 rounds to its 2.2 mm
    assert round(fl.THESIS_PRINTED_STRESS_RANGE_M * 0.7 / MM, 1) == 2.2


# ---- actuator range ------------------------------------------------------------------------------


def test_actuator_range_tuned_law():
    pos, neg = fl.actuator_range(FX, LAW, fl.CONTINUOUS_FORCE_N)
    assert pos == pytest.approx(0.8717e-3, rel=1e-3)
    assert neg == pytest.approx(-0.9211e-3, rel=1e-3)
    pos, neg = fl.actuator_range(FX, LAW, fl.PEAK_FORCE_N)
    assert pos == pytest.approx(1.8473e-3, rel=1e-3)
    assert neg == pytest.approx(-2.0074e-3, rel=1e-3)


def test_actuator_range_theoretical_law():
    for force, printed in ((133.8, 0.8867e-3), (445.0, 1.6577e-3)):
        pos, neg = fl.actuator_range(FX, THEORETICAL_LAW, force)
        assert pos == pytest.approx(printed, rel=1e-3)
        assert neg == pytest.approx(-printed, rel=1e-3)


def test_force_constants():
    assert fl.CONTINUOUS_FORCE_N == 133.8
    assert fl.PEAK_FORCE_N == 445.0


def test_range_report_contract():
    rep = fl.range_report(MODEL, "model")
    json.dumps(rep)  # plain JSON
    assert set(rep) >= {"mechanical_range_m", "safe_range_m", "actuator_range_m"}
    for kind in ("continuous", "peak"):
        for side in ("positive", "negative"):
            assert type(rep["actuator_range_m"][kind][side]) is float
        assert rep["actuator_range_m"][kind]["negative"] < 0 < rep["actuator_range_m"][kind]["positive"]
    assert rep["actuator_range_m"]["peak"]["positive"] == pytest.approx(1.8473e-3, rel=1e-3)
    assert rep["safe_range_m"] == pytest.approx(0.7 * rep["mechanical_range_m"])
    assert rep["law"]["negative"] == {"errorL": 21900.0, "errorN": 1.18}
    theo = fl.range_report(MODEL, "theoretical")
    assert theo["law"]["positive"] == {"errorL": 0.0, "errorN": 2.88}
    assert theo["actuator_range_m"]["continuous"]["negative"] == pytest.approx(-0.8867e-3, rel=1e-3)
    with pytest.raises(InputError, match="law_name must be one of model, theoretical, got 'tuned'") as exc:
        fl.range_report(MODEL, "tuned")
    from nanocal.commands._common import PARAMETER_FLAGS, reword

    assert exc.value.parameter == "law_name"
    assert str(reword(exc.value, PARAMETER_FLAGS)).startswith("--law must be one of")


# ---- Duffing -------------------------------------------------------------------------------------


COEF = fl.duffing_coefficients(MODEL)
KF = MODEL.linear.gain_N_per_V


def test_duffing_coefficients_closed_form():
    m, c = 1.824, 22.353
    zeta, alpha, beta, gpn = COEF
    assert zeta == pytest.approx(c / m)
    assert alpha == pytest.approx((88320.0 + 13248.0 + 0.5 * (25432.0 + 21900.0)) / m)
    EI, d, L = 69e9 * 0.04e-9 / 12, 3e4, 0.05
    assert beta == pytest.approx(0.5 * (1.6 + 1.18) * EI * d / L**5 / m)
    assert gpn == pytest.approx(1 / m)
    theo = fl.duffing_coefficients(MODEL, THEORETICAL_LAW)
    assert theo.alpha == pytest.approx((88320.0 + 13248.0) / m)


def _residual(omega, A, F0, zeta, alpha, beta, gpn):
    g = F0 * gpn
    return ((omega**2 - alpha - 0.75 * beta * A**2) ** 2 + (zeta * omega) ** 2) * A**2 - g**2


def test_duffing_small_force_peak_and_single_branch():
    F0 = KF * 0.01
    assert F0 == pytest.approx(0.3514)
    w = np.linspace(200.0, 330.0, 13001)
    A = fl.duffing_amplitudes(w, F0, *COEF)
    assert A.shape == (w.size, 3)
    assert np.all(np.isfinite(A[:, 0])) and np.all(np.isnan(A[:, 1:]))
    peak = w[np.argmax(A[:, 0])]
    assert rel(peak, 262.3) < 0.005
    assert fl.duffing_fold_points(F0, *COEF).size == 0
    g = F0 * COEF.gamma_per_N
    np.testing.assert_allclose(_residual(w, A[:, 0], F0, *COEF) / g**2, 0.0, atol=1e-8)


def test_duffing_matches_time_integration():
    # independent check: integrate eq. 3.20 at 0.01 V and measure the steady amplitude
    zeta, alpha, beta, gpn = COEF
    F0, w = KF * 0.01, 250.0
    g = F0 * gpn
    sol = solve_ivp(
        lambda t, s: [s[1], g * math.cos(w * t) - zeta * s[1] - alpha * s[0] - beta * s[0] ** 3],
        (0.0, 1.5), [0.0, 0.0], rtol=1e-9, atol=1e-13, dense_output=True, method="DOP853",
    )
    t = np.linspace(1.2, 1.5, 6001)
    amp = 0.5 * np.ptp(sol.sol(t)[0])
    assert amp == pytest.approx(fl.duffing_amplitudes([w], F0, *COEF)[0, 0], rel=2e-3)


@pytest.mark.parametrize("F0", [KF * 5.7, 201.5])
def test_duffing_hysteresis_at_5_7_V(F0):
    folds = fl.duffing_fold_points(F0, *COEF)
    assert folds.size == 2
    lo, hi = folds
    assert math.sqrt(COEF.alpha) < lo < hi
    inside = np.linspace(lo, hi, 50)[1:-1]
    A_in = fl.duffing_amplitudes(inside, F0, *COEF)
    assert np.all(np.isfinite(A_in))
    assert np.all(np.diff(A_in, axis=1) > 0)
    outside = np.concatenate([np.linspace(50.0, lo * 0.999, 40), np.linspace(hi * 1.001, 3 * hi, 40)])
    A_out = fl.duffing_amplitudes(outside, F0, *COEF)
    assert np.all(np.isfinite(A_out[:, 0])) and np.all(np.isnan(A_out[:, 1:]))
    g = F0 * COEF.gamma_per_N
    for A, w in ((A_in, inside), (A_out, outside)):
        ok = np.isfinite(A)
        res = _residual(np.broadcast_to(w[:, None], A.shape)[ok], A[ok], F0, *COEF)
        np.testing.assert_allclose(res / g**2, 0.0, atol=1e-6)
    # independent root count with numpy.roots (cubic in A^2) just inside and outside each fold
    zeta, alpha, beta, _ = COEF
    for wf in folds:
        for w, n in ((wf * (1 - 1e-6), 1 if wf == lo else 3), (wf * (1 + 1e-6), 3 if wf == lo else 1)):
            p = w**2 - alpha
            r = np.roots([9 / 16 * beta**2, -1.5 * p * beta, p**2 + (zeta * w) ** 2, -(g**2)])
            real = r[np.abs(r.imag) <= 1e-9 * np.abs(r)]
            assert real.size == n
            assert np.all(real.real > 0)
    # at a fold two branches meet
    A_lo = fl.duffing_amplitudes([lo * (1 + 1e-9)], F0, *COEF)[0]
    A_hi = fl.duffing_amplitudes([hi * (1 - 1e-9)], F0, *COEF)[0]
    assert rel(A_lo[1], A_lo[0]) < 1e-2
    assert rel(A_hi[2], A_hi[1]) < 1e-2


def test_duffing_linear_limit():
    zeta, alpha, _, gpn = COEF
    w = np.array([100.0, 262.0, 400.0])
    A = fl.duffing_amplitudes(w, 1.0, zeta, alpha, 0.0, gpn)
    np.testing.assert_allclose(A[:, 0], gpn / np.sqrt((alpha - w**2) ** 2 + (zeta * w) ** 2))
    assert fl.duffing_fold_points(1.0, zeta, alpha, 0.0, gpn).size == 0


# ---- encoder (eq. 6.1) -----------------------------------------------------------------------------


def test_encoder_frequency_limit():
    assert fl.encoder_frequency_limit(1e-3) == pytest.approx(0.135 / 4e-3)
    # no limit under 1 kHz below 33 um, none under Nyquist (500 Hz) below 67 um
    assert fl.encoder_frequency_limit(33e-6) > 1000.0
    assert fl.encoder_frequency_limit(34e-6) < 1000.0
    assert fl.encoder_frequency_limit(67e-6) > 500.0
    assert fl.encoder_frequency_limit(68e-6) < 500.0
    np.testing.assert_allclose(fl.encoder_frequency_limit(np.array([1e-5, 2e-5]), 0.2), [5000.0, 2500.0])


# ---- cross-coupling (chapter 7) -------------------------------------------------------------------


def test_cross_coupling_force_eq_7_5():
    assert fl.cross_coupling_force(1e-3, 2e-3, FX) == pytest.approx(5.758, abs=5e-4)
    assert fl.cross_coupling_force(1e-3, 0.0, FX) == 0.0
    assert fl.cross_coupling_force(-1e-3, 2e-3, FX) == pytest.approx(-5.758, abs=5e-4)


def test_eq_7_4_is_difference_of_eq_7_1():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.06, 0.06, (2, 200))
    t = 0.02
    diff = fl.xyz_actuation_force_normalised(x, y, 0.0, t) - fl.xyz_actuation_force_normalised(x, 0.0, 0.0, t)
    np.testing.assert_allclose(fl.cross_coupling_force_normalised(x, y, t), diff, rtol=1e-9, atol=1e-12)


def test_eq_7_1_linear_term_is_k_xyz():
    # small x: f_x -> 288 x, i.e. 24 * 12 E I/l^3 = k_XYZ of eq. 3.17 in actual terms
    x = 1e-7
    assert fl.xyz_actuation_force_normalised(x, 0.0, 0.0, 0.02) == pytest.approx(288 * x, rel=1e-6)
    EI_l3 = FX.youngs_modulus_Pa * FX.xyz_second_moment_m4 / FX.xyz_beam_length_m**3
    assert 288 * EI_l3 == pytest.approx(FX.k_xyz_N_per_m)


# ---- Table 7.1 -----------------------------------------------------------------------------------


def test_table_7_1():
    df = fl.load_table_7_1()
    assert list(df.columns) == ["x_m", "slope_N_per_m", "intercept_N", "R", "delta_F_at_y2mm_N"]
    assert len(df) == 16
    expected_x_mm = [1, 0.9, 0.8, 0.6, 0.4, 0.2, 0.1, 0.05]
    np.testing.assert_allclose(df.x_m, np.array(expected_x_mm + [-v for v in expected_x_mm]) * MM)
    # spot checks of the transcription
    row = df.iloc[0]
    assert (row.slope_N_per_m, row.intercept_N, row.R, row.delta_F_at_y2mm_N) == (1370, 172.49, 0.96, 2.74)
    row = df.iloc[8]
    assert (row.slope_N_per_m, row.intercept_N, row.R, row.delta_F_at_y2mm_N) == (-1740, -154.48, 0.93, 3.48)
    # dF at Y = 2 mm is 2 * slope[N/mm] in magnitude, within the table's rounding
    np.testing.assert_allclose(df.delta_F_at_y2mm_N, np.abs(df.slope_N_per_m) * 2 * MM, atol=0.006)
    assert df.R.between(0, 1).all()
    assert (np.sign(df.slope_N_per_m) == np.sign(df.x_m)).all()
    assert (np.sign(df.intercept_N) == np.sign(df.x_m)).all()


def test_table_7_1_shipped_copy_matches_data_folder():
    root = REPO
    data = root / "data" / "table_7_1.csv"
    if not data.exists():
        pytest.skip("data/ folder not present (installed package)")
    assert data.read_text() == (root / "nanocal" / "resources" / "table_7_1.csv").read_text()
