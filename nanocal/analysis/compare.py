"""A model against records it was not fitted on (MATLAB's ``compare``).

Each record's measured ``voltage_V`` drives the model (open- and closed-loop records alike: in
closed loop the measured command is what reached the amplifier), with ideal instruments since the
record already holds the DAC's and the encoder's quantisation, at the record's own sample rate.
The simulated position is compared with ``position_m``:

* fit [%] = 100 (1 - ||y - yhat|| / ||y - mean(y)||) (MATLAB's normalised RMS fit);
* RMS and largest absolute error, in the record's position unit (m on the rig, the record's own
  unit on a ``generic`` system).

The simulation starts from rest (``initial_state="zero"``) or from an initial state estimated by
least squares on the model's linearised free response (``"estimate"``, MATLAB's ``compare(...,
'InitialCondition', 'e')``), exactly as ``nanocal diagnose`` simulates a record that does not
start at rest (nanocal.analysis.diagnose's start state), so that both report the same fit.

The figures over all records together ("together") use the concatenation of the records.
``compare(records, model)`` (records first, as MATLAB's ``compare(data, sys)``) returns a
:class:`CompareResult`; several models (a sequence) are compared side by side, as MATLAB's
``compare(data, m1, m2)``: one :class:`ModelComparison` per model in ``.models``. A call in the older
order, ``compare(model, records)``, still works with a DeprecationWarning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from nanocal.analysis.metrics import fit_percent
from nanocal.errors import InputError
from nanocal.model import StageModel
from nanocal.plotting import FigureItem

__all__ = ["INITIAL_STATES", "CompareResult", "ModelComparison", "RecordComparison", "compare"]

#: how a simulation starts: from rest, or from an initial state estimated from the record
INITIAL_STATES = ("zero", "estimate")
#: a simulated output this many times the record's largest |position| (or below its 1/MAX_OUTPUT_RATIO)
#: means the model does not fit the record at all (its units, its rate, another system): refused
#: rather than scored
MAX_OUTPUT_RATIO = 1e3


@dataclass(frozen=True)
class RecordComparison:
    """One model on one record: the scores and the traces they were computed from.

    ``rms_error`` and ``max_abs_error`` are in the record's position unit (m on the rig);
    ``initial_state`` is the estimated start (position, velocity and the test) or None from rest.
    """

    name: str
    samples: int
    sample_rate_Hz: float
    fit_percent: float
    rms_error: float
    max_abs_error: float
    initial_state: dict | None
    time_s: np.ndarray = field(repr=False)
    measured: np.ndarray = field(repr=False)
    simulated: np.ndarray = field(repr=False)

    @property
    def residual(self) -> np.ndarray:
        """measured - simulated, in the record's position unit."""
        return self.measured - self.simulated

    def to_dict(self) -> dict:
        return {"name": self.name, "samples": self.samples, "fit_percent": self.fit_percent,
                "rms_error": self.rms_error, "max_abs_error": self.max_abs_error,
                "initial_state": None if self.initial_state is None else dict(self.initial_state)}


@dataclass(frozen=True)
class ModelComparison:
    """One model on every record: per record, and over all records together (concatenated)."""

    name: str
    model: StageModel = field(repr=False)
    records: list[RecordComparison]
    fit_percent: float
    rms_error: float
    max_abs_error: float

    def to_dict(self) -> dict:
        return {"model": self.name, "fit_percent": self.fit_percent, "rms_error": self.rms_error,
                "max_abs_error": self.max_abs_error, "records": [r.to_dict() for r in self.records]}


