"""resonance: an extra lightly damped mode in parallel with the main one (chapter 6: loose joints, the
end effector, the base frame), as a modal sum."""

from __future__ import annotations

import math

import numpy as np

from nanocal.effects.base import EffectSpec, ParamSpec

__all__ = ["SPEC", "ORDER", "compile", "candidates"]

SPEC = EffectSpec(
    "resonance",
    "an extra lightly damped mode in parallel with the main one (modal sum): the measured "
    "position gains q with q'' + 2 zeta w q' + w^2 q = weight * F / m",
    (
        ParamSpec("frequency_hz", "modal frequency [Hz]", 0.0, 1e6),
        ParamSpec("damping_ratio", "modal damping ratio [-]", 0.0, 10.0),
        ParamSpec("weight", "modal participation relative to the main mass [-]", 0.0, 1e3),
    ),
    repeatable=True,
    linear=True,
    meaning="a structural mode the model lacks: a loose joint, the end effector or the base frame (chapter 6)",
)
ORDER = 10


def compile(plant, params: dict) -> None:
    plant.add_mode(2 * math.pi * params["frequency_hz"], params["damping_ratio"], params["weight"])


def _contrast(p: dict, ev) -> float:
    """A resonance is a lightly damped mode: its weight counts only while it is underdamped (zeta < 1); an
    overdamped "mode" is a slow drift of the residual, not a resonance."""
    return p["weight"] if p["damping_ratio"] < 1.0 else 0.0


def candidates(generic: bool, ev, kit) -> list:
    """Frequency, damping ratio and weight, each by its logarithm; seeded by the residual's peaks."""
    peaks = list(ev.residual_peaks_Hz) if ev is not None else []

    def build(base, z):
        m = kit.lin_build(base, z[:3])
        fs_nyq = base.rig.sample_rate_Hz / 2
        f = min(math.exp(min(z[3], 30.0)), 0.9 * fs_nyq)
        if peaks:  # the mode stays by the residual peak that pointed to it (within a factor 1.4)
            near = min(peaks, key=lambda pk: abs(math.log(f / pk)))
            f = min(max(f, near / 1.4), near * 1.4)
        return kit.with_effect(m, kit.Effect(SPEC.name, {"frequency_hz": f,
                                                         "damping_ratio": min(math.exp(min(z[4], 30.0)), 5.0),
                                                         "weight": min(math.exp(min(z[5], 30.0)), 100.0)}))

    def starts(ev, m):
        return [np.array([0, 0, 0, math.log(f), math.log(0.03), math.log(w)])
                for f in ev.residual_peaks_Hz[:3] for w in (0.02, 0.2)]

    def precondition(ev, m):
        if not ev.residual_peaks_Hz:
            return "no peak stands out in the residual spectrum within the excited band"
        return None

    def signature(ev, params):
        f = params["frequency_hz"]
        near = min(ev.residual_peaks_Hz, key=lambda pk: abs(pk - f)) if ev.residual_peaks_Hz else f
        return f"a peak in the residual spectrum near {near:.4g} Hz (the mode was fitted at {f:.4g} Hz)"

    return [kit.Candidate(SPEC.name, 6, build, starts, lambda base, z: dict(build(base, z).effects[-1].params),
                          precondition, 3, _contrast, "the mode's weight (0 unless it is underdamped)",
                          signature=signature)]
