"""Ziegler-Nichols PID tuning (section 4.1.1, Table 4.1) as a library call.

``tune_pid(model)`` finds the ultimate gain Ku and period Tu of the P-only loop on the model by
simulation, checks them against the gain margin of the linear loop (python-control's view of the
same loop; they must agree within 1 %), applies a rule of Table 4.1 and returns the model with the
tuned gains. Gains are given in SI (kp_V_per_m [V/m], ki_V_per_m_s [V/(m s)], kd_V_s_per_m [V s/m],
ultimate_gain_V_per_m) and in the thesis's Table 4.2 units (kp, ki, kd, ultimate_gain; 1 unit =
``controller.pid_unit_V_per_m`` V/m, the unit the model file stores).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from nanocal.errors import Failure, InputError
from nanocal.model import StageModel
from nanocal.plotting import FigureItem

__all__ = ["PidResult", "tune_pid", "check_options", "ultimate_gain_figure", "MARGIN_TOLERANCE"]

#: the simulated Ku and Tu must agree with the gain margin's within this relative difference
MARGIN_TOLERANCE = 0.01


@dataclass(frozen=True)
class PidResult:
    """Ku, Tu, the rule and the gains; ``model`` is the input model with the tuned gains."""

    model: StageModel
    rule: str
    ultimate_gain: float  # [Table 4.2 units]
    ultimate_period_s: float
    kp: float
    ki: float
    kd: float
    gain_unit_V_per_m: float
    margin_check: dict | None = None  # None when Ku and Tu were given
    _searched_model: StageModel | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        """The keys of the tune-pid command's JSON output (the command adds model_file and report)."""
        u = self.gain_unit_V_per_m
        return {
            "ultimate_gain": self.ultimate_gain, "ultimate_period_s": self.ultimate_period_s, "rule": self.rule,
            "kp": self.kp, "ki": self.ki, "kd": self.kd,
            "gain_unit_V_per_m": u, "ultimate_gain_V_per_m": self.ultimate_gain * u,
            "kp_V_per_m": self.kp * u, "ki_V_per_m_s": self.ki * u, "kd_V_s_per_m": self.kd * u,
            "margin_check": self.margin_check,
        }

    def figures(self) -> list[FigureItem]:
        """The Ziegler-Nichols experiment at 0.9, 1 and 1.1 Ku (only when Ku was searched)."""
        if self._searched_model is None:
            return []
        return [ultimate_gain_figure(self._searched_model, self.ultimate_gain * self.gain_unit_V_per_m)]


def check_options(rule: str, ultimate_gain: float | None, ultimate_period_s: float | None, *,
                  ultimate_gain_V_per_m: float | None = None) -> None:
    """Refuse an unknown rule, Ku without Tu (or the reverse), Ku in both units, and values <= 0."""
    from nanocal.sim.controller import ZN_RULES

    if rule not in ZN_RULES:
        raise InputError(f"rule must be one of {', '.join(ZN_RULES)}, got {rule!r}", parameter="rule")
    if ultimate_gain is not None and ultimate_gain_V_per_m is not None:
        raise InputError("give ultimate_gain_V_per_m [V/m] or ultimate_gain [Table 4.2 units], not both",
                         parameter=("ultimate_gain_V_per_m", "ultimate_gain"))
    gain_name = "ultimate_gain" if ultimate_gain is not None else "ultimate_gain_V_per_m"
    gain = ultimate_gain if ultimate_gain is not None else ultimate_gain_V_per_m
    if (gain is None) != (ultimate_period_s is None):
        raise InputError(f"{gain_name} and ultimate_period_s go together (give both or neither)",
                         parameter=(gain_name, "ultimate_period_s"))
    for name, v in ((gain_name, gain), ("ultimate_period_s", ultimate_period_s)):
        if v is not None and (not math.isfinite(v) or v <= 0):
            raise InputError(f"{name} must be > 0, got {v:g}", parameter=name)


