"""Thesis physics of the CBPM + XYZ flexure as plain functions over numpy arrays (SI units).

- ``elastic_force`` / ``stiffness``: the force law of eq. 5.3 per direction (eq. 3.18 with the
  theoretical law) and its exact derivative (eq. 3.19 with errorL/errorN);
- ``max_stress`` / ``stress_limited_range`` / ``mechanical_range``: the yield limit of eq. 3.14;
- ``actuator_range``: where the voice coil's continuous or peak force is used up (sec. 5.1);
- ``range_report``: the dict of the ``range`` command (CONTRACT.md);
- ``duffing_*``: the harmonic-balance frequency response of eq. 3.21/3.22;
- ``encoder_frequency_limit``: eq. 6.1;
- ``cross_coupling_force`` and the normalised FBCM forces: eq. 7.1/7.4/7.5;
- ``load_table_7_1``: the measured cross-coupling of Table 7.1.

Positions are in metres, forces in newtons, stresses in pascals, frequencies in rad/s unless a
name says Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import brentq

from nanocal.errors import InputError
from nanocal.model import THEORETICAL_LAW, Flexure, ForceLaw, LawSide, StageModel

__all__ = ["CONTINUOUS_FORCE_N", "PEAK_FORCE_N", "THESIS_PRINTED_STRESS_RANGE_M", "LAW_NAMES", "elastic_force",
           "stiffness", "max_stress", "stress_limited_range", "MechanicalRange", "mechanical_range",
           "actuator_range", "range_report", "ENCODER_TABLE_AMPLITUDES_M", "DuffingCoefficients",
           "duffing_coefficients", "duffing_amplitudes", "duffing_fold_points", "encoder_frequency_limit",
           "xyz_actuation_force_normalised", "cross_coupling_force_normalised", "cross_coupling_force",
           "load_table_7_1"]

# Table 2.1 (LA30-48-000A voice coil)
CONTINUOUS_FORCE_N = 133.8
PEAK_FORCE_N = 445.0

# sec. 3.2.4 prints this stress-limited range; eq. 3.14 with Appendix A gives about 1.892 mm.
THESIS_PRINTED_STRESS_RANGE_M = 3.1353035e-3

LAW_NAMES = ("model", "theoretical")


# ---- force law and stiffness ---------------------------------------------------------------


def _side_arrays(x: np.ndarray, law: ForceLaw) -> tuple[np.ndarray, np.ndarray]:
    """errorL [N/m] and errorN [-] for each element of x (positive side for x >= 0)."""
    pos = x >= 0
    errL = np.where(pos, law.positive.errorL_N_per_m, law.negative.errorL_N_per_m)
    errN = np.where(pos, law.positive.errorN, law.negative.errorN)
    return errL, errN


def elastic_force(x_m, flexure: Flexure, law: ForceLaw = THEORETICAL_LAW):
    """Elastic force of the flexure [N] at displacement ``x_m`` [m] (scalar or array).

    eq. 5.3 with the law's positive side for x >= 0 and negative side for x < 0; with
    ``THEORETICAL_LAW`` (errorL = 0, errorN = 2.88) this is eq. 3.18.
    """
    x = np.asarray(x_m, dtype=float)
    errL, errN = _side_arrays(x, law)
    k_lin = flexure.k_cbpm_N_per_m + flexure.k_xyz_N_per_m + errL
    den = flexure.cubic_denominator_m5 + flexure.cubic_x2_coefficient_m3 * x**2
    f = k_lin * x + errN * flexure.EI_Nm2 * x**3 / den  # eq. 5.3
    return f if f.ndim else float(f)


def stiffness(x_m, flexure: Flexure, law: ForceLaw = THEORETICAL_LAW):
    """Tangent stiffness dF/dx [N/m] of ``elastic_force`` at ``x_m`` [m].

    eq. 3.19 with errorL added and 2.88 replaced by errorN (8.64 = 3*2.88 -> 3*errorN,
    5.76 = 2*2.88 -> 2*errorN). Appendix C's code multiplies this by the error ``ex`` for the
    tuned controller; here it is the plain derivative.
    """
    x = np.asarray(x_m, dtype=float)
    errL, errN = _side_arrays(x, law)
    EI = flexure.EI_Nm2
    b = flexure.cubic_x2_coefficient_m3
    den = flexure.cubic_denominator_m5 + b * x**2
    k = (
        flexure.k_cbpm_N_per_m
        + flexure.k_xyz_N_per_m
        + errL
        + 3.0 * errN * EI * x**2 / den
        - 2.0 * errN * EI * b * x**4 / den**2
    )  # eq. 3.19
    return k if k.ndim else float(k)


# ---- stress-limited range (sec. 3.2.4) ------------------------------------------------------


def max_stress(x_m, flexure: Flexure):
    """Maximal normal stress sigma_B + sigma_E [Pa] in a CBPM sheet at displacement ``x_m`` [m].

    eq. 3.14 in actual terms: x = X/L, den = 1/d + x^2/700,
    sigma_B = |(6 x + 0.06 x^3/den) * E T/(2 L)|            (bending, eq. 3.12)
    sigma_E = 0.6 x^2/den * E I/(A L^2),  A = U T, I = U T^3/12   (axial, eq. 3.11)
    Even in x.
    """
    x = np.abs(np.asarray(x_m, dtype=float)) / flexure.cbpm_sheet_length_m
    E, T, L = flexure.youngs_modulus_Pa, flexure.cbpm_sheet_thickness_m, flexure.cbpm_sheet_length_m
    area = flexure.cbpm_sheet_width_m * T
    den = 1.0 / flexure.d + x**2 / 700.0
    sigma_b = np.abs((6.0 * x + 0.06 * x**3 / den) * E * T / (2.0 * L))  # eq. 3.12/3.14
    sigma_e = 0.6 * x**2 / den * flexure.EI_Nm2 / (area * L**2)  # eq. 3.11/3.14
    s = sigma_b + sigma_e
    return s if s.ndim else float(s)


def stress_limited_range(flexure: Flexure) -> float:
    """The displacement X_S [m] > 0 where ``max_stress`` reaches the yield strength (eq. 3.13).

    With Appendix A values (E = 69 GPa, sigma_S = 276 MPa, U = 40 mm, T = 1 mm, L = 50 mm) this
    is 1.8924 mm; the thesis prints 3.1353035 mm (and +-2.2 mm after the 30 % safety factor,
    consistent with 3.1353 mm). No single reading of eq. 3.14 reproduces 3.1353 mm. Tried, with
    the range each gives: bending stress only 2.182 mm; axial only 4.830 mm; linear bending +
    axial 2.336 mm; linear bending only (3 E T X/L^2 = sigma_S) 3.333 mm; T instead of T/2
    1.270 mm; T/4 2.547 mm; I = U T^3/3 1.426 mm; A = 2 U T 2.023 mm; H instead of L 2.355 mm;
    the XYZ beam, W or H in place of U: unchanged (U cancels, only T/L enters); X in mm in the
    x^2/700 term 3.319 mm, X in m 1.863 mm; den = 1/d + x/700 (the "x_S^s" of eq. 3.11) 2.408 mm;
    the cubic bending coefficient 0.12/0.03 1.688/2.057 mm; the axial one 1.2/0.3
    1.691/2.023 mm; sigma_S = 260 MPa (6082-T6) with linear bending 3.140 mm (0.15 % off).
    Hitting 3.1353 mm with one change needs a non-physical value (E = 28.8 GPa,
    sigma_S = 661 MPa, L = 77.4 mm, T = 0.137 mm or d = 1055), so the equation as printed
    is used and the difference is reported.
    """
    limit = flexure.yield_strength_Pa
    hi = flexure.cbpm_sheet_length_m * 1e-3
    while max_stress(hi, flexure) < limit:
        hi *= 2.0
        if hi > 1e3 * flexure.cbpm_sheet_length_m:
            raise InputError(
                f"flexure.yield_strength_Pa = {limit:g} Pa is never reached by the beam stress (eq. 3.14) "
                f"within {1e3 * flexure.cbpm_sheet_length_m:g} m; check the model's flexure section"
            )
    return float(brentq(lambda X: max_stress(X, flexure) - limit, 0.0, hi, xtol=1e-15, rtol=1e-13))


@dataclass(frozen=True)
class MechanicalRange:
    """The stress-limited range of the CBPM beams (eq. 3.14) and the safe range after the safety factor [m]."""

    stress_limit_m: float  # X_S where eq. 3.14 reaches the yield strength
    safe_range_m: float  # stress_limit_m * (1 - safety_factor)
    safety_factor: float
    reading: str = "equation"  # eq. 3.14 as printed (see stress_limited_range)


def mechanical_range(flexure: Flexure) -> MechanicalRange:
    """Stress-limited range and the safe range after the safety factor (sec. 3.2.4), in m."""
    xs = stress_limited_range(flexure)
    return MechanicalRange(xs, xs * (1.0 - flexure.safety_factor), flexure.safety_factor)


# ---- actuator-limited range (sec. 5.1) ------------------------------------------------------


def _reach(flexure: Flexure, law: ForceLaw, force_N: float, sign: float) -> float:
    """Displacement [m] of the given sign where |elastic_force| = force_N."""
    if force_N <= 0:
        raise ValueError(f"force_N must be > 0, got {force_N!r}")
    g = lambda X: abs(elastic_force(sign * X, flexure, law)) - force_N  # noqa: E731
    hi = force_N / (flexure.k_cbpm_N_per_m + flexure.k_xyz_N_per_m)
    for _ in range(200):
        if g(hi) > 0:
            break
        hi *= 2.0
    else:
        raise InputError(f"the model's force law never reaches {force_N:g} N; check its force_law section")
    return sign * float(brentq(g, 0.0, hi, xtol=1e-15, rtol=1e-13))


def actuator_range(flexure: Flexure, law: ForceLaw, force_N: float) -> tuple[float, float]:
    """(positive_m, negative_m): displacements where |elastic_force| reaches ``force_N`` [N].

    The negative value is a negative number. Callers use CONTINUOUS_FORCE_N (133.8 N) or
    PEAK_FORCE_N (445 N) of Table 2.1.
    """
    return _reach(flexure, law, force_N, 1.0), _reach(flexure, law, force_N, -1.0)


def _law_dict(law: ForceLaw) -> dict:
    return {
        side: {"errorL": float(s.errorL_N_per_m), "errorN": float(s.errorN)}
        for side, s in (("positive", law.positive), ("negative", law.negative))
    }


def range_report(model: StageModel, law_name: str = "model") -> dict:
    """The ``range`` command's result (CONTRACT.md): plain floats, lengths in m, forces in N.

    ``law_name`` "model" uses the model's force law, "theoretical" errorL = 0, errorN = 2.88
    in both directions (eq. 3.18).
    """
    if law_name not in LAW_NAMES:
        raise InputError(f"law_name must be one of {', '.join(LAW_NAMES)}, got {law_name!r}", parameter="law_name")
    law = model.force_law if law_name == "model" else THEORETICAL_LAW
    mech = mechanical_range(model.flexure)
    act = {}
    for name, force in (("continuous", CONTINUOUS_FORCE_N), ("peak", PEAK_FORCE_N)):
        pos, neg = actuator_range(model.flexure, law, force)
        act[name] = {"positive": pos, "negative": neg}
    return {
        "mechanical_range_m": float(mech.stress_limit_m),
        "safe_range_m": float(mech.safe_range_m),
        "actuator_range_m": act,
        "law_name": law_name,
        "law": _law_dict(law),
        "actuator_force_N": {"continuous": CONTINUOUS_FORCE_N, "peak": PEAK_FORCE_N},
        "safety_factor": float(model.flexure.safety_factor),
        "stress_limit_reading": mech.reading,
        "thesis_printed_mechanical_range_m": THESIS_PRINTED_STRESS_RANGE_M,
        "natural_frequency_Hz": model.linear.natural_frequency_rad_s / (2 * math.pi),  # eq. 3.4
        # eq. 6.1: the highest frequency the encoder follows at a given sine amplitude
        "encoder_frequency_limit_Hz": {
            f"{dx * 1e6:g} um": float(encoder_frequency_limit(dx, model.rig.encoder_max_speed_m_per_s))
            for dx in ENCODER_TABLE_AMPLITUDES_M
        },
        # eq. 7.5 at the largest displacements of Table 7.1
        "cross_coupling_force_N_at_x1mm_y2mm": float(cross_coupling_force(1e-3, 2e-3, model.flexure)),
    }


ENCODER_TABLE_AMPLITUDES_M = (1e-6, 10e-6, 33e-6, 67e-6, 100e-6, 1e-3)


# ---- Duffing oscillator (sec. 3.2.6) ----------------------------------------------------------


class DuffingCoefficients(NamedTuple):
    """The Duffing oscillator of eq. 3.21 per unit mass: x'' + zeta x' + alpha x + beta x^3 = gamma F."""

    zeta: float  # c/m [1/s]
    alpha: float  # linear stiffness / m [1/s^2]
    beta: float  # cubic stiffness / m [1/(m^2 s^2)]
    gamma_per_N: float  # 1/m [1/kg]


