"""The report figures' conventions (issue 15): identify's Bode band is ±2σ of the parameter
covariance (checked against an independent Monte Carlo), length axes in nm/µm/mm by the trace's
scale, every vertical line in a legend, one FRF convention (dB, log frequency) in every report,
and report.html with the results first, 4 significant digits in tables, the raw JSON folded last."""

from __future__ import annotations

import gzip
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import REPO, TEST_DATA, run_cli

EXAMPLE = REPO / "data" / "example-rig"


def _devset_record(tmp_path: Path, case: str = "none") -> Path:
    """A development record of the independent truth simulator (tests/data/devset), unpacked."""
    dst = tmp_path / f"{case}_identify.csv"
    with gzip.open(TEST_DATA / "devset" / case / "identify.csv.gz", "rb") as a, open(dst, "wb") as b:
        shutil.copyfileobj(a, b)
    return dst


# ---- the ±2σ band of identify's Bode plot ------------------------------------------------------


def _monte_carlo_std(theta, cov, f, n=40000, seed=0):
    """Standard deviation of 20 log10|H| [dB] and of the phase [deg] of b0/(s^2 + a1 s + a0) over
    parameters drawn from N(theta, cov) — numpy only, nothing of nanocal's."""
    rng = np.random.default_rng(seed)
    draws = rng.multivariate_normal(theta, cov, size=n, method="eigh")
    s = 2j * np.pi * np.asarray(f)[None, :]
    h = draws[:, :1] / (s**2 + draws[:, 1:2] * s + draws[:, 2:3])
    h0 = theta[0] / (s[0] ** 2 + theta[1] * s[0] + theta[2])
    mag = 20 * np.log10(np.abs(h))
    phase = np.degrees(np.angle(h / h0))  # relative to the nominal: no wrapping
    return mag.std(axis=0), phase.std(axis=0)


def _band_half_width(collection, f):
    """Half the vertical extent of a fill_between polygon at each frequency of ``f``."""
    v = collection.get_paths()[0].vertices
    out = []
    for x in f:
        ys = v[v[:, 0] == x, 1]
        out.append((ys.max() - ys.min()) / 2)
    return np.array(out)


def test_bode_band_is_two_sigma_of_the_covariance_against_monte_carlo(tmp_path):
    import nanocal
    from nanocal.analysis.identify import bode_band

    rec = nanocal.read_record(_devset_record(tmp_path))
    result = nanocal.identify(rec)
    fit = result.fit
    cov = fit.covariance_coloured
    theta = np.array([fit.b0, fit.a1, fit.a0])
    f = np.geomspace(1.0, 400.0, 60)
    _, _, sm, _, sp = bode_band(fit.b0, fit.a1, fit.a0, cov, f)
    mc_m, mc_p = _monte_carlo_std(theta, cov, f)
    # the delta method is first order; at these relative uncertainties it must agree with sampling
    # to within the Monte Carlo's own error (1/sqrt(2n) ~ 0.4 %) plus a little curvature
    assert np.allclose(sm, mc_m, rtol=0.03), np.max(np.abs(sm / mc_m - 1))
    assert np.allclose(sp, mc_p, rtol=0.03), np.max(np.abs(sp / mc_p - 1))
    assert sm.max() > 0 and sp.max() > 0

    # the figure draws exactly ±2σ of the reported covariance around the identified model
    bode = next(it for it in result.figures() if it.name == "bode")
    am, ap = bode.figure.axes[:2]
    band_m = next(c for c in am.collections if "±2σ" in c.get_label())
    band_p = next(c for c in ap.collections if "±2σ" in c.get_label())
    fx = band_m.get_paths()[0].vertices[:, 0]
    grid = np.unique(fx)[::40]
    _, _, sm_g, _, sp_g = bode_band(fit.b0, fit.a1, fit.a0, cov, grid)
    mc_mg, mc_pg = _monte_carlo_std(theta, cov, grid)
    assert np.allclose(_band_half_width(band_m, grid), 2 * sm_g, rtol=1e-9, atol=1e-12)
    assert np.allclose(_band_half_width(band_p, grid), 2 * sp_g, rtol=1e-9, atol=1e-12)
    assert np.allclose(_band_half_width(band_m, grid), 2 * mc_mg, rtol=0.03)


