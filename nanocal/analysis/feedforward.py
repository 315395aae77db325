"""Tuning errorL and errorN of eq. 5.3 from closed-loop step tests (chapter 5).

Once a step has settled, the stage is at rest and the force balance is static:
    kf kd <v> = F_el(<x>) = (k0 + errorL) <x> + errorN * EI <x>^3 / (L^5/d + L^3 <x>^2 / 700)
(eq. 5.3, <.> = mean over the settled hold; the amplifier noise averages out). That is linear in
errorL and errorN, one equation per record and direction, so all records are used at once by
weighted least squares, each weighted by the standard error of its mean force. The transients
(m a + c v) are not used: they need the model's m and c and the loop's delays, while the settled
balance is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nanocal.errors import InputError
from nanocal.model import ForceLaw, LawSide, StageModel

__all__ = ["LINEAR_RANGE_M", "SettledPoint", "settled_point", "SideEstimate", "FeedforwardFit", "fit_side",
           "fit_feedforward", "STANDARD_TARGETS_M", "tuned_model", "simulate_steps", "step_errors",
           "record_step_errors", "FeedforwardResult", "tune_feedforward", "force_law_figure"]

# below this the cubic term of the CBPM law is under a few per cent of the force (section 3.1:
# the stage is linear up to 0.2 mm); errorN needs at least one step beyond it
LINEAR_RANGE_M = 0.2e-3


@dataclass
class SettledPoint:
    """A closed-loop step record where it has settled: the target and mean position [m], the mean
    force kf kd <voltage> [N] with its standard error, and how long it held [s]."""

    source: str
    target_m: float
    position_m: float  # mean over the hold
    force_N: float  # kf kd <voltage>
    force_se_N: float  # standard error of that mean (block averaging)
    hold_s: float


def _block_standard_error(x: np.ndarray, n_blocks: int = 10) -> float:
    """Standard error of the mean of a correlated series by averaging blocks."""
    n = x.size // n_blocks
    if n < 2:
        return float(np.std(x) / math.sqrt(max(x.size, 1)))
    means = x[: n * n_blocks].reshape(n_blocks, n).mean(axis=1)
    return float(np.std(means, ddof=1) / math.sqrt(n_blocks))


def settled_point(record, model: StageModel, *, min_hold_s: float = 0.2) -> SettledPoint:
    """The settled force balance of one closed-loop step record (InputError names the file)."""
    name = str(record.path or record.source)
    if not record.has_column("reference_m"):
        raise InputError(f"{name}: column 'reference_m' is missing; tune-feedforward needs closed-loop step records")
    from nanocal.analysis.response import check_closed_loop

    ref = record.reference_m
    x = record.position_m
    v = record.voltage_V
    fs = record.sample_rate_Hz
    check_closed_loop(ref, x, name)  # the position follows the reference (not noise, not another column)
    from nanocal.analysis.response import follows

    _, gain, _ = follows(ref, x)
    if gain < 0:  # an inverted response "responds" too, but it is no step test of this loop
        raise InputError(f"{name}: position_m moves opposite to reference_m (gain {gain:.3g}; a following stage: "
                         "about 1): the encoder's or the reference's sign is flipped (check the columns)")
    target = float(ref[-1])
    if abs(target) < 1e-9:
        raise InputError(f"{name}: the reference ends at {target:g} m; a step test must end away from zero")
    moving = np.nonzero(np.abs(np.diff(ref)) > 1e-12 * max(abs(target), 1e-9))[0]
    hold_start = int(moving[-1]) + 2 if moving.size else 0
    e = ref[hold_start:] - x[hold_start:]
    if e.size < 10:
        raise InputError(f"{name}: the reference never holds still; no settled part to use")
    # settled: from where the error stays within a band around its final value
    tail = e[int(0.5 * e.size):]
    band = max(5 * float(np.std(tail)), 1e-3 * abs(target), 5 * 5e-9)
    out = np.nonzero(np.abs(e - np.median(tail)) > band)[0]
    start = hold_start + (int(out[-1]) + 1 if out.size else 0)
    hold = (x.size - start) / fs
    if hold < min_hold_s:
        raise InputError(
            f"{name}: the step never settles (settled for {hold:.3g} s at the end, need {min_hold_s:g} s); "
            "record a longer hold"
        )
    # the static force: the applied force less the dynamic part m a + c v and less the local
    # spring response to the fluctuation about the mean (the loop's ring-down and noise); what
    # is left scatters only with the amplifier noise, so its block-averaged standard error is
    # the uncertainty of the static balance
    from nanocal.flexure import stiffness

    T = 1.0 / fs
    xs = x[start:]
    v_hold = float(np.mean(np.abs(v[start:])))
    if v_hold >= 0.99 * model.rig.dac_range_V:  # held by the DAC's limit, not by the law's force
        raise InputError(f"{name}: the command voltage_V is at the DAC's ±{model.rig.dac_range_V:g} V over the settled "
                         f"part (mean |voltage_V| {v_hold:.4g} V): the stage is held by the saturated command, not by "
                         "the force the law needs there, so the step says nothing of errorL and errorN; use a "
                         "smaller target")
    f = model.linear.gain_N_per_V * v[start:]
    vel = np.gradient(xs, T)
    acc = np.gradient(vel, T)
    xbar = float(np.mean(xs))
    kt = float(stiffness(xbar, model.flexure, model.force_law))
    r = f - model.linear.mass_kg * acc - model.linear.damping_Ns_per_m * vel - kt * (xs - xbar)
    force, se = float(np.mean(r)), max(_block_standard_error(r), 1e-9 * abs(np.mean(f)))
    _check_force(name, xbar, force, se, float(np.std(v[start:])))
    return SettledPoint(name, target, xbar, force, se, hold)


def _check_force(name: str, xbar: float, force: float, se: float, v_std: float) -> None:
    """A settled stage is held by a force towards its position (the flexure is a spring, eq. 5.3):
    a force of the other sign, or one indistinguishable from zero, means voltage_V is not the
    command (a zeroed or sign-flipped column)."""
    if abs(force) <= 3 * se or (force == 0.0 and v_std == 0.0):
        raise InputError(f"{name}: the settled force kf kd * voltage_V is {force:.4g} N, zero within its standard "
                         f"error {se:.3g} N, at the settled position {xbar:.4g} m: the flexure needs a force to hold "
                         "the stage there (eq. 5.3); voltage_V is zero or not the command voltage (check the column)")
    if force * xbar < 0:
        raise InputError(f"{name}: the settled force kf kd * voltage_V is {force:.4g} N at the settled position "
                         f"{xbar:.4g} m, pulling away from it; the flexure pushes the stage back (eq. 5.3), so "
                         "voltage_V has the wrong sign (check the column and the amplifier's polarity)")


def _regressors(x: np.ndarray, model: StageModel) -> tuple[np.ndarray, np.ndarray]:
    fx = model.flexure
    g = fx.EI_Nm2 * x**3 / (fx.cubic_denominator_m5 + fx.cubic_x2_coefficient_m3 * x**2)  # eq. 5.3
    return x, g


@dataclass
class SideEstimate:
    """errorL [N/m] and errorN [-] of one direction with their standard deviations, the records
    they rest on and the force residuals [N]."""

    errorL_N_per_m: float
    errorN: float | None  # None: not identifiable from these records
    sd_errorL: float
    sd_errorN: float | None
    records: list[str]
    residuals_N: list[float]
    errorN_identifiable: bool
    statement: str = ""


@dataclass
class FeedforwardFit:
    """The estimates of both directions (None: no record of that direction) and the settled points."""

    positive: SideEstimate | None
    negative: SideEstimate | None
    points: list[SettledPoint] = field(default_factory=list)

    def law(self, start: ForceLaw) -> ForceLaw:
        """The tuned law; a side without records (or without errorN) keeps the starting values."""
        sides = []
        for est, old in ((self.positive, start.positive), (self.negative, start.negative)):
            if est is None:
                sides.append(old)
            else:
                sides.append(LawSide(est.errorL_N_per_m, est.errorN if est.errorN is not None else old.errorN))
        return ForceLaw(*sides)


def _not_identifiable(xmax: float, start_errorN: float) -> str:
    held = f"errorL was estimated with errorN held at {start_errorN:g}."
    if xmax <= LINEAR_RANGE_M:
        return (f"errorN is not identifiable from these records: every settled position is within "
                f"{LINEAR_RANGE_M * 1e3:g} mm, where the cubic term of eq. 5.3 is negligible (largest |x| = "
                f"{xmax * 1e3:.3g} mm); {held} Add a step beyond {LINEAR_RANGE_M * 1e3:g} mm.")
    return (f"errorN is not identifiable from these records: their settled positions (largest |x| = {xmax * 1e3:.3g} "
            "mm) do not separate the cubic term of eq. 5.3 from the linear one (one distance only, or too "
            f"few records); {held} Add steps at two or more distances, one beyond {LINEAR_RANGE_M * 1e3:g} mm.")


def fit_side(points: list[SettledPoint], model: StageModel, start_errorN: float) -> SideEstimate:
    x = np.array([p.position_m for p in points])
    F = np.array([p.force_N for p in points])
    se = np.array([p.force_se_N for p in points])
    fx = model.flexure
    k0 = fx.k_cbpm_N_per_m + fx.k_xyz_N_per_m
    rx, rg = _regressors(x, model)
    y = F - k0 * x
    w = 1.0 / se
    names = [p.source for p in points]
    identifiable = bool(np.max(np.abs(x)) > LINEAR_RANGE_M and len(points) >= 2)
    if identifiable:
        A = np.stack([rx, rg], axis=1)
        # the same settled position twice (a repeated target) does not separate errorL from errorN
        identifiable = np.linalg.matrix_rank(A * w[:, None]) == 2
    if identifiable:
        sol, *_ = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)
        resid = y - A @ sol
        cov = np.linalg.inv((A * w[:, None]).T @ (A * w[:, None]))
        dof = len(points) - 2
        if dof > 0:
            chi2 = float(np.sum((resid * w) ** 2) / dof)
            cov *= max(chi2, 1.0)  # never claim better than the scatter of the records shows
        sd = np.sqrt(np.diag(cov))
        # a cubic term that the data cannot pin down is as good as unidentified
        if not np.isfinite(sd[1]) or sd[1] > 0.25 * max(abs(sol[1]), 1.0):
            identifiable = False
    if not identifiable:
        # errorN from the starting law; errorL from the remaining (linear) balance
        yl = y - start_errorN * rg
        A = rx[:, None]
        sol1, *_ = np.linalg.lstsq(A * w[:, None], yl * w, rcond=None)
        resid = yl - A @ sol1
        cov1 = np.linalg.inv((A * w[:, None]).T @ (A * w[:, None]))
        dof = len(points) - 1
        if dof > 0:
            cov1 *= max(float(np.sum((resid * w) ** 2) / dof), 1.0)
        return SideEstimate(
            float(sol1[0]), None, float(math.sqrt(cov1[0, 0])), None, names, resid.tolist(), False,
            _not_identifiable(float(np.max(np.abs(x))), start_errorN),
        )
    return SideEstimate(float(sol[0]), float(sol[1]), float(sd[0]), float(sd[1]), names, resid.tolist(), True)


def _check_duplicates(records) -> None:
    """InputError naming the file when one step record is given twice (the same samples): it would
    count twice in the fit as if it were a second, independent measurement."""
    import hashlib

    seen: dict[str, str] = {}
    for rec in records:
        h = hashlib.sha256()
        for col in ("reference_m", "position_m", "voltage_V"):
            if rec.has_column(col):
                h.update(np.ascontiguousarray(rec.column(col), dtype=np.float64).tobytes())
        name = str(rec.path or rec.source)
        key = h.hexdigest()
        if key in seen:
            same = "given twice" if seen[key] == name else f"holds the same samples as {seen[key]}"
            raise InputError(f"{name}: {same}; give each step test once (a repeat of a target is a new "
                             "measurement, not a copy)")
        seen[key] = name


def fit_feedforward(records, model: StageModel, start_law: ForceLaw | None = None) -> FeedforwardFit:
    """errorL/errorN per direction from closed-loop step records (all records at once)."""
    start_law = model.force_law if start_law is None else start_law
    records = list(records)
    _check_duplicates(records)
    points = [settled_point(r, model) for r in records]
    pos = [p for p in points if p.position_m > 0]
    neg = [p for p in points if p.position_m < 0]
    return FeedforwardFit(
        fit_side(pos, model, start_law.positive.errorN) if pos else None,
        fit_side(neg, model, start_law.negative.errorN) if neg else None,
        points,
    )


STANDARD_TARGETS_M = (1e-4, -1e-4, 5e-4, -5e-4, 8e-4, -8e-4, 1e-3, -1e-3)


# ---- tuning: the model update and the step errors before and after ------------------------------


def tuned_model(start: StageModel, fit: FeedforwardFit) -> StageModel:
    """The start model with the tuned law (eq. 5.3 per direction), which is also the plant's spring."""
    return start.replace(force_law=fit.law(start.force_law), spring="law")


