"""Conformance of servonet's SDO server and client against the ``canopen`` package (CiA 301, 7.2.4).

Peers nobody here wrote: canopen's ``RemoteNode`` SDO client talks to our
``SdoServer`` hosted by ``NodeHost`` on a python-can ``virtual`` bus with a
``WallClock``; our ``AsyncSdoClient`` talks to a ``canopen.LocalNode``'s SDO
server. Each test uses its own virtual channel.

canopen's LocalNode server (2.4) supports expedited and segmented transfers
only: it answers a block upload request with a normal initiate upload response
(the CiA 301 protocol switch, which our client follows) and aborts a block
download with 0x05040001. Both behaviours are asserted below.
"""

from __future__ import annotations

import struct
import uuid
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import can
import canopen
import canopen.objectdictionary as cod
import pytest

from fieldbus.aio import AsyncSdoClient
from fieldbus.background import BackgroundLoop
from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, Variable
from fieldbus.cia301.sdo_client import SdoClient, SdoClientError
from fieldbus.cia301.sdo_server import SdoServer, add_sdo_server_objects
from fieldbus.clock import WallClock
from fieldbus.host import NodeHost
from fieldbus.transport import PythonCanTransport

T = TypeVar("T")
NODE_ID = 0x22
DOMAIN_BYTES = bytes((i * 7 + 3) & 0xFF for i in range(5000))  # >= 4 KiB
# canopen's default response timeout (0.3 s) is tight on a loaded CI machine.
CANOPEN_RESPONSE_TIMEOUT_S = 3.0


def _channel() -> str:
    return f"sdo-peer-{uuid.uuid4().hex}"


def _canopen_network(channel: str) -> canopen.Network:
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05  # so that disconnect does not wait a second per test
    network.connect(interface="virtual", channel=channel)
    return network


def _refuse_in_operation_enabled(var: Variable, value: Any) -> None:
    raise SdoAbortError(SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE, var.ref())


def servonet_od() -> ObjectDictionary:
    od = ObjectDictionary(NODE_ID)
    add_sdo_server_objects(od, NODE_ID)
    od.add_variable(0x1000, "Device type", DataType.UNSIGNED32, access=AccessType.RO, default=0x00020192)
    od.add_variable(0x1008, "Manufacturer device name", DataType.VISIBLE_STRING,
                    access=AccessType.CONST, default="servonet CiA 402 drive")
    od.add_variable(0x2000, "u8", DataType.UNSIGNED8, default=0x11)
    od.add_variable(0x2001, "i16 limited", DataType.INTEGER16, default=-5, low_limit=-100, high_limit=100)
    od.add_variable(0x2002, "u32 write-only", DataType.UNSIGNED32, access=AccessType.WO)
    od.add_variable(0x2003, "name", DataType.VISIBLE_STRING, default="axis X")
    od.add_variable(0x2004, "firmware", DataType.DOMAIN, default=DOMAIN_BYTES)
    od.add_variable(0x2005, "r32", DataType.REAL32, default=1.5)
    od.add_variable(0x2006, "i64", DataType.INTEGER64, default=-(2**40))
    od.find(0x2001).value = -5
    hooked = od.add_variable(0x2007, "locked u16", DataType.UNSIGNED16)
    hooked.write_hooks.append(_refuse_in_operation_enabled)
    return od


class HostedServer:
    """Our SdoServer behind NodeHost + PythonCanTransport, on a WallClock in a loop thread."""

    def __init__(self, channel: str) -> None:
        self.od = servonet_od()
        self.lt = BackgroundLoop()
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.transport = PythonCanTransport(self.bus, loop=self.lt.loop)
        self.clock = WallClock()
        self.clock.attach(self.lt.loop)
        self.server = SdoServer(self.od, NODE_ID, timeout_s=2.0)
        self.host = NodeHost(self.server, self.clock, self.transport)
        self.lt.call(self.host.start)

    def close(self) -> None:
        self.lt.call(self.host.stop)
        self.transport.stop()
        self.lt.stop()
        self.bus.shutdown()


@pytest.fixture
def served() -> Iterator[tuple[HostedServer, canopen.RemoteNode]]:
    """canopen RemoteNode (client) and our hosted SdoServer on one fresh virtual channel."""
    channel = _channel()
    hosted = HostedServer(channel)
    network = _canopen_network(channel)
    node = canopen.RemoteNode(NODE_ID, canopen.ObjectDictionary())
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = CANOPEN_RESPONSE_TIMEOUT_S
    try:
        yield hosted, node
    finally:
        network.disconnect()
        hosted.close()


# --- canopen's client against our server ---------------------------------------------


def test_7_2_4_3_6_expedited_upload_read_by_canopen(served: tuple[HostedServer, canopen.RemoteNode]) -> None:
    """CiA 301 7.2.4.3.6: objects of up to four bytes come back expedited."""
    _, node = served
    assert node.sdo.upload(0x1000, 0) == struct.pack("<I", 0x00020192)
    assert node.sdo.upload(0x2000, 0) == b"\x11"
    assert node.sdo.upload(0x2001, 0) == struct.pack("<h", -5)
    assert node.sdo.upload(0x2005, 0) == struct.pack("<f", 1.5)
    assert node.sdo.upload(0x1200, 1) == struct.pack("<I", 0x600 + NODE_ID)


