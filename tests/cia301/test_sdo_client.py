"""SdoClient and ``fieldbus.aio.AsyncSdoClient`` (CiA 301, 7.2.4), against our SdoServer and against crafted responses.

Pure: frames are passed by hand (or on a SimClock); no bus, no threads.
"""

from __future__ import annotations

import asyncio
import struct
from collections.abc import Callable

import can
import pytest

from fieldbus.aio import AsyncSdoClient
from fieldbus.cia301.abort import SdoAbortCode
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.sdo_client import (
    SdoClient,
    SdoClientError,
    SdoTransferAborted,
    SdoTransferDone,
)
from fieldbus.cia301.sdo_server import SdoServer, add_sdo_server_objects, sdo_crc
from fieldbus.cia301.service import Event, frame
from fieldbus.clock import SimClock

NODE = 9
RX = 0x600 + NODE  # server's receive COB-ID, our client's transmit
TX = 0x580 + NODE
DOMAIN = bytes((i * 31) & 0xFF for i in range(3000))


def make_od() -> ObjectDictionary:
    od = ObjectDictionary(NODE)
    add_sdo_server_objects(od, NODE)
    od.add_variable(0x1000, "Device type", DataType.UNSIGNED32, access=AccessType.RO, default=0x00020192)
    od.add_variable(0x2000, "u8", DataType.UNSIGNED8, default=3)
    od.add_variable(0x2003, "name", DataType.VISIBLE_STRING, default="hello world")
    od.add_variable(0x2004, "domain", DataType.DOMAIN, default=DOMAIN)
    return od


Drop = Callable[[int, can.Message], bool]


def loop(client: SdoClient, server: SdoServer, frames: list[can.Message], drop: Drop | None = None) -> list[Event]:
    """Deliver frames both ways until the conversation ends; ``drop(n, msg)`` loses the n-th frame."""
    n = 0
    while frames:
        nxt: list[can.Message] = []
        for msg in frames:
            n += 1
            if drop is not None and drop(n, msg):
                continue
            if msg.arbitration_id == RX:
                nxt += server.on_frame(msg, 0)
            else:
                nxt += client.on_frame(msg, 0)
        frames = nxt
    return client.drain_events()


@pytest.fixture
def od() -> ObjectDictionary:
    return make_od()


@pytest.fixture
def pair(od: ObjectDictionary) -> tuple[SdoClient, SdoServer]:
    return SdoClient(NODE, block_size=16), SdoServer(od, NODE)


def done(events: list[Event]) -> SdoTransferDone:
    assert len(events) == 1 and isinstance(events[0], SdoTransferDone), events
    return events[0]


def resp(data: bytes) -> can.Message:
    return frame(TX, data.ljust(8, b"\x00"))


def sent(frames: list[can.Message]) -> list[bytes]:
    for m in frames:
        assert m.arbitration_id == RX and m.dlc == 8
    return [bytes(m.data) for m in frames]


def abort_code(data: bytes) -> int:
    assert data[0] == 0x80
    return struct.unpack_from("<I", data, 4)[0]


# --- every transfer type, both ways, against our server ----------------------------------


@pytest.mark.parametrize("block", [False, True], ids=["normal", "block"])
def test_7_2_4_3_upload_expedited_segmented_and_block(pair: tuple[SdoClient, SdoServer], block: bool) -> None:
    client, server = pair
    assert done(loop(client, server, client.upload(0x1000, 0, 0, block=block))).data == struct.pack("<I", 0x00020192)
    assert done(loop(client, server, client.upload(0x2003, 0, 0, block=block))).data == b"hello world"
    ev = done(loop(client, server, client.upload(0x2004, 0, 0, block=block)))
    assert ev.data == DOMAIN and ev.upload and (ev.index, ev.subindex) == (0x2004, 0)