def simulate_steps(truth: StageModel, controller_model: StageModel, targets_m, *, rise_s: float, duration_s: float,
                   seed: int, progress=None) -> list:
    """Closed-loop s-curve steps to each target: the plant ``truth``, the controller of ``controller_model``.

    Returns the ClosedLoopResults; an unstable loop is a Failure naming the step.
    """
    from nanocal.progress import notify
    from nanocal.sim.controller import require_stable, simulate_closed_loop, step_references

    out = []
    for i, t in enumerate(targets_m):
        notify(progress, f"step to {t * 1e3:+g} mm", i / max(len(targets_m), 1))
        res = simulate_closed_loop(truth, step_references(t, rise_s, duration_s, truth.rig.sample_rate_Hz),
                                   controller_model=controller_model, seed=seed + i)
        require_stable(res, f"the step to {t * 1e3:g} mm")
        out.append(res)
    notify(progress, "steps done", 1.0)
    return out


def step_errors(results, targets_m) -> dict[str, float]:
    """{target key: max transient error [% of target]} of simulated steps (Table 5.1's figure)."""
    from nanocal.analysis.metrics import max_transient_error_percent, target_key

    return {target_key(t): max_transient_error_percent(r.reference_m, r.position_m, t) for t, r in zip(targets_m, results)}