def test_bode_band_grows_when_the_record_is_short_and_noisy(tmp_path):
    """The band is the record's uncertainty: a quarter of the record gives a wider one (about 2x)."""
    import nanocal
    from nanocal.analysis.identify import bode_band

    full = nanocal.read_record(_devset_record(tmp_path))
    quarter = nanocal.read_record(_devset_record(tmp_path), window=(None, full.duration_s / 4))
    f = np.array([10.0, 40.0, 100.0])
    widths = []
    for rec in (full, quarter):
        fit = nanocal.identify(rec).fit
        widths.append(bode_band(fit.b0, fit.a1, fit.a0, fit.covariance_coloured, f)[2])
    assert np.all(widths[1] > 1.3 * widths[0]), widths


# ---- length units of the axes -------------------------------------------------------------------


@pytest.mark.parametrize("peak_m, unit", [(2e-7, "nm"), (9.99e-7, "nm"), (1.2e-6, "µm"), (2e-4, "µm"),
                                          (5e-3, "mm"), (0.0, "nm")])
def test_length_unit_keeps_axis_numbers_below_a_thousand(peak_m, unit):
    from nanocal.plotting import length_unit

    factor, got = length_unit(np.array([0.0, -peak_m, peak_m / 2]))
    assert got == unit
    assert peak_m * factor < 1000


def test_a_large_residual_is_not_shown_in_hundreds_of_thousands_of_nm():
    """The issue's ±200 000 nm: a 0.2 mm residual is drawn in µm, a 300 nm one in nm."""
    from nanocal.analysis.identify.figures import _record_figure

    t = np.arange(2000) / 1000.0
    y = 3e-4 * np.sin(2 * np.pi * 5 * t)
    for err, unit in ((2e-4, "µm"), (3e-7, "nm")):
        item = _record_figure("w", "Working data", t, 0.1 * np.sign(y), y, y - err * np.cos(t), 90.0, False)
        ax = item.figure.axes[2]
        assert ax.get_ylabel() == f"residual [{unit}]"
        lo, hi = ax.get_ylim()
        assert max(abs(lo), abs(hi)) < 1000


def test_identify_report_states_the_residual_unit_the_data_call_for(tmp_path):
    """Through the CLI: the caption names the unit; it is the one the residual's own size calls for."""
    import nanocal

    rec_path = EXAMPLE / "prbs.csv"
    run_cli(["identify", rec_path, "--report-dir", tmp_path / "rep"], tmp_path, check_rc=0)
    page = (tmp_path / "rep" / "report.html").read_text("utf-8")
    fit = nanocal.identify(nanocal.read_record(rec_path)).fit
    peak = np.max(np.abs(fit.residuals))
    expected = "nm" if peak < 1e-6 else "µm" if peak < 1e-3 else "mm"
    assert f"simulation error, in {expected}." in page


# ---- vertical lines, FRF convention -------------------------------------------------------------


def _vertical_lines(ax):
    return [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 2 and ln.get_xdata()[0] == ln.get_xdata()[1]
            and list(ln.get_ydata()) == [0, 1]]


def _legend_texts(fig):
    return {t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()}


_COLUMN_LABEL = re.compile(r"\b\w+_(m|s|V|mps|N)\s*\[")  # "position_m [µm]": a column name with another unit


def _check_conventions(items, where: str):
    n_frf = 0
    for it in items:
        fig = it.figure
        texts = _legend_texts(fig)
        # every axis says what it shows, in words with the unit of its numbers (issue 25 item 11)
        shown = [ax for ax in fig.axes if ax.get_visible() and (ax.lines or ax.patches or ax.collections)]
        bottoms = [ax for ax in shown if not any(o is not ax and o.get_position().y0 < ax.get_position().y0 - 1e-3
                                                 and abs(o.get_position().x0 - ax.get_position().x0) < 1e-3
                                                 for o in shown)]
        for ax in bottoms:
            assert ax.get_xlabel(), f"{where}/{it.name}: an x axis with no title"
        for ax in shown:
            for label in (ax.get_xlabel(), ax.get_ylabel()):
                assert not _COLUMN_LABEL.search(label), f"{where}/{it.name}: axis label {label!r} names a column"
        for ax in fig.axes:
            for ln in _vertical_lines(ax):
                assert not ln.get_label().startswith("_") and ln.get_label() in texts, (
                    f"{where}/{it.name}: a vertical line at {ln.get_xdata()[0]} is in no legend")
            ylabel = ax.get_ylabel()
            assert "|X/V|" not in ylabel and "|Y/U|" not in ylabel, f"{where}/{it.name}: a linear-magnitude FRF"
            if ylabel.startswith("magnitude"):
                n_frf += 1
                assert "dB re 1" in ylabel and ax.get_xscale() == "log", f"{where}/{it.name}: {ylabel}"
    return n_frf


