"""The emulated drives as an outside master sees them: the ``canopen`` package over socketcand.

``servonet run --drives-only`` runs as a process; the master here is python's ``canopen``
(``RemoteNode``/``BaseNode402`` with the shipped EDS, ``drives/eds/servonet_drive.eds``) on
python-can's ``socketcand`` interface, as a user's would be. Node 3 (axis Y, not coupled to
another axis) is the drive under test. The drives' 0x1006 stays at its default (0): they
take the period from the SYNCs the master sends. Every verdict is a state, an answer or a
position, with generous timeouts: the suite passes on a busy host.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from drives.eds import shipped_eds_path

#: Over-the-wire suite (issue 12): `make wire`, run by .ci/run after `make test`.
pytestmark = pytest.mark.wire

NODE = 3
DEVICE_TYPE_402_SERVO = 0x00020192
#: The drive's supported modes (0x6502, CiA 402 6.2.3): pp, pv, hm, csp, csv, cst.
MODES = ("PROFILED POSITION", "PROFILED VELOCITY", "HOMING", "CYCLIC SYNCHRONOUS POSITION",
         "CYCLIC SYNCHRONOUS VELOCITY", "CYCLIC SYNCHRONOUS TORQUE")


def eventually(pred: Callable[[], bool], timeout_s: float = 10.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(0.01)


@pytest.fixture
def network(wire_daemon: Any) -> Iterator[canopen.Network]:
    net = canopen.Network()
    net.connect(interface="socketcand", host="127.0.0.1", port=wire_daemon.port, channel="can0")
    try:
        yield net
    finally:
        net.sync.stop()
        net.disconnect()


def drive402(net: canopen.Network, sync_period_s: float = 0.002) -> BaseNode402:
    """Node 3, reset to its power-on OD (NMT reset node), set up as ``BaseNode402`` with SYNC."""
    node = BaseNode402(NODE, str(shipped_eds_path()))
    # generous: this host stops the process for seconds at times (the defaults are 0.4..0.8 s)
    node.TIMEOUT_SWITCH_STATE_SINGLE = node.TIMEOUT_SWITCH_STATE_FINAL = 20.0
    node.TIMEOUT_SWITCH_OP_MODE = node.TIMEOUT_CHECK_TPDO = 20.0
    net.add_node(node)
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(30)
    node.sdo.RESPONSE_TIMEOUT = 10.0
    # RPDO1 ships synchronous (0x1400:02 = 1); ``canopen`` treats a synchronous RPDO as periodic
    # and its controlword setter then sends nothing. A master makes it event-driven (255: acted
    # on at reception, CiA 301 7.2.2.5), as commercial drives ship it.
    node.rpdo.read()
    node.rpdo[1].trans_type = 255
    node.rpdo[1].save()
    net.sync.start(sync_period_s)
    node.setup_402_state_machine()
    node.rpdo[1]["Target position"].raw = node.sdo["Position actual value"].raw
    node.nmt.state = "OPERATIONAL"
    return node


def position(node: BaseNode402) -> int:
    return int(node.tpdo[1]["Position actual value"].raw)


def wait_position(node: BaseNode402, target: int, tol: int = 50, timeout_s: float = 15.0) -> None:
    eventually(lambda: abs(position(node) - target) <= tol, timeout_s,
               f"position {target} (at {position(node)})")


# --- CiA 301 ------------------------------------------------------------------------------------
def test_scan_right_after_connect_finds_every_drive_cia301_7_2_4(network: canopen.Network) -> None:
    network.scanner.search()  # at once: no frame a client sends may be lost (issue 12, defect 1)
    eventually(lambda: {1, 2, 3} <= set(network.scanner.nodes), 10.0, "nodes 1, 2, 3 answer")


def test_nmt_states_and_heartbeat_consumer_set_by_the_master_cia301_7_2_8(
        network: canopen.Network) -> None:
    node = network.add_node(NODE, str(shipped_eds_path()))
    node.sdo.RESPONSE_TIMEOUT = 10.0
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(30)
    node.sdo["Producer heartbeat time"].raw = 50
    node.nmt.wait_for_heartbeat(30)
    assert node.nmt.state == "PRE-OPERATIONAL"
    node.nmt.state = "STOPPED"
    eventually(lambda: node.nmt.state == "STOPPED", 5.0, "heartbeat says STOPPED")
    node.nmt.state = "OPERATIONAL"
    eventually(lambda: node.nmt.state == "OPERATIONAL", 5.0, "heartbeat says OPERATIONAL")
    # 0x1016: the drive consumes the master's (node 0x7F) heartbeat; the master then stops it
    emcys: list[Any] = []
    node.emcy.add_callback(emcys.append)
    node.sdo[0x1016][1].raw = (0x7F << 16) | 100
    assert node.sdo[0x1016][1].raw == (0x7F << 16) | 100
    for _ in range(5):
        network.send_message(0x77F, bytes([0x05]))  # the master's heartbeat: operational
        time.sleep(0.02)
    # silence: after 100 ms the drive reports the heartbeat loss (EMCY 0x8130, CiA 301 7.2.7)
    eventually(lambda: any(e.code == 0x8130 for e in emcys), 10.0, "EMCY 0x8130 heartbeat lost")
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(30)


def test_sdo_expedited_segmented_and_block_cia301_7_2_4(network: canopen.Network) -> None:
    node = network.add_node(NODE, str(shipped_eds_path()))
    node.sdo.RESPONSE_TIMEOUT = 10.0
    assert node.sdo["Device type"].raw == DEVICE_TYPE_402_SERVO  # expedited
    name = node.sdo.upload(0x1008, 0)  # segmented (longer than 4 bytes)
    assert len(name) > 4 and b"Y" in name
    with node.sdo.open(0x1008, 0, "rb", block_transfer=True) as f:  # block upload (7.2.4.3.11)
        assert f.read() == name
    node.sdo["Profile velocity"].raw = 123456
    assert node.sdo["Profile velocity"].raw == 123456
    with pytest.raises(canopen.SdoAbortedError) as abort:
        node.sdo.upload(0x5FFF, 0)
    assert abort.value.code == 0x06020000  # object does not exist
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(30)


def test_pdo_remapping_read_and_save_cia301_7_2_2(network: canopen.Network) -> None:
    node = network.add_node(NODE, str(shipped_eds_path()))
    node.sdo.RESPONSE_TIMEOUT = 10.0
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(30)
    node.tpdo.read()
    node.rpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064, 0x6077]
    # TPDO2: velocity actual alone, every SYNC; RPDO2: target velocity
    node.tpdo[2].clear()
    node.tpdo[2].add_variable(0x606C)
    node.tpdo[2].trans_type = 1
    node.tpdo[2].enabled = True
    node.tpdo[2].save()
    node.tpdo.read()  # what the drive now holds
    assert [v.index for v in node.tpdo[2].map] == [0x606C] and node.tpdo[2].enabled
    node.nmt.state = "OPERATIONAL"
    network.sync.start(0.005)
    node.tpdo[2].wait_for_reception(5.0)
    assert node.tpdo[2]["Velocity actual value"].raw == 0
    network.sync.stop()
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(30)


# --- CiA 402 ------------------------------------------------------------------------------------
@pytest.mark.parametrize("sync_period_s", [0.001, 0.002, 0.004, 0.010])
def test_setup_402_and_enable_at_sync_periods_with_0x1006_default_cia402_6_2(
        network: canopen.Network, sync_period_s: float) -> None:
    node = drive402(network, sync_period_s)
    assert node.sdo["Communication cycle period"].raw == 0  # left at its default
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    node.state = "SWITCH ON DISABLED"
    assert node.state == "SWITCH ON DISABLED"


def test_homing_then_pp_move_with_the_combined_rpdo_cia402_6_2_5(network: canopen.Network) -> None:
    node = drive402(network)
    node.state = "OPERATION ENABLED"
    node.sdo["Homing method"].raw = 37  # current position (CiA 402 homing method 37)
    assert node.homing(timeout=60)
    node.op_mode = "PROFILED POSITION"
    start = position(node)
    target = start + 10000
    # controlword with new set-point (bit 4) and 0x607A in ONE RPDO (issue 12, defect 2)
    node.rpdo[1]["Target position"].raw = target
    node.rpdo[1]["Controlword"].raw = 0x1F
    node.rpdo[1].transmit()
    eventually(lambda: node.statusword & 0x1000, 5.0, "set-point acknowledged (bit 12)")
    node.rpdo[1]["Controlword"].raw = 0x0F
    node.rpdo[1].transmit()
    wait_position(node, target)
    eventually(lambda: node.statusword & 0x0400, 10.0, "target reached (bit 10)")
    node.state = "SWITCH ON DISABLED"


def test_pv_moves_at_the_target_velocity_cia402_6_2_6(network: canopen.Network) -> None:
    node = drive402(network)
    node.state = "OPERATION ENABLED"
    node.op_mode = "PROFILED VELOCITY"
    start = position(node)
    node.sdo["Target velocity"].raw = 50000
    eventually(lambda: position(node) > start + 5000, 10.0, "moving forward")
    node.sdo["Target velocity"].raw = 0
    eventually(lambda: node.sdo["Velocity actual value"].raw == 0 or abs(node.sdo["Velocity actual value"].raw) < 500,
               10.0, "stopped")
    node.state = "SWITCH ON DISABLED"


def _csp_ramp(node: BaseNode402, net: canopen.Network, distance: int, period_s: float) -> int:
    """CSP: 0x607A stepped once per SYNC (RPDO1 is synchronous), as a master's cycle does."""
    start = position(node)
    steps = 200
    for k in range(1, steps + 1):
        node.rpdo[1]["Target position"].raw = start + distance * k // steps
        node.rpdo[1]["Controlword"].raw = 0x0F
        node.rpdo[1].transmit()
        time.sleep(period_s)
    return start + distance


