"""The compiled SYNC (``drives.cyclic.CompiledSync``, ``drives.cyclic_kernel.csp_sync``) is the
full path, bit for bit, over the cases it must hand back or pack differently.

Three drives behind one 1 kHz SYNC on the in-process bus, against the reference
(``DriveNode.cyclic_fast_path = False``), compared on every frame (instant, CAN-ID, data), the
plant states and every object of every dictionary:

* drive 1 with a mapping the default does not have: TPDO1 remapped (CiA 301 7.2.2.4) to the
  statusword, 0x6061 (INTEGER8) and 0x60F4 and sent every second SYNC (transmission
  type 2, 7.5.2.35), TPDO2 on (0x6062, 0x6078), RPDO2 on with 0x60B1 and a dummy entry
  (7.4.7.1, the bytes received and dropped), and the software position limits 0x607D narrow
  enough to clamp the target (CiA 402-2: statusword bit 11);
* drive 2 with a following-error window 0x6065 it leaves, so its cycle ends in a following-error
  fault (EMCY 0x8611) in mid-run: the compiled cycle hands it back to Python;
* drive 3 whose controlword drops to "switch on" and comes back to "enable operation" in
  mid-run (CiA 402-2 6.3 transitions 5 and 4: its hook acts, the compiled SYNC does not run),
  and whose FE window is written as a float for a while (the object leaves the process image,
  the path is rebuilt without it).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest

import drives.cyclic as cyclic
from benchmarks.drive_network_rtf import _bring_up as bring_up
from drives.node import DriveNode
from emulator.build import build_drives
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock
from fieldbus.host import LockstepHost, NodeHost
from fieldbus.local_bus import LocalBus
from master.config import default_config
from tests.drives import test_cyclic_fast_path as fast_path_test

NODE_IDS = (1, 2, 3)
CYCLE_S = 0.001
_RPDO1 = struct.Struct("<HiH")
_RPDO2 = struct.Struct("<iH")  # 0x60B1, then the dummy's two bytes
GANTRY_START_M = {"X1": 0.05, "X2": 0.05, "Y": 0.02}


class _Master(fast_path_test._Master):
    """The other test's master (SYNC, then RPDO1 per drive), with each drive's controlword its
    own and drive 1's RPDO2 (0x60B1 and the dummy) too."""

    def __init__(self, clock: SimClock, cpm: float) -> None:
        super().__init__(clock, cpm, cut_s=10.0)
        self.controlword = {n: 0x000F for n in NODE_IDS}

    def process(self, now_ns: int):  # type: ignore[no-untyped-def]
        out = self.sync.process(now_ns)
        if out:
            self.k += 1
            for n in NODE_IDS:
                x = 0.004 * n * (1.0 - math.cos(2.0 * math.pi * 2.0 * self.k * CYCLE_S))
                out.append(frame(0x200 + n, _RPDO1.pack(self.controlword[n], round(x * self.cpm), 30 * n)))
            out.append(frame(0x301, _RPDO2.pack(round(0.002 * self.cpm) * (self.k % 3 - 1), 0xBEEF)))
        return out


def _drives_on_a_bus(gantry: bool = False) -> tuple[SimClock, LocalBus, list[tuple[float, int, bytes]],
                                                   list[DriveNode]]:
    """Three drives booted under one LockstepHost on the in-process bus, every frame recorded;
    with ``gantry``, the default gantry's X1, X2 and Y on its coupled mechanics (MachineLink)."""
    clock = SimClock()
    bus = LocalBus(clock)
    frames: list[tuple[float, int, bytes]] = []
    bus.add_monitor(lambda msg, t: frames.append((t, msg.arbitration_id, bytes(msg.data))))
    if gantry:
        built = build_drives(default_config(), start_positions_m=GANTRY_START_M)
        drives = sorted(built.values(), key=lambda d: d.node_id)
        assert [d.node_id for d in drives] == list(NODE_IDS) and all(d.machine for d in drives)
    else:
        drives = [DriveNode(n) for n in NODE_IDS]
    host = LockstepHost(clock, [(d, bus.attach(f"drive{d.node_id}")) for d in drives])
    host.start()
    for d in drives:
        host.emit(d, d.boot(0))
    return clock, bus, frames, drives


def _snapshot(frames: list[tuple[float, int, bytes]], drives: list[DriveNode]) -> dict[str, Any]:
    return {
        "frames": frames,
        "plant": [d.sim._x.copy() for d in drives],
        "od": [{(v.index, v.subindex): v.value for v in d.od.variables()} for d in drives],
        "types": [{(v.index, v.subindex): type(v.value) for v in d.od.variables()} for d in drives],
        "states": [d.state.name for d in drives],
        "actuals": [d.actuals for d in drives],
    }


