"""The records as the diagnosis sees them: segments, the held-out blocks, simulation of a model on a
record, and the initial state of a record that does not start at rest.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from nanocal.model import StageModel

__all__ = ["HELD_OUT_BLOCKS", "N_BLOCKS", "STATE_DECAY_TIMES", "Segment", "TRAIN_FRACTION", "held_out_mask",
           "runs_of", "segments_from_records", "simulate"]


N_BLOCKS = 10
HELD_OUT_BLOCKS = (2, 5, 8)  # 0-based: the 3rd, 6th and 9th tenth of each record
TRAIN_FRACTION = 1.0 - len(HELD_OUT_BLOCKS) / N_BLOCKS


def held_out_mask(n: int) -> np.ndarray:
    """True on the held-out blocks of a record of n samples."""
    edges = np.linspace(0, n, N_BLOCKS + 1).astype(int)
    mask = np.zeros(n, dtype=bool)
    for b in HELD_OUT_BLOCKS:
        mask[edges[b]: edges[b + 1]] = True
    return mask


def runs_of(mask: np.ndarray) -> list[tuple[int, int]]:
    """The contiguous runs [start, stop) where mask is True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


@dataclass
class Segment:
    """One record: measured input and output, and which samples are held out."""

    name: str
    u: np.ndarray  # V at the amplifier input
    y: np.ndarray  # m (or the record's own unit, for a generic record)
    fs: float
    held_out: np.ndarray  # bool per sample

    @property
    def train(self) -> np.ndarray:
        return ~self.held_out

    @property
    def n_train(self) -> int:
        return int(np.count_nonzero(self.train))


def segments_from_records(records) -> list[Segment]:
    return [Segment(str(r.path or r.source), r.voltage_V, r.position_m, r.sample_rate_Hz, held_out_mask(r.n_samples))
            for r in records]


def simulate(model: StageModel, seg: Segment, n: int | None = None, intersample: str = "zoh",
             substeps: int | None = None) -> np.ndarray:
    """The model's encoder-point position for the segment's input, from rest (ideal instruments)."""
    from nanocal.sim.plant import compile_plant, measured_point, propagate

    plant = compile_plant(model)
    u = seg.u if n is None else seg.u[:n]
    states, _ = propagate(plant, u, 1.0 / seg.fs, intersample=intersample, substeps=substeps)
    y, _ = measured_point(plant, states)
    return y


STATE_DECAY_TIMES = 20  # the free response of an initial state is followed for this many decay times 2m/c


def _state_span(model: StageModel, seg: Segment) -> int:
    """Samples over which an initial state's response is followed (it has decayed after them)."""
    lin = model.linear
    decay_s = 2.0 * lin.mass_kg / max(lin.damping_Ns_per_m, 1e-300)
    periods_s = 20.0 * 2 * math.pi / max(lin.characteristic_rate_rad_s, 1e-300)
    return int(min(seg.y.size, max(200, math.ceil(max(STATE_DECAY_TIMES * decay_s, periods_s) * seg.fs))))


def _state_guess(plant, seg: Segment) -> np.ndarray:
    """A start for the states the test does not estimate: the coil current at its steady state for the
    first input (without an actuator lag the kernels take it from the input), the extra modes at rest."""
    s0 = np.zeros(plant.n_state)
    s0[2] = plant.amplifier_gain_A_per_V * float(seg.u[0])  # (x, v, i): i as the amplifier drives it
    return s0


def _state_response(model: StageModel, seg: Segment, s0: np.ndarray, intersample: str, substeps: int | None):
    """(the output from s0 over the whole record, the columns of the linearised response to a change of
    the initial position, velocity (and coil current, with an actuator lag) over the first samples,
    the perturbed indices): the stage's response by simulating perturbed starts, so a nonlinear spring
    is included (one Gauss-Newton step of the initial state, as the screening windows do)."""
    from nanocal.sim.plant import compile_plant, measurement_row, propagate_many

    plant = compile_plant(model)
    span = _state_span(model, seg)
    scale = float(np.std(seg.y)) or 1.0
    dx = 1e-4 * scale
    perturb = [(0, dx), (1, dx * model.linear.characteristic_rate_rad_s)]
    if plant.current_is_state:  # (actuator_lag)
        perturb.append((2, 1e-4 * (float(np.max(np.abs(seg.u))) * plant.amplifier_gain_A_per_V or 1.0)))
    pieces = [(seg.u, s0)]
    for j, d in perturb:
        sp = np.array(s0, dtype=float)
        sp[j] += d
        pieces.append((seg.u[:span], sp))
    states = propagate_many(plant, pieces, 1.0 / seg.fs, intersample=intersample, substeps=substeps)
    C = measurement_row(plant)
    y0 = states[0] @ C
    O = np.column_stack([(st @ C - y0[:span]) / d for st, (_, d) in zip(states[1:], perturb)])
    return y0, O, perturb


