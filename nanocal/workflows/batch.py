"""Many stages or records at once (CONTRACT rev. 4, `nanocal batch`): one item per sub-folder, each
identified (`identify.csv`) and diagnosed with that model (`measured.csv`), the items mapped onto
`dask.distributed` (DESIGN rev. 4), and the fleet's view of them.

``find_items(folder)`` lists the items with their inputs' SHA-256; ``run_item(...)`` is one item's task
(plain data in, plain data out: it runs in a Dask worker process); ``run_batch(...)`` maps the items that
``lookup`` does not hold onto a cluster, hands each finished one to ``keep`` as it finishes (the caller's
store), and returns a ``BatchResult`` with the fleet view (``fleet_view``). The store, the report and the
terminal are the caller's: nothing here writes a file.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from nanocal.errors import InputError
from nanocal.progress import Progress, notify

__all__ = ["BatchItem", "BatchResult", "find_items", "item_key", "run_item", "run_batch", "fleet_view",
           "ROBUST_Z_OUTLIER", "TASKS"]

TASKS = ("identify-diagnose",)
IDENTIFY_FILE, MEASURED_FILE = "identify.csv", "measured.csv"
#: a parameter whose robust z (its distance from the fleet's median in units of 1.4826 MAD, the normal
#: distribution's standard deviation for a MAD) exceeds this is an outlier (Iglewicz and Hoaglin's 3.5)
ROBUST_Z_OUTLIER = 3.5
#: the fleet needs this many finished items before an effect on one of them stands out, and MIN_SPREAD_FLEET
#: before a parameter's robust spread does (the MAD of five values is itself uncertain by about half)
MIN_FLEET = 4
MIN_SPREAD_FLEET = 8
PARAMETERS = ("mass_kg", "damping_Ns_per_m", "stiffness_N_per_m")


@dataclass(frozen=True)
class BatchItem:
    """One sub-folder of the batch: its name (``id``), its input files and their SHA-256 together."""

    id: str
    folder: Path
    files: tuple[Path, ...]
    sha256: str


def _sha256(files) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode("utf-8") + b"\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


def find_items(folder) -> list[BatchItem]:
    """The items of ``folder``: each sub-folder (not hidden) that holds a record, in name order, with what it
    holds of identify.csv and measured.csv (an item without identify.csv fails when it runs, with its name)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder (a batch is a folder with one sub-folder per stage or record)")
    # (a sub-folder holding no record at all is not an item: the reports/ folder of runs started inside FOLDER)
    subs = sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith((".", "_"))
                  and any(f.name.endswith((".csv", ".csv.gz")) for f in p.iterdir() if f.is_file()))
    if not subs:
        raise InputError(f"{folder}: holds no sub-folder with a record (a batch is one sub-folder per stage, each "
                         f"with {IDENTIFY_FILE} and optionally {MEASURED_FILE})")
    items = []
    for d in subs:
        files = tuple(d / n for n in (IDENTIFY_FILE, MEASURED_FILE) if (d / n).is_file())
        items.append(BatchItem(d.name, d, files, _sha256(files)))
    return items


def item_key(item: BatchItem, options: dict, version: str) -> tuple[str, str, str, str]:
    """The store's key of an item: (its id, its inputs' SHA-256, the task's options as canonical JSON,
    nanocal's version): a changed file, option or version computes the item anew."""
    import json

    return item.id, item.sha256, json.dumps(options, sort_keys=True, default=str), version


def run_item(folder: str, reading: dict, generic: bool, task: str = "identify-diagnose") -> dict:
    """One item, in a worker: identify ``identify.csv`` from the start model (the thesis rig, or the
    generic start), diagnose ``measured.csv`` (when there is one) with the identified model, and return
    plain data: status ``done`` with the physical values, the effects and the fits, or ``failed`` with the
    one-line error the same work would have given alone."""
    from nanocal.errors import NanocalError

    t0 = time.perf_counter()
    d = Path(folder)
    try:
        out = _identify_diagnose(d, reading, generic)
        out.update(status="done", error=None)
    except NanocalError as exc:  # the inputs' own refusal: the same inputs fail the same way (kept in the store)
        out = {"status": "failed", "error": str(exc).replace("\n", " "), "inputs_failed": True}
    except (MemoryError, RecursionError) as exc:  # the item's, not the batch's: the others go on
        out = {"status": "failed", "error": f"{d.name}: {type(exc).__name__} ({exc})"}
    except Exception as exc:  # a bug shows in the item's line, never stops the batch
        out = {"status": "failed", "error": f"internal error ({type(exc).__name__}: {exc})".replace("\n", " ")}
    out["wall_s"] = time.perf_counter() - t0
    return out


