"""CanopenDevice asks only the services that may have a deadline: the answer is the plain minimum.

``CanopenDevice.next_deadline_ns`` and ``process`` skip a service that says it has no timed
work (``Service.has_deadline`` False: idle SDO server, no heartbeat, no monitoring, no EMCY
queued, no timed PDO). These tests drive each CiA 301 service into the state where it does
have a deadline and back, and check at every step that a service saying False has no
deadline, that the device's answer is that of asking every service
(``deadline_by_asking_all``, below), and that the timed work still gets done by ``process``.
"""

from __future__ import annotations

import struct

from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.heartbeat import HeartbeatTimeout, consumer_entry
from fieldbus.cia301.nmt import CommObject, NmtCommand, NmtMaster
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import RpdoTimeout, configure_pdo
from fieldbus.cia301.service import AT_ONCE_NS, Service, frame
from fieldbus.cia301.sync import SyncLost

NODE = 5


def _device(*, sync_loss_periods: float | None = None) -> CanopenDevice:
    od = ObjectDictionary(NODE)
    add_communication_profile(od, NODE)
    od.add_variable(0x6040, "Controlword", DataType.UNSIGNED16, access=AccessType.RW, pdo_mappable=True)
    od.add_variable(0x6041, "Statusword", DataType.UNSIGNED16, access=AccessType.RO, pdo_mappable=True)
    configure_pdo(od, "rpdo", 1, [(0x6040, 0, 16)], transmission_type=255, event_timer_ms=20)
    configure_pdo(od, "tpdo", 1, [(0x6041, 0, 16)], transmission_type=254, event_timer_ms=7)
    device = CanopenDevice(od, NODE, sync_loss_periods=sync_loss_periods)
    device.boot(0)
    return device


def _services(device: CanopenDevice) -> list[Service]:
    return [device.nmt, device.sdo, device.heartbeat, device.heartbeat_consumer, device.sync,
            device.emcy, device.pdo]


def deadline_by_asking_all(device: CanopenDevice) -> int | None:
    """The device's next deadline the plain way: every service asked (PDOs only where NMT
    allows them, CiA 301 7.3.2.2), the minimum taken."""
    if not device._booted:
        return None
    services: list[Service] = [device.nmt, device.sdo, device.heartbeat, device.heartbeat_consumer,
                               device.sync, device.emcy]
    if device.nmt.allows(CommObject.PDO):
        services.append(device.pdo)
    deadlines = [d for d in (s.next_deadline_ns() for s in services) if d is not None]
    return min(deadlines) if deadlines else None


def _same_deadline(device: CanopenDevice) -> int | None:
    for service in _services(device):
        if not service.has_deadline:
            assert service.next_deadline_ns() is None, type(service).__name__
    fast, plain = device.next_deadline_ns(), deadline_by_asking_all(device)
    assert fast == plain
    return fast


def test_idle_pre_operational_device_has_no_deadline() -> None:
    """CiA 301 7.3.2.2: in pre-operational no PDO runs; without 0x1017 nothing is timed."""
    device = _device()
    assert _same_deadline(device) is None


def test_operational_event_timer_tpdo_and_rpdo_deadline() -> None:
    """0x1800:05 event timer and 0x1400:05 RPDO deadline monitoring give the deadlines."""
    device = _device()
    device.on_frame(NmtMaster().command(NmtCommand.START, NODE), 0)
    assert _same_deadline(device) == 7_000_000
    device.on_frame(frame(0x200 + NODE, struct.pack("<H", 6)), 1_000_000)
    device.process(7_000_000)
    assert _same_deadline(device) is not None
    for k in range(2, 40):
        device.process(k * 1_000_000)
        _same_deadline(device)
    assert any(isinstance(ev, RpdoTimeout) for ev in device.drain_app_events())


def test_heartbeat_producer_deadline_follows_0x1017() -> None:
    """0x1017 producer heartbeat time: written, the producer restarts and is next due one period on."""
    device = _device()
    device.od.find(0x1017).set(50)
    assert _same_deadline(device) == AT_ONCE_NS  # restart pending: process at once
    device.process(10_000_000)
    assert _same_deadline(device) == 60_000_000
    assert [m.arbitration_id for m in device.process(60_000_000)] == [0x700 + NODE]


