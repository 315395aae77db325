"""nanocal: system identification and calibration of compliant nano-positioning stages.

The Python API (CONTRACT.md, "Python API"): everything the commands do, without writing files::

    import nanocal
    rec = nanocal.read_record("working.csv")             # columns=, time_unit=, window=, detrend=, resample=
    model = nanocal.default_model()                      # nanocal.load_model(path); model.save(path, overwrite=True)
    own = nanocal.new_model(force_constant_N_per_V=20.0, mass_kg=0.8)   # a linear model of another stage
    fit = nanocal.identify(rec, model=model)              # .model, .fit_percent, .uncertainty, .to_dict()
    sim = nanocal.simulate(model, voltage_V, sample_rate_Hz=1000.0, seed=0)   # a Record
    dg = nanocal.diagnose([rec2], fit.model)              # .effects, .model, .fit_percent, .to_dict()
    cmp = nanocal.compare([rec2], fit.model)              # .fit_percent; compare(recs, [m1, m2]).models[i]
    pid = nanocal.tune_pid(model, rule="no-overshoot")    # .model, .to_dict()
    ff = nanocal.tune_feedforward(step_records, model)    # .model, .to_dict()
    cal = nanocal.calibrate()                             # the virtual rig, or calibrate(data="DIR")
    ch = nanocal.chirp_test(chirp_rec, model, f0_Hz=1.0, f1_Hz=250.0, rate_Hz_per_s=10.0)  # .resonances
    pr = nanocal.prbs_test(prbs_rec, model, order=10, bit_period_s=0.002)                 # .resonances
    st = nanocal.step(model, target_m=1e-4)              # the simulated rig's closed loop; .metrics, .record
    rg = nanocal.motion_range(model)                     # stress and actuator limits [m]
    cc = nanocal.cross_coupling(simulate=True)           # or cross_coupling(records) / (table_7_1=True)

Every result has ``.to_dict()`` (the command's ``--json`` keys, but for the files the command
writes and its report) and ``.figures()``: matplotlib Figures (never pyplot; the global backend is
left alone). The functions that take records and a model take the records first (identify, diagnose,
compare, tune_feedforward). Nothing here prints or writes a file. The names are imported on first use, so that
``import nanocal`` (and ``nanocal --help``) stays fast.
"""

__version__ = "0.3.0"

# public name -> (module, attribute)
_API = {
    "read_record": ("nanocal.records", "read"),
    "record_from_arrays": ("nanocal.records", "record_from_arrays"),
    "write_record": ("nanocal.records", "write_record"),
    "Record": ("nanocal.records", "Record"),
    "default_model": ("nanocal.model", "default_model"),
    "new_model": ("nanocal.analysis.start_model", "new_model"),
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
    "batch": ("nanocal.commands.batch", "batch"),
    "chirp_test": ("nanocal.analysis.frequency", "chirp_test"),
    "prbs_test": ("nanocal.analysis.frequency", "prbs_test"),
    "step": ("nanocal.workflows.rig", "step"),
    "motion_range": ("nanocal.analysis.ranges", "motion_range"),
    "cross_coupling": ("nanocal.workflows.coupling", "cross_coupling"),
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
    """The public API and the package's dunder names (not the submodules imported on the way)."""
    return sorted({n for n in globals() if n.startswith("__") and n.endswith("__")} | set(_API))
