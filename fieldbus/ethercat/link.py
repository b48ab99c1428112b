"""CANopen over EtherCAT for the master: a :class:`FrameTransport` on the EtherCAT-like line.

The master (:class:`master.machine.MachineController`) speaks CiA 301 frames only. This link
carries that application layer over an :class:`EthercatMaster`, so the machine runs unchanged
on either bus (ETG.1000.6, 5.6: CoE is the CiA 301 application layer on EtherCAT):

========================  =================================================================
the master sends          on the line
========================  =================================================================
NMT reset (0x81/0x82)     scan, station addresses, mailboxes, INIT -> PRE-OP; a boot-up
                          (0x700 + n, 0x00) for each slave that reached PRE-OP
SDO request 0x600 + n     a CoE SDO request mailbox (the same 8 bytes); the CoE SDO
                          response comes back as 0x580 + n (an upload is fetched whole over
                          CoE and handed back in CiA 301's own frames)
NMT start                 the PDO assignment (0x1C12/0x1C13) from the PDOs the master made
                          valid or invalid in PRE-OP (their COB-IDs' bit 31), the process
                          image from it, DC and SYNC0 on the master's SYNC grid, SAFE-OP, OP
NMT stop / pre-op         SAFE-OP (outputs off: the "stopped" of EtherCAT) / PRE-OP
SYNC 0x080                one frame: LRD of the inputs (-> the TPDOs, 0x180 + n ...), the
                          DC drift datagram (FRMW 0x0910) and a BRD of the SM1 status
                          (0x080D: a mailbox is full; its working counter: who answered)
RPDOs 0x200 + n ...       into the output image; after the burst one LWR of the outputs
========================  =================================================================

Timing. The slaves run DC SYNC0 on the master's SYNC grid, ``sync0_lead_s`` before each
SYNC: there a drive samples its actual values and takes over the outputs written by the last
LWR. The LRD sent at SYNC k therefore reads what was sampled at SYNC k, and reaches the
master well before its step at ``t_k + phase * cycle``; the outputs sent at that step take
effect at SYNC k+1. That is the CAN timing (a synchronous RPDO is taken over at the next SYNC),
so the master's following-error accounting (``FOLLOWING_ERROR_DELAY_CYCLES = 1``) holds as it
is. When the master's cycle restarts on another grid, the link moves SYNC0 to it.

Liveness. EtherCAT has no heartbeat: the working counter tells who took part. The link
synthesizes each slave's heartbeat (0x700 + n, at the period the master wrote to 0x1017,
state from the AL state: OP = operational, SAFE-OP = stopped, PRE-OP = pre-operational) while
that slave's part of the cyclic working counter is right. A wrong working counter is a
:class:`WorkingCounterFault` event; the link finds the culprit (on a line, the slaves past the
count of the BRD's answers; else by the AL status 0x0130 of each) and stops its heartbeat, so the master's own heartbeat
consumer reacts as it would to an unplugged CAN node. The other direction is the slaves' SM2
watchdog (:attr:`supervises_master`), not a heartbeat. A culprit that is still on the line
is brought back to OP (error acknowledged, as SOEM's ``ecatcheck`` does) ``recover_after_s``
after it failed, well after the master has seen its heartbeat stop; the machine stays in
FAULT until it is reset.

EMCY. A CoE emergency read from a slave's mailbox (the mailboxes are read when the cyclic
frame shows an SM1 full) reaches the master as 0x80 + n.

CoE carries no SDO block transfer; the master's expedited and segmented transfers pass as
they are, one mailbox exchange per frame.
"""

from __future__ import annotations

import asyncio
import logging
import struct
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any

import can

from fieldbus.cia301.abort import SdoAbortCode
from fieldbus.cia301.nmt import NmtCommand, NmtState
from fieldbus.cia301.pdo import RPDO_MAPPING, TPDO_MAPPING
from fieldbus.cia301.sdo_client import SdoClientError
from fieldbus.cia301.service import Event, frame
from fieldbus.clock import Timer, s_to_ns
from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame
from fieldbus.ethercat.master import (
    LOGICAL_BASE,
    CoeEmergency,
    EthercatError,
    EthercatMaster,
    FrameLost,
    PdoLayout,
    SlaveConfig,
    WorkingCounterFault,
)
from fieldbus.ethercat.slave import (
    RXPDO_ASSIGN,
    SM_BYTES,
    SM_MAILBOX_IN,
    SM_STATUS_MAILBOX_FULL,
    Reg,
)
from fieldbus.transport import FrameCallback

