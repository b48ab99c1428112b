"""A small line of CiA 301 devices behind emulated ESCs, for the EtherCAT tests."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import pytest

from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.clock import SimClock
from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.dc import DcClock, JitterModel
from fieldbus.ethercat.master import EthercatMaster
from fieldbus.ethercat.slave import EthercatSlave, add_ethercat_objects
from fieldbus.trace.pcap import EthernetPcapWriter

TARGET = 0x2100  # INTEGER32, RxPDO
ACTUAL = 0x2101  # INTEGER32, TxPDO
STATUS = 0x2102  # UNSIGNED16, TxPDO
LABEL = 0x2103  # VISIBLE_STRING, rw (segmented SDO)
GAIN = 0x2104  # UNSIGNED32, rw, limited to 1000


def device_od(node_id: int) -> ObjectDictionary:
    od = ObjectDictionary(node_id)
    add_communication_profile(od, node_id, device_name=f"servonet ecat test {node_id}")
    od.add_variable(TARGET, "Target", DataType.INTEGER32, access=AccessType.RWW, pdo_mappable=True)
    od.add_variable(ACTUAL, "Actual", DataType.INTEGER32, access=AccessType.RWR, pdo_mappable=True)
    od.add_variable(STATUS, "Status", DataType.UNSIGNED16, access=AccessType.RWR, pdo_mappable=True,
                    default=0x0100 + node_id)
    od.add_variable(LABEL, "Label", DataType.VISIBLE_STRING, access=AccessType.RW, default="axis")
    od.add_variable(GAIN, "Gain", DataType.UNSIGNED32, access=AccessType.RW, default=10, high_limit=1000)
    configure_pdo(od, "rpdo", 1, [(TARGET, 0, 32)])
    configure_pdo(od, "tpdo", 1, [(ACTUAL, 0, 32), (STATUS, 0, 16)])
    add_ethercat_objects(od, [0x1600], [0x1A00])
    return od


@dataclass
class Line:
    clock: SimClock
    bus: EthercatBus
    master: EthercatMaster
    slaves: list[EthercatSlave]
    devices: list[CanopenDevice]
    hook_calls: list[list[int]] = field(default_factory=list)

    def run(self, coro):  # noqa: ANN001, ANN201 - a coroutine and its result
        return self.clock.run(coro)


def _echo_hook(od: ObjectDictionary, calls: list[int]) -> Callable[[int | None, int], None]:
    # The "application": each cycle, Actual := 2 * Target (a drive would advance its plant here).
    def hook(_counter: int | None, now_ns: int) -> None:
        calls.append(now_ns)
        od.set(ACTUAL, 0, 2 * int(od.get(TARGET)))

    return hook


@pytest.fixture
def make_line() -> Callable[..., Line]:
    def build(n: int = 3, *, cables_ns: Sequence[int] | None = None, forwarding_delay_ns: int = 500,
              drift_ppm: Sequence[float] | None = None, jitter_ns: float = 0.0,
              trace: EthernetPcapWriter | None = None) -> Line:
        clock = SimClock()
        bus = EthercatBus(clock, forwarding_delay_ns=forwarding_delay_ns, trace=trace)
        slaves, devices, calls = [], [], []
        for i in range(n):
            od = device_od(i + 1)
            dev = CanopenDevice(od, i + 1)
            slave = EthercatSlave(
                dev,
                dc_clock=DcClock(start_ns=1_000_000_007 * (i + 3), drift_ppm=0.0 if drift_ppm is None else drift_ppm[i]),
                jitter=JitterModel(sigma_ns=jitter_ns, seed=100 + i),
            )
            c: list[int] = []
            slave.add_cycle_hook(_echo_hook(od, c))
            bus.attach(slave, cable_delay_ns=None if cables_ns is None else cables_ns[i])
            slaves.append(slave)
            devices.append(dev)
            calls.append(c)
        return Line(clock, bus, EthercatMaster(bus), slaves, devices, calls)

    return build
