"""Disturbances: what is in a measured position that the input does not explain and that belongs to the
measurement, not to the stage (CONTRACT revision 4). ``sensor_drift``: a slow drift of the measured
position (thermal, the encoder's scale or mount), d(t) = rate t + A (1 - exp(-t / tau)), per record.

The drift is fitted per record on the training blocks of the current model's residual (rate and A by least
squares for each tau of a grid, tau then refined), judged by the diagnosis's criterion (the BIC on the
training blocks and the log-likelihood on the held-out ones through the noise model, the drift's size at the
record's end beyond SIGNIFICANCE standard deviations, MIN_FIT_GAIN points of held-out fit), and then
subtracted from the records the plant's effects are searched on. It is not stored in the model file: another
record drifts otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from nanocal.analysis.diagnose.criterion import MIN_BIC_GAIN, MIN_FIT_GAIN, MIN_HELD_OUT_GAIN, SIGNIFICANCE
from nanocal.analysis.diagnose.data import Segment, _Parts
from nanocal.analysis.diagnose.noise import NoiseModel, sandwich_covariance
from nanocal.analysis.metrics import fit_percent

__all__ = ["Drift", "fit_drift", "drift_shape", "KIND", "PARAMS"]

KIND = "sensor_drift"
PARAMS = ("rate_m_per_s", "settling_amplitude_m", "settling_time_constant_s")
#: the settling time constants tried, as fractions of the record's length (then refined): slower than a
#: few seconds, so that the stage's own dynamics (its modes, its decay) are not taken for a drift
TAU_FRACTIONS = np.geomspace(0.02, 20.0, 25)
MIN_TAU_S = 1.0


def drift_shape(t: np.ndarray, rate: float, amplitude: float, tau: float) -> np.ndarray:
    """d(t) = rate t + A (1 - exp(-t / tau)) [m]."""
    return rate * t + amplitude * -np.expm1(-t / tau)


@dataclass
class Drift:
    """The drift of each record: its parameters (PARAMS), its values at the samples, and how it was judged."""

    params: list[dict]
    values: list[np.ndarray]
    uncertainty: list[dict]
    judged: dict

    def corrected(self, segs: list[Segment]) -> list[Segment]:
        """The records with the drift taken out of their measured position."""
        return [dataclasses.replace(s, y=s.y - d) for s, d in zip(segs, self.values)]

    def entry(self, names: list[str], unit: str = "m") -> dict:
        """The disturbance as the diagnosis's JSON gives it (CONTRACT revision 4: disturbances)."""
        rate = [p["rate_m_per_s"] for p in self.params]
        ends = [float(d[-1]) for d in self.values]
        per = "; ".join(f"{n}: {r:+.3g} {unit}/s and {p['settling_amplitude_m']:+.3g} {unit} settling with "
                        f"{p['settling_time_constant_s']:.3g} s" for n, r, p in zip(names, rate, self.params))
        return {"kind": KIND, "records": names, "params": self.params[0] if len(self.params) == 1 else
                {k: [p[k] for p in self.params] for k in PARAMS},
                "uncertainty": self.uncertainty[0] if len(self.uncertainty) == 1 else self.uncertainty,
                "statement": (f"the measured position drifts slowly, by {max(ends, key=abs):+.3g} {unit} over the record, "
                              f"which the input does not explain (a thermal drift of the sensor or its mount, not the "
                              f"stage: not stored in the model): {per}"),
                "criterion": self.judged}


def _one(t: np.ndarray, e: np.ndarray, train: np.ndarray, step: np.ndarray | None = None) -> tuple[float, float, float]:
    """(rate, A, tau) of one record's residual e on its training samples (fitted together with the plant's
    response to a constant force, ``step``, which is not part of the drift)."""
    from scipy.optimize import minimize_scalar

    T = float(t[-1]) if t.size else 1.0
    sc = float(np.sqrt(np.mean(step**2))) if step is not None else 0.0

    def solve(tau):
        cols = [t, -np.expm1(-t / tau)] + ([step / sc] if sc > 0 else [])
        B = np.column_stack(cols)[train]
        coef, *_ = np.linalg.lstsq(B, e[train], rcond=None)
        r = e[train] - B @ coef
        return float(r @ r), float(coef[0]), float(coef[1])

    taus = [max(MIN_TAU_S, f * T) for f in TAU_FRACTIONS]
    best = min(taus, key=lambda tau: solve(tau)[0])
    lo, hi = math.log(max(MIN_TAU_S, best / 2.5)), math.log(best * 2.5)
    got = minimize_scalar(lambda lt: solve(math.exp(lt))[0], bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-3})
    tau = math.exp(float(got.x)) if got.success else best
    _, rate, amp = solve(tau)
    return rate, amp, tau


