"""The ``canopen`` package as the master of a whole servonet CiA 301 device.

A peer nobody here wrote reads our exported EDS (CiA 306), watches our boot-up
and heartbeat (CiA 301, 7.2.8.3.2), drives our NMT state machine (7.3.2),
re-maps our PDOs over SDO by the CiA 301 procedure (7.2.2.4) with
``PdoMaps.save()``, and receives SYNC-triggered TPDOs (7.2.5) carrying the
values we set in the OD. Everything runs on a python-can ``virtual`` bus.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia306.eds import export_eds
from fieldbus.host import HostedDevice

NODE_ID = 5
TIMEOUT_S = 5.0


def device_od() -> ObjectDictionary:
    od = ObjectDictionary(NODE_ID)
    add_communication_profile(od, NODE_ID, device_type=0x00020192, device_name="servonet test device")
    od.add_variable(0x2100, "Counter", DataType.UNSIGNED16, access=AccessType.RWR, pdo_mappable=True,
                    default=0x1234)
    od.add_variable(0x2101, "Position", DataType.INTEGER32, access=AccessType.RWR, pdo_mappable=True,
                    default=-123456)
    od.add_variable(0x2102, "Command", DataType.INTEGER16, access=AccessType.RWW, pdo_mappable=True,
                    default=0)
    od.add_variable(0x2103, "Not mappable", DataType.UNSIGNED32, default=7)
    return od


class Session:
    def __init__(self, tmp_path: Path) -> None:
        channel = f"dev-{uuid.uuid4().hex}"
        self.od = device_od()
        self.eds_path = tmp_path / "device.eds"
        export_eds(self.od, self.eds_path)
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.connect(interface="virtual", channel=channel)
        self.node = self.network.add_node(NODE_ID, str(self.eds_path))
        self.node.sdo.RESPONSE_TIMEOUT = 3.0
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.device = CanopenDevice(self.od, NODE_ID)
        self.hosted = HostedDevice(self.device, self.bus, boot=False)

    def close(self) -> None:
        self.hosted.close()
        self.bus.shutdown()
        self.network.disconnect()


@pytest.fixture
def session(tmp_path: Path) -> Iterator[Session]:
    s = Session(tmp_path)
    yield s
    s.close()


def test_import_od_of_our_exported_eds_matches_the_device(session: Session) -> None:
    """CiA 306: canopen.import_od reads our EDS; node-relative defaults resolve for node 5."""
    cod = canopen.import_od(str(session.eds_path), NODE_ID)
    assert cod[0x1200][1].default == 0x600 + NODE_ID
    assert cod[0x1200][2].default == 0x580 + NODE_ID
    assert cod[0x1014].default == 0x80 + NODE_ID
    assert cod[0x2101].pdo_mappable and not cod[0x2103].pdo_mappable
    assert cod[0x1000].access_type == "ro"
    # and what it reads by SDO from the running node is what the EDS describes
    session.hosted.boot()
    assert session.node.sdo[0x1000].raw == 0x00020192
    assert session.node.sdo[0x1008].raw == "servonet test device"
    assert session.node.sdo[0x2101].raw == -123456


def test_boot_up_then_heartbeat_and_nmt_state_changes(session: Session) -> None:
    """CiA 301 7.3.2: boot-up, then pre-operational; NMT start/stop/pre-op seen in the heartbeat."""
    # the boot-up comes a little later, so canopen is already waiting for it
    booter = threading.Timer(0.2, session.hosted.boot)
    booter.start()
    session.node.nmt.wait_for_bootup(TIMEOUT_S)
    booter.join()
    session.node.sdo[0x1017].raw = 50  # producer heartbeat time, ms
    assert session.node.nmt.wait_for_heartbeat(TIMEOUT_S) == "PRE-OPERATIONAL"
    for target, expected in (("OPERATIONAL", NmtState.OPERATIONAL), ("STOPPED", NmtState.STOPPED),
                             ("PRE-OPERATIONAL", NmtState.PRE_OPERATIONAL)):
        session.node.nmt.state = target
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            if session.node.nmt.wait_for_heartbeat(TIMEOUT_S) == target:
                break
        assert session.node.nmt.state == target
        assert session.hosted.call(lambda: session.device.state) is expected


def test_sdo_is_not_answered_in_stopped(session: Session) -> None:
    """CiA 301 table 48: SDO is not available in the stopped state."""
    session.hosted.boot()
    session.node.nmt.send_command(0x02)  # stop
    session.node.sdo.RESPONSE_TIMEOUT = 0.3
    with pytest.raises(canopen.SdoCommunicationError):
        _ = session.node.sdo[0x1000].raw
    session.node.nmt.send_command(0x80)  # enter pre-operational
    session.node.sdo.RESPONSE_TIMEOUT = 3.0
    assert session.node.sdo[0x1000].raw == 0x00020192


def test_reset_communication_restores_0x1017_and_boots_again(session: Session) -> None:
    """CiA 301 7.3.2.2.1: reset communication restores 0x1000..0x1FFF and sends a new boot-up."""
    session.hosted.boot()
    session.node.sdo[0x1017].raw = 100
    session.node.sdo[0x2100].raw = 0x4321
    session.node.nmt.state = "RESET COMMUNICATION"
    session.node.nmt.wait_for_bootup(TIMEOUT_S)
    assert session.node.sdo[0x1017].raw == 0
    assert session.node.sdo[0x2100].raw == 0x4321  # application area kept
    session.node.nmt.state = "RESET"
    session.node.nmt.wait_for_bootup(TIMEOUT_S)
    assert session.node.sdo[0x2100].raw == 0x1234


def test_tpdo_remapped_by_canopen_save_and_sent_on_sync(session: Session) -> None:
    """CiA 301 7.2.2.4 mapping procedure through canopen's PdoMaps.save(), then SYNC-triggered TPDO."""
    session.hosted.boot()
    node = session.node
    node.tpdo.read()
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x2100)
    tpdo.add_variable(0x2101)
    tpdo.trans_type = 1
    tpdo.enabled = True
    node.tpdo.save()
    assert node.sdo[0x1A00][0].raw == 2
    assert node.sdo[0x1A00][1].raw == 0x21000010
    assert node.sdo[0x1A00][2].raw == 0x21010020
    assert node.sdo[0x1800][1].raw & 0x80000000 == 0

    session.hosted.call(lambda: session.od.set(0x2100, 0, 0xBEEF))
    session.hosted.call(lambda: session.od.set(0x2101, 0, -42))
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)  # the NMT command travels to the node thread (test-side wait, not node code)
    received = []
    for _ in range(20):
        session.network.sync.transmit()
        if tpdo.wait_for_reception(0.5) is not None:
            received.append((tpdo["Counter"].raw, tpdo["Position"].raw))
            break
    assert received == [(0xBEEF, -42)]