def record_step_errors(records) -> dict[str, float]:
    """The same figure of measured step records, each record's target being its final reference."""
    from nanocal.analysis.metrics import max_transient_error_percent, target_key

    out = {}
    for rec in records:
        t = float(rec.reference_m[-1])
        out[target_key(t)] = max_transient_error_percent(rec.reference_m, rec.position_m, t)
    return out


def _law_dict(law: ForceLaw) -> dict:
    return {"positive": {"errorL": law.positive.errorL_N_per_m, "errorN": law.positive.errorN},
            "negative": {"errorL": law.negative.errorL_N_per_m, "errorN": law.negative.errorN}}


def _side_dict(est: SideEstimate | None) -> dict | None:
    if est is None:
        return None
    d = {"errorL": est.errorL_N_per_m, "errorN": est.errorN,
         "uncertainty": {"errorL": est.sd_errorL, "errorN": est.sd_errorN},
         "records": est.records, "residuals_N": est.residuals_N, "errorN_identifiable": est.errorN_identifiable}
    if est.statement:
        d["statement"] = est.statement
    return d


@dataclass(frozen=True)
class FeedforwardResult:
    """errorL/errorN per direction; ``model`` is the start model with the tuned law."""

    fit: FeedforwardFit
    start: StageModel
    model: StageModel
    before: dict
    after: dict
    after_is: str
    truth: StageModel | None = None

    def to_dict(self) -> dict:
        """The keys of the tune-feedforward command's JSON output but for those the command adds
        (``model_file``, the model it wrote, and ``report``)."""
        from nanocal import flexure

        res = {
            "positive": _side_dict(self.fit.positive),
            "negative": _side_dict(self.fit.negative),
            "max_transient_error_percent": {"before": dict(self.before), "after": dict(self.after)},
            "after_is": self.after_is,
            "law_used": _law_dict(self.model.force_law),
            "settled_points": [{"record": p.source, "target_m": p.target_m, "position_m": p.position_m,
                                "force_N": p.force_N, "force_se_N": p.force_se_N, "hold_s": p.hold_s}
                               for p in self.fit.points],
        }
        if self.truth is not None:
            res["truth"] = _law_dict(self.truth.force_law)
        res["actuator_range_m"] = flexure.range_report(self.model, "model")["actuator_range_m"]
        return res

    def figures(self) -> list:
        return [force_law_figure(self.fit, self.start, self.model)]


