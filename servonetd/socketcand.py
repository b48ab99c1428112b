"""A socketcand server for the emulated bus, so standard CAN tools attach to servonet.

socketcand (linux-can/socketcand, ``doc/protocol.md``) exposes a CAN bus over
one TCP connection per client in an ASCII protocol of ``< ... >`` commands.
This bridge speaks the part of it that python-can's ``socketcand`` interface
(and so ``python -m can.logger -i socketcand``, ``can.viewer``, cantools'
monitor) uses, on the daemon's asyncio loop:

* **NO_BUS.** On connect the server greets ``< hi >``. ``< open can0 >`` with
  our channel name answers ``< ok >`` and enters BCM mode; any other bus name
  answers ``< error could not open bus >`` and the connection is closed, as
  socketcand does.
* **BCM** (the default mode after ``open``). ``< rawmode >`` answers
  ``< ok >`` and enters RAW mode. ``send``, ``sendrtr`` and ``echo`` work here
  too. The broadcast-manager jobs (``add``, ``update``, ``delete``,
  ``subscribe``, ``unsubscribe``, ``filter``, ``muxfilter``) and the CONTROL and
  ISO-TP modes are not implemented: they answer ``< error not supported >``.
* **RAW.** Every frame on the bus is sent to the client as
  ``< frame ID SECS.USECS DATA >`` (ID as 3 hex digits, 8 for a 29-bit ID; DATA
  as contiguous hex, empty for DLC 0, exactly as socketcand's ``state_raw.c``
  formats it and python-can parses it), a remote frame as
  ``< rtr ID SECS.USECS DLC >``, a CAN FD frame as
  ``< fdframe ID FLAGS SECS.USECS DATA >`` and an error frame as
  ``< error CLASS SECS.USECS >``. ``< send ID LEN B0 B1 ... >`` puts a frame on
  the bus, ``< sendrtr ID DLC >`` a remote frame, ``< echo >`` is echoed and
  ``< bcmmode >`` goes back to BCM mode (frames stop).

A malformed or unknown command answers ``< error ... >`` (socketcand answers
``< error unknown command >``; a malformed ``send`` it ignores silently, here it
is named) and the connection stays up; text outside ``< >`` is skipped with an
error, and a command longer than :data:`MAX_COMMAND_CHARS` without its ``>`` is
discarded. None of this touches the bus or the other clients.

The bus, as clients see it. The bridge is one controller on the bus (for a
:class:`fieldbus.can.link.SimCanNetwork`, a port of its own, which also
acknowledges frames): every frame another node sends is forwarded to every
client in RAW mode. A frame a client sends goes onto the bus through
``transport.send`` and is forwarded to the *other* clients, not back to the
sender, as SocketCAN's local loopback (on by default, ``recv_own_msgs`` off)
does for two sockets on one ``can0``. On a transport that reports completed
transmissions (``add_tx_listener``, as a ``SimCanPort`` does) that happens when
the frame has won arbitration and gone out, so a frame lost to bus-off is not
seen; on any other transport it happens at once.

Timestamps are ``epoch_offset_s + clock.now()`` when the bridge is handed the
frame; the daemon passes the Unix time at which its clock started, as it does
for traces.

A slow client never blocks the bus. Each client has its own queue of at most
``queue_limit`` frames between the bus callback (which only appends) and the
task that writes to its socket (which waits on TCP flow control). When the
queue is full the newest frame is dropped and counted in the client's
``frames_dropped``, as the kernel drops (and counts, ``SO_RXQ_OVFL``) frames for a
CAN socket whose receive buffer is full. Replies to commands are not dropped;
a client that keeps sending commands without reading their replies (more
than twice the queue limit pending) is disconnected.

python-can's client reads its handshake replies with one ``recv`` each and
compares them with ``< ok >`` exactly, so a frame arriving in the same TCP read
as the ``< ok >`` to ``< rawmode >`` would make it fail to connect. Frames for a
client in that handshake are therefore *held*, never dropped: they go out once
the ``< ok >`` has gone out on its own, that is as soon as the client sends its
first command after it (it can only do so once it has read the reply), or
``raw_grace_s`` after the reply at the latest. A client that sends an SDO
request right after connecting thus gets its answer.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

import can

from fieldbus.can.link import BusEvent, BusEventKind
from fieldbus.clock import Clock
from fieldbus.transport import FrameTransport
from servonetd.defaults import SOCKETCAND_HOST, SOCKETCAND_PORT

DEFAULT_HOST = SOCKETCAND_HOST
DEFAULT_PORT = SOCKETCAND_PORT  # socketcand's own default
DEFAULT_CHANNEL = "can0"
#: Frames queued for one client before new ones are dropped (about 0.25 s of a fully loaded 1 Mbit/s bus).
DEFAULT_QUEUE_LIMIT = 2048
#: socketcand's own command buffer is 4096 bytes; longer commands are garbage.
MAX_COMMAND_CHARS = 4096
#: Pending client frames remembered while waiting for their transmission to complete.
_MAX_IN_FLIGHT = 4096

_CAN_SFF_MASK = 0x7FF
_CAN_EFF_MASK = 0x1FFFFFFF
_UNSUPPORTED = frozenset(
    {"add", "update", "delete", "subscribe", "unsubscribe", "filter", "muxfilter",
     "controlmode", "isotpmode", "statistics", "fdsend"}
)


class ClientMode(StrEnum):
    """The socketcand protocol state of one connection."""

    NO_BUS = "no-bus"
    BCM = "bcm"
    RAW = "raw"


class CommandError(ValueError):
    """A client's command is malformed; the text is sent back as ``< error TEXT >``."""


