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
    text = (REPO / "README.md").read_text("utf-8")
    m = re.search(r"## Python API.*?```python\n(.*?)```", text, re.S)
    assert m, "README has no Python API example"
    return m.group(1)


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
