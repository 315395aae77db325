"""Human renderings of the commands' results (rich), on the console the CLI gives them.

Each ``render_<command>(console, results)`` prints what a user reads at the end of a run; the
results dict is the same as ``--json`` prints. The CLI gives them a console on stdout with rich
markup off (paths and units such as "[mm]" print as they are); the results' warnings are printed
by ``render_warnings`` on a console on stderr.
"""

from __future__ import annotations

import math

from nanocal.commands.calibrate import _fmt_param
from nanocal.workflows.calibrate import PARAM_ROWS

__all__ = ["render_warnings", "render_calibrate", "render_bench", "render_identify", "render_diagnose",
           "render_compare", "render_rerun", "render_chirp_test", "render_prbs_test", "render_range",
           "render_simulate", "render_check", "render_step", "render_tune_pid", "render_tune_feedforward",
           "render_cross_coupling", "render_new_model", "render_batch"]

def render_warnings(console, warnings: list) -> None:
    """Each warning as one line ``warning: ...`` (on stderr in the CLI)."""
    from rich.text import Text

    for w in warnings:
        console.print(Text.assemble(("warning:", "yellow"), " ", str(w)))


def _paths(console, r: dict) -> None:
    """The files a run wrote: the model file (if one was written) and the report folder (unless --no-report)."""
    if r.get("model_file") is not None:
        console.print(f"model file: {r['model_file']}", markup=False)
    if r.get("report") is not None:
        console.print(f"report: {r['report']}", markup=False)


def _length(v_m: float | None, sign: bool = False, digits: int = 4) -> str:
    """A length given in metres, in the one of nm, µm, mm that keeps it below a thousand, with ``digits``
    significant digits and its unit ("+3.795 µm", not "+3795.45 nm" beside a µm figure)."""
    from nanocal.plotting import length_unit

    if v_m is None or not math.isfinite(v_m):
        return "—" if v_m is None else f"{v_m} m"
    factor, unit = length_unit(v_m)
    return f"{v_m * factor:{'+' if sign else ''}.{digits}g} {unit}"


def _error(v: float, generic: bool) -> str:
    """An error of position: a length (the rig's records, in metres) or a number in the record's own unit."""
    return f"{v:.4g} (record's unit)" if generic else _length(v)


def render_calibrate(console, r: dict) -> None:
    t, rec = r.get("truth"), r["recovered"]
    console.print(f"calibrated in {r['wall_time_s']:.1f} s ({'virtual rig' if r['virtual_rig'] else 'measured records'})")
    for key, label in PARAM_ROWS:
        line = f"  {label}: {_fmt_param(key, rec[key]) if key == 'resonance_frequencies_hz' else f'{rec[key]:.6g}'}"
        if t is not None:
            tv = t[key]
            line += f"   (truth {_fmt_param(key, tv) if key == 'resonance_frequencies_hz' else f'{tv:.6g}'})"
        console.print(line, markup=False)
    mt = r["max_transient_error_percent"]
    console.print("max transient error [%]: " + ", ".join(f"{k} mm: {mt['before'][k]:+.2f} -> {mt['after'].get(k, float('nan')):+.2f}"
                                                         for k in mt["before"]))
    for s in r["stages"]:
        fp = "-" if s["fit_percent"] is None else f"{s['fit_percent']:.3f} %"
        console.print(f"  stage {s['name']}: fit {fp}")
    _paths(console, r)


def _fmt(v: float | None, spec: str = ".3g") -> str:
    return "—" if v is None else format(v, spec)


def render_bench(console, results: dict) -> None:
    from rich.table import Table
    from rich.text import Text

    from nanocal.workflows.bench import case_notes, format_seconds as _fmt_s

    table = Table(title="nanocal bench" + (" (quick)" if results.get("quick") else ""))
    for col, justify in [("case", "left"), ("nanocal [s]", "right"), ("peer", "left"), ("peer [s]", "right"),
                         ("ratio", "right"), ("accuracy ratio", "right"), ("max |difference|", "right"),
                         ("goal", "left"), ("met?", "center")]:
        table.add_column(Text(col), justify=justify, overflow="fold")
    for c in results["cases"]:
        met = c.get("met")
        table.add_row(
            Text(c["name"]), _fmt_s(c.get("nanocal_s")), Text(c["peer"]), _fmt_s(c.get("peer_s")),
            "—" if c.get("ratio") is None else f"{c['ratio']:.3g}x",
            "—" if c.get("accuracy_ratio") is None else f"{c['accuracy_ratio']:.3g}x",
            _fmt(c.get("max_abs_difference"), ".2e"), Text(c.get("goal", "")),
            (Text("not tested") if c.get("goal_note") or c.get("skipped") else "—") if met is None else
            (Text("yes", style="green") if met else Text("NO", style="red")),
        )
    console.print(table)
    for n in case_notes(results["cases"]):
        console.print(f"note: {n}", markup=False)
    _paths(console, results)