def fit_drift(segs: list[Segment], yhat: list[np.ndarray], noise: NoiseModel | None = None,
              step: list[np.ndarray] | None = None) -> Drift | None:
    """The drift of every record in the residual y - yhat (the current model's), judged against no drift and,
    with ``step`` (each record's response to a constant force), against the plant's constant force: a drift must
    be better than that by the BIC's margin; None when it does not pass the criterion (module docstring)."""
    train, held = _Parts(segs, held_out=False), _Parts(segs, held_out=True)
    e = [s.y - yh for s, yh in zip(segs, yhat)]
    ts = [np.arange(s.y.size) / s.fs for s in segs]
    params, values, cols = [], [], []
    for j, (s, t, ei) in enumerate(zip(segs, ts, e)):
        if not np.all(np.isfinite(ei)):
            return None
        rate, amp, tau = _one(t, ei, s.train, None if step is None else step[j])
        params.append({"rate_m_per_s": rate, "settling_amplitude_m": amp, "settling_time_constant_s": tau})
        d = drift_shape(t, rate, amp, tau)
        values.append(d)
        # the drift's derivatives by its three parameters (tau by its logarithm), for its covariance
        ex = np.exp(-t / tau)
        cols.append(np.column_stack([t, 1.0 - ex, -amp * ex * t / tau]))
    e_tr0, e_h0 = train.take(e), held.take(e)
    e_tr1 = train.take([ei - d for ei, d in zip(e, values)])
    e_h1 = held.take([ei - d for ei, d in zip(e, values)])
    noise = noise or NoiseModel.fit(e_tr1, train.slices)
    lr1, n_w = noise.log_rss(e_tr1, train.slices)
    lr0, _ = noise.log_rss(e_tr0, train.slices)
    n_par = 3 * len(segs)
    delta_bic = n_w * (lr1 - lr0) + n_par * math.log(max(n_w, 2))
    lh1, n_h = noise.log_rss(e_h1, held.slices)
    lh0, _ = noise.log_rss(e_h0, held.slices)
    held_gain = 0.5 * n_h * (lh0 - lh1)
    y_held = held.take([s.y for s in segs])
    fit_gain = fit_percent(y_held, y_held - e_h1) - fit_percent(y_held, y_held - e_h0)
    # the size that must stand out of the noise: each record's drift at its end, by the sandwich covariance
    J = np.zeros((train.n, n_par))
    pos = 0
    for j, (s, c) in enumerate(zip(segs, cols)):
        rows = c[s.train]
        J[pos: pos + rows.shape[0], 3 * j: 3 * j + 3] = rows
        pos += rows.shape[0]
    unc, sig = [], []
    scale = np.sqrt(np.mean(J**2, axis=0))
    scale[scale == 0] = 1.0
    try:  # (on columns of unit size: a time constant's column is 10^-7 of a rate's)
        cov = sandwich_covariance(J / scale, e_tr1, noise, train.slices) / np.outer(scale, scale)
    except (np.linalg.LinAlgError, ValueError):
        return None
    for j, (s, t, p) in enumerate(zip(segs, ts, params)):
        C = cov[3 * j: 3 * j + 3, 3 * j: 3 * j + 3]
        tau = p["settling_time_constant_s"]
        g = cols[j][-1]  # the drift at the record's end, by its parameters
        end = float(values[j][-1])
        sd = math.sqrt(max(float(g @ C @ g), 0.0))
        sig.append(abs(end) / sd if sd > 0 else 0.0)
        unc.append({"rate_m_per_s": math.sqrt(max(C[0, 0], 0.0)), "settling_amplitude_m": math.sqrt(max(C[1, 1], 0.0)),
                    "settling_time_constant_s": tau * math.sqrt(max(C[2, 2], 0.0))})
    vs_force = None
    if step is not None:
        # against the plant's constant force: the drift with a constant force beside it (each by least squares)
        # against the constant force alone, so that a force the plant lacks is not taken for a drift
        def with_step(res):
            out = []
            for s, ei, r in zip(segs, res, step):
                rr = r[s.train]
                a = float(rr @ ei[s.train]) / float(rr @ rr) if float(rr @ rr) > 0 else 0.0
                out.append(ei - a * r)
            return train.take(out)
        lrf, _ = noise.log_rss(with_step(e), train.slices)
        lrb, _ = noise.log_rss(with_step([ei - d for ei, d in zip(e, values)]), train.slices)
        vs_force = n_w * (lrb - lrf) + n_par * math.log(max(n_w, 2))
    judged = {"delta_bic": float(delta_bic), "held_out_log_likelihood_gain": float(held_gain),
              "fit_gain_points": float(fit_gain), "significance_sigma": float(max(sig)),
              "significance_of": "the drift at the record's end"}
    if vs_force is not None:
        judged["delta_bic_against_a_constant_force"] = float(vs_force)
    passes = (delta_bic < -MIN_BIC_GAIN and held_gain > MIN_HELD_OUT_GAIN and fit_gain > MIN_FIT_GAIN
              and max(sig) > SIGNIFICANCE and (vs_force is None or vs_force < -MIN_BIC_GAIN))
    judged["passes"] = bool(passes)
    return Drift(params, values, unc, judged) if passes else None
