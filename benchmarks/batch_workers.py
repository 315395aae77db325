"""Benchmark: `nanocal batch` with 1 and with 2 workers on the same 16-stage fleet (tests/data/fleet/make_fleet.py),
no store, measured in one run (the machine's load is shared by both). Prints each wall time and their ratio.

    python benchmarks/batch_workers.py [FLEET_FOLDER]     (made in a temporary folder when not given)
"""
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "data" / "fleet"))


def main() -> None:
    import make_fleet

    import nanocal

    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp()) / "fleet"
    if not folder.exists():
        make_fleet.make(folder, 16, seed=7)
    nanocal.batch(folder, workers=1)  # warm: the kernels' cache on disk, the files in the page cache
    walls = {}
    for workers in (1, 2, 1, 2):
        t0 = time.perf_counter()
        res = nanocal.batch(folder, workers=workers)
        walls.setdefault(workers, []).append(time.perf_counter() - t0)
        assert sum(it["status"] == "done" for it in res.items) == 15
    best = {w: min(v) for w, v in walls.items()}
    print(f"1 worker: {best[1]:.1f} s, 2 workers: {best[2]:.1f} s (best of 2 each, interleaved); "
          f"speed-up {best[1] / best[2]:.2f}x")


if __name__ == "__main__":
    main()
