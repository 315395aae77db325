"""The public Python API (CONTRACT.md "Python API"): the README's example runs as written and
gives the same numbers as the CLI on the same record; results carry .model, .to_dict() with
the command's JSON keys, and figures that leave matplotlib's global state alone."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import textwrap

import pytest

from tests.helpers import REPO, run_cli


def readme_api_example() -> str:
    """The example of the manual's Python API page (docs/python.md)."""
    text = (REPO / "docs" / "python.md").read_text("utf-8")
    m = re.search(r"^# Python API.*?```python\n(.*?)```", text, re.S | re.M)
    assert m, "docs/python.md has no Python API example"
    return m.group(1)


def test_the_readme_own_stage_example_writes_a_model_file(tmp_path):
    """The README's "Your own stage" Python block runs as written, twice (a notebook cell run again), and
    saves the stage it describes: the model its `nanocal new-model` line writes, value for value."""
    text = (REPO / "README.md").read_text("utf-8")
    m = re.search(r"^## Your own stage\n.*?```python\n(.*?)```", text, re.S | re.M)
    assert m, "README's 'Your own stage' has no Python example"
    for _ in range(2):
        run = subprocess.run([sys.executable, "-c", m.group(1)], cwd=tmp_path, capture_output=True, text=True,
                             timeout=600)
        assert run.returncode == 0, run.stderr
    import nanocal

    stage = nanocal.load_model(tmp_path / "my_stage.toml")
    assert stage.linear.mass_kg == 0.8 and stage.linear.force_constant_N_per_A * stage.linear.amplifier_gain_A_per_V == 20.0
    line = re.search(r"^## Your own stage\n.*?```bash\n(nanocal new-model [^\n]*)\n", text, re.S | re.M)
    assert line, "README's 'Your own stage' has no nanocal new-model line"
    args = line.group(1).split()[1:]
    args[args.index("--out") + 1] = "cli.toml"
    run_cli(args, tmp_path, check_rc=0)
    cli = nanocal.load_model(tmp_path / "cli.toml")
    assert cli.linear == stage.linear and cli.rig == stage.rig and cli.force_law == stage.force_law
    assert cli.controller == stage.controller and cli.spring == stage.spring


