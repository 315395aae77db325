"""`nanocal new-model`: a linear start model for another stage or drive (nanocal.analysis.start_model.new_model), written to
``--out`` (never overwritten); no report folder (nothing is computed)."""

from __future__ import annotations

from pathlib import Path

from nanocal.commands._common import check_new_file, command
from nanocal.errors import InputError

__all__ = ["FLAGS", "run"]

#: new_model's parameters -> the options
FLAGS = {"force_constant_N_per_V": "--force-constant", "mass_kg": "--mass", "damping_Ns_per_m": "--damping",
         "stiffness_N_per_m": "--stiffness", "sample_rate_Hz": "--sample-rate", "range_m": "--range"}


@command(FLAGS)
def run(*, out: Path, force_constant: float, mass: float | None, damping: float | None, stiffness: float | None,
        no_spring: bool, sample_rate: float | None, range_m: float | None, argv: list[str]) -> dict:
    """Write the model of nanocal.analysis.start_model.new_model to ``out``; the ``--json`` dict: the file, the values and,
    for each value not given, the default it took and what that is."""
    from datetime import datetime, timezone

    from nanocal import __version__
    from nanocal.flexure import mechanical_range
    from nanocal.analysis.start_model import NEW_MODEL_DEFAULTS, new_model

    if no_spring and stiffness is not None:
        raise InputError("--stiffness and --no-spring exclude each other: give --stiffness N_PER_M for a stage "
                         "with a spring, or --no-spring for a drive (k = 0)")
    check_new_file(out)
    given = {"mass_kg": mass, "damping_Ns_per_m": damping, "stiffness_N_per_m": 0.0 if no_spring else stiffness,
             "sample_rate_Hz": sample_rate, "range_m": range_m}
    model = new_model(force_constant, **given)
    created = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    model = model.with_provenance("new-model", nanocal_version=__version__, created_utc=created,
                                  source="its options (" + " ".join(argv[2:]) + ")")
    model.save(out)
    lin = model.linear
    safe = mechanical_range(model.flexure).safe_range_m
    values = {"force_constant_N_per_V": lin.gain_N_per_V, "mass_kg": lin.mass_kg,
              "damping_Ns_per_m": lin.damping_Ns_per_m, "stiffness_N_per_m": lin.stiffness_N_per_m,
              "sample_rate_Hz": model.rig.sample_rate_Hz, "range_m": safe}
    defaults = {FLAGS[k]: f"{values[k]:g} {_UNITS[k]}: {NEW_MODEL_DEFAULTS[k][1]}"
                for k, v in given.items() if v is None}
    return {"model_file": str(out), "model": model.name, "spring": "linear" if lin.stiffness_N_per_m > 0 else "none",
            "linear": values, "defaults": defaults,
            "next": f"nanocal identify RECORD --model {out}", "warnings": []}


_UNITS = {"mass_kg": "kg", "damping_Ns_per_m": "N s/m", "stiffness_N_per_m": "N/m", "sample_rate_Hz": "Hz",
          "range_m": "m"}
