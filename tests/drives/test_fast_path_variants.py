"""The drive's cyclic fast path (``drives.cyclic``) against the full path on variants that the
other equivalence tests (``test_cyclic_fast_path.py``) fix: drawn from a seed, each a network of
three csp drives or a shipped machine on another bus or cycle, run once with the fast path and
once without (``DriveNode.cyclic_fast_path = False``, the reference), every frame (instant,
CAN-ID, data), the plant state, the object dictionaries and the drives' states compared exactly.

What a seed varies, each a case the steady regime must notice it is not in, or still is:

* the drive's cycle (0.5, 1, 2 ms) and the SYNC period, equal to it, twice it, or off it by a
  drift of 37 ns to 1 us a period (the master's clock against the drive's: CiA 301 7.2.5);
* SYNC jitter (up to 200 us), a SYNC counter (0x1019 = 4 or 16, CiA 301 7.2.5.2), SYNCs and
  RPDOs dropped, the RPDOs sent before the SYNC instead of after it (7.2.2.2);
* the TPDO's transmission type (every 1st, 2nd or 3rd SYNC, 7.2.2.2 and 0x1800:02);
* events in mid-run: an SDO upload of 0x6064 and a download of 0x60B1 (7.2.4), the heartbeat
  producer started through 0x1017 (7.2.8), NMT pre-operational and back to operational (7.3.2),
  the controlword's disable operation, halt and quick stop and the enable after them (CiA 402-2
  6.2, 0x6040);
* set-point loss (DriveConfig.setpoint_loss_cycles) and a drive's set-points cut off;
* the bus: the in-process LocalBus under one LockstepHost, or the bit-exact CAN link.

And faults on the wire: the demo under CAN link faults (frames corrupted and retransmitted, the
SYNC jittered, a SYNC one drive misses), the EtherCAT gantry with a slave that loses power or
falls back to SAFE-OP on its watchdog and comes back (the pcap byte for byte).
"""

from __future__ import annotations

import dataclasses
import math
import random
import struct
import tomllib
from pathlib import Path
from typing import Any

import can
import pytest

import drives.cyclic as cyclic
from drives.axis_sim import SensorConfig, ServoAxisConfig
from drives.node import DriveConfig, DriveNode
from emulator.bench import make_bench
from emulator.machine_file import parse_machine
from fieldbus.can.link import BusEvent, SimCanNetwork
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock
from fieldbus.host import LockstepHost, NodeHost
from fieldbus.local_bus import LocalBus
from fieldbus.trace.pcap import EthercatPcapTrace
from master.config import shipped_machine_path
from tests.fieldbus import equivalence_scenarios as scenarios

NODE_IDS = (1, 2, 3)
_RPDO = struct.Struct("<HiH")  # 0x6040, 0x607A, 0x60B2 (the drive's default RPDO1)
RUN_S = 0.3