def test_csp_follows_a_ramp_at_1_ms_cia402_6_2_9(network: canopen.Network) -> None:
    node = drive402(network, 0.001)
    node.state = "OPERATION ENABLED"
    node.rpdo[1]["Target position"].raw = position(node)
    node.rpdo[1].transmit()
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    end = _csp_ramp(node, network, 5000, 0.001)
    wait_position(node, end)
    assert node.state == "OPERATION ENABLED"
    node.state = "SWITCH ON DISABLED"


def test_csv_and_cst_move_the_axis_cia402_6_2_10_6_2_11(network: canopen.Network) -> None:
    node = drive402(network)
    node.state = "OPERATION ENABLED"
    node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
    start = position(node)
    node.sdo["Target velocity"].raw = 40000
    eventually(lambda: position(node) > start + 4000, 10.0, "csv moving forward")
    node.sdo["Target velocity"].raw = 0
    node.state = "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    start = position(node)
    node.sdo["Target torque"].raw = 100  # 10 % of rated torque (per mille)
    eventually(lambda: abs(position(node) - start) > 1000, 10.0, "cst moving")
    node.sdo["Target torque"].raw = 0
    node.state = "SWITCH ON DISABLED"


def test_emcy_on_a_fault_and_reset_from_fault_cia402_6_2_1(network: canopen.Network) -> None:
    node = drive402(network)
    emcys: list[Any] = []
    node.emcy.add_callback(emcys.append)
    node.state = "OPERATION ENABLED"
    node.op_mode = "PROFILED POSITION"
    # a following-error fault: a 1-count window, a fast move
    node.sdo["Following error window"].raw = 1
    node.sdo["Following error time out"].raw = 0
    node.rpdo[1]["Target position"].raw = position(node) + 200000
    node.rpdo[1]["Controlword"].raw = 0x3F
    node.rpdo[1].transmit()
    eventually(lambda: node.is_faulted(), 10.0, "FAULT")
    eventually(lambda: any(e.code == 0x8611 for e in emcys), 5.0, "EMCY 0x8611 following error")
    node.sdo["Following error window"].raw = 10000
    node.reset_from_fault()
    assert not node.is_faulted()
    node.state = "SWITCH ON DISABLED"
