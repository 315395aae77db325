"""nanocal's compiled paths against their peers, timed in the same process run (the bench).

Five cases (CONTRACT: the names contain linear, closed_loop, identify, diagnose, startup):

- linear_open_loop: the simulator on the linear model (exact ZOH propagation) against
  python-control's `forced_response` of the same ZOH-discretised system (`control.c2d`).
- closed_loop: the controller of Fig. 4.5 (nonlinear feedforward, observer) with the default
  model, 10 s at 1 kHz, against the python-control peer `nanocal.analysis.peers.python_control_closed_loop`.
- identify: `fit_second_order` against a plain output-error fit, `scipy.signal.lsim` inside
  `scipy.optimize.least_squares`, started near the truth.
- diagnose: `nanocal.analysis.diagnose.diagnose` on one record (time only) and the growth of its time
  with the record length as an exponent (log time ratio / log length ratio).
- startup: a command line (the CLI's help, given by the command layer) against `python -c pass`
  (subprocesses, best of a few).
- interrupt: the longest a signal (Ctrl-C, SIGTERM) waits for a simulation kernel to return, that is one piece
  of CHUNK_STEPS RK4 sub-steps, open and closed loop, on the slowest plant kind (friction, an actuator lag
  and a base-frame mode), against the whole run that one call would have been (goal: under a second).
- cold_start: `nanocal simulate` (1 s of the default model) with numba's kernel cache empty, as on the
  first run after an install, against the same command once the kernels are cached (subprocesses with
  their own NUMBA_CACHE_DIR; the full run only, it takes about a minute).

A quick run (``quick``, a tenth of the sizes) does not test the goals set for the full sizes: those
cases' ``met`` is None and their ``goal_note`` says so.

With the optional extra ``.[peers]``, nanocal.workflows.bench_peers adds four cases against the
identification tools a user would pick instead (nfoursid's N4SID, SysIdentPy's ARX and NARX), each
with an ``accuracy_ratio`` beside its ``ratio``; without the extra they are listed as skipped.

Every time is the median of a few repeats (fewer when a run is long; the count is in the results)
after one untimed warm-up of each side (numba's cache load, python-control's import), so a ratio
compares steady-state speed measured in the same run. Goals are reported, never asserted.

``run_bench`` runs them all and returns a ``BenchResult`` (``.to_dict()``, ``.figures()``,
``.notes()``); progress goes to a ``nanocal.progress`` callback. Heavy modules are imported
inside the functions: importing this module costs the CLI nothing.
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from nanocal.progress import Progress, notify

if TYPE_CHECKING:
    import numpy as np

__all__ = ["FULL", "QUICK", "FS_HZ", "REPEATS", "REPEAT_BUDGET_S", "GOAL_LINEAR_RATIO", "GOAL_CLOSED_LOOP_RATIO",
           "GOAL_REAL_TIME_FACTOR", "GOAL_IDENTIFY_RATIO", "GOAL_STARTUP_OVERHEAD_S", "CLOSED_LOOP_TOL_M", "timed",
           "linear_case", "closed_loop_case", "IDENTIFY_PEER_START", "lsim_output_error_fit", "identify_case",
           "GOAL_DIAGNOSE_EXPONENT", "GOAL_DIAGNOSE_S", "diagnose_case", "GOAL_DIAGNOSE_COST", "COST_RECORDS",
           "COST_RECORDS_FULL", "devset_folder", "diagnose_cost_case", "nanocal_executable", "startup_case",
           "GOAL_COLD_START_S", "cold_start_case", "GOAL_INTERRUPT_S", "interrupt_case", "SIZED_GOALS",
           "run_cases", "format_seconds", "case_notes", "ratio_figure", "BenchResult", "run_bench"]

# sizes of the full run and of the quick one (about a tenth)
FULL = {
    "linear_samples": 300_000,
    "closed_loop_s": 10.0,
    "closed_loop_peer_max_s": 60.0,  # the peer runs the full record if it is estimated to take less
    "identify_samples": 300_000,
    "diagnose_samples": 60_000,
    "diagnose_growth": (30_000, 120_000),
    "startup_runs": 5,
    "interrupt_pieces": 8,
    # the peers of nanocal.workflows.bench_peers (installed with .[peers])
    "identify_peer_samples": 90_000,
    "duffing_samples": 40_000,
    "narx_train_samples": 32_000,  # all that nanocal sees too (the first four fifths)
    "silverbox_samples": None,  # the whole record, 131 072 samples
    "silverbox_narx_train_samples": 26_214,  # a fifth of the record: its fit takes 3.9 GB
    # diagnose_cost: issue 32's four records and every other development-set case, each diagnosis timed thrice
    "cost_full": True,
    "cost_repeats": 3,
}
QUICK = {
    "linear_samples": 30_000,
    "closed_loop_s": 1.0,
    "closed_loop_peer_max_s": 60.0,
    "identify_samples": 30_000,
    "diagnose_samples": 6_000,
    "diagnose_growth": (3_000, 12_000),
    "startup_runs": 3,
    "interrupt_pieces": 2,
    "identify_peer_samples": 9_000,
    "duffing_samples": 8_000,
    "narx_train_samples": 1_600,
    "silverbox_samples": 20_000,
    "silverbox_narx_train_samples": 4_000,
    "cost_full": False,
    "cost_repeats": 1,
}

FS_HZ = 1000.0
# a timed side is repeated up to this many times, but not beyond this total
REPEATS = 5
REPEAT_BUDGET_S = 30.0

GOAL_LINEAR_RATIO = 1.0
GOAL_CLOSED_LOOP_RATIO = 100.0
GOAL_REAL_TIME_FACTOR = 5000.0
GOAL_IDENTIFY_RATIO = 10.0
GOAL_STARTUP_OVERHEAD_S = 0.5
GOAL_COLD_START_S = 90.0  # a first simulation after an install (the kernels built from an empty cache) [s]
CLOSED_LOOP_TOL_M = 1e-9
GOAL_INTERRUPT_S = 1.0  # the longest a run may leave Ctrl-C or SIGTERM unanswered [s]


# ---- timing ------------------------------------------------------------------------------------


def timed(fn: Callable[[], Any], repeats: int = REPEATS, budget_s: float = REPEAT_BUDGET_S) -> tuple[float, Any, int]:
    """(median wall time [s], result of the last call, number of timed calls).

    Calls `fn` up to `repeats` times, stopping early once the calls so far took `budget_s`.
    """
    times: list[float] = []
    result = None
    while len(times) < repeats:
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
        if sum(times) >= budget_s:
            break
    return statistics.median(times), result, len(times)


def _ratio(peer_s: float | None, nanocal_s: float | None) -> float | None:
    if peer_s is None or nanocal_s is None or not nanocal_s > 0:
        return None
    return peer_s / nanocal_s


# ---- inputs ------------------------------------------------------------------------------------


def _prbs_input(n: int, amplitude_V: float, seed: int, bit_period_s: float = 0.002) -> "np.ndarray":
    import numpy as np

    from nanocal.signals import prbs

    order = 12
    bits = round(bit_period_s * FS_HZ)
    period = (2**order - 1) * bits
    u = prbs(order, bit_period_s, amplitude_V, FS_HZ, periods=max(1, math.ceil(n / period)), seed=seed).signal
    return np.ascontiguousarray(u[:n], dtype=float)


# ---- the cases ---------------------------------------------------------------------------------


def linear_case(n_samples: int, repeats: int = REPEATS) -> dict:
    """nanocal's exact linear simulation against control.forced_response of the c2d(zoh) system."""
    import warnings

    import control
    import numpy as np

    from nanocal.model import default_model
    from nanocal.sim.plant import simulate_open_loop

    model = default_model().replace(spring="linear")
    Ts = model.rig.sample_time_s
    u = _prbs_input(n_samples, 1.0, seed=1)
    T = np.arange(u.size) * Ts

    def ours():
        return simulate_open_loop(model, u, ideal=True).position_m

    def peer():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sysd = control.c2d(model.to_tf(), Ts, "zoh")
            return np.asarray(control.forced_response(sysd, T, u).outputs, dtype=float).ravel()

    simulate_open_loop(model, u[:100], ideal=True)  # warm-up (numba cache)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        control.forced_response(control.c2d(model.to_tf(), Ts, "zoh"), T[:100], u[:100])
    t_n, y_n, r_n = timed(ours, repeats)
    t_p, y_p, r_p = timed(peer, repeats)
    ratio = _ratio(t_p, t_n)
    return {
        "name": "linear_open_loop",
        "description": f"linear open-loop response, {u.size} samples of a ±1 V PRBS (ZOH)",
        "nanocal": "nanocal.sim.plant.simulate_open_loop(ideal=True), exact ZOH propagation",
        "nanocal_s": t_n,
        "peer": "control.forced_response",
        "peer_detail": "control.forced_response(control.c2d(model.to_tf(), Ts, 'zoh'), T, u)",
        "peer_s": t_p,
        "ratio": ratio,
        "max_abs_difference": float(np.max(np.abs(y_n - y_p))),
        "difference_unit": "m",
        "peak_response_m": float(np.max(np.abs(y_n))),
        "samples": int(u.size),
        "repeats": {"nanocal": r_n, "peer": r_p},
        "goal": "nanocal no slower (ratio >= 1)",
        "goal_ratio": GOAL_LINEAR_RATIO,
        "met": bool(ratio is not None and ratio >= GOAL_LINEAR_RATIO),
    }