def test_7_2_4_3_3_expedited_download_written_by_canopen(served: tuple[HostedServer, canopen.RemoteNode]) -> None:
    """CiA 301 7.2.4.3.3: expedited download stores the value in the OD."""
    hosted, node = served
    node.sdo.download(0x2000, 0, b"\x42")
    node.sdo.download(0x2001, 0, struct.pack("<h", -77))
    node.sdo.download(0x2002, 0, struct.pack("<I", 0xDEADBEEF))
    assert hosted.od.get(0x2000) == 0x42
    assert hosted.od.get(0x2001) == -77
    assert hosted.od.get(0x2002) == 0xDEADBEEF


def test_7_2_4_3_7_segmented_upload_of_string_and_domain(served: tuple[HostedServer, canopen.RemoteNode]) -> None:
    """CiA 301 7.2.4.3.7: segmented upload of a VISIBLE_STRING, INTEGER64 and a 5000-byte DOMAIN."""
    _, node = served
    assert node.sdo.upload(0x1008, 0) == b"servonet CiA 402 drive"
    assert node.sdo.upload(0x2006, 0) == struct.pack("<q", -(2**40))
    assert node.sdo.upload(0x2004, 0) == DOMAIN_BYTES


def test_7_2_4_3_4_segmented_download_of_string_and_domain(served: tuple[HostedServer, canopen.RemoteNode]) -> None:
    """CiA 301 7.2.4.3.4: segmented download; a DOMAIN and a VISIBLE_STRING take any length."""
    hosted, node = served
    blob = bytes(range(256)) * 17
    node.sdo.download(0x2004, 0, blob)
    node.sdo.download(0x2003, 0, b"gantry axis Y1, left")
    node.sdo.download(0x2000, 0, b"\x05", force_segment=True)
    assert hosted.od.get(0x2004) == blob
    assert hosted.od.get(0x2003) == "gantry axis Y1, left"
    assert hosted.od.get(0x2000) == 5


def test_7_2_4_3_12_block_upload_read_by_canopen(served: tuple[HostedServer, canopen.RemoteNode]) -> None:
    """CiA 301 7.2.4.3.12-15: block upload with CRC of a 5000-byte DOMAIN (715 segments, six sub-blocks)."""
    _, node = served
    with node.sdo.open(0x2004, 0, "rb", block_transfer=True) as f:
        data = f.read()
    assert data == DOMAIN_BYTES
    with node.sdo.open(0x2003, 0, "rb", block_transfer=True, request_crc_support=False) as f:
        assert f.read() == b"axis X"


def test_7_2_4_3_9_block_download_written_by_canopen(served: tuple[HostedServer, canopen.RemoteNode]) -> None:
    """CiA 301 7.2.4.3.9-11: block download with CRC, written to the OD only when complete."""
    hosted, node = served
    blob = bytes((3 * i) & 0xFF for i in range(6001))
    with node.sdo.open(0x2004, 0, "wb", block_transfer=True, size=len(blob)) as f:
        f.write(blob)
    assert hosted.od.get(0x2004) == blob
    with node.sdo.open(0x2003, 0, "wb", block_transfer=True, size=14) as f:
        f.write(b"block-written!")
    assert hosted.od.get(0x2003) == "block-written!"


@pytest.mark.parametrize(
    ("action", "code"),
    [
        (lambda n: n.sdo.upload(0x3000, 0), 0x06020000),
        (lambda n: n.sdo.upload(0x1200, 7), 0x06090011),
        (lambda n: n.sdo.download(0x1000, 0, b"\x00\x00\x00\x00"), 0x06010002),
        (lambda n: n.sdo.upload(0x2002, 0), 0x06010001),
        (lambda n: n.sdo.download(0x2000, 0, b"\x01\x02"), 0x06070012),
        (lambda n: n.sdo.download(0x2006, 0, b"\x01\x02"), 0x06070013),
        (lambda n: n.sdo.download(0x2001, 0, struct.pack("<h", 101)), 0x06090031),
        (lambda n: n.sdo.download(0x2001, 0, struct.pack("<h", -101)), 0x06090032),
        (lambda n: n.sdo.download(0x2007, 0, b"\x01\x00"), 0x08000022),
    ],
    ids=["0x06020000", "0x06090011", "0x06010002", "0x06010001", "0x06070012", "0x06070013",
         "0x06090031", "0x06090032", "0x08000022"],
)
def test_7_2_4_3_17_abort_codes_seen_by_canopen(
    served: tuple[HostedServer, canopen.RemoteNode], action: Callable[[canopen.RemoteNode], Any], code: int
) -> None:
    """CiA 301 7.2.4.3.17, table 22: canopen's client receives the abort code our server sends."""
    hosted, node = served
    with pytest.raises(canopen.SdoAbortedError) as exc:
        action(node)
    assert exc.value.code == code
    # the refused value was not stored, and the server is idle again and answers
    assert hosted.od.get(0x2000) == 0x11
    assert node.sdo.upload(0x2000, 0) == b"\x11"


