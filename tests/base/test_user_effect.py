"""A user's own effect (CONTRACT revision 4): a package that adds one through the entry-point group
``nanocal.effects`` (tests/data/user_effect: a package and its dist-info, put on the path of a fresh
interpreter as an installed package is) is validated, stored by name, simulated and named by the
diagnosis as a built-in; without the package, a model naming it is refused in one line naming it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.helpers import TEST_DATA, run_cli

PACKAGE = TEST_DATA / "user_effect"
B = 2.0e4  # the truth's b [N s/m^2] of excursion_damping (F = b |x| v)

SCRIPT = f"""
import json, numpy as np, nanocal
from nanocal.effects import MODULES, PLUGIN_FAILURES
from nanocal.model import Effect, default_model, load
base = default_model().replace(spring="linear", effects=())
truth = base.with_effects([Effect("excursion_damping", {{"coefficient_Ns_per_m2": {B}}})])
truth.save("truth.toml")
again = load("truth.toml")
fs = base.rig.sample_rate_Hz
rng = np.random.default_rng(5)
u = np.repeat(rng.uniform(-2.0, 2.0, 500), 40)
measured = nanocal.simulate(again, u, sample_rate_Hz=fs)
without = nanocal.simulate(base, u, sample_rate_Hz=fs)
start = nanocal.identify(nanocal.simulate(base, np.repeat(rng.uniform(-2.0, 2.0, 500), 40), sample_rate_Hz=fs, seed=3),
                         base).model
res = nanocal.diagnose([measured], start)
print(json.dumps({{"loaded": "excursion_damping" in MODULES, "failures": PLUGIN_FAILURES,
                  "stored": [e.name for e in again.effects], "params": [dict(e.params) for e in again.effects],
                  "moved_m": float(np.max(np.abs(measured.position_m - without.position_m))),
                  "effects": [[e.name, dict(e.params)] for e in res.effects], "fit": res.fit_percent}}))
"""


def test_an_installed_packages_effect_is_stored_simulated_and_named_by_the_diagnosis(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PACKAGE), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    p = subprocess.run([sys.executable, "-c", SCRIPT], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["loaded"] and got["failures"] == {}
    assert got["stored"] == ["excursion_damping"] and got["params"] == [{"coefficient_Ns_per_m2": B}]
    assert got["moved_m"] > 1e-5  # the effect's force moves the stage
    names = [name for name, _ in got["effects"]]
    assert names == ["excursion_damping"], got["effects"]
    assert abs(got["effects"][0][1]["coefficient_Ns_per_m2"] / B - 1) < 0.02
    assert got["fit"]["after"] > 99.9 > got["fit"]["before"]


def test_a_model_naming_an_effect_that_is_not_installed_is_refused_in_one_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(PACKAGE))
    p = subprocess.run([sys.executable, "-c", SCRIPT.split("truth.save")[0] + "truth.save('truth.toml')"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    # this process has no such package on its path
    r = run_cli(["simulate", "--model", "truth.toml", "--out", "x.csv", "--no-report"], tmp_path, check_rc=2)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "excursion_damping" in lines[0] and "not nanocal's" in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "x.csv").exists()


def test_a_broken_effect_package_does_not_break_nanocal_and_a_model_naming_it_says_why(tmp_path):
    """An entry point whose module does not import, and one that names a built-in effect: nanocal loads the
    others; a model naming the broken one is refused with the reason."""
    dist = tmp_path / "site" / "broken_effects-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-effects\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[nanocal.effects]\nghost = no_such_package.ghost\n"
                                           "resonance = nanocal.effects.resonance\n")
    code = ("import json; from nanocal.effects import MODULES, PLUGIN_FAILURES, validate_effect\n"
            "try:\n    validate_effect('ghost', {}, 'effects[0]')\nexcept ValueError as exc:\n    msg = str(exc)\n"
            "print(json.dumps({'n': len(MODULES), 'failures': PLUGIN_FAILURES, 'msg': msg}))")
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "site"))
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    from nanocal.effects import MODULES

    assert got["n"] == len(MODULES)
    assert set(got["failures"]) == {"ghost", "resonance"}
    assert "does not load" in got["failures"]["ghost"] and "already" in got["failures"]["resonance"]
    assert got["msg"].startswith("effects[0]: the effect 'ghost'") and "no_such_package" in got["msg"]