def _numbers(obj, path=""):
    """{path: number} of every number in a JSON value."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out.update(_numbers(v, f"{path}.{k}"))
        return out
    if isinstance(obj, list):
        out = {}
        for i, v in enumerate(obj):
            out.update(_numbers(v, f"{path}[{i}]"))
        return out
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return {path: float(obj)}
    return {}


def test_the_readme_example_runs_and_matches_the_cli(tmp_path):
    p = run_cli(["simulate", "--out", "working.csv", "--signal", "prbs", "--amplitude", "0.05", "--seed", "1"],
                tmp_path)
    assert p.returncode == 0, p.stderr
    driver = readme_api_example() + textwrap.dedent("""
        import json, sys
        print("API-JSON " + json.dumps(nanocal.fileio.to_jsonable(fit.to_dict())))
        print("PYPLOT", "matplotlib.pyplot" in sys.modules)
    """)
    run = subprocess.run([sys.executable, "-c", "import nanocal.fileio\n" + driver], cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0].startswith("m = ") and "fit" in lines[0]
    assert any(ln.startswith("validation fit") for ln in lines)
    assert "PYPLOT False" in lines  # figures made and saved without pyplot
    assert (tmp_path / "identified.toml").is_file() and (tmp_path / "bode.png").stat().st_size > 1000
    api = json.loads(next(ln for ln in lines if ln.startswith("API-JSON "))[len("API-JSON "):])

    p = run_cli(["identify", "working.csv", "--json", "--report-dir", "rep"], tmp_path)
    assert p.returncode == 0, p.stderr
    cli = json.loads(p.stdout)
    assert set(api) <= set(cli) and {"transfer_function", "physical", "fit_percent", "uncertainty"} <= set(api)
    # the command adds the files it wrote and its report; the library has no placeholders for them
    assert set(cli) - set(api) == {"model_file", "report", "reading"} and cli["model_file"] and cli["report"]
    assert [k for k in cli if k in api] == list(api)  # in the library's order
    a, c = _numbers({k: api[k] for k in ("transfer_function", "physical", "fit_percent", "uncertainty")}), \
        _numbers({k: cli[k] for k in ("transfer_function", "physical", "fit_percent", "uncertainty")})
    assert a.keys() == c.keys()
    for key in a:
        assert math.isclose(a[key], c[key], rel_tol=1e-12, abs_tol=0.0), (key, a[key], c[key])
    # the identified model the API saved is the one the command wrote
    import nanocal

    # (apart from where it came from: the command's file names its run, the API's its own model)
    def physics(path):
        d = nanocal.load_model(path).to_dict()
        d["model"] = {k: v for k, v in d["model"].items() if k not in ("name", "provenance")}
        return d

    written = nanocal.load_model(cli["model_file"])
    assert physics(tmp_path / "identified.toml") == physics(cli["model_file"])
    assert written.name.startswith("identified by nanocal identify from working.csv"), written.name
    assert [s.command for s in written.provenance] == ["identify"]


def test_import_nanocal_exports_the_api_lazily():
    code = ("import sys, nanocal; print('numpy' in sys.modules); "
            "print(sorted(n for n in ('read_record', 'default_model', 'load_model', 'identify', 'simulate', "
            "'diagnose', 'tune_pid', 'tune_feedforward', 'calibrate') if callable(getattr(nanocal, n))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "False"
    assert len(eval(out[1])) == 9
    import nanocal

    with pytest.raises(AttributeError):
        nanocal.no_such_thing  # noqa: B018


def test_tune_pid_and_feedforward_results(tmp_path):
    """tune_pid: Ku/Tu against the gain margin; the result's dict has the command's keys."""
    import nanocal

    model = nanocal.default_model()
    pid = nanocal.tune_pid(model, rule="no-overshoot")
    d = pid.to_dict()
    assert {"ultimate_gain", "ultimate_period_s", "rule", "kp", "ki", "kd"} <= set(d)
    assert pid.model.controller.kp == pytest.approx(d["kp"]) and d["margin_check"]["relative_difference_gain"] < 0.01
    p = run_cli(["tune-pid", "--json", "--report-dir", "rep"], tmp_path)
    cli = json.loads(p.stdout)
    for key in ("ultimate_gain", "ultimate_period_s", "kp", "ki", "kd"):
        assert d[key] == pytest.approx(cli[key], rel=1e-12), key
    assert [f.name for f in pid.figures()] == ["ultimate_gain"]
    # a bad rule is refused in the library's terms
    with pytest.raises(nanocal.InputError, match="^rule must be one of"):
        nanocal.tune_pid(model, rule="fast")


def test_library_errors_name_the_parameter_and_the_cli_the_option(tmp_path):
    import nanocal

    with pytest.raises(nanocal.InputError) as exc:
        nanocal.tune_pid(nanocal.default_model(), ultimate_gain=1.0)
    assert "ultimate_gain" in str(exc.value) and "--" not in str(exc.value)
    p = run_cli(["tune-pid", "--ultimate-gain", "1"], tmp_path)
    assert p.returncode == 2 and "--ultimate-gain and --ultimate-period go together" in p.stderr



# ---- the rest of the commands as library calls (issue 23) ------------------------------------------------


def _same_json(obj):
    """obj as the CLI's --json gives it (to_jsonable, then through JSON)."""
    from nanocal.fileio import to_jsonable

    return json.loads(json.dumps(to_jsonable(obj)))


