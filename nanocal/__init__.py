"""nanocal: system identification and calibration of compliant nano-positioning stages.

The Python API (CONTRACT.md, "Python API"): everything the commands do, without writing files::

    import nanocal
    rec = nanocal.read_record("working.csv")             # columns=, time_unit=, window=, detrend=, resample=
    model = nanocal.default_model()                      # nanocal.load_model(path); model.save(path)
    fit = nanocal.identify(rec, model=model)              # .model, .fit_percent, .uncertainty, .to_dict()
    sim = nanocal.simulate(model, voltage_V, sample_rate_Hz=1000.0, seed=0)   # a Record
    dg = nanocal.diagnose([rec2], fit.model)              # .effects, .model, .fit_percent, .to_dict()
    pid = nanocal.tune_pid(model, rule="no-overshoot")    # .model, .to_dict()
    ff = nanocal.tune_feedforward(step_records, model)    # .model, .to_dict()
    cal = nanocal.calibrate()                             # the virtual rig, or calibrate(data="DIR")

Every result has ``.figures()``: matplotlib Figures (never pyplot; the global backend is left
alone). Nothing here prints or writes a file. The names are imported on first use, so that
``import nanocal`` (and ``nanocal --help``) stays fast.
"""

from __future__ import annotations

__version__ = "0.3.0"

# public name -> (module, attribute)
_API = {
    "read_record": ("nanocal.records", "read"),
    "record_from_arrays": ("nanocal.records", "record_from_arrays"),
    "write_record": ("nanocal.records", "write_record"),
    "Record": ("nanocal.records", "Record"),
    "default_model": ("nanocal.model", "default_model"),
    "load_model": ("nanocal.model", "load"),
    "StageModel": ("nanocal.model", "StageModel"),
    "Effect": ("nanocal.model", "Effect"),
    "identify": ("nanocal.analysis.identify", "identify"),
    "simulate": ("nanocal.workflows.rig", "simulate"),
    "diagnose": ("nanocal.analysis.diagnose", "diagnose"),
    "compare": ("nanocal.analysis.compare", "compare"),
    "tune_pid": ("nanocal.analysis.pid", "tune_pid"),
    "tune_feedforward": ("nanocal.analysis.feedforward", "tune_feedforward"),
    "calibrate": ("nanocal.workflows.calibrate", "calibrate"),
    "fit_percent": ("nanocal.analysis.metrics", "fit_percent"),
    "InputError": ("nanocal.errors", "InputError"),
    "Failure": ("nanocal.errors", "Failure"),
    "NanocalError": ("nanocal.errors", "NanocalError"),
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'nanocal' has no attribute {name!r}") from None
    import importlib

    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # later look-ups are plain attribute reads
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