def tune_feedforward(step_records, model: StageModel, *, rise_s: float = 0.1, duration_s: float = 1.5,
                     seed: int = 0) -> FeedforwardResult:
    """errorL [N/m] and errorN of eq. 5.3 per direction from settled closed-loop step records.

    ``step_records`` come first, then ``model`` (the older order is swapped back with a DeprecationWarning).
    ``before`` is each record's max transient error; ``after`` is predicted by simulating the same
    steps with the tuned law as plant and in the controller (there is no rig to re-run them on).
    """
    from nanocal.errors import InputError
    from nanocal.model import as_model, records_first
    from nanocal.records import as_records

    step_records, model = records_first(step_records, model, "tune_feedforward", "step_records")
    records = as_records(step_records, "step_records", kind="closed")
    model = as_model(model)
    for rec in records:
        if not rec.has_column("reference_m"):
            raise InputError(f"{rec.path or rec.source}: column 'reference_m' is missing; tuning the feedforward "
                             "needs closed-loop step records")
    fit = fit_feedforward(records, model)
    if fit.positive is None and fit.negative is None:
        raise InputError("no settled step in either direction")
    try:
        tuned = tuned_model(model, fit)
    except ValueError as exc:  # the law the forces give is not a spring: the records' voltages are off
        raise InputError(f"{', '.join(p.source for p in fit.points)}: the settled forces give no valid force law "
                         f"({exc}); check voltage_V's column and scale") from None
    targets = [float(r.reference_m[-1]) for r in records]
    after = step_errors(simulate_steps(tuned, tuned, targets, rise_s=rise_s, duration_s=duration_s, seed=seed), targets)
    return FeedforwardResult(fit, model, tuned, record_step_errors(records), after,
                             "predicted by simulating the tuned model")