def test_remapping_a_not_mappable_object_is_refused_with_0x06040041(session: Session) -> None:
    """CiA 301 table 22: 0x06040041, object cannot be mapped to the PDO."""
    session.hosted.boot()
    node = session.node
    node.sdo[0x1800][1].raw = 0x80000185
    node.sdo[0x1A00][0].raw = 0
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x1A00][1].raw = 0x21030020
    assert err.value.code == 0x06040041


def test_rpdo_from_canopen_updates_our_od_at_sync(session: Session) -> None:
    """CiA 301 7.2.2.5: a synchronous RPDO takes effect at the next SYNC."""
    session.hosted.boot()
    node = session.node
    node.rpdo.read()
    rpdo = node.rpdo[1]
    rpdo.clear()
    rpdo.add_variable(0x2102)
    rpdo.trans_type = 1
    rpdo.enabled = True
    node.rpdo.save()
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    rpdo["Command"].raw = -300
    rpdo.transmit()
    time.sleep(0.05)
    assert session.hosted.call(lambda: session.od.get(0x2102)) == 0  # buffered until SYNC
    session.network.sync.transmit()
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline and session.hosted.call(lambda: session.od.get(0x2102)) != -300:
        time.sleep(0.01)
    assert session.hosted.call(lambda: session.od.get(0x2102)) == -300
