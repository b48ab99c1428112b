"""The drive's compiled SYNC behind an ESC (drives.cyclic.EscCompiledSync) against the full path.

Behind an EtherCAT ESC a drive's cycle is the ESC's (ETG.1000.6: the SM2 buffer's outputs taken
over, the inputs packed into SM3 for the next LRD) at each SYNC0 pulse, in the order a CANopen
drive runs its SYNC (CiA 301 7.2.2.2: the cycle, the synchronous RPDOs applied, the TPDOs
sampled). The compiled call stands in for the drive's SYNC, the ESC's apply and its pack in one;
it must change nothing the line carries. Here against the full path (``DriveNode.cyclic_fast_path
= False``): the Ethernet frames as captured (bytes and instants), the drive's state and its
objects, through enable in csp, a ramp of targets, a remap of the TxPDO in PRE-OP (0x1A00,
ETG.1000.6 5.6.7.4) and the ramp again on the new layout; and a mapping it must leave to the
ESC (the modes of operation 0x6060 in the RxPDO, whose hook the compiled call does not run).
In cyclic synchronous torque too (0x6060 = 10, CiA 402-2 6.2: the up-axis's drives), whose
plant runs in Python before the compiled rest of the cycle: on the kernel's cycle, and on the
up-axis's coupled mechanics (drives.machine_sim.UpAxisSim), through a torque sine and a
controlword that disables the drive and enables it again.
"""

from __future__ import annotations

import io
import math
import struct
from collections.abc import Callable
from typing import Any

import pytest

import drives.cyclic as cyclic
from drives.machine_sim import UpAxisSim
from drives.node import DriveConfig, DriveNode
from fieldbus.clock import SimClock
from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.dc import JitterModel
from fieldbus.ethercat.master import EthercatMaster
from fieldbus.ethercat.node_host import SlaveNodeHost
from fieldbus.trace.pcap import EthernetPcapWriter
from tests.ethercat.test_csp_gaps import (
    CYCLE_S,
    RXPDO,
    TXPDO,
    enable_in_csp,
    to_op_in_csp,
    to_preop,
)

MODES_OF_OPERATION = 0x6060


def _default(cw: int, target: int) -> bytes:
    return RXPDO.pack(cw, target, 0)


def _with_mode(cw: int, target: int) -> bytes:
    return struct.pack("<Hib", cw, target, 8)


def _entry(index: int, sub: int, bits: int) -> bytes:
    return struct.pack("<I", index << 16 | sub << 8 | bits)


async def _remap(m: EthercatMaster, mapping: int, entries: list[bytes]) -> None:
    """ETG.1000.6 5.6.7.4 in PRE-OP: the count 0, the entries, the count; then SAFE-OP and OP
    (an assignment 0x1C1x as a mapping 0x16xx/0x1Axx)."""
    await m.request_state(AlState.PRE_OP)
    await m.sdo_download(0, mapping, 0, b"\x00")
    for k, e in enumerate(entries, start=1):
        await m.sdo_download(0, mapping, k, e)
    await m.sdo_download(0, mapping, 0, bytes([len(entries)]))
    await m.configure_process_data()
    await m.request_state(AlState.SAFE_OP)
    await m.request_state(AlState.OP)