def closed_loop_case(duration_s: float, peer_max_s: float = 60.0, repeats: int = 21,
                     peer_repeats: int = 3) -> dict:
    """simulate_closed_loop (default model and controller, ideal instruments) against the
    python-control peer; the peer runs the full record when it is estimated to take less than
    `peer_max_s`, else 1 s of it, timed and scaled linearly to the full duration."""
    import numpy as np

    from nanocal.sim.controller import simulate_closed_loop, step_references
    from nanocal.model import default_model
    from nanocal.analysis.peers import python_control_closed_loop

    model = default_model()
    refs = step_references(1e-4, 0.1, duration_s, FS_HZ)
    short_s = min(1.0, duration_s)
    short = step_references(1e-4, 0.1, short_s, FS_HZ)

    # warm-up of both sides; the peer's short run also estimates its full time
    simulate_closed_loop(model, short, ideal=True)
    python_control_closed_loop(model, short)
    t0 = time.perf_counter()
    python_control_closed_loop(model, short)
    estimate = (time.perf_counter() - t0) * duration_s / short_s
    full_peer = estimate < peer_max_s

    t_n, res, r_n = timed(lambda: simulate_closed_loop(model, refs, ideal=True), repeats)
    if full_peer:
        t_p, peer, r_p = timed(lambda: python_control_closed_loop(model, refs), peer_repeats)
        compared = res
        note = None
    else:
        t_short, peer, r_p = timed(lambda: python_control_closed_loop(model, short), peer_repeats)
        t_p = t_short * duration_s / short_s
        compared = simulate_closed_loop(model, short, ideal=True)
        note = (f"peer timed on {short_s:g} s of the record and scaled linearly to {duration_s:g} s "
                f"(estimated {estimate:.0f} s for the full record)")
    dx = float(np.max(np.abs(peer["position_m"] - compared.position_m)))
    du = float(np.max(np.abs(peer["voltage_V"] - compared.command_V)))
    ratio = _ratio(t_p, t_n)
    rt = duration_s / t_n
    out = {
        "name": "closed_loop",
        "description": (f"closed loop of Fig. 4.5 (nonlinear feedforward, observer), default model, "
                        f"0.1 mm step, {duration_s:g} s at {FS_HZ:g} Hz"),
        "nanocal": "nanocal.sim.controller.simulate_closed_loop(ideal=True)",
        "nanocal_s": t_n,
        "peer": "python-control nlsys",
        "peer_detail": "nanocal.analysis.peers.python_control_closed_loop (control.nlsys, plant by solve_ivp DOP853)",
        "peer_s": t_p,
        "ratio": ratio,
        "max_abs_difference": dx,
        "difference_unit": "m",
        "max_abs_voltage_difference_V": du,
        "simulated_s": float(duration_s),
        "real_time_factor": rt,
        "peer_simulated_s": float(duration_s if full_peer else short_s),
        "peer_scaled": not full_peer,
        "repeats": {"nanocal": r_n, "peer": r_p},
        "goal_ratio": GOAL_CLOSED_LOOP_RATIO,
        "goal": f"ratio >= {GOAL_CLOSED_LOOP_RATIO:g} and >= {GOAL_REAL_TIME_FACTOR:g}x real time, "
                f"same positions to {CLOSED_LOOP_TOL_M:g} m",
        "met": bool(ratio is not None and ratio >= GOAL_CLOSED_LOOP_RATIO and rt >= GOAL_REAL_TIME_FACTOR
                    and dx <= CLOSED_LOOP_TOL_M),
    }
    if note:
        out["note"] = note
    return out


