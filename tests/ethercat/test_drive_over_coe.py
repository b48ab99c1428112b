"""A CiA 402 drive behind an ESC: configured over CoE SDO, enabled and moved through the process image.

ETG.1000.6 5.6.2 (CoE SDO carries the CiA 301 SDO frame), 5.6.7.4 (the process image from the
PDO mapping); ETG.1000.4 9 (DC SYNC0); CiA 402-2 (controlword 0x6040, statusword 0x6041, modes
0x6060, target 0x607A, position actual 0x6064). The drive is the very ``DriveNode`` of the CAN
bench; the ESC hands it a SYNC at each SYNC0 before it applies the new outputs (CiA 301 7.2.5:
synchronous RPDO data take effect at the SYNC).
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from drives.node import DEVICE_TYPE_CIA402_SERVO, DriveConfig, DriveNode
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia402.pds import PdsState, state_from_statusword
from fieldbus.clock import SimClock
from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.master import EthercatMaster
from fieldbus.ethercat.node_host import SlaveNodeHost

NODE_ID = 5
CYCLE_S = 0.001
RXPDO1 = struct.Struct("<Hih")  # 0x6040 controlword, 0x607A target position, 0x60B2 torque offset
TXPDO1 = struct.Struct("<Hih")  # 0x6041 statusword, 0x6064 position actual value, 0x6077 torque actual


class Rig:
    def __init__(self) -> None:
        self.clock = SimClock()
        self.bus = EthercatBus(self.clock)
        self.drive = DriveNode(NODE_ID, DriveConfig(start_position_m=0.02))
        self.host = SlaveNodeHost(self.drive, self.clock)
        self.slave = self.host.slave
        self.bus.attach(self.slave)
        self.host.start()
        self.master = EthercatMaster(self.bus)

    def run(self, coro):  # noqa: ANN001, ANN201 - a coroutine and its result
        return self.clock.run(coro)

    async def to_pre_op(self) -> None:
        m = self.master
        await m.assign_station_addresses(await m.scan())
        await m.configure_mailboxes()
        await m.request_state(AlState.PRE_OP)

    async def to_op(self) -> None:
        m = self.master
        await m.configure_process_data()
        await m.configure_dc()
        await m.configure_sync0(CYCLE_S)  # SYNC0 half a cycle after each frame (the default shift)
        await m.request_state(AlState.SAFE_OP)
        await m.request_state(AlState.OP)

    def inputs(self) -> tuple[int, int, int]:
        return TXPDO1.unpack(bytes(self.master.input_image(0)))

    def set_outputs(self, controlword: int, target_counts: int) -> None:
        self.master.output_image(0)[:] = RXPDO1.pack(controlword, target_counts, 0)

    async def cycles(self, n: int, fill: Callable[[int], None] | None = None) -> int:
        return await self.master.run_cyclic(CYCLE_S, n, fill)


def test_the_node_id_is_the_station_alias_and_sdo_runs_over_coe() -> None:
    """The ESC's configured station alias (0x0012) is the drive's node ID; CoE SDO upload of 0x1000
    gives the CiA 402 servo device type, and a CoE download of 0x6060 reaches the drive's OD."""
    rig = Rig()

    async def main() -> None:
        await rig.to_pre_op()
        assert rig.master.slaves[0].node_id == NODE_ID
        device_type = await rig.master.sdo_upload(0, 0x1000, 0)
        assert int.from_bytes(device_type, "little") == DEVICE_TYPE_CIA402_SERVO
        await rig.master.sdo_download(0, 0x6060, 0, struct.pack("<b", 8))

    rig.run(main())
    assert rig.drive.od.get(0x6060) == 8
    assert rig.drive.device.state is NmtState.PRE_OPERATIONAL  # AL PRE-OP <-> NMT pre-operational


def test_the_image_holds_the_valid_pdos_only() -> None:
    """Behind its ESC the CANopen drive's PDOs valid on CAN are the PDO assignment (ETG.1000.6 5.6.7.4,
    0x1C12/0x1C13): RxPDO1/TxPDO1 (8 bytes each) make the image; RPDO2/TPDO2 are mapped but their
    COB-IDs were invalid (0x1401:01 / 0x1801:01 bit 31), so they are not assigned."""
    rig = Rig()

    async def main() -> None:
        await rig.to_pre_op()
        await rig.to_op()

    rig.run(main())
    s = rig.master.slaves[0]
    assert (s.output_bytes, s.input_bytes) == (8, 8)
    assert [(p.mapping_index, p.cob_id) for p in s.rx_pdos] == [(0x1600, 0x200 + NODE_ID)]
    assert [(p.mapping_index, p.cob_id) for p in s.tx_pdos] == [(0x1A00, 0x180 + NODE_ID)]
    assert (rig.slave.output_bytes, rig.slave.input_bytes) == (8, 8)
    assert [rig.drive.od.get(0x1C12, k) for k in range(2)] == [1, 0x1600]
    assert [rig.drive.od.get(0x1C13, k) for k in range(2)] == [1, 0x1A00]
    assert rig.drive.device.state is NmtState.OPERATIONAL


