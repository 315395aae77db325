"""`nanocal batch`: many stages or records (CONTRACT rev. 4). ``run`` is the command (the store, the report and
the ``--json`` dict); ``batch`` is the same from Python (``nanocal.batch``), returning the BatchResult of
nanocal.workflows.batch. The items run on Dask (workflows.batch); the store (report.store) lives here, with the
report, so that the workers return plain data and only this process writes.
"""

from __future__ import annotations

from pathlib import Path

from nanocal.commands._common import command, reading_options
from nanocal.errors import InputError

__all__ = ["run", "batch", "DEFAULT_STORE"]

DEFAULT_STORE = "nanocal-batch.sqlite"


def batch(folder, *, workers: int | None = None, scheduler: str | None = None, store=None, generic: bool = False,
          task: str = "identify-diagnose", reading: dict | None = None, progress=None):
    """Identify and diagnose every sub-folder of ``folder`` (one item each: ``identify.csv``, and
    ``measured.csv`` diagnosed with that model) on Dask: a local cluster of ``workers`` processes (default one
    per core) or the cluster at ``scheduler`` ("tcp://host:8786"). ``store``: an SQLite file (created if
    missing) that keeps each finished item, so that a second call computes only the rest (default: none:
    nothing is written). ``reading``: read_record's reading keywords for every record (time_unit,
    position_unit, sep, ...). Returns nanocal.workflows.batch.BatchResult (``.items``, ``.fleet``,
    ``.to_dict()``, ``.figures()``); an item that fails has status "failed" and its one-line error."""
    from nanocal import __version__
    from nanocal.workflows.batch import item_key, run_batch

    defaults = reading_options(None)  # (the store's key: a call from Python and the CLI's are the same call)
    unknown = sorted(set(reading or {}) - set(defaults))
    if unknown:
        raise InputError(f"reading: unknown reading option(s) {', '.join(unknown)}; they are {', '.join(defaults)}")
    reading = {**defaults, **(reading or {})}
    options = {"task": task, "generic": bool(generic), "reading": reading}
    db = None
    if store is not None:
        from nanocal.report.store import BatchStore

        db = BatchStore(store)
    try:
        lookup = None if db is None else (lambda it: db.get(item_key(it, options, __version__)))
        keep = None if db is None else (lambda it, res: db.put(item_key(it, options, __version__), res))
        return run_batch(folder, reading=reading, generic=generic, workers=workers, scheduler=scheduler, task=task,
                         lookup=lookup, keep=keep, store=None if store is None else str(store), progress=progress)
    finally:
        if db is not None:
            db.close()


@command({"store": "--store", "workers": "--workers", "scheduler": "--scheduler", "task": "--task"})
def run(*, folder: Path, task: str, workers: int | None, scheduler: str | None, store: Path | None, generic: bool,
        report_dir: Path | None, argv: list[str], no_report: bool = False, reading: dict | None = None,
        progress=None) -> dict:
    """The command: ``batch`` with the store at ``store`` (default FOLDER/nanocal-batch.sqlite), and a report
    (the fleet table, the parameters' spread with its outliers, the effects per item)."""
    from nanocal.report.run import Run
    from nanocal.workflows.batch import check_workers, find_items

    check_workers(workers, scheduler)
    folder = Path(folder)
    items = find_items(folder)  # (a folder that is not a batch is refused before anything starts)
    store = Path(store) if store is not None else folder / DEFAULT_STORE
    kwargs = reading_options(reading)
    run_ = Run("batch", argv, report_dir=report_dir, inputs=[f for it in items for f in it.files],
               options=dict(folder=str(folder), task=task, workers=workers, scheduler=scheduler, store=str(store),
                            generic=generic), no_report=no_report)
    with run_:
        result = batch(folder, workers=workers, scheduler=scheduler, store=store, generic=generic, task=task,
                       reading=kwargs, progress=progress)
        results = result.to_dict()
        _report(run_, result)
        run_.results = results
        run_.finish()
    return dict(results, report=run_.report, warnings=list(run_.warnings))


def _report(run, result) -> None:
    rows = []
    for it in result.items:
        ph = it.get("physical") or {}
        fp = it.get("fit_percent") or {}
        rows.append([it["id"], it["status"], ph.get("mass_kg"), ph.get("damping_Ns_per_m"), ph.get("stiffness_N_per_m"),
                     ", ".join(e["effect"] for e in it.get("effects", [])) or ("—" if it["status"] == "failed" else "none"),
                     fp.get("before"), fp.get("after"), it.get("wall_s"), it.get("error") or ""])
    run.add_table("The fleet", ["item", "status", "m [kg]", "c [N s/m]", "k [N/m]", "effects", "fit before [%]",
                                "fit after [%]", "wall [s]", "error"], rows,
                  note="each item identified from its identify.csv and diagnosed on its measured.csv; "
                       "status stored: taken from the store, not computed again")
    fl = result.fleet
    run.add_table("The fleet's medians and robust spread", ["parameter", "median", "robust spread (1.4826 MAD)"],
                  [[p, fl["median"].get(p), fl["spread"].get(p)] for p in fl.get("median", {})],
                  note=f"over the {fl.get('n_finished', 0)} finished items")
    if fl.get("outliers"):
        run.add_table("Outliers", ["item", "parameter", "value", "robust z"],
                      [[o["id"], o["parameter"], o["value"], o["robust_z"]] for o in fl["outliers"]],
                      note=f"a parameter more than {fl['robust_z_limit']:g} robust spreads from the median, or an "
                           "effect named on an item most of whose siblings have none")
    for f in result.figures():
        run.add_figure(f.figure, f.name, f.title, f.caption)
    if result.failed:
        run.add_text("Failed items", "; ".join(f"{it['id']}: {it['error']}" for it in result.failed))
