"""Emulator speed on each bus: real-time factor of the default 3-axis machine, CAN and EtherCAT.

Run: ``.venv/bin/python -m benchmarks.bus_rtf [--repeats 3] [--homing default|37]``

The machine is ``master/machines/default_gantry.toml`` (X1, X2, Y on the coupled gantry
mechanics), once on the bit-exact simulated CAN bus (:class:`fieldbus.can.link.SimCanNetwork`,
1 Mbit/s) and once on the EtherCAT-like line (the same file with ``[bus] kind = "ethercat"``,
:class:`fieldbus.ethercat.link.EthercatLink` over emulated ESCs). Each is booted, enabled and
homed (by its own methods, or with ``--homing 37`` at the current position, to save time),
untimed; then the same gantry move (X1 0.05 -> 0.40 m with Y 0.02 -> 0.30 m, and back) is
timed. Real-time factor = simulated seconds / wall seconds of the move (higher is faster; 1 = real
time). The two buses run side by side in one process, alternately for each repeat; the best
of the repeats is shown (the least disturbed by the rest of the machine), and the median.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import statistics
import time
import tomllib

MOVES = ({"X1": 0.40, "Y": 0.30}, {"X1": 0.05, "Y": 0.02})
BUSES = ("can", "ethercat")


def machine(bus: str, homing: str):  # type: ignore[no-untyped-def]
    from master.config import BusConfig, default_config_path, parse_config, replace_in

    data = tomllib.loads(default_config_path().read_text())
    if homing != "default":
        for axis in ("X1", "X2", "Y"):
            data = replace_in(data, f"axes.{axis}.homing.method", int(homing))
    config = parse_config(data, "benchmark")
    if bus == "ethercat":
        config = dataclasses.replace(config, bus=BusConfig("ethercat", bitrate=100_000_000))
    return config


def measure(bus: str, homing: str, profile: cProfile.Profile | None = None) -> dict[str, float]:
    """Boot + home (untimed), then the timed moves: simulated s, wall s, and what the bus carried
    (``profile``, if given, runs over the timed moves alone)."""
    from emulator.bench import make_bench

    bench = make_bench(machine(bus, homing), start_positions_m={"X1": 0.05, "X2": 0.05, "Y": 0.02})
    m = bench.master

    async def prepare() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        await m.move(MOVES[1])  # to the start of the timed move

    async def moves() -> None:
        for targets in MOVES:
            await m.move(targets)

    bench.run(prepare())
    frames0 = _frames(bench)
    sim0 = bench.clock.now()
    if profile is not None:
        profile.enable()
    t0 = time.perf_counter()
    bench.run(moves())
    wall = time.perf_counter() - t0
    if profile is not None:
        profile.disable()
    sim = bench.clock.now() - sim0
    figures = m.figures()
    return {"sim_s": sim, "wall_s": wall, "rtf": sim / wall, "frames_per_cycle": (_frames(bench) - frames0)
            / (sim / bench.config.cycle_s), "fe_rms_x1_um": figures["following_error_rms_m"]["X1"] * 1e6,  # type: ignore[index]
            "overruns": float(m.stats.overruns)}


def _frames(bench) -> int:  # type: ignore[no-untyped-def]
    """Frames on the bus so far: CAN frames delivered, or Ethernet frames the EtherCAT master sent."""
    if bench.line is not None:
        return int(bench.line.bus.frames_sent)
    return int(bench.net.frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per bus (alternating)")
    parser.add_argument("--homing", default="default", help='"default" (the file\'s methods) or a method, e.g. 37')
    args = parser.parse_args()
    results: dict[str, list[dict[str, float]]] = {b: [] for b in BUSES}
    for _ in range(args.repeats):
        for bus in BUSES:
            results[bus].append(measure(bus, args.homing))
    print(f"default 3-axis gantry, 1 ms cycle: the gantry move after boot + homing, {args.repeats} runs per bus")
    print(f"{'bus':<10}{'simulated s':>12}{'best RTF':>10}{'median RTF':>12}{'us wall/cycle':>15}"
          f"{'frames/cycle':>14}{'FE rms X1':>11}")
    for bus in BUSES:
        runs = results[bus]
        best = max(runs, key=lambda r: r["rtf"])
        median = statistics.median(r["rtf"] for r in runs)
        per_cycle_us = best["wall_s"] / (best["sim_s"] / 1e-3) * 1e6
        label = "CAN" if bus == "can" else "EtherCAT"
        print(f"{label:<10}{best['sim_s']:>12.3f}{best['rtf']:>10.2f}{median:>12.2f}{per_cycle_us:>15.0f}"
              f"{best['frames_per_cycle']:>14.1f}{best['fe_rms_x1_um']:>9.1f}um")
    can, ecat = (max(r["rtf"] for r in results[b]) for b in BUSES)
    print(f"EtherCAT / CAN real-time factor: {ecat / can:.2f}")
    # issue 13's targets for this gantry (best runs): both buses at 20x real time or more, the
    # EtherCAT-like line no slower than CAN
    print(f"target 20x real time or more: {'met' if min(can, ecat) >= 20.0 else 'NOT met'}; "
          f"EtherCAT no slower than CAN: {'met' if ecat >= can else 'NOT met'}")


if __name__ == "__main__":
    main()
