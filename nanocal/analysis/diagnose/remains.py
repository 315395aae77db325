"""What remains: whether the held-out residual still carries structure beyond the noise model, and
where (band; position or velocity region).
"""

from __future__ import annotations

import math

import numpy as np

from nanocal.analysis.diagnose.criterion import MIN_FIT_GAIN
from nanocal.analysis.diagnose.data import Segment, _Parts, _plant_stiffness
from nanocal.analysis.diagnose.evidence import Evidence, _welch_size
from nanocal.analysis.diagnose.noise import NoiseModel
from nanocal.analysis.metrics import fit_percent
from nanocal.model import StageModel

__all__ = ["REMAINING_LEVEL", "remaining", "unstructured_statement", "region_text"]


REMAINING_LEVEL = 1e-6  # the held-out residual's structure must be this unlikely under the noise model
#: force shapes the test for remaining structure looks for (beyond the library: x, v, x^3, sign(v), the input;
#: the input times powers of x, a force constant that varies with position; forces with memory, the Bouc-Wen
#: path of the measured position (the direction and distance moved since the last reversal) bending over within
#: a twentieth and a half of the largest excursion)
_REMAINING_FEATURES = ("1", "x", "v", "x^2", "x|x|", "x^3", "v|v|", "v^3", "x^2*v", "sign(v)", "input", "input rate",
                       "input*x", "input*x^2", "memory 0.05", "memory 0.5")
#: slow components of the output the input does not explain (a drift of the sensor): a ramp and a settling over
#: a tenth and the whole of each record, taken as they are (not through the plant)
_SLOW_FEATURES = ("ramp", "settling 0.1", "settling 1")


def _feature(name: str, x: np.ndarray, v: np.ndarray, u: np.ndarray, gain: float, fs: float) -> np.ndarray:
    from nanocal.effects.force_term import TERMS

    if name in TERMS:
        return TERMS[name](x, v)
    if name == "x":
        return x
    if name == "v":
        return v
    if name == "x^3":
        return x**3
    if name == "sign(v)":
        return np.sign(v)
    if name == "input":
        return gain * u
    if name.startswith("input*x"):
        return gain * u * (x if name == "input*x" else x * x)
    if name.startswith("memory"):
        from nanocal.sim.kernels import bouc_wen_path

        d = float(name.split()[1]) * max(float(np.max(np.abs(x))), 1e-300)
        return bouc_wen_path(np.ascontiguousarray(x, dtype=float), 0.5 / d, 0.5 / d)
    return gain * np.diff(u, prepend=u[:1]) * fs  # input rate: a lag or delay of the force


def _slow(name: str, n: int) -> np.ndarray:
    t = np.arange(n) / max(n - 1, 1)
    if name == "ramp":
        return t
    return -np.expm1(-t / float(name.split()[1]))


def _force_responses(model: StageModel, segs: list[Segment], x_all: np.ndarray, v_all: np.ndarray,
                     intersample: str) -> np.ndarray:
    """(samples of all records, features): the model's linear response m q'' + c q' + k q = f(x, v) to each
    force shape f along the measured trajectory (each record from rest)."""
    from nanocal.analysis.identify import simulate_tf

    lin = model.linear
    m, c, k = lin.mass_kg, lin.damping_Ns_per_m, _plant_stiffness(model)
    cols, i = [], 0
    for seg in segs:
        n = seg.y.size
        x, v = x_all[i: i + n], v_all[i: i + n]
        i += n
        rows = [simulate_tf(1.0 / m, c / m, k / m, _feature(f, x, v, seg.u, lin.gain_N_per_V, seg.fs), seg.fs,
                            intersample) for f in _REMAINING_FEATURES]
        cols.append(np.column_stack(rows))
    X = np.vstack(cols)
    # the slow components, per record (zero on the others' samples)
    slow, i = np.zeros((X.shape[0], len(_SLOW_FEATURES) * len(segs))), 0
    for j, seg in enumerate(segs):
        n = seg.y.size
        for k, name in enumerate(_SLOW_FEATURES):
            slow[i: i + n, j * len(_SLOW_FEATURES) + k] = _slow(name, n)
        i += n
    return np.hstack([X, slow])


