"""Scenarios on the default gantry that an optimisation of the cyclic path is held to, bit for
bit, against its reference (the simulated-time loop's timer batching, the drive's cyclic fast
path): a plain move, a PDO remapped while moving (CiA 301 7.2.2.4), a drive cut off the bus
(the machine's fault reaction), on the bit-exact CAN link; a move on the EtherCAT-like line with
its pcap trace; and the SCARA's coupled joints out and back."""

from __future__ import annotations

import asyncio
import dataclasses
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from emulator.bench import Bench, make_bench
from emulator.machine_file import load_machine
from fieldbus.trace.pcap import EthercatPcapTrace
from master.config import (
    BusConfig,
    MachineConfig,
    default_config_path,
    parse_config,
    replace_in,
    shipped_machine_path,
)
from master.learning import default_motion
from master.machine import MachineFault

MOVE = {"X1": 0.12, "Y": 0.06}


def gantry_homed_in_place() -> MachineConfig:
    """The default gantry, homed where it stands (method 37): the boot, the SDO configuration
    and the gantry's squaring as ever, a second of simulated time less per run."""
    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
    return parse_config(data, "default gantry, homing 37")


def session(bench: Bench, scenario: Callable[[Bench], Any]) -> Any:
    """What the scenario returned, and the plant's state after it (:func:`plant_state`)."""
    m = bench.master

    async def run() -> Any:
        await m.boot()
        await m.enable()
        await m.home()
        return await scenario(bench)

    out = bench.run(run())
    return out, plant_state(bench)


def plant_state(bench: Bench) -> dict[str, tuple[float, ...]]:
    """Every drive's plant state (kernel state vector, as floats: compared exactly) and the
    coupled mechanism's: the plant, not only the frames, must be the reference's."""
    state = {name: tuple(d.sim._x.tolist()) for name, d in bench.drives.items()}
    mechanism = {id(d.machine.sim): d.machine.sim for d in bench.drives.values() if d.machine is not None}
    for k, sim in enumerate(mechanism.values()):
        xm = getattr(sim, "_xm", None)  # the gantry's beam and slider
        if xm is not None:
            state[f"mechanism{k}"] = tuple(xm.tolist())
    return state


async def plain_move(bench: Bench) -> dict[str, Any]:
    await bench.master.move(MOVE)
    return bench.master.figures()


async def default_moves(bench: Bench) -> dict[str, Any]:
    """The machine's own out-and-back (as servonet demo runs a machine without the gantry's
    moves: 40 % of each axis's travel, at a speed its loops follow within their windows)."""
    m = bench.master
    m.follow_setpoints()
    for move in default_motion(m).moves:
        await m.move(move.targets_m, v_max=move.v_max)
    return m.figures()


async def remap_while_moving(bench: Bench) -> dict[str, Any]:
    """TPDO2 of X2 remapped (torque and current actual, SYNC-driven) while the machine moves."""
    m = bench.master
    node = m.axes["X2"].node_id
    move = asyncio.ensure_future(m.move(MOVE))
    await bench.clock.sleep(0.05)
    await m.net.configure_pdo(node, "tpdo", 2, [(0x6077, 0, 16), (0x6078, 0, 16)], transmission_type=1)
    await move
    await m.move({"X1": 0.05, "Y": 0.02})
    return m.figures()


async def fault(bench: Bench) -> str:
    m = bench.master
    move = asyncio.ensure_future(m.move(MOVE))
    await bench.clock.sleep(0.1)
    bench.net.port("X2").kill("unplugged")  # type: ignore[union-attr]
    try:
        await move
    except MachineFault as exc:  # the machine's fault reaction
        await bench.clock.sleep(0.5)
        return str(exc)
    raise AssertionError("no fault")


CAN_SCENARIOS = (plain_move, remap_while_moving, fault)
CAN_SCENARIO_IDS = ("move", "remap", "fault")


def can_run(scenario: Callable[[Bench], Any]) -> tuple[list[tuple[float, int, bytes]], Any]:
    """Every frame on the CAN bus (instant, CAN-ID, data) and what the scenario returned."""
    bench = make_bench(gantry_homed_in_place(), record_frames=True)
    out = session(bench, scenario)
    frames = [(t, msg.arbitration_id, bytes(msg.data)) for t, msg in bench.frames]
    return frames, out


def ethercat_run(path: Path) -> Any:
    """The plain move on the EtherCAT-like line, its frames written to the pcap at ``path``."""
    config = dataclasses.replace(gantry_homed_in_place(), bus=BusConfig("ethercat", bitrate=100_000_000))
    trace = EthercatPcapTrace(path)
    bench = make_bench(config, traces=[trace])
    try:
        return session(bench, plain_move)
    finally:
        trace.close()


#: the SCARA's joints out and back (rad), as servonet demo moves an arm
ARM_MOVES = ({"J1": 0.4, "J2": -0.6, "J3": 0.3}, {"J1": 0.0, "J2": 0.0, "J3": 0.0})


def arm_run() -> tuple[list[tuple[float, int, bytes]], Any]:
    """The SCARA (master/machines/scara.toml: three csp joints of one planar arm on its column,
    coupled in drives.machine_sim.ArmSim) out and back on CAN: every frame, the figures and the
    plant state."""
    bench = make_bench(load_machine(shipped_machine_path("scara.toml")), record_frames=True)

    async def moves(b: Bench) -> dict[str, Any]:
        for targets in ARM_MOVES:
            await b.master.move(targets)
        return b.master.figures()

    out = session(bench, moves)
    frames = [(t, msg.arbitration_id, bytes(msg.data)) for t, msg in bench.frames]
    return frames, out