log = logging.getLogger("servonet.ethercat")

#: SyncManager 1's status byte: bit 3 "mailbox full" (ETG.1000.4, SyncManager status).
SM1_STATUS = Reg.SM + SM_BYTES * SM_MAILBOX_IN + 5
#: The NMT state a heartbeat reports for each AL state (ETG.1000.6 and CiA 301 side by side).
HEARTBEAT_STATE = {AlState.PRE_OP: NmtState.PRE_OPERATIONAL, AlState.SAFE_OP: NmtState.STOPPED,
                   AlState.OP: NmtState.OPERATIONAL}
_RPDO_BASE, _TPDO_BASE = 0x200, 0x180


@dataclass(frozen=True)
class SlaveLost(Event):
    """A slave's part of the cyclic exchange went wrong: its heartbeat to the master stops."""

    position: int
    node_id: int
    t_s: float
    reason: str


@dataclass(frozen=True)
class SlaveRecovered(Event):
    """A lost slave takes part in the cyclic exchange again: its heartbeat resumes."""

    position: int
    node_id: int
    t_s: float


@dataclass(frozen=True)
class LinkError(Event):
    """A step of the link's own work failed on the line (a lost frame, a refused state)."""

    t_s: float
    what: str


@dataclass
class _Mailbox:
    requests: deque[bytes] = field(default_factory=deque)
    poll: bool = False
    task: asyncio.Task[None] | None = None
    #: An upload the link fetched whole over CoE and now hands to the master's CAN SDO client in
    #: 7-byte segments: (index, sub-index, data, bytes already given, next toggle).
    upload: tuple[int, int, bytes, int, int] | None = None


@dataclass
class _Node:
    """What the link keeps per slave."""

    config: SlaveConfig
    state: AlState = AlState.INIT
    healthy: bool = True
    lost_at_ns: int | None = None
    heartbeat_ms: int = 0
    heartbeat_due_ns: int | None = None
    mailbox: _Mailbox = field(default_factory=_Mailbox)
    last_sdo: bytes = b""
    #: mapping record (0x1600.., 0x1A00..) -> whether the master made its PDO valid (True) or
    #: invalid (False) through its COB-ID (sub 1 of 0x1400.., 0x1800..), since the last start
    pdo_valid: dict[int, bool] = field(default_factory=dict)

    @property
    def node_id(self) -> int:
        return self.config.node_id


