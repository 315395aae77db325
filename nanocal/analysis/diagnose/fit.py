"""Fitting one candidate: what a fit is judged on (all training samples, or screening windows from
estimated states), the least-squares problem, refits and their uncertainty.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from nanocal.analysis.diagnose.candidates import Candidate
from nanocal.analysis.diagnose.data import (
    Segment, _Parts, _StartState, _plant_stiffness, runs_of, segments_from_records,
)
from nanocal.analysis.metrics import fit_percent
from nanocal.errors import InputError
from nanocal.model import StageModel

__all__ = ["ABANDON_NFEV", "CLEAR_SCREEN_MARGIN", "CandidateFit", "FROZEN_REFIT", "MAX_SUBSTEPS", "MAX_SUBSTEP_GROWTH",
           "MIN_SAMPLES", "N_REFINE", "N_WINDOWS", "PROJECTION_RCOND", "REFIT_FTOL", "SCREEN_NFEV", "SCREEN_SAMPLES",
           "start_objective",
           "STALL_RTOL", "STALL_TRIALS", "WINDOW_PRE", "model_fit_percent"]


MAX_SUBSTEP_GROWTH = 16  # a candidate needing this many times the substeps of a fit's start is not simulated
MAX_SUBSTEPS = 4096  # ... nor one that needs more RK4 substeps per sample than this


def model_fit_percent(model: StageModel, records, *, intersample: str = "zoh",
                      decided_with: StageModel | None = None) -> float:
    """Fit % (MATLAB compare) of the model on the records, all samples together: each record simulated
    with its measured voltage_V (ideal instruments), the model at the records' sample rate, from rest or,
    for a record that does not start at rest, from its estimated initial state (``_FullData``).

    ``decided_with``: the model that decides whether each record starts at rest (default ``model``);
    models compared on the same records pass the same one, so that each record is taken alike."""
    segs = segments_from_records(records if isinstance(records, (list, tuple)) else [records])
    y = np.concatenate([s.y for s in segs])
    m = model.with_rig(sample_rate_Hz=segs[0].fs)
    judge = m if decided_with is None else decided_with.with_rig(sample_rate_Hz=segs[0].fs)
    return fit_percent(y, np.concatenate(_FullData(segs, intersample, judge).simulate(m)))


class _FullData:
    """The training blocks of every record, each record simulated over its whole length: from rest, or
    (a record that does not start at rest, decided with ``model``) from its estimated initial state."""

    def __init__(self, segs: list[Segment], intersample: str, model: StageModel):
        self.segs = segs
        self.intersample = intersample
        self.starts = [_StartState(model, s, intersample) for s in segs]
        self.train = _Parts(segs, held_out=False)
        self.held = _Parts(segs, held_out=True)
        self.y_train = self.train.take([s.y for s in segs])
        self.y_held = self.held.take([s.y for s in segs])
        self.target = self.y_train
        self.n = self.train.n

    def simulate(self, model: StageModel, substeps: int | None = None) -> list[np.ndarray]:
        return [st.simulate(model, s, self.intersample, substeps)[0] for st, s in zip(self.starts, self.segs)]

    def initial_states(self, model: StageModel) -> list[dict]:
        """Each record's initial state for ``model`` ("rest" or "estimated", position, velocity, the test)."""
        from nanocal.sim.plant import compile_plant

        lag = compile_plant(model).current_is_state
        return [st.entry(st.simulate(model, s, self.intersample, None)[1] if st.start is not None else None, lag)
                for st, s in zip(self.starts, self.segs)]

    def residual(self, model: StageModel, substeps: int | None = None, *, keep: list | None = None) -> np.ndarray:
        """The training blocks' residual; ``keep`` (a _Bases): the records' trajectories are kept on it (its
        traj) for param_jacobian, when every record starts at rest and the plant is position-free."""
        from nanocal.sim.plant import compile_plant, kick_linearisable, measured_point, propagate

        plant = compile_plant(model) if keep is not None else None
        if plant is None or any(st.start is not None for st in self.starts) or not kick_linearisable(plant):
            return self.y_train - self.train.take(self.simulate(model, substeps))
        traj, ys = [], []
        for s in self.segs:
            states, force = propagate(plant, s.u, 1.0 / s.fs, intersample=self.intersample, substeps=substeps)
            traj.append((states, force))
            ys.append(measured_point(plant, states)[0])
        keep.traj = traj
        return self.y_train - self.train.take(ys)

    def param_jacobian(self, plant, dp: list, bases: list) -> np.ndarray | None:
        """The training residual's derivatives (a column per change of dp, sim.plant.param_kick_change) from the
        variational equation along the trajectories the evaluation that made ``bases`` kept (sim.plant.param_kicks):
        no simulation. None when it kept none."""
        from nanocal.sim.plant import param_kicks

        traj = getattr(bases, "traj", None)
        if traj is None:
            return None
        S = [param_kicks(plant, st, f, 1.0 / s.fs, dp, self.intersample) for (st, f), s in zip(traj, self.segs)]
        J = -self.train.take(S)  # r = y - x: dr = -dx
        return J if np.all(np.isfinite(J)) else None

    def localise(self, model: StageModel, X: np.ndarray) -> np.ndarray:
        """Responses (rows: the samples of all records) as this judge sees them: whole records, unchanged."""
        return X


SCREEN_SAMPLES = 8000  # samples of all records together that screening ranks the candidates on
N_WINDOWS = 8  # ... in this many windows spread over the training blocks
WINDOW_PRE = 20  # samples simulated before each window's first counted one (delays, the input's history)