# start of the plain peer fit relative to the truth (b0, a1, a0): b0 +20 %, a1 -20 %, a0 +5 %
# (natural frequency +2.5 %, damping ratio -22 %)
IDENTIFY_PEER_START = (1.2, 0.8, 1.05)


def lsim_output_error_fit(u, y, fs_Hz: float, x0) -> tuple["np.ndarray", "np.ndarray", Any]:
    """The plain output-error fit a user writes first: lsim (ZOH) inside least_squares.

    Parameters (b0, a1, a0) of b0 / (s^2 + a1 s + a0), default least_squares settings; the
    residual is divided by the output's RMS (in metres the default tolerances stop it early).
    Returns (parameters, yhat, the OptimizeResult).
    """
    import warnings

    import numpy as np
    from scipy import signal
    from scipy.optimize import least_squares

    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    t = np.arange(u.size) / fs_Hz
    sy = float(np.sqrt(np.mean(y * y))) or 1.0

    def simulate(th):
        return signal.lsim((th[0], [1.0, th[1], th[2]]), u, t, interp=False)[1]

    def residual(th):
        return (simulate(th) - y) / sy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # overflow of trial models far from the data
        sol = least_squares(residual, np.asarray(x0, dtype=float))
        yhat = simulate(sol.x)
    return sol.x, yhat, sol


def _identify_data(n_samples: int):
    import numpy as np

    from nanocal.model import default_model
    from nanocal.sim.plant import simulate_open_loop

    model = default_model().replace(spring="linear")
    u = _prbs_input(n_samples, 0.1, seed=1)
    sim = simulate_open_loop(model, u, ideal=True)
    rng = np.random.default_rng(2)
    res = model.rig.encoder_resolution_m
    y = np.round((sim.position_m + 10e-9 * rng.standard_normal(u.size)) / res) * res  # 10 nm noise, encoder
    lin = model.linear
    truth = np.array([lin.gain_N_per_V / lin.mass_kg, lin.damping_Ns_per_m / lin.mass_kg,
                      lin.stiffness_N_per_m / lin.mass_kg])
    return u, y, truth


