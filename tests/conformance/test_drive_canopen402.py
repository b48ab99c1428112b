"""``canopen.BaseNode402``, an independent CiA 402 master, drives our servo drive node.

The peer configures its state machine from our PDOs, walks the CiA 402 state
machine (IEC 61800-7-201, 6.3) to OPERATION ENABLED and back, changes modes of
operation (0x6060/0x6061), homes the axis with a switch method and an index
method (0x6098, statusword bit 12 "homing attained"), and recovers from a fault
with ``reset_from_fault()``. Each transition the drive takes is checked against
the numbered transitions of the standard's state diagram.

The drive runs on a python-can ``virtual`` bus with wall-clock time; canopen's
SYNC producer drives the synchronous PDOs, and its RPDO1 is sent periodically,
as a real master sends it.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import canopen
import pytest

from drives.node import DriveConfig, DriveNode
from fieldbus.cia306.eds import export_eds
from fieldbus.cia402.pds import PdsState
from fieldbus.host import HostedDevice

NODE_ID = 7
PERIOD_S = 0.005


class Peer:
    def __init__(self, tmp_path: Path, config: DriveConfig) -> None:
        channel = f"402-{uuid.uuid4().hex}"
        self.drive = DriveNode(NODE_ID, config)
        eds = tmp_path / "drive.eds"
        export_eds(self.drive.od, eds)
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.connect(interface="virtual", channel=channel)
        self.node = canopen.BaseNode402(NODE_ID, str(eds))
        self.network.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = 3.0
        # a loaded CI machine: give canopen's wall-clock waits some room
        self.node.TIMEOUT_SWITCH_STATE_SINGLE = 2.0
        self.node.TIMEOUT_SWITCH_STATE_FINAL = 5.0
        self.node.TIMEOUT_SWITCH_OP_MODE = 2.0
        self.node.TIMEOUT_CHECK_TPDO = 1.0
        self.node.TIMEOUT_RESET_FAULT = 1.0
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.hosted = HostedDevice(self.drive, self.bus)  # boots: boot-up message, pre-operational

    def start(self) -> None:
        node = self.node
        node.nmt.state = "PRE-OPERATIONAL"  # NMT command; canopen also records the state it sent
        node.setup_402_state_machine()
        # A master's first set-point is where the axis is (else CSP jumps to 0 and faults).
        node.rpdo[1]["Target position"].raw = node.sdo[0x6064].raw
        node.nmt.state = "OPERATIONAL"
        self.network.sync.start(PERIOD_S)
        node.rpdo[1].start(PERIOD_S)
        node.check_statusword()

    def transitions(self) -> list[int]:
        return self.hosted.call(lambda: list(self.drive.sm.transitions))

    def wait_until(self, cond: Callable[[DriveNode], bool], timeout_s: float = 10.0) -> bool:
        """Whether ``cond(drive)`` comes true (a generous bound: only a stuck drive misses it)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.hosted.call(lambda: cond(self.drive)):
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self.network.sync.stop()
        for pdo in self.node.rpdo.values():
            pdo.stop()
        self.hosted.close()
        self.bus.shutdown()
        self.network.disconnect()


@pytest.fixture
def peer(tmp_path: Path) -> Iterator[Peer]:
    p = Peer(tmp_path, DriveConfig(start_position_m=0.02))
    p.start()
    yield p
    p.close()


def test_setup_402_state_machine_finds_our_default_pdos(peer: Peer) -> None:
    """CiA 402 default mapping: RPDO1 carries 0x6040, TPDO1 carries 0x6041 (both SYNC-driven)."""
    assert 0x6040 in peer.node.rpdo_pointers and 0x607A in peer.node.rpdo_pointers
    assert 0x6041 in peer.node.tpdo_values and 0x6064 in peer.node.tpdo_values
    assert peer.node.tpdo[1].trans_type == 1 and peer.node.rpdo[1].trans_type == 1
    assert peer.node.state == "SWITCH ON DISABLED"