class EthercatLink:
    """The master's CiA 301 frames over ``master``'s line (see the module docstring)."""

    #: The slaves' SM2 watchdog supervises the master on this bus: a drive must not be configured
    #: to consume a master heartbeat it can never hear (read by ``MachineController``).
    supervises_master = True

    def __init__(self, master: EthercatMaster, cycle_s: float, *, sync0_lead_s: float = 20e-6,
                 recover_after_s: float = 0.5, dc: bool = True, drift_frames: int = 200) -> None:
        self.master = master
        self.bus: EthercatBus = master.bus
        self.clock = master.clock
        self.cycle_ns = s_to_ns(cycle_s)
        self.sync0_lead_ns = s_to_ns(sync0_lead_s)
        self.recover_after_ns = s_to_ns(recover_after_s)
        self.dc = dc
        self.drift_frames = drift_frames
        self.events: list[Event] = []
        self.cycles = 0
        self._receivers: list[FrameCallback] = []
        self._nodes: list[_Node] = []
        self._by_node_id: dict[int, _Node] = {}
        self._rx_by_cob: dict[int, tuple[int, int]] = {}  # COB-ID -> (offset in the outputs, length)
        self._tx: list[tuple[_Node, int, int, int]] = []  # (node, COB-ID, offset in the inputs, length)
        self._cyclic = False
        self._image_ready = False
        self._sync0_start_ns: int | None = None
        self._last_sync_ns: int | None = None
        self._sync_waiters: list[asyncio.Future[None]] = []
        self._outputs_pending = False
        self._jobs: deque[Callable[[], Coroutine[Any, Any, None]]] = deque()
        self._job_task: asyncio.Task[None] | None = None
        self._in_job = False
        self._tasks: set[asyncio.Task[None]] = set()
        self._checking = False
        self._inputs_out = False  # the cyclic frames in flight (a frame still out a cycle later is lost)
        self._outputs_out = False
        #: the cyclic LRD + FRMW + BRD frame and what it was built for (outputs, inputs, DC reference)
        self._inputs_frame: tuple[tuple[int, int, int | None], EthercatFrame] | None = None
        self._outputs_frame: EthercatFrame | None = None
        self._heartbeat_timer: Timer | None = None
        self._recover_timer: Timer | None = None

    # --- FrameTransport ---------------------------------------------------------------
    def add_receiver(self, callback: FrameCallback) -> None:
        self._receivers.append(callback)

    def send(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        cob = msg.arbitration_id
        data = bytes(msg.data)
        if cob == 0x000:
            if len(data) >= 2:
                self._nmt(data[0], data[1])
        elif cob == 0x080:
            self._on_sync()
        elif 0x601 <= cob <= 0x67F:
            self._sdo_request(cob - 0x600, data)
        elif cob in self._rx_by_cob:
            self._rpdo(cob, data)
        # anything else (the master's own heartbeat, a TIME stamp) has no receiver on this line

    def _deliver(self, msg: can.Message) -> None:
        for cb in self._receivers:
            cb(msg)

    # --- views ------------------------------------------------------------------------
    @property
    def operational(self) -> bool:
        """The cyclic exchange runs (every slave was asked for OP and the image is set up)."""
        return self._cyclic

    @property
    def last_sync_ns(self) -> int | None:
        """When the master last sent SYNC (clock ns): the grid SYNC0 follows."""
        return self._last_sync_ns

    def state_of(self, node_id: int) -> AlState | None:
        node = self._by_node_id.get(node_id)
        return None if node is None else node.state

    def drain_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out

    # --- jobs: the link's own sequences, one at a time, on the running loop --------------
    def _spawn(self, coro_fn: Callable[[], Coroutine[Any, Any, None]]) -> None:
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return  # no loop (a test stepping the clock by hand): nothing can run
        task = loop.create_task(self._guard(coro_fn))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _guard(self, coro_fn: Callable[[], Coroutine[Any, Any, None]]) -> None:
        # Bus-caused failures are events, never exceptions escaping into the master's loop.
        try:
            await coro_fn()
        except EthercatError as err:
            self._error(str(err))

    def _error(self, what: str) -> None:
        log.warning("EtherCAT: %s", what)
        self.events.append(LinkError(self.clock.now(), what))

    def _job(self, coro_fn: Callable[[], Coroutine[Any, Any, None]]) -> None:
        """Queue a state sequence; they run in the order the NMT commands came."""
        self._jobs.append(coro_fn)
        if self._job_task is None or self._job_task.done():
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                return
            self._job_task = loop.create_task(self._run_jobs())

    async def _run_jobs(self) -> None:
        try:
            while self._jobs:
                self._in_job = True
                await self._guard(self._jobs.popleft())
        finally:
            self._in_job = False
            self._kick_mailboxes()  # SDO requests that came meanwhile

    async def settle(self, timeout_s: float = 1.0) -> None:
        """Wait until the link's own sequences and mailbox exchanges are done (before a simulated
        session ends, so none is left pending on a closed event loop)."""
        deadline = self.clock.now() + timeout_s
        while self.clock.now() < deadline:
            busy = [t for t in (*self._tasks, self._job_task) if t is not None and not t.done()]
            if not busy:
                return
            await asyncio.wait(busy, timeout=max(0.0, deadline - self.clock.now()))
        for t in (*self._tasks, self._job_task):
            if t is not None and not t.done():
                t.cancel()

    def _configuring(self) -> bool:
        return self._in_job

    # --- NMT ---------------------------------------------------------------------------
    def _targets(self, node_id: int) -> list[_Node] | None:
        if node_id == 0:
            return list(self._nodes)
        node = self._by_node_id.get(node_id)
        return None if node is None else [node]

    def _nmt(self, command: int, node_id: int) -> None:
        if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._job(lambda: self._reset(node_id))
            return
        targets = self._targets(node_id)
        if not targets:
            return  # no such node on the line: nobody acts, as on CAN
        positions = [n.config.position for n in targets]
        if command == NmtCommand.START:
            self._job(lambda: self._start(positions))
        elif command in (NmtCommand.STOP, NmtCommand.ENTER_PRE_OPERATIONAL):
            state = AlState.SAFE_OP if command == NmtCommand.STOP else AlState.PRE_OP
            for node in targets:
                if node.state > state:
                    node.state = state  # from now on: their outputs (and inputs) are not expected
            self._job(lambda: self._lower(positions, state))

    async def _reset(self, node_id: int) -> None:
        m = self.master
        targets = self._targets(node_id) if node_id != 0 and self._nodes else None
        if node_id != 0 and self._nodes and not targets:
            return  # no such node on the line
        if targets is None:
            self._cyclic = False
            self._image_ready = False
            self._sync0_start_ns = None
            if m.slaves:
                await m.request_state(AlState.INIT, raise_on_error=False)
            n = await m.scan()
            if n == 0:
                self._error("NMT reset: no slave answered the scan (BRD 0x0000 working counter 0)")
                self._nodes, self._by_node_id = [], {}
                return
            await m.assign_station_addresses(n)
            self._nodes = [_Node(s) for s in m.slaves]
            self._by_node_id = {n.node_id: n for n in self._nodes}
            await m.configure_mailboxes()
            positions = None
        else:
            positions = [n.config.position for n in targets]
            for node in targets:
                node.heartbeat_ms, node.heartbeat_due_ns = 0, None
                node.pdo_valid.clear()  # (its dictionary is back at its defaults)
            self._image_ready = False  # a reset node forgets its process data; START sets it up again
            await m.request_state(AlState.INIT, positions, raise_on_error=False)
        statuses = await m.request_state(AlState.PRE_OP, positions, raise_on_error=False)
        for st in statuses:
            node = self._nodes[st.position]
            node.state = _al_state(st.state)
            node.healthy, node.lost_at_ns = True, None
            if node.state is AlState.PRE_OP:
                self._deliver(frame(0x700 + node.node_id, b"\x00"))  # boot-up (CiA 301, 7.2.8.3.2.3)
            else:
                self._error(f"slave {st.position} (node {node.node_id}) did not reach PRE-OP: AL status "
                            f"0x{st.state:02X}, code 0x{st.code:04X}")

    async def _start(self, positions: list[int]) -> None:
        m = self.master
        if not self._image_ready:
            await self._wait_mailboxes_idle()
            await m.configure_process_data(self._reassign)
            for node in self._nodes:
                node.pdo_valid.clear()
            self._build_image()
            if self.dc:
                await m.configure_dc(drift_frames=self.drift_frames)
                start = await self._sync0_start()
                await m.configure_sync0(self.cycle_ns / 1e9, start_ns=start)
                self._sync0_start_ns = start
            self._image_ready = True
        for state in (AlState.SAFE_OP, AlState.OP):
            statuses = await m.request_state(state, positions, raise_on_error=False)
            for st in statuses:
                self._nodes[st.position].state = _al_state(st.state)
        refused = [self._nodes[p] for p in positions if self._nodes[p].state is not AlState.OP]
        for node in refused:
            self._error(f"slave {node.config.position} (node {node.node_id}) did not reach OP")
        self._cyclic = True

    async def _lower(self, positions: list[int], state: AlState) -> None:
        statuses = await self.master.request_state(state, positions, raise_on_error=False)
        for st in statuses:
            self._nodes[st.position].state = _al_state(st.state)
        if state is AlState.PRE_OP:
            self._image_ready = False  # the master may re-map in PRE-OP
        if not any(n.state is AlState.OP or n.state is AlState.SAFE_OP for n in self._nodes):
            self._cyclic = False

    def _build_image(self) -> None:
        """Where each PDO's bytes lie in the master's image, by the COB-ID it has on CAN."""
        self._rx_by_cob.clear()
        self._tx.clear()
        n_out = len(self.master.outputs)
        for node in self._nodes:
            s = node.config
            for k, p in enumerate(s.rx_pdos):
                self._rx_by_cob[_cob(p, _RPDO_BASE, k, node.node_id)] = (s.output_offset + p.offset, p.length)
            for k, p in enumerate(s.tx_pdos):
                self._tx.append((node, _cob(p, _TPDO_BASE, k, node.node_id), s.input_offset - n_out + p.offset,
                                 p.length))

    def _reassign(self, position: int, assign: int, assigned: list[int]) -> list[int]:
        """The PDOs the master made valid in PRE-OP assigned, those it made invalid not
        (:meth:`EthercatMaster.configure_process_data` writes the assignment if it changes).

        On CAN a PDO is exchanged while its COB-ID's bit 31 is clear (CiA 301 7.5.2.35/7.5.2.37);
        on EtherCAT the COB-IDs mean nothing and a PDO is exchanged while it is assigned to its
        SyncManager (ETG.1000.6 5.6.7.4). The master configures by the CiA 301 procedure, so its
        valid bit is carried over here, in PDO order (their CAN numbers' order, as the image is
        then laid out). A PDO the master did not touch keeps its assignment: the slave's default
        (``assign_valid_pdos``: the PDOs valid on CAN)."""
        node = self._nodes[position]
        base = RPDO_MAPPING if assign == RXPDO_ASSIGN else TPDO_MAPPING
        changed = {i: v for i, v in node.pdo_valid.items() if base <= i < base + 0x200}
        if not changed:
            return assigned
        return sorted({i for i in assigned if changed.get(i, True)} | {i for i, v in changed.items() if v})

    async def _sync0_start(self) -> int:
        """A SYNC0 start time (system time = the master's clock, ns) on the master's SYNC grid."""
        if self._last_sync_ns is None:
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._sync_waiters.append(fut)
            try:
                await asyncio.wait_for(fut, 10 * self.cycle_ns / 1e9)
            except TimeoutError:
                pass
        grid = self.clock.now_ns() if self._last_sync_ns is None else self._last_sync_ns
        return self._next_on_grid(grid)

    def _next_on_grid(self, grid_ns: int) -> int:
        # a few cycles ahead, so the SYNC0 configuration is in every slave before its first pulse
        now = self.clock.now_ns()
        k = max(1, (now - grid_ns) // self.cycle_ns + 3)
        return grid_ns + k * self.cycle_ns - self.sync0_lead_ns

    async def _wait_mailboxes_idle(self) -> None:
        while any(n.mailbox.task is not None and not n.mailbox.task.done() for n in self._nodes):
            await self.clock.sleep(self.master.poll_interval_s)

    # --- SDO over CoE --------------------------------------------------------------------
    def _sdo_request(self, node_id: int, data: bytes) -> None:
        node = self._by_node_id.get(node_id)
        if node is None or node.state is AlState.INIT:
            return  # nobody answers: the master's SDO client times out, as on CAN
        node.mailbox.requests.append(data.ljust(8, b"\x00"))
        self._kick(node)

    def _kick_mailboxes(self) -> None:
        for node in self._nodes:
            if node.mailbox.requests or node.mailbox.poll:
                self._kick(node)

    def _kick(self, node: _Node) -> None:
        mb = node.mailbox
        if self._configuring() or (mb.task is not None and not mb.task.done()):
            return  # the running sequence or exchange takes it on
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return
        mb.task = loop.create_task(self._guard(lambda: self._mailbox_worker(node)))
        self._tasks.add(mb.task)
        mb.task.add_done_callback(self._tasks.discard)

    async def _mailbox_worker(self, node: _Node) -> None:
        mb, m, pos = node.mailbox, self.master, node.config.position
        while True:
            if mb.requests:
                request = mb.requests.popleft()
                answer = await self._coe_gateway(node, request)
                self._take_emergencies()
                if answer is not None:
                    self._snoop(node, request, answer)
                    self._deliver(frame(0x580 + node.node_id, answer))
            elif mb.poll:
                mb.poll = False
                await m.poll_mailbox(pos)
                self._take_emergencies()
            else:
                return

    async def _coe_gateway(self, node: _Node, request: bytes) -> bytes | None:
        """One CiA 301 SDO request of the master -> the 8 bytes of its answer.

        Downloads and aborts pass as they are (the CoE SDO server takes the CAN forms). An upload is
        run whole over CoE (:meth:`EthercatMaster.sdo_upload`: its normal response carries more than
        a CAN frame), then handed to the CAN client as CiA 301 expects it: expedited up to 4 bytes,
        else size first and 7-byte segments, served here; an abort keeps its code."""
        mb, m, pos = node.mailbox, self.master, node.config.position
        ccs = request[0] >> 5
        if ccs == 2:  # initiate upload
            index, sub = struct.unpack_from("<HB", request, 1)
            mb.upload = None
            try:
                data = await m.sdo_upload(pos, index, sub)
            except SdoClientError as err:
                if err.code == SdoAbortCode.SDO_PROTOCOL_TIMED_OUT:
                    return None  # nothing came back: the master's client times out, as on CAN
                return struct.pack("<BHBI", 0x80, index, sub, err.code)
            if 0 < len(data) <= 4:
                return struct.pack("<BHB", 0x43 | (4 - len(data)) << 2, index, sub) + data.ljust(4, b"\x00")
            mb.upload = (index, sub, data, 0, 0)
            return struct.pack("<BHBI", 0x41, index, sub, len(data))
        if ccs == 3 and mb.upload is not None:  # upload segment, served from what the link holds
            index, sub, data, given, toggle = mb.upload
            if (request[0] >> 4) & 0x01 != toggle:
                mb.upload = None
                return struct.pack("<BHBI", 0x80, index, sub, SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED)
            chunk = data[given:given + 7]
            last = given + len(chunk) >= len(data)
            mb.upload = None if last else (index, sub, data, given + len(chunk), toggle ^ 1)
            return bytes([toggle << 4 | (7 - len(chunk)) << 1 | int(last)]) + chunk.ljust(7, b"\x00")
        mb.upload = None
        return await m.coe_sdo_request(pos, request)

    def _take_emergencies(self) -> None:
        keep: list[Event] = []
        for ev in self.master.events:
            if isinstance(ev, CoeEmergency) and ev.position < len(self._nodes):
                node = self._nodes[ev.position]
                self._deliver(frame(0x080 + node.node_id,
                                    struct.pack("<HB", ev.error_code, ev.error_register) + ev.data[:5]))
            else:
                keep.append(ev)
        self.master.events = keep

    def _snoop(self, node: _Node, request: bytes, answer: bytes) -> None:
        """An acknowledged expedited download of 0x1017:00 sets the heartbeat the link produces for
        the slave (CiA 301, 7.5.2.32: producer heartbeat time, ms; 0 = off); one of a PDO's COB-ID
        (0x1400.., 0x1800.. sub 1) makes it valid or invalid, which the next start carries into
        the PDO assignment (:meth:`_reassign`)."""
        if request[0] & 0xE3 != 0x23 or answer[0] != 0x60:
            return
        index, sub = int.from_bytes(request[1:3], "little"), request[3]
        if sub == 1 and request[0] & 0x0C == 0 and (0x1400 <= index < 0x1600 or 0x1800 <= index < 0x1A00):
            node.pdo_valid[index + 0x200] = not request[7] & 0x80  # (bit 31: the top byte's top bit)
        if request[1:4] == b"\x17\x10\x00":
            size = 4 - ((request[0] >> 2) & 0x03)
            ms = int.from_bytes(request[4:4 + min(size, 2)], "little")
            node.heartbeat_ms = ms
            node.heartbeat_due_ns = self.clock.now_ns() + s_to_ns(ms / 1000) if ms else None
            self._arm_heartbeat()

    # --- heartbeats ----------------------------------------------------------------------
    def _arm_heartbeat(self) -> None:
        due = [n.heartbeat_due_ns for n in self._nodes if n.heartbeat_due_ns is not None]
        if self._heartbeat_timer is not None:
            self._heartbeat_timer.cancel()
            self._heartbeat_timer = None
        if due:
            self._heartbeat_timer = self.clock.call_at_ns(min(due), self._heartbeats)

    def _heartbeats(self) -> None:
        self._heartbeat_timer = None
        now = self.clock.now_ns()
        for node in self._nodes:
            due = node.heartbeat_due_ns
            if due is None or due > now:
                continue
            node.heartbeat_due_ns = due + s_to_ns(node.heartbeat_ms / 1000)
            state = HEARTBEAT_STATE.get(node.state)
            if node.healthy and state is not None:
                self._deliver(frame(0x700 + node.node_id, bytes((int(state),))))
        self._arm_heartbeat()

    # --- the cyclic exchange ---------------------------------------------------------------
    def _rpdo(self, cob: int, data: bytes) -> None:
        offset, length = self._rx_by_cob[cob]
        if len(data) < length:
            return  # shorter than its mapping: the device would refuse it (CiA 301, EMCY 0x8210)
        self.master.outputs[offset:offset + length] = data[:length]
        if self._cyclic and not self._outputs_pending:
            self._outputs_pending = True
            # after the master's whole RPDO burst of this step: one LWR for every slave
            self.clock.call_at_ns(self.clock.now_ns(), self._send_outputs)

    def _on_sync(self) -> None:
        now = self.clock.now_ns()
        self._last_sync_ns = now
        for fut in self._sync_waiters:
            if not fut.done():
                fut.set_result(None)
        self._sync_waiters.clear()
        if not self._cyclic:
            return
        self.cycles += 1
        if self._inputs_out:
            self._frame_lost()
        start = self._sync0_start_ns
        if start is not None and (now - self.sync0_lead_ns - start) % self.cycle_ns:
            self._move_sync0(now)
        m = self.master
        ref_station = m.slaves[m.dc_reference].station if m.dc_reference is not None else None
        key = (len(m.outputs), len(m.inputs), ref_station)
        if self._inputs_frame is None or self._inputs_frame[0] != key:
            # The same frame every cycle: built again only when the image or the DC reference
            # changes (the bus sends a copy, and never changes the master's frame)
            dgs: list[Datagram] = []
            if m.inputs:
                dgs.append(Datagram.logical(Command.LRD, LOGICAL_BASE + len(m.outputs), len(m.inputs)))
            if ref_station is not None:
                dgs.append(Datagram.physical(Command.FRMW, ref_station, Reg.DC_SYSTEM_TIME, 8))
            dgs.append(Datagram.physical(Command.BRD, 0, SM1_STATUS, 1))
            self._inputs_frame = (key, EthercatFrame(dgs))
        self._inputs_out = True
        self.bus.send(self._inputs_frame[1], self._inputs_back)

    def _send_outputs(self) -> None:
        self._outputs_pending = False
        if not self._cyclic or not self.master.outputs:
            return
        if self._outputs_out:
            self._frame_lost()
        self._outputs_out = True
        outputs = self.master.outputs
        f = self._outputs_frame
        if f is None or len(f.datagrams[0].data) != len(outputs):
            f = self._outputs_frame = EthercatFrame([Datagram.logical(Command.LWR, LOGICAL_BASE, len(outputs))])
        # one frame, this cycle's outputs written into it (as _on_sync's: the bus sends a copy)
        f.datagrams[0].data[:] = outputs
        self.bus.send(f, self._outputs_back)

    def _frame_lost(self) -> None:
        """A cyclic frame did not come back within a cycle: the first link is down."""
        self._inputs_out = self._outputs_out = False
        if any(n.healthy for n in self._nodes):
            self.events.append(FrameLost(self.cycles, self.clock.now()))
        for node in self._nodes:
            self._lose(node, "the cyclic frames do not come back (the first link is down)")

    def _expected(self, command: Command) -> int:
        if command is Command.LWR:
            return sum(1 for n in self._nodes if n.healthy and n.state is AlState.OP and n.config.output_bytes)
        return sum(1 for n in self._nodes
                   if n.healthy and n.state in (AlState.SAFE_OP, AlState.OP) and n.config.input_bytes)

    def _inputs_back(self, f: EthercatFrame, _t_ns: int) -> None:
        self._inputs_out = False
        m = self.master
        dgs = f.datagrams
        k = self.cycles
        if m.inputs:
            self._check(k, Command.LRD, dgs[0].wkc)
        status = dgs[-1]
        # On a line, a slave that is off closes the link in front of it: the BRD's working counter
        # counts the slaves before it.
        for node in self._nodes[status.wkc:]:
            self._lose(node, f"BRD 0x{SM1_STATUS:04X} answered by {status.wkc} slaves: position "
                             f"{node.config.position} and on are off the line")
        if status.data[0] & SM_STATUS_MAILBOX_FULL:
            for node in self._nodes[:status.wkc]:
                node.mailbox.poll = True
                self._kick(node)
        if m.inputs:
            m.inputs[:] = dgs[0].data
            for node, cob, offset, length in self._tx:
                if node.healthy and node.state is AlState.OP:
                    self._deliver(frame(cob, bytes(m.inputs[offset:offset + length])))

    def _outputs_back(self, f: EthercatFrame, _t_ns: int) -> None:
        self._outputs_out = False
        self._check(self.cycles, Command.LWR, f.datagrams[0].wkc)

    def _check(self, k: int, command: Command, wkc: int) -> None:
        expected = self._expected(command)
        if wkc == expected:
            return
        if wkc < expected:
            self.events.append(WorkingCounterFault(k, self.clock.now(), command, expected, wkc))
            log.warning("EtherCAT cycle %d: %s working counter %d, expected %d", k, command.name, wkc, expected)
        if not self._checking:
            self._checking = True
            self._spawn(self._find_culprits)

    async def _find_culprits(self) -> None:
        """Who is off its part of the working counter: not answering, or not in the state it should be."""
        try:
            statuses = await self.master.read_status()
        finally:
            self._checking = False
        for st in statuses:
            node = self._nodes[st.position]
            if st.code == -1:
                self._lose(node, "AL status not readable")
                continue
            state, asked_op = _al_state(st.state), node.state is AlState.OP
            node.state = state
            if st.error or (asked_op and state is not AlState.OP):
                self._lose(node, f"AL status 0x{st.state | (0x10 if st.error else 0):02X}, code 0x{st.code:04X}")
            elif not node.healthy:
                self._recovered(node)

    def _lose(self, node: _Node, reason: str) -> None:
        if not node.healthy:
            return
        node.healthy = False
        node.lost_at_ns = self.clock.now_ns()
        self.events.append(SlaveLost(node.config.position, node.node_id, self.clock.now(), reason))
        log.warning("EtherCAT: slave %d (node %d) lost: %s", node.config.position, node.node_id, reason)
        if self.recover_after_ns > 0:
            self.clock.call_at_ns(node.lost_at_ns + self.recover_after_ns, self._spawn, lambda: self._recover(node))

    def _recovered(self, node: _Node) -> None:
        node.healthy, node.lost_at_ns = True, None
        self.events.append(SlaveRecovered(node.config.position, node.node_id, self.clock.now()))

    async def _recover(self, node: _Node) -> None:
        """A lost slave still on the line is brought back to OP, its AL error acknowledged."""
        if node.healthy or not self._cyclic:
            return
        m = self.master
        (st,) = await m.read_status([node.config.position])
        if st.code == -1:
            self.clock.call_at_ns(self.clock.now_ns() + self.recover_after_ns, self._spawn,
                                  lambda: self._recover(node))
            return
        if st.state != AlState.OP or st.error:
            (st,) = await m.request_state(AlState.OP, [node.config.position], ack=True, raise_on_error=False)
        if st.state == AlState.OP and not st.error:
            node.state = AlState.OP
            self._recovered(node)

    def _move_sync0(self, sync_ns: int) -> None:
        """The master's cycle runs on a new grid (it was restarted): SYNC0 follows it."""
        start = self._next_on_grid(sync_ns)
        self._sync0_start_ns = start

        async def move() -> None:
            await self.master.configure_sync0(self.cycle_ns / 1e9, start_ns=start)

        self._spawn(move)


def _al_state(code: int) -> AlState:
    try:
        return AlState(code)
    except ValueError:
        return AlState.INIT  # not readable, or not a state: nothing of it can be used


def _cob(p: PdoLayout, base: int, k: int, node_id: int) -> int:
    """The PDO's COB-ID from its communication record; else the pre-defined connection set's."""
    return p.cob_id if p.cob_id is not None else base + 0x100 * k + node_id