def duffing_coefficients(model: StageModel, law: ForceLaw | None = None) -> DuffingCoefficients:
    """(zeta, alpha, beta, gamma_per_N) of eq. 3.21 from the direction-averaged law.

    zeta = c/m, alpha = (48 E I/L^3 + k_XYZ + errorL_av)/m, beta = errorN_av E I d/L^5/m
    (constant: the L^3 x^2/700 term of the denominator is neglected, as the thesis does),
    gamma_per_N = 1/m, so gamma = F0 * gamma_per_N.
    """
    law = model.force_law if law is None else law
    av: LawSide = law.averaged()
    fx, m = model.flexure, model.linear.mass_kg
    zeta = model.linear.damping_Ns_per_m / m
    alpha = (fx.k_cbpm_N_per_m + fx.k_xyz_N_per_m + av.errorL_N_per_m) / m  # eq. 3.21
    beta = av.errorN * fx.EI_Nm2 / fx.cubic_denominator_m5 / m  # eq. 3.21, beta constant
    return DuffingCoefficients(float(zeta), float(alpha), float(beta), 1.0 / m)


def _duffing_scales(force_amplitude_N, alpha, beta, gamma_per_N):
    """Scaling u = A^2 = s*U0 with U0 = 4 alpha/(3|beta|); returns (U0, G, sign(beta))."""
    if alpha <= 0:
        raise ValueError(f"alpha must be > 0, got {alpha!r}")
    gamma = force_amplitude_N * gamma_per_N
    U0 = 4.0 * alpha / (3.0 * abs(beta))
    G = gamma**2 / (alpha**2 * U0)
    return U0, G, math.copysign(1.0, beta)