@pytest.mark.parametrize(
    ("kw", "first_cmd"),
    [({}, 0x21), ({"force_segmented": True}, 0x21), ({"block": True}, 0xC6)],
    ids=["segmented", "forced-segmented", "block"],
)
def test_7_2_4_3_download_segmented_and_block(
    od: ObjectDictionary, pair: tuple[SdoClient, SdoServer], kw: dict[str, bool], first_cmd: int
) -> None:
    client, server = pair
    blob = bytes(range(256)) * 9 + b"xyz"
    frames = client.download(0x2004, 0, blob, 0, **kw)
    assert sent(frames)[0][0] == first_cmd
    assert not done(loop(client, server, frames)).upload
    assert od.get(0x2004) == blob
    done(loop(client, server, client.download(0x2003, 0, b"", 0, **kw)))
    assert od.get(0x2003) == ""


def test_7_2_4_3_3_expedited_download(od: ObjectDictionary, pair: tuple[SdoClient, SdoServer]) -> None:
    client, server = pair
    frames = client.download(0x2000, 0, b"\x2A", 0)
    assert sent(frames) == [struct.pack("<BHB", 0x2F, 0x2000, 0) + b"\x2A\x00\x00\x00"]
    done(loop(client, server, frames))
    assert od.get(0x2000) == 42
    done(loop(client, server, client.download(0x2000, 0, b"\x07", 0, force_segmented=True)))
    assert od.get(0x2000) == 7


def test_7_2_4_3_12_client_follows_protocol_switch(od: ObjectDictionary) -> None:
    """With pst set, a server may answer a block upload request with a normal upload."""
    client, server = SdoClient(NODE, protocol_switch_threshold=32), SdoServer(od, NODE)
    frames = client.upload(0x2003, 0, 0, block=True)
    assert sent(frames)[0][5] == 32
    assert done(loop(client, server, frames)).data == b"hello world"
    assert done(loop(client, server, client.upload(0x2000, 0, 0, block=True))).data == b"\x03"
    assert done(loop(client, server, client.upload(0x2004, 0, 0, block=True))).data == DOMAIN


# --- retransmission ----------------------------------------------------------------------


def test_7_2_4_3_13_block_upload_retransmission_after_lost_segment(pair: tuple[SdoClient, SdoServer]) -> None:
    """The client acks the last segment received in order; the server resends from there."""
    client, server = pair
    lost: list[int] = []

    def drop(n: int, msg: can.Message) -> bool:
        if msg.arbitration_id == TX and n == 10 and not lost:
            lost.append(n)
            return True
        return False

    acks: list[bytes] = []
    orig = server.on_frame

    def spy(msg: can.Message, now_ns: int) -> list[can.Message]:
        if msg.data[0] == 0xA2:
            acks.append(bytes(msg.data))
        return orig(msg, now_ns)

    server.on_frame = spy  # type: ignore[method-assign]
    assert done(loop(client, server, client.upload(0x2004, 0, 0, block=True), drop)).data == DOMAIN
    assert lost and acks[0][1] < 16  # the first ack reported a short sub-block


def test_7_2_4_3_10_block_download_retransmission_after_lost_segment(
    od: ObjectDictionary, pair: tuple[SdoClient, SdoServer]
) -> None:
    client, server = pair
    server.block_size = 16
    blob = bytes(range(200)) * 3
    state = {"dropped": False}

    def drop(n: int, msg: can.Message) -> bool:
        if msg.arbitration_id == RX and msg.data[0] == 0x05 and not state["dropped"]:
            state["dropped"] = True
            return True
        return False

    done(loop(client, server, client.download(0x2004, 0, blob, 0, block=True), drop))
    assert state["dropped"] and od.get(0x2004) == blob


# --- errors seen by the client -----------------------------------------------------------


def test_7_2_4_3_17_server_abort_is_reported_with_its_code(pair: tuple[SdoClient, SdoServer]) -> None:
    client, server = pair
    events = loop(client, server, client.upload(0x3000, 0, 0))
    assert events == [SdoTransferAborted(NODE, 0x3000, 0, True, 0x06020000, by_server=True)]
    events = loop(client, server, client.download(0x1000, 0, b"\0\0\0\0", 0))
    assert isinstance(events[0], SdoTransferAborted) and events[0].code == 0x06010002
    assert not client.busy