def _searched_ultimate(model: StageModel) -> tuple[float, float, dict]:
    """(Ku [V/m], Tu [s], the gain-margin check) by simulation, verified against the margin."""
    from nanocal.sim.controller import ultimate_by_margin, ultimate_by_simulation

    ku_v, tu = ultimate_by_simulation(model)
    ku_m, tu_m = ultimate_by_margin(model)
    check = {"ultimate_gain_V_per_m": ku_m, "ultimate_period_s": tu_m,
             "relative_difference_gain": abs(ku_v - ku_m) / ku_m,
             "relative_difference_period": abs(tu - tu_m) / tu_m}
    if check["relative_difference_gain"] > MARGIN_TOLERANCE or check["relative_difference_period"] > MARGIN_TOLERANCE:
        raise Failure(
            f"tune-pid: simulation (Ku {ku_v:.6g} V/m, Tu {tu * 1e3:.4g} ms) and gain margin "
            f"(Ku {ku_m:.6g} V/m, Tu {tu_m * 1e3:.4g} ms) disagree by more than 1 %"
        )
    return ku_v, tu, check


def tune_pid(model: StageModel, rule: str = "no-overshoot", *, ultimate_gain_V_per_m: float | None = None,
             ultimate_period_s: float | None = None, ultimate_gain: float | None = None) -> PidResult:
    """Ziegler-Nichols tuning of the model's PID (Table 4.1's ``rule``): Ku and Tu [s] are searched on
    the model unless given, Ku in V/m (``ultimate_gain_V_per_m``) or in Table 4.2 units
    (``ultimate_gain``, 1 unit = controller.pid_unit_V_per_m V/m) together with Tu. ``model``: a StageModel or
    a model file's path."""
    from nanocal.model import as_model

    model = as_model(model)
    from nanocal.sim.controller import zn_gains

    check_options(rule, ultimate_gain, ultimate_period_s, ultimate_gain_V_per_m=ultimate_gain_V_per_m)
    unit = model.controller.pid_unit_V_per_m
    check = None
    searched = None
    if ultimate_gain_V_per_m is not None:
        ultimate_gain = float(ultimate_gain_V_per_m) / unit
    if ultimate_gain is None:
        ku_v, tu, check = _searched_ultimate(model)
        ku = ku_v / unit
        searched = model
    else:
        ku, tu = float(ultimate_gain), float(ultimate_period_s)
        fs = model.rig.sample_rate_Hz
        if tu < 2.0 / fs:  # an oscillation shorter than two samples cannot be seen at the rig's rate (Nyquist)
            raise InputError(f"ultimate_period_s = {tu:g} s is shorter than two samples at the rig's {fs:g} Hz "
                             f"({2.0 / fs:g} s): no loop sampled at that rate oscillates that fast",
                             parameter="ultimate_period_s")
    kp, ki, kd = zn_gains(ku, tu, rule)
    if not all(math.isfinite(g) for g in (kp, ki, kd)):
        raise InputError(f"ultimate_gain and ultimate_period_s give gains that are not finite (kp {kp:g}, ki {ki:g}, "
                         f"kd {kd:g} in Table 4.2 units): a model with them could not be read back",
                         parameter=("ultimate_gain", "ultimate_period_s"))
    try:
        tuned = model.with_controller(kp=kp, ki=ki, kd=kd)
    except ValueError as exc:  # the model file's own checks: never a model nanocal refuses to read
        raise InputError(f"ultimate_gain and ultimate_period_s: the tuned controller is refused by the model "
                         f"file's checks ({exc})", parameter=("ultimate_gain", "ultimate_period_s")) from None
    return PidResult(model=tuned, rule=rule, ultimate_gain=ku,
                     ultimate_period_s=tu, kp=kp, ki=ki, kd=kd, gain_unit_V_per_m=unit, margin_check=check,
                     _searched_model=searched)


def ultimate_gain_figure(model: StageModel, ku_V_per_m: float) -> FigureItem:
    """The P-only loop on the linear model at 0.9, 1 and 1.1 Ku: decaying, sustained, growing."""
    from nanocal.plotting import new_figure
    from nanocal.sim.controller import _oscillation

    fig, ax = new_figure(figsize=(8, 4))
    for f in (0.9, 1.0, 1.1):
        t, dev = _oscillation(model, f * ku_V_per_m, seconds=1.0)
        ax.plot(t, dev * 1e6, "-", lw=0.8, label=f"kp = {f:g} Ku")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("deviation from steady state [µm]")
    ax.set_title("P-only loop on the linear model (1 µm step): decaying, sustained, growing")
    ax.set_ylim(-2, 2)
    ax.grid(True, alpha=0.3)
    ax.legend()
    return FigureItem("ultimate_gain", "Ultimate gain", "The Ziegler-Nichols experiment on the simulated loop.", fig)