@dataclass(frozen=True)
class CompareResult:
    """What ``compare`` found: ``models`` holds every model's comparison (a ModelComparison: its
    ``fit_percent``, ``rms_error`` and ``records``), in the order given. With one model,
    ``fit_percent``, ``rms_error`` and ``records`` are that model's; with several they are not
    defined (AttributeError: one model's fit is not the comparison's), read ``models[i]``.
    ``to_dict()`` is the JSON of ``nanocal compare``; ``figures()`` the report's figures."""

    models: list[ModelComparison]
    intersample: str
    generic: bool
    initial_state: str

    def _single(self, what: str) -> ModelComparison:
        if len(self.models) != 1:
            raise AttributeError(f"this comparison holds {len(self.models)} models: each model's {what} is "
                                 f".models[i].{what} ({', '.join(m.name for m in self.models)})")
        return self.models[0]

    @property
    def fit_percent(self) -> float:
        """The model's fit over all records together [%] (one model only; else ``models[i].fit_percent``)."""
        return self._single("fit_percent").fit_percent

    @property
    def rms_error(self) -> float:
        """The model's RMS error over all records together (the records' position unit; one model only)."""
        return self._single("rms_error").rms_error

    @property
    def records(self) -> list[RecordComparison]:
        """The model's comparison on each record (one model only; else ``models[i].records``)."""
        return self._single("records").records

    def to_dict(self) -> dict:
        first = self.models[0].to_dict()
        return {**first, "models": [m.to_dict() for m in self.models], "intersample": self.intersample,
                "generic": self.generic, "initial_state": self.initial_state,
                "position_unit": "the records' own" if self.generic else "m"}

    def figures(self) -> list[FigureItem]:
        """Measured against simulated, the residual in time and its spectrum (one figure each, all
        records and models), and with several models their fits side by side."""
        return _figures(self)


def _as_model(model) -> tuple[StageModel, str]:
    from nanocal.model import as_model

    return as_model(model), (model.name if isinstance(model, StageModel) else str(model))


def _as_record(record, generic: bool):
    from nanocal.records import as_record

    return as_record(record, "records", generic=generic)


def _at_rate(model: StageModel, fs: float, source: str, name: str) -> StageModel:
    """The model on a rig sampled at the record's rate; refused when it cannot be simulated there."""
    if model.rig.sample_rate_Hz == fs:
        return model
    try:
        return model.with_rig(sample_rate_Hz=float(fs))
    except ValueError as exc:
        raise InputError(f"{source}: the model {name} cannot be simulated at the record's {fs:.6g} Hz: {exc}; if the "
                         "record's time column is not in seconds, give its time_unit", parameter="time_unit") from None


def _simulate(model: StageModel, rec, name: str, intersample: str, initial_state: str):
    """(simulated position, initial-state entry or None) of one record."""
    from nanocal.analysis.diagnose.data import Segment, _StartState, held_out_mask, simulate

    u, y, fs = rec.voltage_V, rec.position_m, rec.sample_rate_Hz
    m = _at_rate(model, fs, rec.source, name)
    seg = Segment(rec.source, u, y, fs, held_out_mask(y.size))
    with np.errstate(all="ignore"):
        if initial_state == "zero":
            yhat, entry = simulate(m, seg, None, intersample), None
        else:
            yhat, entry = _estimated(m, seg, intersample)
    peak = float(np.max(np.abs(y))) if y.size else 0.0
    ok = np.all(np.isfinite(yhat))
    top = float(np.max(np.abs(yhat))) if ok and yhat.size else math.inf
    if not ok or (peak > 0 and not peak / MAX_OUTPUT_RATIO <= top <= MAX_OUTPUT_RATIO * peak):
        what = "diverges (not finite)" if not ok else (
            f"reaches {top:.4g}, {top / peak:.3g} times the record's largest |position_m| ({peak:.4g})")
        raise InputError(
            f"{rec.source}: the model {name} driven with this record's voltage_V {what}: the model does not match "
            "the record (another system, other units or another sample time: check generic, time_unit and "
            "the model file)", parameter=("generic", "time_unit"))
    return yhat, entry


def _estimated(m: StageModel, seg, intersample: str):
    """(simulated position, initial-state entry) from the estimated initial state, or from rest when the
    estimate fits the record no better than rest does: the least-squares state is linearised about rest,
    and on an integrating plant with friction (a drive at rest at its start) the data may not determine
    it, so a start of its own could make the fit worse than rest on the very record it was fitted to."""
    from nanocal.analysis.diagnose.data import _StartState, simulate
    from nanocal.sim.plant import compile_plant

    start = _StartState(m, seg, intersample, estimate=True)
    yhat, state = start.simulate(m, seg, intersample, None)
    entry = start.entry(state, current=compile_plant(m).current_is_state)
    y_rest = simulate(m, seg, None, intersample)
    sse = float(np.sum((seg.y - yhat) ** 2)) if np.all(np.isfinite(yhat)) else math.inf
    sse_rest = float(np.sum((seg.y - y_rest) ** 2))
    x = (entry["position_m"], entry["velocity_mps"])
    why = None
    if not start.test.estimated:
        why = (f"the record's start is not told from rest (p = {entry.get('p_value', float('nan')):.3g}, at level "
               f"{entry.get('level', float('nan')):g})")
    elif sse_rest <= sse:
        why = (f"the estimate fits the record no better than rest (fit {fit_percent(seg.y, yhat):.4g} % against "
               f"{fit_percent(seg.y, y_rest):.4g} % from rest)")
    if why is not None:
        entry = {**entry, "state": "rest", "position_m": 0.0, "velocity_mps": 0.0,
                 "rest_kept": f"started from rest, not from the estimated ({x[0]:.4g} m, {x[1]:.4g} m/s): {why}"}
        entry.pop("coil_current_A", None)
        return y_rest, entry
    return yhat, entry