def identify_case(n_samples: int, repeats: int = 3, peer_repeats: int = 3) -> dict:
    import numpy as np

    from nanocal.analysis import identify as idf

    u, y, truth = _identify_data(n_samples)
    x0 = truth * np.array(IDENTIFY_PEER_START)
    idf.fit_second_order(u[:5000], y[:5000], FS_HZ)  # warm-up (numba cache)
    lsim_output_error_fit(u[:2000], y[:2000], FS_HZ, x0)
    t_n, fit, r_n = timed(lambda: idf.fit_second_order(u, y, FS_HZ), repeats)
    t_p, (x_p, yhat_p, sol), r_p = timed(lambda: lsim_output_error_fit(u, y, FS_HZ, x0), peer_repeats)
    fit_n = float(fit.fit_percent)
    fit_p = idf.fit_percent(y, yhat_p)
    x_n = np.array([fit.b0, fit.a1, fit.a0])
    ratio = _ratio(t_p, t_n)
    return {
        "name": "identify_second_order",
        "description": f"output-error fit of b0/(s^2 + a1 s + a0), {u.size} samples (PRBS, 10 nm noise, 5 nm encoder)",
        "nanocal": "nanocal.analysis.identify.fit_second_order (its own start from the data)",
        "nanocal_s": t_n,
        "peer": "lsim in least_squares",
        "peer_detail": "scipy.optimize.least_squares (defaults) over scipy.signal.lsim (ZOH), started near the truth",
        "peer_s": t_p,
        "ratio": ratio,
        "max_abs_difference": float(np.max(np.abs(fit.yhat - yhat_p))),
        "difference_unit": "m (simulated outputs of the two fits)",
        "max_relative_parameter_difference": float(np.max(np.abs(x_n - x_p) / np.abs(x_p))),
        "fit_percent": {"nanocal": fit_n, "peer": fit_p},
        "parameters": {"truth": truth.tolist(), "nanocal": x_n.tolist(), "peer": [float(v) for v in x_p],
                       "peer_start": x0.tolist()},
        "peer_evaluations": int(sol.nfev),
        "samples": int(u.size),
        "repeats": {"nanocal": r_n, "peer": r_p},
        "goal": f"ratio >= {GOAL_IDENTIFY_RATIO:g} with the same or better fit %",
        "goal_ratio": GOAL_IDENTIFY_RATIO,
        "met": bool(ratio is not None and ratio >= GOAL_IDENTIFY_RATIO and fit_n >= fit_p - 1e-6),
    }


def _diagnose_record(n_samples: int, seed: int = 3):
    """A simulated rig record (instruments on) of a stage with two effects its linear model lacks: the
    flexure's hardening (errorN 2) and a 1.2 ms delay."""
    from nanocal import records as data
    from nanocal.model import Effect, default_model
    from nanocal.sim.plant import simulate_open_loop

    truth = default_model().replace(spring="linear").with_effects(
        [Effect("cubic_stiffness", {"errorN": 2.0}), Effect("time_delay", {"delay_s": 1.2e-3})])
    u = _prbs_input(n_samples, 0.4, seed=seed, bit_period_s=0.005)
    sim = simulate_open_loop(truth, u, seed=seed)
    rec = data.record_from_arrays({"time_s": sim.time_s, "voltage_V": sim.voltage_V, "position_m": sim.position_m},
                                  kind="open", source=f"bench record ({n_samples} samples)")
    return rec, default_model().replace(spring="linear")


GOAL_DIAGNOSE_EXPONENT = 1.1
GOAL_DIAGNOSE_S = 30.0  # an absolute time: the one goal issue 6 states as such (reported, never asserted)


def diagnose_case(n_samples: int, growth: tuple[int, int], repeats: int = 2) -> dict:
    out: dict[str, Any] = {
        "name": "diagnose",
        "description": f"diagnose with the full catalogue, {n_samples} samples, two effects hidden (cubic stiffness, "
                       f"delay); growth {growth[0]} -> {growth[1]} samples",
        "nanocal": "nanocal.analysis.diagnose.diagnose",
        "nanocal_s": None,
        "peer": "none (time and growth only)",
        "peer_s": None,
        "ratio": None,
        "max_abs_difference": None,
        "samples": int(n_samples),
        "goal": f"growth exponent <= {GOAL_DIAGNOSE_EXPONENT} (and 60 000 samples in under {GOAL_DIAGNOSE_S:g} s, issue 6)",
        "met": None,
    }
    from nanocal.analysis.diagnose import diagnose

    def once(n):
        rec, model = _diagnose_record(n)
        return timed(lambda: diagnose([rec], model), repeats)

    try:
        once(min(growth[0], n_samples))  # warm-up
        t_main, diag, r_main = once(n_samples)
        t_a, _, _ = once(growth[0])
        t_b, _, _ = once(growth[1])
    except Exception as exc:  # the diagnosis is the lead's; a failure is reported, not hidden
        out["skipped"] = f"diagnose failed: {type(exc).__name__}: {exc}"
        out["met"] = False
        return out
    out["nanocal_s"] = t_main
    out["repeats"] = {"nanocal": r_main}
    out["growth_times_s"] = {str(growth[0]): t_a, str(growth[1]): t_b}
    out["growth_exponent"] = math.log(t_b / t_a) / math.log(growth[1] / growth[0])
    out["met"] = bool(out["growth_exponent"] <= GOAL_DIAGNOSE_EXPONENT and (n_samples != 60_000 or t_main < GOAL_DIAGNOSE_S))
    out["effects_found"] = [e.name for e in getattr(diag, "effects", [])]
    return out