def _names(n_records: int) -> list[str]:
    return list(_REMAINING_FEATURES) + [f"slow: {s}" for _ in range(n_records) for s in _SLOW_FEATURES]


def _region(values: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """The fifth of ``values`` (by quantiles) where the structured residual ``s`` is largest (rms)."""
    edges = np.quantile(values, np.linspace(0, 1, 6))
    best, where = -1.0, (float(edges[0]), float(edges[-1]))
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (values >= lo) & (values <= hi)
        if sel.any():
            r = float(np.sqrt(np.mean(s[sel] ** 2)))
            if r > best:
                best, where = r, (float(lo), float(hi))
    return where


def remaining(model: StageModel, segs: list[Segment], yhat: list[np.ndarray], ev: Evidence,
              intersample: str, localise=None, generic: bool = False) -> dict:
    """Does the held-out residual of ``model`` still carry structure beyond the noise model, and where?

    The residual is regressed, on the held-out blocks and through the noise model (an AR model of the
    training residual less what the same shapes explain there, so that a missing slow effect cannot hide in
    it), on the model's response to force shapes of x and v (the force-term library, x, v, x^3, sign(v)), of
    the input, its rate and the input times x and x^2, and of forces with memory (Bouc-Wen paths of the
    measured position), and on slow components of each record (a ramp, settlings). It is structured when that
    regression is significant (F-test, p < REMAINING_LEVEL) and worth a size that matters (MIN_FIT_GAIN
    points of held-out fit). Where: the band of the structured part's spectrum, the fifths of position
    and velocity where it is largest, and the force shape that carries most of it. ``localise(model, X)``: the
    responses as the judge of the residual sees them (tiles for an integrating plant; None: whole records).
    ``generic``: the records are in their own units (the statement's positions are not converted to mm)."""
    from scipy import signal, stats

    parts_t, parts_h = _Parts(segs, held_out=False), _Parts(segs, held_out=True)
    e = [s.y - yh for s, yh in zip(segs, yhat)]
    X = _force_responses(model, segs, ev.x, ev.v, intersample)
    if localise is not None:
        X = localise(model, X)
    held = np.concatenate([s.held_out for s in segs])
    # the noise model from the training residual less what these families explain there: a missing slow effect
    # (a drift, a force with memory) fitted into the noise model's low-frequency power would hide itself
    et = parts_t.take(e)
    Xt = X[~held]
    st = np.sqrt(np.mean(Xt**2, axis=0))
    ok = st > 0
    if ok.any() and np.all(np.isfinite(Xt[:, ok])):
        bt, *_ = np.linalg.lstsq(Xt[:, ok] / st[ok], et, rcond=None)
        et = et - (Xt[:, ok] / st[ok]) @ bt
    noise = NoiseModel.fit(et, parts_t.slices)
    Xh, eh = X[held], parts_h.take(e)
    yh_meas = parts_h.take([s.y for s in segs])
    scale = np.sqrt(np.mean(Xh**2, axis=0))
    use = (scale > 0) & np.all(np.isfinite(Xh), axis=0)
    Xh = Xh[:, use] / scale[use]
    names = [f for f, u_ in zip(_names(len(segs)), use) if u_]
    we = noise.innovations(eh, parts_h.slices)
    WX = np.column_stack([noise.innovations(Xh[:, j], parts_h.slices) for j in range(Xh.shape[1])])
    beta, *_ = np.linalg.lstsq(WX, we, rcond=None)
    rss0, rss1 = float(we @ we), float(np.sum((we - WX @ beta) ** 2))
    q, n = WX.shape[1], we.size
    F = ((rss0 - rss1) / q) / max(rss1 / max(n - q, 1), 1e-300)
    p = float(stats.f.sf(F, q, max(n - q, 1))) if math.isfinite(F) else 0.0
    struct = Xh @ beta
    # its size in points of held-out fit: the share of the innovations it explains, of the fit still missing
    missing = 100.0 - fit_percent(yh_meas, yh_meas - eh)
    gain = max(missing, 0.0) * (1.0 - math.sqrt(max(rss1, 0.0) / max(rss0, 1e-300)))
    structured = bool(p < REMAINING_LEVEL and gain > MIN_FIT_GAIN)
    out = {"structured": structured, "p_value": p, "fit_gain_points": float(gain), "test":
           f"F-test of the held-out residual on {q} shapes (forces of x and v, the input times powers of x, forces "
           f"with memory, slow components) through the noise model (AR({noise.order}) of the training residual less "
           "what they explain there)"}
    if not structured:
        out["statement"] = unstructured_statement(p, gain)
        return out
    f, P = signal.welch(struct, segs[0].fs, nperseg=min(_welch_size(struct.size), struct.size))
    band = f[P >= 0.1 * P.max()]
    contrib = np.abs(beta) * np.sqrt(np.mean(Xh**2, axis=0))
    dominant = names[int(np.argmax(contrib))]
    xr, vr = _region(ev.x[held], struct), _region(np.abs(ev.v[held]), struct)
    out.update(band_Hz=[float(band.min()), float(band.max())], position_region=list(xr),
               speed_region=list(vr), dominant_shape=dominant)
    out["statement"] = (f"structure remains that nothing named explains: the held-out residual follows shapes the "
                        f"diagnosis knows (forces of x and v, the input times x, memory, slow components) beyond the "
                        f"noise model (p = {p:.3g}; worth {gain:.3g} points of fit), mostly like "
                        f"{dominant}, in {band.min():.3g}-{band.max():.3g} Hz, largest "
                        f"{region_text(xr, vr, generic)}")
    return out


def unstructured_statement(p: float, gain: float) -> str:
    """What remains when it is not structure that counts: no more than chance (p at or above REMAINING_LEVEL),
    or significant but worth less than MIN_FIT_GAIN points of fit; the words follow the p-value (a p of 1e-75
    is not "nothing")."""
    shapes = "force shapes of x, v and the input, forces with memory and slow components"
    if p < REMAINING_LEVEL:
        return (f"a small structure remains beyond the noise model (p = {p:.3g} < {REMAINING_LEVEL:g}): what {shapes} "
                f"explain of the held-out residual is worth {gain:.3g} points of fit, under the {MIN_FIT_GAIN:g} that "
                "count, so no effect is missing that would change the fit")
    return (f"nothing missing that these records can show: what {shapes} could still explain of the held-out "
            f"residual beyond the noise model is no more than chance (p = {p:.3g} ≥ {REMAINING_LEVEL:g}; {gain:.3g} "
            "points of fit)")


def _interval(lo: float, hi: float) -> tuple[str, str]:
    """lo and hi with the decimals that give their difference two significant digits (very small or large
    numbers: the significant digits that tell them apart)."""
    decimals = 1 - math.floor(math.log10(hi - lo))
    if 0 <= decimals <= 6 and max(abs(lo), abs(hi)) < 1e6:
        return f"{lo:.{decimals}f}", f"{hi:.{decimals}f}"
    for d in range(3, 10):
        a, b = f"{lo:.{d}g}", f"{hi:.{d}g}"
        if a != b:
            break
    return a, b


def region_text(xr: tuple[float, float], vr: tuple[float, float], generic: bool) -> str:
    """Where the structure is largest, as a reader takes it: positions in mm and speeds in mm/s (the record's
    own units if generic) with the digits that tell the fifth's ends apart, a fifth of a single value (the stage
    parked there) as that value, and a fifth of zero speed as at rest."""
    k, xu, vu = (1.0, "", "") if generic else (1e3, " mm", " mm/s")
    units = " (the record's units)" if generic else ""
    x0, x1 = xr[0] * k, xr[1] * k
    if x0 == x1:
        where_x = f"at x = {x0:.6g}{xu}"
    else:
        a, b = _interval(x0, x1)
        where_x = f"for x in [{a}, {b}]{xu}"
    v0, v1 = vr[0] * k, vr[1] * k
    if v1 == 0.0:
        where_v = "at rest (v = 0)"
    elif v0 == v1:
        where_v = f"at |v| = {v0:.6g}{vu}"
    else:
        a, b = _interval(v0, v1)
        where_v = f"|v| in [{a}, {b}]{vu}"
    return f"{where_x} and {where_v}{units}"