def force_law_figure(fit: FeedforwardFit, start: StageModel, tuned: StageModel):
    """The law before and after tuning with each record's settled force (Fig. 5.16)."""
    from nanocal import flexure
    from nanocal.plotting import FigureItem, new_figure

    x = np.linspace(-1.1e-3, 1.1e-3, 441)
    fig, (a1, a2) = new_figure(2, 1, figsize=(8, 7), sharex=True)
    a1.plot(x * 1e3, np.abs(flexure.elastic_force(x, start.flexure, start.force_law)), "--", label="before")
    a1.plot(x * 1e3, np.abs(flexure.elastic_force(x, tuned.flexure, tuned.force_law)), "-", label="after (tuned)")
    px = np.array([p.position_m for p in fit.points])
    pf = np.array([p.force_N for p in fit.points])
    a1.plot(px * 1e3, np.abs(pf), "ko", label="settled records")
    a1.set_ylabel("|force| [N]")
    a1.set_title("Force law before and after tuning (Fig. 5.16)")
    a1.legend()
    a1.grid(True, alpha=0.3)
    a2.plot(px * 1e3, pf - flexure.elastic_force(px, start.flexure, start.force_law), "s", label="before")
    a2.plot(px * 1e3, pf - flexure.elastic_force(px, tuned.flexure, tuned.force_law), "o", label="after")
    a2.axhline(0, color="k", lw=0.6)
    a2.set_xlabel("settled position [mm]")
    a2.set_ylabel("measured - law [N]")
    a2.legend()
    a2.grid(True, alpha=0.3)
    return FigureItem("force_law", "Force law", "The law before and after tuning with the settled force of each record.", fig)