class _WindowData:
    """Short windows spread over the training blocks of every record. Each window is simulated from a
    state taken from the data (position and velocity by a local fit, the modes at rest) a few samples
    before it. What that state gets wrong shows in the window as the model's response to an initial
    state error, which is projected out: the initial state is estimated by least squares, as MATLAB's
    compare does. That response is linearised along the window's own trajectory (the stage's by
    simulating perturbed starts, a nonlinear spring included; the extra modes' exactly, since they are
    linear and the stage does not feed back into them)."""

    projects = True  # its residual projects out each window's initial-state response (_Objective.frozen)

    def __init__(self, segs: list[Segment], intersample: str, windows: list[tuple[int, int, int]]):
        self.segs = segs
        self.intersample = intersample
        self.windows = windows  # (segment, first counted sample, length)
        self.target = np.concatenate([segs[i].y[a: a + w] for i, a, w in windows])
        self.n = self.target.size
        self.x0 = []
        for i, a, _ in windows:
            s = segs[i]
            b = a - WINDOW_PRE
            lo, hi = max(b - 5, 0), min(b + 6, s.y.size)
            t = (np.arange(lo, hi) - b) / s.fs
            c = np.polyfit(t, s.y[lo:hi], 2)
            self.x0.append((float(c[2]), float(c[1]), float(s.u[b - 1]) if b > 0 else 0.0))
        scale = float(np.std(self.target)) or 1.0
        self.dx = 1e-4 * scale  # perturbations of the start for the stage's linearised response

    @classmethod
    def spread(cls, segs: list[Segment], intersample: str) -> "_WindowData | None":
        """N_WINDOWS windows at evenly spaced places of the training blocks; None when the training part
        is so short that screening on all of it costs little more."""
        n_train = sum(s.n_train for s in segs)
        if n_train <= 2 * SCREEN_SAMPLES:
            return None
        w = SCREEN_SAMPLES // N_WINDOWS
        runs = [(i, a, b) for i, s in enumerate(segs) for a, b in runs_of(s.train) if b - a >= w + WINDOW_PRE + 6]
        if not runs:
            return None
        total = sum(b - a for _, a, b in runs)
        windows = []
        for j in range(N_WINDOWS):
            target = (j + 0.5) / N_WINDOWS * total
            for i, a, b in runs:
                if target < b - a:
                    start = int(min(max(a + target - w / 2, a + WINDOW_PRE + 6), b - w))
                    windows.append((i, start, w))
                    break
                target -= b - a
        return cls(segs, intersample, windows)

    def _mode_responses(self, plant, w: int) -> np.ndarray:
        """(w, 2 n_modes): each mode's displacement after a unit q or q' at the window's start."""
        from nanocal.sim.discretise import hold_ramp

        Ts = 1.0 / self.segs[0].fs
        cols = []
        for om, z, _ in plant.modes:
            F, _, _ = hold_ramp(np.array([[0.0, 1.0], [-om * om, -2.0 * z * om]]), np.zeros(2), Ts)  # the free response
            cols.append(_first_row_powers(F, w))
        return np.hstack(cols) if cols else np.zeros((w, 0))

    def residual(self, model: StageModel, substeps: int | None = None, *, bases: list | None = None,
                 keep: list | None = None) -> np.ndarray:
        """The windows' residuals with each window's initial-state response projected out.

        ``bases``: the projections of an earlier evaluation (``keep`` collects them), held fixed: only the
        model's own trajectory is simulated (one piece per window instead of three). A Jacobian taken so
        leaves out the derivative of the projection itself, a term proportional to the windows' fitted
        initial-state corrections (see ``_Objective.frozen``)."""
        from nanocal.sim.plant import compile_plant, kick_linearisable, measurement_row, propagate_many, velocity_kick

        plant = compile_plant(model)
        n = plant.n_state
        dv = self.dx * model.linear.characteristic_rate_rad_s
        # x and v (an error of the coil current's start acts as a velocity kick: the v column holds it); where
        # no force depends on the position, a start moved by dx moves the trajectory by dx: its column is 1,
        # and the velocity's column comes from the trajectory's variational equation (no second simulation)
        free_x = plant.position_free
        kick = bases is None and free_x and kick_linearisable(plant)
        perturb = [] if bases is not None or kick else ([(1, dv)] if free_x else [(0, self.dx), (1, dv)])
        if bases is None:  # the states with memory start unknown too (a hysteretic force, a coupled body)
            perturb += [(j, _memory_step(kind, self.dx, dv, model)) for j, kind in plant.memory_states]
        pieces = []
        for (i, a, w), (x0, v0, u0) in zip(self.windows, self.x0):
            s0 = np.zeros(n)
            s0[0], s0[1], s0[2] = x0, v0, plant.amplifier_gain_A_per_V * u0  # (x, v, i); modes at rest
            u = self.segs[i].u[a - WINDOW_PRE: a + w]
            pieces.append((u, s0))
            for j, d in perturb:
                sp = s0.copy()
                sp[j] += d
                pieces.append((u, sp))
        Ts = 1.0 / self.segs[0].fs
        states = propagate_many(plant, pieces, Ts, intersample=self.intersample, substeps=substeps, with_force=kick)
        traj = None
        if kick:
            kicks = [velocity_kick(plant, st, f, Ts)[WINDOW_PRE:] for st, f in states]
            traj, states = states, [st for st, _ in states]
        C = measurement_row(plant)
        modes = self._mode_responses(plant, max(w for _, _, w in self.windows)) if bases is None else None
        out, rs, phis = [], [], []
        k = 1 + len(perturb)
        batch = isinstance(bases, _Bases) and bases.batch is not None and all(U is not None for U in bases)
        for j, (i, a, w) in enumerate(self.windows):
            with np.errstate(invalid="ignore", over="ignore"):  # a candidate that diverged gives nan (below)
                ys = [st[WINDOW_PRE:] @ C for st in states[k * j: k * (j + 1)]]
            r = self.segs[i].y[a: a + w] - ys[0]
            if batch:
                rs.append(r)
                continue
            if bases is not None:
                U = bases[j]
                out.append(r - U @ (U.T @ r) if U is not None and np.all(np.isfinite(r)) else np.full(w, np.nan))
                continue
            cols = ([np.ones(w)] if free_x else []) + ([kicks[j]] if kick else []) + \
                [(yp - ys[0]) / d for yp, (_, d) in zip(ys[1:], perturb)]
            Phi = np.column_stack(cols + [modes[:w]]) if modes.shape[1] else np.column_stack(cols)
            rs.append(r)
            # a candidate that diverged: nan
            phis.append(Phi if np.all(np.isfinite(Phi)) and np.all(np.isfinite(r)) else None)
        if batch:
            return _project_held(rs, bases.batch)
        if bases is not None:
            return np.concatenate(out)
        out, got = _project_out(rs, phis)
        if keep is not None:
            keep.extend(got)
            if isinstance(keep, _Bases):
                keep.batch = got.batch
                keep.traj = traj  # the windows' trajectories (with the kick), for param_jacobian
        return np.concatenate(out)

    def param_jacobian(self, plant, dp: list, bases: list) -> np.ndarray | None:
        """The windows' residual's derivatives (rows as residual gives them, a column per change of dp: how a
        parameter changes the plant, sim.plant.param_kick_change) with the
        projections held at ``bases``, from the variational equation along the trajectories that the evaluation
        which made ``bases`` simulated (sim.plant.param_kicks): no simulation. None when it kept none."""
        from nanocal.sim.plant import param_kicks

        traj = getattr(bases, "traj", None)
        if traj is None or bases.batch is None or any(U is None for U in bases):
            return None
        Ts = 1.0 / self.segs[0].fs
        U = bases.batch
        R = np.zeros(U.shape[:2] + (len(dp),))
        for t, ((st, f), (_, _, w)) in enumerate(zip(traj, self.windows)):
            R[t, :w] = -param_kicks(plant, st, f, Ts, dp, self.intersample)[WINDOW_PRE:]  # r = y - x: dr = -dx
        if not np.all(np.isfinite(R)):
            return None
        R -= U @ (U.transpose(0, 2, 1) @ R)
        return np.concatenate([R[t, :w] for t, (_, _, w) in enumerate(self.windows)])


