"""The ultra-precision axis at 16 kHz: real-time factor of the model-level line and of the bus run.

Run: ``.venv/bin/python -m benchmarks.up_axis_rtf [--repeats 3] [--profile]``

The line is the chapter's fastest cutting test (5000 mm/min, 50 m/s^3, unshaped) of
``master/machines/up_axis.toml`` (emulator/reproduce/up_axis.py):

- ``model``: the master's loop code (AxisLoop, composite law) at 16 kHz on the exactly
  discretised mechanics, the drive's current loop as a lag (:func:`model_line`);
- ``bus``: the same line on the bench (:func:`bus_line`): the master's cycle over the
  EtherCAT-like bus at 62.5 us (EthercatLink, the ESC's process image, DC SYNC0), the drive's
  CiA 402 node in CST with its compiled kernel, the coupled mechanics as its load. Boot and
  enable are not timed.

Real-time factor = simulated seconds / wall seconds (1 = real time; the chapter's machine needs
>= 1). Both run side by side in one process, alternately per repeat; the best and the median of
the repeats are shown. ``--profile`` adds where a bus cycle's time goes (cProfile, by package).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from collections import defaultdict

V_M_S = 5000 / 6e4
JERK_M_S3 = 50.0


def model_rtf() -> float:
    from emulator.reproduce.up_axis import model_line, up_axis

    m = up_axis()
    t0 = time.perf_counter()
    line = model_line(m, V_M_S, JERK_M_S3, "none")
    wall = time.perf_counter() - t0
    return float(line.t_s[-1] + m.cycle_s) / wall


def bus_rtf() -> float:
    from emulator.reproduce.up_axis import bus_line, up_axis

    return bus_line(up_axis(), V_M_S, JERK_M_S3, "none").rtf


def profile_bus() -> None:
    """Where the bus run's wall time goes, by package (cumulative own time of its functions)."""
    from emulator.reproduce.up_axis import bus_line, up_axis

    m = up_axis()
    prof = cProfile.Profile()
    prof.enable()
    run = bus_line(m, V_M_S, JERK_M_S3, "none")
    prof.disable()
    stats = pstats.Stats(prof)
    by_package: dict[str, float] = defaultdict(float)
    total = 0.0
    raw = stats.stats  # type: ignore[attr-defined]
    for (path, _line, _name), (_cc, _nc, tottime, _ct, _callers) in raw.items():
        key = "other"
        for pkg in ("fieldbus/ethercat", "fieldbus/cia301", "fieldbus/cia402", "fieldbus",
                    "drives/plant", "drives", "master/controllers", "master", "emulator", "asyncio"):
            if f"/{pkg}/" in path:
                key = pkg
                break
        by_package[key] += tottime
        total += tottime
    cycles = run.simulated_s / m.cycle_s
    print(f"bus run (profiled): {cycles:.0f} cycles, {1e6 * total / cycles:.0f} us of CPU per "
          "62.5 us cycle (profiler overhead included)")
    for key, t in sorted(by_package.items(), key=lambda kv: -kv[1]):
        print(f"  {key:20s} {100 * t / total:5.1f} %  {1e6 * t / cycles:6.1f} us/cycle")
    stats.sort_stats("tottime").print_stats(15)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    model_rtf()  # warm: numba's cache, scipy, the first ruckig call
    results: dict[str, list[float]] = {"model": [], "bus": []}
    for _ in range(args.repeats):
        results["model"].append(model_rtf())
        results["bus"].append(bus_rtf())
    print("ultra-precision axis, 5000 mm/min 50 m/s^3 line at 16 kHz (62.5 us cycle)")
    print(f"{'run':8s} {'best RTF':>9s} {'median':>9s} {'us/cycle':>9s}")
    for name, rtfs in results.items():
        best = max(rtfs)
        print(f"{name:8s} {best:9.3f} {statistics.median(rtfs):9.3f} {62.5 / best:9.1f}")
    print(f"bus / model: {max(results['bus']) / max(results['model']):.3f}")
    if args.profile:
        profile_bus()


if __name__ == "__main__":
    main()