@dataclass
class ClientStats:
    """What one client has done, for the daemon's status and for tests."""

    peer: str
    mode: ClientMode
    frames_forwarded: int  # frames queued to the client
    frames_dropped: int  # frames lost because its queue was full
    frames_sent: int  # frames the client put on the bus
    errors: int  # ``< error ... >`` replies to malformed commands


def format_frame(msg: can.Message, timestamp_s: float) -> str:
    """One frame as socketcand sends it in RAW mode."""
    us = round(timestamp_s * 1_000_000)
    sec, usec = divmod(us, 1_000_000)
    stamp = f"{sec}.{usec:06d}"
    if msg.is_error_frame:
        return f"< error {msg.arbitration_id & _CAN_EFF_MASK:03X} {stamp} >"
    can_id = f"{msg.arbitration_id & _CAN_EFF_MASK:08X}" if msg.is_extended_id else f"{msg.arbitration_id & _CAN_SFF_MASK:03X}"
    if msg.is_remote_frame:
        return f"< rtr {can_id} {stamp} {msg.dlc} >"
    if msg.is_fd:
        # socketcand state_raw.c: "< fdframe ID FLAGS SECS.USECS DATA >", FLAGS as in struct canfd_frame.
        flags = (0x01 if msg.bitrate_switch else 0) | (0x02 if msg.error_state_indicator else 0) | 0x04
        return f"< fdframe {can_id} {flags:02X} {stamp} {bytes(msg.data).hex().upper()} >"
    # The data field is present even when empty ("... 1.000000  >"): python-can's parser needs it.
    return f"< frame {can_id} {stamp} {bytes(msg.data).hex().upper()} >"


def _parse_id(text: str) -> tuple[int, bool]:
    try:
        value = int(text, 16)
    except ValueError:
        raise CommandError(f"CAN ID {text!r} is not hexadecimal") from None
    # socketcand: an ID written with 8 digits is a 29-bit ID, anything shorter an 11-bit one.
    if len(text) == 8:
        if value > _CAN_EFF_MASK:
            raise CommandError(f"CAN ID {text} exceeds 29 bits")
        return value, True
    if value > _CAN_SFF_MASK:
        raise CommandError(f"CAN ID {text} exceeds 11 bits (write 8 digits for a 29-bit ID)")
    return value, False


def _parse_dlc(text: str) -> int:
    try:
        dlc = int(text)
    except ValueError:
        raise CommandError(f"length {text!r} is not a number") from None
    if not 0 <= dlc <= 8:
        raise CommandError(f"length {dlc} is outside 0..8")
    return dlc


