"""The EtherCAT master end to end: scan, addresses, mailboxes, PDO mapping over CoE, AL states, cyclic LRW."""

from __future__ import annotations

import struct

from fieldbus.cia301.device import add_communication_profile
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.ethercat.al import AlState, AlStatusCode
from fieldbus.ethercat.frame import Command
from fieldbus.ethercat.master import FrameLost, WorkingCounterFault, wkc_faults
from fieldbus.ethercat.slave import EthercatSlave

ACTUAL, STATUS, GAIN = 0x2101, 0x2102, 0x2104
N = 3


def test_scan_counts_slaves_by_the_brd_working_counter(make_line) -> None:  # noqa: ANN001
    """ETG.1000.4: BRD is executed by every slave, so its WKC is the slave count."""
    for n in (1, 3, 5):
        line = make_line(n)
        assert line.run(line.master.scan()) == n


def test_bring_up_reads_the_pdo_mapping_over_coe(make_line) -> None:  # noqa: ANN001
    """0x1C12/0x1C13 assign 0x1600/0x1A00; their entries give 4 output and 6 input bytes per slave."""
    line = make_line(N)
    m = line.master
    line.run(m.bring_up())
    assert all(s.state is AlState.OP for s in line.slaves)
    assert [(s.output_bytes, s.input_bytes) for s in m.slaves] == [(4, 6)] * N
    assert m.expected_wkc == 3 * N  # LRW: +2 outputs, +1 inputs per slave
    assert [s.output_offset for s in m.slaves] == [0, 4, 8]
    assert [s.input_offset for s in m.slaves] == [12, 18, 24]


def test_end_to_end_cyclic_exchange_with_coe_write_visible_in_txpdo(make_line) -> None:  # noqa: ANN001
    """3 slaves to OP, 20 cycles at 1 kHz with the right WKC every cycle; outputs reach the OD (RxPDO), the
    application's answer comes back (TxPDO); an SDO download of 0x2102 then shows up in the input image."""
    line = make_line(N)
    m = line.master
    line.run(m.bring_up())

    def fill(k: int) -> None:
        for p in range(N):
            m.output_image(p)[:] = struct.pack("<i", 1000 * p + k)

    good = line.run(m.run_cyclic(0.001, 20, fill))
    assert good == 20 and m.events == []
    for p, dev in enumerate(line.devices):
        assert dev.od.get(0x2100) == 1000 * p + 19
        # inputs are packed after each frame, so the image read in cycle 19 answers cycle 18
        actual, status = struct.unpack("<iH", m.input_image(p))
        assert actual == 2 * (1000 * p + 18)
        assert status == 0x0100 + p + 1
    assert all(len(c) >= 20 for c in line.hook_calls)
    line.run(m.sdo_download(2, STATUS, 0, struct.pack("<H", 0xBEEF)))
    line.run(m.run_cyclic(0.001, 2, fill))
    assert struct.unpack("<iH", m.input_image(2))[1] == 0xBEEF
    assert struct.unpack("<iH", m.input_image(1))[1] == 0x0102
    assert m.events == []


def test_a_dead_slave_is_a_working_counter_fault(make_line) -> None:  # noqa: ANN001
    """Slave 2 powered off: the line closes behind slave 1; LRW returns WKC 6 instead of 9, a fault event."""
    line = make_line(N)
    m = line.master
    line.run(m.bring_up())
    line.run(m.run_cyclic(0.001, 3))
    line.slaves[2].power_off()
    good = line.run(m.run_cyclic(0.001, 4))
    assert good == 0
    faults = wkc_faults(m.events)
    assert len(faults) == 4
    assert all(f.command is Command.LRW and (f.expected, f.got) == (9, 6) for f in faults)
    assert faults[0].cycle == 3


def test_a_slave_falling_out_of_op_is_a_working_counter_fault(make_line) -> None:  # noqa: ANN001
    """Slave 0 drops to SAFE-OP (watchdog, 0x001B): its outputs are refused, WKC 9 -> 7; the AL status says why."""
    line = make_line(N)
    m = line.master
    line.run(m.bring_up())
    line.slaves[0].local_error(AlStatusCode.SYNC_MANAGER_WATCHDOG)
    assert not line.run(m.cycle())
    (fault,) = m.events
    assert isinstance(fault, WorkingCounterFault) and (fault.expected, fault.got) == (9, 7)
    statuses = line.run(m.read_status())
    assert [(st.state, st.error, st.code) for st in statuses] == [
        (AlState.SAFE_OP, True, 0x001B), (AlState.OP, False, 0), (AlState.OP, False, 0)]
    # acknowledge and return to OP: the working counter is right again
    line.run(m.request_state(AlState.OP, [0], ack=True))
    assert line.run(m.cycle())


