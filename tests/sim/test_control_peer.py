"""nanocal's closed-loop kernel against an independent python-control peer (nanocal.peers).

The peer writes the controller of Fig. 4.5 out from the specification and integrates the plant
per sample with scipy's adaptive DOP853 (nanocal uses fixed-step RK4), as a discrete-time
control.nlsys. Ideal instruments: no noise, no quantisation.
"""

from functools import lru_cache

import numpy as np
import pytest

from nanocal.sim.controller import simulate_closed_loop, step_references
from nanocal.model import THEORETICAL_LAW, default_model
from nanocal.analysis.peers import python_control_closed_loop

FS = 1000.0
POSITION_TOL_M = 1e-9
VOLTAGE_TOL_V = 1e-6

# name -> (controller changes, law override, step target [m])
CASES = {
    "default": ({}, None, 1e-4),
    "theoretical-law": ({}, THEORETICAL_LAW, 1e-4),
    "derivative": ({"velocity": "derivative"}, None, 1e-4),
    "feedforward-linear": ({"feedforward": "linear"}, None, 1e-4),
    "newton-constant": ({"newton_stiffness": "constant"}, None, 1e-4),
    "negative-step": ({}, None, -1e-4),  # the negative side of the law
}


def _model(changes):
    m = default_model()
    return m.with_controller(**changes) if changes else m


@lru_cache(maxsize=None)
def _refs(target_m):
    return step_references(target_m, 0.1, 0.6, FS)


@lru_cache(maxsize=None)
def _run(name):
    changes, law, target = CASES[name]
    model, refs = _model(changes), _refs(target)
    ours = simulate_closed_loop(model, refs, ideal=True, law=law)
    peer = python_control_closed_loop(model, refs, law=law)
    return ours, peer


@pytest.mark.parametrize("name", list(CASES))
def test_kernel_matches_python_control_peer(name):
    ours, peer = _run(name)
    refs = _refs(CASES[name][2])
    assert ours.unstable_at == -1
    assert peer["position_m"].shape == ours.position_m.shape == refs.position_m.shape
    np.testing.assert_array_equal(peer["time_s"], refs.time_s)
    dx = np.max(np.abs(peer["position_m"] - ours.position_m))
    du = np.max(np.abs(peer["voltage_V"] - ours.command_V))
    assert dx <= POSITION_TOL_M, f"{name}: max position difference {dx:.3e} m"
    assert du <= VOLTAGE_TOL_V, f"{name}: max command difference {du:.3e} V"
    # the loop actually moved: the stage reaches the target and the command is non-trivial
    target = CASES[name][2]
    assert abs(ours.position_m[-1] - target) < 0.1 * abs(target)
    assert np.max(np.abs(ours.command_V)) > 0.1
    # the command is zero until the controller sees a reference; the plant input is 0 at first
    assert ours.position_m[0] == peer["position_m"][0] == 0.0


@pytest.mark.parametrize("name", [n for n in CASES if n not in ("default", "negative-step")])
def test_peer_resolves_each_variant(name):
    """The agreement is far finer than the variant's own effect, so the case checks that mode.

    (At the brief's absolute tolerances alone, newton-constant would not be discriminating: it
    moves the response by only ~5e-10 m / ~1e-6 V against the default.)
    """
    ours, peer = _run(name)
    base, _ = _run("default")
    effect_x = np.max(np.abs(ours.position_m - base.position_m))
    effect_u = np.max(np.abs(ours.command_V - base.command_V))
    dx = np.max(np.abs(peer["position_m"] - ours.position_m))
    du = np.max(np.abs(peer["voltage_V"] - ours.command_V))
    assert dx < 1e-3 * effect_x, f"{name}: disagreement {dx:.3e} m vs the mode's effect {effect_x:.3e} m"
    assert du < 1e-3 * effect_u, f"{name}: disagreement {du:.3e} V vs the mode's effect {effect_u:.3e} V"