def _memory_step(kind: str, dx: float, dv: float, model: StageModel) -> float:
    """The perturbation of a state with memory for its linearised response at a window's start: a body's offset
    and rate as the stage's position and velocity, a hysteretic force as the stiffness's force over dx."""
    if kind == "hysteresis_N":
        return dx * max(_plant_stiffness(model), 1e-300)
    return dx if kind == "body_offset_m" else dv


def _first_row_powers(F: np.ndarray, w: int) -> np.ndarray:
    """(w, 2): the first row of F^k, k = 0..w-1, for a 2x2 F (a mode's free response): from F's eigenvalues,
    or step by step where they (nearly) coincide."""
    lam, V = np.linalg.eig(F)
    if abs(lam[0] - lam[1]) > 1e-6 * max(abs(lam[0]), 1e-300) and np.linalg.cond(V) < 1e8:
        Vi = np.linalg.inv(V)
        powers = lam[None, :] ** np.arange(w)[:, None]  # (w, 2)
        return np.real((powers * V[0][None, :]) @ Vi)
    out = np.empty((w, 2))
    row = np.array([1.0, 0.0])
    for k in range(w):
        out[k] = row
        row = row @ F
    return out


def _project_out(rs: list[np.ndarray], phis: list[np.ndarray | None]) -> tuple[list[np.ndarray], list]:
    """Each window's residual with the span of its initial-state responses (the columns of its Phi; None: the
    window diverged, its residual is nan) projected out, over the well-determined directions only
    (PROJECTION_RCOND); all windows at once, from the eigenvectors of their normalised columns' Gram matrices
    (the right singular vectors). Returns (the projected residuals, the windows' bases: _Bases)."""
    T = len(rs)
    ok = [ph is not None for ph in phis]
    if not any(ok):
        return [np.full(r.size, np.nan) for r in rs], _Bases([None] * T, np.zeros((T, 0, 0)))
    k = next(ph.shape[1] for ph in phis if ph is not None)
    w_max = max(r.size for r in rs)
    P = np.zeros((T, w_max, k))
    R = np.zeros((T, w_max))
    for t, (r, ph) in enumerate(zip(rs, phis)):
        if ph is not None:
            P[t, : r.size] = ph
            R[t, : r.size] = r
    Pt = P.transpose(0, 2, 1)
    G = Pt @ P  # (T, k, k): the columns' Gram matrices
    norms = np.sqrt(np.maximum(np.diagonal(G, axis1=1, axis2=2), 0.0))
    inv = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
    G *= inv[:, :, None] * inv[:, None, :]  # of the normalised columns
    lam, V = np.linalg.eigh(G)  # ascending; the singular values of the normalised Phi are their roots
    sv = np.sqrt(np.maximum(lam, 0.0))
    top = sv[:, -1:]
    keep = (sv > PROJECTION_RCOND * top) & (top > 0)
    # U = Phi_n V / sv over the kept directions (the others zero)
    Wt = (V * inv[:, :, None]) * np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)[:, None, :]
    U = P @ Wt
    R -= (U @ (U.transpose(0, 2, 1) @ R[:, :, None]))[:, :, 0]
    out = [R[t, : r.size].copy() if ok[t] else np.full(r.size, np.nan) for t, r in enumerate(rs)]
    return out, _Bases([U[t, : r.size] if ok[t] else None for t, r in enumerate(rs)], U)


def _project_held(rs: list[np.ndarray], U: np.ndarray) -> np.ndarray:
    """The windows' residuals concatenated, each with its held basis (the batch of _Bases) projected out; a
    window whose residual is not finite gives nan."""
    R = np.zeros(U.shape[:2])
    for t, r in enumerate(rs):
        R[t, : r.size] = r
    with np.errstate(invalid="ignore"):
        R -= (U @ (U.transpose(0, 2, 1) @ R[:, :, None]))[:, :, 0]
    out = [R[t, : r.size] if np.all(np.isfinite(r)) else np.full(r.size, np.nan) for t, r in enumerate(rs)]
    return np.concatenate(out)


class _Bases(list):
    """Each window's orthonormal basis of its initial-state response (None: it diverged), and all of them
    as one zero-padded array (windows, samples, directions), for projecting a residual with them held."""

    def __init__(self, per_window: list, batch: np.ndarray | None):
        super().__init__(per_window)
        self.batch = batch
        self.traj: list | None = None  # the windows' or records' (states, force) where the evaluation kept them


TILE_TIME_CONSTANTS = 4.0  # a tile of an integrating plant spans this many of its time constants m/c ...
MIN_TILE_S = 0.2  # ... and at least this long [s]