def render_identify(console, r: dict) -> None:
    tf = r["transfer_function"]
    ph = r["physical"]
    u = r["uncertainty"]
    fp = r["fit_percent"]
    b0, (_, a1, a0) = tf["num"][0], tf["den"]
    console.print(f"X(s)/V(s) = {b0:.5g} / (s^2 + {a1:.5g} s + {a0:.6g})"
                  f"   [± {u['b0']:.2g}, ± {u['a1']:.2g}, ± {u['a0']:.2g}]")
    console.print(
        f"m = {ph['mass_kg']:.5g} ± {u['mass_kg']:.2g} kg, c = {ph['damping_Ns_per_m']:.5g} ± "
        f"{u['damping_Ns_per_m']:.2g} N s/m, k = {ph['stiffness_N_per_m']:.6g} ± {u['stiffness_N_per_m']:.2g} N/m"
        + (" (kept)" if r.get("keep_stiffness") else "")
    )
    console.print(f"natural frequency {r['natural_frequency_Hz']:.4g} Hz, damping ratio {r['damping_ratio']:.4g}")
    val = "-" if fp["validation"] is None else f"{fp['validation']:.2f} %"
    console.print(f"fit: working {fp['working']:.2f} %, validation {val}")
    _initial_states(console, r.get("initial_state") or {}, bool(r.get("generic")))
    rt = r["residual_test"]
    console.print(f"residual test (99 %): {'passed' if rt['passed'] else 'failed'}")
    if r.get("generic"):
        console.print(f"note: physical values use the model's kf kd = {r['gain_N_per_V']:g} N/V")
    _paths(console, r)


def _initial_states(console, states: dict, generic: bool = False) -> None:
    """A line per record simulated from an estimated initial state (not at rest at its start); a generic
    record's position in its own unit."""
    x_unit, v_unit = ("(record's unit)", "(record's unit)/s") if generic else ("m", "m/s")
    for name, st in states.items():
        if st is not None and st.get("state") == "estimated":
            console.print(f"initial state of {name}: estimated (not at rest at its start, p = {st['p_value']:.3g}): "
                          f"position {st['position_m']:.4g} {x_unit}, velocity {st['velocity_mps']:.4g} {v_unit}",
                          markup=False)


def render_diagnose(console, r: dict) -> None:
    if not r["effects"]:
        console.print("effects: none named, and structure remains that nanocal cannot name (see remaining)"
                      if (r.get("remaining") or {}).get("structured") else
                      "effects: [] (no candidate explains the gap better than noise)")
    for e in r["effects"]:
        ps = ", ".join(f"{k} = {v}" if isinstance(v, str) else f"{k} = {v:.6g} ± {e['uncertainty'].get(k, float('nan')):.2g}"
                       for k, v in e["params"].items())
        console.print(f"{e['effect']}: {ps}   (fit {e['fit_percent']['before']:.3f} % -> {e['fit_percent']['after']:.3f} %)")
    fp, h = r["fit_percent"], r["held_out"]
    g = h.get("rms_error_unit", "m") != "m"
    console.print(f"fit: {fp['before']:.3f} % -> {fp['after']:.3f} %; on the held-out blocks {h['fit_percent_before']:.3f} % "
                  f"-> {h['fit_percent_after']:.3f} % (RMS error {_error(h['rms_error_before'], g)} -> "
                  f"{_error(h['rms_error_after'], g)})", markup=False)
    _initial_states(console, {s["name"]: s.get("initial_state") for s in r.get("records", [])}, g)
    for u in r.get("undecidable", []):
        console.print(u if u.startswith("cannot decide") else f"cannot decide: {u}", markup=False)
    if r.get("remaining"):
        console.print(f"remaining: {r['remaining']['statement']}", markup=False)
    if r.get("cost"):
        c = r["cost"]
        console.print(f"cost: {c['simulations']} simulations of the records ({c['wall_s']:.3g} s; one simulation "
                      f"{c['simulation_s'] * 1e3:.3g} ms)")
    _paths(console, r)


