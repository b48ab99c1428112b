"""The master's view of a CANopen network: NMT, SDO clients, boot-up and PDO configuration.

Built from the same plain services as a node (``NmtMaster``, ``SdoClient``), and
awaited on the one clock, so it runs unchanged on simulated and wall time.
"""

from __future__ import annotations

import asyncio
import struct
from collections.abc import Callable, Iterable, Sequence

import can

from fieldbus.aio import AsyncSdoClient
from fieldbus.cia301.cobid import COB_ID_INVALID, COB_ID_SYNC, FunctionCode
from fieldbus.cia301.emcy import EmcyConsumer, EmcyReceived
from fieldbus.cia301.nmt import NmtCommand, NmtMaster, NmtState, NodeBooted
from fieldbus.cia301.pdo_map import mapping_entry
from fieldbus.cia301.sdo_client import SdoClient
from fieldbus.cia301.service import Event
from fieldbus.clock import Clock
from fieldbus.transport import FrameTransport

PDO_COMM = {"rpdo": 0x1400, "tpdo": 0x1800}
PDO_MAP = {"rpdo": 0x1600, "tpdo": 0x1A00}
PDO_FUNCTION = {
    ("rpdo", 1): FunctionCode.RPDO1, ("rpdo", 2): FunctionCode.RPDO2,
    ("rpdo", 3): FunctionCode.RPDO3, ("rpdo", 4): FunctionCode.RPDO4,
    ("tpdo", 1): FunctionCode.TPDO1, ("tpdo", 2): FunctionCode.TPDO2,
    ("tpdo", 3): FunctionCode.TPDO3, ("tpdo", 4): FunctionCode.TPDO4,
}


class BootTimeout(Exception):
    def __init__(self, missing: Iterable[int], timeout_s: float) -> None:
        self.missing = sorted(missing)
        super().__init__(f"no boot-up from node(s) {self.missing} within {timeout_s} s")


class MasterNetwork:
    def __init__(self, transport: FrameTransport, clock: Clock, *, sdo_timeout_s: float = 0.5) -> None:
        self.transport = transport
        self.clock = clock
        self.nmt = NmtMaster()
        self.emcy = EmcyConsumer()
        self.sdo_timeout_s = sdo_timeout_s
        self._sdo: dict[int, AsyncSdoClient] = {}
        self._boot_waiters: list[tuple[set[int], asyncio.Future[None]]] = []
        #: Everything heard that the master did not consume itself (EMCY, state changes).
        self.events: list[Event] = []
        self._listeners: dict[int, list[Callable[[can.Message], None]]] = {}
        self._emcy_listeners: list[Callable[[EmcyReceived], None]] = []
        transport.add_receiver(self._on_frame)

    # --- plumbing -----------------------------------------------------------------
    def send(self, msg: can.Message) -> None:
        self.transport.send(msg)

    def listen(self, cob_id: int, callback: Callable[[can.Message], None]) -> None:
        """Call ``callback`` for every frame on ``cob_id`` (the cyclic exchange's TPDOs)."""
        self._listeners.setdefault(cob_id, []).append(callback)

    def on_emcy(self, callback: Callable[[EmcyReceived], None]) -> None:
        self._emcy_listeners.append(callback)

    def sdo(self, node_id: int) -> AsyncSdoClient:
        client = self._sdo.get(node_id)
        if client is None:
            client = AsyncSdoClient(SdoClient(node_id, self.sdo_timeout_s), self.send, self.clock)
            self._sdo[node_id] = client
        return client

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        for cb in self._listeners.get(cob, ()):
            cb(msg)
        function = cob & 0x780
        if function == FunctionCode.SDO_TX:
            client = self._sdo.get(cob & 0x7F)
            if client is not None:
                client.on_frame(msg)
        elif function == FunctionCode.NMT_ERROR_CONTROL:
            self.nmt.on_frame(msg, self.clock.now_ns())
            for ev in self.nmt.drain_events():
                if isinstance(ev, NodeBooted):
                    self._booted(ev.node_id)
                self.events.append(ev)
        elif function == FunctionCode.EMCY and cob != COB_ID_SYNC:
            self.emcy.on_frame(msg, self.clock.now_ns())
            for ev in self.emcy.drain_events():
                self.events.append(ev)
                if isinstance(ev, EmcyReceived):
                    for on_emcy in self._emcy_listeners:
                        on_emcy(ev)

    def _booted(self, node_id: int) -> None:
        for pending, fut in self._boot_waiters:
            pending.discard(node_id)
            if not pending and not fut.done():
                fut.set_result(None)

    # --- NMT ------------------------------------------------------------------------
    def command(self, cmd: NmtCommand, node_id: int = 0) -> None:
        self.send(self.nmt.command(cmd, node_id))

    async def reset_and_wait_boot(self, node_ids: Sequence[int], timeout_s: float = 2.0,
                                  cmd: NmtCommand = NmtCommand.RESET_NODE) -> None:
        """NMT reset (broadcast), then wait for every node's boot-up (CiA 301, 7.2.8.3.2.3)."""
        pending = set(node_ids)
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        waiter = (pending, fut)
        self._boot_waiters.append(waiter)
        try:
            self.command(cmd, 0)
            await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            raise BootTimeout(pending, timeout_s) from None
        finally:
            self._boot_waiters.remove(waiter)

    def state_of(self, node_id: int) -> NmtState | None:
        return self.nmt.state_of(node_id)

    # --- SDO conveniences ---------------------------------------------------------------
    async def read_u32(self, node_id: int, index: int, sub: int = 0) -> int:
        data = await self.sdo(node_id).upload(index, sub)
        return int.from_bytes(data[:4].ljust(4, b"\x00"), "little")

    async def write(self, node_id: int, index: int, sub: int, fmt: str, value: int | float) -> None:
        await self.sdo(node_id).download(index, sub, struct.pack(fmt, value))

    async def configure_pdo(
        self,
        node_id: int,
        kind: str,
        number: int,
        entries: Sequence[tuple[int, int, int]],
        *,
        transmission_type: int = 1,
        enabled: bool = True,
        event_timer_ms: int | None = None,
    ) -> None:
        """Re-map one PDO by the CiA 301 procedure (7.2.2.4): invalidate, clear, write, count, validate."""
        comm = PDO_COMM[kind] + number - 1
        mapping = PDO_MAP[kind] + number - 1
        cob = int(PDO_FUNCTION[(kind, number)]) + node_id
        await self.write(node_id, comm, 1, "<I", cob | COB_ID_INVALID)
        await self.write(node_id, mapping, 0, "<B", 0)
        for sub, (index, subindex, bits) in enumerate(entries, start=1):
            await self.write(node_id, mapping, sub, "<I", mapping_entry(index, subindex, bits))
        await self.write(node_id, mapping, 0, "<B", len(entries))
        await self.write(node_id, comm, 2, "<B", transmission_type)
        if event_timer_ms is not None:
            await self.write(node_id, comm, 5, "<H", event_timer_ms)
        if enabled:
            await self.write(node_id, comm, 1, "<I", cob)