def _network() -> dict[str, Any]:
    clock, bus, frames, drives = _drives_on_a_bus()
    d1, d2, d3 = drives
    configure_pdo(d1.od, "tpdo", 1, [(0x6041, 0, 16), (0x6061, 0, 8), (0x60F4, 0, 32)],
                  transmission_type=2)
    configure_pdo(d1.od, "tpdo", 2, [(0x6062, 0, 32), (0x6078, 0, 16)], transmission_type=1)
    configure_pdo(d1.od, "rpdo", 2, [(0x60B1, 0, 32), (0x0006, 0, 16)], transmission_type=1)
    limit = round(0.0075 * d1.cpm)  # the target peaks at 0.008 m
    d1.od.find(0x607D, 1).set(-limit)
    d1.od.find(0x607D, 2).set(limit)
    d2.od.find(0x6066).set(5)  # ms
    bring_up(drives)  # operational, csp, enabled
    master = _Master(clock, d1.cpm)
    NodeHost(master, clock, bus.attach("master")).start()
    clock.advance(0.12)
    master.controlword[3] = 0x0007  # switched on: operation disabled
    clock.advance(0.03)
    master.controlword[3] = 0x000F
    clock.advance(0.05)
    d3.od.find(0x6065).set(5000.0)  # a float: out of the process image
    clock.advance(0.05)
    d3.od.find(0x6065).set(5000)
    clock.advance(0.02)
    d2.od.find(0x6065).set(40)  # counts: left at speed
    clock.advance(0.35 - clock.now())
    return _snapshot(frames, drives)


def _same(ref: dict[str, Any], new: dict[str, Any]) -> None:
    assert new["frames"] == ref["frames"]
    for a, b in zip(ref["plant"], new["plant"], strict=True):
        np.testing.assert_array_equal(a, b)
    for key in ("od", "types", "states", "actuals"):
        assert new[key] == ref[key], key


def test_the_compiled_sync_is_the_full_path(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"compiled": 0, "handed_back": 0}
    sync = cyclic.CompiledSync.sync

    def counting(self, msg, now_ns, sync_length):  # type: ignore[no-untyped-def]
        out = sync(self, msg, now_ns, sync_length)
        calls["compiled" if isinstance(out, list) and out is not cyclic._CYCLE_DONE else "handed_back"] += 1
        return out

    monkeypatch.setattr(cyclic.CompiledSync, "sync", counting)
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    ref = _network()
    assert calls == {"compiled": 0, "handed_back": 0}
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    new = _network()
    _same(ref, new)
    # the cases happened, and the compiled SYNC ran the rest
    frames = ref["frames"]
    emcy = {(cid, data[:2]) for _, cid, data in frames if 0x81 <= cid <= 0xFF}
    assert (0x82, (0x8611).to_bytes(2, "little")) in emcy  # drive 2: following error
    assert ref["states"] == ["OPERATION_ENABLED", "FAULT", "OPERATION_ENABLED"]
    tpdo1 = [data for _, cid, data in frames if cid == 0x181]
    assert len(tpdo1) == pytest.approx(350 / 2, abs=2)  # every second SYNC
    assert any(int.from_bytes(d[:2], "little") & (1 << 11) for d in tpdo1)  # clamped by 0x607D
    assert sum(1 for _, cid, _ in frames if cid == 0x281) == pytest.approx(350, abs=2)
    assert calls["compiled"] > 0.6 * 3 * 350
    assert calls["handed_back"] > 0


def test_a_float_takes_an_object_out_of_the_image_and_the_path_rebuilds() -> None:
    """ImageVariable (fieldbus.cia301.image): exact or out; the path notices (its generation)."""
    d = DriveNode(1)
    d.on_frame(NmtMaster().command(NmtCommand.START, 1), 0)
    d.od.find(0x6060).set(8)  # csp: the SYNC is compiled for it alone (CyclicPath.mode)
    path = cyclic.CyclicPath(d)
    assert path.compiled is not None and path.current()
    window = d.od.find(0x6065)
    assert d.image.slot_of(window) is not None
    window.set(123.0)
    assert d.image.slot_of(window) is None and window.value == 123.0 and type(window.value) is float
    assert not path.current()
    window.set(123)
    rebuilt = cyclic.CyclicPath(d)
    assert rebuilt.compiled is not None and d.image.slot_of(window) is not None and window.value == 123