def _identify_diagnose(d: Path, reading: dict, generic: bool) -> dict:
    from nanocal.analysis.diagnose import diagnose
    from nanocal.analysis.identify import identify
    from nanocal.model import default_model
    from nanocal.records import read_record

    ident = d / IDENTIFY_FILE
    if not ident.is_file():
        raise InputError(f"{d}: holds no {IDENTIFY_FILE} (each item of a batch is identified from it)")
    model = default_model()
    rec = read_record(ident, "open", generic=generic, **reading)
    fit = identify(rec, model, generic=generic)
    out = {"identify": {"fit_percent": {k: _finite(v) for k, v in fit.fit_percent.items()},
                        "physical": _physical(fit.model)},
           "physical": _physical(fit.model), "effects": [], "fit_percent": {"before": None, "after": None},
           "remaining_structured": None, "disturbances": []}
    measured = d / MEASURED_FILE
    if measured.is_file():
        rec2 = read_record(measured, "auto", generic=generic, **reading)
        dg = diagnose([rec2], fit.model, generic=generic)
        res = dg.to_dict()
        out.update(physical=_physical(dg.model),
                   effects=[{"effect": e["effect"], "params": e.get("params", {})} for e in res["effects"]],
                   fit_percent={k: _finite(res["fit_percent"].get(k)) for k in ("before", "after")},
                   remaining_structured=bool(res.get("remaining", {}).get("structured")),
                   disturbances=[x.get("disturbance", x.get("name")) for x in res.get("disturbances", [])])
    return out


