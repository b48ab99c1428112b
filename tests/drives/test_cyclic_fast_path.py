"""The drive's cyclic fast path (``drives.cyclic``) is an optimisation, not a second model: with
it, every frame on the bus (instant, CAN-ID, data), every drive's plant state and object
dictionary, and the machine's figures are bit-identical to the full path's
(``DriveNode.cyclic_fast_path = False``, the reference). Checked on three drives behind one 1 kHz
SYNC on the in-process bus (CiA 301 7.2.5 SYNC, 7.2.2 PDO), with an RPDO remapped in mid-run
(CiA 301 7.2.2.4; the master's frames then too long: EMCY 0x8220, 7.2.2.3) and a drive's
set-points cut off (the set-point loss fault, EMCY 0x8250, and its quick-stop reaction, CiA
402-2 6.3); and on the default gantry over the bit-exact CAN link and the EtherCAT-like line,
whose drives are the members of one coupled mechanism (``member_csp_cycle``: a plain move, a
TPDO remapped while it moves, a drive cut off).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drives.axis_sim import LoopConfig, SensorConfig, ServoAxisConfig
from drives.node import DriveConfig, DriveNode
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.cia301.service import frame
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import SimClock
from fieldbus.host import LockstepHost, NodeHost
from fieldbus.local_bus import LocalBus
from tests.fieldbus import equivalence_scenarios as scenarios

NODE_IDS = (1, 2, 3)
CYCLE_S = 0.001
_RPDO = struct.Struct("<HiH")
_RPDO_CST = struct.Struct("<Hih")
CST = 10  # 0x6060: cyclic synchronous torque (CiA 402-2 6.2)
CSP = 8


class _Master:
    """SYNC plus one csp set-point per drive per cycle; drive 3's set-points stop at ``cut_s``.
    With ``torque``, for drives in cst: the RPDO's third object (0x60B2, the torque offset, the
    force a cst drive adds to its target torque 0x6071) a sine of zero mean, in per mille."""

    def __init__(self, clock: SimClock, cpm: float, cut_s: float, torque: bool = False) -> None:
        self.clock = clock
        self.sync = SyncProducer(period_s=CYCLE_S)
        self.cpm = cpm
        self.cut_ns = round(cut_s * 1e9)
        self.k = 0
        self.torque = torque

    def accepts(self, cob_id: int) -> bool:
        return False

    def on_frame(self, msg, now_ns):  # type: ignore[no-untyped-def]
        return []

    def process(self, now_ns: int):  # type: ignore[no-untyped-def]
        out = self.sync.process(now_ns)
        if out:
            self.k += 1
            out += [frame(0x200 + n, self._rpdo(n)) for n in NODE_IDS if n != 3 or now_ns < self.cut_ns]
        return out

    def _rpdo(self, n: int) -> bytes:
        if self.torque:
            return _RPDO_CST.pack(0x000F, self._target(n),
                                  round(30 * n * math.sin(2.0 * math.pi * 4.0 * self.k * CYCLE_S)))
        return _RPDO.pack(0x000F, self._target(n), 40 * n)

    def _target(self, n: int) -> int:
        x = 0.005 * n * (1.0 - math.cos(2.0 * math.pi * 1.5 * self.k * CYCLE_S))
        return round(x * self.cpm)

    def next_deadline_ns(self) -> int | None:
        return self.sync.next_deadline_ns()


def _network(cut_s: float, remap_at_s: float | None, *, up_axis_z: bool = False,
             mode: int = CSP) -> dict[str, Any]:
    clock = SimClock()
    bus = LocalBus(clock)
    frames: list[tuple[float, int, bytes]] = []
    bus.add_monitor(lambda msg, t: frames.append((t, msg.arbitration_id, bytes(msg.data))))
    # drive 2 reads a load encoder (0x60E4:01 published too), drive 3 watches its set-points
    load_scale = SensorConfig(load_encoder_counts_per_m=2e6, position_noise_m=2e-7, seed=11)
    configs = {1: DriveConfig(), 2: DriveConfig(axis=dataclasses.replace(ServoAxisConfig(), sensors=load_scale)),
               3: DriveConfig(setpoint_loss_cycles=3)}
    if up_axis_z:
        # one plant step per cycle, as the up-axis's Z at 16 kHz: the kernel's cycle is then the
        # same length as the cycle the fast path would run in its place
        configs[1] = DriveConfig(axis=ServoAxisConfig(loops=LoopConfig(
            current_rate_hz=1000.0, velocity_rate_hz=1000.0, position_rate_hz=1000.0,
            current_bandwidth_hz=150.0, velocity_bandwidth_hz=30.0, position_bandwidth_hz=8.0)))
    drives = [DriveNode(n, configs[n]) for n in NODE_IDS]
    if up_axis_z:
        # drive 1 on the up-axis's coupled mechanics (base, guide), stepped in the sim's own advance
        from drives.machine_sim import UpAxisSim
        from emulator.reproduce.up_axis import up_axis

        drives[0].sim = UpAxisSim(drives[0].sim.config, up_axis().params, position_m=0.0)
    host = LockstepHost(clock, [(d, bus.attach(f"drive{d.node_id}")) for d in drives])
    host.start()
    for d in drives:
        host.emit(d, d.boot(0))
    nmt = NmtMaster()
    for d in drives:
        d.on_frame(nmt.command(NmtCommand.START, d.node_id), 0)
        d.od.find(0x6060).set(mode)
        for cw in (0x06, 0x07, 0x0F):
            d.od.find(0x6040).set(cw)
    master = _Master(clock, drives[0].cpm, cut_s, torque=mode == CST)
    NodeHost(master, clock, bus.attach("master")).start()
    if remap_at_s is not None:
        clock.advance(remap_at_s)
        # RPDO1 of drive 2 without the torque offset: the master's 8 bytes are then too many
        configure_pdo(drives[1].od, "rpdo", 1, [(0x6040, 0, 16), (0x607A, 0, 32)], transmission_type=1)
    clock.advance(0.4 - clock.now())
    return {
        "frames": frames,
        "plant": [d.sim._x.copy() for d in drives],
        "od": [{(v.index, v.subindex): v.value for v in d.od.variables()} for d in drives],
        "states": [d.state.name for d in drives],
        "actuals": [d.actuals for d in drives],
        "mechanics": drives[0].sim.up_axis.x.copy() if up_axis_z else None,  # type: ignore[attr-defined]
    }


def _compare(ref: dict[str, Any], new: dict[str, Any]) -> None:
    assert new["frames"] == ref["frames"]
    for a, b in zip(ref["plant"], new["plant"], strict=True):
        np.testing.assert_array_equal(a, b)
    assert new["od"] == ref["od"]
    assert new["states"] == ref["states"]
    assert new["actuals"] == ref["actuals"]
    np.testing.assert_array_equal(new["mechanics"], ref["mechanics"])


def _both(run: Callable[[], Any], monkeypatch: pytest.MonkeyPatch) -> tuple[Any, Any]:
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    ref = run()
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    return ref, run()


def test_three_drives_steady_state_are_the_references(monkeypatch: pytest.MonkeyPatch) -> None:
    ref, new = _both(lambda: _network(cut_s=10.0, remap_at_s=None), monkeypatch)
    _compare(ref, new)
    assert len(ref["frames"]) > 2700  # SYNC + 3 RPDO + 3 TPDO per cycle
    assert ref["states"] == ["OPERATION_ENABLED"] * 3


def test_remap_and_setpoint_loss_are_the_references(monkeypatch: pytest.MonkeyPatch) -> None:
    ref, new = _both(lambda: _network(cut_s=0.25, remap_at_s=0.1), monkeypatch)
    _compare(ref, new)
    emcy = {(cid, data[:2]) for _, cid, data in ref["frames"] if 0x81 <= cid <= 0xFF}
    assert (0x82, (0x8220).to_bytes(2, "little")) in emcy  # drive 2: RPDO length exceeded
    assert (0x83, (0x8250).to_bytes(2, "little")) in emcy  # drive 3: its set-points lost
    assert ref["states"][0] == "OPERATION_ENABLED"
    assert ref["states"][2] != "OPERATION_ENABLED"


def test_the_fast_path_runs_in_the_steady_regime(monkeypatch: pytest.MonkeyPatch) -> None:
    """Not a vacuous equivalence: the steady cycles do go through the fast path."""
    import drives.cyclic as cyclic

    calls = {"sync": 0, "cycle": 0}
    on_sync, csp_cycle, compiled = cyclic.CyclicPath.on_sync, cyclic.csp_cycle, cyclic.CompiledSync.sync

    def counting_sync(self, msg, now_ns):  # type: ignore[no-untyped-def]
        out = on_sync(self, msg, now_ns)
        calls["sync"] += out is not None
        return out

    def counting_cycle(node, dt_ns):  # type: ignore[no-untyped-def]
        done = csp_cycle(node, dt_ns)
        calls["cycle"] += done
        return done

    def counting_compiled(self, msg, now_ns, sync_length):  # type: ignore[no-untyped-def]
        out = compiled(self, msg, now_ns, sync_length)
        calls["cycle"] += out is not None  # (the cycle ran, compiled: drives.cyclic_kernel)
        return out

    monkeypatch.setattr(cyclic.CyclicPath, "on_sync", counting_sync)
    monkeypatch.setattr("drives.node.csp_cycle", counting_cycle)
    monkeypatch.setattr(cyclic.CompiledSync, "sync", counting_compiled)
    _network(cut_s=10.0, remap_at_s=None)
    assert calls["sync"] > 0.95 * 3 * 400
    assert calls["cycle"] > 0.95 * 3 * 400


@pytest.mark.parametrize("scenario", scenarios.CAN_SCENARIOS, ids=scenarios.CAN_SCENARIO_IDS)
def test_gantry_on_can_is_the_reference(scenario: Callable[..., Any], monkeypatch: pytest.MonkeyPatch) -> None:
    (frames_ref, out_ref), (frames, out) = _both(lambda: scenarios.can_run(scenario), monkeypatch)
    assert len(frames_ref) > 1000
    assert frames == frames_ref
    assert out == out_ref


def test_gantry_on_ethercat_is_the_reference(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    paths = iter((tmp_path / "ref.pcap", tmp_path / "new.pcap"))
    out_ref, out = _both(lambda: scenarios.ethercat_run(next(paths)), monkeypatch)
    assert out == out_ref
    ref, new = (tmp_path / "ref.pcap").read_bytes(), (tmp_path / "new.pcap").read_bytes()
    assert len(ref) > 100_000
    assert new == ref


def test_the_fast_path_is_built_once_on_ethercat(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Behind an ESC the node host hands the drive its SYNC at SYNC0 and nothing asks the
    device's acceptance filter: the path is still built once per routing, not once per SYNC,
    and the steady cycles take it."""
    import drives.cyclic as cyclic

    calls = {"built": 0, "fast": 0, "full": 0}
    init, on_sync = cyclic.CyclicPath.__init__, cyclic.CyclicPath.on_sync

    def counting_init(self, node):  # type: ignore[no-untyped-def]
        calls["built"] += 1
        init(self, node)

    def counting_sync(self, msg, now_ns):  # type: ignore[no-untyped-def]
        out = on_sync(self, msg, now_ns)
        calls["fast" if out is not None else "full"] += 1
        return out

    monkeypatch.setattr(cyclic.CyclicPath, "__init__", counting_init)
    monkeypatch.setattr(cyclic.CyclicPath, "on_sync", counting_sync)
    scenarios.ethercat_run(tmp_path / "line.pcap")
    assert calls["fast"] > 1000
    assert calls["fast"] > 0.9 * (calls["fast"] + calls["full"])
    # a few builds per drive (the routing at boot and NMT start, the mode of operation set to
    # csp: CyclicPath.mode), none per SYNC
    assert calls["built"] < 20


