"""SDO upload of a 64 KiB DOMAIN: canopen's client against our SdoServer vs against canopen.LocalNode.

Run: ``python -m benchmarks.sdo_block_upload``. One run each, on python-can
``virtual`` buses (no bit-rate limit: the numbers measure protocol and
software overhead, not CAN bandwidth). Our server runs as in the daemon:
``NodeHost`` + ``PythonCanTransport`` on a ``WallClock`` in an asyncio loop
thread. canopen's LocalNode does not implement block upload (it answers a
block request with a normal upload response, which canopen's own block client
rejects), so against it the segmented upload is measured and the table says so.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
import uuid
from collections.abc import Callable

import can
import canopen
import canopen.objectdictionary as cod

from fieldbus.cia301.od import DataType, ObjectDictionary
from fieldbus.cia301.sdo_server import SdoServer, add_sdo_server_objects
from fieldbus.clock import WallClock
from fieldbus.host import NodeHost
from fieldbus.transport import PythonCanTransport

NODE_ID = 0x10
INDEX = 0x2F00
PAYLOAD = bytes((i * 131 + 7) & 0xFF for i in range(64 * 1024))


def _network(channel: str) -> canopen.Network:
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel)
    return net


def _remote(net: canopen.Network) -> canopen.RemoteNode:
    node = canopen.RemoteNode(NODE_ID, canopen.ObjectDictionary())
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 5.0
    return node


def _timed(fn: Callable[[], bytes]) -> tuple[float, bool]:
    t0 = time.perf_counter()
    data = fn()
    return time.perf_counter() - t0, data == PAYLOAD


def _block_read(node: canopen.RemoteNode) -> bytes:
    with node.sdo.open(INDEX, 0, "rb", block_transfer=True) as f:
        return f.read()


def bench_ours() -> list[tuple[str, str, float, bool]]:
    channel = f"bench-sdo-{uuid.uuid4().hex}"
    od = ObjectDictionary(NODE_ID)
    add_sdo_server_objects(od, NODE_ID)
    od.add_variable(INDEX, "blob", DataType.DOMAIN, default=PAYLOAD)
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    bus = can.Bus(interface="virtual", channel=channel)
    transport = PythonCanTransport(bus, loop=loop)
    clock = WallClock()
    clock.attach(loop)
    host = NodeHost(SdoServer(od, NODE_ID, timeout_s=5.0), clock, transport)
    loop.call_soon_threadsafe(host.start)
    net = _network(channel)
    node = _remote(net)
    rows = []
    try:
        rows.append(("servonet SdoServer", "block (CRC)", *_timed(lambda: _block_read(node))))
        rows.append(("servonet SdoServer", "segmented", *_timed(lambda: node.sdo.upload(INDEX, 0))))
    finally:
        net.disconnect()
        loop.call_soon_threadsafe(host.stop)
        transport.stop()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)
        bus.shutdown()
    return rows


def bench_local_node() -> list[tuple[str, str, float, bool]]:
    channel = f"bench-sdo-{uuid.uuid4().hex}"
    server_net = _network(channel)
    od = canopen.ObjectDictionary()
    var = cod.ODVariable("blob", INDEX, 0)
    var.data_type = cod.DOMAIN
    var.access_type = "rw"
    od.add_object(var)
    local = canopen.LocalNode(NODE_ID, od)
    server_net.add_node(local)
    local.set_data(INDEX, 0, PAYLOAD)
    client_net = _network(channel)
    node = _remote(client_net)
    rows = []
    try:
        try:
            rows.append(("canopen LocalNode", "block (CRC)", *_timed(lambda: _block_read(node))))
        except canopen.SdoCommunicationError as exc:
            rows.append(("canopen LocalNode", f"block: not supported ({exc})", float("nan"), False))
            node.sdo.abort()
        rows.append(("canopen LocalNode", "segmented", *_timed(lambda: node.sdo.upload(INDEX, 0))))
    finally:
        client_net.disconnect()
        server_net.disconnect()
    return rows


def main() -> None:
    logging.getLogger("canopen").setLevel(logging.CRITICAL)  # its expected abort of the block attempt
    rows = bench_ours() + bench_local_node()
    kib = len(PAYLOAD) / 1024
    print(f"SDO upload of a {kib:.0f} KiB DOMAIN, canopen {canopen.__version__} client, python-can virtual bus, one run")
    print(f"{'server':<20} {'protocol':<48} {'time s':>8} {'KiB/s':>9} {'data ok':>8}")
    rate: dict[tuple[str, str], float] = {}
    for server, proto, dt, ok in rows:
        r = kib / dt if dt == dt else float("nan")
        rate[(server, proto)] = r
        t = f"{dt:8.3f}" if dt == dt else f"{'-':>8}"
        k = f"{r:9.1f}" if r == r else f"{'-':>9}"
        good = ("yes" if ok else "NO") if dt == dt else "-"
        print(f"{server:<20} {proto:<48} {t} {k} {good:>8}")
    ours_block = rate[("servonet SdoServer", "block (CRC)")]
    ours_seg = rate[("servonet SdoServer", "segmented")]
    theirs_block = rate.get(("canopen LocalNode", "block (CRC)"))
    theirs_seg = rate[("canopen LocalNode", "segmented")]
    if theirs_block is not None:
        print(f"ratio block/block, servonet : LocalNode = {ours_block / theirs_block:.2f}")
    else:
        print("LocalNode cannot do block upload; comparing with its segmented upload instead:")
        print(f"ratio servonet block : LocalNode segmented = {ours_block / theirs_seg:.2f}")
    print(f"ratio segmented/segmented, servonet : LocalNode = {ours_seg / theirs_seg:.2f}")


if __name__ == "__main__":
    main()