def _line(*, remap_tx: bool = False, rx_with_mode: bool = False, jitter_ns: float = 0.0,
          recompile_at: int | None = None) -> dict[str, Any]:
    clock = SimClock()
    pcap = io.BytesIO()
    bus = EthercatBus(clock, trace=EthernetPcapWriter(pcap))
    drive = DriveNode(4, DriveConfig(start_position_m=0.02))
    host = SlaveNodeHost(drive, clock, jitter=JitterModel(sigma_ns=jitter_ns, seed=5))
    bus.attach(host.slave)
    host.start()
    m = EthercatMaster(bus)
    inputs: list[bytes] = []

    async def ramp(start: int, n: int, pack: Callable[[int, int], bytes] = _default) -> None:
        for k in range(n):
            if k == recompile_at:
                # the ESC's image compiled again in OP, the maps as they were (new lists of the
                # same maps): nothing in the CANopen device changes with it
                host.slave._compile_process_image()
            m.output_image(0)[:] = pack(0x0F, start + 9 * k)
            await m.run_cyclic(CYCLE_S, 1)
            inputs.append(bytes(m.input_image(0)))

    async def main() -> None:
        if rx_with_mode:
            # the modes of operation mapped in place of the torque offset, as many masters map
            # it (0x1600:03 re-written before the first OP)
            await to_preop(m)
            await m.sdo_download(0, 0x1600, 0, b"\x00")
            await m.sdo_download(0, 0x1600, 3, _entry(MODES_OF_OPERATION, 0, 8))
            await m.sdo_download(0, 0x1600, 0, b"\x03")
            await to_op_in_csp(m)
            await ramp(await _enable(m, _with_mode), 150, _with_mode)
            return
        if not remap_tx:
            await ramp(await enable_in_csp(m), 300)
            return
        # in OP on the first layout, the drive not enabled yet (its compiled SYNC built on it,
        # and handing every cycle back: not in operation enabled); then a second TxPDO assigned
        # in PRE-OP (0x1C13 = 0x1A00, 0x1A01: the velocity and following error actual after
        # the first eight bytes; no mapping record changes, so nothing in the CANopen device
        # does), the drive enabled where it stands and the ramp run on the new layout
        await to_preop(m)
        await to_op_in_csp(m)
        for _ in range(20):
            await m.run_cyclic(CYCLE_S, 1)
            inputs.append(bytes(m.input_image(0)))
        await _remap(m, 0x1C13, [struct.pack("<H", 0x1A00), struct.pack("<H", 0x1A01)])
        here = struct.unpack("<i", await m.sdo_upload(0, 0x6064, 0))[0]
        for cw in (0x06, 0x07, 0x0F):
            m.output_image(0)[:] = RXPDO.pack(cw, here, 0)
            await m.run_cyclic(CYCLE_S, 4)
        await ramp(here, 280)

    clock.run(main())
    od = drive.od
    return {"pcap": pcap.getvalue(), "inputs": inputs, "state": drive.sm.state,
            "truth": drive.sim.truth().motor_position_m,
            "objects": [od.get(i) for i in (0x6041, 0x6064, 0x606C, 0x6077, 0x607A)],
            "assigned": [od.get(0x1C13, k) for k in range(1, int(od.get(0x1C13, 0)) + 1)]}


async def _enable(m: EthercatMaster, pack: Callable[[int, int], bytes]) -> int:
    """The drive enabled in OP where it stands (its position in the inputs' first PDO)."""
    await m.run_cyclic(CYCLE_S, 3)
    start: int = TXPDO.unpack(bytes(m.input_image(0)))[1]
    for cw in (0x06, 0x07, 0x0F):
        m.output_image(0)[:] = pack(cw, start)
        await m.run_cyclic(CYCLE_S, 4)
    return start