GOAL_DIAGNOSE_COST = 400  # simulations of the record per diagnosis (issue 32)
#: the records of issue 32's table: (name, the development-set case or None for the Silverbox record)
COST_RECORDS = [("silverbox_estimate", None), ("cubic_stiffness", "cubic_stiffness"), ("resonance", "resonance"),
                ("drive_friction_offset", "drive_friction_offset")]
COST_RECORDS_FULL = ["none", "asymmetric_stiffness", "time_delay", "actuator_lag", "coulomb_friction", "saturation",
                     "time_delay+cubic_stiffness", "cubic_damping", "hysteresis", "force_constant_variation",
                     "sensor_drift", "stribeck_drive"]


def devset_folder() -> Path | None:
    """The development set's records beside a source checkout (tests/data/devset), or None."""
    p = Path(__file__).resolve().parents[2] / "tests" / "data" / "devset"
    return p if p.is_dir() else None


def _cost_inputs(case: str | None):
    """(records, model, options) of one record of the cost case, as a user runs it: identify, then diagnose
    (the Silverbox record: its first 150 s, generic, first-order hold; a drive: generic)."""
    from nanocal.analysis.identify import identify
    from nanocal.model import default_model
    from nanocal.records import read

    if case is None:
        from nanocal.workflows.bench_peers import silverbox_path

        rec = read(silverbox_path(), window=(None, 150.0), generic=True)
        kw = {"intersample": "foh", "generic": True}
        return [rec], identify(rec, default_model(), **kw).model, kw
    folder = devset_folder() / case
    generic = "drive" in case  # a drive without a spring is not the rig: --generic
    kw = {"generic": generic}
    model = identify(read(folder / "identify.csv.gz", generic=generic), default_model(), generic=generic).model
    return [read(folder / "measured.csv.gz", generic=generic)], model, kw


def diagnose_cost_case(full: bool, repeats: int = 3) -> dict:
    """What a diagnosis costs in simulations of its record (issue 32): ``cost.simulations`` as diagnose
    reports it, and its time over one ``nanocal.simulate`` of the record with the diagnosed model
    (warm, medians), for the records of issue 32 (and, ``full``, every other development-set case)."""
    import statistics

    from nanocal.analysis.diagnose import diagnose
    from nanocal.workflows.rig import simulate

    out: dict[str, Any] = {
        "name": "diagnose_cost",
        "description": "diagnose's cost in simulations of its record: the count it reports and its time over one "
                       "nanocal.simulate of the record with the diagnosed model (warm, medians)",
        "nanocal": "nanocal.diagnose", "nanocal_s": None,
        "peer": "one nanocal.simulate of the same record with the diagnosed model", "peer_s": None, "ratio": None,
        "max_abs_difference": None,
        "goal": f"at most {GOAL_DIAGNOSE_COST} simulations of the record per diagnosis, counted and timed",
        "met": None,
    }
    if devset_folder() is None:
        out["skipped"] = "the development set is not beside this install (a source checkout has tests/data/devset)"
        return out
    rows = []
    for name, case in COST_RECORDS + ([(c, c) for c in COST_RECORDS_FULL] if full else []):
        recs, model, kw = _cost_inputs(case)
        diagnose(recs, model, **kw)  # warm
        t_d, res, _ = timed(lambda: diagnose(recs, model, **kw), repeats, budget_s=120.0)
        rec = recs[0]
        sims = []
        for _ in range(5):
            t0 = time.perf_counter()
            simulate(res.model, rec.voltage_V, sample_rate_Hz=rec.sample_rate_Hz,
                     intersample=kw.get("intersample", "zoh"), generic=kw["generic"])
            sims.append(time.perf_counter() - t0)
        t_s = statistics.median(sims)
        rows.append({"record": name, "samples": int(rec.n_samples), "diagnose_s": t_d, "simulate_s": t_s,
                     "time_in_simulations": t_d / t_s, "cost": dict(res.cost),
                     "effects": [e.name for e in res.effects], "fit_after_percent": res.fit_percent["after"]})
    out["records"] = rows
    out["nanocal_s"] = sum(r["diagnose_s"] for r in rows)
    out["worst_simulations"] = max(r["cost"]["simulations"] for r in rows)
    out["worst_time_in_simulations"] = max(r["time_in_simulations"] for r in rows)
    out["met"] = bool(out["worst_simulations"] <= GOAL_DIAGNOSE_COST
                      and out["worst_time_in_simulations"] <= GOAL_DIAGNOSE_COST)
    return out


def nanocal_executable() -> list[str]:
    """How to start nanocal from this interpreter: the ``nanocal`` script beside it, else ``python -m nanocal``."""
    exe = Path(sys.executable).with_name("nanocal")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "nanocal"]


def _shown(command: list[str]) -> str:
    """A command line as the report shows it: the program's file name, then its arguments."""
    return " ".join(Path(c).name if i == 0 else c for i, c in enumerate(command))