class _TiledData(_FullData):
    """An integrating plant (no spring) judged on tiles: the training and the held-out blocks of every
    record cut into pieces of a few time constants m/c, each simulated from the state the data give a few
    samples before it, with that state's error projected out (as _WindowData does). A simulation from rest
    of an integrator over a whole record wanders with every error of its forces (a missing constant force
    moves it quadratically in time), so that one missing effect hides what another one adds and the least
    squares have a basin for every way to wander; on tiles each error stays local. The search judges the
    candidates on the tiles; the fits it reports are those of the whole records (``whole``)."""

    def __init__(self, segs: list[Segment], intersample: str, model: StageModel):
        super().__init__(segs, intersample, model)
        self.whole = _FullData(segs, intersample, model)
        lin = model.linear
        tau = lin.mass_kg / lin.damping_Ns_per_m if lin.damping_Ns_per_m > 0 else 1.0
        fs = segs[0].fs
        length = max(int(round(TILE_TIME_CONSTANTS * tau * fs)), int(round(MIN_TILE_S * fs)))
        windows, train = [], []
        for i, seg in enumerate(segs):
            for is_train, mask in ((True, seg.train), (False, ~seg.train)):
                for a, b in runs_of(mask):
                    a = max(a, WINDOW_PRE + 6)
                    if b - a < 20:
                        continue
                    edges = np.linspace(a, b, max(1, int(round((b - a) / length))) + 1).astype(int)
                    got = [(i, int(e0), int(e1 - e0)) for e0, e1 in zip(edges[:-1], edges[1:])]
                    windows += got
                    train += got if is_train else []
        self.tiles = _WindowData(segs, intersample, windows)
        # screening ranks the candidates on the training tiles (all of them: a few windows cannot tell a
        # constant force from one that grows with the position over a drive's travel); the fits' residual is
        # theirs too (the held-out tiles are simulated only to judge a fit)
        self.screen = _WindowData(segs, intersample, train)
        self.screen.dx = self.tiles.dx
        in_train = set(train)
        held = [t for t in windows if t not in in_train]
        self.held_tiles = _WindowData(segs, intersample, held) if held else None
        if self.held_tiles is not None:
            self.held_tiles.dx = self.tiles.dx
            pos = np.cumsum([0] + [int(np.count_nonzero(seg.held_out)) for seg in segs])
            self._held_rows = np.concatenate([np.arange(pos[i] + int(np.count_nonzero(~segs[i].train[:a])),
                                                        pos[i] + int(np.count_nonzero(~segs[i].train[:a])) + w)
                                              for i, a, w in held])
        rows = []  # where each training tile's samples stand in the training residual vector
        pos = np.cumsum([0] + [seg.n_train for seg in segs])
        for i, a, w in train:
            before = int(np.count_nonzero(segs[i].train[:a]))
            rows.append(np.arange(pos[i] + before, pos[i] + before + w))
        self._train_rows = np.concatenate(rows) if rows else np.zeros(0, dtype=int)

    projects = True  # its residual projects out each tile's initial-state response (see _Objective.frozen)

    def residual(self, model: StageModel, substeps: int | None = None, *, bases: list | None = None,
                 keep: list | None = None) -> np.ndarray:
        """The training blocks' residual: the training tiles' (zero on the few samples no tile covers)."""
        out = np.zeros(self.n)
        out[self._train_rows] = self.screen.residual(model, substeps, bases=bases, keep=keep)
        return out

    def param_jacobian(self, plant, dp: list, bases: list) -> np.ndarray | None:
        """The training residual's derivatives from the training tiles' (_WindowData.param_jacobian)."""
        J = self.screen.param_jacobian(plant, dp, bases)
        if J is None:
            return None
        out = np.zeros((self.n, len(dp)))
        out[self._train_rows] = J
        return out

    def held_residual(self, model: StageModel) -> np.ndarray:
        """The held-out blocks' residual as the tiles give it (the held-out tiles alone simulated; zero on the
        few samples no tile covers, as in simulate)."""
        out = np.zeros(self.held.n)
        if self.held_tiles is not None:
            out[self._held_rows] = self.held_tiles.residual(model)
        return out

    def simulate(self, model: StageModel, substeps: int | None = None) -> list[np.ndarray]:
        """Each record's output as the tiles simulate it (the measured output where no tile lies: the first
        samples, which give the first tile its state)."""
        r = self.tiles.residual(model, substeps)
        out = [seg.y.astype(float).copy() for seg in self.segs]
        k = 0
        for i, a, w in self.tiles.windows:
            out[i][a: a + w] = self.segs[i].y[a: a + w] - r[k: k + w]
            k += w
        return out


    def localise(self, model: StageModel, X: np.ndarray) -> np.ndarray:
        """Responses over the whole records (rows: the samples of all records, from rest) as the tiles see
        them: in each tile with the linear stage's free response from the tile's start projected out, as the
        tiles' own residuals have it (what a response owes to the state at a tile's start is not counted)."""
        from scipy.linalg import expm

        lin = model.linear
        m, c, k = lin.mass_kg, lin.damping_Ns_per_m, _plant_stiffness(model)
        F = expm(np.array([[0.0, 1.0], [-k / m, -c / m]]) / self.segs[0].fs)
        offsets = np.cumsum([0] + [seg.y.size for seg in self.segs])
        out = X.copy()
        longest = WINDOW_PRE + max(w for _, _, w in self.tiles.windows)
        free = np.empty((longest, 2))  # x of the free response from a unit x and a unit v, the same in every tile
        row = np.eye(2)
        for j in range(longest):
            free[j] = row[0]
            row = F @ row
        for i, a, w in self.tiles.windows:
            Phi = free[WINDOW_PRE: WINDOW_PRE + w]
            rows = slice(offsets[i] + a, offsets[i] + a + w)
            coef, *_ = np.linalg.lstsq(Phi, X[rows], rcond=None)
            out[rows] = X[rows] - Phi @ coef
        return out


def judge_data(segs: list[Segment], intersample: str, model: StageModel) -> _FullData:
    """What the search judges a model on: the whole records, or for an integrating plant (no spring) tiles."""
    if _plant_stiffness(model) <= 0:
        return _TiledData(segs, intersample, model)
    return _FullData(segs, intersample, model)


#: directions of the initial-state response weaker than this (relative singular value of its normalised
#: columns) are not fitted: columns of nearly the same shape (a mode near the main one) would make the
#: projection, and so the residual, jump with tiny changes of the parameters
PROJECTION_RCOND = 1e-3


