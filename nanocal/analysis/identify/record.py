"""``identify`` of a record and its result (IdentifyResult): the fit, the unit-slip and excitation checks,
the initial state, the validation fit and the model with the identified linear part (nanocal.analysis.identify)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nanocal.analysis.metrics import InitialStateTest, fit_percent, hac_covariance, rest_test
from nanocal.errors import Failure, InputError
from nanocal.model import MAGNITUDE_RANGE
from nanocal.analysis.identify.discrete import MAX_RELATIVE_STD, check_intersample, free_response, simulate_tf
from nanocal.analysis.identify.figures import _figures
from nanocal.analysis.identify.fit import (Undetermined, Fit, PhysicalFit, _correlation_lags, _tf_to_physical,
    check_excitation, fit_physical, fit_second_order)
from nanocal.analysis.identify.residual import residual_analysis

if TYPE_CHECKING:
    from nanocal.model import StageModel
    from nanocal.plotting import FigureItem
    from nanocal.records import Record

__all__ = ["IdentifyResult", "RESIDUAL_WARN_P", "UNIT_SLIP_FACTOR", "initial_state_entry", "thesis_gain_note",
           "INTEGRATOR_MIN_FIT_PERCENT", "identify"]


# ============================================================================================
# The identification of a record: identify() and its result
# ============================================================================================


@dataclass
class IdentifyResult:
    """What ``identify`` found: the fit, the updated model, the residual test and the validation.

    ``model`` is the input model with the identified linear part (see ``identify``);
    ``input_model`` the model it started from. ``to_dict()`` holds the keys of the JSON output of
    ``nanocal identify`` but for the files the command writes (``model_file``, ``report``);
    ``figures()`` the report's figures.
    """

    model: StageModel
    input_model: StageModel
    physical: PhysicalFit
    residual_test: dict[str, Any] = field(repr=False)
    record: Record = field(repr=False)  # the working record
    validation_record: Record | None = field(default=None, repr=False)
    validation_yhat: np.ndarray | None = field(default=None, repr=False)
    validation_fit_percent: float | None = None
    intersample: str = "zoh"
    generic: bool = False
    keep_stiffness: bool = False
    offset: bool = False
    keep_law: bool = False
    #: the plant spring was the input model's force law and is now linear (k x)
    spring_linearised: bool = False
    #: how far errorL of both directions moved for the law's small-signal stiffness to be k [N/m]
    #: (None unless the identified model's plant spring is the force law and k was identified)
    law_errorL_shift_N_per_m: float | None = None
    #: the warnings by topic ("start", "initial_state", "model", "residuals"), in the order they arose
    warnings_by_topic: dict[str, str] = field(default_factory=dict)
    #: per record ("working", "validation"): "rest" or "estimated", the state simulated from and the test
    initial_state: dict[str, dict | None] = field(default_factory=dict)

    @property
    def fit(self) -> Fit:
        """The fit as b0, a1, a0 (the physical fit's transfer function)."""
        return self.physical.tf

    @property
    def fit_percent(self) -> dict[str, float | None]:
        """MATLAB compare's fit [%] on the working record and on the validation record (None without)."""
        return {"working": self.fit.fit_percent, "validation": self.validation_fit_percent}

    @property
    def uncertainty(self) -> dict[str, float]:
        """One standard deviation of b0, a1, a0, m, c, k allowing for coloured residuals.

        The rig's amplifier noise is input-side, so the output error is coloured by the resonance;
        this equals the white-noise formula sigma^2 (J^T J)^-1 when the residuals are white.
        """
        return {**self.fit.std_coloured, **self.physical.std_coloured}

    @property
    def uncertainty_white_noise(self) -> dict[str, float]:
        """One standard deviation from sigma^2 (J^T J)^-1 (white residuals assumed)."""
        std_tf = self.fit.std
        return {"b0": std_tf["b0"], "a1": std_tf["a1"], "a0": std_tf["a0"], **self.physical.std}

    @property
    def warnings(self) -> list[str]:
        return list(self.warnings_by_topic.values())

    def to_dict(self) -> dict[str, Any]:
        """The keys of ``nanocal identify``'s JSON output, in its order, but for those the command adds
        (``model_file``, the model it wrote, and ``report``, its report folder)."""
        fit, phys, resid = self.fit, self.physical, self.residual_test
        return {
            "transfer_function": {"num": [fit.b0], "den": [1.0, fit.a1, fit.a0]},
            "physical": {"mass_kg": phys.mass_kg, "damping_Ns_per_m": phys.damping_Ns_per_m,
                         "stiffness_N_per_m": phys.stiffness_N_per_m},
            "fit_percent": self.fit_percent,
            "uncertainty": self.uncertainty,
            "uncertainty_white_noise": self.uncertainty_white_noise,
            "natural_frequency_Hz": fit.natural_frequency_Hz,
            "damping_ratio": fit.damping_ratio,
            "residual_test": {key: resid[key] for key in (
                "passed", "all_lags_within_bounds", "max_lag", "bound", "failed_autocorrelation_lags",
                "failed_cross_correlation_lags", "ljung_box_p", "cross_p")},
            "intersample": self.intersample,
            "sample_rate_Hz": self.record.sample_rate_Hz,
            "keep_stiffness": self.keep_stiffness,
            "spring": self.model.spring,
            "gain_N_per_V": phys.gain_N_per_V,
            "offset": {"value": fit.offset, "std": fit.offset_std} if self.offset else None,
            "initial_state": {k: (None if v is None else dict(v)) for k, v in self.initial_state.items()},
            "residual_std": fit.sigma,
            "n_samples": int(fit.yhat.size),
            "iterations": fit.n_iterations,
            "generic": self.generic,
            "warnings": self.warnings,
        }

    def figures(self) -> list[FigureItem]:
        """The fits on the working (and validation) record, the residual test and the Bode plot,
        as nanocal.plotting.FigureItem."""
        return _figures(self)


_MISMATCH_WARNING = ("the input model's linear_mismatch effect was removed: the identified linear part "
                     "replaces it")


RESIDUAL_WARN_P = 1e-6  # the input cross-correlation test warns when its p-value is below this


UNIT_SLIP_FACTOR = 100.0  # a mass or stiffness this many times the model's (either way) is a unit slip


def _check_unit_slip(phys: "PhysicalFit", model, source: str) -> None:
    """Refuse a stage whose m or k is UNIT_SLIP_FACTOR times the model's or more, either way: the physical
    values scale with the units of the record's columns (m, c, k = kf kd / b0 x ...: a voltage recorded in
    mV makes them 1000 times larger, a position in mm 1000 times smaller)."""
    lin = model.linear
    pairs = [("m", phys.mass_kg, lin.mass_kg, "kg")]
    if phys.stiffness_N_per_m > 0 and lin.stiffness_N_per_m > 0:
        pairs.append(("k", phys.stiffness_N_per_m, lin.stiffness_N_per_m, "N/m"))
    far = [(n, v, v0, u) for n, v, v0, u in pairs
           if v > 0 and v0 > 0 and not (1 / UNIT_SLIP_FACTOR < v / v0 < UNIT_SLIP_FACTOR)]
    if not far:
        return
    ratio = far[0][1] / far[0][2]
    values = ", ".join(f"{n} = {v:.4g} {u} against the model's {v0:.4g} {u}" for n, v, v0, u in far)
    likely = ("voltage_V holds numbers too large for volts (millivolts?) or position_m too small for metres"
              if ratio > 1 else "position_m holds numbers too large for metres (millimetres, micrometres?) or "
              "voltage_V too small for volts")
    # a time column in ms read as s slows every rate 1000 times: m grows 10^6 times and c 10^3 times (k stays),
    # where a column's unit scales m, c and k alike; the record's own dynamics tell the two apart
    c_ratio = phys.damping_Ns_per_m / lin.damping_Ns_per_m if lin.damping_Ns_per_m > 0 else float("nan")
    m_ratio = phys.mass_kg / lin.mass_kg
    if m_ratio >= 1e4 and c_ratio > 1 and abs(math.log10(m_ratio) - 2 * math.log10(c_ratio)) < 1.5:
        likely = ("m grew about as c squared, as when the time column is not in seconds (ms or us read as s: every "
                  f"rate of the record is slower); pass time_unit ms or us — or else {likely}")
    raise InputError(
        f"{source}: the identified stage is {ratio:.3g} times the model's ({values}): a unit slip until shown "
        f"otherwise: {likely}; convert the column, or if the stage really is that different, say so with "
        "unusual_stage", parameter=("time_unit", "unusual_stage"))


def thesis_gain_note(model) -> str:
    """The note of an identification without a model: the physical values use the thesis rig's kf kd."""
    return (f"no model given: m, c and k use the thesis rig's force constant kf kd = {model.linear.gain_N_per_V:g} "
            "N/V; for another stage or drive make a model with its own, "
            "nanocal.new_model(force_constant_N_per_V=...), and pass it as model")


def _refuse_unfitted(failed: Exception, offset: bool, u, y) -> None:
    """Raise what a record that gave no model is told: an offset or drift that the model (from rest) cannot
    follow (the detrend hint), too little excitation (exit 2), or the fit's own failure."""
    from nanocal.analysis.response import offset_drift_hint

    hint = None if offset or getattr(failed, "parameter", None) == "detrend" else offset_drift_hint(u, y)
    if hint is None and isinstance(failed, Undetermined):  # the record's fault, not the fit's: exit 2
        raise InputError(
            f"{failed}: the record does not excite the stage enough to identify it (a step, a slow move or "
            "a single tone holds too little of its dynamics); record a broadband excitation instead: a PRBS "
            "or a chirp (prbs-test, chirp-test)") from None
    if hint is None:
        raise failed
    raise InputError(f"{failed}; {hint}", parameter="detrend") from None


def _residual_warning(resid: dict) -> str | None:
    """A one-line warning when the residual test changes what the user should do: the residuals still follow
    the input (the model misses dynamics that nanocal diagnose can look for). Residuals that are only
    coloured are not warned of: the rig's amplifier noise enters at the input and the stage filters it,
    which colours the output error of even a perfect model, and the uncertainties allow for that. The
    whole test is in the JSON (residual_test) and the report's table."""
    if not resid["cross_p"] < RESIDUAL_WARN_P:  # (a coloured residual crosses the white bounds by chance)
        return None
    return (f"the residuals still follow the input (cross-correlation p = {resid['cross_p']:.2g}): the model misses "
            "some dynamics; nanocal diagnose tests which")


def _updated_model(model, phys: PhysicalFit, *, generic: bool, keep_stiffness: bool, keep_law: bool):
    """(the input model with the identified linear part, spring linearised?, errorL shift, mismatch removed?).

    A second-order fit is linear: the force law's errorL/errorN were not estimated from the record,
    so the plant spring becomes linear (k x) unless ``keep_law`` (never for a generic record). With
    k identified and the law kept, errorL of both directions moves so that the law's small-signal
    stiffness is k. A linear_mismatch effect is dropped: the identified linear part replaces it.
    """
    # m, c and k together: a record in other units (--generic) scales all three, and the model's checks
    # (the natural frequency against the sample rate) must see the identified triple, not a new m with the old k
    both = {} if keep_stiffness else {"stiffness_N_per_m": phys.stiffness_N_per_m}
    new = model.with_linear(mass_kg=phys.mass_kg, damping_Ns_per_m=phys.damping_Ns_per_m, **both)
    linearised = new.spring == "law" and (generic or not keep_law)
    if linearised:
        new = new.replace(spring="linear")
    shift = None
    if not keep_stiffness:
        new = new.with_stiffness(phys.stiffness_N_per_m)
        if new.spring == "law":
            shift = new.force_law.positive.errorL_N_per_m - model.force_law.positive.errorL_N_per_m
    mismatch = new.effect("linear_mismatch") is not None
    if mismatch:
        new = new.with_effects([e for e in new.effects if e.name != "linear_mismatch"])
    return new, linearised, shift, mismatch


def _record_warnings(record, offset: bool, low_snr: str | None) -> dict[str, str]:
    """The working record's warnings before any fit: accepted at a low signal-to-noise ratio, not at rest."""
    y = record.position_m
    warnings = {"low_snr": low_snr} if low_snr else {}
    if not offset and np.ptp(y) > 0 and abs(y[0]) > 0.05 * np.ptp(y):
        warnings["start"] = (
            f"{record.source}: position_m starts at {y[0]:.4g}, not at rest at 0; the model starts from rest, "
            "so a constant offset of the encoder biases the fit (estimate an offset)"
        )
    return warnings


def _checked_update(model, phys: PhysicalFit, record, **how):
    """_updated_model, its refusals said of the record: units that make m, c or k a number no model holds,
    or a natural frequency beyond what the model's sample rate can simulate."""
    try:
        return _updated_model(model, phys, **how)
    except ValueError as exc:
        if "outside the magnitudes" in str(exc):
            raise InputError(
                f"{record.source}: in this record's units the identified model is out of range ({exc}): rescale the "
                "position or the voltage column (with generic a record may be in any units that give m, c and k "
                f"within {MAGNITUDE_RANGE[0]:g} to {MAGNITUDE_RANGE[1]:g})") from None
        raise InputError(
            f"{record.source}: the identified model does not fit the model's rig: {exc}; the record is sampled at "
            f"{record.sample_rate_Hz:.6g} Hz: if its time column is not in seconds, give its time_unit",
            parameter="time_unit") from None


def _checked_validation(fit: Fit, validation, intersample: str, accept_low_snr: bool, warnings: dict):
    """_validation_fit (simulated output, fit %, initial-state entry), its warnings added to ``warnings``."""
    yv_hat, fit_v, state, low = _validation_fit(fit, validation, intersample, accept_low_snr)
    if low:
        warnings["validation_low_snr"] = low
    if state["state"] == "estimated":
        warnings["validation_state"] = _state_warning(validation.source, state, "the validation fit is simulated")
    return yv_hat, fit_v, state


def initial_state_entry(test: InitialStateTest, state=None) -> dict:
    """The JSON of a record's initial state: "rest" or "estimated", the state the model was simulated
    from (position [m], velocity [m/s]; 0 at rest) and the test that decided."""
    x = (0.0, 0.0) if state is None else (float(state[0]), float(state[1]))
    return {"state": "estimated" if test.estimated else "rest", "position_m": x[0], "velocity_mps": x[1],
            **test.summary()}


def _state_warning(source: str, entry: dict, how: str) -> str:
    return (f"{source}: does not start at rest (Wald test p = {entry['p_value']:.3g} < {entry['level']:g}); "
            f"{how} from an estimated initial state, position {entry['position_m']:.4g} m, velocity "
            f"{entry['velocity_mps']:.4g} m/s (as MATLAB's compare)")


def _validation_fit(fit: Fit, validation, intersample: str, accept_low_snr: bool = False):
    """(simulated output, fit %, initial-state entry, low-SNR warning or None) of the fit on the validation
    record: from rest, or from its estimated initial state when the record does not start at rest."""
    uv, yv, fsv = validation.voltage_V, validation.position_m, validation.sample_rate_Hz
    low = check_excitation(uv, yv, fsv, validation.source, accept_low_snr)
    yv_rest = simulate_tf(fit.b0, fit.a1, fit.a0, uv, fsv, intersample) + fit.offset
    test = rest_test(yv - yv_rest, free_response(fit.a1, fit.a0, fsv, yv.size, intersample),
                     max_lag=_correlation_lags(fit.a1, fit.a0, fsv, yv.size))
    yv_hat = yv_rest + test.free_response if test.estimated else yv_rest
    return yv_hat, fit_percent(yv, yv_hat), initial_state_entry(test, test.coefficients if test.estimated else None), low


def _working_state(phys: PhysicalFit, record, fit_again, keep_stiffness: bool):
    """(physical fit, initial-state entry, warning or None) of the working record: the fit from rest
    kept when the record starts at rest, else refitted with the initial state (fit_again())."""
    fit, fs = phys.tf, record.sample_rate_Hz
    n = fit.residuals.size
    test = rest_test(fit.residuals, free_response(fit.a1, fit.a0, fs, n, fit.intersample),
                     max_lag=_correlation_lags(fit.a1, fit.a0, fs, n))
    if not test.estimated:
        return phys, initial_state_entry(test), None
    if keep_stiffness:  # k kept: b0 = gain/m is tied to a0 = k/m, the state is not a linear parameter
        from dataclasses import replace

        yhat = fit.yhat + test.free_response
        y = record.position_m
        tf = replace(fit, yhat=yhat, residuals=y - yhat, fit_percent=fit_percent(y, yhat),
                     initial_state=np.array(test.coefficients, dtype=float))
        entry = initial_state_entry(test, test.coefficients)
        return replace(phys, tf=tf), entry, _state_warning(
            record.source, entry, "with the stiffness kept m and c are fitted from rest (biased by the start's "
            "transient) and the fit % is")
    phys = fit_again()
    entry = initial_state_entry(test, phys.tf.initial_state)
    return phys, entry, _state_warning(record.source, entry, "the model was fitted")


def _integrating_fit(u, y, fs_Hz: float, gain: float, intersample: str, source: str,
                     accept_low_snr: bool = False) -> PhysicalFit:
    """b0 / (s^2 + a1 s): an integrating plant (no spring, k = 0). The output-error fit from rest when it
    explains the record and determines b0 and a1 (_determined_integrator); otherwise, since an integrator's simulation from rest
    drifts with every force the linear model lacks (friction, a constant force), the equation-error
    estimate on the measured motion: the acceleration (second difference) regressed on the input held
    over the sample and the velocity (central difference), b0 u - a1 v. Its fit % is still the
    simulation's from rest, as for every model."""
    try:
        free = fit_second_order(u, y, fs_Hz, intersample=intersample, keep_stiffness_a0=0.0, source=source,
                                accept_low_snr=accept_low_snr)
    except Failure:
        free = None
    if free is None or not _determined_integrator(free):
        try:
            free = _equation_error_integrating(u, y, fs_Hz, intersample)
        except Failure:
            if free is None:
                raise
    m, c, k, cov = _tf_to_physical(free.b0, free.a1, 0.0, free.covariance, gain)
    cov_col = _tf_to_physical(free.b0, free.a1, 0.0, free.covariance_coloured, gain)[3]
    return PhysicalFit(m, c, 0.0, cov, gain, True, free, cov_col)


#: an integrator's output-error fit from rest is kept when it explains this much of the record and its
#: b0 and a1 are determined allowing for the residual's colour; below, the simulation drifts with forces
#: the linear model lacks and its b0 and a1 are whatever best bends that drift
INTEGRATOR_MIN_FIT_PERCENT = 50.0


def _determined_integrator(fit: Fit) -> bool:
    if not fit.fit_percent >= INTEGRATOR_MIN_FIT_PERCENT or fit.covariance_coloured is None:
        return False
    std = np.sqrt(np.clip(np.diag(fit.covariance_coloured)[:2], 0.0, None))
    return bool(std[0] <= MAX_RELATIVE_STD * abs(fit.b0) and std[1] <= MAX_RELATIVE_STD * abs(fit.a1))


def _equation_error_integrating(u, y, fs_Hz: float, intersample: str) -> Fit:
    T = 1.0 / fs_Hz
    acc = (y[2:] - 2.0 * y[1:-1] + y[:-2]) / T**2
    vel = (y[2:] - y[:-2]) / (2.0 * T)
    u_held = 0.5 * (u[1:-1] + u[:-2])  # the input over the two intervals the second difference spans
    X = np.column_stack([u_held, -vel])
    theta, *_ = np.linalg.lstsq(X, acc, rcond=None)
    b0, a1 = float(theta[0]), float(theta[1])
    if not (b0 > 0 and a1 > 0):
        raise Failure(f"the equation-error fit of an integrating plant gave b0 = {b0:.4g}, a1 = {a1:.4g}: not a "
                      "physical drive (check the signs and columns of the record)")
    r = acc - X @ theta
    inv = np.linalg.pinv(X.T @ X)
    s2 = float(r @ r) / max(r.size - 2, 1)
    cov = np.zeros((3, 3))
    cov[:2, :2] = s2 * inv
    cov_col = np.zeros((3, 3))
    cov_col[:2, :2] = hac_covariance(X, r, max(25, int(10 * fs_Hz / a1)) if a1 > 0 else 25, inv=inv)
    yhat = simulate_tf(b0, a1, 0.0, u, fs_Hz, intersample)
    return Fit(b0=b0, a1=a1, a0=0.0, covariance=cov, offset=0.0, offset_std=0.0, fit_percent=fit_percent(y, yhat),
               yhat=yhat, residuals=y - yhat, converged=True, n_iterations=0, message="equation error",
               intersample=intersample, sample_rate_Hz=fs_Hz, sigma=float(np.std(y - yhat)), n_parameters=2,
               fixed=("a0",), covariance_coloured=cov_col)


#: a spring whose force k x explains less than this share of the equation error that the input, the velocity
#: and the static forces (a constant, a Coulomb friction) leave is not in the data: an integrating plant whose
#: fit with a spring bends the drift of the forces the linear model lacks (measured: drives 0.00004-0.03,
#: stages with a spring 0.93-0.9994)
SPRING_MIN_SHARE = 0.2


def spring_share(u, y, fs_Hz: float) -> float:
    """The share of the equation error (second difference of the position) that k x explains beyond the
    input held over the sample, the velocity, a constant force and a Coulomb friction -sign(v): 1 - RSS
    with x / RSS without. Near 0 for a drive on a rail (closed loop or not), near 1 for a stage with a spring.

    Every column is low-passed alike (a linear filter keeps the equation's linear terms): the position's
    noise, twice differenced, grows as f^2 and would otherwise bury a spring the output-error fit determines;
    the columns are scaled to unit norm, so that the share does not depend on the record's units."""
    from scipy.signal import butter, filtfilt

    T = 1.0 / fs_Hz
    acc = (y[2:] - 2.0 * y[1:-1] + y[:-2]) / T**2
    vel = (y[2:] - y[:-2]) / (2.0 * T)
    X = np.column_stack([0.5 * (u[1:-1] + u[:-2]), -vel, np.ones(vel.size), -np.sign(vel), -y[1:-1]])
    if acc.size > 30:
        b, a = butter(2, SHARE_LOWPASS)
        acc, X = filtfilt(b, a, acc), filtfilt(b, a, X, axis=0)
    norms = np.linalg.norm(X, axis=0)
    X = X / np.where(norms > 0, norms, 1.0)
    an = float(np.linalg.norm(acc))
    if not an > 0.0 or not np.isfinite(an):
        return 1.0
    acc = acc / an

    def rss(M):
        r = acc - M @ np.linalg.lstsq(M, acc, rcond=None)[0]
        return float(r @ r)

    without = rss(X[:, :4])
    if not without > 0.0 or not np.isfinite(without):
        return 1.0
    return 1.0 - rss(X) / without


#: the equation error's low-pass (a fraction of the Nyquist frequency) in spring_share
SHARE_LOWPASS = 0.05


def _integrating_choice(u, y, fs_Hz, gain, intersample, source, accept_low_snr=False):
    """(the integrating fit (k = 0), a note) for a record the fit with a spring failed on (a free fit that
    succeeds has a determined a0 > 0, and nests the integrator), or (None, None) when it fails too."""
    try:
        integ = _integrating_fit(u, y, fs_Hz, gain, intersample, source, accept_low_snr)
    except (Failure, InputError):  # not an integrator either: the free fit's error stands
        return None, None
    how = ("the equation-error estimate on the measured motion (the simulation from rest of a linear integrator "
           f"drifts here: fit {integ.tf.fit_percent:.3g} %; the forces it lacks, e.g. friction or a constant force, "
           "are what nanocal diagnose looks for)") if integ.tf.message == "equation error" else "the output-error fit"
    return integ, (f"{source}: no spring (k = 0): the data are those of an integrating plant, b0 / (s^2 + a1 s) "
                   "(the fit with a spring failed); "
                   f"m and c are {how}")


def _spring_choice(phys, failed, record, gain: float, intersample: str, accept_low_snr: bool, warnings: dict):
    """(physical fit, failure) of a generic record that may have no spring (a drive on a rail): the integrating
    fit b0 / (s^2 + a1 s) when the fit with a spring failed or the data show no spring (spring_share), with a
    note under warnings["spring"]; else the fit with a spring as it was."""
    u, y, fs = record.voltage_V, record.position_m, record.sample_rate_Hz
    share = spring_share(u, y, fs)
    if phys is not None and share >= SPRING_MIN_SHARE:
        return phys, failed
    integ, spring_note = _integrating_choice(u, y, fs, gain, intersample, record.source, accept_low_snr)
    if integ is None:
        return phys, failed
    if phys is not None:  # the fit with a spring succeeded, but its k is not in the data
        spring_note = spring_note.replace("(the fit with a spring failed)", (
            f"(a spring k x explains {100 * share:.2g} % of the motion's equation error that the input, "
            f"the velocity and the static forces leave, under {100 * SPRING_MIN_SHARE:g} %; the fit with a "
            f"spring gave k = {phys.stiffness_N_per_m:.4g} N/m, bending the drift of the missing forces)"))
    warnings["spring"] = spring_note
    return integ, None


def identify(
    record,
    model=None,
    validation=None,
    *,
    intersample: str = "zoh",
    generic: bool = False,
    keep_stiffness: bool = False,
    offset: bool = False,
    keep_law: bool = False,
    unusual_stage: bool = False,
    accept_low_snr: bool = False,
) -> IdentifyResult:
    """Identify the linear model from an open-loop working record (a nanocal.records.Record, or a record
    file's path) and check it on a ``validation`` record (fit % only).

    ``model`` (after the record: the older order is swapped back with a DeprecationWarning; default: the thesis
    rig, and the result warns, topic "thesis_gain", that its kf kd was used) gives kf kd for the physical values and,
    with ``keep_stiffness``, the stiffness k that is kept (m and c estimated, section 6.3).
    ``offset`` also estimates a constant output offset. The result's ``model`` is the input model
    with the identified m, c (and k): its plant spring is linear (k x), since a second-order fit
    says nothing of the flexure law's errorL/errorN, which the model keeps for the controller's
    feedforward; ``keep_law`` keeps the input model's law as the plant's spring (a model whose law
    was tuned), except for a ``generic`` record (not from the rig).

    On the rig's records (not ``generic``), a mass or stiffness more than UNIT_SLIP_FACTOR times the model's
    is refused as a unit slip (mV, mm) unless ``unusual_stage``. A record whose position the response test
    cannot tell from noise is refused unless ``accept_low_snr`` (then fitted, with a "low_snr" warning).

    Raises InputError (naming the record) for a record that cannot identify the model and
    Failure for a fit that does not converge or gives no physical model.
    """
    from nanocal.model import as_model, records_first
    from nanocal.records import as_record

    record, model = records_first(record, model, "identify", "record")
    intersample = check_intersample(str(getattr(intersample, "value", intersample)))
    thesis_gain = model is None  # the thesis rig's kf kd, which the physical values then use
    model = as_model(model, default=True)
    record = as_record(record, kind="open", generic=generic)
    if validation is not None:
        validation = as_record(validation, "validation", kind="open", generic=generic)
    u, y, fs = record.voltage_V, record.position_m, record.sample_rate_Hz
    warnings = {"thesis_gain": thesis_gain_note(model)} if thesis_gain and not generic else {}
    warnings |= _record_warnings(record, offset, check_excitation(u, y, fs, record.source, accept_low_snr))
    kept_k = model.linear.stiffness_N_per_m if keep_stiffness else None

    if kept_k == 0.0 and offset:
        raise InputError("offset cannot be estimated with the stiffness kept at k = 0 (a drive without a spring): a "
                         "constant output offset is then the initial position, which never decays; leave it out",
                         parameter="offset")

    def fit_once(initial_state=False):
        if kept_k == 0.0:  # a drive model kept without a spring: the integrating plant b0 / (s^2 + a1 s)
            return _integrating_fit(u, y, fs, model.linear.gain_N_per_V, intersample, record.source, accept_low_snr)
        return fit_physical(u, y, fs, model.linear.gain_N_per_V, stiffness_N_per_m=kept_k, intersample=intersample,
                            offset=offset, source=record.source, initial_state=initial_state,
                            accept_low_snr=accept_low_snr)

    states: dict = {}
    try:
        phys, failed = fit_once(), None
    except (Failure, InputError) as exc:
        phys, failed = None, exc
    if generic and not keep_stiffness and not offset:
        phys, failed = _spring_choice(phys, failed, record, model.linear.gain_N_per_V, intersample, accept_low_snr,
                                      warnings)
    if phys is None:
        _refuse_unfitted(failed, offset, u, y)
    if not generic and not unusual_stage:
        _check_unit_slip(phys, model, record.source)
    # a record that does not start at rest (cut mid-motion) is fitted from its estimated initial state
    if phys.stiffness_N_per_m == 0.0:  # no spring: a position offset never decays, so no rest test is made
        states["working"] = {"state": "rest", "position_m": 0.0, "velocity_mps": 0.0,
                             "test": "not made: without a spring the initial position's response never decays"}
        state_warning = None
    else:
        phys, states["working"], state_warning = _working_state(phys, record, lambda: fit_once(True), keep_stiffness)
    if state_warning is not None:
        warnings.pop("start", None)  # the start is the estimated state, not an encoder offset
        warnings["initial_state"] = state_warning
    fit = phys.tf
    resid = residual_analysis(u, fit.residuals)
    yv_hat = fit_v = states["validation"] = None
    if validation is not None:
        yv_hat, fit_v, states["validation"] = _checked_validation(fit, validation, intersample, accept_low_snr,
                                                                  warnings)
    new, linearised, shift, mismatch = _checked_update(model, phys, record, generic=generic,
                                                       keep_stiffness=keep_stiffness, keep_law=keep_law)
    if mismatch:
        warnings["model"] = _MISMATCH_WARNING
    if not resid["passed"] and _residual_warning(resid) is not None:
        warnings["residuals"] = _residual_warning(resid)
    return IdentifyResult(
        model=new, input_model=model, physical=phys, residual_test=resid, record=record,
        validation_record=validation, validation_yhat=yv_hat, validation_fit_percent=fit_v,
        intersample=intersample, generic=generic, keep_stiffness=keep_stiffness, offset=offset, keep_law=keep_law,
        spring_linearised=linearised, law_errorL_shift_N_per_m=shift, warnings_by_topic=warnings,
        initial_state=states,
    )