def duffing_amplitudes(omega_rad_s, force_amplitude_N, zeta, alpha, beta, gamma_per_N) -> np.ndarray:
    """All harmonic-balance amplitudes A(omega) [m], shape (len(omega), 3), ascending per row.

    Solves gamma^2 = ((w^2 - alpha - 3/4 beta A^2)^2 + (zeta w)^2) A^2 (eq. 3.22, misprint
    fixed) as a cubic in A^2. Every real root is positive; where only one exists the other two
    columns are NaN. The number of real roots is decided by the sign of the discriminant.
    """
    w = np.atleast_1d(np.asarray(omega_rad_s, dtype=float))
    gamma = force_amplitude_N * gamma_per_N
    out = np.full((w.size, 3), np.nan)
    if beta == 0:
        out[:, 0] = abs(gamma) / np.sqrt((w**2 - alpha) ** 2 + (zeta * w) ** 2)
        return out
    U0, G, sg = _duffing_scales(force_amplitude_N, alpha, beta, gamma_per_N)
    P = (w**2 - alpha) / alpha
    q2 = (zeta * w / alpha) ** 2
    # s ((P - sg s)^2 + q2) = G  <=>  s^3 - 2 sg P s^2 + (P^2 + q2) s - G = 0
    b, c, d = -2.0 * sg * P, P**2 + q2, np.full_like(P, -G)
    comp = np.zeros((w.size, 3, 3))
    comp[:, 0, 0], comp[:, 0, 1], comp[:, 0, 2] = -b, -c, -d
    comp[:, 1, 0] = comp[:, 2, 1] = 1.0
    roots = np.linalg.eigvals(comp)
    three = _discriminant(P, q2, G, sg) > 0
    s = np.full((w.size, 3), np.nan)
    s[three] = np.sort(roots[three].real, axis=1)
    one = ~three
    if one.any():
        r = roots[one]
        s[one, 0] = r[np.arange(r.shape[0]), np.argmin(np.abs(r.imag), axis=1)].real
    out = np.sqrt(np.clip(s, 0.0, None) * U0)
    return out