def test_a_removed_slave_is_detected(make_line) -> None:  # noqa: ANN001
    """Slave 1 unplugged, slave 2 moves up: the logical addresses still find 0 and 2, so WKC 9 -> 6."""
    line = make_line(N)
    m = line.master
    line.run(m.bring_up())
    line.bus.detach(line.slaves[1])
    assert not line.run(m.cycle())
    (fault,) = wkc_faults(m.events)
    assert fault.got == 6
    assert line.run(m.scan()) == N - 1


def test_lost_frame_is_a_fault_event(make_line) -> None:  # noqa: ANN001
    """The first slave off: nothing comes back within the cycle; the master reports FrameLost, never raises."""
    line = make_line(2)
    m = line.master
    line.run(m.bring_up())
    line.slaves[0].power_off()
    assert line.run(m.run_cyclic(0.001, 2)) == 0
    assert [type(e) for e in m.events] == [FrameLost, FrameLost]


def test_sdo_in_op_changes_the_application(make_line) -> None:  # noqa: ANN001
    """CoE SDO stays available in OP (ETG.1000.6: mailbox in PRE-OP, SAFE-OP and OP)."""
    line = make_line(1)
    m = line.master
    line.run(m.bring_up())
    line.run(m.sdo_download(0, GAIN, 0, struct.pack("<I", 321)))
    assert line.devices[0].od.get(GAIN) == 321
    assert line.run(m.sdo_upload(0, ACTUAL, 0)) == struct.pack("<i", 0)


def test_syncmanager_watchdog_drops_a_slave_when_the_master_stops(make_line) -> None:  # noqa: ANN001
    """ESC process-data watchdog (0x0420 x 100 us = 100 ms): no outputs written for that long -> SAFE-OP,
    AL status code 0x001B; the next LRW then shows the fault in its working counter."""
    line = make_line(2)
    m = line.master
    line.run(m.bring_up())
    assert line.slaves[0].watchdog_time_ns() == 100_000_000
    line.run(m.run_cyclic(0.001, 5))
    line.clock.advance(0.099)
    assert all(s.state is AlState.OP for s in line.slaves)
    line.clock.advance(0.002)
    assert all(s.state is AlState.SAFE_OP for s in line.slaves)
    assert [st.code for st in line.run(m.read_status())] == [0x001B, 0x001B]
    assert not line.run(m.cycle())
    assert wkc_faults(m.events)[-1].got == 2  # inputs only: 1 + 1


def test_al_state_is_mirrored_to_the_devices_nmt_state(make_line) -> None:  # noqa: ANN001
    """A CANopen profile keeps seeing NMT: AL OP = OPERATIONAL, any other AL state = PRE-OPERATIONAL."""
    line = make_line(1)
    m = line.master
    dev = line.devices[0]
    assert dev.state is NmtState.PRE_OPERATIONAL
    line.run(m.bring_up())
    assert dev.state is NmtState.OPERATIONAL
    line.run(m.request_state(AlState.SAFE_OP))
    assert dev.state is NmtState.PRE_OPERATIONAL


def test_slave_without_pdo_assignment_objects_and_input_only(make_line) -> None:  # noqa: ANN001
    """No 0x1C12/0x1C13: the non-empty mapping records count (master and slave agree). An input-only slave
    (an OD and its SdoServer, no CanopenDevice) adds 1 to the LRW working counter and runs its cycle on
    each read of its inputs."""
    line = make_line(2)
    od = ObjectDictionary(9)
    add_communication_profile(od, 9)
    od.add_variable(0x6000, "Digital inputs", DataType.UNSIGNED8, access=AccessType.RO, pdo_mappable=True,
                    default=0xA5)
    configure_pdo(od, "tpdo", 1, [(0x6000, 0, 8)])
    sensor = EthercatSlave(od=od, node_id=9)
    ticks: list[int] = []
    sensor.add_cycle_hook(lambda _c, t: ticks.append(t))
    line.bus.attach(sensor)
    m = line.master
    line.run(m.bring_up())
    assert [(s.output_bytes, s.input_bytes) for s in m.slaves] == [(4, 6), (4, 6), (0, 1)]
    assert m.expected_wkc == 3 + 3 + 1
    assert line.run(m.run_cyclic(0.001, 5)) == 5
    assert bytes(m.input_image(2)) == b"\xa5"
    assert len(ticks) == 5
