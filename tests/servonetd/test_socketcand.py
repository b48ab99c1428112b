"""The socketcand bridge, driven by real clients: python-can's ``socketcand`` interface and ``can.logger``.

The emulated bus runs on wall time (a ``SimCanNetwork`` on a ``WallClock``) in
a thread of its own with its asyncio loop; the blocking python-can client runs
in the test's thread, as a user's tool would run in another process.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import can
import pytest
from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message

from emulator.demo import SAMPLE_COUNTER, demo_device
from fieldbus.can.link import SimCanNetwork
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import WallClock
from fieldbus.host import NodeHost
from fieldbus.trace.can_trace import fault_marker
from servonetd.socketcand import SocketcandBridge, format_frame, parse_send
from tests.python_tools import python_module

NODE_ID = 5
SYNC_PERIOD_S = 0.01


class BusRig:
    """One node (TPDO1 synchronous), a SYNC producer and the bridge, on a loop in a thread."""

    def __init__(self, *, sync_overflow: int = 0, **bridge_kw: Any) -> None:
        #: 0x1019 of the SYNC producer and the node: with 2..240 each SYNC carries its counter
        self.sync_overflow = sync_overflow
        self._bridge_kw = bridge_kw
        self._ready: Future[None] = Future()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self.bridge: SocketcandBridge | None = None
        self.net: SimCanNetwork | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        try:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            clock = WallClock()
            net = SimCanNetwork(clock, bitrate=1_000_000)
            self.net = net
            device = demo_device(NODE_ID)
            # TPDO1 = 0x2100 sample counter, sent on every SYNC (transmission type 1, CiA 301 7.2.2).
            configure_pdo(device.od, "tpdo", 1, [(SAMPLE_COUNTER, 0, 16)], transmission_type=1)
            # the node expects what the producer sends (else EMCY 0x8240, CiA 301 7.2.5.2)
            device.od.find(0x1019).set(self.sync_overflow)
            node = NodeHost(device, clock, net.attach(f"node{NODE_ID}"))
            node.start()
            node.emit(device.boot(clock.now_ns()))
            sync = NodeHost(SyncProducer(period_s=SYNC_PERIOD_S, overflow=self.sync_overflow), clock,
                            net.attach("sync"))
            sync.start()
            self.bridge = SocketcandBridge(net.attach("socketcand"), clock, port=0, **self._bridge_kw)
            net.add_monitor(self.bridge.on_bus_event)
            await self.bridge.start()
        except BaseException as err:
            self._ready.set_exception(err)
            raise
        self._ready.set_result(None)
        await self._stop.wait()
        sync.stop()
        node.stop()
        await self.bridge.stop()

    def call(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` on the bus loop and return its result (the bridge is single-threaded)."""
        assert self._loop is not None
        out: Future[Any] = Future()

        def run() -> None:
            try:
                out.set_result(fn())
            except BaseException as err:  # pragma: no cover - surfaced below
                out.set_exception(err)

        self._loop.call_soon_threadsafe(run)
        return out.result(timeout=5)

    def __enter__(self) -> BusRig:
        self._thread.start()
        self._ready.result(timeout=10)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10)

    @property
    def port(self) -> int:
        assert self.bridge is not None
        return self.bridge.port


@pytest.fixture
def rig() -> Iterator[BusRig]:
    with BusRig() as r:
        yield r


