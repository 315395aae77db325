"""`nanocal step`: a closed-loop s-curve step on the simulated rig with the controller of Fig. 4.5
(nanocal.workflows.rig.step: the run, its metrics and figure; here the options and the report)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nanocal.commands import _excitation as ex
from nanocal.commands._common import check_out_path, command, model_input, with_observer_force
from nanocal.errors import InputError
from nanocal.model import StageModel

__all__ = ["SI_GAINS", "controller_overrides", "run"]

#: the SI gains of the command line -> (the controller's field in Table 4.2 units, the option, its unit)
SI_GAINS = {"kp_V_per_m": ("kp", "--kp", "V/m"), "ki_V_per_m_s": ("ki", "--ki", "V/(m s)"),
            "kd_V_s_per_m": ("kd", "--kd", "V s/m")}


def controller_overrides(model: StageModel, **overrides) -> StageModel:
    """The model with the controller options the user gave (None = keep the model's).

    The PID gains come in SI (kp_V_per_m, ki_V_per_m_s, kd_V_s_per_m) and are stored in the
    model's Table 4.2 units: value / controller.pid_unit_V_per_m (Fig. 4.8's PID).
    """
    changes = {k: v for k, v in overrides.items() if v is not None}
    for key in (*SI_GAINS, "newton_gain"):
        if key in changes and (not np.isfinite(changes[key]) or changes[key] < 0):
            option, unit = SI_GAINS[key][1:] if key in SI_GAINS else ("--newton-gain", "")
            raise InputError(f"{option} must be a finite number >= 0{' ' + unit if unit else ''}, got {changes[key]:g}")
    unit = model.controller.pid_unit_V_per_m
    for key, (field, _, _) in SI_GAINS.items():
        if key in changes:
            changes[field] = changes.pop(key) / unit
    return model.with_controller(**changes) if changes else model


@command({key: option for key, (_, option, _) in SI_GAINS.items()})
def run(*, target: float, rise: float, duration: float, start: float, law: str, feedforward: str | None,
        velocity: str | None, newton_gain: float | None, newton_stiffness: str | None, kp_V_per_m: float | None,
        ki_V_per_m_s: float | None, kd_V_s_per_m: float | None, rate_limit: float | None, ideal: bool,
        out: Path | None, model_file: Path | None, seed: int, report_dir: Path | None, argv: list[str],
        progress=None, no_report: bool = False, observer_force: str | None = None) -> dict:
    """A closed-loop step; the PID gains (if given) in SI: V/m, V/(m s), V s/m; ``observer_force``
    "commanded" or "applied" (None: the model's controller.observer_force)."""
    from nanocal import records
    from nanocal.report.run import Run
    from nanocal.workflows.rig import controller_dict, step

    if out is not None:
        check_out_path(Path(out))
    model, inputs = model_input(model_file)
    model = controller_overrides(model, feedforward=feedforward, velocity=velocity, newton_gain=newton_gain,
                                 newton_stiffness=newton_stiffness, kp_V_per_m=kp_V_per_m,
                                 ki_V_per_m_s=ki_V_per_m_s, kd_V_s_per_m=kd_V_s_per_m)
    model, observer_note = with_observer_force(model, observer_force)
    options = dict(target_m=target, rise_s=rise, duration_s=duration, start_s=start, law=law,
                   rate_limit_mps=rate_limit, ideal=ideal, controller=controller_dict(model))
    r = Run("step", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file, inputs=inputs,
            options=options, outputs=[("--out", out)], no_report=no_report)
    with r:
        if observer_note:
            r.add_warning(observer_note)
        st = step(model, target_m=target, rise_s=rise, duration_s=duration, start_s=start, law=law, seed=seed,
                  ideal=ideal, rate_limit_mps=rate_limit)
        for w in st.warnings:
            r.add_warning(w.replace("a longer rise time or a rate limit", "a longer --rise or --rate-limit")
                          .replace("try a longer duration", "try a longer --duration"))
        rec = st.record
        data_file = None
        if r.writes_report:
            records.write_record(r.path_for("step.csv"), rec)
            data_file = r.final_path_for("step.csv")
        if out is not None:  # published when the run completes
            ex.write_sim_record(r, out, rec, "closed-loop step record")
        for item in st.figures():
            r.add_figure(item.figure, item.name, item.title, item.caption)
        r.add_table("Step response", ["quantity", "value"], [[k, v] for k, v in st.metrics.items()],
                    note="errors are reference - position; percentages of |target|")
        data_file = out if out is not None else data_file
        results = {k: v for k, v in st.to_dict().items() if k != "warnings"}  # the run's warnings, reworded
        results["data_file"] = None if data_file is None else str(data_file)
        r.results = results
        r.finish()
    return dict(results, report=r.report, warnings=list(r.warnings))