def _discriminant(P, q2, G, sg):
    """Discriminant of s^3 - 2 sg P s^2 + (P^2 + q2) s - G (> 0: three real roots)."""
    return 4.0 * sg * G * P * (P**2 + 9.0 * q2) - 4.0 * q2 * (P**2 + q2) ** 2 - 27.0 * G**2


def duffing_fold_points(force_amplitude_N, zeta, alpha, beta, gamma_per_N) -> np.ndarray:
    """Frequencies [rad/s] where the number of amplitude branches changes (ascending).

    For a hardening spring the two values bound the hysteresis band: the jump-up frequency
    (sweeping down) and the jump-down frequency (sweeping up). Computed as the sign changes of
    the cubic's discriminant, a degree-5 polynomial in P = (w^2 - alpha)/alpha, polished with
    brentq. Empty when a single branch exists everywhere.
    """
    if beta == 0 or force_amplitude_N == 0:
        return np.array([])
    _, G, sg = _duffing_scales(force_amplitude_N, alpha, beta, gamma_per_N)
    r = zeta**2 / alpha  # q2 = r (P + 1)
    Pp = np.polynomial.Polynomial
    P = Pp([0.0, 1.0])
    q2 = r * (P + 1.0)
    disc = 4.0 * sg * G * P * (P**2 + 9.0 * q2) - 4.0 * q2 * (P**2 + q2) ** 2 - 27.0 * G**2
    f = lambda p: _discriminant(p, r * (p + 1.0), G, sg)  # noqa: E731
    folds = []
    for root in disc.roots():
        if abs(root.imag) > 1e-6 * max(1.0, abs(root.real)) or root.real <= -1.0:
            continue
        p0 = root.real
        h = 1e-7 * max(1.0, abs(p0))
        lo, hi = max(p0 - h, -1.0), p0 + h
        while f(lo) * f(hi) > 0 and h < 1e-3 * max(1.0, abs(p0)):
            h *= 4.0
            lo, hi = max(p0 - h, -1.0), p0 + h
        if f(lo) * f(hi) >= 0:
            continue  # a tangency, not a change in the number of branches
        p = brentq(f, lo, hi, xtol=1e-14, rtol=1e-14)
        folds.append(math.sqrt(alpha * (p + 1.0)))
    return np.array(sorted(folds))