def _assert_like_cli(result, cli: dict, command_keys: set[str], wording_differs=("warnings",)) -> dict:
    """result.to_dict() holds the command's JSON but for ``command_keys`` (the files it wrote, its
    report, ...), the same values (numbers equal) in the command's order."""
    api = _same_json(result.to_dict())
    assert set(cli) - set(api) == set(command_keys), (set(cli) - set(api), set(api) - set(cli))
    assert set(api) <= set(cli), set(api) - set(cli)
    assert [k for k in cli if k in api] == list(api)
    for key in api:
        if key in wording_differs:
            continue
        assert api[key] == cli[key], (key, api[key], cli[key])
    a, c = _numbers({k: api[k] for k in api if k not in wording_differs}), \
        _numbers({k: cli[k] for k in api if k not in wording_differs})
    assert a == c and a, "no number to compare"
    return api


def _cli_json(args, cwd) -> dict:
    p = run_cli([*args, "--json", "--no-report"], cwd)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_step_is_the_step_command(tmp_path):
    import nanocal

    st = nanocal.step(target_m=2e-4, rise_s=0.05, duration_s=0.6, seed=3)
    cli = _cli_json(["step", "--target", "0.0002", "--rise", "0.05", "--duration", "0.6", "--seed", "3"], tmp_path)
    api = _assert_like_cli(st, cli, {"data_file", "report"})
    assert {"target_m", "max_transient_error_m", "max_transient_error_percent", "steady_state_error_m",
            "noise_std_m", "controller"} <= set(api)
    assert st.metrics["target_m"] == 2e-4 and st.record.kind == "closed"
    assert [f.name for f in st.figures()] == ["step"]
    # a controller changed in the model is the one that runs the step
    slow = nanocal.step(nanocal.default_model().with_controller(kp=0.5 * nanocal.default_model().controller.kp),
                        target_m=2e-4, rise_s=0.05, duration_s=0.6, seed=3)
    assert slow.to_dict()["controller"]["kp"] == pytest.approx(0.5 * api["controller"]["kp"])
    with pytest.raises(nanocal.InputError, match="^law must be one of model, theoretical"):
        nanocal.step(target_m=1e-4, law="tuned")


def test_motion_range_is_the_range_command(tmp_path):
    import nanocal

    for law in ("model", "theoretical"):
        rg = nanocal.motion_range(law=law)
        cli = _cli_json(["range", "--law", law], tmp_path)
        api = _assert_like_cli(rg, cli, {"report"})
        assert api["actuator_range_m"]["peak"]["negative"] < 0 < api["actuator_range_m"]["peak"]["positive"]
    assert rg.safe_range_m < rg.mechanical_range_m
    assert [f.name for f in rg.figures()] == ["force_law", "stress", "encoder_limit", "cross_coupling", "duffing"]
    with pytest.raises(nanocal.InputError, match="^law must be one of"):
        nanocal.motion_range(law="tuned")


def test_chirp_and_prbs_tests_on_records_are_the_commands(tmp_path):
    import nanocal

    sweep = ["--f0", "1", "--f1", "200", "--rate", "25"]
    for made in (["chirp-test", *sweep, "--out", "open.csv"], ["chirp-test", *sweep, "--closed-loop", "--out", "closed.csv"],
                 ["simulate", "--signal", "prbs", "--amplitude", "0.05", "--seed", "2", "--out", "prbs.csv"]):
        assert run_cli([*made, "--no-report"], tmp_path).returncode == 0
    chirp_keys = {"seed", "data_file", "frf_file", "simulated", "observer_force", "reading", "report", "warnings"}
    for name, loop in (("open.csv", "open"), ("closed.csv", "closed")):
        rec = nanocal.read_record(tmp_path / name)
        ch = nanocal.chirp_test(rec, f0_Hz=1.0, f1_Hz=200.0, rate_Hz_per_s=25.0)
        cli = _cli_json(["chirp-test", "--measured", name, *sweep], tmp_path)
        api = _assert_like_cli(ch, cli, chirp_keys | ({"plant_frf_file"} if loop == "closed" else set()))
        assert api["loop"] == loop and api["resonances_hz"]
        assert [f.name for f in ch.figures()] == ["time_response", "frf"] + (["plant_frf"] if loop == "closed" else [])
    pr = nanocal.prbs_test(nanocal.read_record(tmp_path / "prbs.csv"))
    cli = _cli_json(["prbs-test", "--measured", "prbs.csv"], tmp_path)
    api = _assert_like_cli(pr, cli, {"periods", "seed", "data_file", "simulated", "frf_file", "reading", "report",
                                     "warnings"})
    assert api["resonances_hz"] and [f.name for f in pr.figures()] == ["time_response", "frf"]
    with pytest.raises(nanocal.InputError, match="closed-loop record"):
        nanocal.prbs_test(nanocal.read_record(tmp_path / "closed.csv"))
    with pytest.raises(nanocal.InputError, match="^f1_Hz = 900 Hz is not below the Nyquist"):
        nanocal.chirp_test(nanocal.read_record(tmp_path / "open.csv"), f0_Hz=1.0, f1_Hz=900.0)


