"""What one cycle costs in machine instructions: the cyclic path against the compiled physics.

Run: ``.venv/bin/python -m benchmarks.cycle_instructions [--case NAME ...] [--jobs 2]``
(needs ``valgrind``; each case takes from a minute to several under it).

The real-time factors of ``drive_network_rtf`` and ``up_axis_rtf`` move with the host by more
than a change of the cyclic path does (here the same up-axis line ran at 0.17x and 0.26x real
time in consecutive runs), and ``cycle_cost``'s Python calls weigh a ``len()`` like a frame's
whole encoding. The instructions a run executes do neither: cachegrind counts them
(``--cache-sim=no``: the count alone), the same on every run of the same code within a few instructions
a cycle (``PYTHONHASHSEED=0``, one BLAS thread: idle OpenBLAS threads spin, and cachegrind
counted theirs too, runs 5 % apart). Each case runs twice, in processes of its own, at two lengths, and the
instructions per cycle are the difference over the difference in cycles, so that start-up,
imports, the compiled kernels' loading and the network's boot drop out:

* ``physics``: ``drive_network_rtf``'s (c), the three drives' compiled cascades alone (the
  physics floor of issue 13's first target);
* ``local``: its (b), three drives and a plain cyclic master on the in-process bus;
* ``can``: its (a), the same on the bit-exact CAN link;
* ``up-axis``: ``up_axis_rtf``'s bus line at 16 kHz (after a line of 2000 mm/min in both runs,
  one more of 5000 mm/min in the longer).

Printed: instructions per cycle for each case, and for ``local`` and ``can`` their ratio to
``physics`` (issue 13's "within 2x / 4x of the compiled cascades", in instructions rather than
wall time; the two agree as far as the instructions of both cost alike).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

#: (short run, long run) of each case: the simulated seconds, or the up-axis's line speeds
RUNS: dict[str, tuple[str, str]] = {
    "physics": ("0.2", "1.0"),
    "local": ("0.2", "0.8"),
    "can": ("0.1", "0.4"),
    "up-axis": ("2000", "2000,5000"),
}
_REFS = re.compile(r"I\s+refs:\s+([\d,]+)")


def _drive_network(run: Callable[..., object], sim_s: float) -> float:
    from benchmarks import drive_network_rtf as D

    run(sim_s)
    return (sim_s + 0.01) / D.CYCLE_S  # (_timed_run's warm-up included: the same in both runs)


def child(case: str, arg: str) -> float:
    """Run one length of ``case`` in this process; the cycles it ran."""
    from benchmarks import drive_network_rtf as D

    if case == "physics":
        D.kernel_only_rtf(float(arg))
        return float(arg) / D.CYCLE_S
    if case == "local":
        return _drive_network(D.local_bus_rtf, float(arg))
    if case == "can":
        return _drive_network(D.network_rtf, float(arg))
    if case == "up-axis":
        from benchmarks.up_axis_rtf import JERK_M_S3
        from emulator.reproduce.up_axis import bus_line, up_axis

        cycles = 0.0
        for v in arg.split(","):
            m = up_axis()
            cycles += bus_line(m, float(v) / 6e4, JERK_M_S3, "none").simulated_s / m.cycle_s
        return cycles
    raise ValueError(f"unknown case {case!r}; known: {', '.join(RUNS)}")


def instructions(case: str, arg: str) -> tuple[int, float]:
    """(instructions, cycles) of one run of ``case`` under cachegrind."""
    # one thread: OpenBLAS's idle threads spin, and cachegrind counts their instructions too
    env = dict(os.environ, PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    proc = subprocess.run(
        ["valgrind", "--tool=cachegrind", "--cache-sim=no", "--cachegrind-out-file=/dev/null",
         sys.executable, "-m", "benchmarks.cycle_instructions", "--child", case, arg],
        capture_output=True, text=True, env=env, check=False)
    refs = _REFS.search(proc.stderr)
    cycles = re.search(r"^cycles (\S+)$", proc.stdout, re.MULTILINE)
    if proc.returncode != 0 or refs is None or cycles is None:
        raise RuntimeError(f"{case} {arg}: valgrind run failed (exit {proc.returncode}):\n"
                           f"{proc.stderr[-2000:]}")
    return int(refs.group(1).replace(",", "")), float(cycles.group(1))


def per_cycle(short: tuple[int, float], long: tuple[int, float]) -> tuple[float, float]:
    """(instructions per cycle, cycles in the difference) of a case's two runs."""
    (i0, c0), (i1, c1) = short, long
    return (i1 - i0) / (c1 - c0), c1 - c0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", action="append", choices=list(RUNS),
                        help="the cases to run (default: all)")
    parser.add_argument("--jobs", type=int, default=2, help="valgrind runs at once")
    parser.add_argument("--child", nargs=2, metavar=("CASE", "ARG"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(f"cycles {child(*args.child)}")
        return
    if shutil.which("valgrind") is None:
        sys.exit("cycle_instructions needs valgrind (apt install valgrind)")
    cases = args.case or list(RUNS)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        runs = {case: [pool.submit(instructions, case, arg) for arg in RUNS[case]] for case in cases}
        got = {case: per_cycle(short.result(), long.result()) for case, (short, long) in runs.items()}
    print("instructions per cycle of the cyclic path (cachegrind, host-independent)")
    print(f"  {'case':10s} {'instructions/cycle':>20s} {'cycles':>8s}")
    for case, (ipc, n) in got.items():
        print(f"  {case:10s} {ipc:20,.0f} {n:8.0f}")
    if "physics" in got:
        floor = got["physics"][0]
        for case, target in (("local", 2.0), ("can", 4.0)):
            if case in got:
                print(f"  {case} / physics: {got[case][0] / floor:.2f} (issue 13's target <= {target:g})")


if __name__ == "__main__":
    main()
