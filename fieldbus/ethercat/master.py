"""The EtherCAT master: scan, configure, bring up to OP, CoE SDO, and the cyclic exchange.

Start-up follows ETG.1000.6 / ETG.1020 as an EtherCAT master does it:

1. **scan**: BRD of register 0x0000; every slave executes it, so the working
   counter is the number of slaves;
2. **station addresses**: APWR 0x0010 to each position (ADP = -position);
3. **mailboxes**: SM0 (master -> slave) and SM1 (slave -> master), then INIT -> PRE-OP;
4. **process data**: the PDO assignment (0x1C12/0x1C13) and mapping (0x1600../0x1A00..)
   are read over CoE SDO; SM2/SM3 and two FMMUs per slave map one logical image
   (all outputs, then all inputs), then PRE-OP -> SAFE-OP (-> DC) -> OP;
5. **cycle**: one LRW over the whole image each period; its expected working
   counter is ``sum(2 per slave with outputs + 1 per slave with inputs)``; a
   different one, or a frame that never returns, is a fault event (the bus can
   cause it; it never raises).

There is no SII EEPROM here, so the master uses the usual default layout
(mailboxes at 0x1000/0x1080 of :data:`MAILBOX_BYTES`, process data from 0x1100)
instead of reading it from the slave's category strings.

Everything is ``async`` on the bus's :class:`Clock`: on a :class:`SimClock`
(``clock.run(main())``) a whole start-up takes no wall time.
"""

from __future__ import annotations

import asyncio
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can

from fieldbus.cia301.abort import SdoAbortCode
from fieldbus.cia301.pdo import RPDO_MAPPING, TPDO_MAPPING
from fieldbus.cia301.pdo_map import split_entry
from fieldbus.cia301.sdo_client import (
    SdoClient,
    SdoClientError,
    SdoTransferAborted,
    SdoTransferDone,
)
from fieldbus.cia301.service import Event
from fieldbus.clock import s_to_ns
from fieldbus.ethercat.al import AL_ERROR_INDICATION, AL_STATE_MASK, AlState
from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.coe import CoeService, Mailbox, MailboxType, sdo_request, split_coe
from fieldbus.ethercat.dc import propagation_delays, system_time_offsets
from fieldbus.ethercat.frame import (
    MAX_DATAGRAMS_BYTES,
    Command,
    Datagram,
    EthercatFrame,
    auto_increment_address,
)
from fieldbus.ethercat.slave import (
    DC_ACTIVATE_CYCLIC,
    DC_ACTIVATE_SYNC0,
    FMMU_BYTES,
    FMMU_TYPE_READ,
    FMMU_TYPE_WRITE,
    RXPDO_ASSIGN,
    SM_BYTES,
    SM_CONTROL_INPUTS,
    SM_CONTROL_MAILBOX_IN,
    SM_CONTROL_MAILBOX_OUT,
    SM_CONTROL_OUTPUTS,
    SM_INPUTS,
    SM_MAILBOX_IN,
    SM_MAILBOX_OUT,
    SM_OUTPUTS,
    TXPDO_ASSIGN,
    Reg,
)

MAILBOX_OUT_START = 0x1000
MAILBOX_IN_START = 0x1080
MAILBOX_BYTES = 128
PROCESS_DATA_START = 0x1100
FIRST_STATION_ADDRESS = 0x1001
LOGICAL_BASE = 0x00010000


class EthercatError(Exception):
    """Start-up could not be done as asked; the message names the slave (position, station address)."""


class AlStateError(EthercatError):
    def __init__(self, position: int, station: int, requested: AlState, status: int, code: int) -> None:
        self.position, self.station, self.requested, self.status, self.code = position, station, requested, status, code
        super().__init__(
            f"slave {position} (station 0x{station:04X}) refused {requested.name}: AL status 0x{status:02X}, "
            f"AL status code 0x{code:04X}"
        )


#: (position, 0x1C12 or 0x1C13, the mapping indices assigned) -> those to assign instead
PdoReassign = Callable[[int, int, list[int]], list[int]]


@dataclass(frozen=True)
class WorkingCounterFault(Event):
    """A cyclic datagram came back with another working counter than expected."""

    cycle: int
    t_s: float
    command: Command
    expected: int
    got: int


@dataclass(frozen=True)
class FrameLost(Event):
    """A cyclic frame did not come back within its period."""

    cycle: int
    t_s: float