@pytest.fixture(scope="module")
def example_records():
    import nanocal

    return nanocal.read_record(EXAMPLE / "prbs.csv"), nanocal.read_record(EXAMPLE / "chirp.csv")


def test_identify_and_diagnose_figures_follow_the_conventions(example_records):
    import nanocal
    from nanocal.analysis.diagnose.remains import REMAINING_LEVEL

    prbs, chirp = example_records
    fit = nanocal.identify(prbs, validation=chirp)
    assert _check_conventions(fit.figures(), "identify") == 1
    dg = nanocal.diagnose([prbs, chirp], fit.model)
    assert "resonance" in [e.name for e in dg.effects]  # the 172 Hz base-frame mode
    # named, so not undecided: the peak that pointed to it is gone from the residual once it is fitted
    assert not any("no peak stands out" in u for u in dg.undecidable), dg.undecidable
    rem = dg.remaining
    assert rem["statement"].startswith("nothing missing") == (rem["p_value"] >= REMAINING_LEVEL), rem
    assert dg.evidence_before.residual_peaks_Hz  # dotted lines to check in the residual spectrum
    assert _check_conventions(dg.figures(), "diagnose") == 1


def test_chirp_and_prbs_test_figures_follow_the_conventions(example_records):
    import nanocal
    from nanocal.analysis.frequency import analyse_chirp, analyse_prbs

    prbs, chirp = example_records
    model = nanocal.default_model()
    ch = analyse_chirp(chirp, model, f0_Hz=1.0, f1_Hz=200.0, rate_Hz_per_s=50.0)
    pr = analyse_prbs(prbs, model, order=10, bit_period_s=0.002)
    assert ch.resonances  # dotted lines to check (the PRBS record's few periods list none: see frequency.py)
    assert _check_conventions(ch.figures(), "chirp-test") == 1
    assert _check_conventions(pr.figures(), "prbs-test") == 1


def test_calibrate_figures_follow_the_conventions():
    import nanocal

    cal = nanocal.calibrate(data=EXAMPLE)
    assert _check_conventions(cal.figures(), "calibrate") >= 1
    # the Bode plot draws every stage's model but the PID's (the same plant as identified), the final one last
    # (a sixth model was dropped once: the styles ran out)
    bode = next(it for it in cal.figures() if it.name == "bode")
    labels = [ln.get_label() for ln in bode.figure.axes[0].get_lines()]
    shown = [name for name in cal.models if name != "PID tuned"]
    assert labels[1:] == shown[:-1] + [f"{shown[-1]} (final)"], labels
    assert shown[-1] == "jointly fitted" and cal.model is cal.models["jointly fitted"]


# ---- report.html --------------------------------------------------------------------------------


def _significant_digits(text: str) -> int:
    mant = text.lstrip("+-−").lower().partition("e")[0].replace(".", "").lstrip("0")
    return len(mant)


def test_report_html_results_first_four_digits_raw_json_folded_last(tmp_path):
    run_cli(["identify", EXAMPLE / "prbs.csv", "--validation", EXAMPLE / "chirp.csv", "--report-dir",
             tmp_path / "rep"], tmp_path, check_rc=0)
    page = (tmp_path / "rep" / "report.html").read_text("utf-8")
    results, run, details = page.index("<h2>Results</h2>"), page.index("<h2>Run</h2>"), page.index("<details")
    assert results < page.index("<figure>") < run < page.index("Command line") < details
    assert page.count("<h2>") == 2 and page.rindex("<h2>") < details  # nothing after the folded JSON but the footer
    raw = re.search(r"<details[^>]*><summary>[^<]*</summary>\s*<pre>(.*?)</pre>\s*</details>", page, re.S)
    assert raw, "the raw JSON is not folded in a <details>"
    import html as _html

    recorded = json.loads((tmp_path / "rep" / "run.json").read_text("utf-8"))["results"]
    shown = json.loads(_html.unescape(raw.group(1)))
    assert set(shown) == set(recorded) and shown["physical"] == recorded["physical"]  # every digit kept
    cells = re.findall(r'<td class="num">([^<]*)</td>', page[:details])
    decimals = [c for c in cells if "." in c or "e" in c.lower()]
    assert len(decimals) >= 10, cells
    assert all(_significant_digits(c) <= 4 for c in decimals), [c for c in decimals if _significant_digits(c) > 4]
    assert any(_significant_digits(c) == 4 for c in decimals)