def variant(seed: int) -> dict[str, Any]:
    r = random.Random(seed)
    cycle_ns = r.choice([500_000, 1_000_000, 1_000_000, 2_000_000])
    sync_ns = r.choice([cycle_ns, cycle_ns, cycle_ns, 2 * cycle_ns, cycle_ns + r.choice([-1000, 1000, 37, -250])])
    n_sync = int(RUN_S * 1e9 // sync_ns)
    events = [(r.randint(20, n_sync - 20), r.choice(["sdo_upload", "sdo_download", "heartbeat", "pre_operational",
                                                      "disable", "halt", "quick_stop"]), r.choice(NODE_IDS))
              for _ in range(r.randint(0, 5))]
    events += [(k + r.randint(3, 30), "enable", n) for k, kind, n in events if kind in ("disable", "halt", "quick_stop")]
    return {
        "seed": seed, "cycle_ns": cycle_ns, "sync_ns": sync_ns, "n_sync": n_sync,
        "jitter_ns": r.choice([0, 0, 2000, 40_000, 200_000]) if sync_ns < 2 * cycle_ns else 0,
        "overflow": r.choice([0, 0, 4, 16]), "rpdo_first": r.random() < 0.3,
        "drop_sync": set(r.sample(range(20, n_sync), r.randint(0, 3))),
        "drop_rpdo": {(r.randint(20, n_sync), r.choice(NODE_IDS)) for _ in range(r.randint(0, 3))},
        "cut_after": r.choice([None, None, n_sync // 2]), "events": events, "f_hz": r.choice([1.0, 3.0, 7.0]),
        "tpdo_every": r.choice([1, 1, 2, 3]), "loss_cycles": r.choice([None, 3, 5]),
        "bus": r.choice(["local", "local", "can"]), "load_encoder": r.random() < 0.5,
    }


class _Master:
    """SYNC (with its counter, jittered, some dropped) and one csp set-point per drive and SYNC,
    plus the variant's events, each frame at its own instant."""

    def __init__(self, v: dict[str, Any], cpm: float) -> None:
        self.v = v
        self.cpm = cpm
        self.rng = random.Random(7 * v["seed"] + 1)
        self.k = 0
        self.next_ns = v["sync_ns"]
        self.counter = 0
        self.later: list[tuple[int, can.Message]] = []
        self.controlword = dict.fromkeys(NODE_IDS, 0x000F)

    def accepts(self, cob_id: int) -> bool:
        return False

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        v = self.v
        out = []
        while self.later and self.later[0][0] <= now_ns:
            out.append(self.later.pop(0)[1])
        if now_ns < self.next_ns:
            return out
        self.k += 1
        k = self.k
        jitter = self.rng.randint(-v["jitter_ns"], v["jitter_ns"]) if v["jitter_ns"] else 0
        self.next_ns = v["sync_ns"] * (k + 1) + jitter
        sync = []
        if k not in v["drop_sync"]:
            if v["overflow"]:
                self.counter = self.counter % v["overflow"] + 1
                sync = [frame(0x80, bytes([self.counter]))]
            else:
                sync = [frame(0x80)]
        for at, kind, node in v["events"]:
            if at == k:
                self._event(kind, node, now_ns)
        rpdos = []
        for n in NODE_IDS:
            if (k, n) in v["drop_rpdo"] or (n == 3 and v["cut_after"] is not None and k > v["cut_after"]):
                continue
            x = 0.004 * n * (1.0 - math.cos(2.0 * math.pi * v["f_hz"] * k * v["sync_ns"] * 1e-9))
            rpdos.append(frame(0x200 + n, _RPDO.pack(self.controlword[n], round(x * self.cpm), 25 * n)))
        return out + (rpdos + sync if v["rpdo_first"] else sync + rpdos)

    def _event(self, kind: str, node: int, now_ns: int) -> None:
        sdo = 0x600 + node
        if kind == "sdo_upload":  # 0x6064 position actual value
            self.later.append((now_ns + 137_000, frame(sdo, bytes([0x40, 0x64, 0x60, 0, 0, 0, 0, 0]))))
        elif kind == "sdo_download":  # 0x60B1 velocity offset = 5
            self.later.append((now_ns + 91_000, frame(sdo, bytes([0x23, 0xB1, 0x60, 0, 5, 0, 0, 0]))))
        elif kind == "heartbeat":  # 0x1017 producer heartbeat time = 10 ms
            self.later.append((now_ns + 211_000, frame(sdo, bytes([0x2B, 0x17, 0x10, 0, 10, 0, 0, 0]))))
        elif kind == "pre_operational":
            self.later.append((now_ns + 50_000, frame(0x000, bytes([0x80, node]))))
            self.later.append((now_ns + 3 * self.v["sync_ns"] + 50_000, frame(0x000, bytes([0x01, node]))))
        else:
            self.controlword[node] = {"disable": 0x0007, "halt": 0x010F, "quick_stop": 0x000B,
                                      "enable": 0x000F}[kind]
        self.later.sort(key=lambda item: item[0])

    def next_deadline_ns(self) -> int | None:
        return min(self.next_ns, self.later[0][0]) if self.later else self.next_ns


def _run(v: dict[str, Any]) -> dict[str, Any]:
    clock = SimClock()
    frames: list[tuple[Any, ...]] = []
    cycle_s = v["cycle_ns"] / 1e9
    sensors = SensorConfig(load_encoder_counts_per_m=2e6, position_noise_m=2e-7, seed=v["seed"]) \
        if v["load_encoder"] else SensorConfig()
    drives = [DriveNode(n, DriveConfig(
        cycle_s=cycle_s, setpoint_loss_cycles=v["loss_cycles"],
        axis=dataclasses.replace(ServoAxisConfig(), sensors=sensors) if n == 2 else ServoAxisConfig()))
        for n in NODE_IDS]
    bus: LocalBus | SimCanNetwork
    if v["bus"] == "local":
        bus = LocalBus(clock)
        bus.add_monitor(lambda msg, t: frames.append((t, msg.arbitration_id, bytes(msg.data))))
        host = LockstepHost(clock, [(d, bus.attach(f"drive{d.node_id}")) for d in drives])
        host.start()
        for d in drives:
            host.emit(d, d.boot(0))
    else:
        bus = SimCanNetwork(clock, bitrate=1_000_000)

        def monitor(ev: BusEvent) -> None:
            msg = ev.message
            frames.append((ev.t_s, ev.kind, ev.port, None if msg is None else (msg.arbitration_id, bytes(msg.data))))

        bus.add_monitor(monitor)
        for d in drives:
            node_host = NodeHost(d, clock, bus.attach(f"drive{d.node_id}"))
            node_host.start()
            node_host.emit(d.boot(0))
    nmt = NmtMaster()
    for d in drives:
        d.on_frame(nmt.command(NmtCommand.START, d.node_id), 0)
        if v["overflow"]:
            d.od.find(0x1006).set(0)  # (0x1019 is written only while 0x1006 is 0: CiA 301 7.5.2.38)
            d.od.find(0x1019).set(v["overflow"])
        d.od.find(0x1006).set(v["sync_ns"] // 1000)
        if v["tpdo_every"] != 1:
            configure_pdo(d.od, "tpdo", 1, [(0x6041, 0, 16), (0x6064, 0, 32)], transmission_type=v["tpdo_every"])
        d.od.find(0x6060).set(8)
        for cw in (0x06, 0x07, 0x0F):
            d.od.find(0x6040).set(cw)
    NodeHost(_Master(v, drives[0].cpm), clock, bus.attach("master")).start()
    clock.advance(v["n_sync"] * v["sync_ns"] / 1e9 + 0.003)
    return {
        "frames": frames,
        "plant": [d.sim._x.tolist() for d in drives],
        "od": [{(x.index, x.subindex): x.value for x in d.od.variables()} for d in drives],
        "states": [d.state.name for d in drives],
        "actuals": [d.actuals for d in drives],
    }


@pytest.fixture
def compiled_syncs(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """How many SYNCs the compiled call ended (not vacuous: the variants do take it)."""
    taken = [0]
    sync = cyclic.CompiledSync.sync

    def counting(self, msg, now_ns, sync_length):  # type: ignore[no-untyped-def]
        out = sync(self, msg, now_ns, sync_length)
        taken[0] += out is not None and out is not cyclic._CYCLE_DONE
        return out

    monkeypatch.setattr(cyclic.CompiledSync, "sync", counting)
    return taken


#: 12 seeds: both buses, every cycle and SYNC period, jitter, counters, every event kind
SEEDS = tuple(range(12))


@pytest.mark.parametrize("seed", SEEDS)
def test_a_drawn_network_is_the_reference(seed: int, monkeypatch: pytest.MonkeyPatch,
                                          compiled_syncs: list[int]) -> None:
    v = variant(seed)
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    ref = _run(v)
    assert compiled_syncs[0] == 0
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    new = _run(v)
    assert len(ref["frames"]) > 2 * v["n_sync"]
    assert new["frames"] == ref["frames"]
    assert new["plant"] == ref["plant"]
    assert new["od"] == ref["od"]
    assert new["states"] == ref["states"]
    assert new["actuals"] == ref["actuals"]
    if v["loss_cycles"] is None or v["sync_ns"] < 2 * v["cycle_ns"]:
        # (set-point loss supervision with a SYNC every second cycle: each SYNC's cycle follows
        # one without a target, extrapolated in Python)
        assert compiled_syncs[0] > 0.3 * 3 * v["n_sync"]


def test_the_draws_cover_what_the_doc_says() -> None:
    """The seeds above do draw each variation the module names (a change to variant() that lost
    one would leave its tests passing on nothing)."""
    vs = [variant(s) for s in SEEDS]
    assert {v["bus"] for v in vs} == {"local", "can"}
    assert {v["cycle_ns"] for v in vs} == {500_000, 1_000_000, 2_000_000}
    assert any(v["sync_ns"] == 2 * v["cycle_ns"] for v in vs)
    assert any(v["sync_ns"] % v["cycle_ns"] for v in vs)
    assert {v["overflow"] for v in vs} == {0, 4, 16}
    assert {v["tpdo_every"] for v in vs} == {1, 2, 3}
    assert any(v["jitter_ns"] >= 200_000 for v in vs) and any(v["rpdo_first"] for v in vs)
    assert any(v["drop_sync"] for v in vs) and any(v["drop_rpdo"] for v in vs)
    assert any(v["cut_after"] for v in vs)
    kinds = {kind for v in vs for _, kind, _ in v["events"]}
    assert kinds == {"sdo_upload", "sdo_download", "heartbeat", "pre_operational", "disable", "halt",
                     "quick_stop", "enable"}


# --- shipped machines on another bus or cycle --------------------------------------------------
#: (machine file, bus kind, cycle_s or None for the file's): machines and buses the scenario
#: tests do not run (the gantry on CAN and EtherCAT and the arm on CAN are theirs)
MACHINES = (
    ("scara.toml", "ethercat", None),
    ("scara.toml", "can", 0.002),
    ("fin_actuator.toml", "ethercat", None),
    ("default_gantry.toml", "ethercat", 0.002),
    ("ethercat_gantry.toml", "can", None),
    ("pmlm_cst.toml", "ethercat", None),
)


def _machine_run(name: str, kind: str, cycle_s: float | None, tmp: Path) -> tuple[Any, Any, Any]:
    path = shipped_machine_path(name)
    data = tomllib.loads(path.read_text())
    if cycle_s is not None:
        data["cycle_s"] = cycle_s
    data["bus"]["kind"] = kind
    data["bus"]["bitrate"] = 100_000_000 if kind == "ethercat" else 1_000_000
    config = parse_machine(data, f"{path} on {kind}")
    pcap = tmp / "line.pcap"
    traces = [EthercatPcapTrace(pcap)] if kind == "ethercat" else []
    bench = make_bench(config, traces=traces, record_frames=kind == "can")
    try:
        out, plant = scenarios.session(bench, scenarios.default_moves)
    finally:
        for trace in traces:
            trace.close()
    frames = pcap.read_bytes() if kind == "ethercat" else \
        [(t, msg.arbitration_id, bytes(msg.data)) for t, msg in bench.frames]
    return frames, out, plant


@pytest.mark.parametrize(("name", "kind", "cycle_s"), MACHINES,
                         ids=[f"{n.removesuffix('.toml')}-{k}-{c or 'file'}" for n, k, c in MACHINES])
def test_a_shipped_machine_elsewhere_is_the_reference(name: str, kind: str, cycle_s: float | None,
                                                      tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      compiled_syncs: list[int]) -> None:
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", False)
    (tmp_path / "ref").mkdir()
    (tmp_path / "new").mkdir()
    ref = _machine_run(name, kind, cycle_s, tmp_path / "ref")
    monkeypatch.setattr(DriveNode, "cyclic_fast_path", True)
    new = _machine_run(name, kind, cycle_s, tmp_path / "new")
    assert len(ref[0]) > 1000
    assert new[0] == ref[0]  # every frame, or the pcap byte for byte
    assert new[1] == ref[1]  # the figures
    assert new[2] == ref[2]  # the plant
    assert "fault" not in ref[1]
    assert compiled_syncs[0] > 500


# --- faults on the wire -----------------------------------------------------------------------
#: CAN link-layer faults (fieldbus.faults, ``servonet demo --fault``) that the drives' cycles see:
#: TPDOs destroyed and retransmitted (ISO 11898-1 error frames), the SYNC jittered, a SYNC that
#: one receiver misses (CiA 301 7.2.5: its cycle then ends at its deadline)
LINK_FAULTS = ("corrupt:id=0x180/0x780,p=0.05", "sync-jitter:jitter=300us", "silent-drop:id=0x080,p=0.03,to=X1")


@pytest.mark.parametrize("spec", LINK_FAULTS)
def test_the_demo_under_a_link_fault_is_the_reference(spec: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                       compiled_syncs: list[int]) -> None:
    from emulator.gantry_demo import run_gantry_demo
    from fieldbus.faults.spec import parse_faults
    from fieldbus.trace.can_trace import CandumpTrace

    runs = []
    for fast in (False, True):
        monkeypatch.setattr(DriveNode, "cyclic_fast_path", fast)
        path = tmp_path / f"{fast}.log"
        trace = CandumpTrace(path)
        try:
            figures = run_gantry_demo(traces=[trace], faults=parse_faults([spec]), fault_seed=1)
        finally:
            trace.close()
        runs.append((path.read_text(), figures))
    (ref_frames, ref), (frames, new) = runs
    assert ref_frames.count("\n") > 50_000
    assert frames == ref_frames  # every frame, error frames included, at its instant
    assert new == ref
    assert compiled_syncs[0] > 4000  # (of the fast run's three drives, most of their SYNCs)


@pytest.mark.parametrize("fault", ["power-off-Y", "watchdog-X2"])
def test_the_ethercat_gantry_under_a_slave_fault_is_the_reference(fault: str, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch,
                                                                   compiled_syncs: list[int]) -> None:
    """A slave loses power mid-move (the working counter one short, the machine's fault
    reaction), or one falls back to SAFE-OP on its SM watchdog and the machine is reset once the
    link brought it back (ETG.1000.6 AL states): the pcap byte for byte, the machine, the plant."""
    from fieldbus.ethercat.al import AlStatusCode
    from tests.master.test_machine_ethercat import MOVE, homed_bench

    runs = []
    for fast in (False, True):
        monkeypatch.setattr(DriveNode, "cyclic_fast_path", fast)
        pcap = tmp_path / f"{fast}.pcap"
        trace = EthercatPcapTrace(pcap)
        bench = homed_bench(traces=[trace])
        assert bench.line is not None
        try:
            if fault == "power-off-Y":
                bench.move_with_fault(MOVE, bench.line.slaves["Y"].power_off)
            else:
                x2 = bench.line.slaves["X2"]
                bench.move_with_fault(MOVE, lambda x2=x2: x2.local_error(AlStatusCode.SYNC_MANAGER_WATCHDOG))
                bench.run(bench.master.reset())
        finally:
            trace.close()
        m = bench.master
        runs.append((pcap.read_bytes(), m.fault_reason, m.state, scenarios.plant_state(bench),
                     [d.state for d in bench.drives.values()]))
    ref, new = runs
    assert len(ref[0]) > 300_000
    assert new == ref
    assert compiled_syncs[0] > 500
