"""The bench against the identification tools a user would pick instead of nanocal (issue 17).

Optional peers, installed with ``pip install '.[peers]'``; nothing else of nanocal imports them:

- identify_accuracy_nfoursid: nfoursid's N4SID (order 2, 10 block rows as its example) on the
  same simulated rig record as ``nanocal.identify``; its discrete model is converted to
  b0/(s^2 + a1 s + a0) by the inverse of the ZOH discretisation.
- identify_accuracy_sysidentpy_arx: SysIdentPy's FROLS with every regressor of a 2-lag ARX
  (y[k-1], y[k-2], u[k-1], u[k-2], a constant) and least squares, converted the same way.
- diagnose_duffing_sysidentpy_narx: nanocal's identify + diagnose on a generic Duffing record
  made by nanocal's simulator (610.35 Hz, first-order hold) against SysIdentPy's degree-3 NARX
  with the settings of its Silverbox tutorial (14 lags, err_tol 0.9999, 80 terms); and
  diagnose_duffing_sysidentpy_narx_silverbox, the same on the real Silverbox record.

Each case reports ``ratio`` (peer_s / nanocal_s, as the other cases) and ``accuracy_ratio`` (the
peer's error / nanocal's error: the worst relative coefficient error, or the RMS simulation
error on held-out samples). Defects of a peer are worked around here only, and said in the
case's ``adapter`` entry.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import time
from pathlib import Path
from typing import Any

__all__ = ["PEERS_EXTRA", "NARX_TUTORIAL", "NFOURSID_BLOCK_ROWS", "SILVERBOX_RATE_HZ", "d2c_second_order",
           "NFOURSID_ADAPTER", "nfoursid_fit", "arx_fit", "narx_fit", "narx_simulate", "eq_6_4_model",
           "identify_records", "identify_accuracy_case", "duffing_truth", "duffing_record", "silverbox_path",
           "silverbox_record", "TEST_FRACTION", "diagnose_duffing_case", "peer_cases"]

PEERS_EXTRA = "install .[peers]"
#: SysIdentPy's Silverbox tutorial, its degree-3 model
NARX_TUTORIAL = {"xlag": 14, "ylag": 14, "degree": 3, "err_tol": 0.9999, "n_terms": 80}
NFOURSID_BLOCK_ROWS = 10  # nfoursid's example notebook
SILVERBOX_RATE_HZ = 1e7 / 2**14


def _missing(*modules: str) -> str | None:
    """Why a case is skipped ("install .[peers] (nfoursid is not installed)"), or None."""
    absent = [m for m in modules if importlib.util.find_spec(m) is None]
    return f"{PEERS_EXTRA} ({', '.join(absent)} {'is' if len(absent) == 1 else 'are'} not installed)" if absent else None


def _skipped(name: str, description: str, peer: str, reason: str) -> dict:
    return {"name": name, "description": description, "nanocal": None, "nanocal_s": None, "peer": peer,
            "peer_s": None, "ratio": None, "accuracy_ratio": None, "max_abs_difference": None, "met": None,
            "skipped": reason}


def _clock(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


# ---- discrete -> continuous ------------------------------------------------------------------


def d2c_second_order(A, B, C, D, Ts: float):
    """(b0, a1, a0) of the continuous system whose ZOH discretisation is (A, B, C, D): the matrix
    logarithm of A over Ts, and B through the inverse of the ZOH integral. The model
    b0/(s^2 + a1 s + a0) has no feedthrough, so a fitted D (tiny) is left out, and b0 is the
    numerator's constant term (a fitted model also has a tiny s term, left out likewise)."""
    import numpy as np
    import scipy.linalg as sl
    from scipy import signal

    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    Ac = sl.logm(A)
    if np.max(np.abs(np.imag(Ac))) > 1e-9 * max(1.0, np.max(np.abs(Ac))):
        raise ArithmeticError("the discrete model has a pole on the negative real axis: no continuous equivalent")
    Ac = np.real(Ac) / Ts
    Bc = Ac @ np.linalg.solve(A - np.eye(A.shape[0]), B)
    C = np.atleast_2d(C)
    num, den = signal.ss2tf(Ac, Bc, C, np.zeros((C.shape[0], Bc.shape[1])))  # no feedthrough: the model has none
    return np.array([np.ravel(num)[-1] / den[0], den[1] / den[0], den[2] / den[0]])