class _JitteryMaster(_Master):
    """SYNC off its grid as a master on wall time sends it: early by up to a third of a cycle (the
    drives end a part cycle at it), late by up to a third (their cycle ended at its deadline, the
    SYNC ends none), or late by less than a plant step (the grid kept: DriveNode._on_sync)."""

    OFFSETS_US = (0, -300, 0, 40, 330, 0, -20, 10, 0, -150, 250, 3)

    def __init__(self, clock: SimClock, drives: list[DriveNode], start_m: dict[int, float]) -> None:
        super().__init__(clock, drives[0].cpm)
        self.next_ns = 1_000_000
        self.cpms = {d.node_id: d.cpm for d in drives}
        self.start_m = start_m

    def process(self, now_ns: int):  # type: ignore[no-untyped-def]
        if now_ns < self.next_ns:
            return []
        self.k += 1
        self.next_ns = (self.k + 1) * 1_000_000 + 1000 * self.OFFSETS_US[self.k % len(self.OFFSETS_US)]
        out = [frame(0x80, b"")]
        for n in NODE_IDS:
            # (drives 1 and 2 together: the gantry's X1 and X2 carry one beam)
            x = self.start_m.get(n, 0.0) \
                + 0.004 * (1 if n < 3 else 2) * (1.0 - math.cos(2.0 * math.pi * 2.0 * self.k * CYCLE_S))
            out.append(frame(0x200 + n, _RPDO1.pack(0x000F, round(x * self.cpms[n]), 30 * n)))
        return out

    def next_deadline_ns(self) -> int | None:
        return self.next_ns


def _jittery_network(gantry: bool = False) -> dict[str, Any]:
    clock, bus, frames, drives = _drives_on_a_bus(gantry)
    bring_up(drives)
    drives[1].od.find(0x6066).set(3)  # ms
    start_m = {1: GANTRY_START_M["X1"], 2: GANTRY_START_M["X2"], 3: GANTRY_START_M["Y"]} if gantry else {}
    NodeHost(_JitteryMaster(clock, drives, start_m), clock, bus.attach("master")).start()
    clock.advance(0.2)
    drives[1].od.find(0x6065).set(10)  # counts: drive 2 faults at speed (0x60F4), in some cycle
    clock.advance(0.3 - clock.now())
    return _snapshot(frames, drives)


@pytest.mark.parametrize("gantry", [False, True], ids=["standalone", "gantry"])
def test_syncs_off_the_grid_are_the_full_path(gantry: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The SYNC that ends a part cycle, none, or keeps the grid (CiA 301 7.2.5: the drive's cycle
    synchronised to the SYNC it receives), and the cycle that ends at its deadline before a late
    SYNC, compiled as the full path runs them: three drives on their own, and the default
    gantry's three on one mechanism (as the daemon runs them on wall time)."""
    import drives.cyclic_kernel as CK

    modes: dict[int, int] = {}
    call = CK.csp_sync

    def counting(*args):  # type: ignore[no-untyped-def]
        mode, at_sync = args[-4], args[-1]  # (csp_sync's mode, ..., sync)
        if at_sync:
            modes[mode] = modes.get(mode, 0) + 1
        else:
            modes[-1] = modes.get(-1, 0) + 1  # a cycle ended at its deadline
        return call(*args)

    monkeypatch.setattr(CK, "csp_sync", counting)
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    ref = _jittery_network(gantry)
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    new = _jittery_network(gantry)
    _same(ref, new)
    assert ref["states"][1] == "FAULT"  # (on the gantry, its partner's reaction may follow)
    # every kind of SYNC came, and went through the compiled call
    cycle = CK.CYCLE_PLANT_DONE if gantry else CK.CYCLE_KERNEL  # (the mechanism advanced in Python)
    assert modes.get(cycle, 0) > 300 and modes.get(CK.CYCLE_NONE, 0) > 50 and modes.get(-1, 0) > 50
    sync_times = [t for t, cid, _ in ref["frames"] if cid == 0x80]
    assert min(b - a for a, b in zip(sync_times, sync_times[1:], strict=False)) < 0.0008


def test_a_pickled_drive_packs_its_tpdos_from_its_own_image() -> None:
    """A campaign runs from a pickled snapshot of the homed machine (campaign.run.snapshot): the
    restored drive's compiled SYNC packs its TPDO from the restored image, not from a copy."""
    import pickle

    from campaign.run import snapshot

    clock, bus, frames, drives = _drives_on_a_bus()
    bring_up(drives)
    NodeHost(_JitteryMaster(clock, drives, {}), clock, bus.attach("master")).start()
    clock.advance(0.05)
    copy = pickle.loads(snapshot(drives[0]))
    compiled = copy._cyclic.compiled
    assert compiled is not None
    for _, payload in compiled.tx_payloads:
        assert payload.obj is compiled.tx
    assert compiled.call.args[0] is copy.image.values and copy._v_pos._cells.obj is copy.image.values
