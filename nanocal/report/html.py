"""The human-readable report of a run: one self-contained HTML page.

``render_html(run_meta, items)`` returns the page as text. Figures are embedded as base64 PNG
data, the style sheet is inline, there are no scripts and no links: the file opens from disk
with no server and can be mailed or archived as it is.

``run_meta`` is the content of run.json (see nanocal.report.run.Run.metadata), optionally with
``report_dir``. ``items`` are shown in order; each is a dict with a ``kind``:

- ``{"kind": "figure", "title", "caption", "png": bytes}`` (or ``"path"`` to a PNG file instead
  of ``"png"``; ``"file"`` is the PNG's name in the report folder, shown under the figure);
- ``{"kind": "table", "title", "columns": [...], "rows": [[...], ...], "note"}``;
- ``{"kind": "text", "title", "text"}``;
- ``{"kind": "warning", "message"}``;
- ``{"kind": "links", "title", "links": [[label, relative path], ...]}`` (to files beside the report).

Only the standard library is used.
"""

from __future__ import annotations

import base64
import html
import json
import math
import numbers
import shlex
from pathlib import Path
from typing import Any

__all__ = ["render_html", "format_cell"]

_CSS = """
:root { color-scheme: light; }
body { font-family: -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif;
       color: #1d2430; background: #ffffff; margin: 0; line-height: 1.45; }
main { max-width: 60rem; margin: 0 auto; padding: 1.5rem 1.25rem 3rem; }
h1 { font-size: 1.6rem; margin: 0 0 .2rem; }
h2 { font-size: 1.2rem; margin: 2rem 0 .6rem; padding-bottom: .2rem; border-bottom: 1px solid #d5dae1; }
h3 { font-size: 1.05rem; margin: 1.6rem 0 .5rem; }
.when { color: #5a6472; margin: 0 0 1rem; }
code, pre, .mono { font-family: "SFMono-Regular", Menlo, Consolas, "Liberation Mono", monospace;
                   font-size: .85rem; }
pre { background: #f5f7f9; border: 1px solid #e1e5ea; border-radius: 4px; padding: .75rem;
      overflow-x: auto; white-space: pre-wrap; word-break: break-word; }
table { border-collapse: collapse; margin: .4rem 0 .6rem; font-size: .92rem; }
th, td { border: 1px solid #d5dae1; padding: .3rem .6rem; text-align: left; vertical-align: top; }
th { background: #eef1f4; font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.none { color: #8a929c; }
table.meta th { width: 11rem; background: #f5f7f9; }
table.meta td { word-break: break-word; }
.hash { color: #5a6472; font-size: .78rem; }
figure { margin: 1.2rem 0 1.6rem; }
figure img { max-width: 100%; height: auto; border: 1px solid #e1e5ea; }
figcaption { margin-top: .35rem; color: #3b4452; white-space: pre-line; }
figcaption .file { color: #8a929c; font-size: .8rem; }
.note { color: #5a6472; font-size: .88rem; white-space: pre-line; }
.warning { background: #fff4d6; border: 1px solid #e8c15a; border-left: 6px solid #d99a00;
           border-radius: 4px; padding: .55rem .8rem; margin: .8rem 0; }
.warning strong { color: #8a5a00; }
.summary-warnings { margin: .6rem 0 0; padding-left: 1.2rem; }
.incomplete { background: #fde8e8; border: 1px solid #e08a8a; border-left: 6px solid #c0392b;
              border-radius: 4px; padding: .55rem .8rem; margin: .8rem 0; }
details.raw { margin: 2rem 0 0; }
details.raw summary { cursor: pointer; font-weight: 600; color: #3b4452; }
footer { margin-top: 2.5rem; color: #8a929c; font-size: .8rem; }
@media print { main { max-width: none; } figure, table { break-inside: avoid; } }
"""


def _e(value: Any) -> str:
    return html.escape("" if value is None else str(value), quote=True)


#: significant digits of a number in a report table (run.json and the folded raw JSON keep every digit)
TABLE_DIGITS = 4


def _format_real(v: float) -> str:
    """``v`` to TABLE_DIGITS significant digits: positional between 1e-4 and 1e6 (129460 -> 129500,
    0.0025152 -> 0.002515), otherwise with an exponent (1e-09, 3.142e+07)."""
    if v == 0.0:
        return "0"
    if 1e-4 <= abs(v) < 1e6:
        decimals = TABLE_DIGITS - 1 - math.floor(math.log10(abs(v)))
        r = round(v, decimals)
        if r != 0.0 and abs(r) >= 10 ** (TABLE_DIGITS - decimals):  # rounding carried into a new digit
            decimals -= 1
        return f"{r:.{max(decimals, 0)}f}"
    return f"{v:.{TABLE_DIGITS}g}"


