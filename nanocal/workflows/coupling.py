"""The cross-coupling test of chapter 7 as one library call (``nanocal.cross_coupling``): on
measured records, on records the simulated rig makes with a coupling force, or on the shipped
Table 7.1 (nanocal.analysis.coupling does the analysis). Nothing is written.
"""

from __future__ import annotations

import numpy as np

from nanocal.analysis.coupling import CouplingResult
from nanocal.errors import InputError
from nanocal.model import StageModel

__all__ = ["cross_coupling", "TABLE_7_1_MODE"]

TABLE_7_1_MODE = "table 7.1 (thesis, as given)"


def _check(records, simulate: bool, table_7_1: bool, coupling_scale: float, x_targets_m) -> None:
    if sum([records is not None, bool(simulate), bool(table_7_1)]) != 1:
        raise InputError("give records with position_y_m, or simulate=True, or table_7_1=True (exactly one)",
                         parameter="records")
    if not np.isfinite(coupling_scale) or coupling_scale < 0:
        raise InputError(f"coupling_scale must be >= 0, got {coupling_scale:g}", parameter="coupling_scale")
    if x_targets_m is not None and any(not np.isfinite(v) or v == 0 or abs(v) > 0.01 for v in x_targets_m):
        raise InputError("x_targets_m must be non-zero distances within ±0.01 m, got "
                         f"{','.join(f'{v:g}' for v in x_targets_m)}", parameter="x_targets_m")


def cross_coupling(records=None, model: StageModel | None = None, *, simulate: bool = False,
                   table_7_1: bool = False, coupling_scale: float = 0.5, x_targets_m=None, y_values_m=None,
                   duration_s: float = 1.5, seed: int = 0) -> CouplingResult:
    """The x force [N] a second-axis displacement y [m] adds, beside eq. 7.5 (chapter 7).

    Exactly one source: ``records`` (settled closed-loop nanocal Records with a ``position_y_m``
    column, the y screw held still), ``simulate=True`` (settled steps of duration_s [s] to each of
    x_targets_m [m] with y held at each of y_values_m [m] on the simulated rig, the coupling force
    being coupling_scale times eq. 7.5; defaults: Table 7.1's targets, y 0 to 2 mm) or
    ``table_7_1=True`` (the thesis's Table 7.1 as shipped). model: None is
    nanocal.model.default_model(). Returns a CouplingResult (``.lines``, ``.coupling_scale``,
    ``.to_dict()``, ``.figures()``).
    """
    from nanocal.analysis import coupling
    from nanocal.model import default_model
    from nanocal.workflows.rig import check_duration, cross_coupling_records

    if records is not None:
        records = [records] if hasattr(records, "kind") else list(records)
        if not records:
            raise InputError("records is empty; give at least one record with position_y_m", parameter="records")
    _check(records, simulate, table_7_1, coupling_scale, x_targets_m)
    if model is None:
        model = default_model()
    elif not isinstance(model, StageModel):
        raise InputError(f"model must be a nanocal StageModel, got {type(model).__name__}", parameter="model")
    if table_7_1:
        return CouplingResult(TABLE_7_1_MODE, coupling.table_7_1_lines(model), None, model)
    if not simulate:
        return coupling.analyse_records(records, model)
    check_duration(duration_s, model.rig.sample_rate_Hz)
    xs = coupling.DEFAULT_X_TARGETS_M if x_targets_m is None else tuple(x_targets_m)
    ys = coupling.DEFAULT_Y_M if y_values_m is None else tuple(y_values_m)
    made = cross_coupling_records(model, xs, ys, coupling_scale=coupling_scale, duration_s=duration_s, seed=seed)
    found = coupling.analyse_records([rec for _, _, rec in made], model, mode="simulated")
    return CouplingResult("simulated", found.lines, found.coupling_scale, model,
                          simulated_coupling_scale=coupling_scale, records=found.records, simulated=made)