def _scores(y: np.ndarray, yhat: np.ndarray) -> tuple[float, float, float]:
    e = y - yhat
    return fit_percent(y, yhat), float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))


def _one_model(model: StageModel, name: str, recs, intersample: str, initial_state: str) -> ModelComparison:
    rows = []
    for rec in recs:
        yhat, entry = _simulate(model, rec, name, intersample, initial_state)
        y = rec.position_m
        fp, rms, mx = _scores(y, yhat)
        t = rec.time_s
        rows.append(RecordComparison(str(rec.path) if rec.path is not None else rec.source, int(y.size),
                                     float(rec.sample_rate_Hz), fp, rms, mx, entry, t - t[0], y, yhat))
    y_all = np.concatenate([r.measured for r in rows])
    yhat_all = np.concatenate([r.simulated for r in rows])
    fp, rms, mx = _scores(y_all, yhat_all)
    return ModelComparison(name, model, rows, fp, rms, mx)


def compare(records, model, *, intersample: str = "zoh", generic: bool = False, initial_state: str = "zero",
            names: Sequence[str] | None = None) -> CompareResult:
    """Simulate ``model`` driven by each record's ``voltage_V`` and compare with its ``position_m``.

    ``records``: a Record or a record file's path, or a sequence of them (paths are read with
    ``generic``); ``model``: a StageModel or a model file's path, or a sequence of them (compared side
    by side: one result per model in ``.models``). The older order ``compare(model, records)`` is
    swapped back with a DeprecationWarning. ``intersample``: "zoh" (held input, the rig's DAC) or "foh" (ramped);
    ``initial_state``: "zero" (from rest) or "estimate" (MATLAB compare's estimated initial state);
    ``generic``: the records are not from the rig (any units; the scores are in their unit).
    ``names`` names the models in the result (default: a model file's path, else the model's name).

    Raises InputError for a record the model cannot be run on (no voltage_V, a rate the model
    cannot be simulated at, a simulation that diverges or is far out of the record's scale).
    """
    from nanocal.analysis.identify import check_intersample
    from nanocal.model import records_first

    records, model = records_first(records, model, "compare")
    intersample = check_intersample(str(getattr(intersample, "value", intersample)))
    initial_state = str(getattr(initial_state, "value", initial_state))
    if initial_state not in INITIAL_STATES:
        raise InputError(f"initial_state must be one of {', '.join(INITIAL_STATES)}, got {initial_state!r}",
                         parameter="initial_state")
    models = list(model) if isinstance(model, (list, tuple)) else [model]
    recs = list(records) if isinstance(records, (list, tuple)) else [records]
    if not models:
        raise InputError("give at least one model", parameter="model")
    if not recs:
        raise InputError("give at least one record (time_s, voltage_V, position_m)", parameter="records")
    pairs = [_as_model(m) for m in models]
    if names is not None:
        if len(names) != len(pairs):
            raise InputError(f"names: {len(names)} names for {len(pairs)} models", parameter="names")
        pairs = [(m, str(n)) for (m, _), n in zip(pairs, names)]
    recs = [_as_record(r, generic) for r in recs]
    for rec in recs:
        rec.voltage_V  # noqa: B018  (InputError naming the file when the column is missing)
        if rec.n_samples < 2:
            raise InputError(f"{rec.source}: has {rec.n_samples} sample(s); a comparison needs at least 2")
    if generic:  # another system: the rig's current limit is not its own
        pairs = [(m.for_other_system(), n) for m, n in pairs]
    comparisons = [_one_model(m, n, recs, intersample, initial_state) for m, n in pairs]
    return CompareResult(comparisons, intersample, bool(generic), initial_state)


# ---- figures ---------------------------------------------------------------------------------


def _unit(result: CompareResult, values) -> tuple[float, str]:
    """(factor, unit) of the position axes: nm/µm/mm on the rig, the record's own unit otherwise."""
    from nanocal.plotting import length_unit

    if result.generic:
        return 1.0, "record's unit"
    return length_unit(values)