# ---- issue 34 item 9: legends off the traces, the forces found on the residual they explain, no FRF at the
# input's spectral nulls ------------------------------------------------------------------------------------


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_compare_legend_does_not_cover_the_trace(example_records):
    """The legend of compare's time figures lies outside every axes (inside, it covered a drive's moves)."""
    import nanocal

    prbs, chirp = example_records
    res = nanocal.compare(nanocal.identify(prbs).model, [prbs, chirp])
    for it in res.figures():
        if it.name not in ("compare_time", "compare_residual"):
            continue
        fig = it.figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        renderer = FigureCanvasAgg(fig).get_renderer()
        fig.draw(renderer)
        for ax in fig.axes:
            leg = ax.get_legend()
            assert leg is not None, it.name
            assert not _overlaps(leg.get_window_extent(renderer), ax.get_window_extent(renderer)), it.name
        rms = [t.get_text() for t in fig.axes[0].get_legend().get_texts() if "RMS" in t.get_text()]
        assert rms and all(re.search(r"RMS [-+0-9.e]+ (nm|µm|mm)$", t) for t in rms), rms  # with its unit


def test_force_terms_figure_is_in_mm_and_overlays_the_residual_it_explains():
    """A friction hidden from a model whose damping is too high (as a linear fit that took some of the friction
    into c): the residual force before is the friction less that extra damping. What the figure draws as found
    (what the diagnosed model explains of it: the friction with the damping given back) lies on it; the friction
    alone (what was drawn before) does not. Axes in mm and mm/s as the other residual-force figure."""
    from nanocal.analysis import diagnose as D
    from nanocal.model import Effect
    from tests.analysis.test_diagnose import measured, stage

    base = stage()
    fc = 0.7
    truth = base.with_effects([Effect("coulomb_friction", {"force_N": fc})])
    given = base.with_linear(damping_Ns_per_m=base.linear.damping_Ns_per_m + 8.0)
    d = D.diagnose([measured(truth, n=12000)], given)
    assert "coulomb_friction" in [e.name for e in d.effects], d.effects
    item = next(f for f in d.figures() if f.name == "force_terms")
    ax_x, ax_v = item.figure.axes[:2]
    assert ax_x.get_xlabel() == "position [mm]" and ax_v.get_xlabel() == "velocity [mm/s]"
    lines = {ln.get_label(): ln for ln in ax_v.get_lines()}
    before = lines["residual force, before"]
    found = next(ln for k, ln in lines.items() if k.startswith("explained by the diagnosed model"))
    red, black = before.get_ydata(), found.get_ydata()
    v_bins = before.get_xdata()
    assert np.allclose(found.get_xdata(), v_bins)
    # the bins' velocities in mm/s: the drawn axis agrees with the evidence's m/s
    assert np.max(np.abs(v_bins)) == pytest.approx(1e3 * np.max(np.abs(d.evidence_before.v)), rel=0.5)

    def rel(a):
        return float(np.sqrt(np.mean((a - red) ** 2)) / np.sqrt(np.mean(red**2)))

    assert rel(black) < 0.05, (red, black)
    assert rel(fc * np.sign(v_bins)) > 0.3  # the friction alone: not the residual before (the test can fail)


def test_identify_bode_leaves_out_the_input_spectral_nulls():
    """A PRBS clocked at 4 ms has nulls at 250 Hz (and its multiples): no measured-FRF point where the input's
    PSD (scipy's Welch here, as H1 takes it) is under 1 % of its median; there are points on both sides."""
    from scipy import signal

    import nanocal
    from nanocal.signals import prbs

    model = nanocal.default_model()
    fs = model.rig.sample_rate_Hz
    u = prbs(9, 0.004, 0.05, fs, periods=4, seed=3).signal
    rec = nanocal.simulate(model, u, sample_rate_Hz=fs, seed=1)
    bode = next(it for it in nanocal.identify(rec).figures() if it.name == "bode")
    pts = next(ln for ln in bode.figure.axes[0].get_lines() if ln.get_label().startswith("empirical FRF"))
    f_shown = np.asarray(pts.get_xdata())
    nper = max(256, u.size // 8)
    f, puu = signal.welch(u - u.mean(), fs, nperseg=nper)
    f, puu = f[1:], puu[1:]
    null = f[puu < 0.01 * np.median(puu)]
    assert null.size and np.any(np.abs(null - 250.0) < 5.0)  # the null is there to be left out
    assert not np.isin(np.round(f_shown, 6), np.round(null, 6)).any(), f_shown[np.isin(np.round(f_shown, 6), np.round(null, 6))]
    assert np.any(f_shown < 240) and np.any(f_shown > 260)