def parse_send(args: list[str], *, remote: bool = False) -> can.Message:
    """The frame of ``< send ID LEN B0 .. >`` (or ``< sendrtr ID DLC >``) from its arguments."""
    name = "sendrtr" if remote else "send"
    if len(args) < 2:
        raise CommandError(f"{name} needs an ID and a length")
    can_id, extended = _parse_id(args[0])
    dlc = _parse_dlc(args[1])
    if remote:
        if len(args) != 2:
            raise CommandError("sendrtr takes an ID and a DLC only")
        return can.Message(arbitration_id=can_id, is_extended_id=extended, is_remote_frame=True, dlc=dlc)
    payload = args[2:]
    if len(payload) != dlc:
        raise CommandError(f"send with length {dlc} carries {len(payload)} data bytes")
    data = bytearray()
    for byte in payload:
        if not 1 <= len(byte) <= 2:
            raise CommandError(f"data byte {byte!r} is not 1 or 2 hex digits")
        try:
            data.append(int(byte, 16))
        except ValueError:
            raise CommandError(f"data byte {byte!r} is not hexadecimal") from None
    return can.Message(arbitration_id=can_id, is_extended_id=extended, data=bytes(data), dlc=dlc)


class _Client:
    def __init__(self, writer: asyncio.StreamWriter, queue_limit: int) -> None:
        self.writer = writer
        peer = writer.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        self.mode = ClientMode.NO_BUS
        self.forwarding = False  # RAW mode: bus frames are for this client
        # Frames that came while the < ok > to < rawmode > may not yet have been read on its own.
        self.held: deque[str] | None = None
        self.queue: deque[str] = deque()
        self.queued_frames = 0
        self.queue_limit = queue_limit
        self.wakeup = asyncio.Event()
        self.closing = False
        self.flooding = False
        self.frames_forwarded = 0
        self.frames_dropped = 0
        self.frames_sent = 0
        self.errors = 0

    def reply(self, text: str) -> None:
        if len(self.queue) >= 2 * self.queue_limit + 64:
            # Commands keep coming while their replies are not read: a broken client, not a slow one.
            self.flooding = True
            return
        self.queue.append(text)
        self.wakeup.set()

    def frame(self, text: str) -> None:
        if self.queued_frames >= self.queue_limit:
            self.frames_dropped += 1
            return
        if self.held is not None:
            self.held.append(text)
            self.queued_frames += 1
            self.frames_forwarded += 1
            return
        self.queue.append(text)
        self.queued_frames += 1
        self.frames_forwarded += 1
        self.wakeup.set()

    def release_held(self) -> None:
        """The handshake reply has gone out on its own: the held frames follow it, in order."""
        if self.held is None:
            return
        held, self.held = self.held, None
        if held:
            self.queue.extend(held)
            self.wakeup.set()

    def stats(self) -> ClientStats:
        return ClientStats(self.peer, self.mode, self.frames_forwarded, self.frames_dropped,
                           self.frames_sent, self.errors)


