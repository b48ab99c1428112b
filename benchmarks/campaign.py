"""The same fault campaign on 1 and on 2 Dask workers, side by side (issue 20).

``python -m benchmarks.campaign [--runs 40] [--workers 1 2] [--default-homing]``

Each engine runs the same campaign (same seed, so the same 40 scenarios and the same table --
checked), on the default gantry with homing on the current position (0x6098 = 37) and one
100 mm move, so that a run is a second of simulated time. Reported per engine: the campaign's
wall time, the speed-up over the first engine, and Dask's overhead per run: the campaign's
wall time times the workers, less the runs' own time (measured inside the workers), over the
runs (it includes a worker idle at the end while the other finishes its last run). Every
worker is warmed up first (imports, compiled kernels, the homed snapshot), outside the clock. What this hides: both engines share the host with whatever else runs; on a 2-core host
the 2-worker speed-up is bounded by 2 and by the other load.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from campaign.engine import Engine, table_rows
from campaign.faults import baseline, fault_tasks, limits_of
from campaign.run import execute, warm_up
from campaign.sweep import load_machine

MOVES = ({"X1": 0.10, "Y": 0.08},)


def measure(workers: int, machine: dict[str, Any], source: str, runs: int, seed: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    with Engine(workers=workers) as engine:
        start_s = time.perf_counter() - t0
        base = baseline(engine, machine, source, MOVES)
        # every worker imports the emulator, compiles the kernels and homes the machine once,
        # before the clock starts: what is timed is the runs and Dask around them
        engine.on_every_worker(warm_up, machine, source)
        tasks = fault_tasks(machine, source, runs, seed, float(base["moves_s"]),
                            limits_of(base, machine), moves=MOVES)
        t1 = time.perf_counter()
        rows = engine.map(execute, tasks)
        wall_s = time.perf_counter() - t1
    inside_s = sum(float(r["_wall_s"]) for r in rows)
    return {"workers": workers, "start_s": start_s, "wall_s": wall_s, "inside_s": inside_s,
            "overhead_per_run_s": (wall_s * workers - inside_s) / len(rows),
            "mean_run_s": inside_s / len(rows), "unsafe": sum(bool(r["unsafe"]) for r in rows),
            "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=20)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--default-homing", action="store_true",
                    help="home by the machine file's methods (slow) instead of 0x6098 = 37")
    args = ap.parse_args()
    sets = [] if args.default_homing else [f"axes.{a}.homing.method=37" for a in ("X1", "X2", "Y")]
    machine, source = load_machine(None, sets)
    results = [measure(w, machine, source, args.runs, args.seed) for w in args.workers]
    first = results[0]
    print(f"{args.runs}-run fault campaign (seed {args.seed}), default gantry, move {MOVES[0]}")
    print(f"{'workers':>8} {'cluster start':>14} {'wall':>9} {'speed-up':>9} {'mean run':>9} "
          f"{'Dask overhead/run':>18} {'unsafe':>7}")
    for r in results:
        print(f"{r['workers']:>8} {r['start_s']:>12.1f} s {r['wall_s']:>7.1f} s "
              f"{first['wall_s'] / r['wall_s']:>8.2f}x {r['mean_run_s']:>7.2f} s "
              f"{1e3 * r['overhead_per_run_s']:>15.0f} ms {r['unsafe']:>7}")
    same = all(table_rows(r["rows"]) == table_rows(first["rows"]) for r in results[1:])
    print(f"same table on every engine: {same}")


if __name__ == "__main__":
    main()
