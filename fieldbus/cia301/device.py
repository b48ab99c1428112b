"""A CANopen device: one object dictionary and the CiA 301 services around it.

This is the communication half of a node's "firmware main loop". It routes each
received frame to the service that owns its COB-ID, but only when the NMT state
allows that service (CiA 301, 7.3.2.2), turns service events into the reactions
the standard defines (an RPDO of the wrong length raises EMCY 0x8210, a heartbeat
consumer timeout raises EMCY 0x8130, an NMT reset restores the OD and boots
again), and hands the rest of the events to the application (a device profile,
such as the CiA 402 drive) through ``app_events``.

The application hooks into SYNC with :meth:`CanopenDevice.add_sync_hook`: the
hook runs when a valid SYNC is received, before the synchronous TPDOs are
packed, so a drive can bring its actual values up to the SYNC instant first.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from fieldbus.cia301.abort import SdoAbortError
from fieldbus.cia301.cobid import COB_ID_NMT, FunctionCode, check_node_id
from fieldbus.cia301.emcy import (
    EmcyCode,
    EmcyConsumer,
    EmcyProducer,
    ErrorRegister,
    add_emcy_objects,
)
from fieldbus.cia301.heartbeat import (
    HeartbeatConsumer,
    HeartbeatProducer,
    HeartbeatTimeout,
    add_heartbeat_objects,
)
from fieldbus.cia301.nmt import (
    CommObject,
    NmtResetRequested,
    NmtSlave,
    NmtState,
    NmtStateChanged,
    ResetKind,
)
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import PdoService, RpdoLengthError, RpdoTimeout, add_pdo_objects
from fieldbus.cia301.sdo_server import SDO_SERVER_PARAMETER, SdoServer, add_sdo_server_objects
from fieldbus.cia301.service import Event, Service
from fieldbus.cia301.sync import (
    COB_ID_SYNC_MESSAGE,
    SyncConsumer,
    SyncLengthError,
    SyncReceived,
    add_sync_objects,
)
from fieldbus.clock import s_to_ns

SyncHook = Callable[[int | None, int], None]  # (SYNC counter, now_ns)

DEVICE_TYPE = 0x1000
MANUFACTURER_DEVICE_NAME = 0x1008
MANUFACTURER_HARDWARE_VERSION = 0x1009
MANUFACTURER_SOFTWARE_VERSION = 0x100A
IDENTITY = 0x1018

SERVONET_VENDOR_ID = 0x00000000  # unassigned: we are an emulator, not a CiA member product

_MAX_BASE_ID = 0x7FF
_HEARTBEAT_FIRST = FunctionCode.NMT_ERROR_CONTROL + 1  # 0x701..0x77F: heartbeats of nodes 1..127
_HEARTBEAT_LAST = FunctionCode.NMT_ERROR_CONTROL + 0x7F
_EMCY_FIRST = FunctionCode.EMCY + 1  # 0x081..0x0FF: EMCY of nodes 1..127
_EMCY_LAST = FunctionCode.EMCY + 0x7F


def add_communication_profile(
    od: ObjectDictionary,
    node_id: int,
    *,
    device_type: int = 0,
    device_name: str = "servonet device",
    product_code: int = 0,
    n_rpdo: int = 4,
    n_tpdo: int = 4,
    heartbeat_consumers: int = 4,
) -> None:
    """The CiA 301 communication objects (0x1000..0x1FFF) every servonet device carries."""
    od.set_node_id(check_node_id(node_id))
    od.add_variable(DEVICE_TYPE, "Device type", DataType.UNSIGNED32, access=AccessType.RO,
                    default=device_type)
    add_emcy_objects(od)
    od.add_variable(MANUFACTURER_DEVICE_NAME, "Manufacturer device name", DataType.VISIBLE_STRING,
                    access=AccessType.CONST, default=device_name)
    od.add_variable(MANUFACTURER_HARDWARE_VERSION, "Manufacturer hardware version",
                    DataType.VISIBLE_STRING, access=AccessType.CONST, default="emulated")
    od.add_variable(MANUFACTURER_SOFTWARE_VERSION, "Manufacturer software version",
                    DataType.VISIBLE_STRING, access=AccessType.CONST, default="servonet 0.1")
    add_sync_objects(od)
    add_heartbeat_objects(od, consumer_entries=heartbeat_consumers)
    od.add_record(IDENTITY, "Identity object")
    for sub, name, value in (
        (0, "Highest sub-index supported", 4),
        (1, "Vendor-ID", SERVONET_VENDOR_ID),
        (2, "Product code", product_code),
        (3, "Revision number", 0x00010000),
        (4, "Serial number", node_id),
    ):
        dt = DataType.UNSIGNED8 if sub == 0 else DataType.UNSIGNED32
        od.add_sub(IDENTITY, sub, name, dt, access=AccessType.RO, default=value)
    add_sdo_server_objects(od, node_id)
    add_pdo_objects(od, node_id, n_rpdo=n_rpdo, n_tpdo=n_tpdo)


class CanopenDevice:
    """The CiA 301 services of one node, fed frames and time, returning frames."""

    def __init__(self, od: ObjectDictionary, node_id: int, *, sdo_timeout_s: float = 1.0,
                 sync_loss_periods: float | None = None, consume_emcy: bool = True,
                 reset_node_s: float = 0.0, reset_communication_s: float = 0.0) -> None:
        self.od = od
        #: How long each NMT reset keeps the device initialising before its boot-up (CiA 301
        #: 7.3.2.1 sets no time; a real device restarts its firmware, or its CAN stack, first).
        self.reset_time_ns: dict[ResetKind, int] = {}
        self.set_reset_times(reset_node_s, reset_communication_s)
        self.node_id = check_node_id(node_id)
        if od.node_id != node_id:
            od.set_node_id(node_id)
        self.nmt = NmtSlave(node_id)
        state = self._state
        self.sdo = SdoServer(od, node_id, timeout_s=sdo_timeout_s)
        self.pdo = PdoService(od, node_id)
        self.sync = SyncConsumer(od, loss_periods=sync_loss_periods, state_source=state)
        self.emcy = EmcyProducer(od, node_id, state_source=state)
        self.emcy_consumer = EmcyConsumer()
        self.heartbeat = HeartbeatProducer(od, node_id, state)
        self.heartbeat_consumer = HeartbeatConsumer(od)
        #: Events for the application: NMT changes, SYNC, heartbeat timeouts, EMCY from others.
        self.app_events: list[Event] = []
        self._sync_hooks: list[SyncHook] = []
        self._reset_hooks: list[Callable[[ResetKind], None]] = []
        self._booted = False
        self._consume_emcy = consume_emcy
        # The acceptance filter as a set of 11-bit CAN-IDs, built on first use and dropped
        # whenever what it is made of may have changed: the PDO CAN-IDs (PdoService tells),
        # 0x1005 and the SDO server's 0x1200:01 (change hooks; an OD reset runs them too),
        # and consume_emcy. A host asks it for every frame on the bus, so the rule itself
        # (_accepts_by_rule, which reads the OD) only runs to build the set. The SDO
        # server's receive COB-ID, which on_frame routes by, is read along with it.
        self._acceptance: frozenset[int] | None = None
        self._sdo_rx_cob: int | None = None
        self.pdo.dispatch_listeners.append(self._invalidate_acceptance)
        for index, sub in ((COB_ID_SYNC_MESSAGE, 0), (SDO_SERVER_PARAMETER, 1)):
            entry = od.entries.get(index)
            if entry is not None and sub in entry:
                entry[sub].change_hooks.append(self._on_routing_object_written)

    @property
    def consume_emcy(self) -> bool:
        """Whether EMCY frames of other nodes are consumed (reported in ``app_events``)."""
        return self._consume_emcy

    @consume_emcy.setter
    def consume_emcy(self, value: bool) -> None:
        self._consume_emcy = value
        self._acceptance = None

    def set_reset_times(self, reset_node_s: float, reset_communication_s: float) -> None:
        """How long a reset node (and the power-on) and a reset communication take, in s."""
        self.reset_time_ns = {ResetKind.NODE: s_to_ns(reset_node_s),
                              ResetKind.COMMUNICATION: s_to_ns(reset_communication_s)}

    # --- application side ---------------------------------------------------
    def _state(self) -> NmtState:
        return self.nmt.state

    @property
    def state(self) -> NmtState:
        return self.nmt.state

    def add_sync_hook(self, hook: SyncHook) -> None:
        self._sync_hooks.append(hook)

    def add_reset_hook(self, hook: Callable[[ResetKind], None]) -> None:
        """Called after an NMT reset restored the OD, before the boot-up is sent."""
        self._reset_hooks.append(hook)

    def raise_error(self, code: int, register: int = ErrorRegister.GENERIC,
                    manufacturer: bytes = b"", *, now_ns: int) -> list[can.Message]:
        """The application found error ``code`` at ``now_ns``: 0x1001, 0x1003 and the EMCY frame."""
        return self.emcy.raise_error(code, register, manufacturer, now_ns=now_ns)

    def drain_app_events(self) -> list[Event]:
        out, self.app_events = self.app_events, []
        return out

    # --- the main loop ------------------------------------------------------
    def boot(self, now_ns: int) -> list[can.Message]:
        """Power-on (CiA 301, 7.3.2.1): the boot-up message once initialisation is done, which
        takes as long as a reset node does (``reset_node_s``: then ``process`` sends it)."""
        self._booted = True
        delay_ns = self.reset_time_ns[ResetKind.NODE]
        if delay_ns > 0:
            self.nmt.schedule_boot(now_ns + delay_ns)
            return self._handle_events(now_ns)
        out = self.nmt.boot(now_ns)
        self.heartbeat.start(now_ns)
        out += self._handle_events(now_ns)
        return out

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if msg.is_error_frame or msg.is_extended_id or not self._booted:
            return []
        cob = msg.arbitration_id
        nmt = self.nmt
        pdo = self.pdo
        out: list[can.Message] = []
        if cob == COB_ID_NMT:
            out += nmt.on_frame(msg, now_ns)
        elif cob in pdo.rpdo_ids or (msg.is_remote_frame and cob in pdo.tpdo_ids):
            # (rpdo_cob_ids()/tpdo_cob_ids(), as attributes: every frame accepted passes here)
            if nmt.allows(CommObject.PDO):
                out += pdo.on_frame(msg, now_ns)
        # 0x1200:01 as the SDO server reads it, cached while the acceptance set is
        elif cob == (self.sdo.cob_id_rx if self._acceptance is None else self._sdo_rx_cob):
            if nmt.allows(CommObject.SDO):
                out += self.sdo.on_frame(msg, now_ns)
        elif _HEARTBEAT_FIRST <= cob <= _HEARTBEAT_LAST:
            if nmt.allows(CommObject.ERROR_CONTROL):
                out += self.heartbeat_consumer.on_frame(msg, now_ns)
        else:
            out += self.sync.on_frame(msg, now_ns)
            if (self._consume_emcy and _EMCY_FIRST <= cob <= _EMCY_LAST
                    and cob != self.node_id + 0x80):
                out += self.emcy_consumer.on_frame(msg, now_ns)
        if (nmt.events or self.sync.events or pdo.events or self.heartbeat_consumer.events
                or self.emcy_consumer.events or self.sdo.events):  # _events_pending(), inline
            out += self._handle_events(now_ns)
        return out

    def process(self, now_ns: int) -> list[can.Message]:
        if not self._booted:
            return []
        # A drive calls this every cycle, and most cycles every service is idle. A service
        # that says it has no timed work (Service.has_deadline, a plain attribute) is not
        # called; the heartbeat producer always is (it also polls 0x1017, so a value written
        # past its hooks is still seen).
        nmt = self.nmt
        out = nmt.process(now_ns) if nmt.has_deadline else []
        if out:  # the boot-up at the end of a reset's initialisation
            self.heartbeat.start(now_ns)
        if self._events_pending():
            out += self._handle_events(now_ns)
        if self.sdo.has_deadline:
            out += self.sdo.process(now_ns)
        out += self.heartbeat.process(now_ns)
        consumer = self.heartbeat_consumer
        if consumer.has_deadline:
            out += consumer.process(now_ns)
        if self.sync.has_deadline:
            out += self.sync.process(now_ns)
        pdo = self.pdo
        if pdo.has_deadline and nmt.allows(CommObject.PDO):
            out += pdo.process(now_ns)
        if self._events_pending():
            out += self._handle_events(now_ns)
        if self.emcy.has_deadline:
            out += self.emcy.process(now_ns)
        return out

    def accepts(self, cob_id: int) -> bool:
        """The acceptance filter: NMT, SYNC, our SDO channel, our RPDOs, heartbeats, EMCY."""
        if cob_id > _MAX_BASE_ID:
            return self._accepts_by_rule(cob_id)
        acceptance = self._acceptance
        if acceptance is None:
            try:
                acceptance = self._build_acceptance()
            except SdoAbortError:
                # A dictionary without the objects the rule reads (no 0x1005, say): no set,
                # the rule answers for each frame, as it would without the cache.
                return self._accepts_by_rule(cob_id)
        return cob_id in acceptance

    def _build_acceptance(self) -> frozenset[int]:
        self._sdo_rx_cob = self.sdo.cob_id_rx
        self._acceptance = frozenset(c for c in self._acceptance_candidates() if self._accepts_by_rule(c))
        return self._acceptance

    def _acceptance_candidates(self) -> set[int]:
        """Every 11-bit CAN-ID the rule could accept (the rule then decides), far fewer than 2048."""
        candidates = {COB_ID_NMT, *self.pdo.rpdo_cob_ids(), *self.pdo.tpdo_cob_ids(),
                      *range(FunctionCode.NMT_ERROR_CONTROL, FunctionCode.NMT_ERROR_CONTROL + 0x80),
                      *range(FunctionCode.EMCY, FunctionCode.EMCY + 0x80)}
        sdo_rx = self.sdo.cob_id_rx
        if sdo_rx is not None:
            candidates.add(sdo_rx)
        sync_id = self.sync.can_id
        if sync_id <= _MAX_BASE_ID:
            candidates.add(sync_id)
        return candidates

    def _accepts_by_rule(self, cob_id: int) -> bool:
        if cob_id == COB_ID_NMT or cob_id in self.pdo.rpdo_cob_ids() or cob_id in self.pdo.tpdo_cob_ids():
            return True
        if cob_id == self.sdo.cob_id_rx:
            return True
        function = cob_id & 0x780
        if function == FunctionCode.NMT_ERROR_CONTROL:
            return True
        if function == FunctionCode.EMCY and self._consume_emcy and cob_id != FunctionCode.EMCY:
            return True
        return self.sync.accepts(cob_id)

    def _invalidate_acceptance(self) -> None:
        self._acceptance = None

    def _on_routing_object_written(self, var: object) -> None:
        self._acceptance = None

    def next_deadline_ns(self) -> int | None:
        if not self._booted:
            return None
        # Asked after every frame and every process call, and in a running network nearly
        # every service is idle: a service is asked only if it says it may have a deadline
        # (Service.has_deadline, a plain attribute, so an idle one costs no call). A call saved
        # per idle service is, over a run, a fifth of a drive's protocol time.
        # tests/fieldbus/test_device_deadline.py holds this to the plain minimum over services.
        nmt = self.nmt
        best = nmt.next_deadline_ns() if nmt.has_deadline else None
        # the others written out (a loop over them costs more than the tests it makes)
        service: Service = self.sdo
        if service.has_deadline:
            d = service.next_deadline_ns()
            if d is not None and (best is None or d < best):
                best = d
        service = self.heartbeat
        if service.has_deadline:
            d = service.next_deadline_ns()
            if d is not None and (best is None or d < best):
                best = d
        service = self.heartbeat_consumer
        if service.has_deadline:
            d = service.next_deadline_ns()
            if d is not None and (best is None or d < best):
                best = d
        service = self.sync
        if service.has_deadline:
            d = service.next_deadline_ns()
            if d is not None and (best is None or d < best):
                best = d
        service = self.emcy
        if service.has_deadline:
            d = service.next_deadline_ns()
            if d is not None and (best is None or d < best):
                best = d
        pdo = self.pdo
        if pdo.has_deadline and nmt.allows(CommObject.PDO):
            d = pdo.next_deadline_ns()
            if d is not None and (best is None or d < best):
                best = d
        return best

    # --- reactions ------------------------------------------------------------
    def _events_pending(self) -> bool:
        # Most calls leave every service's event list empty: checking is far cheaper than draining.
        return bool(self.nmt.events or self.sync.events or self.pdo.events or self.heartbeat_consumer.events
                    or self.emcy_consumer.events or self.sdo.events)

    def _handle_events(self, now_ns: int) -> list[can.Message]:
        # Each list is drained only when it holds something (draining an empty one is a no-op).
        out: list[can.Message] = []
        for ev in self.nmt.drain_events() if self.nmt.events else ():
            if isinstance(ev, NmtResetRequested):
                out += self._reset(ev.kind, now_ns)
            elif isinstance(ev, NmtStateChanged):
                if NmtState.OPERATIONAL in (ev.old, ev.new):
                    # CiA 301: PDO timers (event timer, RPDO deadline) start on entering operational.
                    self.pdo.reset(now_ns)
                self.app_events.append(ev)
        sync = self.sync
        sync_events = sync.events
        if sync_events:
            sync.events = []  # drain_events(), inline: every SYNC passes here
        for ev in sync_events:
            if type(ev) is SyncReceived or isinstance(ev, SyncReceived):
                for hook in self._sync_hooks:
                    hook(ev.counter, now_ns)
                if self.nmt.allows(CommObject.PDO):
                    out += self.pdo.on_sync(ev.counter, now_ns)
                self.app_events.append(ev)
            elif isinstance(ev, SyncLengthError):
                out += self.emcy.raise_error(EmcyCode.UNEXPECTED_SYNC_LENGTH, ErrorRegister.COMMUNICATION,
                                             now_ns=now_ns)
            else:
                self.app_events.append(ev)
        for ev in self.pdo.drain_events() if self.pdo.events else ():
            if isinstance(ev, RpdoLengthError):
                out += self.emcy.raise_error(ev.emcy_code, ErrorRegister.COMMUNICATION,
                                             bytes((ev.pdo,)), now_ns=now_ns)
            elif isinstance(ev, RpdoTimeout):
                out += self.emcy.raise_error(EmcyCode.RPDO_TIMEOUT, ErrorRegister.COMMUNICATION,
                                             bytes((ev.pdo,)), now_ns=now_ns)
                self.app_events.append(ev)
            else:
                self.app_events.append(ev)
        for ev in self.heartbeat_consumer.drain_events() if self.heartbeat_consumer.events else ():
            if isinstance(ev, HeartbeatTimeout):
                out += self.emcy.raise_error(EmcyCode.HEARTBEAT_ERROR, ErrorRegister.COMMUNICATION,
                                             bytes((ev.node_id,)), now_ns=now_ns)
            self.app_events.append(ev)
        if self.emcy_consumer.events:
            self.app_events.extend(self.emcy_consumer.drain_events())
        if self.sdo.events:
            self.sdo.drain_events()
        return out

    def _reset(self, kind: ResetKind, now_ns: int) -> list[can.Message]:
        if kind is ResetKind.NODE:
            self.od.reset_application()
        self.od.reset_communication()
        self.emcy.reset(now_ns)  # nothing is sent: the node is initialising
        self.pdo.reset(now_ns)
        for hook in self._reset_hooks:
            hook(kind)
        delay_ns = self.reset_time_ns[kind]
        if delay_ns > 0:
            self.nmt.schedule_boot(now_ns + delay_ns)  # process() boots and starts the heartbeat
            return []
        out = self.nmt.boot(now_ns)
        self.heartbeat.start(now_ns)
        return out