def test_state_transitions_to_operation_enabled_and_back_follow_the_cia402_table(peer: Peer) -> None:
    """Transitions 2, 3, 4 up; 5, 6, 7 down; 4 again then 9 (disable voltage); 11 then 12 (quick stop).

    The quick stop twice, by the two readings of 0x605A (CiA 402-2, quick stop option code):
    6, "quick stop ramp and stay in QUICK STOP ACTIVE", where the peer leaves the state by
    disable voltage (12); and 2, the default, "quick stop ramp, then SWITCH ON DISABLED",
    where the drive takes 12 itself once the ramp is done. With 2 the QUICK STOP ACTIVE state
    lasts until the axis is at rest, a few cycles here, so the test waits for the outcome
    (the drive in SWITCH ON DISABLED) rather than catch the state in passing.
    """
    node = peer.node
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    before = len(peer.transitions())
    node.state = "OPERATION ENABLED"
    assert peer.transitions()[before:] == [2, 3, 4]
    for target, number in (("SWITCHED ON", 5), ("READY TO SWITCH ON", 6), ("SWITCH ON DISABLED", 7)):
        node.state = target
        assert peer.transitions()[-1] == number, peer.transitions()
    node.state = "OPERATION ENABLED"
    node.state = "SWITCH ON DISABLED"  # from operation enabled: disable voltage
    assert peer.transitions()[-4:] == [2, 3, 4, 9]

    node.sdo[0x605A].raw = 6  # quick stop ramp, then stay
    node.state = "OPERATION ENABLED"
    node.state = "QUICK STOP ACTIVE"
    assert peer.transitions()[-1] == 11
    # the ramp ends (the motion layer reports it done) and the drive stays in QUICK STOP ACTIVE
    assert peer.wait_until(lambda d: d.sm.stop_action is None)
    assert peer.hosted.call(lambda: peer.drive.sm.state) is PdsState.QUICK_STOP_ACTIVE
    assert peer.transitions()[-1] == 11
    node.state = "SWITCH ON DISABLED"  # disable voltage
    assert peer.transitions()[-2:] == [11, 12]

    node.sdo[0x605A].raw = 2  # quick stop ramp, then switch on disabled
    node.state = "OPERATION ENABLED"
    node.controlword = 0x0002  # quick stop (CiA 402-2, command coding 0 x01x)
    assert peer.wait_until(lambda d: d.sm.state is PdsState.SWITCH_ON_DISABLED), peer.transitions()
    assert peer.transitions()[-5:] == [2, 3, 4, 11, 12]
    node.state = "SWITCH ON DISABLED"
    assert node.state == "SWITCH ON DISABLED"


def test_op_mode_changes_are_shown_in_0x6061(peer: Peer) -> None:
    """0x6060 written, 0x6061 (modes of operation display) follows (CiA 402-2, 6.5)."""
    node = peer.node
    for mode in ("PROFILED POSITION", "PROFILED VELOCITY", "HOMING", "CYCLIC SYNCHRONOUS VELOCITY",
                 "CYCLIC SYNCHRONOUS TORQUE", "CYCLIC SYNCHRONOUS POSITION"):
        node.op_mode = mode
        assert node.op_mode == mode
    assert not node.is_op_mode_supported("INTERPOLATED POSITION")
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x6060].raw = 7  # interpolated position: not in 0x6502
    assert err.value.code == 0x06090030


def _home(peer: Peer, method: int) -> None:
    node = peer.node
    node.sdo[0x6098].raw = method
    node.sdo[0x6099][1].raw = 250_000  # counts/s while searching the switch (5 cm/s)
    # counts/s while searching zero (2 mm/s): under one count of travel per 62.5 us plant step,
    # the resolution at which the emulated capture input latches the switch edge
    node.sdo[0x6099][2].raw = 10_000
    node.sdo[0x607C].raw = 1000  # home offset, counts
    assert node.homing(timeout=30)
    assert node.statusword & (1 << 12)  # homing attained
    assert not node.statusword & (1 << 13)


def test_homing_on_the_home_switch_edge_method_22(peer: Peer) -> None:
    """Method 22: negative home switch, home at its edge (0 m here); 0x6064 reads 0x607C there."""
    _home(peer, 22)
    drive = peer.drive
    home_raw = peer.hosted.call(lambda: drive._homing.home_position_counts)
    assert home_raw is not None and abs(home_raw - 0) <= 1  # the switch edge is at 0 m = count 0
    offset = peer.hosted.call(lambda: drive.position_offset_counts)
    assert abs(offset - (1000 - 0)) <= 1


def test_homing_on_the_index_pulse_method_6(peer: Peer) -> None:
    """Method 6: the first index pulse left of the negative home switch edge (index every 10 mm at 2.5 mm)."""
    _home(peer, 6)
    drive = peer.drive
    home_raw = peer.hosted.call(lambda: drive._homing.home_position_counts)
    expected = round(-0.0075 * drive.cpm)  # the index marks at 2.5 mm + k * 10 mm: -7.5 mm
    assert home_raw is not None and abs(home_raw - expected) <= 1
    assert peer.hosted.call(lambda: drive.homed)


def test_following_error_fault_then_reset_from_fault(peer: Peer) -> None:
    """0x6065/0x6066 exceeded: EMCY 0x8611, FAULT; reset_from_fault() (transition 15) brings it back."""
    node = peer.node
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    node.sdo[0x6065].raw = 50  # following error window, counts
    node.sdo[0x6066].raw = 5  # ms
    start = node.sdo[0x6064].raw
    node.rpdo[1]["Target position"].raw = start
    node.state = "OPERATION ENABLED"
    node.rpdo[1]["Target position"].raw = start + 200_000  # a 4 cm step: far outside the window
    emcy = node.emcy.wait(0x8611, timeout=5)
    assert emcy is not None and emcy.code == 0x8611
    deadline = time.monotonic() + 5
    while not node.is_faulted() and time.monotonic() < deadline:
        node.check_statusword()
    assert node.state == "FAULT"
    assert node.sdo[0x603F].raw == 0x8611
    assert peer.transitions()[-2:] == [13, 14]
    # the axis stopped by the fault reaction: take the target back to where it is, then reset
    node.rpdo[1]["Target position"].raw = node.sdo[0x6064].raw
    node.reset_from_fault()
    assert node.state == "OPERATION ENABLED"
    assert 15 in peer.transitions()[-4:]
    assert node.sdo[0x603F].raw == 0