def test_a_sim_with_its_own_advance_is_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """A sim whose advance does more than the kernel's cycle (the up-axis's Z, whose coupled
    base and guide step with every plant step: drives.machine_sim.UpAxisSim) in csp: the fast
    cycle, which calls the kernel itself, must leave it to its own advance."""
    ref, new = _both(lambda: _network(cut_s=10.0, remap_at_s=None, up_axis_z=True), monkeypatch)
    _compare(ref, new)
    assert abs(float(ref["mechanics"][1])) > 0.0  # the base moved: the mechanics did step
    # (on mechanics it was not tuned for, drive 1 ends in its following-error reaction, both
    # ways; the kernel's cycle in place of the sim's advance diverged long before: 2 mm apart)
    assert ref["states"][0] == "FAULT_REACTION_ACTIVE"


def test_the_gantry_members_take_the_fast_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    """Not a vacuous equivalence: on the coupled gantry (drives.node.MachineLink) the steady csp
    cycles of X1, X2 and Y go through drives.cyclic.member_csp_cycle, or its part in the
    compiled SYNC (CompiledSync), one kernel call per advance for the three."""
    calls = {"fast": 0, "full": 0}
    import drives.cyclic as cyclic

    member_cycle, compiled = cyclic.member_csp_cycle, cyclic.CompiledSync.sync

    def counting(node, dt_ns):  # type: ignore[no-untyped-def]
        done = member_cycle(node, dt_ns)
        calls["fast" if done else "full"] += 1
        return done

    def counting_compiled(self, msg, now_ns, sync_length):  # type: ignore[no-untyped-def]
        out = compiled(self, msg, now_ns, sync_length)
        calls["fast"] += out is not None
        return out

    monkeypatch.setattr("drives.node.member_csp_cycle", counting)
    monkeypatch.setattr(cyclic.CompiledSync, "sync", counting_compiled)
    scenarios.can_run(scenarios.plain_move)
    assert calls["fast"] > 1000  # three drives through the move
    assert calls["fast"] > 0.9 * (calls["fast"] + calls["full"])