def format_cell(value: Any) -> tuple[str, str]:
    """(escaped text, css class) of one table cell. Floats get TABLE_DIGITS (4) significant digits."""
    if value is None:
        return "—", "none"
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return _e(bool(value)), ""
    if isinstance(value, numbers.Integral):
        return _e(int(value)), "num"
    if isinstance(value, numbers.Real):
        v = float(value)
        if math.isnan(v):
            return "NaN", "num"
        if math.isinf(v):
            return ("∞" if v > 0 else "−∞"), "num"
        return _e(_format_real(v)), "num"
    if isinstance(value, numbers.Complex):
        c = complex(value)
        return _e(f"{c.real:.{TABLE_DIGITS}g}{c.imag:+.{TABLE_DIGITS}g}j"), "num"
    return _e(value), ""


def _command_line(argv: list[str]) -> str:
    argv = [str(a) for a in argv]
    if argv and "nanocal" in Path(argv[0]).name:
        argv = ["nanocal"] + argv[1:]
    elif not argv or argv[0] != "nanocal":
        argv = ["nanocal"] + argv
    return shlex.join(argv)


def _model_name(meta: dict) -> str | None:
    model = meta.get("model")
    if isinstance(model, dict):
        head = model.get("model")
        if isinstance(head, dict) and head.get("name") is not None:
            return str(head["name"])
        if model.get("name") is not None:
            return str(model["name"])
    return None


def _meta_rows(meta: dict) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    rows.append(("Command line", f"<code>{_e(_command_line(meta.get('argv') or [meta.get('command', '')]))}</code>"))
    times = _e(meta.get("started_utc"))
    if meta.get("finished_utc"):
        times += f" &rarr; {_e(meta['finished_utc'])}"
    rows.append(("Time (UTC)", times))
    if meta.get("cwd"):
        rows.append(("Working folder", f"<span class=\"mono\">{_e(meta['cwd'])}</span>"))
    if meta.get("report_dir"):
        rows.append(("Report folder", f"<span class=\"mono\">{_e(meta['report_dir'])}</span>"))
    inputs = meta.get("inputs") or []
    if inputs:
        parts = [
            f"<div><span class=\"mono\">{_e(i.get('path'))}</span><br>"
            f"<span class=\"mono hash\">sha256 {_e(i.get('sha256'))}</span></div>"
            for i in inputs
        ]
        rows.append(("Inputs", "".join(parts)))
    else:
        rows.append(("Inputs", "none"))
    name = _model_name(meta)
    if meta.get("model") is None and not meta.get("model_file"):
        model = "none"
    else:
        model = _e(name) if name else "(unnamed)"
        if meta.get("model_file"):
            model += f" — from <span class=\"mono\">{_e(meta['model_file'])}</span>"
        else:
            model += " — built-in default (no --model given)"
    rows.append(("Model", model))
    rows.append(("Seed", "none" if meta.get("seed") is None else _e(meta["seed"])))
    versions = f"nanocal {_e(meta.get('nanocal_version'))}"
    if meta.get("python"):
        versions += f", Python {_e(meta['python'])}"
    packages = meta.get("packages") or {}
    if packages:
        versions += "<br><span class=\"hash\">" + ", ".join(
            f"{_e(k)} {_e(v) if v is not None else '(not installed)'}" for k, v in packages.items()
        ) + "</span>"
    rows.append(("Software", versions))
    return rows


