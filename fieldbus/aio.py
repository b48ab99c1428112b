"""asyncio adapters: a CiA 301 service awaited on a clock.

The services in :mod:`fieldbus.cia301` are plain objects fed frames and the time; they
never read a clock. This is where one meets asyncio code and the clock: the
:class:`AsyncSdoClient` reads the clock for each call it makes into its
:class:`~fieldbus.cia301.sdo_client.SdoClient` and arms the client's deadline on it, so
that ``await upload(...)`` runs the same on simulated and on wall time.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import can

from fieldbus.cia301.abort import SdoAbortCode
from fieldbus.cia301.sdo_client import (
    SdoClient,
    SdoClientError,
    SdoTransferAborted,
    SdoTransferDone,
)
from fieldbus.clock import Clock, Timer


class AsyncSdoClient:
    """``await``-able SDO transfers on any :class:`Clock` (simulated or wall).

    One transfer at a time per channel; concurrent callers queue on a lock.
    Frames to send go to ``send``; the owner hands every received frame to
    :meth:`on_frame` (frames for other COB-IDs are ignored).
    """

    def __init__(self, client: SdoClient, send: Callable[[can.Message], None], clock: Clock) -> None:
        self.client = client
        self._send = send
        self.clock = clock
        self._lock = asyncio.Lock()
        self._future: asyncio.Future[bytes] | None = None
        self._timer: Timer | None = None

    async def upload(self, index: int, sub: int, block: bool = False) -> bytes:
        """Read index:sub; raises :class:`SdoClientError` on abort."""
        async with self._lock:
            return await self._run(lambda now_ns: self.client.upload(index, sub, now_ns, block=block))

    async def download(
        self, index: int, sub: int, data: bytes, force_segmented: bool = False, block: bool = False
    ) -> None:
        """Write ``data`` to index:sub; raises :class:`SdoClientError` on abort."""
        async with self._lock:
            await self._run(
                lambda now_ns: self.client.download(
                    index, sub, data, now_ns, force_segmented=force_segmented, block=block
                )
            )

    async def _run(self, start: Callable[[int], list[can.Message]]) -> bytes:
        loop = asyncio.get_running_loop()
        self._future = loop.create_future()
        try:
            self._emit(start(self.clock.now_ns()))
            return await self._future
        finally:
            self._future = None
            if self.client.busy:
                # The caller gave up (cancelled, or its own wait_for ran out): tell the
                # server, so that neither side is left holding a half-done transfer.
                for msg in self.client.abort(SdoAbortCode.GENERAL_ERROR, self.clock.now_ns()):
                    self._send(msg)
                self.client.drain_events()
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

    def on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.client.cob_id_rx:
            return
        self._emit(self.client.on_frame(msg, self.clock.now_ns()))

    def _on_timer(self) -> None:
        self._timer = None
        self._emit(self.client.process(self.clock.now_ns()))

    def _emit(self, frames: list[can.Message]) -> None:
        for msg in frames:
            self._send(msg)
        for ev in self.client.drain_events():
            fut = self._future
            if fut is None or fut.done():
                continue
            if isinstance(ev, SdoTransferDone):
                fut.set_result(ev.data)
            elif isinstance(ev, SdoTransferAborted):
                fut.set_exception(SdoClientError(ev.code, ev.node_id, ev.index, ev.subindex))
        self._rearm()

    def _rearm(self) -> None:
        deadline_ns = self.client.next_deadline_ns()
        if self._timer is not None:
            if deadline_ns is not None and self._timer.when_ns == deadline_ns:
                return
            self._timer.cancel()
            self._timer = None
        if deadline_ns is not None:
            self._timer = self.clock.call_at_ns(deadline_ns, self._on_timer)