class _StartState:
    """How a record is simulated: from rest (``start`` None), or from an initial state estimated for each
    model: a start from the data refined by least squares on the linearised response (MATLAB compare's
    estimated initial state). ``test`` decided, with the model as given, whether the record is at rest;
    ``estimate`` estimates the state whatever the test says (compare's estimated initial state)."""

    def __init__(self, model: StageModel, seg: Segment, intersample: str, *, estimate: bool = False):
        from nanocal.analysis.metrics import rest_test
        from nanocal.sim.plant import compile_plant

        y_rest, O, perturb = _state_response(model, seg, np.zeros(compile_plant(model).n_state), intersample, None)
        full = np.zeros((seg.y.size, O.shape[1]))
        full[: O.shape[0]] = O
        lin = model.linear  # the residual's correlation: 10 decay times 2m/c, 25 samples to a tenth of the record
        lags = 10 * 2.0 * lin.mass_kg / max(lin.damping_Ns_per_m, 1e-300) * seg.fs
        self.test = rest_test(seg.y - y_rest, full, max_lag=int(min(max(25, math.ceil(lags)), max(seg.y.size // 10, 1))))
        #: without a spring an initial position or velocity never decays: any drift of a model that lacks a force
        #: would pass for one, so such a record is taken to start where its position starts, at rest (no test)
        self.no_spring = _plant_stiffness(model) <= 0
        if self.no_spring and not estimate:
            self.test = dataclasses.replace(self.test, estimated=False, coefficients=np.zeros_like(self.test.coefficients),
                                            free_response=np.zeros_like(self.test.free_response))
        self.start = None
        self.estimated = bool(estimate or self.test.estimated)
        if self.estimated:  # the state the test estimated (the response linearised about rest)
            self.start = _state_guess(compile_plant(model), seg)
            for (j, _), c in zip(perturb, self.test.coefficients):
                self.start[j] = c

    def simulate(self, model: StageModel, seg: Segment, intersample: str, substeps: int | None):
        """(the simulated output, the initial state it started from: None at rest)."""
        if self.start is None:
            return simulate(model, seg, None, intersample, substeps), None
        from nanocal.sim.plant import compile_plant

        s0 = self.start
        if s0.size != compile_plant(model).n_state:  # a candidate with more modes: they start at rest
            s0 = np.concatenate([s0[:3], np.zeros(compile_plant(model).n_state - 3)])
        y0, O, perturb = _state_response(model, seg, s0, intersample, substeps)
        r = seg.y[: O.shape[0]] - y0[: O.shape[0]]
        if not (np.all(np.isfinite(O)) and np.all(np.isfinite(r))):
            return y0, s0
        delta, *_ = np.linalg.lstsq(O, r, rcond=None)
        yhat = y0.copy()
        yhat[: O.shape[0]] += O @ delta
        state = np.array(s0, dtype=float)
        for (j, _), dj in zip(perturb, delta):
            state[j] += dj
        return yhat, state

    def entry(self, state, current: bool = False) -> dict:
        """The JSON of the record's initial state (for the model that gave ``state``; ``current``: the
        model has an actuator lag, the coil current was estimated too)."""
        x = (0.0, 0.0) if state is None else (float(state[0]), float(state[1]))
        out = {"state": "estimated" if self.estimated else "rest", "position_m": x[0], "velocity_mps": x[1]}
        if state is not None and current:
            out["coil_current_A"] = float(state[2])
        if self.no_spring and not self.estimated:
            return {**out, "test": "not made: without a spring the initial position's response never decays"}
        return {**out, **self.test.summary()}


class _Parts:
    """Which samples of each record a residual vector holds (the training or the held-out blocks),
    and where each contiguous run sits in the concatenated vector (the noise model filters runs)."""

    def __init__(self, segs: list[Segment], held_out: bool):
        self.masks = [s.held_out if held_out else s.train for s in segs]
        self.slices: list[slice] = []
        pos = 0
        for m in self.masks:
            for a, b in runs_of(m):
                self.slices.append(slice(pos, pos + b - a))
                pos += b - a
        self.n = pos

    def take(self, full: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([f[m] for f, m in zip(full, self.masks)])


def _plant_stiffness(base: StageModel) -> float:
    """The small-signal stiffness the model's plant really has (the law's slope for spring = law)."""
    return base.law_small_signal_stiffness() if base.spring == "law" else base.linear.stiffness_N_per_m