def _simulate_discrete(A, B, C, D, u, Ts: float):
    import numpy as np
    from scipy import signal

    A = np.atleast_2d(A)
    _, y, _ = signal.dlsim((A, np.asarray(B).reshape(A.shape[0], -1), np.atleast_2d(C), np.atleast_2d(D), Ts), u)
    return np.ravel(y)


# ---- the peers ---------------------------------------------------------------------------------


@contextlib.contextmanager
def _nfoursid_thin_svd():
    """nfoursid 1.0's Utils.eigenvalue_decomposition takes the full SVD of a (rows x N) matrix, which
    allocates an N x N factor (65 GB at 90 000 samples); the thin SVD gives the same leading
    singular triplets, which are all it uses."""
    import numpy as np
    from nfoursid import utils

    original = utils.Utils.__dict__["eigenvalue_decomposition"]

    def thin(matrix):
        u, s, vh = np.linalg.svd(matrix, full_matrices=False)
        return utils.Decomposition(u, np.diag(s), vh)

    utils.Utils.eigenvalue_decomposition = staticmethod(thin)
    try:
        yield
    finally:
        utils.Utils.eigenvalue_decomposition = original


NFOURSID_ADAPTER = ("thin SVD in nfoursid.utils.Utils.eigenvalue_decomposition (as shipped, its full SVD "
                    "allocates an N x N matrix and runs out of memory on long records)")


def nfoursid_fit(u, y, Ts: float, order: int = 2, block_rows: int = NFOURSID_BLOCK_ROWS):
    """nfoursid's N4SID on (u, y): the discrete (A, B, C, D) of the given order."""
    import pandas as pd
    from nfoursid.nfoursid import NFourSID

    with _nfoursid_thin_svd():
        n4 = NFourSID(pd.DataFrame({"u": u, "y": y}), output_columns=["y"], input_columns=["u"],
                      num_block_rows=block_rows)
        n4.subspace_identification()
        ss, _ = n4.system_identification(rank=order)
    return ss.a, ss.b, ss.c, ss.d


def arx_fit(u, y, Ts: float):
    """SysIdentPy's 2-lag ARX (FROLS with every regressor, least squares) as a discrete (A, B, C, D)."""
    import numpy as np
    from sysidentpy.basis_function import Polynomial
    from sysidentpy.model_structure_selection import FROLS
    from sysidentpy.parameter_estimation import LeastSquares

    m = FROLS(order_selection=False, n_terms=5, ylag=2, xlag=2, basis_function=Polynomial(degree=1),
              estimator=LeastSquares())
    m.fit(X=np.asarray(u, dtype=float)[:, None], y=np.asarray(y, dtype=float)[:, None])
    coef = {int(code): float(th) for code, th in zip(np.ravel(m.final_model[:, 0]), np.ravel(m.theta))}
    a1, a2 = coef.get(1001, 0.0), coef.get(1002, 0.0)  # y[k] = a1 y[k-1] + a2 y[k-2] + b1 u[k-1] + b2 u[k-2]
    b1, b2 = coef.get(2001, 0.0), coef.get(2002, 0.0)
    # (b1 z + b2) / (z^2 - a1 z - a2) in observable canonical form
    A = np.array([[a1, 1.0], [a2, 0.0]])
    B = np.array([[b1], [b2]])
    C = np.array([[1.0, 0.0]])
    return A, B, C, np.zeros((1, 1))