def test_the_arm_on_can_is_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """Another coupled mechanism than the gantry: the SCARA's three csp joints on one planar arm
    (drives.machine_sim.ArmSim), out and back: frames, figures and plant state as the full
    path's, and the joints' cycles do take member_csp_cycle (or the compiled SYNC)."""
    import drives.cyclic as cyclic

    calls = {"fast": 0}
    member_cycle, compiled = cyclic.member_csp_cycle, cyclic.CompiledSync.sync

    def counting(node, dt_ns):  # type: ignore[no-untyped-def]
        done = member_cycle(node, dt_ns)
        calls["fast"] += done
        return done

    def counting_compiled(self, msg, now_ns, sync_length):  # type: ignore[no-untyped-def]
        out = compiled(self, msg, now_ns, sync_length)
        calls["fast"] += out is not None
        return out

    monkeypatch.setattr("drives.node.member_csp_cycle", counting)
    monkeypatch.setattr(cyclic.CompiledSync, "sync", counting_compiled)
    (frames_ref, out_ref), (frames, out) = _both(scenarios.arm_run, monkeypatch)
    assert len(frames_ref) > 1000
    assert frames == frames_ref
    assert out == out_ref
    assert calls["fast"] > 1000


@pytest.mark.parametrize("up_axis_z", [False, True], ids=["kernel", "own-advance"])
def test_drives_in_cst_are_the_references(up_axis_z: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """Cyclic synchronous torque (CiA 402-2 6.2, 0x6060 = 10): the SYNC compiled with its plant
    in Python (the torque command, the sim's advance: the kernel's cycle, or the up-axis's
    coupled mechanics with it) against the full path, through a remap of drive 2's RPDO1 to
    the target torque 0x6071 in mid-run (CiA 301 7.2.2.4: the master's frames then too long,
    EMCY 0x8220); and the steady SYNCs do take the compiled call."""
    import drives.cyclic as cyclic

    calls = {"compiled": 0}
    run = cyclic.CompiledSync._run

    def counting(self, *args):  # type: ignore[no-untyped-def]
        out = run(self, *args)
        calls["compiled"] += out[0] == cyclic.CK.PLAIN
        return out

    def line() -> dict[str, Any]:
        monkeypatch.setattr(cyclic.CompiledSync, "_run", counting)
        return _network(cut_s=10.0, remap_at_s=0.1, up_axis_z=up_axis_z, mode=CST)

    ref, new = _both(line, monkeypatch)
    _compare(ref, new)
    emcy = {(cid, data[:2]) for _, cid, data in ref["frames"] if 0x81 <= cid <= 0xFF}
    assert (0x82, (0x8220).to_bytes(2, "little")) in emcy
    # the torque offset moved the drives: the force actual 0x6077 follows the sine
    assert {int(ref["od"][k][(0x6077, 0)]) for k in (1, 2)} != {0}
    assert ref["states"][1:] == ["OPERATION_ENABLED"] * 2
    if up_axis_z:
        assert abs(float(ref["mechanics"][1])) > 0.0  # the base moved: the mechanics stepped
        # drive 1 on the up-axis's mechanics (not tuned for this drive) draws more than its
        # continuous current: the I2t fault (EMCY 0x2310), which the compiled call hands to
        # the cycle's end in Python, as the full path raises it
        assert (0x81, (0x2310).to_bytes(2, "little")) in emcy
        assert ref["states"][0] == "FAULT_REACTION_ACTIVE"
    else:
        assert ref["states"][0] == "OPERATION_ENABLED"
    # the drives' SYNCs for 0.4 s in the compiled call (all but the boot's and those around
    # the remap and the fault); the reference takes none
    assert calls["compiled"] > (0.5 if up_axis_z else 0.9) * 3 * 400