def _finite(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _physical(model) -> dict:
    lin = model.linear
    return {"mass_kg": float(lin.mass_kg), "damping_Ns_per_m": float(lin.damping_Ns_per_m),
            "stiffness_N_per_m": float(lin.stiffness_N_per_m)}


# ---- the fleet -------------------------------------------------------------------------------
def fleet_view(items: list[dict]) -> dict:
    """The fleet's medians and robust spread (1.4826 MAD) of m, c, k over the finished items, and its
    outliers: a parameter whose robust z exceeds ROBUST_Z_OUTLIER (from MIN_SPREAD_FLEET finished items on), and
    any effect named on an item whose siblings (most of the fleet, from MIN_FLEET items on) have none."""
    ok = [it for it in items if it.get("status") in ("done", "stored") and it.get("physical")]
    median, spread, outliers = {}, {}, []
    for p in PARAMETERS:
        vals = np.array([it["physical"][p] for it in ok], dtype=float)
        if vals.size == 0:
            continue
        med = float(np.median(vals))
        mad = 1.4826 * float(np.median(np.abs(vals - med)))
        median[p], spread[p] = med, mad
        if len(ok) < MIN_SPREAD_FLEET:
            continue
        scale = mad if mad > 0 else max(abs(med) * 1e-9, 1e-300)
        for it in ok:
            z = (it["physical"][p] - med) / scale
            if abs(z) > ROBUST_Z_OUTLIER:
                outliers.append({"id": it["id"], "parameter": p, "value": it["physical"][p], "robust_z": float(z)})
    with_effects = [it for it in ok if it.get("effects")]
    if len(ok) >= MIN_FLEET and len(with_effects) < len(ok) / 2:  # most siblings have none: each one stands out
        for it in with_effects:
            for e in it["effects"]:
                outliers.append({"id": it["id"], "parameter": "effect", "value": e["effect"], "robust_z": None})
    return {"median": median, "spread": spread, "n_finished": len(ok), "outliers": outliers,
            "robust_z_limit": ROBUST_Z_OUTLIER, "parameter_outliers_tested": len(ok) >= MIN_SPREAD_FLEET}


@dataclass
class BatchResult:
    """A batch's items (in folder order), its fleet view, the engine it ran on and the store it used."""

    items: list[dict]
    fleet: dict
    engine: dict
    store: str | None
    task: str = "identify-diagnose"
    wall_s: float = 0.0

    @property
    def failed(self) -> list[dict]:
        return [it for it in self.items if it["status"] == "failed"]

    def to_dict(self) -> dict:
        return {"items": self.items, "fleet": self.fleet, "engine": self.engine, "store": self.store,
                "task": self.task, "wall_s": self.wall_s}

    def figures(self) -> list:
        """The fleet's spread: each of m, c, k per item, the median and the outlier limits, the outliers
        marked (FigureItem list)."""
        return fleet_figures(self.items, self.fleet)


LABELS = {"mass_kg": ("m", "kg", 1.0), "damping_Ns_per_m": ("c", "N s/m", 1.0),
          "stiffness_N_per_m": ("k", "kN/m", 1e-3)}


def fleet_figures(items: list[dict], fleet: dict) -> list:
    from nanocal.plotting import FigureItem, legend, new_figure

    ok = [it for it in items if it.get("physical")]
    if not ok:
        return []
    fig, axes = new_figure(3, 1, figsize=(8.0, 7.0), sharex=True)
    x = np.arange(len(ok))
    flagged = {(o["id"], o["parameter"]) for o in fleet.get("outliers", [])}
    effect_ids = {o["id"] for o in fleet.get("outliers", []) if o["parameter"] == "effect"}
    for ax, p in zip(axes, PARAMETERS):
        name, unit, scale = LABELS[p]
        v = np.array([it["physical"][p] for it in ok]) * scale
        ax.plot(x, v, "o", color="tab:blue", label="item")
        out = [i for i, it in enumerate(ok) if (it["id"], p) in flagged]
        if out:
            ax.plot(x[out], v[out], "o", color="tab:red", ms=9, label=f"outlier (|robust z| > {ROBUST_Z_OUTLIER:g})")
        eff = [i for i, it in enumerate(ok) if it["id"] in effect_ids]
        if eff:
            ax.plot(x[eff], v[eff], "s", mfc="none", mec="tab:orange", ms=12, label="an effect its siblings lack")
        if p in fleet.get("median", {}):
            med, sp = fleet["median"][p] * scale, fleet["spread"][p] * scale
            ax.axhline(med, color="0.3", lw=1, label="median")
            if sp > 0 and fleet.get("parameter_outliers_tested"):  # (too few items: no band, no outliers)
                ax.axhspan(med - ROBUST_Z_OUTLIER * sp, med + ROBUST_Z_OUTLIER * sp, color="0.85", zorder=0,
                           label=f"median ± {ROBUST_Z_OUTLIER:g} robust spread")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(True, alpha=0.3)
    axes[0].set_title("The fleet: each item's m, c, k" + ("" if fleet.get("parameter_outliers_tested") else
                      f" (under {MIN_SPREAD_FLEET} items: no parameter outliers tested)"))
    axes[-1].set_xticks(x, [it["id"] for it in ok], rotation=60, ha="right", fontsize=8)
    legend(axes[0], loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return [FigureItem("fleet_spread", "The fleet's spread",
                       "Each item's diagnosed mass, damping and stiffness; the line is the fleet's median, the band "
                       f"its median ± {ROBUST_Z_OUTLIER:g} robust spreads (1.4826 MAD); red: an outlier, an orange "
                       "square: an item with an effect most of its siblings do not have.", fig)]


# ---- running it ------------------------------------------------------------------------------
def _engine(workers: int | None, scheduler: str | None):
    """(client, cluster or None, engine dict): a LocalCluster of ``workers`` processes (one per core by
    default; one thread each: the kernels are compiled numba, the GIL is no help), or the scheduler at
    ``scheduler``."""
    import logging
    import os

    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"scheduler {scheduler}: cannot connect ({exc})") from None
        n = len(client.scheduler_info().get("workers", {}))
        return client, None, {"kind": "dask", "workers": n, "address": scheduler}
    n = workers if workers is not None else (os.cpu_count() or 1)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster, {"kind": "local", "workers": n, "address": None}


def check_workers(workers, scheduler=None) -> None:
    """Refuse a worker count that is not 1 to 512, and a worker count beside a scheduler."""
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1
                                or workers > 512):
        raise InputError(f"workers must be a whole number from 1 to 512, got {workers!r}", parameter="workers")
    if workers is not None and scheduler is not None:
        raise InputError("workers and scheduler both given: a local cluster of that many workers, or an existing "
                         "cluster, not both", parameter=("workers", "scheduler"))