def render_compare(console, r: dict) -> None:
    g = r.get("generic")
    for m in r["models"]:
        console.print(f"{m['model']}: fit {m['fit_percent']:.3f} %, RMS error {_error(m['rms_error'], g)}, "
                      f"largest {_error(m['max_abs_error'], g)}", markup=False)
        if len(m["records"]) > 1:
            for rec in m["records"]:
                console.print(f"  {rec['name']}: fit {rec['fit_percent']:.3f} %, RMS error {_error(rec['rms_error'], g)}, "
                              f"largest {_error(rec['max_abs_error'], g)} ({rec['samples']} samples)", markup=False)
    _initial_states(console, {f"{rec['name']} ({m['model']})": rec.get("initial_state")
                              for m in r["models"] for rec in m["records"]}, bool(g))
    _paths(console, r)


def render_rerun(console, r: dict) -> None:
    if r["identical"]:
        console.print(f"re-run of {r['rerun_of']}: identical results (numbers within {r['relative_tolerance']:g} relative, "
                      "output files byte for byte; model files but for the time in their provenance)")
    else:
        console.print(f"re-run of {r['rerun_of']}: {len(r['differences'])} difference(s)", style="red", markup=False)
        for d in r["differences"][:20]:
            console.print(f"  {d['where']}: recorded {d['recorded']!r}, now {d['new']!r}")
    for name, change in r["environment_changes"].items():
        console.print(f"  environment: {name} {change['recorded']} -> {change['new']}")
    _paths(console, r)


def _render(console, r: dict, title: str) -> None:
    from rich.table import Table

    if r.get("export_only"):
        console.print(f"wrote {r['mat_file']} (Simulink structure with time X) and {r['data_file']}: "
                      f"{r['n_samples']} samples at {r['sample_rate_Hz']:g} Hz ({r['duration_s']:g} s)")
    else:
        what = "simulated" if r.get("simulated") else "analysed"
        console.print(f"{title}, {r['loop']} loop: {what} {r['data_file']} ({r['n_samples']} samples, "
                      f"{r['duration_s']:g} s); {r.get('estimator', '')}")
        t = Table(title=f"resonances (plant, {r.get('frf_unit', 'm/V') if r['loop'] == 'open' else 'm/V'})")
        t.add_column("frequency [Hz]", justify="right")
        t.add_column("peak gain", justify="right")
        t.add_column("damping ratio", justify="right")
        for q in r["resonances"]:
            t.add_row(f"{q['frequency_Hz']:.2f}", f"{q['peak_gain']:.4g}", f"{q['damping_ratio']:.4f}")
        console.print(t)
        if r.get("closed_loop_resonances"):
            peaks = ", ".join(f"{q['frequency_Hz']:.2f} Hz ({20 * math.log10(q['peak_gain']):+.1f} dB)"
                              for q in r["closed_loop_resonances"])
            console.print(f"closed-loop peaks (position / reference): {peaks}")
        if r.get("frf_file") is not None:
            console.print(f"frequency response: {r['frf_file']}", markup=False)
        if r.get("plant_frf_file"):
            console.print(f"plant frequency response: {r['plant_frf_file']}")
    _paths(console, r)


def render_chirp_test(console, r: dict) -> None:
    _render(console, r, "chirp-test")


def render_prbs_test(console, r: dict) -> None:
    _render(console, r, "prbs-test")


def render_range(console, r: dict) -> None:
    from rich.table import Table

    t = Table(title="nanocal range")
    t.add_column("quantity")
    t.add_column("positive [mm]", justify="right")
    t.add_column("negative [mm]", justify="right")
    t.add_row("stress limit (eq. 3.14)", f"{r['mechanical_range_m'] * 1e3:.4f}", f"{-r['mechanical_range_m'] * 1e3:.4f}")
    t.add_row("safe range (30 %)", f"{r['safe_range_m'] * 1e3:.4f}", f"{-r['safe_range_m'] * 1e3:.4f}")
    for k, label in (("continuous", "continuous force 133.8 N"), ("peak", "peak force 445 N")):
        a = r["actuator_range_m"][k]
        t.add_row(label, f"{a['positive'] * 1e3:.4f}", f"{a['negative'] * 1e3:.4f}")
    console.print(t)
    _paths(console, r)


def render_simulate(console, r: dict) -> None:
    console.print(
        f"wrote {r['data_file']}: {r['n_samples']} samples at {r['sample_rate_Hz']:g} Hz "
        f"({r['duration_s']:g} s), max |position| {r['max_abs_position_m'] * 1e6:.4g} µm"
    )
    _paths(console, r)