def test_heartbeat_consumer_deadline_and_timeout() -> None:
    """0x1016 consumer: after the first heartbeat, a timeout is due one consumer time later."""
    device = _device()
    device.od.find(0x1016, 1).set(consumer_entry(9, 30))
    _same_deadline(device)
    device.on_frame(frame(0x709, b"\x05"), 100_000_000)
    assert _same_deadline(device) == 130_000_000
    device.process(130_000_000)
    assert any(isinstance(ev, HeartbeatTimeout) for ev in device.drain_app_events())
    _same_deadline(device)


def test_emcy_inhibit_time_queues_and_releases() -> None:
    """0x1015 inhibit time (100 us units): the second EMCY waits in the queue until it has passed."""
    device = _device()
    device.od.find(0x1015).set(100)  # 10 ms
    first = device.raise_error(0x5000, now_ns=0)
    assert [m.arbitration_id for m in first] == [0x80 + NODE]
    assert device.raise_error(0x6000, now_ns=0) == []
    assert _same_deadline(device) is not None
    assert device.process(5_000_000) == []
    sent = device.process(_same_deadline(device) or 0)
    assert [m.arbitration_id for m in sent] == [0x80 + NODE]
    assert _same_deadline(device) is None


def test_sdo_transfer_in_progress_times_out() -> None:
    """CiA 301 7.2.4.3: a segmented upload left hanging is aborted after the SDO timeout."""
    device = _device()
    # initiate upload of 0x1008 (device name, longer than 4 bytes: segmented)
    reply = device.on_frame(frame(0x600 + NODE, bytes([0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0])), 0)
    assert [m.data[0] & 0xE0 for m in reply] == [0x40]
    assert _same_deadline(device) == 1_000_000_000
    aborted = device.process(1_000_000_000)
    assert [m.data[0] for m in aborted] == [0x80]
    assert _same_deadline(device) is None


def test_sync_loss_watching() -> None:
    """0x1006 and the drive's SYNC-loss watch: the deadline is k periods after the last SYNC."""
    device = _device(sync_loss_periods=3)
    device.od.find(0x1006).set(1000)
    device.on_frame(NmtMaster().command(NmtCommand.START, NODE), 0)
    device.on_frame(frame(0x080), 10_000_000)
    assert _same_deadline(device) is not None
    for k in range(11, 20):
        device.process(k * 1_000_000)
        _same_deadline(device)
    assert any(isinstance(ev, SyncLost) for ev in device.drain_app_events())


def test_nmt_reset_pending_boots_in_process() -> None:
    """CiA 301 7.3.2.2.1: after a reset command the node boots again (boot-up 0x700 + ID)."""
    device = _device()
    device.on_frame(NmtMaster().command(NmtCommand.RESET_COMMUNICATION, NODE), 200_000_000)
    _same_deadline(device)
    # The device handles the reset at once (restores the OD, boots): no boot pending after it.
    assert device.nmt.next_deadline_ns() is None
    assert _same_deadline(device) is None


def test_has_deadline_flags_follow_the_services() -> None:
    """Service.has_deadline: False while idle, True while timed work is pending, False again after.

    EMCY 0x1015 inhibit queue, SDO transfer (CiA 301 7.2.4.3 timeout), NMT reset, 0x1017.
    """
    device = _device()
    device.od.find(0x1015).set(100)  # 10 ms inhibit
    assert not device.emcy.has_deadline and not device.sdo.has_deadline and not device.nmt.has_deadline
    device.raise_error(0x5000, now_ns=0)
    device.raise_error(0x6000, now_ns=0)  # inhibited: queued
    assert device.emcy.has_deadline
    device.process(10_000_000)
    assert not device.emcy.has_deadline
    device.on_frame(frame(0x600 + NODE, bytes([0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0])), 0)
    assert device.sdo.has_deadline
    device.process(1_000_000_000)  # the transfer times out and is aborted
    assert not device.sdo.has_deadline
    device.od.find(0x1017).set(20)
    assert device.heartbeat.has_deadline
    device.process(1_000_000_000)
    assert device.heartbeat.has_deadline and _same_deadline(device) == 1_020_000_000
    device.od.find(0x1017).set(0)
    device.process(1_010_000_000)
    assert not device.heartbeat.has_deadline and _same_deadline(device) is None


def test_sync_consumer_has_deadline_follows_loss_periods() -> None:
    """The SYNC loss watch is the consumer's only timed work: has_deadline follows loss_periods."""
    device = _device()
    assert not device.sync.has_deadline
    device.sync.loss_periods = 2
    assert device.sync.has_deadline
    device.sync.loss_periods = None
    assert not device.sync.has_deadline