def test_outputs_take_effect_at_sync0_after_the_drive_sampled() -> None:
    """A target written by the cyclic frame is in 0x607A only from the next SYNC0 on, and the
    drive's cycle grid is locked to the SYNC0 it was handed (its SYNC)."""
    rig = Rig()

    async def main() -> None:
        await rig.to_pre_op()
        await rig.master.sdo_download(0, 0x6060, 0, struct.pack("<b", 8))
        await rig.to_op()
        await rig.cycles(5)
        _, position, _ = rig.inputs()
        target = position + 123
        before = rig.drive.od.get(0x607A)
        rig.set_outputs(0x0006, target)
        await rig.master.cycle()  # the frame has passed; SYNC0 is half a cycle ahead
        assert rig.drive.od.get(0x607A) == before
        await rig.clock.sleep(CYCLE_S)
        assert rig.drive.od.get(0x607A) == target

    rig.run(main())
    last = rig.slave.sync0_events[-1]
    assert rig.drive.t_ns == last.true_ns


def test_cia402_drive_enabled_and_moved_in_csp_over_process_data() -> None:
    """CiA 402-2 6.3: controlword 0x06, 0x07, 0x0F in the outputs walk the state machine to
    OPERATION ENABLED (statusword from the inputs); in csp (0x6060 = 8, set over CoE) a ramp of
    targets moves the axis 10 mm, and 0x6064 in the inputs arrives at the final target."""
    rig = Rig()
    states: list[PdsState | None] = []

    async def main() -> None:
        await rig.to_pre_op()
        await rig.master.sdo_download(0, 0x6060, 0, struct.pack("<b", 8))
        await rig.to_op()
        await rig.cycles(3)
        _, start, _ = rig.inputs()
        for cw in (0x06, 0x07, 0x0F):
            rig.set_outputs(cw, start)
            await rig.cycles(4)
            states.append(state_from_statusword(rig.inputs()[0]))
        distance = round(0.010 * rig.drive.cpm)
        ramp = 400

        def fill(k: int) -> None:
            frac = min(1.0, (k + 1) / ramp)
            smooth = frac * frac * (3 - 2 * frac)
            rig.set_outputs(0x0F, start + round(distance * smooth))

        assert await rig.cycles(ramp + 300, fill) == ramp + 300
        statusword, position, _ = rig.inputs()
        states.append(state_from_statusword(statusword))
        assert abs(position - (start + distance)) <= 3, (position, start + distance)
        assert statusword & 0x1000  # bit 12 in csp: the drive follows the command value

    rig.run(main())
    assert states == [PdsState.READY_TO_SWITCH_ON, PdsState.SWITCHED_ON, PdsState.OPERATION_ENABLED,
                      PdsState.OPERATION_ENABLED]
    assert rig.master.events == []
    assert abs(rig.drive.sim.truth().motor_position_m - (0.02 + 0.010)) < 5e-6


def test_a_hook_before_the_outputs_sees_the_old_outputs(make_line) -> None:  # noqa: ANN001
    """EthercatSlave.add_cycle_hook(before_outputs=True) runs before SM2 is unpacked into the OD
    (the place of a CANopen SYNC), an ordinary cycle hook after it."""
    line = make_line(1)
    seen: list[tuple[str, int]] = []
    od = line.devices[0].od
    line.slaves[0].add_cycle_hook(lambda _c, _t: seen.append(("before", int(od.get(0x2100)))), before_outputs=True)
    line.slaves[0].add_cycle_hook(lambda _c, _t: seen.append(("after", int(od.get(0x2100)))))
    m = line.master
    line.run(m.bring_up())

    def fill(k: int) -> None:
        m.output_image(0)[:] = struct.pack("<i", 10 + k)

    line.run(m.run_cyclic(0.001, 2, fill))
    assert seen[-4:] == [("before", 0), ("after", 10), ("before", 10), ("after", 11)]