# ---- encoder speed limit (sec. 6.1) -----------------------------------------------------------


def encoder_frequency_limit(displacement_m, max_speed_m_per_s: float = 0.135):
    """Highest frequency [Hz] of a sine of amplitude ``displacement_m`` [m] the encoder follows.

    eq. 6.1: v = 4 dx f, so f = v_max/(4 dx).
    """
    dx = np.asarray(displacement_m, dtype=float)
    f = max_speed_m_per_s / (4.0 * dx)  # eq. 6.1
    return f if f.ndim else float(f)


# ---- cross-coupling (chapter 7) ----------------------------------------------------------------


def xyz_actuation_force_normalised(x, y, z, t):
    """Normalised FBCM actuation force f_x of eq. 7.1 (forces by E I/l^2, lengths by l).

    f_y and f_z (eq. 7.2/7.3) follow by permuting the arguments: f_y = f(y, z, x, t) and
    f_z = f(z, x, y, t).
    """
    x, y, z, t = (np.asarray(v, dtype=float) for v in (x, y, z, t))
    c = 175.0 * t**2
    f = (
        48.0 * x * (129.0 * x**2 + 129.0 * z**2 + c) / (3.0 * x**2 + 3.0 * z**2 + c)
        + 48.0 * x * (129.0 * x**2 + 129.0 * y**2 + c) / (3.0 * x**2 + 3.0 * y**2 + c)
        + 192.0 * x * (129.0 * x**2 + c) / (3.0 * x**2 + c)
    )  # eq. 7.1
    return f if f.ndim else float(f)


def cross_coupling_force_normalised(x, y, t):
    """Normalised increase of f_x due to a y displacement, eq. 7.4."""
    x, y, t = (np.asarray(v, dtype=float) for v in (x, y, t))
    c = 175.0 * t**2
    f = 1058400.0 * x * y**2 * t**2 / ((3.0 * x**2 + 3.0 * y**2 + c) * (3.0 * x**2 + c))  # eq. 7.4
    return f if f.ndim else float(f)


def cross_coupling_force(x_m, y_m, flexure: Flexure):
    """Increase of the x actuation force [N] caused by a y displacement ``y_m`` [m] at ``x_m`` [m].

    eq. 7.5: dF_x = E I_XYZ/l_XYZ^3 * 1058400 X Y^2 T^2 / ((3X^2 + 3Y^2 + 175T^2)(3X^2 + 175T^2)),
    with the XYZ beam's I, length l and thickness T.
    """
    X, Y = np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float)
    T = flexure.xyz_beam_thickness_m
    scale = flexure.youngs_modulus_Pa * flexure.xyz_second_moment_m4 / flexure.xyz_beam_length_m**3
    f = scale * cross_coupling_force_normalised(X, Y, T)  # eq. 7.5
    return f if np.ndim(f) else float(f)


def load_table_7_1():
    """Table 7.1 (measured cross-coupling) as a pandas DataFrame, SI units.

    Columns: x_m, slope_N_per_m (the table's N/mm times 1000; the fitted line is
    F = slope * Y + intercept with Y in m), intercept_N, R, delta_F_at_y2mm_N (as printed,
    positive).
    """
    from importlib import resources

    import pandas as pd

    with resources.files("nanocal").joinpath("resources/table_7_1.csv").open("r", encoding="utf-8") as fh:
        return pd.read_csv(fh)