def _time_figure(result: CompareResult, residual: bool) -> FigureItem:
    from nanocal.analysis.identify.figures import _envelope
    from nanocal.plotting import legend, new_figure

    recs = result.models[0].records
    fig, axes = new_figure(len(recs), 1, figsize=(11, 2.6 * len(recs) + 0.6), squeeze=False)
    traces = [r.residual if residual else r.measured for m in result.models for r in m.records]
    k, unit = _unit(result, np.concatenate(traces))
    for i, ax in enumerate(axes[:, 0]):
        rec = recs[i]
        if not residual:
            ax.plot(*_envelope(rec.time_s, rec.measured * k), color="black", lw=0.8, label="measured")
        for m in result.models:
            r = m.records[i]
            label = f"{m.name}: fit {r.fit_percent:.2f} %, RMS {r.rms_error * k:.4g} {unit}"
            ax.plot(*_envelope(r.time_s, (r.residual if residual else r.simulated) * k), lw=0.7, label=label)
        ax.set_title(Path(rec.name).name, fontsize=9)
        ax.set_ylabel(("residual " if residual else "position ") + f"[{unit}]")
        ax.grid(True, alpha=0.3)
        # outside the axes, right of the trace: inside, it hides the trace wherever it is put (a drive's moves
        # fill the whole time axis)
        legend(ax, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    axes[-1, 0].set_xlabel("time from the record's start [s]")
    if residual:
        return FigureItem("compare_residual", "Residual in time",
                          "Measured minus simulated position of each model on each record.", fig)
    return FigureItem("compare_time", "Measured against simulated",
                      "Each record's measured position and each model's simulation driven by the record's voltage_V "
                      f"({'from an estimated initial state' if result.initial_state == 'estimate' else 'from rest'}).",
                      fig)


def _spectrum_figure(result: CompareResult) -> FigureItem:
    from scipy import signal

    from nanocal.plotting import legend, new_figure

    fig, ax = new_figure(figsize=(9, 4))
    unit = "record's unit" if result.generic else "m"
    for j, m in enumerate(result.models):
        for i, r in enumerate(m.records):
            n = r.samples
            nper = int(min(max(64, n // 16), 8192, n))
            if j == 0:
                f, p = signal.welch(r.measured - r.measured.mean(), r.sample_rate_Hz, nperseg=nper)
                ax.loglog(f[1:], np.sqrt(p[1:]), color="black", lw=0.8, alpha=0.5,
                          label="measured output" if i == 0 else None)
            f, p = signal.welch(r.residual, r.sample_rate_Hz, nperseg=nper)
            ax.loglog(f[1:], np.sqrt(p[1:]), lw=0.8, label=f"residual, {m.name}" if i == 0 else None,
                      color=f"C{j}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"amplitude spectral density [{unit}/√Hz]")
    ax.grid(True, which="both", alpha=0.3)
    legend(ax, fontsize=8)
    return FigureItem("compare_spectrum", "Residual spectrum",
                      "Welch amplitude spectral density of each model's residual (measured minus simulated) and of "
                      "the measured output; a residual peak is a band the model does not follow.", fig)


def _fits_figure(result: CompareResult) -> FigureItem:
    from nanocal.plotting import legend, new_figure

    recs = result.models[0].records
    fig, ax = new_figure(figsize=(9, 3.5))
    width = 0.8 / len(result.models)
    x = np.arange(len(recs) + 1)
    for j, m in enumerate(result.models):
        vals = [r.fit_percent for r in m.records] + [m.fit_percent]
        ax.bar(x + (j - (len(result.models) - 1) / 2) * width, vals, width, label=m.name, color=f"C{j}")
    ax.set_xticks(x, [Path(r.name).name for r in recs] + ["all records"], fontsize=8)
    ax.set_ylabel("fit [%]")
    ax.set_xlabel("record")
    ax.grid(True, axis="y", alpha=0.3)
    legend(ax, fontsize=8)
    return FigureItem("compare_fits", "Fits side by side",
                      "Each model's fit (MATLAB compare's NRMSE fit) on each record and on all records together.", fig)


def _figures(result: CompareResult) -> list[FigureItem]:
    items = [_time_figure(result, False), _time_figure(result, True), _spectrum_figure(result)]
    if len(result.models) > 1:
        items.append(_fits_figure(result))
    return items
