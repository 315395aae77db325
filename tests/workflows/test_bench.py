"""nanocal bench: each case's nanocal side and peer give the same answer (small sizes), and the
JSON has the CONTRACT's keys. Timings are measured, never asserted."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nanocal.commands import bench as bench_command
from nanocal.workflows import bench, bench_peers
from nanocal.fileio import to_jsonable

CASE_KEYS = {"name", "nanocal_s", "peer", "peer_s", "ratio", "max_abs_difference"}
PEER_CASES = ("identify_accuracy_nfoursid", "identify_accuracy_sysidentpy_arx", "diagnose_duffing_sysidentpy_narx",
              "diagnose_duffing_sysidentpy_narx_silverbox")


def _positive(x):
    return isinstance(x, float) and math.isfinite(x) and x > 0


def test_linear_case_agrees_with_forced_response():
    c = bench.linear_case(3000, repeats=1)
    assert CASE_KEYS <= set(c) and "linear" in c["name"]
    assert c["samples"] == 3000
    assert c["max_abs_difference"] <= 1e-9 * c["peak_response_m"]
    assert _positive(c["nanocal_s"]) and _positive(c["peer_s"])
    assert c["ratio"] == pytest.approx(c["peer_s"] / c["nanocal_s"])


def test_closed_loop_case_agrees_with_the_python_control_peer():
    c = bench.closed_loop_case(0.3, repeats=2, peer_repeats=1)
    assert CASE_KEYS <= set(c) and "closed_loop" in c["name"]
    assert c["max_abs_difference"] <= bench.CLOSED_LOOP_TOL_M
    assert c["max_abs_voltage_difference_V"] <= 1e-6
    assert c["peer_scaled"] is False and c["peer_simulated_s"] == 0.3
    assert c["real_time_factor"] == pytest.approx(0.3 / c["nanocal_s"])


def test_closed_loop_case_scales_a_slow_peer_and_says_so():
    c = bench.closed_loop_case(2.0, peer_max_s=0.0, repeats=1, peer_repeats=1)
    assert c["peer_scaled"] is True and c["peer_simulated_s"] == 1.0
    assert "scaled" in c["note"]
    assert c["max_abs_difference"] <= bench.CLOSED_LOOP_TOL_M


def test_identify_case_peer_reaches_the_same_fit():
    c = bench.identify_case(8000, repeats=1, peer_repeats=1)
    assert CASE_KEYS <= set(c) and "identify" in c["name"]
    fp = c["fit_percent"]
    assert fp["nanocal"] >= fp["peer"] - 1e-6
    assert fp["nanocal"] == pytest.approx(fp["peer"], abs=1e-3)
    assert c["max_relative_parameter_difference"] <= 1e-4
    truth = np.array(c["parameters"]["truth"])
    np.testing.assert_allclose(c["parameters"]["nanocal"], truth, rtol=0.02)


def test_lsim_peer_recovers_a_noise_free_system():
    u, _, truth = bench._identify_data(4000)
    from scipy import signal

    t = np.arange(u.size) / bench.FS_HZ
    y = signal.lsim((truth[0], [1.0, truth[1], truth[2]]), u, t, interp=False)[1]
    x, yhat, sol = bench.lsim_output_error_fit(u, y, bench.FS_HZ, truth * np.array(bench.IDENTIFY_PEER_START))
    np.testing.assert_allclose(x, truth, rtol=1e-6)


def test_diagnose_case_measures_time_and_growth():
    c = bench.diagnose_case(3000, (2500, 5000), repeats=1)
    assert "skipped" not in c
    assert _positive(c["nanocal_s"]) and set(c["growth_times_s"]) == {"2500", "5000"}
    assert math.isfinite(c["growth_exponent"]) and isinstance(c["met"], bool)


def test_diagnose_cost_case_reports_the_counted_and_the_timed_cost(monkeypatch):
    """On one development-set record (the end mass: the cheapest of issue 32's four): the count is the
    diagnosis's own cost.simulations, the timed ratio is its time over one nanocal.simulate."""
    monkeypatch.setattr(bench, "COST_RECORDS", [("resonance", "resonance")])
    c = bench.diagnose_cost_case(False, repeats=1)
    assert CASE_KEYS <= set(c) and "skipped" not in c
    (r,) = c["records"]
    assert r["record"] == "resonance" and r["effects"] == ["coupled_mass"] and r["samples"] == 45_000  # (the end mass)
    assert set(r["cost"]) == {"simulations", "simulation_s", "wall_s"} and r["cost"]["simulations"] > 10
    assert r["time_in_simulations"] == pytest.approx(r["diagnose_s"] / r["simulate_s"])
    assert c["worst_simulations"] == r["cost"]["simulations"]
    assert c["met"] is (max(c["worst_simulations"], c["worst_time_in_simulations"]) <= bench.GOAL_DIAGNOSE_COST)
    assert any(n.startswith("diagnose_cost: resonance: ") for n in bench.case_notes([c]))


def test_startup_case_runs_both_commands():
    c = bench.startup_case(bench_command.startup_command(), runs=1)
    assert CASE_KEYS <= set(c) and "startup" in c["name"]
    assert _positive(c["nanocal_s"]) and _positive(c["peer_s"])
    assert c["overhead_s"] == pytest.approx(c["nanocal_s"] - c["peer_s"])


def test_interrupt_case_times_one_kernel_piece_against_the_run_it_splits():
    from nanocal.sim.plant import CHUNK_STEPS

    c = bench.interrupt_case(2, repeats=1)
    assert CASE_KEYS <= set(c) and c["name"] == "interrupt"
    assert _positive(c["open_loop_piece_s"]) and _positive(c["closed_loop_piece_s"]) and _positive(c["peer_s"])
    assert c["nanocal_s"] == max(c["open_loop_piece_s"], c["closed_loop_piece_s"])
    nsub = int(c["description"].split(" samples at ")[1].split()[0])
    assert c["samples_per_piece"] * nsub <= CHUNK_STEPS < (c["samples_per_piece"] + 1) * nsub
    assert c["met"] is (c["nanocal_s"] < bench.GOAL_INTERRUPT_S)
    assert any(n.startswith("interrupt: a signal waits at most") for n in bench.case_notes([c]))


@pytest.mark.slow
def test_cold_start_case_builds_the_kernels_from_an_empty_cache_and_says_so():
    """`nanocal simulate` with an empty NUMBA_CACHE_DIR (every kernel it needs compiled, about a minute)
    against the same run once cached; the CLI's notice that it is building them is on stderr."""
    c = bench.cold_start_case(bench_command.cold_start_command)
    assert CASE_KEYS <= set(c) and c["name"] == "cold_start"
    assert c["compile_notice_shown"] is True
    assert c["nanocal_s"] > c["peer_s"] > 0  # the cold run compiles; the warm one loads the cache


@pytest.fixture
def tiny(monkeypatch):
    sizes = {
        "linear_samples": 2000, "closed_loop_s": 0.2, "closed_loop_peer_max_s": 60.0,
        "identify_samples": 5000, "diagnose_samples": 1000, "diagnose_growth": (500, 2000), "startup_runs": 1, "interrupt_pieces": 2,
        "identify_peer_samples": 3000, "duffing_samples": 4000, "narx_train_samples": 800,
        "silverbox_samples": 6000, "silverbox_narx_train_samples": 1000, "cost_full": False, "cost_repeats": 1,
    }
    monkeypatch.setattr(bench, "QUICK", sizes)
    monkeypatch.setattr(bench, "REPEATS", 1)
    # the diagnosis is timed only; here a stand-in keeps the test fast and independent of it
    monkeypatch.setattr(bench, "diagnose_case", lambda n, growth, repeats=3: {
        "name": "diagnose", "nanocal_s": None, "peer": "none", "peer_s": None, "ratio": None,
        "max_abs_difference": None, "skipped": "diagnose not available", "met": None})
    monkeypatch.setattr(bench, "diagnose_cost_case", lambda full, repeats=3: {
        "name": "diagnose_cost", "nanocal_s": None, "peer": "none", "peer_s": None, "ratio": None,
        "max_abs_difference": None, "skipped": "stand-in of the test (test_diagnose_cost_case below)", "met": None})
    # the peers of .[peers] are tested below; here they are skipped as without the extra
    monkeypatch.setattr(bench_peers, "_missing", lambda *modules: "install .[peers] (stand-in of the test)")
    return sizes


def test_bench_command_json_and_report(tmp_path, tiny):
    r = bench_command.run(quick=True, report_dir=tmp_path / "rep", argv=["nanocal", "bench", "--quick"])
    text = json.dumps(to_jsonable(r), allow_nan=False)
    back = json.loads(text)
    names = [c["name"] for c in back["cases"]]
    # the five cases of the performance issue (CONTRACT), then the peers of .[peers]
    assert names == ["linear_open_loop", "closed_loop", "identify_second_order", "diagnose", "diagnose_cost", "startup",
                     "interrupt", *PEER_CASES, "cold_start"]
    # a quick run says which goals it does not test (issue 25 item 8): those set for the full sizes
    by_name = {c["name"]: c for c in back["cases"]}
    for name in ("linear_open_loop", "closed_loop", "identify_second_order"):
        assert by_name[name]["met"] is None and "not tested by a quick run" in by_name[name]["goal_note"], name
    assert by_name["startup"]["met"] in (True, False) and "goal_note" not in by_name["startup"]
    assert "not run by a quick run" in by_name["cold_start"]["skipped"]
    for c in back["cases"]:
        assert CASE_KEYS <= set(c), c
        if c["nanocal_s"] is not None and c["peer_s"] is not None:
            assert c["ratio"] == pytest.approx(c["peer_s"] / c["nanocal_s"])
    rep = tmp_path / "rep"
    assert back["report"] == str(rep)
    assert (rep / "run.json").is_file() and (rep / "report.html").is_file() and (rep / "bench_ratios.png").is_file()
    run = json.loads((rep / "run.json").read_text())
    assert run["command"] == "bench" and run["results"]["cases"] == back["cases"]


def test_render_bench_prints_every_case(tiny, tmp_path):
    from rich.console import Console

    from nanocal.cli.render import render_bench

    r = bench_command.run(quick=True, report_dir=tmp_path / "rep", argv=["nanocal", "bench"])
    console = Console(record=True, width=200)
    render_bench(console, r)
    out = console.export_text()
    for c in r["cases"]:
        assert c["name"] in out
    assert "report:" in out


# ---- the peers of .[peers] (nanocal.workflows.bench_peers) ---------------------------------------


def test_render_bench_says_what_it_skipped_without_the_extra(tiny, tmp_path):
    from rich.console import Console

    from nanocal.cli.render import render_bench

    r = bench_command.run(quick=True, report_dir=tmp_path / "rep", argv=["nanocal", "bench"])
    console = Console(record=True, width=200)
    render_bench(console, r)
    out = console.export_text()
    for name in PEER_CASES:
        assert f"{name}: skipped: install .[peers]" in out
    skipped = [c for c in r["cases"] if c["name"] in PEER_CASES]
    assert all(c["ratio"] is None and c["accuracy_ratio"] is None for c in skipped)


def test_the_missing_extra_is_named(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "nfoursid" else real(name, *a))
    c = bench_peers.identify_accuracy_case("nfoursid", 3000)
    assert c["skipped"] == "install .[peers] (nfoursid is not installed)" and c["nanocal_s"] is None


@pytest.mark.parametrize("b0,a1,a0", [(14.2, 30.45, 52315.5), (1.938e5, 41.9, 1.843e5), (3.0, 0.5, 900.0)])
def test_d2c_inverts_scipys_zoh_discretisation(b0, a1, a0):
    from scipy import signal

    T = 1e-3 if b0 < 1e5 else 1 / 610.3515625
    A, B, C, D, _ = signal.cont2discrete(signal.tf2ss([b0], [1.0, a1, a0]), T, method="zoh")
    np.testing.assert_allclose(bench_peers.d2c_second_order(A, B, C, D, T), [b0, a1, a0], rtol=1e-9)


def _noise_free_record(n=6000):
    from nanocal.signals import prbs
    from nanocal.sim.plant import simulate_open_loop

    model = bench_peers.eq_6_4_model()
    u = prbs(12, 0.002, 0.05, 1000.0, periods=1, seed=3).signal[:n]
    sim = simulate_open_loop(model, np.ascontiguousarray(u), ideal=True)
    lin = model.linear
    truth = np.array([lin.gain_N_per_V / lin.mass_kg, lin.damping_Ns_per_m / lin.mass_kg,
                      lin.stiffness_N_per_m / lin.mass_kg])
    return sim.voltage_V, sim.position_m, truth


def test_arx_adapter_recovers_a_noise_free_stage():
    pytest.importorskip("sysidentpy")
    u, y, truth = _noise_free_record()
    np.testing.assert_allclose(bench_peers.d2c_second_order(*bench_peers.arx_fit(u, y, 1e-3), 1e-3), truth, rtol=1e-6)


def test_nfoursid_adapter_recovers_a_noise_free_stage_and_restores_the_peer():
    pytest.importorskip("nfoursid")
    from nfoursid import utils

    original = utils.Utils.__dict__["eigenvalue_decomposition"]
    u, y, truth = _noise_free_record()
    np.testing.assert_allclose(bench_peers.d2c_second_order(*bench_peers.nfoursid_fit(u, y, 1e-3), 1e-3), truth,
                               rtol=1e-5)
    assert utils.Utils.__dict__["eigenvalue_decomposition"] is original  # the thin SVD was only lent


def test_identify_accuracy_cases_report_both_errors():
    pytest.importorskip("nfoursid")
    pytest.importorskip("sysidentpy")
    for peer in ("nfoursid", "sysidentpy_arx"):
        c = bench_peers.identify_accuracy_case(peer, 6000)
        w = c["worst_coefficient_error"]
        assert c["accuracy_ratio"] == pytest.approx(w["peer"] / w["nanocal"])
        assert c["ratio"] == pytest.approx(c["peer_s"] / c["nanocal_s"])
        assert 0 < w["nanocal"] < 0.01 and 0 < w["peer"] < 0.1  # both near the truth: the comparison is fair
        assert c["validation_fit_percent"]["nanocal"] > 95 and c["validation_fit_percent"]["peer"] > 95


def test_no_other_module_imports_the_peers():
    from pathlib import Path

    import nanocal

    root = Path(nanocal.__file__).parent
    users = {p.relative_to(root).as_posix() for p in root.rglob("*.py")
             if any(f"{kw} {m}" in p.read_text(encoding="utf-8")
                    for m in ("nfoursid", "sysidentpy") for kw in ("import", "from"))}
    assert users == {"workflows/bench_peers.py"}, users


def test_duffing_case_scores_both_models_on_the_unseen_last_fifth():
    pytest.importorskip("sysidentpy")
    c = bench_peers.diagnose_duffing_case("simulated", 6000, 1200)
    assert c["held_out_samples"] == 1200 and c["narx_training_samples"] == 1200
    assert "cubic_stiffness" in c["effects_found"]
    h = c["held_out_rms_error"]
    # the diagnosed model reaches the record's 0.1 mV noise floor on data it did not see
    assert 0.9e-4 < h["nanocal"] < 1.5e-4
    assert c["accuracy_ratio"] == pytest.approx(h["peer"] / h["nanocal"])


def test_a_failing_peer_is_reported_not_a_crash(monkeypatch, tiny):
    def boom(*a, **k):
        raise MemoryError("the peer ran out of memory")

    monkeypatch.setattr(bench_peers, "identify_accuracy_case", boom)
    monkeypatch.setattr(bench_peers, "diagnose_duffing_case", boom)
    cases = bench_peers.peer_cases(bench.QUICK)
    assert [c["name"] for c in cases] == list(PEER_CASES)
    assert all(c["met"] is False and "failed: MemoryError" in c["skipped"] for c in cases)