def test_cross_coupling_is_the_cross_coupling_command(tmp_path):
    import nanocal

    grid = dict(x_targets_m=[2e-4, -2e-4], y_values_m=[0.0, 1e-3, 2e-3], duration_s=1.0, seed=4)
    cc = nanocal.cross_coupling(simulate=True, coupling_scale=0.7, **grid)
    cli = _cli_json(["cross-coupling", "--simulate", "--coupling-scale", "0.7", "--x-targets", "0.0002,-0.0002",
                     "--y-values", "0,0.001,0.002", "--duration", "1", "--seed", "4"], tmp_path)
    api = _assert_like_cli(cc, cli, {"reading", "report", "warnings"})
    assert api["mode"] == "simulated" and len(api["lines"]) == 2 and api["simulated_coupling_scale"] == 0.7
    assert [f.name for f in cc.figures()] == ["cross_coupling"]
    # the same records, written and analysed as measured ones
    names = []
    for x, y, rec in cc.simulated:
        names.append(f"x{x * 1e3:+g}_y{y * 1e3:g}.csv")
        nanocal.write_record(tmp_path / names[-1], rec)
    measured = nanocal.cross_coupling([nanocal.read_record(tmp_path / n) for n in names])
    cli = _cli_json(["cross-coupling", *names], tmp_path)
    api = _assert_like_cli(measured, cli, {"reading", "report", "warnings"})
    assert api["mode"] == "records" and api["lines"] == _same_json(cc.to_dict())["lines"]
    table = nanocal.cross_coupling(table_7_1=True)
    _assert_like_cli(table, _cli_json(["cross-coupling", "--table-7-1"], tmp_path), {"reading", "report", "warnings"})
    with pytest.raises(nanocal.InputError, match="exactly one"):
        nanocal.cross_coupling(simulate=True, table_7_1=True)
    with pytest.raises(nanocal.InputError, match="^coupling_scale must be >= 0"):
        nanocal.cross_coupling(simulate=True, coupling_scale=-1.0)


#: keys only a command knows: the files it wrote and its report folder
COMMAND_PLACEHOLDERS = {"model_file", "report", "data_file", "frf_file", "plant_frf_file", "mat_file"}


def test_library_results_hold_no_command_placeholders():
    """to_dict() of the library's results has no model_file/report (None until a command fills them)."""
    import nanocal

    model = nanocal.default_model()
    u = nanocal.signals.prbs(10, 0.002, 0.05, model.rig.sample_rate_Hz, periods=3, seed=1).signal
    rec = nanocal.simulate(model, u, seed=1)
    steps = [nanocal.step(model, target_m=t, duration_s=1.5, seed=i).record
             for i, t in enumerate((1e-4, 5e-4, -1e-4, -5e-4))]
    results = {
        "identify": nanocal.identify(rec, model=model),
        "tune_pid": nanocal.tune_pid(model, rule="no-overshoot"),
        "tune_feedforward": nanocal.tune_feedforward(steps, model),
        "prbs_test": nanocal.prbs_test(rec, model),
        "chirp_test": nanocal.chirp_test(rec, model, f0_Hz=1.0, f1_Hz=200.0, rate_Hz_per_s=10.0),
        "step": nanocal.step(model, target_m=1e-4, duration_s=0.5),
        "motion_range": nanocal.motion_range(model),
        "cross_coupling": nanocal.cross_coupling(table_7_1=True),
    }
    for name, result in results.items():
        d = result.to_dict()
        assert not COMMAND_PLACEHOLDERS & set(d), (name, COMMAND_PLACEHOLDERS & set(d))
        assert all(f.figure.__class__.__name__ == "Figure" for f in result.figures()), name