def render_check(console, r: dict) -> None:
    console.print(
        f"{r['file']}: valid {r['kind']}-loop record, {r['n_samples']} samples at {r['sample_rate_Hz']:g} Hz "
        f"({r['duration_s']:g} s); columns: {', '.join(r['columns'])}", markup=False
    )
    for entry in r.get("reading") or []:
        for line in entry.get("processing") or []:
            console.print(f"  read: {line}", markup=False)


def render_step(console, r: dict) -> None:
    console.print(
        f"step to {r['target_m'] * 1e3:g} mm: max transient error {_length(r['max_transient_error_m'], True)} "
        f"({r['max_transient_error_percent']:+.2f} %), steady-state error {_length(r['steady_state_error_m'], True)}, "
        f"noise {_length(r['noise_std_m'], digits=3)} rms, overshoot {r['overshoot_percent']:.2f} %, "
        + _settling(r), markup=False
    )
    c = r.get("controller") or {}
    if "kp_V_per_m" in c:
        console.print(f"PID: kp = {c['kp_V_per_m']:.5g} V/m, ki = {c['ki_V_per_m_s']:.5g} V/(m s), "
                      f"kd = {c['kd_V_s_per_m']:.5g} V s/m (Table 4.2 units: {c['kp']:.5g}, {c['ki']:.5g}, {c['kd']:.5g})")
    if r.get("data_file"):
        console.print(f"record: {r['data_file']}", markup=False)
    _paths(console, r)


def _settling(r: dict) -> str:
    """The settling time (from the end of the reference's rise until the error stays within the band), or that
    the error never left the band after the rise, or that it never settled."""
    t, band = r["settling_time_s"], r.get("settling_band_m")
    within = "" if band is None else f" ±{_length(band, digits=3)}"
    if t is None or not math.isfinite(t):
        return f"did not settle within{within} in the record"
    if t == 0.0:
        return f"within{within} from the end of the rise (settling time 0)"
    when = f"{t * 1e3:.3g} ms" if t < 1.0 else f"{t:.3g} s"
    return f"settling {when} after the rise (to within{within})"


def render_tune_pid(console, r: dict) -> None:
    """Ku, Tu and the gains: SI first, the thesis's Table 4.2 units beside them."""
    from rich.table import Table

    unit = r["gain_unit_V_per_m"]
    t = Table(title=f"Ziegler-Nichols, rule {r['rule']} (Table 4.1)")
    for col, justify in (("quantity", "left"), ("SI", "right"), ("unit", "left"),
                         (f"Table 4.2 units (x {unit:g} V/m)", "right")):
        t.add_column(col, justify=justify)
    t.add_row("ultimate gain Ku", f"{r['ultimate_gain_V_per_m']:.5g}", "V/m", f"{r['ultimate_gain']:.5g}")
    t.add_row("ultimate period Tu", f"{r['ultimate_period_s'] * 1e3:.4g}", "ms", f"{r['ultimate_period_s']:.4g} s")
    t.add_row("proportional kp", f"{r['kp_V_per_m']:.5g}", "V/m", f"{r['kp']:.5g}")
    t.add_row("integral ki", f"{r['ki_V_per_m_s']:.5g}", "V/(m s)", f"{r['ki']:.5g}")
    t.add_row("derivative kd", f"{r['kd_V_s_per_m']:.5g}", "V s/m", f"{r['kd']:.5g}")
    console.print(t)
    _paths(console, r)


def render_tune_feedforward(console, r: dict) -> None:
    from rich.table import Table

    for side in ("positive", "negative"):
        d = r[side]
        if d is None:
            console.print(f"{side}: no records")
            continue
        en = f"{d['errorN']:.5g} ± {d['uncertainty']['errorN']:.2g}" if d["errorN"] is not None else "not identifiable"
        console.print(f"{side}: errorL = {d['errorL']:.6g} ± {d['uncertainty']['errorL']:.2g} N/m, errorN = {en}")
        if d.get("statement"):
            console.print(d["statement"], style="yellow", markup=False)
    t = Table(title="max transient error [% of target]")
    t.add_column("target [mm]")
    t.add_column("before", justify="right")
    t.add_column("after", justify="right")
    for k, v in r["max_transient_error_percent"]["before"].items():
        a = r["max_transient_error_percent"]["after"].get(k)
        t.add_row(k, f"{v:+.2f}", "" if a is None else f"{a:+.2f}")
    console.print(t)
    _paths(console, r)