def narx_fit(u, y):
    """SysIdentPy's polynomial NARX with the settings of its Silverbox tutorial (degree 3)."""
    import numpy as np
    from sysidentpy.basis_function import Polynomial
    from sysidentpy.model_structure_selection import FROLS
    from sysidentpy.parameter_estimation import LeastSquares

    s = NARX_TUTORIAL
    m = FROLS(xlag=s["xlag"], ylag=s["ylag"], basis_function=Polynomial(degree=s["degree"]), estimator=LeastSquares(),
              err_tol=s["err_tol"], n_terms=s["n_terms"], order_selection=False)
    m.fit(X=np.asarray(u, dtype=float)[:, None], y=np.asarray(y, dtype=float)[:, None])
    return m


def narx_simulate(m, u, y):
    """The NARX's free-run simulation over the whole input, started from the first measured outputs."""
    import numpy as np

    yhat = m.predict(X=np.asarray(u, dtype=float)[:, None], y=np.asarray(y, dtype=float)[: m.max_lag, None])
    return np.ravel(yhat)[: len(u)]


# ---- identification accuracy -----------------------------------------------------------------


def eq_6_4_model():
    """The thesis rig with chapter 6's identified mass and damping (eq. 6.4: m = 2.4746 kg,
    c = 75.35 N s/m), linear spring: a1 = 30.45 1/s, a0 = 52 315 1/s^2, b0 = 14.20 m/(V s^2)."""
    from nanocal.model import default_model

    return default_model().replace(spring="linear").with_linear(mass_kg=2.4746, damping_Ns_per_m=75.35)