def test_dir_of_nanocal_lists_the_api_only():
    code = ("import nanocal; before = dir(nanocal); nanocal.identify; nanocal.step; import nanocal.model; "
            "print(sorted(before) == sorted(dir(nanocal))); "
            "print(sorted(n for n in dir(nanocal) if not (n.startswith('__') and n.endswith('__'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    import nanocal

    public = eval(out[1])
    assert out[0] == "True"  # names imported on first use, and submodules, do not show up
    assert public == sorted(nanocal.__all__[1:]) and "annotations" not in public
    assert set(public) == {"read_record", "record_from_arrays", "write_record", "Record", "default_model", "new_model",
                           "load_model", "StageModel", "Effect", "identify", "simulate", "diagnose", "compare",
                           "tune_pid", "tune_feedforward", "calibrate", "batch", "fit_percent", "chirp_test", "prbs_test",
                           "step", "motion_range", "cross_coupling", "InputError", "Failure", "NanocalError"}
    for name in public:
        assert getattr(nanocal, name) is not None, name


def _public_modules() -> list[str]:
    import pkgutil

    import nanocal

    names = ["nanocal"]
    for info in pkgutil.walk_packages(nanocal.__path__, "nanocal."):
        if not any(part.startswith("_") for part in info.name.split(".")[1:]):
            names.append(info.name)
    return names


@pytest.mark.parametrize("module", _public_modules())
def test_every_public_module_defines_all_and_its_names_exist(module):
    import importlib

    mod = importlib.import_module(module)
    assert "__all__" in vars(mod), f"{module} has no __all__"
    names = list(mod.__all__)
    assert all(isinstance(n, str) for n in names) and len(set(names)) == len(names), module
    missing = [n for n in names if not hasattr(mod, n)]
    assert not missing, f"{module}.__all__ names what it does not define: {missing}"


def test_public_classes_and_results_have_docstrings_and_typed_fields():
    import dataclasses
    import inspect

    import nanocal
    from nanocal import model
    from nanocal.analysis import coupling, feedforward, frequency, identify, pid, ranges
    from nanocal.workflows import calibrate, rig

    for name in ("StageModel", "Effect", "Record", "InputError", "Failure", "NanocalError"):
        assert inspect.getdoc(getattr(nanocal, name)), name
    for cls in (model.StageModel, model.Effect, model.Linear, model.Flexure, model.ForceLaw, model.LawSide, model.Rig, model.Controller,
                identify.IdentifyResult, pid.PidResult, feedforward.FeedforwardResult, frequency.ChirpResult,
                frequency.PrbsResult, rig.StepTest, rig.OpenLoopRun, ranges.RangeResult, coupling.CouplingResult,
                calibrate.Calibration):
        assert cls.__doc__ and not cls.__doc__.startswith(cls.__name__ + "("), cls  # not the dataclass default
        hints = {f.name: f.type for f in dataclasses.fields(cls)}
        assert not [k for k, t in hints.items() if t in ("Any", "object", "object | None")], (cls, hints)


def test_paths_are_taken_where_a_record_or_model_is_meant_and_other_types_are_told_what_to_pass(tmp_path):
    """Issue 25 item 10: a path where a record or model is meant is read; any other type is a TypeError
    that names the parameter and what to pass, never a raw AttributeError."""
    import nanocal

    prbs = str(REPO / "data" / "example-rig" / "prbs.csv")
    nanocal.default_model().save(tmp_path / "m.toml")
    by_path = nanocal.identify(prbs, model=str(tmp_path / "m.toml"))
    by_object = nanocal.identify(nanocal.read_record(prbs), model=nanocal.default_model())
    assert by_path.to_dict()["physical"] == by_object.to_dict()["physical"]
    rec = nanocal.read_record(prbs)
    cases = [
        (lambda: nanocal.identify(42), r"^record must be a nanocal Record \(nanocal.read_record\(path\)\) or the path"),
        (lambda: nanocal.identify(rec, validation=3.5), r"^validation must be a nanocal Record"),
        (lambda: nanocal.identify(rec, model=object()), r"^model must be a nanocal.StageModel"),
        (lambda: nanocal.diagnose([rec, 7], by_path.model), r"^records\[1\] must be a nanocal Record"),
        (lambda: nanocal.diagnose(rec, {"m": 1}), r"^model must be a nanocal.StageModel"),
        (lambda: nanocal.simulate(nanocal.default_model(), rec), r"^voltage_V must be an array of the input \[V\]; "
                                                                 r"for a Record pass record.voltage_V"),
        (lambda: nanocal.tune_pid(1.0), r"^model must be a nanocal.StageModel"),
        (lambda: nanocal.tune_feedforward(rec, 3), r"^model must be a nanocal.StageModel"),
        (lambda: nanocal.prbs_test(b"bytes"), r"^record must be a nanocal Record"),
        (lambda: nanocal.motion_range([1]), r"^model must be a nanocal.StageModel"),
    ]
    for call, message in cases:
        with pytest.raises(TypeError, match=message):
            call()


def test_diagnosed_effects_are_effects_of_one_type():
    """dg.effects holds Effects (DiagnosedEffect: an Effect with what the diagnosis says of it), equal to the
    diagnosed model's own where the reported form is the model's."""
    import numpy as np

    import nanocal

    truth = nanocal.default_model().replace(spring="linear").with_effects(
        [nanocal.Effect("time_delay", {"delay_s": 2.5e-3})])
    u = 0.05 * np.sign(np.sin(np.arange(6000) * 0.05)) + 0.02 * np.random.default_rng(3).standard_normal(6000)
    rec = nanocal.simulate(truth, u, seed=1)
    dg = nanocal.diagnose([rec], truth.with_effects([]))
    assert [e.name for e in dg.effects] == ["time_delay"]
    found = dg.effects[0]
    assert isinstance(found, nanocal.Effect) and found == dg.model.effects[-1]
    assert found.params["delay_s"] == pytest.approx(2.5e-3, rel=0.02)
    assert found.to_dict() == dg.to_dict()["effects"][0] and found.meaning and found.uncertainty["delay_s"] > 0


def _deprecated(call):
    """(the result of ``call()``, the DeprecationWarnings it raised)."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = call()
    return result, [w for w in caught if issubclass(w.category, DeprecationWarning)]


def test_one_argument_order_records_then_model_and_the_old_orders_warn_with_the_new_call(tmp_path):
    """CONTRACT rev. 4: identify, diagnose, compare and tune_feedforward take the records first; a call with
    the model first still gives the same result, with a DeprecationWarning that shows the new call and points
    at the caller's line."""
    import warnings

    import numpy as np

    import nanocal

    truth = nanocal.default_model().replace(spring="linear").with_effects(
        [nanocal.Effect("time_delay", {"delay_s": 2.5e-3})])
    u = 0.05 * np.sign(np.sin(np.arange(4000) * 0.05)) + 0.02 * np.random.default_rng(3).standard_normal(4000)
    rec = nanocal.simulate(truth, u, seed=1)
    start = truth.with_effects([])
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the new order warns of nothing
        new = {"identify": nanocal.identify(rec, start).to_dict()["physical"],
               "compare": nanocal.compare(rec, start).fit_percent,
               "diagnose": nanocal.diagnose([rec], start).to_dict()["effects"]}
    old_calls = {"identify": lambda: nanocal.identify(start, rec).to_dict()["physical"],
                 "compare": lambda: nanocal.compare(start, rec).fit_percent,
                 "diagnose": lambda: nanocal.diagnose(start, [rec]).to_dict()["effects"]}
    for name, call in old_calls.items():
        result, caught = _deprecated(call)
        assert result == new[name], name
        assert len(caught) == 1 and caught[0].filename == __file__, (name, caught)
        records = "record" if name == "identify" else "records"
        assert f"give {records} first, then the model: nanocal.{name}({records}, model, ...)" in \
            str(caught[0].message), caught[0].message
    # tune_feedforward: the settled steps of the simulated rig, in both orders
    model = nanocal.default_model()
    steps = [nanocal.step(model, target_m=t, duration_s=1.2, seed=4).record for t in (2e-4, -2e-4)]
    ff_new = nanocal.tune_feedforward(steps, model).to_dict()
    ff_old, caught = _deprecated(lambda: nanocal.tune_feedforward(model, steps).to_dict())
    assert len(caught) == 1 and "nanocal.tune_feedforward(step_records, model, ...)" in str(caught[0].message)
    assert ff_old["positive"] == ff_new["positive"] and ff_old["negative"] == ff_new["negative"]
    # a model file's path (.toml) where the records belong is the old order too
    start.save(tmp_path / "start.toml")
    by_path, caught = _deprecated(lambda: nanocal.compare(str(tmp_path / "start.toml"), rec).fit_percent)
    assert by_path == new["compare"] and len(caught) == 1


def test_compare_with_two_models_gives_one_result_per_model():
    import numpy as np

    import nanocal
    from nanocal.analysis.metrics import fit_percent

    m1 = nanocal.default_model().replace(spring="linear")
    m2 = m1.with_linear(mass_kg=1.3 * m1.linear.mass_kg)
    u = 0.05 * np.sign(np.sin(np.arange(3000) * 0.07))
    rec = nanocal.simulate(m1, u, seed=5)
    res = nanocal.compare(rec, [m1, m2], names=["right", "heavy"])
    assert [m.name for m in res.models] == ["right", "heavy"]
    fits = [m.fit_percent for m in res.models]
    # each the fit of that model alone, from its own simulation (MATLAB's NRMSE fit, computed here)
    for m, model in zip(res.models, (m1, m2)):
        alone = nanocal.compare(rec, model)
        assert m.fit_percent == alone.fit_percent
        assert m.fit_percent == pytest.approx(fit_percent(rec.position_m, alone.records[0].simulated), abs=1e-12)
    assert fits[0] > 99.0 and fits[1] < fits[0] - 1.0
    with pytest.raises(AttributeError, match=r"holds 2 models: each model's fit_percent is \.models\[i\]"):
        res.fit_percent  # noqa: B018


def test_the_api_reference_names_every_name_of_the_api():
    """docs/api.md has a heading `nanocal.NAME` for each name of nanocal's API (dir(nanocal)), and only those,
    each followed by a mkdocstrings directive for where nanocal._API says the name is defined."""
    import nanocal

    text = (REPO / "docs" / "api.md").read_text("utf-8")
    sections = dict(re.findall(r"^### `nanocal\.(\w+)`\n+::: ([\w.]+)", text, re.M))
    assert set(sections) == set(nanocal._API), (sorted(set(nanocal._API) - set(sections)),
                                                sorted(set(sections) - set(nanocal._API)))
    for name, target in sections.items():
        module, attr = nanocal._API[name]
        got_module, _, got_attr = target.rpartition(".")
        obj = getattr(__import__(got_module, fromlist=[got_attr]), got_attr)
        assert obj is getattr(nanocal, name), f"docs/api.md documents {target} as nanocal.{name}"