@dataclass
class _Solution:
    z: np.ndarray
    cost: float  # 0.5 * sum of the scaled residual's squares
    jac: np.ndarray  # of the scaled residual
    scale: float
    abandoned: bool = False  # stopped early: no better than the model it extends (ABANDON_NFEV)
    objective: object = None  # the _Objective it was fitted with (its evaluations' cache)


_POOL = None


def _pool():
    """Threads for the Jacobian's columns (the simulation kernels release the GIL)."""
    global _POOL
    if _POOL is None:
        import os
        from concurrent.futures import ThreadPoolExecutor

        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        _POOL = ThreadPoolExecutor(max_workers=max(1, min(n, 8)), thread_name_prefix="nanocal-jac")
    return _POOL


def _columns(column, n: int) -> list:
    """column(0..n-1) in the pool's threads. On an interrupt (or any error) the columns not started are
    cancelled and the running ones stop at their simulation's next piece (sim.plant.STOP), so no thread
    outlives the interrupt by more than a piece; STOP is cleared again before the exception goes on."""
    from concurrent.futures import wait

    from nanocal.sim.plant import STOP

    futures = [_pool().submit(column, i) for i in range(n)]
    try:
        return [f.result() for f in futures]
    except BaseException:
        for f in futures:
            f.cancel()
        STOP.set()
        try:
            wait(futures)
        finally:
            STOP.clear()
        raise


class _Abandoned(Exception):
    """A refit stopped early (see ABANDON_NFEV)."""


class _Converged(Exception):
    """A fit ended at its best point: its trial steps stalled (STALL_TRIALS)."""


class _Problem:
    """The residual and its forward-difference Jacobian (scipy's '2-point' steps), the Jacobian's columns
    simulated in parallel; the residual at the point is the one least_squares evaluated just before.

    ``abandon`` (n, cost): after n evaluations of the residual, a fit whose best cost is still no lower
    than ``cost`` (the model it extends) is stopped (_Abandoned) where its Jacobian was last evaluated."""

    def __init__(self, resid, diff_step: float, frozen: bool = False, abandon: tuple[int, float] | None = None,
                 final_jacobian: bool = True, max_nfev: int | None = None, ftol: float | None = None):
        self.resid = resid
        self.diff_step = diff_step
        self.frozen = frozen
        self.abandon = abandon
        self.final_jacobian = final_jacobian
        self.moving_checked = False  # every parameter was found to change the model at the start
        self.ftol = ftol
        self._held = False  # the last Jacobian was taken with the projections held
        self.max_nfev = max_nfev
        self.nfev = 0
        self.stalled = 0
        self.best_cost = np.inf
        self._last = (None, None)
        self.last_jac: tuple | None = None  # (z, cost at z, Jacobian at z)

    def fun(self, z):
        r = self.resid.evaluate(z) if hasattr(self.resid, "evaluate") else self.resid(z)
        self._last = (np.array(z, dtype=float), r)
        self.nfev += 1
        cost = 0.5 * float(r @ r)
        # a trial that does not lower the cost and stays within STALL_RTOL of it: the step is below what the
        # simulation's rounding lets the cost resolve (scipy would shrink the region down to xtol)
        self.stalled = self.stalled + 1 if self.best_cost <= cost <= self.best_cost * (1 + STALL_RTOL) else 0
        # a step that gained less than ftol (relative) from a Jacobian with the projections held: scipy ends a fit
        # there only when the gain was near the one predicted, which such a Jacobian rarely gives (it leaves a
        # term out), and the fit then creeps on by ever smaller gains, each smaller than the one before
        small = self.ftol is not None and self._held and cost < self.best_cost and \
            self.best_cost - cost < self.ftol * self.best_cost
        self.best_cost = min(self.best_cost, cost)
        if small:
            raise _Converged
        if self.last_jac is not None and self.stalled >= STALL_TRIALS and self.last_jac[1] <= self.best_cost:
            raise _Converged
        if self.abandon is not None and self.nfev > self.abandon[0] and self.best_cost >= self.abandon[1] \
                and self.last_jac is not None:
            raise _Abandoned
        return r

    def jac(self, z):
        z = np.asarray(z, dtype=float)
        zl, f0 = self._last
        if zl is None or not np.array_equal(zl, z):
            f0 = self.resid(z)
        if not self.final_jacobian and self.max_nfev is not None and self.nfev >= self.max_nfev:
            # scipy asks for the Jacobian after its last step, then stops: a fit that returns none needs none
            return np.zeros((f0.size, z.size))
        steps = self.diff_step * np.where(z >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(z))
        # the columns with the initial-state projections held at z's (when the objective offers it)
        resid = self.resid.frozen(z) if self.frozen and getattr(self.resid, "frozen", None) else self.resid
        self._held = resid is not self.resid

        # a parameter the model does not hold (k of a drive) gets a zero column; the fit has left out those at its
        # start already (_moving_parameters), so only a fit that could not tell checks each column
        same = None if self.moving_checked else getattr(self.resid, "same_model", None)

        points = []
        for i in range(z.size):
            zi = z.copy()
            zi[i] += steps[i]
            points.append((i, zi))
        # the columns the variational equation gives along the trajectories the point's evaluation simulated
        # (a position-free stage's mass, damping, friction, force terms: _WindowData.param_jacobian), with the
        # projections held as the simulated columns hold them; the others simulated
        known = getattr(self.resid, "param_columns", None)
        given = known(z, points, self._held) if known is not None and PARAM_COLUMNS else {}

        def column(i):
            zi = points[i][1]
            if same is not None and same(z, zi):  # a parameter the model does not hold (k of a drive)
                return np.zeros_like(f0)
            return (resid(zi) - f0) / (zi[i] - z[i])

        rest = [i for i in range(z.size) if i not in given]
        got = dict(zip(rest, _columns(lambda j: column(rest[j]), len(rest)))) if rest else {}
        J = np.column_stack([given[i] if i in given else got[i] for i in range(z.size)])
        self.last_jac = (z.copy(), 0.5 * float(f0 @ f0), J)
        return J