def startup_case(command: list[str], runs: int = 5) -> dict:
    """Wall time of the subprocess ``command`` (e.g. the CLI's help) against ``python -c pass``, best of ``runs``."""
    import subprocess

    def best(cmd):
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True)
            times.append(time.perf_counter() - t0)
            if p.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} exited with {p.returncode}: {p.stderr.decode(errors='replace')[-300:]}")
        return min(times)

    cmd = list(command)
    t_n = best(cmd)
    t_p = best([sys.executable, "-c", "pass"])
    over = t_n - t_p
    return {
        "name": "startup",
        "description": "CLI start-up: wall time of a subprocess, best of %d" % runs,
        "nanocal": _shown(cmd),
        "nanocal_s": t_n,
        "peer": "python -c pass",
        "peer_s": t_p,
        "ratio": _ratio(t_p, t_n),
        "max_abs_difference": None,
        "overhead_s": over,
        "repeats": {"nanocal": runs, "peer": runs},
        "goal": f"{_shown(cmd)} within {GOAL_STARTUP_OVERHEAD_S:g} s of python -c pass",
        "met": bool(over <= GOAL_STARTUP_OVERHEAD_S),
    }


def cold_start_case(command: Callable[[Path], list[str]]) -> dict:
    """The command line ``command(out_path)`` (the command layer's: a short simulation that writes out_path)
    with an empty kernel cache (every kernel it needs compiled) against the same once cached: wall times
    of subprocesses, each with its own NUMBA_CACHE_DIR."""
    import os
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="nanocal-cold-") as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "cache"))

        def timed_run(name):
            cmd = command(Path(tmp) / name)
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, env=env, cwd=tmp)
            if p.returncode != 0:
                raise RuntimeError(f"{_shown(cmd)} exited with {p.returncode}: {p.stderr.decode(errors='replace')[-300:]}")
            return time.perf_counter() - t0, p.stderr.decode(errors="replace")

        cold, said = timed_run("cold.csv")
        warm, _ = timed_run("warm.csv")
        shown = _shown(command(Path("out.csv")))
    return {
        "name": "cold_start",
        "description": "the first simulation after an install: the compiled kernels built from an empty cache",
        "nanocal": f"{shown} (empty kernel cache)",
        "nanocal_s": cold,
        "peer": f"{shown} (kernels cached)",
        "peer_s": warm,
        "ratio": _ratio(warm, cold),
        "max_abs_difference": None,
        "compile_notice_shown": "building the compiled simulation kernels" in said,
        "repeats": {"nanocal": 1, "peer": 1},
        "goal": f"a cold start under {GOAL_COLD_START_S:g} s, said on stderr",
        "met": bool(cold < GOAL_COLD_START_S and "building the compiled simulation kernels" in said),
    }


