"""Start-up of the CLI: ``servonet --help`` and ``servonet bus frame-bits`` against their floor.

Run: ``.venv/bin/python -m benchmarks.cli_startup [--runs 15] [--importtime]``

Each command is started ``--runs`` times as a fresh process (the installed ``servonet`` script
beside this interpreter, else ``python -m cli.app``); the wall time from spawn to exit and the
CPU time of the child (user + system, ``getrusage(RUSAGE_CHILDREN)``) are taken, and the
median and the fastest wall time and the median CPU time are shown. On a shared machine the CPU
time is the steadier of the two: a busy neighbour makes a start-up wait, not work more. Side by side, in the same rounds, run the
two floors no CLI can go under: the bare interpreter (``python -c pass``) and a two-command
typer app's ``--help`` (typer, click and rich, which format the help). The commands run
round-robin, so a busy neighbour on the machine slows all of them alike; the ratios to the
floors are what to compare between versions, the 0.5 s of issue 11 is the target for the
median on an idle machine.

``--importtime`` also lists the modules ``import cli.app`` spends most on
(``python -X importtime``, cumulative), the first place to look when the start-up grows.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

TARGET_S = 0.5

_TYPER_FLOOR = """
import typer
app = typer.Typer(no_args_is_help=True, add_completion=False)
@app.command()
def a(x: int = 1) -> None:
    "First."
@app.command()
def b(x: int = 1) -> None:
    "Second."
app()
"""


def servonet_argv() -> list[str]:
    script = Path(sys.executable).with_name("servonet")
    return [str(script)] if script.exists() else [sys.executable, "-m", "cli.app"]


def commands() -> dict[str, list[str]]:
    servonet = servonet_argv()
    return {
        "python -c pass": [sys.executable, "-c", "pass"],
        "typer app --help (floor)": [sys.executable, "-c", _TYPER_FLOOR, "--help"],
        "servonet --help": [*servonet, "--help"],
        "servonet bus frame-bits 0x181 37021027": [*servonet, "bus", "frame-bits", "0x181", "37021027"],
    }


def time_once(argv: list[str]) -> tuple[float, float]:
    """(wall s, CPU s) of one run of ``argv``."""
    env = {**os.environ, "COLUMNS": "100"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, check=False)
    elapsed = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed (rc {proc.returncode}):\n{proc.stderr.decode()}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return elapsed, cpu


def import_profile(top: int = 12) -> list[tuple[int, str]]:
    """(cumulative us, module) of ``import cli.app``, the largest first."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", "import cli.app"],
                          capture_output=True, text=True, check=True)
    rows = []
    for line in proc.stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _self_us, cumulative_us, name = line.removeprefix("import time:").split("|")
        rows.append((int(cumulative_us), name.rstrip()))
    return sorted(rows, reverse=True)[:top]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=15, help="starts of each command")
    parser.add_argument("--importtime", action="store_true", help="also profile `import cli.app`")
    args = parser.parse_args()
    cmds = commands()
    for argv in cmds.values():  # warm the page cache and numba's/python's byte-code caches
        time_once(argv)
    times: dict[str, list[float]] = {name: [] for name in cmds}
    cpu: dict[str, list[float]] = {name: [] for name in cmds}
    for _ in range(args.runs):
        for name, argv in cmds.items():
            wall_s, cpu_s = time_once(argv)
            times[name].append(wall_s)
            cpu[name].append(cpu_s)
    floor = statistics.median(times["typer app --help (floor)"])
    bare = statistics.median(times["python -c pass"])
    print(f"{args.runs} runs each, round-robin; wall time from spawn to exit, CPU time of the child; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"{'command':<42} {'median':>8} {'fastest':>8} {'cpu':>7} {'/ python':>9} {'/ typer':>8}")
    for name, samples in times.items():
        med = statistics.median(samples)
        print(f"{name:<42} {med * 1e3:>6.0f}ms {min(samples) * 1e3:>6.0f}ms "
              f"{statistics.median(cpu[name]) * 1e3:>5.0f}ms {med / bare:>8.1f}x {med / floor:>7.2f}x")
    for name in ("servonet --help", "servonet bus frame-bits 0x181 37021027"):
        med = statistics.median(times[name])
        verdict = "under" if med < TARGET_S else "OVER"
        print(f"{name}: median {med:.3f} s wall, {statistics.median(cpu[name]):.3f} s CPU; "
              f"{verdict} the {TARGET_S} s target (wall)")
    if args.importtime:
        print("\nimport cli.app, cumulative:")
        for us, name in import_profile():
            print(f"{us / 1e3:>8.1f} ms  {name}")


if __name__ == "__main__":
    main()
