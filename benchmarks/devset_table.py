"""The diagnosis on the development set, through the CLI in the normal workflow, as a table.

    python benchmarks/devset_table.py [--markdown]

For each case of tests/data/devset: `nanocal identify identify.csv --out m.toml`, then
`nanocal diagnose measured.csv --model m.toml --json`; prints what was named, the recovered
parameters against the truth, the fit before and after against the floor (the true model's fit,
computed as in tests/test_devset.py) and the diagnose command's wall time. The Silverbox record
is run with --generic --intersample foh.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # the repository: the tests package

from tests.analysis.test_devset import CASES, expected, floor, unpack  # noqa: E402


def cli(*args):
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "nanocal", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"nanocal {' '.join(args)} failed: {r.stderr}")
    return json.loads(r.stdout), time.perf_counter() - t


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for case in CASES:
            d = tmp / case
            d.mkdir()
            ident, meas = unpack(f"{case}/identify.csv.gz", d), unpack(f"{case}/measured.csv.gz", d)
            cli("identify", str(ident), "--out", str(d / "m.toml"), "--report-dir", str(d / "rid"), "--json")
            out, dt = cli("diagnose", str(meas), "--model", str(d / "m.toml"), "--report-dir", str(d / "rdg"), "--json")
            want = expected(case)
            found = {e["effect"]: e["params"] for e in out["effects"]}
            pairs = "; ".join(f"{k} {v:.6g} → {found.get(n, {}).get(k, float('nan')):.6g}"
                              for n, ps in want.items() for k, v in ps.items()) or "—"
            named = ", ".join(e["effect"] for e in out["effects"]) or "[]"
            rows.append((case, named, pairs, out["fit_percent"]["before"], out["fit_percent"]["after"],
                         floor(case, meas), dt))
            print(rows[-1], flush=True)
        d = tmp / "silverbox"
        d.mkdir()
        rec = unpack("silverbox/schroeder80mV.csv.gz", d)
        common = ("--generic", "--intersample", "foh", "--json")
        cli("identify", str(rec), "--out", str(d / "m.toml"), "--report-dir", str(d / "rid"), *common)
        out, dt = cli("diagnose", str(rec), "--model", str(d / "m.toml"), "--report-dir", str(d / "rdg"), *common)
        h = out["held_out"]
        silver = (", ".join(e["effect"] for e in out["effects"]) or "[]",
                  out["effects"][0]["params"] if out["effects"] else {}, h["rms_error_before"], h["rms_error_after"],
                  out["fit_percent"]["before"], out["fit_percent"]["after"], dt)
        print(silver, flush=True)
    print("\n| case | named | truth → recovered | fit before → after [%] | floor [%] | diagnose [s] |")
    print("|---|---|---|---|---|---|")
    for case, named, pairs, fb, fa, fl, dt in rows:
        print(f"| {case} | {named} | {pairs} | {fb:.3f} → {fa:.3f} | {fl:.3f} | {dt:.1f} |")
    named, params, rb, ra, fb, fa, dt = silver
    print(f"\nSilverbox: named {named} {params}; held-out RMS error {rb * 1e3:.2f} mV → {ra * 1e3:.2f} mV; "
          f"fit {fb:.2f} % → {fa:.2f} %; diagnose {dt:.1f} s")


if __name__ == "__main__":
    main()