def _least_squares(resid, starts: list[np.ndarray], scale: float, max_nfev: int, diff_step: float,
                   tol: float, frozen: bool = False, ftol: float | None = None,
                   abandon_rss: float | None = None, final_jacobian: bool = True) -> _Solution | None:
    """scipy's trf from each start, the best kept; ``frozen``: the Jacobian's columns with the windows'
    initial-state projections held at the point's (one simulated piece per window instead of three);
    ``ftol``: the relative change of the cost that ends the fit (default ``tol``); ``abandon_rss``: the
    raw residual sum of squares of the model the fit extends (see ABANDON_NFEV); ``final_jacobian``: False
    when only the point and its cost are wanted (screening): the Jacobian scipy takes after its last
    evaluation is not computed."""
    from scipy.optimize import least_squares

    best = None
    abandon = None if abandon_rss is None else (ABANDON_NFEV, 0.5 * abandon_rss / scale**2)
    for z0 in starts:
        z0 = np.asarray(z0, dtype=float)
        free = _moving_parameters(resid, z0, diff_step)
        fun = resid if free is None or free.size == z0.size else _Reduced(resid, z0, free)
        prob = _Problem(fun, diff_step, frozen, abandon, final_jacobian=final_jacobian, max_nfev=max_nfev,
                        ftol=ftol)
        prob.moving_checked = free is not None
        if free is not None and free.size == z0.size:
            free = None
        z = None
        try:
            sol = least_squares(prob.fun, z0 if free is None else z0[free], jac=prob.jac, method="trf",
                                x_scale="jac", max_nfev=max_nfev, ftol=tol if ftol is None else ftol, xtol=tol,
                                gtol=tol)
            z, cost, J, stopped = sol.x, float(sol.cost), sol.jac, None
        except (_Abandoned, _Converged) as stop:
            (z, cost, J), stopped = prob.last_jac, stop
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            pass
        if z is None:
            continue
        if free is not None:  # back to every parameter: those the model does not hold have zero columns
            z, J = fun.full(z), fun.full_jacobian(J)
        got = _Solution(z, cost, J, scale, abandoned=isinstance(stopped, _Abandoned))
        if best is None or got.cost < best.cost:
            best = got
    return best


def _moving_parameters(resid, z0: np.ndarray, diff_step: float) -> np.ndarray | None:
    """The indices of the parameters that change the model at z0 (all of them, or a subset; None when the
    objective cannot tell, or none does): a parameter the model does not hold (the k-scale of a drive, which has no spring) is left out of
    the fit, not given a zero Jacobian column. With a zero column the Jacobian is rank-deficient, and scipy's
    trf then never takes the Gauss-Newton step: every step goes to the trust region's edge, and from a start
    near the optimum each costs an evaluation more until the region has shrunk (ten on a drive's refits)."""
    same = getattr(resid, "same_model", None)
    if same is None:
        return None
    steps = diff_step * np.where(z0 >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(z0))
    moves = []
    for i in range(z0.size):
        zi = z0.copy()
        zi[i] += steps[i]
        moves.append(not same(z0, zi))
    if not any(moves):
        return None
    return np.flatnonzero(moves)


class _Reduced:
    """An objective over a subset of its parameters (``free``), the others held at z0's values."""

    def __init__(self, resid, z0: np.ndarray, free: np.ndarray):
        self.resid, self.z0, self.free = resid, np.array(z0, dtype=float), free
        self.data = resid.data

    def full(self, zr) -> np.ndarray:
        z = self.z0.copy()
        z[self.free] = zr
        return z

    def full_jacobian(self, J: np.ndarray) -> np.ndarray:
        out = np.zeros((J.shape[0], self.z0.size))
        out[:, self.free] = J
        return out

    def __call__(self, zr):
        return self.resid(self.full(zr))

    def evaluate(self, zr, store: bool = True):
        return self.resid.evaluate(self.full(zr), store)

    def same_model(self, zr, zri) -> bool:
        return self.resid.same_model(self.full(zr), self.full(zri))

    def param_columns(self, zr, points: list, held: bool) -> dict:
        known = getattr(self.resid, "param_columns", None)
        if known is None:
            return {}
        got = known(self.full(zr), [(int(self.free[i]), self.full(zi)) for i, zi in points], held)
        return {i: got[int(self.free[i])] for i, _ in points if int(self.free[i]) in got}

    def frozen(self, zr):
        f = self.resid.frozen(self.full(zr))
        if f is self.resid:  # nothing held (the data have no projections)
            return self
        return lambda zz: f(self.full(zz))