def test_0x05030000_client_aborts_on_toggle_error_in_upload() -> None:
    client = SdoClient(NODE)
    client.upload(0x2004, 0, 0)
    assert sent(client.on_frame(resp(struct.pack("<BHBI", 0x41, 0x2004, 0, 20)), 0)) == [b"\x60" + bytes(7)]
    out = sent(client.on_frame(resp(b"\x10abcdefg"), 0))  # toggle 1 where 0 was due
    assert abort_code(out[0]) == 0x05030000
    (ev,) = client.drain_events()
    assert isinstance(ev, SdoTransferAborted) and ev.code == 0x05030000 and not ev.by_server


def test_0x05030000_client_aborts_on_toggle_error_in_download() -> None:
    client = SdoClient(NODE)
    client.download(0x2004, 0, b"x" * 20, 0)
    client.on_frame(resp(struct.pack("<BHB", 0x60, 0x2004, 0)), 0)
    out = sent(client.on_frame(resp(b"\x30"), 0))
    assert abort_code(out[0]) == 0x05030000


def test_0x05040004_client_aborts_on_block_upload_crc_error() -> None:
    client = SdoClient(NODE)
    client.upload(0x2004, 0, 0, block=True)
    data = b"0123456789"
    assert sent(client.on_frame(resp(struct.pack("<BHBI", 0xC6, 0x2004, 0, 10)), 0)) == [b"\xA3" + bytes(7)]
    assert client.on_frame(resp(b"\x01" + data[:7]), 0) == []
    assert sent(client.on_frame(resp(b"\x82" + data[7:]), 0)) == [bytes([0xA2, 2, 127]) + bytes(5)]
    bad = struct.pack("<BH", 0xC1 | 4 << 2, sdo_crc(data) ^ 0xFFFF)
    out = sent(client.on_frame(resp(bad), 0))
    assert abort_code(out[0]) == 0x05040004


def test_0x05040001_client_aborts_on_unexpected_response() -> None:
    client = SdoClient(NODE)
    client.upload(0x2000, 0, 0)
    out = sent(client.on_frame(resp(struct.pack("<BHB", 0x60, 0x2000, 0)), 0))  # a download response
    assert abort_code(out[0]) == 0x05040001


def test_0x05040002_client_aborts_on_invalid_block_size_from_server() -> None:
    client = SdoClient(NODE)
    client.download(0x2004, 0, b"x" * 20, 0, block=True)
    out = sent(client.on_frame(resp(struct.pack("<BHBB", 0xA4, 0x2004, 0, 0)), 0))
    assert abort_code(out[0]) == 0x05040002


def test_0x05040003_client_aborts_on_ack_beyond_segments_sent() -> None:
    client = SdoClient(NODE)
    client.download(0x2004, 0, b"x" * 20, 0, block=True)
    segs = sent(client.on_frame(resp(struct.pack("<BHBB", 0xA4, 0x2004, 0, 10)), 0))
    assert [s[0] for s in segs] == [1, 2, 0x83]
    out = sent(client.on_frame(resp(bytes([0xA2, 4, 10])), 0))
    assert abort_code(out[0]) == 0x05040003


def test_0x06070010_client_checks_indicated_size_of_upload() -> None:
    client = SdoClient(NODE)
    client.upload(0x2004, 0, 0)
    client.on_frame(resp(struct.pack("<BHBI", 0x41, 0x2004, 0, 10)), 0)
    out = sent(client.on_frame(resp(bytes([0x01 | 4 << 1]) + b"abc"), 0))
    assert abort_code(out[0]) == 0x06070010


def test_0x05040000_client_timeout_sends_abort() -> None:
    client = SdoClient(NODE, timeout_s=0.5)
    client.upload(0x2000, 0, 3_000_000_000)
    assert client.next_deadline_ns() == 3_500_000_000
    assert client.process(3_400_000_000) == []
    out = sent(client.process(3_500_000_000))
    assert abort_code(out[0]) == 0x05040000 and struct.unpack_from("<HB", out[0], 1) == (0x2000, 0)
    assert client.drain_events() == [SdoTransferAborted(NODE, 0x2000, 0, True, 0x05040000, by_server=False)]
    assert client.next_deadline_ns() is None and not client.busy


def test_client_ignores_other_cob_ids_and_short_frames() -> None:
    client = SdoClient(NODE)
    client.upload(0x2000, 0, 0)
    assert client.on_frame(frame(TX + 1, struct.pack("<BHBI", 0x4F, 0x2000, 0, 1)), 0) == []
    assert client.on_frame(frame(TX, b"\x4F\x00\x20"), 0) == []
    assert client.busy and client.drain_events() == []