# --- our client against canopen's LocalNode server -------------------------------------


class LocalNodePeer:
    """canopen LocalNode (server) and our AsyncSdoClient on one virtual channel."""

    def __init__(self) -> None:
        channel = _channel()
        self.network = _canopen_network(channel)
        od = canopen.ObjectDictionary()
        for index, name, dtype, default in [
            (0x2000, "u16", cod.UNSIGNED16, 0x1234),
            (0x2001, "name", cod.VISIBLE_STRING, "canopen LocalNode"),
            (0x2002, "blob", cod.DOMAIN, b""),
            (0x2003, "read-only u8", cod.UNSIGNED8, 7),
        ]:
            var = cod.ODVariable(name, index, 0)
            var.data_type = dtype
            var.access_type = "ro" if index == 0x2003 else "rw"
            var.default = default
            od.add_object(var)
        self.node = canopen.LocalNode(NODE_ID, od)
        self.network.add_node(self.node)
        self.node.set_data(0x2002, 0, DOMAIN_BYTES)
        self.lt = BackgroundLoop()
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.transport = PythonCanTransport(self.bus, loop=self.lt.loop)
        self.clock = WallClock()
        self.clock.attach(self.lt.loop)
        self.client = AsyncSdoClient(SdoClient(NODE_ID, timeout_s=2.0), self.transport.send, self.clock)
        self.transport.add_receiver(self.client.on_frame)

    def close(self) -> None:
        self.network.disconnect()
        self.transport.stop()
        self.lt.stop()
        self.bus.shutdown()


@pytest.fixture
def local_node() -> Iterator[LocalNodePeer]:
    peer = LocalNodePeer()
    try:
        yield peer
    finally:
        peer.close()


def test_7_2_4_3_3_expedited_transfers_with_canopen_local_node(local_node: LocalNodePeer) -> None:
    """CiA 301 7.2.4.3.3/.6: our client's expedited upload and download against canopen's server."""
    peer = local_node
    assert peer.lt.run(peer.client.upload(0x2000, 0)) == struct.pack("<H", 0x1234)
    peer.lt.run(peer.client.download(0x2000, 0, struct.pack("<H", 0xBEEF)))
    assert peer.node.get_data(0x2000, 0) == struct.pack("<H", 0xBEEF)


def test_7_2_4_3_4_segmented_transfers_with_canopen_local_node(local_node: LocalNodePeer) -> None:
    """CiA 301 7.2.4.3.4/.7: segmented upload of a 5000-byte DOMAIN and segmented downloads."""
    peer = local_node
    assert peer.lt.run(peer.client.upload(0x2002, 0)) == DOMAIN_BYTES
    peer.lt.run(peer.client.download(0x2001, 0, b"written by servonet"))
    assert peer.node.get_data(0x2001, 0) == b"written by servonet"
    peer.lt.run(peer.client.download(0x2000, 0, b"\x01\x02", force_segmented=True))
    assert peer.node.get_data(0x2000, 0) == b"\x01\x02"


def test_7_2_4_3_12_block_upload_falls_back_to_segmented_with_local_node(local_node: LocalNodePeer) -> None:
    """CiA 301 7.2.4.3.12: canopen's LocalNode answers a block upload with a normal upload
    response; our client follows that protocol switch and still gets the data."""
    peer = local_node
    assert peer.lt.run(peer.client.upload(0x2002, 0, block=True)) == DOMAIN_BYTES
    assert peer.lt.run(peer.client.upload(0x2000, 0, block=True)) == struct.pack("<H", 0x1234)


def test_7_2_4_3_9_block_download_refused_by_local_node(local_node: LocalNodePeer) -> None:
    """canopen's LocalNode does not implement block download and aborts it with 0x05040001."""
    peer = local_node
    with pytest.raises(SdoClientError) as exc:
        peer.lt.run(peer.client.download(0x2002, 0, b"x" * 100, block=True))
    assert exc.value.code == SdoAbortCode.COMMAND_SPECIFIER_INVALID


def test_7_2_4_3_17_abort_from_local_node_reaches_our_client(local_node: LocalNodePeer) -> None:
    """CiA 301 7.2.4.3.17: a server abort becomes SdoClientError with its code, naming the object."""
    peer = local_node
    with pytest.raises(SdoClientError) as exc:
        peer.lt.run(peer.client.upload(0x3000, 0))
    assert exc.value.code == SdoAbortCode.OBJECT_DOES_NOT_EXIST
    assert "0x3000:00" in str(exc.value)
    with pytest.raises(SdoClientError) as exc:
        peer.lt.run(peer.client.download(0x2003, 0, b"\x01"))
    assert exc.value.code == SdoAbortCode.WRITE_OF_READ_ONLY
    # the channel is usable afterwards
    assert peer.lt.run(peer.client.upload(0x2000, 0)) == struct.pack("<H", 0x1234)