def render_cross_coupling(console, r: dict) -> None:
    from rich.table import Table

    t = Table(title=f"cross-coupling ({r['mode']})")
    for c in ("X [mm]", "slope [N/mm]", "R", "ΔF at y_max [N]", "eq. 7.5 [N]"):
        t.add_column(c, justify="right")
    for ln in r["lines"]:
        t.add_row(f"{ln['x_m'] * 1e3:g}", f"{ln['slope_N_per_m'] * 1e-3:.3g}", f"{ln['r']:.3f}",
                  f"{ln['delta_F_at_ymax_N']:.3g}", f"{ln['theory_delta_F_N']:.3g}")
    console.print(t)
    if r["coupling_scale"]:
        console.print(f"coupling scale against eq. 7.5: {r['coupling_scale']['scale']:.4g} ± {r['coupling_scale']['scale_sd']:.2g}")
    _paths(console, r)


def render_new_model(console, r: dict) -> None:
    """The model written, its values (each default said as such) and how to use it."""
    v = r["linear"]
    console.print(f"model file: {r['model_file']} (linear: spring {'k x' if r['spring'] == 'linear' else 'none, k = 0'}, "
                  "no thesis force law)", markup=False)
    rows = [("kf kd", "force_constant_N_per_V", "N/V", "--force-constant"), ("m", "mass_kg", "kg", "--mass"),
            ("c", "damping_Ns_per_m", "N s/m", "--damping"), ("k", "stiffness_N_per_m", "N/m", "--stiffness"),
            ("sample rate", "sample_rate_Hz", "Hz", "--sample-rate"), ("safe range ±", "range_m", "m", "--range")]
    for label, key, unit, flag in rows:
        why = r["defaults"].get(flag)
        note = f"default: {why.split(': ', 1)[1]}" if why else "given"
        if key == "stiffness_N_per_m" and r["spring"] == "none":
            note = "--no-spring: a drive"
        console.print(f"  {label} = {v[key]:.6g} {unit}  ({note})", markup=False)
    console.print(f"next: {r['next']}", markup=False)


def render_batch(console, r: dict) -> None:
    """One line per item (its status, physical values, effects and fit, or its error), then the fleet's
    medians and outliers, the engine and the store."""
    for it in r["items"]:
        if it["status"] == "failed":
            console.print(f"{it['id']}: failed: {it['error']}", markup=False)
            continue
        ph, fp = it.get("physical") or {}, it.get("fit_percent") or {}
        eff = ", ".join(e["effect"] for e in it.get("effects", [])) or "[]"
        fit = (f"fit {fp['before']:.3f} % -> {fp['after']:.3f} %" if fp.get("before") is not None
               and fp.get("after") is not None else "no measured.csv: identified only")
        wall = f"{it['wall_s']:.1f} s" if it.get("wall_s") is not None else "—"
        console.print(f"{it['id']}: {it['status']}: m {ph.get('mass_kg', float('nan')):.5g} kg, c "
                      f"{ph.get('damping_Ns_per_m', float('nan')):.4g} N s/m, k {ph.get('stiffness_N_per_m', float('nan')):.5g} "
                      f"N/m; effects {eff}; {fit} ({wall})", markup=False)
    fl = r["fleet"]
    units = {"mass_kg": "kg", "damping_Ns_per_m": "N s/m", "stiffness_N_per_m": "N/m"}
    if fl.get("median"):
        console.print("fleet median: " + ", ".join(
            f"{p.split('_')[0]} {fl['median'][p]:.5g} ± {fl['spread'][p]:.2g} {units[p]}" for p in fl["median"])
            + f" (robust spread, {fl.get('n_finished', 0)} items)", markup=False)
    for o in fl.get("outliers", []):
        if o["parameter"] == "effect":
            console.print(f"outlier: {o['id']}: {o['value']} (an effect most of its siblings do not have)", markup=False)
        else:
            console.print(f"outlier: {o['id']}: {o['parameter']} = {o['value']:.5g} (robust z {o['robust_z']:+.1f})",
                          markup=False)
    n = {s: sum(1 for it in r["items"] if it["status"] == s) for s in ("done", "stored", "failed")}
    eng = r["engine"]
    if not eng.get("workers") and not eng.get("address"):  # (every item from the store)
        where = "; nothing computed (no cluster started)"
    else:
        where = f"; on {eng.get('address') or 'a local cluster of %s worker(s)' % eng.get('workers')}"
    console.print(f"{n['done']} done, {n['stored']} from the store, {n['failed']} failed{where}"
                  + (f"; store: {r['store']}" if r.get("store") else "")
                  + f"; {r.get('wall_s', 0.0):.1f} s", markup=False)
    _paths(console, r)