def test_client_busy_is_a_user_error() -> None:
    client = SdoClient(NODE)
    client.upload(0x2000, 0, 0)
    with pytest.raises(RuntimeError, match="node 9"):
        client.download(0x2000, 0, b"\x01", 0)


# --- AsyncSdoClient on simulated time ----------------------------------------------------


def sim_link(
    clock: SimClock,
    server: SdoServer,
    latency_s: float = 0.001,
    lose: Callable[[can.Message], bool] | None = None,
) -> tuple[Callable[[can.Message], None], dict[str, AsyncSdoClient]]:
    """A send function that delivers to the server after ``latency_s`` and the answers back."""
    box: dict[str, AsyncSdoClient] = {}

    def to_client(msg: can.Message) -> None:
        box["client"].on_frame(msg)

    def deliver(msg: can.Message) -> None:
        for out in server.on_frame(msg, clock.now_ns()):
            clock.call_later(latency_s, to_client, out)

    def send(msg: can.Message) -> None:
        if lose is not None and lose(msg):
            return
        clock.call_later(latency_s, deliver, msg)

    return send, box


def test_async_client_upload_and_download_on_simclock(od: ObjectDictionary) -> None:
    clock = SimClock()
    server = SdoServer(od, NODE)
    send, box = sim_link(clock, server)
    client = box["client"] = AsyncSdoClient(SdoClient(NODE), send, clock)

    async def main() -> tuple[bytes, bytes]:
        a = await client.upload(0x2004, 0, block=True)
        await client.download(0x2003, 0, b"written async")
        b = await client.upload(0x2003, 0)
        return a, b

    a, b = clock.run(main())
    assert a == DOMAIN and b == b"written async"
    assert od.get(0x2003) == "written async"


def test_async_client_raises_sdo_client_error_on_abort(od: ObjectDictionary) -> None:
    clock = SimClock()
    send, box = sim_link(clock, SdoServer(od, NODE))
    client = box["client"] = AsyncSdoClient(SdoClient(NODE), send, clock)

    async def main() -> SdoClientError:
        with pytest.raises(SdoClientError) as exc:
            await client.download(0x1000, 0, b"\x00\x00\x00\x00")
        return exc.value

    err = clock.run(main())
    assert err.code == SdoAbortCode.WRITE_OF_READ_ONLY and "0x1000:00" in str(err) and "node 9" in str(err)


def test_0x05040000_async_client_times_out_on_simulated_time(od: ObjectDictionary) -> None:
    """No answer: after timeout_s of simulated time the client aborts and raises 0x05040000."""
    clock = SimClock()
    lost: list[bytes] = []

    def lose(msg: can.Message) -> bool:
        lost.append(bytes(msg.data))
        return True

    send, box = sim_link(clock, SdoServer(od, NODE), lose=lose)
    client = box["client"] = AsyncSdoClient(SdoClient(NODE, timeout_s=0.25), send, clock)

    async def main() -> int:
        with pytest.raises(SdoClientError) as exc:
            await client.upload(0x2000, 0)
        return exc.value.code

    assert clock.run(main()) == 0x05040000
    assert clock.now_ns() == 250_000_000
    assert abort_code(lost[-1]) == 0x05040000


def test_async_client_cancelled_by_caller_aborts_the_transfer(od: ObjectDictionary) -> None:
    """A caller's own deadline cancels the transfer: the client sends an abort and is free again."""
    clock = SimClock()
    lost: list[bytes] = []

    def lose(msg: can.Message) -> bool:
        lost.append(bytes(msg.data))
        return True

    send, box = sim_link(clock, SdoServer(od, NODE), lose=lose)
    sm = SdoClient(NODE, timeout_s=5.0)
    client = box["client"] = AsyncSdoClient(sm, send, clock)

    async def main() -> None:
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(client.upload(0x2000, 0), 0.1)

    clock.run(main())
    assert not sm.busy and sm.next_deadline_ns() is None
    assert abort_code(lost[-1]) == 0x08000000