def client(port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")


def recv_until(bus: can.BusABC, pred: Callable[[can.Message], bool], limit: int = 2000) -> can.Message:
    """The first frame ``pred`` accepts (bounded by a frame count, and 5 s of silence)."""
    for _ in range(limit):
        msg = bus.recv(timeout=5.0)
        assert msg is not None, "the bridge went silent"
        if pred(msg):
            return msg
    raise AssertionError(f"no matching frame in {limit} frames")


class RawClient:
    """A hand-written socketcand client, to send what python-can never would."""

    def __init__(self, port: int, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        self.sock.settimeout(5.0)
        self.buf = ""

    def send(self, text: str) -> None:
        self.sock.sendall(text.encode("ascii"))

    def next_reply(self) -> str:
        while ">" not in self.buf:
            chunk = self.sock.recv(4096)
            assert chunk, "connection closed"
            self.buf += chunk.decode("ascii")
        start = self.buf.index("<")
        end = self.buf.index(">") + 1
        reply, self.buf = self.buf[start:end], self.buf[end:]
        return reply

    def close(self) -> None:
        self.sock.close()


# --- the protocol's formats --------------------------------------------------------------------


def test_frame_format_matches_socketcand_raw_mode() -> None:
    """socketcand state_raw.c: 3-digit / 8-digit IDs, contiguous hex data, empty data field kept."""
    data_frame = can.Message(arbitration_id=0x181, data=b"\x11\x22\x33\x44", is_extended_id=False)
    assert format_frame(data_frame, 23.424242) == "< frame 181 23.424242 11223344 >"
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    assert format_frame(sync, 1.5) == "< frame 080 1.500000  >"
    ext = can.Message(arbitration_id=0x1AAAAAAA, data=b"\x01", is_extended_id=True)
    assert format_frame(ext, 0.0) == "< frame 1AAAAAAA 0.000000 01 >"
    rtr = can.Message(arbitration_id=0x705, is_remote_frame=True, dlc=1, is_extended_id=False)
    assert format_frame(rtr, 2.0) == "< rtr 705 2.000000 1 >"
    assert format_frame(fault_marker(), 3.0) == "< error 080 3.000000 >"


def test_python_can_parses_what_the_bridge_sends() -> None:
    """The frames as python-can's socketcand client reads them back (ID width decides 11/29 bit)."""
    cases = [
        can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x583, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x00000123, data=b"\xff", is_extended_id=True),
    ]
    for msg in cases:
        back = convert_ascii_message_to_can_message(format_frame(msg, 1700000000.25))
        assert (back.arbitration_id, back.is_extended_id, bytes(back.data)) == (
            msg.arbitration_id, msg.is_extended_id, bytes(msg.data))
        assert back.timestamp == 1700000000.25
    error = convert_ascii_message_to_can_message(format_frame(fault_marker(), 5.0))
    assert error.is_error_frame and error.arbitration_id == 0x080


def test_send_command_parses_ids_and_bytes_as_socketcand_does() -> None:
    """doc/protocol.md: ``< send 1AAAAAAA 2 1 F1 >`` is a 29-bit frame with data 01 F1."""
    msg = parse_send(["1AAAAAAA", "2", "1", "F1"])
    assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (0x1AAAAAAA, True, b"\x01\xf1")
    assert parse_send(["123", "0"]).dlc == 0
    for bad in (["800", "0"], ["12G", "0"], ["123", "2", "01"], ["123", "9"], ["123", "1", "100"]):
        with pytest.raises(ValueError):
            parse_send(bad)


# --- python-can's own client -------------------------------------------------------------------


def test_python_can_client_sees_sync_and_tpdo_and_gets_sdo_answer(rig: BusRig) -> None:
    """CiA 301: SYNC 0x080 and TPDO1 0x180+n reach the client; an SDO upload of 0x1000 on
    0x600+n gets the expedited answer on 0x580+n through the same connection."""
    bus = client(rig.port)
    try:
        # NMT Start (CiA 301 7.2.8.3.1) from the client: the node goes operational and sends TPDO1.
        bus.send(can.Message(arbitration_id=0x000, data=[0x01, NODE_ID], is_extended_id=False))
        sync = recv_until(bus, lambda m: m.arbitration_id == 0x080)
        assert sync.dlc == 0
        tpdo = recv_until(bus, lambda m: m.arbitration_id == 0x180 + NODE_ID)
        assert tpdo.dlc == 2
        first = int.from_bytes(tpdo.data, "little")
        tpdo = recv_until(bus, lambda m: m.arbitration_id == 0x180 + NODE_ID)
        assert int.from_bytes(tpdo.data, "little") > first  # the counter counts SYNCs
        # Expedited upload request of 0x1000:00 (CiA 301 7.2.4.3.6, ccs = 2).
        bus.send(can.Message(arbitration_id=0x600 + NODE_ID, data=[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0],
                             is_extended_id=False))
        answer = recv_until(bus, lambda m: m.arbitration_id == 0x580 + NODE_ID)
        # scs = 2, expedited, size indicated, 4 bytes; 0x1000 device type of the demo node = 0.
        assert bytes(answer.data[:4]) == b"\x43\x00\x10\x00"
        assert int.from_bytes(answer.data[4:8], "little") == 0
    finally:
        bus.shutdown()


def test_sdo_request_sent_right_after_connect_is_answered() -> None:
    """Issue 12 (1): nothing a client sends right after connecting, or should receive, is lost.

    The upload of 0x1000:00 (CiA 301 7.2.4.3.6) goes out the moment ``can.Bus`` returns; the
    answer comes within the bridge's handshake hold (made long here: 2 s), which once dropped it.
    The client's own request shows it has read the ``< ok >``, so the answer is released at once.
    """
    with BusRig(raw_grace_s=2.0) as rig:
        bus = client(rig.port)
        try:
            bus.send(can.Message(arbitration_id=0x600 + NODE_ID, data=[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0],
                                 is_extended_id=False))
            answer = recv_until(bus, lambda m: m.arbitration_id == 0x580 + NODE_ID)
            assert bytes(answer.data[:4]) == b"\x43\x00\x10\x00"
        finally:
            bus.shutdown()


def test_frames_of_the_handshake_are_held_in_order_not_dropped() -> None:
    """Bus frames that come while the ``< ok >`` to ``< rawmode >`` may be unread are held and
    follow it in order: a listen-only client sees every SYNC (CiA 301 7.2.5) from its first one.
    Each SYNC carries its counter (0x1019 = 240, CiA 301 7.2.5.2): one lost, held twice or out of
    order breaks the run of counters, whatever the host's speed did to the frames' times."""
    with BusRig(raw_grace_s=0.3, sync_overflow=240) as rig:
        raw = RawClient(rig.port)
        try:
            assert raw.next_reply() == "< hi >"
            raw.send("< open can0 >")
            assert raw.next_reply() == "< ok >"
            raw.send("< rawmode >")
            # The reply arrives alone (nothing may share its read), then the held frames follow.
            chunk = raw.sock.recv(4096).decode("ascii")
            assert chunk == "< ok >"
            frames = [raw.next_reply() for _ in range(30)]
            assert all(f.startswith("< frame ") for f in frames)
            syncs = [f.split() for f in frames if f.split()[2] == "080"]
            # SYNC every 10 ms: the held ones cover the hold (0.3 s), none lost
            assert len(syncs) >= 20
            stamps = [float(f[3]) for f in syncs]
            assert stamps == sorted(stamps)
            counters = [int(f[4], 16) for f in syncs]
            assert all(b == a % 240 + 1 for a, b in zip(counters[:-1], counters[1:], strict=True)), counters
            assert rig.bridge is not None and sum(c.frames_dropped for c in rig.bridge.clients) == 0
        finally:
            raw.close()


def test_frame_of_one_client_reaches_the_other_not_itself(rig: BusRig) -> None:
    """As two SocketCAN sockets on one can0: local loopback to others, no own echo."""
    a, b = client(rig.port), client(rig.port)
    try:
        recv_until(b, lambda m: m.arbitration_id == 0x080)  # b is past its handshake and receiving
        marker = can.Message(arbitration_id=0x321, data=b"\xde\xad", is_extended_id=False)
        a.send(marker)
        got = recv_until(b, lambda m: m.arbitration_id == 0x321)
        assert bytes(got.data) == b"\xde\xad"
        # a's next frames are the bus's own traffic; its frame does not come back to it.
        for _ in range(30):
            msg = a.recv(timeout=5.0)
            assert msg is not None
            assert msg.arbitration_id != 0x321
    finally:
        a.shutdown()
        b.shutdown()


def test_garbage_client_gets_errors_and_others_keep_receiving(rig: BusRig) -> None:
    """Malformed commands answer ``< error ... >`` (socketcand protocol); the bus and other clients go on."""
    good = client(rig.port)
    raw = RawClient(rig.port)
    try:
        assert raw.next_reply() == "< hi >"
        raw.send("< send 123 0 >")  # no bus opened yet
        assert raw.next_reply().startswith("< error ")
        raw.send("< open can0 >")
        assert raw.next_reply() == "< ok >"
        # BCM mode: no frames are forwarded, so the replies are exactly the answers.
        raw.send("hello < send 12G 1 00 >< send 123 2 01 >< frobnicate >< subscribe 0 0 123 >< echo >")
        replies = [raw.next_reply() for _ in range(6)]
        assert replies[0] == "< error data outside a command >"
        assert [r.split()[1] for r in replies[1:5]] == ["error"] * 4
        assert replies[4] == "< error not supported >"
        assert replies[5] == "< echo >"
        raw.send("< rawmode >")
        assert raw.next_reply() == "< ok >"
        assert raw.next_reply().startswith("< frame ")
        raw.close()  # abruptly, mid-stream
        recv_until(good, lambda m: m.arbitration_id == 0x080)
        good.send(can.Message(arbitration_id=0x600 + NODE_ID, data=[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0],
                              is_extended_id=False))
        recv_until(good, lambda m: m.arbitration_id == 0x580 + NODE_ID)
        stats = rig.call(lambda: rig.bridge.clients)  # type: ignore[union-attr]
        assert len(stats) == 1 and stats[0].errors == 0
    finally:
        good.shutdown()


def test_open_of_unknown_bus_is_refused_and_closed(rig: BusRig) -> None:
    """doc/protocol.md: a bus the server does not offer answers an error and the connection ends."""
    raw = RawClient(rig.port)
    try:
        assert raw.next_reply() == "< hi >"
        raw.send("< open vcan9 >")
        assert raw.next_reply() == "< error could not open bus >"
        assert raw.sock.recv(100) == b""
    finally:
        raw.close()


def test_stalled_client_drops_frames_and_does_not_block_the_bus() -> None:
    """A client that never reads loses frames (counted) while another client keeps up."""
    with BusRig(queue_limit=16, client_buffer_bytes=4096) as rig:
        stalled = RawClient(rig.port, rcvbuf=4096)
        good = client(rig.port)
        try:
            assert stalled.next_reply() == "< hi >"
            stalled.send("< open can0 >< rawmode >")
            # Fill the stalled client's socket: a burst of frames from the good client.
            burst = [can.Message(arbitration_id=0x400, data=bytes([k & 0xFF] * 8), is_extended_id=False)
                              for k in range(1500)]
            for msg in burst:
                good.send(msg)

            def dropped() -> int:
                return sum(c.frames_dropped for c in rig.bridge.clients)  # type: ignore[union-attr]

            deadline = time.monotonic() + 20
            while rig.call(dropped) == 0:
                assert time.monotonic() < deadline, "the stalled client's queue never filled"
                good.send(can.Message(arbitration_id=0x400, data=bytes(8), is_extended_id=False))
                recv_until(good, lambda m: m.arbitration_id == 0x080)
            # The bus went on: the good client still sees fresh SYNCs and gets SDO answers.
            good.send(can.Message(arbitration_id=0x600 + NODE_ID, data=[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0],
                                  is_extended_id=False))
            recv_until(good, lambda m: m.arbitration_id == 0x580 + NODE_ID)
            stats = rig.call(lambda: rig.bridge.clients)  # type: ignore[union-attr]
            assert [s.frames_dropped > 0 for s in stats].count(True) == 1
        finally:
            stalled.close()
            good.shutdown()


# --- can.logger, the python-can command-line tool ----------------------------------------------


def test_can_logger_subprocess_logs_the_bus(rig: BusRig, tmp_path: Path) -> None:
    """``python -m can.logger -i socketcand -c can0 --bus-kwargs host=.. port=..`` logs the bus to a candump file."""
    out = tmp_path / "bus.log"
    proc = subprocess.Popen(
        python_module("can.logger", "-i", "socketcand", "-c", "can0", "-f", str(out),
                      "--bus-kwargs", "host=127.0.0.1", f"port={rig.port}"),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30
        while not (out.exists() and out.stat().st_size > 2000):
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "can.logger wrote nothing"
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGINT)  # can.logger stops its writer on Ctrl-C
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, "can.logger did not stop on its Ctrl-C (its file unclosed)"
    frames = list(can.CanutilsLogReader(out))
    syncs = [m for m in frames if m.arbitration_id == 0x080]
    assert len(syncs) >= 5 and all(m.dlc == 0 for m in syncs)
    stamps = [m.timestamp for m in frames]
    assert stamps == sorted(stamps)


def test_bridge_on_a_python_can_virtual_bus_with_a_notifier_thread() -> None:
    """On a python-can bus (``PythonCanTransport`` whose Notifier calls from its own thread)
    frames are passed to the loop; a client's frame reaches the other bus members at once."""
    from fieldbus.transport import PythonCanTransport

    channel = f"servonet-socketcand-{os.getpid()}"
    peer = can.Bus(interface="virtual", channel=channel)
    ready: Future[tuple[asyncio.AbstractEventLoop, SocketcandBridge, asyncio.Event]] = Future()

    async def main() -> None:
        transport = PythonCanTransport(can.Bus(interface="virtual", channel=channel))  # no loop: thread hop
        bridge = SocketcandBridge(transport, WallClock(), port=0)
        await bridge.start()
        stop = asyncio.Event()
        ready.set_result((asyncio.get_running_loop(), bridge, stop))
        await stop.wait()
        await bridge.stop()
        transport.stop()
        transport.bus.shutdown()

    thread = threading.Thread(target=lambda: asyncio.run(main()), daemon=True)
    thread.start()
    loop, bridge, stop = ready.result(timeout=10)
    bus = client(bridge.port)
    try:
        # The peer's frames reach the client once its handshake reply has gone out alone.
        for _ in range(200):
            peer.send(can.Message(arbitration_id=0x701, data=[0x05], is_extended_id=False))
            msg = bus.recv(timeout=0.05)
            if msg is not None:
                break
        else:
            raise AssertionError("no frame from the virtual bus reached the client")
        assert (msg.arbitration_id, bytes(msg.data)) == (0x701, b"\x05")
        bus.send(can.Message(arbitration_id=0x601, data=[0x40, 0, 0x10, 0, 0, 0, 0, 0], is_extended_id=False))
        got = peer.recv(timeout=5.0)
        assert got is not None and got.arbitration_id == 0x601
    finally:
        bus.shutdown()
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=10)
        peer.shutdown()


def test_client_flooding_commands_without_reading_is_disconnected() -> None:
    """Replies are never dropped, so a client that never reads them is cut off instead; others go on."""
    with BusRig(queue_limit=16, client_buffer_bytes=4096) as rig:
        good = client(rig.port)
        flood = RawClient(rig.port, rcvbuf=4096)
        try:
            assert flood.next_reply() == "< hi >"
            flood.send("< open can0 >")
            cut_off = False
            try:
                for _ in range(2000):
                    flood.send("< echo >" * 50)
            except (ConnectionError, OSError):
                cut_off = True
            if not cut_off:
                # Everything was accepted into the socket buffers; the close shows up as EOF/reset.
                with pytest.raises((ConnectionError, OSError, AssertionError)):
                    while True:
                        flood.next_reply()
            assert rig.call(lambda: len(rig.bridge.clients)) == 1  # type: ignore[union-attr]
            recv_until(good, lambda m: m.arbitration_id == 0x080)
        finally:
            flood.close()
            good.shutdown()