class SocketcandBridge:
    """A socketcand server (RAW mode) in front of one bus transport.

    ``transport`` is the bridge's own attachment to the bus (``net.attach("socketcand")``
    for a ``SimCanNetwork``, or a :class:`fieldbus.transport.PythonCanTransport`).
    Frames must be handed to it on the loop's thread; frames from another thread
    (a python-can ``Notifier`` without a loop) are passed over with
    ``call_soon_threadsafe``. To show error frames too, also register
    :meth:`on_bus_event` as a monitor of the ``SimCanNetwork``.

    ``port=0`` binds a free port; :attr:`port` is the bound one after :meth:`start`.
    ``client_buffer_bytes`` sets ``SO_SNDBUF`` of accepted sockets and the high
    water mark of their asyncio write buffer, bounding how much a stalled client
    holds beyond its frame queue (by default the kernel's and asyncio's 64 KiB).
    """

    def __init__(
        self,
        transport: FrameTransport,
        clock: Clock,
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        channel: str = DEFAULT_CHANNEL,
        epoch_offset_s: float = 0.0,
        queue_limit: int = DEFAULT_QUEUE_LIMIT,
        raw_grace_s: float = 0.05,
        client_buffer_bytes: int | None = None,
    ) -> None:
        if queue_limit < 1:
            raise ValueError(f"queue_limit must be at least 1 frame, not {queue_limit}")
        if len(channel) > 16 or not channel or any(c.isspace() or c in "<>" for c in channel):
            raise ValueError(f"channel {channel!r}: socketcand bus names are 1..16 characters, no spaces or < >")
        self.transport = transport
        self.clock = clock
        self.host = host
        self._port = port
        self.channel = channel
        self.epoch_offset_s = epoch_offset_s
        self.queue_limit = queue_limit
        self.raw_grace_s = raw_grace_s
        self.client_buffer_bytes = client_buffer_bytes
        self._clients: list[_Client] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._server: asyncio.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._in_flight: dict[int, tuple[can.Message, _Client]] = {}
        #: Frames clients sent that the bus then lost, or that were forgotten (bounded bookkeeping).
        self.frames_forgotten = 0
        transport.add_receiver(self._on_bus_frame)
        add_tx_listener = getattr(transport, "add_tx_listener", None)
        self._tx_confirmed = callable(add_tx_listener)
        if callable(add_tx_listener):
            add_tx_listener(self._on_tx_done)

    # --- lifecycle ---------------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The bound TCP port (the requested one before :meth:`start`)."""
        if self._server is not None and self._server.sockets:
            return int(self._server.sockets[0].getsockname()[1])
        return self._port

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._server = await asyncio.start_server(self._serve, self.host, self._port)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for client in list(self._clients):
            self._close_client(client)
            client.writer.close()  # the reader sees EOF, so its handler ends too
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    async def __aenter__(self) -> SocketcandBridge:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # --- status ------------------------------------------------------------------------------
    @property
    def clients(self) -> list[ClientStats]:
        return [c.stats() for c in self._clients]

    @property
    def frames_dropped(self) -> int:
        """Frames dropped for slow clients, over the clients connected now."""
        return sum(c.frames_dropped for c in self._clients)

    # --- bus side ----------------------------------------------------------------------------
    def _now_stamp(self) -> float:
        return self.epoch_offset_s + self.clock.now()

    def _in_loop_thread(self) -> bool:
        return self._loop_thread is None or threading.get_ident() == self._loop_thread

    def _forward(self, msg: can.Message, exclude: _Client | None = None) -> None:
        if not self._in_loop_thread():
            assert self._loop is not None
            self._loop.call_soon_threadsafe(self._forward, msg, exclude)
            return
        text = None
        for client in self._clients:
            if client.forwarding and client is not exclude and not client.closing:
                if text is None:
                    text = format_frame(msg, self._now_stamp())
                client.frame(text)

    def _on_bus_frame(self, msg: can.Message) -> None:
        self._forward(msg)

    def on_bus_event(self, event: BusEvent) -> None:
        """A ``SimCanNetwork`` monitor: forwards error frames (frames come through the port)."""
        if event.kind is BusEventKind.ERROR_FRAME and event.message is not None:
            self._forward(event.message)

    def _on_tx_done(self, msg: can.Message) -> None:
        entry = self._in_flight.pop(id(msg), None)
        if entry is not None and entry[0] is msg:
            self._forward(msg, exclude=entry[1])

    def _send_to_bus(self, msg: can.Message, sender: _Client) -> None:
        sender.frames_sent += 1
        if self._tx_confirmed:
            if len(self._in_flight) >= _MAX_IN_FLIGHT:
                # Frames stuck for good (a bus-off port) must not grow this forever.
                self._in_flight.pop(next(iter(self._in_flight)))
                self.frames_forgotten += 1
            self._in_flight[id(msg)] = (msg, sender)
            self.transport.send(msg)
        else:
            self.transport.send(msg)
            self._forward(msg, exclude=sender)

    # --- client side -------------------------------------------------------------------------
    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.client_buffer_bytes is not None:
            sock = writer.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.client_buffer_bytes)
            writer.transport.set_write_buffer_limits(high=self.client_buffer_bytes)
        client = _Client(writer, self.queue_limit)
        self._clients.append(client)
        writer_task = asyncio.create_task(self._write_loop(client))
        self._tasks.add(writer_task)
        writer_task.add_done_callback(self._tasks.discard)
        client.reply("< hi >")
        buffer = ""
        try:
            while not client.closing:
                chunk = await reader.read(4096)
                if not chunk:
                    break
                buffer += chunk.decode("ascii", errors="replace")
                buffer = self._consume(client, buffer)
                if client.flooding:
                    break
        except (ConnectionError, OSError):
            pass
        finally:
            self._close_client(client)
            # Let queued replies (an error before closing) go out, then stop the writer.
            client.wakeup.set()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError, OSError):
                await asyncio.wait_for(writer_task, timeout=1.0)
            writer_task.cancel()
            writer.close()
            with contextlib.suppress(ConnectionError, OSError, asyncio.CancelledError):
                await writer.wait_closed()

    def _close_client(self, client: _Client) -> None:
        client.closing = True
        client.forwarding = False
        client.wakeup.set()
        if client in self._clients:
            self._clients.remove(client)

    async def _write_loop(self, client: _Client) -> None:
        writer = client.writer
        try:
            while True:
                await client.wakeup.wait()
                client.wakeup.clear()
                if client.queue:
                    batch = "".join(client.queue)
                    client.queue.clear()
                    client.queued_frames = len(client.held) if client.held else 0
                    writer.write(batch.encode("ascii"))
                    await writer.drain()
                if client.closing and not client.queue:
                    return
        except (ConnectionError, OSError):
            self._close_client(client)

    def _consume(self, client: _Client, buffer: str) -> str:
        """Handle every complete ``< ... >`` in ``buffer``; return the unfinished rest."""
        while buffer and not client.closing:
            start = buffer.find("<")
            if start == -1:
                if buffer.strip():
                    self._error(client, "data outside a command")
                return ""
            if buffer[:start].strip():
                self._error(client, "data outside a command")
            end = buffer.find(">", start)
            if end == -1:
                if len(buffer) - start > MAX_COMMAND_CHARS:
                    self._error(client, "command too long")
                    return ""
                return buffer[start:]
            inner = buffer[start + 1 : end]
            buffer = buffer[end + 1 :]
            if "<" in inner:
                # "< send 123 <" ... : the first "<" opened nothing that closed.
                self._error(client, "unterminated command")
                inner = inner[inner.rfind("<") + 1 :]
            try:
                self._command(client, inner.split())
            except CommandError as err:
                self._error(client, str(err))
        return buffer

    def _error(self, client: _Client, text: str) -> None:
        client.errors += 1
        client.reply(f"< error {text.replace('<', '(').replace('>', ')')} >")

    def _command(self, client: _Client, words: list[str]) -> None:
        if not words:
            raise CommandError("empty command")
        verb, args = words[0], words[1:]
        # Any command after < rawmode > shows the client has read the < ok > on its own.
        client.release_held()
        if client.mode is ClientMode.NO_BUS:
            if verb != "open":
                raise CommandError("unknown command")
            if len(args) != 1 or args[0] != self.channel:
                client.errors += 1
                client.reply("< error could not open bus >")
                self._close_client(client)
                return
            client.mode = ClientMode.BCM
            client.reply("< ok >")
            return
        if verb == "echo" and not args:
            client.reply("< echo >")
        elif verb == "send":
            self._send_to_bus(parse_send(args), client)
        elif verb == "sendrtr":
            self._send_to_bus(parse_send(args, remote=True), client)
        elif verb == "rawmode" and not args:
            client.reply("< ok >")
            if client.mode is not ClientMode.RAW:
                client.mode = ClientMode.RAW
                client.held = deque()
                client.forwarding = True
                assert self._loop is not None
                self._loop.call_later(self.raw_grace_s, client.release_held)
        elif verb == "bcmmode" and not args:
            client.mode = ClientMode.BCM
            client.forwarding = False
            client.held = None
            client.reply("< ok >")
        elif verb in _UNSUPPORTED:
            raise CommandError("not supported")
        else:
            raise CommandError("unknown command")
