"""The main job of ``servonet demo``: the default gantry machine, end to end, on simulated time.

Boot the CANopen network and configure every drive over SDO, enable, home every
axis by its CiA 402 method and square the gantry, then a time-synchronised,
jerk-limited XY move with feed-forward, and back. Printed: the following error
of every axis and the gantry's inter-axis offset (RMS and peak), the cycle
count and overruns.

Another machine file (``--config``) whose axes are not the gantry's X1 and Y runs the same
session with that machine's default motion (:func:`master.learning.default_motion`: every
independently moved axis out by 40 % of its travel and back, as ``servonet learn`` moves it),
the master's loop following the motion's set-points on cst axes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from emulator.bench import make_bench
from fieldbus.can.link import SimCanNetwork
from fieldbus.faults.link import install_on_link
from fieldbus.faults.rules import FaultPlan
from fieldbus.faults.spec import resolve_names
from fieldbus.trace.can_trace import Trace
from master.config import MachineConfig, default_config
from master.learning import default_motion
from master.machine import MachineController, MachineFault

DEMO_MOVES: tuple[dict[str, float], ...] = ({"X1": 0.40, "Y": 0.30}, {"X1": 0.05, "Y": 0.02})


def demo_moves(m: MachineController) -> list[tuple[dict[str, float], float | None]]:
    """The session's moves (targets, velocity limit): the gantry's XY moves on a machine with its
    X1 and Y, else the machine's default motion (from where the homed machine stands)."""
    if all(name in m.axes for move in DEMO_MOVES for name in move):
        return [(dict(move), None) for move in DEMO_MOVES]
    return [(dict(move.targets_m), move.v_max) for move in default_motion(m).moves]


def run_gantry_demo(config: MachineConfig | None = None, traces: list[Trace] | None = None,
                    log: Console | None = None, *, faults: FaultPlan | None = None,
                    fault_seed: int = 0) -> dict[str, Any]:
    """The demo session; ``faults`` (``--fault``) go on the CAN link layer once the machine is
    homed, with their times counted from then. A fault that stops the machine ends the moves;
    the figures are those of what ran, and ``fault`` says why."""
    config = config or default_config()
    bench = make_bench(config, traces=traces)
    m = bench.master
    say = (log.print if log is not None else (lambda *a, **k: None))
    m.on_event.append(lambda ev: say(f"[dim]{ev['t_s']:8.3f} s[/dim]  {ev['text']}"))
    if faults and not isinstance(bench.net, SimCanNetwork):
        raise ValueError("--fault acts on the CAN link layer; this machine's bus is "
                         f"{config.bus.kind!r}")

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        m.reset_figures()
        if faults:
            assert isinstance(bench.net, SimCanNetwork)
            names = {d.node_id: n for n, d in bench.drives.items()} | {m.master_node_id: "master"}
            plan = resolve_names(faults, (p.name for p in bench.net.ports), names)
            install_on_link(plan, bench.net, seed=fault_seed)
            say(f"[dim]{bench.clock.now():8.3f} s[/dim]  fault injection on: {len(plan.rules)} rule(s), "
                f"{len(plan.node_faults)} node fault(s)")
        try:
            m.follow_setpoints()  # cst axes: the master's loop plays the moves (csp: none)
            for targets, v_max in demo_moves(m):
                say(f"[dim]{bench.clock.now():8.3f} s[/dim]  move to "
                    + ", ".join(f"{k}={v:.6g} m" for k, v in targets.items()))
                await m.move(targets, v_max=v_max)
        except MachineFault:
            return  # the machine stopped itself; its reason is in the figures
        await m.shutdown()

    try:
        bench.run(session())
    finally:
        for trace in traces or ():
            trace.close()
    figures = m.figures()
    figures["machine"] = config.name
    figures["gantry"] = config.gantry is not None
    figures["simulated_s"] = bench.clock.now()
    figures["late_tpdos"] = m.stats.late_tpdos
    figures["bus_load"] = bench.net.bus_load()
    if m.fault_reason:
        figures["fault"] = m.fault_reason
    return figures


def print_figures(figures: dict[str, Any], console: Console) -> None:
    gantry = bool(figures.get("gantry", True))
    title = ("default gantry: feed-forward on, fully co-ordinated gantry" if gantry
             else f"{figures.get('machine', 'machine')}: out and back by 40 % of each axis's travel")
    table = Table(title=title)
    table.add_column("axis")
    table.add_column("following error RMS", justify="right")
    table.add_column("peak", justify="right")
    for name, rms in figures["following_error_rms_m"].items():
        table.add_row(name, f"{rms * 1e6:.1f} um", f"{figures['following_error_peak_m'][name] * 1e6:.1f} um")
    if gantry:
        table.add_row("X1 - X2", f"{figures['inter_axis_offset_rms_m'] * 1e6:.2f} um",
                      f"{figures['inter_axis_offset_peak_m'] * 1e6:.2f} um")
    console.print(table)
    console.print(f"homed: {figures['homed']}   cycles: {figures['cycles']}   overruns: {figures['overruns']}"
                  f"   simulated: {figures['simulated_s']:.2f} s   bus load: {100 * figures['bus_load']:.1f} %")
    if "fault" in figures:
        console.print(f"[bold red]machine stopped in FAULT:[/bold red] {figures['fault']}")


def write_json(figures: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