def run_batch(folder, *, reading: dict | None = None, generic: bool = False, workers: int | None = None,
              scheduler: str | None = None, task: str = "identify-diagnose",
              lookup: Callable[[BatchItem], dict | None] | None = None,
              keep: Callable[[BatchItem, dict], None] | None = None, store: str | None = None,
              progress: Progress | None = None) -> BatchResult:
    """Run every item of ``folder`` (see the module docstring).

    reading: read_record's reading keywords for every record; generic: the records are not from the rig.
    workers / scheduler: a local cluster of that many processes, or an existing cluster's address.
    lookup(item) -> a stored result (its status becomes ``stored``; a stored refusal of the item's inputs stays
    ``failed``) or None; keep(item, result): called in this process as each item finishes (done ones, and
    those its inputs made fail: the same inputs fail again), before the next is awaited. An interruption
    (KeyboardInterrupt) cancels what is in flight and is raised again once the cluster is closed: what
    finished was handed to ``keep`` already."""
    if task not in TASKS:
        raise InputError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    check_workers(workers, scheduler)
    t0 = time.perf_counter()
    reading = dict(reading or {})
    items = find_items(folder)
    results: dict[str, dict] = {}
    todo = []
    for it in items:
        got = lookup(it) if lookup is not None else None
        if got is not None:  # a refusal of the same inputs stays a failure (status failed), taken from the store
            results[it.id] = dict(got, id=it.id, status="failed" if got.get("status") == "failed" else "stored",
                                  from_store=True)
        else:
            todo.append(it)
    engine = {"kind": "dask" if scheduler else "local", "workers": 0, "address": scheduler}
    if todo:
        engine = _map(todo, results, reading, generic, task, workers, scheduler, keep, progress, len(items))
    ordered = [_public(it.id, results[it.id]) for it in items]
    return BatchResult(ordered, fleet_view(ordered), engine, store, task, wall_s=time.perf_counter() - t0)


def _map(todo, results, reading, generic, task, workers, scheduler, keep, progress, n_items) -> dict:
    from dask.distributed import as_completed

    notify(progress, f"batch: starting {'the cluster' if scheduler is None else scheduler}", 0.0)
    client, cluster, engine = _engine(workers, scheduler)
    futures = {}
    try:
        for it in todo:
            f = client.submit(run_item, str(it.folder), reading, generic, task, pure=False,
                              key=f"nanocal-{it.id}-{it.sha256[:12]}-{time.time_ns()}")
            futures[f] = it
        done = n_items - len(todo)
        for f in as_completed(list(futures)):
            it = futures[f]
            try:
                res = f.result()
            except Exception as exc:  # the worker died under it (memory, a signal): the item's failure
                res = {"status": "failed", "error": f"{it.id}: the worker running it failed "
                                                    f"({type(exc).__name__}: {exc})".replace("\n", " "),
                       "wall_s": None}
            results[it.id] = res
            if keep is not None and (res["status"] == "done" or res.get("inputs_failed")):
                keep(it, res)
            done += 1
            notify(progress, f"batch: {it.id} {res['status']} ({done}/{n_items})", done / n_items)
    except BaseException:
        for f in futures:
            f.cancel()
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return engine


def _public(item_id: str, res: dict) -> dict:
    """An item as the JSON has it (CONTRACT: id, status, error, physical, effects, fit_percent, wall_s; more
    keys welcome)."""
    return {"id": item_id, "status": res["status"], "error": res.get("error"),
            "physical": res.get("physical"), "effects": res.get("effects", []),
            "fit_percent": res.get("fit_percent", {"before": None, "after": None}),
            "wall_s": res.get("wall_s"), "identify": res.get("identify"),
            "remaining_structured": res.get("remaining_structured"), "disturbances": res.get("disturbances", []),
            "from_store": bool(res.get("from_store", False))}