def identify_records(n_samples: int, seed: int = 1):
    """A working PRBS record and a validation one (half as long, another seed) on the simulated rig,
    with its instruments: DAC, amplifier noise, 5 nm encoder."""
    import numpy as np

    from nanocal.records import record_from_arrays
    from nanocal.signals import prbs
    from nanocal.sim.plant import simulate_open_loop

    model = eq_6_4_model()
    fs = model.rig.sample_rate_Hz

    def one(n, s):
        period = (2**12 - 1) * 2
        u = prbs(12, 0.002, 0.05, fs, periods=max(1, math.ceil(n / period)), seed=s).signal[:n]
        sim = simulate_open_loop(model, np.ascontiguousarray(u), seed=s)
        return record_from_arrays(sim.to_columns(), kind="open", source=f"PRBS, seed {s}")

    lin = model.linear
    truth = np.array([lin.gain_N_per_V / lin.mass_kg, lin.damping_Ns_per_m / lin.mass_kg,
                      lin.stiffness_N_per_m / lin.mass_kg])
    return model, one(n_samples, seed), one(max(2000, n_samples // 2), seed + 1), truth


def _worst(coef, truth) -> float:
    import numpy as np

    return float(np.max(np.abs(np.asarray(coef) / truth - 1.0)))


def identify_accuracy_case(peer: str, n_samples: int) -> dict:
    """nanocal.identify against nfoursid ("nfoursid") or SysIdentPy's ARX ("sysidentpy_arx") on one record."""
    import numpy as np

    from nanocal.analysis.identify import fit_percent, identify

    name = f"identify_accuracy_{peer}"
    label = {"nfoursid": "nfoursid N4SID, order 2", "sysidentpy_arx": "SysIdentPy ARX, 2 lags"}[peer]
    description = (f"continuous b0, a1, a0 from a {n_samples}-sample PRBS record of the eq. 6.4 stage on the "
                   "simulated rig (amplifier noise, DAC, 5 nm encoder); validation on another record")
    reason = _missing("nfoursid" if peer == "nfoursid" else "sysidentpy")
    if reason:
        return _skipped(name, description, label, reason)
    model, work, val, truth = identify_records(n_samples)
    Ts = model.rig.sample_time_s
    fit_peer = nfoursid_fit if peer == "nfoursid" else (lambda u, y, T: arx_fit(u, y, T))
    # warm-ups: numba's cache, the peers' imports
    identify(identify_records(3000)[1], model)
    fit_peer(work.voltage_V[:3000], work.position_m[:3000], Ts)
    t_n, res = _clock(lambda: identify(work, model))  # the fits alone are timed
    t_p, abcd = _clock(lambda: fit_peer(work.voltage_V, work.position_m, Ts))
    val_nanocal = identify(work, model, validation=val).validation_fit_percent
    ours = np.array([res.fit.b0, res.fit.a1, res.fit.a0])
    theirs = d2c_second_order(*abcd, Ts)
    err_n, err_p = _worst(ours, truth), _worst(theirs, truth)
    val_peer = fit_percent(val.position_m, _simulate_discrete(*abcd, val.voltage_V, Ts))
    ratio = t_p / t_n if t_n > 0 else None
    accuracy_ratio = err_p / err_n if err_n > 0 else None
    out = {
        "name": name,
        "description": description,
        "nanocal": "nanocal.identify (output error, continuous b0/(s^2 + a1 s + a0))",
        "nanocal_s": t_n,
        "peer": label,
        "peer_detail": ("nfoursid.NFourSID(num_block_rows=10).system_identification(rank=2), ZOH d2c"
                        if peer == "nfoursid" else
                        "sysidentpy FROLS(ylag=2, xlag=2, Polynomial(degree=1), n_terms=5, LeastSquares()), ZOH d2c"),
        "peer_s": t_p,
        "ratio": ratio,
        "accuracy_ratio": accuracy_ratio,
        "max_abs_difference": None,
        "coefficients": {"names": ["b0", "a1", "a0"], "truth": truth.tolist(), "nanocal": ours.tolist(),
                         "peer": theirs.tolist()},
        "worst_coefficient_error": {"nanocal": err_n, "peer": err_p},
        "validation_fit_percent": {"nanocal": val_nanocal, "peer": val_peer},
        "samples": int(work.n_samples),
        "goal": "nanocal's worst coefficient error at most a third of the peer's, in no more time",
        "met": bool(accuracy_ratio is not None and accuracy_ratio >= 3.0 and ratio is not None and ratio >= 1.0),
    }
    if peer == "nfoursid":
        out["adapter"] = NFOURSID_ADAPTER
    return out


# ---- Duffing: diagnosis against NARX ---------------------------------------------------------


def duffing_truth():
    """A generic Duffing oscillator like the Silverbox at its 610.35 Hz, without the rig's instruments:
    x'' + 41.9 x' + 1.843e5 x + 7.28e5 x^3 = 1.938e5 u (nanocal's diagnosis of the Silverbox
    record, rounded; volts in and out)."""
    from nanocal.model import Effect, default_model

    m = default_model().replace(spring="linear").with_rig(sample_rate_Hz=SILVERBOX_RATE_HZ)
    # force constant 35.14 N/A with 1 A/V: mass = 35.14 / b0, and so on
    b0, a1, a0, a3 = 1.938e5, 41.9, 1.843e5, 7.28e5
    mass = m.linear.gain_N_per_V / b0
    m = m.with_linear(mass_kg=mass, damping_Ns_per_m=a1 * mass, stiffness_N_per_m=a0 * mass)
    return m.with_effects([Effect("cubic_stiffness", {"cubic_coefficient": a3 * mass})])


def duffing_record(n_samples: int, seed: int = 5):
    """The truth driven by a random-phase multisine (1-200 Hz, 0.1 V), first-order hold, 0.1 mV of
    white output noise: a generic record (volts in, volts out)."""
    import numpy as np

    from nanocal.records import record_from_arrays
    from nanocal.signals import multisine
    from nanocal.sim.plant import simulate_open_loop

    truth = duffing_truth()
    fs = truth.rig.sample_rate_Hz
    u = multisine(1.0, 200.0, n_samples / fs, 0.1, fs, seed=seed).signal[:n_samples]
    sim = simulate_open_loop(truth, np.ascontiguousarray(u), ideal=True, intersample="foh")
    y = sim.position_m + 1e-4 * np.random.default_rng(seed).standard_normal(u.size)
    return record_from_arrays({"time_s": sim.time_s, "voltage_V": sim.voltage_V, "position_m": y}, kind="open",
                              generic=True, source=f"simulated Duffing record ({n_samples} samples)")


def silverbox_path() -> Path | None:
    """The Silverbox record, shipped with nanocal (nanocal/resources/silverbox_schroeder80mV.csv.gz, also
    after a non-editable install; data/silverbox/ and tests/data/devset/silverbox/ link to it)."""
    p = Path(__file__).resolve().parents[1] / "resources" / "silverbox_schroeder80mV.csv.gz"
    return p if p.is_file() else None


def silverbox_record(n_samples: int | None = None):
    import pandas as pd

    from nanocal.records import record_from_arrays

    path = silverbox_path()
    df = pd.read_csv(path)
    if n_samples is not None:
        df = df.iloc[:n_samples]
    cols = {k: df[k].to_numpy(dtype=float) for k in ("time_s", "voltage_V", "position_m")}
    return record_from_arrays(cols, kind="open", generic=True, source=f"Silverbox {path.name}")


TEST_FRACTION = 0.2  # the Duffing cases score both models on the record's last fifth, which neither sees


def diagnose_duffing_case(which: str, n_samples: int | None, narx_train: int) -> dict:
    """nanocal's identify + diagnose against SysIdentPy's degree-3 NARX on a Duffing record:
    ``which`` "simulated" (nanocal's simulator) or "silverbox" (the real record).

    The record's last fifth is held out from both: nanocal identifies and diagnoses the first four
    fifths (the diagnosis holds out blocks of those for its own decisions), the NARX is trained on
    the first ``narx_train`` samples (as many as its memory allows). Both models are then simulated
    free-run over the whole input and scored by their RMS error on the last fifth."""
    import numpy as np

    from nanocal.analysis.diagnose import diagnose
    from nanocal.analysis.identify import identify
    from nanocal.model import default_model
    from nanocal.sim.plant import simulate_open_loop

    name = "diagnose_duffing_sysidentpy_narx" + ("_silverbox" if which == "silverbox" else "")
    what = ("the real Silverbox record (Schroeder multisine, 610.35 Hz)" if which == "silverbox"
            else "a generic Duffing record made by nanocal's simulator (610.35 Hz, first-order hold)")
    description = (f"RMS simulation error on the last fifth of {what}, which neither model saw: nanocal identify + "
                   "diagnose against a degree-3 NARX")
    peer = "SysIdentPy NARX, degree 3 (its Silverbox tutorial's settings)"
    reason = _missing("sysidentpy")
    if reason:
        return _skipped(name, description, peer, reason)
    if which == "silverbox" and silverbox_path() is None:
        return _skipped(name, description, peer, "the Silverbox record is not in nanocal/resources/ (an install without its package data)")
    rec = silverbox_record(n_samples) if which == "silverbox" else duffing_record(n_samples)
    n = rec.n_samples
    n_fit = int(round(n * (1 - TEST_FRACTION)))
    narx_train = min(narx_train, n_fit)
    fit_part = _head(rec, n_fit)
    start = default_model()

    def ours():
        lin = identify(fit_part, start, intersample="foh", generic=True)
        return diagnose([fit_part], lin.model, intersample="foh", generic=True)

    def theirs():
        return narx_fit(rec.voltage_V[:narx_train], rec.position_m[:narx_train])

    if which == "simulated":  # warm-up (numba's cache) on a short record; the NARX needs none
        short = duffing_record(3000)
        diagnose([short], identify(short, start, intersample="foh", generic=True).model, intersample="foh",
                 generic=True)
    t_n, dg = _clock(ours)
    t_p, narx = _clock(theirs)
    y = rec.position_m
    yhat_n = simulate_open_loop(dg.model, rec.voltage_V, ideal=True, intersample="foh").position_m
    with np.errstate(all="ignore"):
        yhat_p = narx_simulate(narx, rec.voltage_V, y)
    rms_n = float(np.sqrt(np.mean((y - yhat_n)[n_fit:] ** 2)))
    err_p = (y - yhat_p)[n_fit:]
    rms_p = float(np.sqrt(np.mean(err_p ** 2))) if np.all(np.isfinite(err_p)) else math.inf
    ratio = t_p / t_n if t_n > 0 else None
    accuracy_ratio = rms_p / rms_n if rms_n > 0 and math.isfinite(rms_p) else None
    return {
        "name": name,
        "description": description,
        "nanocal": "nanocal.identify + nanocal.diagnose (generic, first-order hold) on the first four fifths",
        "nanocal_s": t_n,
        "peer": peer,
        "peer_detail": (f"sysidentpy FROLS(xlag={NARX_TUTORIAL['xlag']}, ylag={NARX_TUTORIAL['ylag']}, "
                        f"Polynomial(degree={NARX_TUTORIAL['degree']}), err_tol={NARX_TUTORIAL['err_tol']}, "
                        f"n_terms={NARX_TUTORIAL['n_terms']}, LeastSquares()), trained on {narx_train} samples"),
        "peer_s": t_p,
        "ratio": ratio,
        "accuracy_ratio": accuracy_ratio,
        "max_abs_difference": None,
        "held_out_rms_error": {"nanocal": rms_n, "peer": rms_p if math.isfinite(rms_p) else None, "unit": "V"},
        "effects_found": [e.name for e in dg.effects],
        "narx_terms": int(len(narx.final_model)),
        "narx_training_samples": int(narx_train),
        "samples": int(n),
        "held_out_samples": int(n - n_fit),
        "goal": "nanocal's held-out RMS error below the NARX's, in less time",
        "met": bool(accuracy_ratio is not None and accuracy_ratio > 1.0 and ratio is not None and ratio > 1.0),
        **({} if math.isfinite(rms_p) else {"note": "the NARX's free-run simulation diverged on this record"}),
    }


def _head(rec, n: int):
    """The first n samples of a record, as a record of its own."""
    from nanocal.records import record_from_arrays

    cols = {k: rec.frame[k].to_numpy()[:n] for k in ("time_s", "voltage_V", "position_m")}
    return record_from_arrays(cols, kind="open", generic=rec.generic, source=f"{rec.source} (first {n} samples)")


def peer_cases(sizes: dict, progress=None) -> list[dict]:
    """The four cases above at the bench's sizes (``identify_peer_samples``, ``duffing_samples``,
    ``silverbox_samples``, ``narx_train_samples``, ``silverbox_narx_train_samples``)."""
    from nanocal.progress import notify

    steps: list[tuple[str, Any]] = [
        ("identify vs nfoursid", lambda: identify_accuracy_case("nfoursid", sizes["identify_peer_samples"])),
        ("identify vs SysIdentPy ARX", lambda: identify_accuracy_case("sysidentpy_arx", sizes["identify_peer_samples"])),
        ("diagnose vs NARX (simulated Duffing)",
         lambda: diagnose_duffing_case("simulated", sizes["duffing_samples"], sizes["narx_train_samples"])),
        ("diagnose vs NARX (Silverbox)",
         lambda: diagnose_duffing_case("silverbox", sizes["silverbox_samples"], sizes["silverbox_narx_train_samples"])),
    ]
    names = ("identify_accuracy_nfoursid", "identify_accuracy_sysidentpy_arx", "diagnose_duffing_sysidentpy_narx",
             "diagnose_duffing_sysidentpy_narx_silverbox")
    out = []
    for i, ((label, fn), name) in enumerate(zip(steps, names)):
        notify(progress, label, i / len(steps))
        try:
            out.append(fn())
        except Exception as exc:  # a peer (or nanocal) failing on a case is reported, not a crash of the bench
            case = _skipped(name, label, label.split(" vs ")[-1], f"failed: {type(exc).__name__}: {exc}")
            case["met"] = False
            out.append(case)
    return out
