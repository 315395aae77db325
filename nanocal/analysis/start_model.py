"""A linear start model for another stage or drive (``nanocal.new_model``, ``nanocal new-model``): the force
per volt of its actuator, its mass, damping and stiffness (0 for a drive), its sampling rate and travel, the
rest from the thesis rig; no thesis force law."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from nanocal.errors import InputError
from nanocal.flexure import mechanical_range
from nanocal.model import Flexure, ForceLaw, LawSide, Linear, StageModel, default_model

__all__ = ["NEW_MODEL_DEFAULTS", "new_model"]

#: what new_model takes when a value is not given: (value, what it is); the thesis rig's values, start values
#: that identify replaces (m, c, k) or the rig's instruments (the sample rate, the range)
NEW_MODEL_DEFAULTS: dict[str, tuple[float, str]] = {
    "mass_kg": (1.824, "the thesis rig's mass (Appendix A); a start value: identify estimates m"),
    "damping_Ns_per_m": (22.353, "the thesis rig's damping; a start value: identify estimates c"),
    "stiffness_N_per_m": (129460.0, "the thesis rig's linear stiffness (Appendix A); a start value: identify "
                                    "estimates k"),
    "sample_rate_Hz": (1000.0, "the thesis rig's sampling rate"),
    "range_m": (None, "the thesis flexure's safe range (eq. 3.14 less its 30 % safety factor)"),
}


def _positive(value: Any, name: str, unit: str, *, zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        and (value >= 0 if zero else value > 0)
    if not ok:
        raise InputError(f"{name} must be a finite number {'>= 0' if zero else '> 0'} {unit}, got {value!r}",
                         parameter=name)
    return float(value)


def _flexure_for_range(flexure: Flexure, range_m: float) -> Flexure:
    """The flexure with its CBPM sheets' length and thickness scaled alike so that its safe range (eq. 3.14 less
    the safety factor) is ``range_m``: the stress depends on x/L and T/L only, so the stress limit scales with
    them, and 48 E I / L^3 (U T^3 / L^3) does not change."""
    scale = range_m / mechanical_range(flexure).safe_range_m
    return dataclasses.replace(flexure, cbpm_sheet_length_m=flexure.cbpm_sheet_length_m * scale,
                               cbpm_sheet_thickness_m=flexure.cbpm_sheet_thickness_m * scale)


def new_model(force_constant_N_per_V: float, *, mass_kg: float | None = None, damping_Ns_per_m: float | None = None,
              stiffness_N_per_m: float | None = None, sample_rate_Hz: float | None = None,
              range_m: float | None = None) -> StageModel:
    """A linear start model for another stage or drive: its force per volt at the amplifier input
    ``force_constant_N_per_V`` (kf kd [N/V]: kf in N/A with kd = 1 A/V), mass m [kg], damping c [N s/m]
    and stiffness k [N/m] (0: a drive without a spring), its sampling rate [Hz] and its travel ±``range_m``
    [m] (the model's safe range). What is not given takes NEW_MODEL_DEFAULTS (the thesis rig's values).

    The model is linear: the plant's spring is k x (``spring = "linear"``), the force law has no cubic term
    (errorN = 0) and equals k x (errorL = k - 48 E I / L^3 - k_XYZ), the controller's feedforward and Newton
    block use m, c and k (no thesis force law); the PID gains are the thesis's (tune them with tune_pid).
    ``identify(record, model)`` with it gives m, c and k in SI for that system.
    """
    gain = _positive(force_constant_N_per_V, "force_constant_N_per_V", "N/V")
    given = {"mass_kg": mass_kg, "damping_Ns_per_m": damping_Ns_per_m, "stiffness_N_per_m": stiffness_N_per_m,
             "sample_rate_Hz": sample_rate_Hz, "range_m": range_m}
    units = {"mass_kg": "kg", "damping_Ns_per_m": "N s/m", "stiffness_N_per_m": "N/m", "sample_rate_Hz": "Hz",
             "range_m": "m"}
    values = {}
    for name, value in given.items():
        if value is None:
            values[name] = NEW_MODEL_DEFAULTS[name][0]
        else:
            values[name] = _positive(value, name, units[name],
                                     zero=name in ("damping_Ns_per_m", "stiffness_N_per_m"))
    base = default_model()
    flex = base.flexure if values["range_m"] is None else _flexure_for_range(base.flexure, values["range_m"])
    k = values["stiffness_N_per_m"]
    k0 = flex.k_cbpm_N_per_m + flex.k_xyz_N_per_m
    law = LawSide(k - k0, 0.0)
    what = (f"kf kd = {gain:g} N/V, m = {values['mass_kg']:g} kg, c = {values['damping_Ns_per_m']:g} N s/m, "
            + (f"k = {k:g} N/m" if k > 0 else "no spring (k = 0)"))
    try:
        return StageModel(
            name=f"new linear model ({what})",
            linear=Linear(values["mass_kg"], values["damping_Ns_per_m"], k, gain, 1.0),
            flexure=flex, force_law=ForceLaw(law, law), spring="linear",
            rig=dataclasses.replace(base.rig, sample_rate_Hz=values["sample_rate_Hz"]),
            controller=dataclasses.replace(base.controller, feedforward="linear", newton_stiffness="constant",
                                           velocity="derivative"),
        ).replace()  # validated
    except ValueError as exc:  # e.g. sqrt(k/m) beyond what the sample rate can simulate
        raise InputError(f"the new model is not valid: {exc}",
                         parameter=("mass_kg", "stiffness_N_per_m", "damping_Ns_per_m", "sample_rate_Hz")) from None