def _counting(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    calls = {"taken": 0, "built": 0}
    delivered = cyclic.EscCompiledSync._delivered
    build = cyclic.EscCompiledSync.build_behind.__func__  # type: ignore[attr-defined]

    def counting(self, msg, now_ns, sync_length):  # type: ignore[no-untyped-def]
        calls["taken"] += 1
        return delivered(self, msg, now_ns, sync_length)

    def counting_build(cls, path, offer, hook_lists):  # type: ignore[no-untyped-def]
        calls["built"] += 1
        return build(cls, path, offer, hook_lists)

    monkeypatch.setattr(cyclic.EscCompiledSync, "_delivered", counting)
    monkeypatch.setattr(cyclic.EscCompiledSync, "build_behind", classmethod(counting_build))
    return calls


def _both(monkeypatch: pytest.MonkeyPatch, **kw: Any) -> tuple[dict[str, Any], dict[str, Any], dict[str, int]]:
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    ref = _line(**kw)
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    calls = _counting(monkeypatch)
    new = _line(**kw)
    return ref, new, calls


def test_a_ramp_and_a_txpdo_remapped_in_preop_are_the_references(monkeypatch: pytest.MonkeyPatch) -> None:
    ref, new, calls = _both(monkeypatch, remap_tx=True)
    taken = calls["taken"]
    assert len(ref["pcap"]) > 50_000
    assert new["pcap"] == ref["pcap"]
    assert new == ref
    # the assignment took effect: 16 bytes of inputs, the velocity actual 0x606C after the first
    # PDO at the ramp's speed (9 counts a 1 ms cycle: 9000 counts/s, within its quantisation)
    assert ref["assigned"] == [0x1A00, 0x1A01]
    assert len(ref["inputs"][0]) == 8 and len(ref["inputs"][-1]) == 16
    speeds = [struct.unpack_from("<i", b, 8)[0] for b in ref["inputs"][100:]]
    assert abs(sum(speeds) / len(speeds) - 9000) < 1000
    # and the compiled cycle, built on the first layout, was built again on the new one and
    # took the ramp's cycles (none are taken before the drive is enabled)
    assert taken > 250


def test_the_steady_ramp_is_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    ref, new, calls = _both(monkeypatch)
    assert new == ref
    assert calls["taken"] > 280


@pytest.mark.parametrize("jitter_ns", [500.0, 20_000.0])
def test_a_jittered_sync0_is_the_reference(jitter_ns: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """SYNC0 off the drive's grid (the ESC's output jitter, ``JitterModel``): early pulses end a
    part cycle, late ones a cycle ended at its deadline; the compiled call takes what it can."""
    ref, new, calls = _both(monkeypatch, jitter_ns=jitter_ns)
    assert new == ref
    assert calls["taken"] > 100


def test_an_image_compiled_again_rebuilds_the_compiled_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    """The ESC's maps replaced with the device's routing as it was (EscCompiledSync._rx sees
    other map lists): the cycle after it is the ESC's own, the next ones compiled again."""
    ref, new, calls = _both(monkeypatch, recompile_at=100)
    assert new == ref
    assert calls["built"] == 2
    assert calls["taken"] > 280


def test_a_mapping_the_compiled_cycle_leaves_to_the_esc_is_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    ref, new, calls = _both(monkeypatch, rx_with_mode=True)
    taken = calls["taken"]
    assert new == ref
    # 0x6060 in the RxPDO: its hook (a mode change, CiA 402-2 6.3) is not one the compiled call
    # runs, so every cycle is applied and packed by the ESC
    assert taken == 0
    assert ref["state"].name == "OPERATION_ENABLED"


def _cst_line(*, own_advance: bool, jitter_ns: float = 0.0) -> dict[str, Any]:
    """The drive in cst behind its ESC: the torque offset of the RxPDO (0x60B2, the third
    object: the force a cst drive adds to its target torque) a sine, the drive disabled at
    cycle 120 (controlword 0x07: switched on, CiA 402-2 6.3) and enabled again at 160."""
    from emulator.reproduce.up_axis import up_axis

    clock = SimClock()
    pcap = io.BytesIO()
    bus = EthercatBus(clock, trace=EthernetPcapWriter(pcap))
    drive = DriveNode(4, DriveConfig(start_position_m=0.02))
    if own_advance:
        drive.sim = UpAxisSim(drive.sim.config, up_axis().params, position_m=0.02)
    host = SlaveNodeHost(drive, clock, jitter=JitterModel(sigma_ns=jitter_ns, seed=7))
    bus.attach(host.slave)
    host.start()
    m = EthercatMaster(bus)
    inputs: list[bytes] = []

    async def main() -> None:
        await to_preop(m)
        await m.sdo_download(0, MODES_OF_OPERATION, 0, struct.pack("<b", 10))
        await m.configure_process_data()
        await m.configure_dc()
        await m.configure_sync0(CYCLE_S)
        await m.request_state(AlState.SAFE_OP)
        await m.request_state(AlState.OP)
        await m.run_cyclic(CYCLE_S, 3)
        for cw in (0x06, 0x07, 0x0F):
            m.output_image(0)[:] = RXPDO.pack(cw, 0, 0)
            await m.run_cyclic(CYCLE_S, 4)
        for k in range(260):
            cw = 0x07 if 120 <= k < 160 else 0x0F
            m.output_image(0)[:] = RXPDO.pack(cw, 0, round(25 * math.sin(2 * math.pi * k / 50)))
            await m.run_cyclic(CYCLE_S, 1)
            inputs.append(bytes(m.input_image(0)))

    clock.run(main())
    od = drive.od
    return {"pcap": pcap.getvalue(), "inputs": inputs, "state": drive.sm.state,
            "x": drive.sim._x.tolist(),
            "mechanics": drive.sim.up_axis.x.tolist() if own_advance else None,
            "objects": [od.get(i) for i in (0x6041, 0x6064, 0x606C, 0x6077, 0x6078)]}


@pytest.mark.parametrize("own_advance", [False, True], ids=["kernel", "up-axis-mechanics"])
def test_a_drive_in_cst_is_the_reference(own_advance: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    ref = _cst_line(own_advance=own_advance)
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    calls = _counting(monkeypatch)
    new = _cst_line(own_advance=own_advance)
    assert len(ref["pcap"]) > 50_000
    assert new == ref
    assert ref["state"].name == "OPERATION_ENABLED"
    # the force actual 0x6077 followed the sine (and the drive moved)
    torques = [struct.unpack_from("<h", b, 6)[0] for b in ref["inputs"]]
    assert max(torques) > 10 and min(torques) < -10
    # the cycles in operation enabled compiled (220 of 260: not the 40 switched on)
    assert 200 < calls["taken"] <= 230


@pytest.mark.parametrize("jitter_ns", [500.0, 20_000.0])
def test_a_drive_in_cst_under_a_jittered_sync0_is_the_reference(jitter_ns: float,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """cst off the drive's grid (the ESC's SYNC0 output jitter), on the up-axis's mechanics: early
    pulses end a part cycle through the sim's own advance, late ones follow a cycle ended at its
    deadline (the full path's); the compiled call takes what it can."""
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    ref = _cst_line(own_advance=True, jitter_ns=jitter_ns)
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    calls = _counting(monkeypatch)
    new = _cst_line(own_advance=True, jitter_ns=jitter_ns)
    assert new == ref
    assert ref["state"].name == "OPERATION_ENABLED"
    assert calls["taken"] > 100