def _table(columns: list[str], rows: list[list[Any]]) -> str:
    out = ["<table>", "<thead><tr>" + "".join(f"<th>{_e(c)}</th>" for c in columns) + "</tr></thead>", "<tbody>"]
    for r in rows:
        cells = []
        for v in r:
            text, cls = format_cell(v)
            cells.append(f"<td class=\"{cls}\">{text}</td>" if cls else f"<td>{text}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _figure_png(item: dict) -> bytes:
    if item.get("png") is not None:
        return bytes(item["png"])
    if item.get("path") is not None:
        return Path(item["path"]).read_bytes()
    raise ValueError(f"figure {item.get('title')!r}: neither 'png' bytes nor a 'path' given")


def _render_item(item: dict, counters: dict[str, int]) -> str:
    kind = item.get("kind")
    if kind == "figure":
        counters["figure"] += 1
        data = base64.b64encode(_figure_png(item)).decode("ascii")
        title = item.get("title") or item.get("file") or "Figure"
        caption = f"<strong>Figure {counters['figure']}.</strong> {_e(title)}"
        if item.get("caption"):
            caption += f"<br>{_e(item['caption'])}"
        if item.get("file"):
            caption += f"<br><span class=\"file\">{_e(item['file'])}</span>"
        return (
            f"<figure>\n<img src=\"data:image/png;base64,{data}\" alt=\"{_e(title)}\">\n"
            f"<figcaption>{caption}</figcaption>\n</figure>"
        )
    if kind == "table":
        counters["table"] += 1
        parts = [f"<h3>Table {counters['table']}. {_e(item.get('title'))}</h3>",
                 _table(list(item.get("columns") or []), list(item.get("rows") or []))]
        if item.get("note"):
            parts.append(f"<p class=\"note\">{_e(item['note'])}</p>")
        return "\n".join(parts)
    if kind == "text":
        return f"<h3>{_e(item.get('title'))}</h3>\n<pre>{_e(item.get('text'))}</pre>"
    if kind == "warning":
        return f"<div class=\"warning\"><strong>Warning:</strong> {_e(item.get('message'))}</div>"
    if kind == "links":
        lis = "".join(f"<li><a href=\"{_e(href)}\">{_e(label)}</a></li>" for label, href in item.get("links") or [])
        return f"<h3>{_e(item.get('title'))}</h3>\n<ul>{lis}</ul>"
    raise ValueError(f"unknown report item kind {kind!r}")


def render_html(run_meta: dict, items: list) -> str:
    """The report page of one run (see the module docstring for the arguments)."""
    meta = dict(run_meta or {})
    command = str(meta.get("command") or "run")
    when = meta.get("started_utc") or ""
    out: list[str] = [
        "<!DOCTYPE html>",
        "<html lang=\"en\">",
        "<head>",
        "<meta charset=\"utf-8\">",
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">",
        f"<title>nanocal {_e(command)} — {_e(when)}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body>",
        "<main>",
        f"<h1>nanocal {_e(command)}</h1>",
        f"<p class=\"when\">Run of {_e(when)} (UTC)</p>",
    ]
    if not meta.get("complete", True):
        out.append("<div class=\"incomplete\"><strong>Incomplete run:</strong> "
                   "these results are not complete.</div>")

    warnings = meta.get("warnings") or []
    if warnings:
        n = len(warnings)
        out.append(f"<div class=\"warning\"><strong>{n} warning{'s' if n != 1 else ''}</strong>"
                   "<ul class=\"summary-warnings\">"
                   + "".join(f"<li>{_e(w)}</li>" for w in warnings) + "</ul></div>")

    # the results first, then what the run was (command, inputs, model, software), the raw JSON folded last
    if items:
        out.append("<h2>Results</h2>")
        counters = {"figure": 0, "table": 0}
        for item in items:
            out.append(_render_item(item, counters))

    out.append("<h2>Run</h2>")
    out.append("<table class=\"meta\"><tbody>")
    for label, value in _meta_rows(meta):
        out.append(f"<tr><th>{_e(label)}</th><td>{value}</td></tr>")
    out.append("</tbody></table>")

    options = meta.get("options") or {}
    if options:
        out.append("<h3>Options</h3>")
        out.append(_table(["option", "value"],
                          [[k, v if not isinstance(v, (dict, list)) else json.dumps(v)] for k, v in options.items()]))

    outputs = meta.get("outputs") or []
    if outputs:
        out.append("<h3>Files written</h3>")
        out.append("<table><thead><tr><th>file</th><th>description</th><th>sha256</th></tr></thead><tbody>")
        for o in outputs:
            out.append(f"<tr><td class=\"mono\">{_e(o.get('path'))}</td><td>{_e(o.get('description'))}</td>"
                       f"<td class=\"mono hash\">{_e(o.get('sha256') or '—')}</td></tr>")
        out.append("</tbody></table>")

    results = meta.get("results")
    text = json.dumps(results if results is not None else {}, indent=2, ensure_ascii=False, default=str)
    out.append("<details class=\"raw\"><summary>Raw results (JSON, every digit; the same as in run.json)</summary>")
    out.append(f"<pre>{_e(text)}</pre></details>")
    out.append(f"<footer>Written by nanocal {_e(meta.get('nanocal_version'))}. "
               "The same record, machine-readable, is in run.json next to this file.</footer>")
    out.append("</main>")
    out.append("</body>")
    out.append("</html>")
    return "\n".join(out) + "\n"