class _Objective:
    """The scaled residual as a function of a candidate's internal parameters. The RK4 substeps are held
    at what the first model evaluated needs (more only when a model needs more than twice that): a count
    that followed every parameter would make the residual jump where it changes, and a finite-difference
    Jacobian across such a jump is wrong (the fit then stalls short of its optimum). A model that needs
    MAX_SUBSTEP_GROWTH times the start's substeps gets the penalty residual instead of a slow simulation.

    On data that project out each window's initial-state response (``projects``), the fit's own
    evaluations keep the projections they found (the last few, by point), for the Jacobian (``frozen``)."""

    def __init__(self, build: Callable[[np.ndarray], StageModel], data, scale: float):
        self.build, self.data, self.scale = build, data, scale
        self.held: dict[str, int] = {}
        self._own = True
        self.Ts = 1.0 / data.segs[0].fs
        self.u_max = max(float(np.max(np.abs(s.u))) for s in data.segs)
        self._bases: tuple | None = None  # (z, the windows' projections at z) of the last evaluation
        self._seen: dict[bytes, tuple] = {}  # point -> (residual, projections, own substeps) of the last evaluations
        self._best: tuple | None = None  # (cost, point, its entry): the best evaluation, kept beyond the last few

    def _model(self, z):
        """(the model, its substeps), or None for the penalty."""
        got = self._model_plant(z)
        return None if got is None else got[:2]

    def _model_plant(self, z):
        """(the model, its substeps, its compiled plant), or None for the penalty."""
        from nanocal.sim.plant import compile_plant, required_substeps

        held = self.held
        try:
            m = self.build(z)
            plant = compile_plant(m)
            need = required_substeps(plant, self.Ts, self.u_max, self.data.intersample)
        except (ValueError, InputError, OverflowError, ZeroDivisionError):
            return None
        if need > MAX_SUBSTEPS:  # a stiffness or rate far beyond what the sample rate resolves
            return None
        if "n" not in held:
            held["n"] = held["start"] = need
        if need > MAX_SUBSTEP_GROWTH * held["start"]:  # far from any plausible correction, and slow to simulate
            return None
        if need > 2 * held["n"]:
            held["n"] = need
        self._own = need >= held["n"]  # simulated with the substeps the model itself needs
        return m, max(need, held["n"]), plant

    def __call__(self, z):
        return self.evaluate(z, store=False)

    def evaluate(self, z, store: bool = True):
        """The residual at z; ``store``: one of the fit's own evaluations, not of its Jacobian's columns
        (which run in other threads): its projections are kept, and a point evaluated again is not
        simulated again."""
        z = np.asarray(z, dtype=float)
        entry = self._entry(z) if store else None
        if entry is not None:
            r, bases, _ = entry
            if self._bases is not None and self._bases[1] is not bases:
                self._let_go(self._bases[1])
            self._bases = (z.copy(), bases)
            return r.copy()
        got = self._model(z)
        if got is None:
            return np.full(self.data.n, 1e3)
        own = self._own
        m, n_sub = got
        bases = None
        if not store or not (getattr(self.data, "projects", False) or hasattr(self.data, "param_jacobian")):
            r = self.data.residual(m, n_sub) / self.scale
        else:  # its projections and trajectories kept (frozen, param_columns)
            bases = _Bases([], None)
            r = self.data.residual(m, n_sub, keep=bases) / self.scale
        r = np.where(np.isfinite(r), r, 1e3)
        if store:
            if self._bases is not None:
                self._let_go(self._bases[1])
            self._bases = (z.copy(), bases) if bases is not None else None
            if len(self._seen) >= 4:
                self._seen.pop(next(iter(self._seen)))
            self._seen[z.tobytes()] = (r, bases, own)
            cost = float(r @ r)
            if self._best is None or cost < self._best[0]:
                self._best = (cost, z.tobytes(), (r, bases, own))
        return r.copy()

    def _entry(self, z: np.ndarray):
        key = z.tobytes()
        if key in self._seen:
            return self._seen[key]
        if self._best is not None and self._best[1] == key:
            return self._best[2]
        return None

    def cached(self, z) -> np.ndarray | None:
        """The unscaled residual at z when the fit evaluated it with the substeps the model itself needs (what a
        simulation of the model gives), else None."""
        entry = self._entry(np.asarray(z, dtype=float))
        if entry is None or not entry[2] or not np.all(entry[0] < 1e3):
            return None
        return entry[0] * self.scale

    def same_model(self, z, zi) -> bool:
        """Do the two points build the same model (a parameter it does not hold: its column is zero)?"""
        try:
            return self.build(z) == self.build(zi)
        except (ValueError, InputError, OverflowError):
            return False

    def param_columns(self, z, points: list, held: bool) -> dict:
        """{i: the scaled residual's derivative along parameter i} for the points (i, z + step_i e_i) whose
        change the variational equation follows (sim.plant.param_kick_change: a position-free stage's mass,
        damping, friction and force terms), with the projections held at z's (``held``: as the other columns
        hold them; data that project need it), from the trajectories z's own evaluation simulated (no
        simulation; one when they were let go since); {} where z was not the last point evaluated, or the
        data keep no trajectories (records that do not start at rest)."""
        from nanocal.sim.plant import kick_linearisable, param_kick_change

        param_jacobian = getattr(self.data, "param_jacobian", None)
        if param_jacobian is None or self._bases is None or not np.array_equal(self._bases[0], z) \
                or self._bases[1] is None or (getattr(self.data, "projects", False) and not held):
            return {}
        got = self._model_plant(z)
        if got is None:
            return {}
        plant = got[2]
        if self._bases[1].traj is None:  # a point evaluated again: its trajectories were let go (one simulation)
            if not kick_linearisable(plant) or len(points) < 2 or not self._keeps_trajectories():
                return {}
            again = _Bases([], None)
            self.data.residual(got[0], got[1], keep=again)  # (the same point: the same projections)
            self._bases[1].traj = again.traj
            if again.traj is None:
                return {}
        rows, idx = [], []
        for i, zi in points:
            gi = self._model_plant(zi)
            if gi is None:
                continue
            dp = param_kick_change(plant, gi[2], float(zi[i] - z[i]), self.Ts)
            if dp is not None:
                rows.append(dp)
                idx.append(i)
        if not rows:
            return {}
        J = param_jacobian(plant, rows, self._bases[1])
        if J is None:
            return {}
        return {i: J[:, j] / self.scale for j, i in enumerate(idx)}

    def _keeps_trajectories(self) -> bool:
        """Does the data's residual keep trajectories (windows, tiles; whole records only from rest)?"""
        return getattr(self.data, "projects", False) or all(st.start is None for st in self.data.starts)

    def _let_go(self, bases) -> None:
        """Drop the trajectories ``bases`` keeps where they are of a record's length (windows' are short and
        kept with every cached point); a point evaluated again simulates them again when its Jacobian needs them."""
        if bases is not None and self.data.n > 2 * SCREEN_SAMPLES:
            bases.traj = None

    def release(self) -> None:
        """Let go of the kept trajectories of data of a record's size (a finished fit's objective lives on
        in its solution)."""
        entries = list(self._seen.values()) + ([self._best[2]] if self._best is not None else [])
        for _, bases, _ in entries:
            self._let_go(bases)

    def frozen(self, z):
        """The residual near z with the windows' initial-state projections held at z's (one simulated
        piece per window); the residual itself where the data have no projections or z was not the last
        point evaluated."""
        if not getattr(self.data, "projects", False) or self._bases is None or not np.array_equal(self._bases[0], z) \
                or any(U is None for U in self._bases[1]):
            return self
        bases = self._bases[1]

        def resid(zz):
            got = self._model(zz)
            if got is None:
                return np.full(self.data.n, 1e3)
            r = self.data.residual(got[0], got[1], bases=bases) / self.scale
            return np.where(np.isfinite(r), r, 1e3)

        return resid


