"""Issue 26: what a model or a file may ask of nanocal is bounded before any work (no hang, no unbounded
memory), each case as a user meets it (its command in the test's docstring)."""

from __future__ import annotations

import numpy as np
import pytest

from nanocal.model import Effect, default_model
from tests.helpers import RESOURCES, run_cli


def _rig_with(tmp_path, old: str, new: str, name: str = "m.toml"):
    text = (RESOURCES / "thesis_rig.toml").read_text()
    assert old in text
    (tmp_path / name).write_text(text.replace(old, new))
    return name


@pytest.mark.parametrize("args", [
    ["simulate", "--duration", "1", "--out", "o.csv", "--model", "eN.toml", "--no-report"],
    ["diagnose", "rec.csv", "--model", "eN.toml", "--no-report"],
    ["chirp-test", "--model", "eN.toml", "--f1", "100", "--rate", "100", "--out", "c.csv", "--no-report"],
], ids=["simulate", "diagnose", "chirp-test"])
def test_a_stiffness_the_rate_cannot_resolve_is_refused_before_any_kernel_runs(tmp_path, args):
    """`sed 's/errorN = 1.6/errorN = 1e14/' thesis_rig.toml > eN.toml; nanocal simulate --duration 1 --out o.csv
    --model eN.toml --no-report` ran for over 10 minutes and ignored Ctrl-C: 3.8e7 RK4 sub-steps per sample."""
    _rig_with(tmp_path, "errorN = 1.6", "errorN = 1e14", "eN.toml")
    if "rec.csv" in args:
        (tmp_path / "rec.csv").write_bytes((RESOURCES.parents[1] / "data" / "example-rig" / "prbs.csv").read_bytes())
    p = run_cli(args, tmp_path, timeout=600)  # a safety net against a hang, not a measure of speed
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("error: ") and "RK4 sub-steps per sample" in line and "--model" in line, line
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "c.csv").exists()


def test_a_long_simulation_returns_to_python_between_pieces_with_the_same_result(monkeypatch):
    """The open-loop kernel runs in pieces of at most CHUNK_STEPS sub-steps (a signal is answered between
    them), and the pieces give the one call's result bit for bit, for every kind of plant and both holds."""
    import nanocal.sim.plant as P

    base = default_model()
    models = [base, base.replace(spring="linear"), base.with_effects([Effect("coulomb_friction", {"force_N": 0.5})]),
              base.with_effects([Effect("actuator_lag", {"time_constant_s": 1e-3})]),
              base.with_effects([Effect("resonance", {"frequency_hz": 150.0, "damping_ratio": 0.02, "weight": 0.05})]),
              base.with_effects([Effect("saturation", {"limit_A": 0.3})]),
              base.with_effects([Effect("time_delay", {"delay_s": 2e-3})])]
    u = 0.4 * np.sign(np.sin(np.arange(3000) * 0.013)) + 0.1 * np.random.default_rng(0).standard_normal(3000)
    calls = []
    kernel = P._open_loop_kernel

    def counted(*args):
        calls.append(args[0].size)
        return kernel(*args)

    monkeypatch.setattr(P, "_open_loop_kernel", counted)
    for m in models:
        plant = P.compile_plant(m)
        for intersample in ("zoh", "foh"):
            monkeypatch.setattr(P, "CHUNK_STEPS", 10**12)
            calls.clear()
            whole = P.propagate(plant, u, 1e-3, intersample=intersample)
            assert calls == [u.size]
            monkeypatch.setattr(P, "CHUNK_STEPS", 250)
            calls.clear()
            pieces = P.propagate(plant, u, 1e-3, intersample=intersample)
            assert len(calls) > 5, (m.effects, calls)
            for a, b in zip(whole, pieces):
                np.testing.assert_array_equal(a, b)


def test_the_sub_step_limit_is_the_simulator_s_and_names_the_model():
    import nanocal
    from nanocal.sim.plant import MAX_SUBSTEPS_PER_SAMPLE

    from nanocal.model import ForceLaw, LawSide

    m = default_model().replace(force_law=ForceLaw(LawSide(0.0, 1e14), LawSide(0.0, 2.0)))  # a stiffening of 1e14
    with pytest.raises(nanocal.InputError, match=f"more than the simulator's {MAX_SUBSTEPS_PER_SAMPLE}") as exc:
        nanocal.simulate(m, np.full(100, 0.01))
    assert exc.value.parameter == "model"
