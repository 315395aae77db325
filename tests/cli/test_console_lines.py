"""The console lines a user reads (issue 34 item 9): every length with its unit and enough digits, the words
of what remains following its p-value, a settling time that says what it measured, no "cannot decide" about
what was decided. The renderings are given results dicts (the keys of --json) built here by hand."""

from __future__ import annotations

import io
import re

import pytest


def _text(render, r: dict) -> str:
    from rich.console import Console

    buf = io.StringIO()
    render(Console(file=buf, width=400, markup=False, highlight=False, color_system=None), r)
    return buf.getvalue()


def _step(**over) -> dict:
    r = {"target_m": 1e-3, "max_transient_error_m": 6.0e-6, "max_transient_error_percent": 0.6,
         "steady_state_error_m": 3.79545e-6, "noise_std_m": 4.9e-9, "overshoot_percent": 0.0,
         "settling_time_s": 0.0, "settling_band_m": 2e-5, "controller": {}}
    r.update(over)
    return r


def test_step_line_gives_each_length_in_its_unit():
    """+3.795 µm of steady-state error beside a µm transient error, not "+3795.45 nm"; the noise in nm."""
    from nanocal.cli.render import render_step

    line = _text(render_step, _step())
    assert "steady-state error +3.795 µm" in line, line
    assert "max transient error +6 µm" in line, line
    assert "noise 4.9 nm rms" in line, line
    assert not re.search(r"\d{4,}\.\d+ nm", line), line


def test_step_line_says_what_a_settling_time_of_zero_means():
    """Within the band from the end of the rise: said so with the band, never "settling 0.000 s"."""
    from nanocal.cli.render import render_step

    line = _text(render_step, _step())
    assert "settling 0.000 s" not in line
    assert "within ±20 µm from the end of the rise" in line, line
    line = _text(render_step, _step(settling_time_s=0.0123))
    assert "settling 12.3 ms after the rise (to within ±20 µm)" in line, line
    assert "settling 9.23 s after the rise" in _text(render_step, _step(settling_time_s=9.228))
    line = _text(render_step, _step(settling_time_s=float("nan")))
    assert "did not settle within ±20 µm in the record" in line, line


def _diagnose(**over) -> dict:
    r = {"effects": [{"effect": "resonance", "params": {"frequency_hz": 172.0}, "uncertainty": {"frequency_hz": 0.01},
                      "fit_percent": {"before": 99.5, "after": 99.9}}],
         "fit_percent": {"before": 98.4, "after": 99.9},
         "held_out": {"fit_percent_before": 98.4, "fit_percent_after": 99.85, "rms_error_before": 4.184e-7,
                      "rms_error_after": 3.792e-8, "rms_error_unit": "m"},
         "undecidable": ["cannot decide on cubic stiffness: the record stays within 0.102 mm",
                         "hysteresis not tested: too little"],
         "records": []}
    r.update(over)
    return r


def test_diagnose_rms_errors_have_units():
    from nanocal.cli.render import render_diagnose

    text = _text(render_diagnose, _diagnose())
    assert "RMS error 418.4 nm -> 37.92 nm" in text, text
    generic = _diagnose(held_out=dict(_diagnose()["held_out"], rms_error_unit="record units"))
    assert "RMS error 4.184e-07 (record's unit) -> 3.792e-08 (record's unit)" in _text(render_diagnose, generic)


def test_diagnose_does_not_say_cannot_decide_twice():
    from nanocal.cli.render import render_diagnose

    text = _text(render_diagnose, _diagnose())
    assert "cannot decide: cannot decide" not in text, text
    assert "cannot decide on cubic stiffness" in text and "cannot decide: hysteresis not tested" in text


def test_compare_rms_errors_have_units():
    from nanocal.cli.render import render_compare

    rec = {"name": "a.csv", "fit_percent": 98.0, "rms_error": 2.5e-6, "max_abs_error": 1.2e-5, "samples": 10}
    r = {"models": [{"model": "m.toml", "fit_percent": 98.0, "rms_error": 2.5e-6, "max_abs_error": 1.2e-5,
                     "records": [rec, dict(rec, name="b.csv")]}], "generic": False}
    text = _text(render_compare, r)
    assert "RMS error 2.5 µm, largest 12 µm" in text, text
    text = _text(render_compare, dict(r, generic=True))
    assert "RMS error 2.5e-06 (record's unit), largest 1.2e-05 (record's unit)" in text, text
    st = {"state": "estimated", "p_value": 1e-5, "position_m": 0.02, "velocity_mps": 0.1}
    r["models"][0]["records"][0]["initial_state"] = st
    assert "position 0.02 m, velocity 0.1 m/s" in _text(render_compare, r)
    assert "position 0.02 (record's unit), velocity 0.1 (record's unit)/s" in _text(render_compare, dict(r, generic=True))


@pytest.mark.parametrize("p, starts", [(2.35e-75, "a small structure remains"), (0.44, "nothing missing")])
def test_what_remains_follows_its_p_value(p, starts):
    """A p-value of 2.35e-75 is structure (too small to matter), never "nothing missing"."""
    from nanocal.analysis.diagnose.remains import REMAINING_LEVEL, unstructured_statement

    s = unstructured_statement(p, 0.0123)
    assert s.startswith(starts), s
    assert f"p = {p:.3g}" in s and "0.0123 points" in s
    assert ("no more than chance" in s) == (p >= REMAINING_LEVEL)


def test_where_structure_remains_is_in_mm_with_the_digits_that_tell_the_ends_apart():
    from nanocal.analysis.diagnose.remains import region_text

    # a drive parked at -20 mm, at rest: not "x in [-0.02, -0.02] and |v| in [0, 0]"
    assert region_text((-0.02, -0.02), (0.0, 0.0), False) == "at x = -20 mm and at rest (v = 0)"
    s = region_text((-0.020012, -0.020003), (0.0012, 0.0045), False)
    assert s == "for x in [-20.0120, -20.0030] mm and |v| in [1.2, 4.5] mm/s", s
    assert region_text((0.5, 1.5), (0.0, 2.0), True) == "for x in [0.5, 1.5] and |v| in [0.0, 2.0] (the record's units)"
    assert region_text((1e-7, 3e-7), (0.0, 2.0), True).startswith("for x in [1e-07, 3e-07] and")


def test_diagnose_report_states_a_warning_once(tmp_path):
    """A structure that remains: in the report's section "What remains" and in its summary of warnings, not a
    third time as a warning box beside the section; a warning added twice is listed once."""
    from types import SimpleNamespace

    from nanocal.commands.diagnose import _effect_tables
    from nanocal.report.html import render_html
    from nanocal.report.run import Run

    statement = "structure remains that nothing named explains: worth 59.6 points of fit"
    held = {"fit_percent_before": 40.0, "fit_percent_after": 40.0, "rms_error_before": 1e-6, "rms_error_after": 1e-6,
            "blocks": "the tenths 3, 7 of each record"}
    result = SimpleNamespace(effects=[], remaining={"structured": True, "statement": statement},
                             fit_percent={"before": 40.0, "after": 40.0}, held_out=lambda: held)
    run = Run("diagnose", ["nanocal", "diagnose"], report_dir=tmp_path / "rep")
    _effect_tables(run, result)
    run.add_warning("diagnose: " + statement)  # the same warning again (a second stage, a second record)
    assert run.warnings == ["diagnose: " + statement]
    page = render_html({"command": "diagnose", "warnings": run.warnings, "results": None}, run.items)
    results_part = page.split("<details")[0]  # the raw JSON folded last holds the results again
    assert results_part.count("nothing named explains") == 2, results_part.count("nothing named explains")