def _objective(build: Callable[[np.ndarray], StageModel], data, scale: float) -> _Objective:
    """The scaled residual of the models build(z) on the data (see _Objective)."""
    return _Objective(build, data, scale)


def start_objective(cand: Candidate, base: StageModel, data) -> _Objective:
    """The objective a fit of the candidate added to ``base`` minimises (its evaluations are kept: a start
    evaluated on it to choose it is not simulated again by the fit)."""
    return _objective(lambda z: cand.build(base, z), data, float(np.std(data.target)) or 1.0)


def _fit(cand: Candidate, base: StageModel, data, starts: list[np.ndarray], max_nfev: int,
         tol: float, frozen: bool = False, ftol: float | None = None,
         abandon_rss: float | None = None, objective: _Objective | None = None) -> _Solution | None:
    obj = objective if objective is not None else start_objective(cand, base, data)
    scale = obj.scale
    sol = _least_squares(obj, starts, scale, max_nfev, cand.diff_step, tol, frozen, ftol, abandon_rss)
    obj.release()
    if sol is not None:
        sol.objective = obj
    return sol


@dataclass
class CandidateFit:
    """A candidate refitted on all the training samples, then judged with the iteration's noise model."""

    name: str
    cand: Candidate
    z: np.ndarray
    params: dict
    model: StageModel
    n_params: int  # parameters fitted on these records in all (m, c, k, earlier effects', its own)
    e_train: np.ndarray  # raw residuals
    e_held: np.ndarray
    fit_train: float
    fit_val: float
    sol: _Solution
    uncertainty: dict = field(default_factory=dict)
    delta_bic: float = float("nan")
    held_out_gain: float = float("nan")
    fit_gain: float = float("nan")  # held-out fit % over the current model's [points]
    significance: float | None = None  # contrast / its standard deviation
    linear_change: float = 0.0  # largest relative change of m, c, k against the current model
    #: the model the candidate was added to when that was not the current one (the equation-error start)
    base: StageModel | None = None


def _evaluate(model: StageModel, full: _FullData) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(training residual, held-out residual, simulated outputs) of a model."""
    sims = full.simulate(model)
    ys = [s.y for s in full.segs]
    e = [y - yh for y, yh in zip(ys, sims)]
    return full.train.take(e), full.held.take(e), sims


def _train_held(model: StageModel, full: _FullData, e_train: np.ndarray | None = None):
    """(training residual, held-out residual) of a model; ``e_train``: its training residual as a fit just
    evaluated it (tiles: only the held-out ones are simulated then; whole records are simulated whole)."""
    if e_train is not None and hasattr(full, "held_residual"):
        return e_train, full.held_residual(model)
    e_t, e_h, _ = _evaluate(model, full)
    return e_t, e_h


def _linear_change(base: StageModel, model: StageModel) -> float:
    """The largest relative change of m, c and the plant's stiffness from base to model."""
    lin0, lin1 = base.linear, model.linear
    return float(max(abs(lin1.mass_kg / lin0.mass_kg - 1),
                     abs(lin1.damping_Ns_per_m / max(lin0.damping_Ns_per_m, 1e-300) - 1),
                     abs(_plant_stiffness(model) / _plant_stiffness(base) - 1) if _plant_stiffness(base) > 0 else 0.0))


def _refit(cand: Candidate, base: StageModel, full: _FullData, z0: np.ndarray, n_params: int,
           max_nfev: int = 50, abandon_rss: float | None = None,
           objective: _Objective | None = None) -> CandidateFit | None:
    """The candidate fitted on all the training samples from z0 (to REFIT_FTOL); ``abandon_rss``: the
    training residual's sum of squares of the model it extends (a fit that stays above it is stopped);
    ``objective``: start_objective(cand, base, full), when the start was evaluated on it already."""
    sol = _fit(cand, base, full, [z0], max_nfev, 1e-10, frozen=FROZEN_REFIT, ftol=REFIT_FTOL,
               abandon_rss=abandon_rss, objective=objective)
    if sol is None:
        return None
    model = cand.build(base, sol.z)
    e_t, e_h = _train_held(model, full, sol.objective.cached(sol.z))
    change = _linear_change(base, model)
    return CandidateFit(cand.name, cand, sol.z, cand.report(base, sol.z), model, n_params, e_t, e_h,
                        fit_percent(full.y_train, full.y_train - e_t), fit_percent(full.y_held, full.y_held - e_h), sol,
                        linear_change=float(change))


N_REFINE = 2  # the best screened candidates refitted on all the training samples
CLEAR_SCREEN_MARGIN = 200.0  # screening BIC lead beyond which the runner-up is not refitted
MIN_SAMPLES = 2000
#: function evaluations per starting point when screening (a ranking, not the answer): the start, one
#: Gauss-Newton step and one more, with the Jacobian's projections held (see _Objective.frozen)
SCREEN_NFEV = 3
#: a refit ends when an iteration lowers its cost by less than this fraction: the BIC then moves by under
#: n 1e-7 (0.01 for 10^5 samples), and a parameter by a small fraction of its standard deviation
REFIT_FTOL = 1e-7
#: a fit whose last STALL_TRIALS trial steps neither lowered its cost nor moved it by more than STALL_RTOL
#: (relative) has converged as far as its simulation resolves: it ends at its best point. Its trials then lie
#: between that point and a step its Jacobian got wrong (a friction's kink, a held projection), each a
#: quarter of the last: what they could still gain is below STALL_RTOL, a BIC's n 1e-5 (1 for 10^5
#: samples, against the criterion's 10)
STALL_TRIALS = 2
STALL_RTOL = 1e-5
#: the refits' Jacobians on projected data (an integrating plant's tiles) with the projections held too: the
#: term left out is proportional to the tiles' fitted initial-state corrections, which are at noise level
FROZEN_REFIT = True
#: the Jacobian's columns that the variational equation follows are not simulated (_Problem.jac)
PARAM_COLUMNS = True
#: a refit whose residual after this many evaluations is still no smaller than that of the model it extends
#: is stopped there: it cannot lower the BIC (nor pass), and a candidate that nests the model (a second mode
#: of vanishing weight) would walk its log-size towards zero for the rest of its evaluations
ABANDON_NFEV = 8