@dataclass(frozen=True)
class CoeEmergency(Event):
    """A CoE emergency read from a slave's mailbox: the CiA 301 EMCY fields."""

    position: int
    error_code: int
    error_register: int
    data: bytes


@dataclass(frozen=True)
class SlaveStatus:
    position: int
    station: int
    state: int
    error: bool
    code: int


@dataclass(frozen=True)
class PdoLayout:
    """One PDO in a slave's process image: its mapping record, its CiA 301 COB-ID (0x1400../0x1800..
    sub 1, None when the slave has no communication record), and where its bytes lie in the
    slave's outputs (RxPDO) or inputs (TxPDO)."""

    mapping_index: int
    cob_id: int | None
    offset: int
    length: int


@dataclass
class SlaveConfig:
    """What the master knows of one slave."""

    position: int
    station: int
    node_id: int
    alias: int = 0
    output_bytes: int = 0
    input_bytes: int = 0
    output_offset: int = 0  # in the image
    input_offset: int = 0
    dc: bool = False
    delay_ns: int = 0
    offset_ns: int = 0
    rx_pdos: list[PdoLayout] = field(default_factory=list)
    tx_pdos: list[PdoLayout] = field(default_factory=list)


class EthercatMaster:
    def __init__(
        self,
        bus: EthercatBus,
        *,
        frame_timeout_s: float = 0.001,
        mailbox_timeout_s: float = 0.05,
        poll_interval_s: float = 50e-6,
        sdo_timeout_s: float = 0.1,
    ) -> None:
        self.bus = bus
        self.clock = bus.clock
        self.frame_timeout_s = frame_timeout_s
        self.mailbox_timeout_s = mailbox_timeout_s
        self.poll_interval_s = poll_interval_s
        self.sdo_timeout_s = sdo_timeout_s
        self.slaves: list[SlaveConfig] = []
        self.events: list[Event] = []
        self.outputs = bytearray()
        self.inputs = bytearray()
        self.expected_wkc = 0
        self.cycles_done = 0
        self.dc_reference: int | None = None
        self._idx = 0
        self._mbx_counter: dict[int, int] = {}
        self._sdo: dict[int, SdoClient] = {}

    # --- frames -----------------------------------------------------------------------
    async def exchange(self, *datagrams: Datagram, timeout_s: float | None = None) -> EthercatFrame | None:
        """Send one frame of ``datagrams``; the returned frame, or None if it was lost."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[EthercatFrame] = loop.create_future()
        self._idx = (self._idx + 1) & 0xFF
        for dg in datagrams:
            dg.idx = self._idx

        def back(frame: EthercatFrame, _t: int) -> None:
            if not fut.done():
                fut.set_result(frame)

        self.bus.send(EthercatFrame(list(datagrams)), back)
        try:
            return await asyncio.wait_for(fut, self.frame_timeout_s if timeout_s is None else timeout_s)
        except TimeoutError:
            return None

    async def _exchange_checked(self, datagrams: Sequence[Datagram], what: str) -> list[Datagram]:
        """Send datagrams in as few frames as fit; a lost frame is an EthercatError naming ``what``."""
        out: list[Datagram] = []
        batch: list[Datagram] = []
        size = 0
        for dg in [*datagrams, None]:
            if dg is None or size + dg.encoded_length > MAX_DATAGRAMS_BYTES:
                if batch:
                    frame = await self.exchange(*batch)
                    if frame is None:
                        raise EthercatError(f"{what}: the frame did not come back (link down?)")
                    out.extend(frame.datagrams)
                batch, size = [], 0
            if dg is not None:
                batch.append(dg)
                size += dg.encoded_length
        return out

    def _slave(self, position: int) -> SlaveConfig:
        try:
            return self.slaves[position]
        except IndexError:
            raise EthercatError(f"no slave at position {position} ({len(self.slaves)} found)") from None

    # --- start-up -----------------------------------------------------------------------
    async def scan(self) -> int:
        """BRD 0x0000: the working counter is the number of slaves on the line."""
        (dg,) = await self._exchange_checked([Datagram.physical(Command.BRD, 0, Reg.TYPE, 1)], "scan")
        return dg.wkc

    async def assign_station_addresses(self, count: int | None = None) -> list[SlaveConfig]:
        n = await self.scan() if count is None else count
        dgs = [Datagram.physical(Command.APWR, auto_increment_address(p), Reg.STATION_ADDRESS,
                                 struct.pack("<H", FIRST_STATION_ADDRESS + p)) for p in range(n)]
        back = await self._exchange_checked(dgs, "station address assignment")
        for p, dg in enumerate(back):
            if dg.wkc != 1:
                raise EthercatError(f"slave {p}: APWR 0x0010 working counter {dg.wkc}, expected 1")
        aliases = await self._exchange_checked(
            [Datagram.physical(Command.FPRD, FIRST_STATION_ADDRESS + p, Reg.STATION_ALIAS, 2) for p in range(n)],
            "station aliases")
        self.slaves = []
        for p, dg in enumerate(aliases):
            alias = int.from_bytes(dg.data, "little") if dg.wkc == 1 else 0
            # A CoE device's configured station alias is its CANopen node ID when it is one (1..127);
            # else the node ID follows the position.
            node_id = alias if 1 <= alias <= 127 else p % 127 + 1
            self.slaves.append(SlaveConfig(p, FIRST_STATION_ADDRESS + p, node_id=node_id, alias=alias))
        self._sdo = {p: SdoClient(s.node_id, timeout_s=self.sdo_timeout_s) for p, s in enumerate(self.slaves)}
        return self.slaves

    @staticmethod
    def _sm(start: int, length: int, control: int, enable: bool = True) -> bytes:
        return struct.pack("<HHBBBB", start, length, control, 0, 1 if enable and length else 0, 0)

    async def configure_mailboxes(self) -> None:
        dgs = []
        for s in self.slaves:
            dgs.append(Datagram.physical(Command.FPWR, s.station, Reg.SM + SM_BYTES * SM_MAILBOX_OUT,
                                         self._sm(MAILBOX_OUT_START, MAILBOX_BYTES, SM_CONTROL_MAILBOX_OUT)))
            dgs.append(Datagram.physical(Command.FPWR, s.station, Reg.SM + SM_BYTES * SM_MAILBOX_IN,
                                         self._sm(MAILBOX_IN_START, MAILBOX_BYTES, SM_CONTROL_MAILBOX_IN)))
        await self._exchange_checked(dgs, "mailbox SyncManagers")

    async def read_status(self, positions: Sequence[int] | None = None) -> list[SlaveStatus]:
        """AL status (0x0130) and AL status code (0x0134) of the slaves."""
        targets = [self._slave(p) for p in (range(len(self.slaves)) if positions is None else positions)]
        back = await self._exchange_checked(
            [Datagram.physical(Command.FPRD, s.station, Reg.AL_STATUS, 6) for s in targets], "AL status")
        out = []
        for s, dg in zip(targets, back, strict=True):
            if dg.wkc != 1:
                out.append(SlaveStatus(s.position, s.station, 0, True, -1))
                continue
            status, _, code = struct.unpack("<HHH", dg.data)
            out.append(SlaveStatus(s.position, s.station, status & AL_STATE_MASK,
                                   bool(status & AL_ERROR_INDICATION), code))
        return out

    async def request_state(self, state: AlState, positions: Sequence[int] | None = None, *,
                            ack: bool = False, timeout_s: float = 0.1,
                            raise_on_error: bool = True) -> list[SlaveStatus]:
        """Write AL control and poll AL status until each slave is in ``state`` or indicates an error."""
        targets = [self._slave(p) for p in (range(len(self.slaves)) if positions is None else positions)]
        control = int(state) | (AL_ERROR_INDICATION if ack else 0)
        await self._exchange_checked(
            [Datagram.physical(Command.FPWR, s.station, Reg.AL_CONTROL, struct.pack("<H", control))
             for s in targets], f"AL control {state.name}")
        deadline = self.clock.now() + timeout_s
        while True:
            await self.clock.sleep(self.poll_interval_s)
            statuses = await self.read_status([s.position for s in targets])
            done = all(st.state == state or st.error for st in statuses)
            if done or self.clock.now() >= deadline:
                break
        if raise_on_error:
            for st in statuses:
                if st.state != state:
                    raise AlStateError(st.position, st.station, state, st.state | (0x10 if st.error else 0),
                                       st.code)
        return statuses

    # --- CoE ----------------------------------------------------------------------------
    def _next_counter(self, position: int) -> int:
        c = self._mbx_counter.get(position, 0) % 7 + 1
        self._mbx_counter[position] = c
        return c

    async def mailbox_write(self, position: int, request: Mailbox) -> bool:
        """Write ``request`` to SM0, retrying while it is full; False on timeout."""
        s = self._slave(position)
        deadline = self.clock.now() + self.mailbox_timeout_s
        raw = request.encode(MAILBOX_BYTES)
        while True:
            (dg,) = await self._exchange_checked(
                [Datagram.physical(Command.FPWR, s.station, MAILBOX_OUT_START, raw)], "mailbox write")
            if dg.wkc == 1:
                return True
            if self.clock.now() >= deadline:
                return False
            await self.clock.sleep(self.poll_interval_s)

    async def mailbox_read(self, position: int, *, wait: bool = True) -> Mailbox | None:
        """Read SM1 (WKC 1 = a mail was there); polls until the mailbox timeout if ``wait``.

        CoE emergencies met on the way are recorded as :class:`CoeEmergency` events and skipped.
        """
        s = self._slave(position)
        deadline = self.clock.now() + self.mailbox_timeout_s
        while True:
            (dg,) = await self._exchange_checked(
                [Datagram.physical(Command.FPRD, s.station, MAILBOX_IN_START, MAILBOX_BYTES)], "mailbox read")
            if dg.wkc == 1:
                mbx = Mailbox.decode(dg.data)
                if not self._take_emergency(position, mbx):
                    return mbx
                continue
            if not wait or self.clock.now() >= deadline:
                return None
            await self.clock.sleep(self.poll_interval_s)

    def _take_emergency(self, position: int, mbx: Mailbox) -> bool:
        if mbx.type != MailboxType.COE or len(mbx.data) < 2 + 8:
            return False
        service, _, payload = split_coe(mbx.data)
        if service != CoeService.EMERGENCY:
            return False
        code, register = struct.unpack_from("<HB", payload)
        self.events.append(CoeEmergency(position, code, register, bytes(payload[3:8])))
        return True

    async def poll_mailbox(self, position: int) -> None:
        """Empty SM1 of whatever is waiting (emergencies become events)."""
        while await self.mailbox_read(position, wait=False) is not None:
            pass

    async def mailbox_exchange(self, position: int, request: Mailbox) -> Mailbox | None:
        """Write ``request`` to SM0, then poll SM1 for the answer; None on timeout."""
        if not await self.mailbox_write(position, request):
            return None
        return await self.mailbox_read(position)

    def next_mailbox_counter(self, position: int) -> int:
        """The mailbox counter (1..7) of the next request to the slave at ``position`` (ETG.1000.4)."""
        return self._next_counter(position)

    async def coe_sdo_request(self, position: int, payload: bytes) -> bytes | None:
        """One CiA 301 SDO frame (8 bytes) as a CoE SDO request; the 8 bytes of the answer (an SDO
        response), or None if the slave gave none within the mailbox timeout."""
        answer = await self.mailbox_exchange(
            position, sdo_request(payload, counter=self._next_counter(position)))
        if answer is None or answer.type != MailboxType.COE:
            return None
        service, _, data = split_coe(answer.data)
        if service == CoeService.SDO_REQUEST and data[:1] == b"\x80":
            return bytes(data[:8])  # an abort comes as an SDO request (ETG.1000.6 5.6.2.7)
        return bytes(data[:8]) if service == CoeService.SDO_RESPONSE else None

    async def _sdo_run(self, position: int, start: Callable[[SdoClient, int], list[can.Message]]) -> bytes:
        s = self._slave(position)
        client = self._sdo[position]
        frames = start(client, self.clock.now_ns())
        while True:
            for ev in client.drain_events():
                if isinstance(ev, SdoTransferDone):
                    return ev.data
                if isinstance(ev, SdoTransferAborted):
                    raise SdoClientError(ev.code, ev.node_id, ev.index, ev.subindex)
            if not frames:
                if not client.busy:
                    raise EthercatError(f"slave {position} (station 0x{s.station:04X}): SDO ended without result")
                frames = client.abort(SdoAbortCode.SDO_PROTOCOL_TIMED_OUT, self.clock.now_ns())
            msg = frames.pop(0)
            counter = self._next_counter(position)
            answer = await self.mailbox_exchange(position, sdo_request(bytes(msg.data), counter=counter))
            if not client.busy:
                continue  # that was our abort: the event is waiting
            if answer is None:
                frames = client.abort(SdoAbortCode.SDO_PROTOCOL_TIMED_OUT, self.clock.now_ns())
                continue
            if answer.type != MailboxType.COE:
                frames = client.abort(SdoAbortCode.GENERAL_ERROR, self.clock.now_ns())
                continue
            _, _, payload = split_coe(answer.data)
            reply = can.Message(arbitration_id=client.cob_id_rx, data=payload[:8], is_extended_id=False)
            frames = client.on_frame(reply, self.clock.now_ns())

    async def sdo_upload(self, position: int, index: int, subindex: int, *,
                         complete_access: bool = False) -> bytes:
        """CoE SDO upload (ETG.1000.6 5.6.2): expedited, normal (the data in the initiate response,
        as far as the mailbox holds it) or segmented (the rest in mailbox-sized segments); with
        ``complete_access`` the whole object. Raises SdoClientError with the abort code.

        Written here rather than through the CAN :class:`SdoClient`: a CoE upload response carries
        more than the 8 bytes of a CAN SDO frame."""
        node = self._slave(position).node_id

        def fail(code: int) -> SdoClientError:
            return SdoClientError(code, node, index, subindex)

        async def ask(payload: bytes) -> bytes:
            answer = await self.mailbox_exchange(position, sdo_request(payload, counter=self._next_counter(position)))
            if answer is None or answer.type != MailboxType.COE:
                # best effort: tell the slave the transfer is over, then give up
                await self.mailbox_write(position, sdo_request(
                    struct.pack("<BHBI", 0x80, index, subindex, SdoAbortCode.SDO_PROTOCOL_TIMED_OUT),
                    counter=self._next_counter(position)))
                raise fail(SdoAbortCode.SDO_PROTOCOL_TIMED_OUT)
            service, _, data = split_coe(answer.data)
            if len(data) < 8 or service not in (CoeService.SDO_RESPONSE, CoeService.SDO_REQUEST):
                raise fail(SdoAbortCode.GENERAL_ERROR)
            if data[0] == 0x80:  # an abort comes as an SDO request (ETG.1000.6 5.6.2.7)
                raise fail(struct.unpack_from("<I", data, 4)[0])
            if service != CoeService.SDO_RESPONSE:
                raise fail(SdoAbortCode.GENERAL_ERROR)
            return bytes(data)

        head = await ask(struct.pack("<BHB", 0x40 | (0x10 if complete_access else 0), index, subindex) + bytes(4))
        cmd = head[0]
        if cmd >> 5 != 2:
            raise fail(SdoAbortCode.COMMAND_SPECIFIER_INVALID)
        if cmd & 0x02:  # expedited
            n = 4 - ((cmd >> 2) & 0x03) if cmd & 0x01 else 4
            return head[4:4 + n]
        size = struct.unpack_from("<I", head, 4)[0]
        data = bytearray(head[8:8 + size])
        toggle = 0
        while len(data) < size:
            seg = await ask(struct.pack("<BHB", 0x60 | toggle << 4, index, subindex) + bytes(4))
            if seg[0] >> 5 != 0 or (seg[0] >> 4) & 0x01 != toggle:
                raise fail(SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED if seg[0] >> 5 == 0
                           else SdoAbortCode.COMMAND_SPECIFIER_INVALID)
            data += seg[1:8 - ((seg[0] >> 1) & 0x07)] if len(seg) == 8 else seg[1:]
            if seg[0] & 0x01:
                break
            toggle ^= 1
        if len(data) < size:
            raise fail(SdoAbortCode.LENGTH_MISMATCH)
        return bytes(data[:size])

    async def sdo_download(self, position: int, index: int, subindex: int, data: bytes, *,
                           force_segmented: bool = False) -> None:
        await self._sdo_run(position, lambda c, now: c.download(index, subindex, data, now,
                                                                 force_segmented=force_segmented))

    async def _upload_uint(self, position: int, index: int, sub: int) -> int:
        return int.from_bytes(await self.sdo_upload(position, index, sub), "little")

    # --- process data -------------------------------------------------------------------
    async def _pdo_layout(self, position: int, assign: int, mapping_base: int,
                          reassign: PdoReassign | None = None) -> list[PdoLayout]:
        """The PDOs of one direction: those assigned in ``assign`` (0x1C12/0x1C13); without that
        object, every non-empty mapping record of a valid PDO (what the slave compiles too).
        ``reassign`` may change the assignment read: what it returns, if different, is written
        (sub 0 = 0, the entries, sub 0 = n: ETG.1000.6 5.6.7.4, in PRE-OP) and laid out."""
        comm_base = mapping_base - 0x200

        async def cob_id(index: int) -> int | None:
            try:
                return await self._upload_uint(position, comm_base + index - mapping_base, 1)
            except SdoClientError:
                return None

        try:
            n = await self._upload_uint(position, assign, 0)
            indices = [await self._upload_uint(position, assign, k) for k in range(1, n + 1)]
            wanted = indices if reassign is None else reassign(position, assign, indices)
            if wanted != indices:
                await self.sdo_download(position, assign, 0, b"\x00")
                for k, index in enumerate(wanted, start=1):
                    await self.sdo_download(position, assign, k, index.to_bytes(2, "little"))
                await self.sdo_download(position, assign, 0, bytes((len(wanted),)))
                indices = wanted
        except SdoClientError as err:
            if err.code != SdoAbortCode.OBJECT_DOES_NOT_EXIST:
                raise
            indices = []
            for k in range(512):
                try:
                    if not await self._upload_uint(position, mapping_base + k, 0):
                        continue
                except SdoClientError:
                    break
                cob = await cob_id(mapping_base + k)
                if cob is None or not cob & 0x80000000:
                    indices.append(mapping_base + k)
        out: list[PdoLayout] = []
        offset = 0
        for index in indices:
            n = await self._upload_uint(position, index, 0)
            bits = 0
            for k in range(1, n + 1):
                bits += split_entry(await self._upload_uint(position, index, k))[2]
            if bits % 8:
                raise EthercatError(f"slave {position}: PDO 0x{index:04X} is {bits} bits, not whole bytes")
            cob = await cob_id(index)
            out.append(PdoLayout(index, None if cob is None else cob & 0x7FF, offset, bits // 8))
            offset += bits // 8
        return out

    async def configure_process_data(self, reassign: PdoReassign | None = None) -> None:
        """Read each slave's PDO assignment and mapping over CoE; set up SM2/SM3 and the FMMUs.
        ``reassign(position, 0x1C12 or 0x1C13, assigned)`` may change an assignment first."""
        for s in self.slaves:
            s.rx_pdos = await self._pdo_layout(s.position, RXPDO_ASSIGN, RPDO_MAPPING, reassign)
            s.tx_pdos = await self._pdo_layout(s.position, TXPDO_ASSIGN, TPDO_MAPPING, reassign)
            s.output_bytes = sum(p.length for p in s.rx_pdos)
            s.input_bytes = sum(p.length for p in s.tx_pdos)
        total_out = 0
        for s in self.slaves:
            s.output_offset = total_out
            total_out += s.output_bytes
        total_in = 0
        for s in self.slaves:
            s.input_offset = total_out + total_in
            total_in += s.input_bytes
        self.outputs = bytearray(total_out)
        self.inputs = bytearray(total_in)
        self.expected_wkc = sum((2 if s.output_bytes else 0) + (1 if s.input_bytes else 0) for s in self.slaves)
        dgs = []
        for s in self.slaves:
            out_phys = PROCESS_DATA_START
            in_phys = PROCESS_DATA_START + (s.output_bytes + 7) // 8 * 8
            dgs.append(Datagram.physical(Command.FPWR, s.station, Reg.SM + SM_BYTES * SM_OUTPUTS,
                                         self._sm(out_phys, s.output_bytes, SM_CONTROL_OUTPUTS)))
            dgs.append(Datagram.physical(Command.FPWR, s.station, Reg.SM + SM_BYTES * SM_INPUTS,
                                         self._sm(in_phys, s.input_bytes, SM_CONTROL_INPUTS)))
            fmmu0 = struct.pack("<IHBBHBBB3x", LOGICAL_BASE + s.output_offset, s.output_bytes, 0, 7, out_phys, 0,
                                FMMU_TYPE_WRITE, 1 if s.output_bytes else 0)
            fmmu1 = struct.pack("<IHBBHBBB3x", LOGICAL_BASE + s.input_offset, s.input_bytes, 0, 7, in_phys, 0,
                                FMMU_TYPE_READ, 1 if s.input_bytes else 0)
            dgs.append(Datagram.physical(Command.FPWR, s.station, Reg.FMMU, fmmu0 + fmmu1))
            assert len(fmmu0) == FMMU_BYTES
        back = await self._exchange_checked(dgs, "process-data SyncManagers and FMMUs")
        for dg in back:
            if dg.wkc != 1:
                raise EthercatError(f"station 0x{dg.adp:04X}: FPWR 0x{dg.ado:04X} working counter {dg.wkc}")

    def output_image(self, position: int) -> memoryview:
        s = self._slave(position)
        return memoryview(self.outputs)[s.output_offset:s.output_offset + s.output_bytes]

    def input_image(self, position: int) -> memoryview:
        s = self._slave(position)
        start = s.input_offset - len(self.outputs)
        return memoryview(self.inputs)[start:start + s.input_bytes]

    # --- distributed clocks ---------------------------------------------------------------
    async def configure_dc(self, *, drift_frames: int = 200) -> list[int]:
        """Measure propagation delays, set offsets and delays, run static drift compensation.

        The system time is aligned to the master's clock (ns) at the measurement
        frame, to within the cable to the first slave. Returns the delays (ns).
        """
        feats = await self._exchange_checked(
            [Datagram.physical(Command.FPRD, s.station, Reg.FEATURES, 2) for s in self.slaves], "DC features")
        for s, dg in zip(self.slaves, feats, strict=True):
            s.dc = dg.wkc == 1 and bool(int.from_bytes(dg.data, "little") & 0x0004)
        dcs = [s for s in self.slaves if s.dc]
        if not dcs:
            raise EthercatError("no slave supports distributed clocks (0x0008 bit 2)")
        t_latch = self.clock.now_ns()
        (latch,) = await self._exchange_checked(
            [Datagram.physical(Command.BWR, 0, Reg.DC_RECEIVE_TIME_PORT0, 4)], "DC latch")
        reads = []
        for s in dcs:
            reads += [Datagram.physical(Command.FPRD, s.station, Reg.DC_RECEIVE_TIME_PORT0, 8),
                      Datagram.physical(Command.FPRD, s.station, Reg.DC_RECEIVE_TIME_ECAT, 8),
                      Datagram.physical(Command.FPRD, s.station, Reg.DL_STATUS, 2)]
        back = await self._exchange_checked(reads, "DC receive times")
        port0, port1, ecat = [], [], []
        for k in range(len(dcs)):
            p0, p1 = struct.unpack("<II", back[3 * k].data)
            (t_ecat,) = struct.unpack("<Q", back[3 * k + 1].data)
            (dl,) = struct.unpack("<H", back[3 * k + 2].data)
            port0.append(p0)
            # the loop time is taken modulo 2^32, as the 32-bit receive time registers wrap
            port1.append(None if dl & 0x0400 else p0 + ((p1 - p0) & 0xFFFFFFFF))
            ecat.append(t_ecat)
        delays = propagation_delays(port0, port1)
        offsets = system_time_offsets(ecat, delays)
        ref_offset = t_latch - (ecat[0] - offsets[0])  # system time of the reference = master clock
        writes = []
        for s, d, o in zip(dcs, delays, offsets, strict=True):
            s.delay_ns, s.offset_ns = d, o + ref_offset
            writes += [Datagram.physical(Command.FPWR, s.station, Reg.DC_SYSTEM_TIME_OFFSET,
                                         struct.pack("<q", s.offset_ns)),
                       Datagram.physical(Command.FPWR, s.station, Reg.DC_SYSTEM_TIME_DELAY, struct.pack("<I", d))]
        await self._exchange_checked(writes, "DC offsets and delays")
        self.dc_reference = dcs[0].position
        for _ in range(drift_frames):
            await self._exchange_checked([self._drift_datagram()], "DC drift compensation")
        return delays

    def _drift_datagram(self) -> Datagram:
        assert self.dc_reference is not None
        ref = self.slaves[self.dc_reference]
        return Datagram.physical(Command.FRMW, ref.station, Reg.DC_SYSTEM_TIME, 8)

    async def read_system_time_differences(self) -> list[int]:
        """0x092C of every DC slave, as signed ns (our copy minus the received time)."""
        dcs = [s for s in self.slaves if s.dc]
        back = await self._exchange_checked(
            [Datagram.physical(Command.FPRD, s.station, Reg.DC_SYSTEM_TIME_DIFFERENCE, 4) for s in dcs],
            "DC differences")
        out = []
        for dg in back:
            (v,) = struct.unpack("<I", dg.data)
            out.append(-(v & 0x7FFFFFFF) if v & 0x80000000 else v)
        return out

    async def configure_sync0(self, cycle_s: float, *, shift_s: float | None = None,
                              lead_s: float = 0.002, start_ns: int | None = None) -> int:
        """Start SYNC0 in every DC slave at a common system time; returns that start time (ns).

        ``shift_s`` (default: half a cycle) puts SYNC0 after the frame, so the
        outputs of the frame take effect at SYNC0 and the inputs packed there are
        read by the next frame. ``start_ns`` gives the start (system time) instead,
        e.g. to put SYNC0 on the grid of an application's own cycle.
        """
        cycle_ns = s_to_ns(cycle_s)
        shift_ns = cycle_ns // 2 if shift_s is None else s_to_ns(shift_s)
        now = self.clock.now_ns()
        start = (((now + s_to_ns(lead_s)) // cycle_ns + 1) * cycle_ns + shift_ns) if start_ns is None else start_ns
        dgs = []
        for s in self.slaves:
            if not s.dc:
                continue
            dgs += [Datagram.physical(Command.FPWR, s.station, Reg.DC_ACTIVATION, b"\x00"),
                    Datagram.physical(Command.FPWR, s.station, Reg.DC_SYNC0_CYCLE_TIME, struct.pack("<I", cycle_ns)),
                    Datagram.physical(Command.FPWR, s.station, Reg.DC_SYNC0_START_TIME, struct.pack("<Q", start)),
                    Datagram.physical(Command.FPWR, s.station, Reg.DC_ACTIVATION,
                                      bytes([DC_ACTIVATE_CYCLIC | DC_ACTIVATE_SYNC0]))]
        await self._exchange_checked(dgs, "SYNC0 configuration")
        return start

    # --- the whole start-up -------------------------------------------------------------------
    async def bring_up(self, *, dc_cycle_s: float | None = None) -> None:
        """Scan, address, mailboxes, PRE-OP, process data, SAFE-OP, (DC + SYNC0), OP."""
        n = await self.scan()
        if n == 0:
            raise EthercatError("no slave answered the scan (BRD 0x0000 working counter 0)")
        await self.assign_station_addresses(n)
        await self.configure_mailboxes()
        await self.request_state(AlState.PRE_OP)
        await self.configure_process_data()
        if dc_cycle_s is not None:
            await self.configure_dc()
            await self.configure_sync0(dc_cycle_s)
        await self.request_state(AlState.SAFE_OP)
        await self.request_state(AlState.OP)

    # --- cyclic exchange -----------------------------------------------------------------------
    def _cyclic_datagrams(self) -> list[Datagram]:
        dgs = [Datagram.logical(Command.LRW, LOGICAL_BASE, bytes(self.outputs) + bytes(len(self.inputs)))]
        if self.dc_reference is not None:
            dgs.append(self._drift_datagram())
        return dgs

    async def cycle(self) -> bool:
        """One process-data exchange; False (and a fault event) if the working counter was wrong."""
        k = self.cycles_done
        self.cycles_done += 1
        frame = await self.exchange(*self._cyclic_datagrams())
        now_s = self.clock.now()
        if frame is None:
            self.events.append(FrameLost(k, now_s))
            return False
        lrw = frame.datagrams[0]
        ok = True
        if lrw.wkc != self.expected_wkc:
            self.events.append(WorkingCounterFault(k, now_s, Command.LRW, self.expected_wkc, lrw.wkc))
            ok = False
        else:
            self.inputs[:] = lrw.data[len(self.outputs):]
        if self.dc_reference is not None:
            n_dc = sum(1 for s in self.slaves if s.dc)
            drift = frame.datagrams[1]
            if drift.wkc != n_dc:
                self.events.append(WorkingCounterFault(k, now_s, Command.FRMW, n_dc, drift.wkc))
                ok = False
        return ok

    async def run_cyclic(self, period_s: float, cycles: int,
                         on_cycle: Callable[[int], None] | None = None) -> int:
        """``cycles`` exchanges at ``period_s`` on the clock; ``on_cycle(k)`` fills outputs before each.
        Returns the number of good cycles."""
        start_ns = (self.clock.now_ns() // s_to_ns(period_s) + 1) * s_to_ns(period_s)
        good = 0
        for k in range(cycles):
            await self.clock.sleep_until_ns(start_ns + k * s_to_ns(period_s))
            if on_cycle is not None:
                on_cycle(k)
            good += await self.cycle()
        return good


def wkc_faults(events: Sequence[Event]) -> list[WorkingCounterFault]:
    return [e for e in events if isinstance(e, WorkingCounterFault)]