def interrupt_case(pieces: int, repeats: int = 3) -> dict:
    """One kernel piece (CHUNK_STEPS sub-steps: the longest stretch in which a signal waits for compiled code)
    of an open-loop and a closed-loop run of the slowest plant kind, against the run of ``pieces`` pieces
    that one kernel call would have been."""
    from nanocal.model import Effect, default_model
    from nanocal.sim import plant as P
    from nanocal.sim.controller import simulate_closed_loop, step_references

    model = default_model().with_effects([
        Effect("coulomb_friction", {"force_N": 0.3}), Effect("actuator_lag", {"time_constant_s": 1e-3}),
        Effect("resonance", {"frequency_hz": 172.0, "damping_ratio": 0.03, "weight": 0.05})])
    fs = model.rig.sample_rate_Hz
    plant = P.compile_plant(model)
    nsub = P.required_substeps(plant, 1.0 / fs, model.rig.dac_range_V)
    per = max(1, P.CHUNK_STEPS // nsub)  # samples in one piece
    u = _prbs_input(pieces * per, 1.0, seed=2)
    P.propagate(plant, u[:100], 1.0 / fs)  # warm-up (numba cache)
    t_open, _, r_open = timed(lambda: P.propagate(plant, u[:per], 1.0 / fs), repeats)
    t_open_all, _, _ = timed(lambda: P.propagate(plant, u, 1.0 / fs), 1)
    one = step_references(1e-4, 0.05, per / fs, fs)
    all_ = step_references(1e-4, 0.05, pieces * per / fs, fs)
    simulate_closed_loop(model, step_references(1e-4, 0.05, 0.2, fs), seed=1)  # warm-up
    t_closed, _, r_closed = timed(lambda: simulate_closed_loop(model, one, seed=1), repeats)
    t_closed_all, _, _ = timed(lambda: simulate_closed_loop(model, all_, seed=1), 1)
    worst = max(t_open, t_closed)
    return {
        "name": "interrupt",
        "description": (f"the longest wait of a signal: one kernel piece of {P.CHUNK_STEPS} RK4 sub-steps ({per} samples "
                        f"at {nsub} sub-steps each), friction + actuator lag + a 172 Hz mode"),
        "nanocal": "one piece, open loop (propagate) and closed loop (simulate_closed_loop); the longer",
        "nanocal_s": worst,
        "open_loop_piece_s": t_open,
        "closed_loop_piece_s": t_closed,
        "peer": f"the same runs of {pieces} pieces in one kernel call (as before the pieces)",
        "peer_s": max(t_open_all, t_closed_all),
        "ratio": _ratio(max(t_open_all, t_closed_all), worst),
        "max_abs_difference": None,
        "samples_per_piece": per,
        "repeats": {"nanocal": min(r_open, r_closed), "peer": 1},
        "goal": f"a signal answered within {GOAL_INTERRUPT_S:g} s (one piece)",
        "met": bool(worst < GOAL_INTERRUPT_S),
    }


#: the cases whose goal is set for the full sizes: a quick run times them but does not test the goal
SIZED_GOALS = ("linear_open_loop", "closed_loop", "identify_second_order", "diagnose", "identify_accuracy_nfoursid",
               "identify_accuracy_sysidentpy_arx", "diagnose_duffing_sysidentpy_narx",
               "diagnose_duffing_sysidentpy_narx_silverbox")


def _quick_goals(cases: list[dict]) -> None:
    for c in cases:
        if c.get("name") in SIZED_GOALS and not c.get("skipped"):
            c["met_at_quick_sizes"] = c.get("met")
            c["met"] = None
            c["goal_note"] = "not tested by a quick run: the goal is set for the full sizes (run the full bench)"


# ---- the whole bench ---------------------------------------------------------------------------


def run_cases(quick: bool, startup_command: list[str], progress: Progress | None = None,
              cold_command: Callable[[Path], list[str]] | None = None) -> list[dict]:
    """Every case at the sizes of QUICK or FULL; ``progress(case name, fraction done)``; ``cold_command``:
    the command line of the cold start case (none: not run)."""
    s = QUICK if quick else FULL
    steps = [
        ("linear", lambda: linear_case(s["linear_samples"])),
        ("closed loop", lambda: closed_loop_case(s["closed_loop_s"], s["closed_loop_peer_max_s"])),
        ("identify", lambda: identify_case(s["identify_samples"])),
        ("diagnose", lambda: diagnose_case(s["diagnose_samples"], tuple(s["diagnose_growth"]))),
        ("diagnose cost", lambda: diagnose_cost_case(s["cost_full"], s["cost_repeats"])),
        ("startup", lambda: startup_case(startup_command, s["startup_runs"])),
        ("interrupt", lambda: interrupt_case(s["interrupt_pieces"])),
    ]
    if not quick and cold_command is not None:
        steps.append(("cold start", lambda: cold_start_case(cold_command)))
    cases = []
    # the peers of .[peers] take about as long as the rest together: half of the progress bar
    total = 2 * len(steps)
    for i, (name, fn) in enumerate(steps):
        notify(progress, name, i / total)
        cases.append(fn())
    from nanocal.progress import part
    from nanocal.workflows.bench_peers import peer_cases

    cases.extend(peer_cases(s, part(progress, len(steps) / total, 1.0, "")))
    if quick:
        _quick_goals(cases)
        cases.append({"name": "cold_start", "description": "the first simulation after an install", "nanocal": None,
                      "nanocal_s": None, "peer": "the same command, kernels cached", "peer_s": None, "ratio": None, "max_abs_difference": None,
                      "met": None, "skipped": "not run by a quick run (a cold start takes about a minute; run the full bench)"})
    notify(progress, "done", 1.0)
    return cases


def format_seconds(v: float | None) -> str:
    """A time for people: µs, ms or s with 3 significant digits ("—" for None)."""
    if v is None:
        return "—"
    if v < 1e-3:
        return f"{v * 1e6:.0f} µs"
    if v < 1:
        return f"{v * 1e3:.3g} ms"
    return f"{v:.3g} s"


def case_notes(cases: list[dict]) -> list[str]:
    """One line per remark on the cases (scaled peer, skipped case, real-time factor, fit, growth, start-up)."""
    notes = []
    for c in cases:
        if c.get("note"):
            notes.append(f"{c['name']}: {c['note']}")
        if c.get("skipped"):
            notes.append(f"{c['name']}: skipped: {c['skipped']}")
        if "real_time_factor" in c:
            notes.append(f"{c['name']}: {c['simulated_s']:g} s simulated in {format_seconds(c['nanocal_s'])}, "
                         f"{c['real_time_factor']:.0f}x real time")
        if "fit_percent" in c:
            fp = c["fit_percent"]
            notes.append(f"{c['name']}: fit {fp['nanocal']:.4f} % (nanocal) vs {fp['peer']:.4f} % (peer), "
                         f"peer {c['peer_evaluations']} evaluations from {list(IDENTIFY_PEER_START)} x truth")
        if c.get("adapter"):
            notes.append(f"{c['name']}: the bench's adapter works around a defect of the peer: {c['adapter']}")
        if c.get("worst_coefficient_error"):
            w, vf = c["worst_coefficient_error"], c["validation_fit_percent"]
            notes.append(f"{c['name']}: worst coefficient error {w['nanocal'] * 100:.2g} % (nanocal) vs "
                         f"{w['peer'] * 100:.2g} % ({c['peer']}); validation fit {vf['nanocal']:.3f} % vs {vf['peer']:.3f} %")
        if c.get("held_out_rms_error"):
            h = c["held_out_rms_error"]
            peer = "diverged" if h["peer"] is None else f"{h['peer'] * 1e3:.3g} mV"
            notes.append(f"{c['name']}: held-out RMS error {h['nanocal'] * 1e3:.3g} mV (nanocal, effects "
                         f"{', '.join(c['effects_found']) or 'none'}) vs {peer} (NARX, {c['narx_terms']} terms, trained "
                         f"on {c['narx_training_samples']} samples)")
        if c.get("growth_exponent") is not None:
            notes.append(f"{c['name']}: time grows as n^{c['growth_exponent']:.2f}")
        if c.get("goal_note"):
            notes.append(f"{c['name']}: {c['goal_note']}")
        if c.get("name") == "cold_start" and c.get("nanocal_s") is not None:
            notes.append(f"{c['name']}: {format_seconds(c['nanocal_s'])} with an empty kernel cache, "
                         f"{format_seconds(c['peer_s'])} once cached"
                         + ("" if c.get("compile_notice_shown") else "; the compile notice was NOT shown"))
        if c.get("name") == "interrupt" and c.get("nanocal_s") is not None:
            notes.append(f"{c['name']}: a signal waits at most {format_seconds(c['nanocal_s'])} for a kernel piece "
                         f"(open loop {format_seconds(c['open_loop_piece_s'])}, closed loop "
                         f"{format_seconds(c['closed_loop_piece_s'])}); {c['samples_per_piece']} samples per piece")
        if "overhead_s" in c:
            notes.append(f"{c['name']}: start-up overhead {c['overhead_s']:.3f} s over a bare interpreter")
        for r in c.get("records", []) if c.get("name") == "diagnose_cost" else []:
            notes.append(f"{c['name']}: {r['record']}: {r['cost']['simulations']} simulations counted, "
                         f"{r['time_in_simulations']:.0f} timed ({format_seconds(r['diagnose_s'])} / "
                         f"{format_seconds(r['simulate_s'])}); {', '.join(r['effects']) or 'no effect'}, "
                         f"fit {r['fit_after_percent']:.3f} %")
    return notes


def ratio_figure(cases: list[dict], startup: str = "the CLI"):
    """Bar chart of the speed-ups (peer time / nanocal time, log scale) with each case's goal."""
    from nanocal.plotting import FigureItem, new_figure

    shown = [c for c in cases if c.get("ratio")]
    fig, ax = new_figure(figsize=(7, 3.6))
    if shown:
        names = [c["name"] for c in shown]
        ratios = [c["ratio"] for c in shown]
        colors = ["tab:green" if c.get("met") else ("tab:red" if c.get("met") is False else "tab:gray") for c in shown]
        bars = ax.bar(names, ratios, color=colors)
        ax.set_yscale("log")
        ax.axhline(1.0, color="k", lw=0.8)
        for b, r, c in zip(bars, ratios, shown):
            ax.annotate(f"{r:.3g}x", (b.get_x() + b.get_width() / 2, r), ha="center", va="bottom", fontsize=8)
            if c.get("goal_ratio"):
                ax.hlines(c["goal_ratio"], b.get_x(), b.get_x() + b.get_width(), colors="k", linestyles="--", lw=1.2)
        ax.tick_params(axis="x", labelsize=8)
    ax.set_ylabel("peer time / nanocal time")
    ax.set_title("Speed-up against the peer (dashed: goal; green: met, red: not met)")
    ax.grid(True, axis="y", alpha=0.3)
    return FigureItem("bench_ratios", "Speed-up per case",
                      "Ratio peer time / nanocal time, measured in the same run (log scale; above 1 nanocal is "
                      f"faster). The start-up case compares `{startup}` with a bare interpreter, so its ratio is "
                      "below 1.", fig)


@dataclass
class BenchResult:
    """The cases of one bench run (each a dict of times, ratio, agreement and goal)."""

    cases: list[dict]
    quick: bool
    startup: str  # the start-up case's command line as shown

    @property
    def sizes(self) -> dict:
        s = QUICK if self.quick else FULL
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.items()}

    @property
    def goals_met(self) -> bool:
        return all(c.get("met") is not False for c in self.cases)

    def notes(self) -> list[str]:
        return case_notes(self.cases)

    def to_dict(self) -> dict:
        """The keys of the bench command's JSON (without its report)."""
        import platform

        return {
            "cases": self.cases,
            "quick": bool(self.quick),
            "sizes": self.sizes,
            "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
            "goals_met": self.goals_met,
        }

    def figures(self) -> list:
        return [ratio_figure(self.cases, self.startup)]


def run_bench(quick: bool, startup_command: list[str], progress: Progress | None = None,
              cold_command: Callable[[Path], list[str]] | None = None) -> BenchResult:
    """Run every case (the sizes of QUICK or FULL); ``startup_command`` is the command line the
    start-up case times (the CLI's help)."""
    return BenchResult(run_cases(quick, startup_command, progress, cold_command), quick, _shown(list(startup_command)))
