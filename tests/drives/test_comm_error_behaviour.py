"""The drive's reaction to a communication error: bus-off of its own CAN controller, or the
loss of the master's heartbeat.

CiA 301 7.5.2.32, object 0x1029 "error behaviour", sub 1 "communication error": 0 (default)
an operational device goes pre-operational, 1 no state change, 2 stopped. CiA 402-2 object
0x6007 "abort connection option code": 0 no action, 1 (default) fault signal (transition 13,
the fault reaction of 0x605E), 2 disable voltage, 3 quick stop. Bus-off (ISO 11898-1 12.1.4) is
reported by the controller (``SimCanPort.add_state_listener``); on the bench the node's host
hands it to the drive (``DriveNode.on_controller_state``).
"""

from __future__ import annotations

import pytest

from drives.node import DriveConfig
from emulator.bench import make_bench
from fieldbus.can.confinement import ErrorKind, ErrorState
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.service import frame
from fieldbus.cia402.pds import PdsState
from fieldbus.faults.link import FaultInjector
from tests.drives.drive_harness import CYCLE_NS
from tests.drives.drive_harness import Harness as DriveHarness


class Harness(DriveHarness):
    """The shared drive harness, moving in csv, and its controller's bus-off."""

    def enable_moving(self, velocity_m_s: float = 0.2) -> None:
        od = self.drive.od
        od.find(0x6060).set(9)  # csv
        for cw in (0x06, 0x07, 0x0F):
            od.find(0x6040).set(cw)
        od.find(0x60FF).set(round(velocity_m_s * self.drive.cpm))
        self.run(0.1)
        assert self.drive.state is PdsState.OPERATION_ENABLED
        assert abs(self.velocity() - velocity_m_s) < 0.02

    def bus_off(self) -> None:
        self.sent += self.drive.on_controller_state(ErrorState.BUS_OFF, self.t_ns)


def test_bus_off_with_the_defaults_faults_the_drive_and_takes_it_pre_operational() -> None:
    """0x6007 = 1: fault (EMCY 0x8140, the fault reaction ramp); 0x1029:1 = 0: pre-operational."""
    h = Harness()
    assert h.drive.od.get(0x6007) == 1 and h.drive.od.get(0x1029, 1) == 0
    h.enable_moving()
    h.bus_off()
    assert h.drive.state in (PdsState.FAULT_REACTION_ACTIVE, PdsState.FAULT)
    assert 0x8140 in h.emcy_codes()
    assert h.drive.device.state is NmtState.PRE_OPERATIONAL
    h.run(0.3)
    assert h.drive.state is PdsState.FAULT and abs(h.velocity()) < 1e-3


def test_bus_off_with_no_action_configured_leaves_the_drive_running() -> None:
    """0x6007 = 0 and 0x1029:1 = 1: the drive is told of the bus-off and does nothing."""
    h = Harness()
    h.drive.od.find(0x6007).set(0)
    h.drive.od.find(0x1029, 1).set(1)
    h.enable_moving()
    h.bus_off()
    h.run(0.05)
    assert h.drive.state is PdsState.OPERATION_ENABLED
    assert h.drive.device.state is NmtState.OPERATIONAL
    assert abs(h.velocity() - 0.2) < 0.02


@pytest.mark.parametrize(("option", "state"), [(3, PdsState.QUICK_STOP_ACTIVE), (2, PdsState.SWITCH_ON_DISABLED)])
def test_abort_connection_quick_stop_and_disable_voltage(option: int, state: PdsState) -> None:
    """0x6007 = 3: quick stop (transition 11, the ramp of 0x605A); 2: disable voltage (9)."""
    h = Harness()
    h.drive.od.find(0x6007).set(option)
    h.drive.od.find(0x1029, 1).set(2)  # and NMT stopped
    h.enable_moving()
    h.bus_off()
    assert h.drive.state is state
    assert h.drive.device.state is NmtState.STOPPED


def test_heartbeat_loss_of_the_master_follows_0x6007_too() -> None:
    """The same reaction for the other communication error, with 0x6007 = 3: a quick stop."""
    h = Harness(DriveConfig(master_heartbeat=(0x7F, 50)))
    h.drive.od.find(0x6007).set(3)
    heartbeat = frame(0x77F, b"\x05")
    h.enable_moving()
    h.run(0.1, each=lambda hh: hh.feed(heartbeat) if hh.t_ns // CYCLE_NS % 20 == 0 else None)
    assert h.drive.state is PdsState.OPERATION_ENABLED
    h.run(0.2)
    assert h.drive.state in (PdsState.QUICK_STOP_ACTIVE, PdsState.SWITCH_ON_DISABLED)
    assert h.drive.device.state is NmtState.PRE_OPERATIONAL  # 0x1029:1 = 0


def test_on_the_bench_a_drive_learns_of_its_own_bus_off_from_its_controller() -> None:
    """Transmit errors on Y's frames take its controller bus-off (ISO 11898-1 rule c: TEC + 8
    each, > 255); the port's state listener reaches the drive through its host
    (fieldbus.host.NodeHost), and the drive faults by itself: 0x603F holds 0x8140."""
    bench = make_bench()
    m = bench.master
    injector = FaultInjector(seed=3).install(bench.net)

    async def session() -> None:
        await m.boot()
        await m.enable()
        t = bench.clock.now()
        injector.inject_error(ErrorKind.BIT, sender="Y", start_s=t + 0.005, stop_s=t + 0.1)
        await bench.clock.sleep(0.2)

    bench.run(session())
    assert bench.net.port("Y").counters.bus_off_count >= 1
    y = bench.drives["Y"]
    assert y.state is PdsState.FAULT and y.od.get(0x603F) == 0x8140
    assert y.device.state is NmtState.PRE_OPERATIONAL
