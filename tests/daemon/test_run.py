"""``servonet run`` end to end: a real process, python-can's socketcand client, mosquitto, signals.

Each daemon is a subprocess of ``.venv/bin/servonet run`` on the shipped gantry (homing
by method 37, so it is ready at once); the clients are the real ones a user would attach.
"""

from __future__ import annotations

import asyncio
import json
import re
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import aiomqtt
import can
import canopen
from daemon_kit import MACHINE, SERVONET, DaemonProcess, MqttProbe, free_port, machine_file

from fieldbus.trace.rotation import FLUSH_INTERVAL_S
from servonetd.mqtt import COMMANDS_DISABLED

DEVICE_TYPE_402_SERVO = 0x0002_0192  # CiA 301 0x1000 of a CiA 402 servo drive
NODE_IDS = {"X1": 1, "X2": 2, "Y": 3}


def _socketcand(port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")


def _recv_until(bus: can.BusABC, pred: Callable[[can.Message], bool], timeout_s: float = 5.0) -> can.Message:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(0.2)
        if msg is not None and pred(msg):
            return msg
    raise AssertionError(f"no matching frame within {timeout_s} s")


def _read_trace(path: Path) -> list[can.Message]:
    return list(can.CanutilsLogReader(str(path)))


def _tpdo1(msg: can.Message) -> tuple[int, int]:
    """Statusword 0x6041 and position actual value 0x6064 of a default TPDO1."""
    sw, pos, _ = struct.unpack_from("<Hih", bytes(msg.data))
    return sw, pos


def _tpdo1_positions(frames: list[can.Message], node_id: int) -> list[int]:
    return [struct.unpack_from("<Hih", bytes(m.data))[1] for m in frames
            if m.arbitration_id == 0x180 + node_id and len(m.data) == 8]


# --- socketcand ------------------------------------------------------------------------------------
def test_socketcand_client_sees_sync_and_tpdos_and_gets_sdo_answer_cia301_0x1000(
        tmp_path: Path, daemons: Callable[..., DaemonProcess]) -> None:
    """A python-can socketcand client on the daemon: SYNC (0x080) and TPDO1 (0x181..0x183)
    arrive, and an expedited SDO upload of 0x1000 (CiA 301 7.2.4.3.3, 0x601 ``40 00 10 00``)
    is answered by node 1 on 0x581 with the CiA 402 device type."""
    port = free_port()
    d = daemons("--config", str(machine_file(tmp_path)), "--quiet", "--socketcand-port", str(port))
    d.wait_ready()
    bus = _socketcand(port)
    try:
        _recv_until(bus, lambda m: m.arbitration_id == 0x080)
        for node in NODE_IDS.values():
            tpdo = _recv_until(bus, lambda m, n=node: m.arbitration_id == 0x180 + n)
            assert len(tpdo.data) == 8
        bus.send(can.Message(arbitration_id=0x601, data=[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0],
                             is_extended_id=False))
        answer = _recv_until(bus, lambda m: m.arbitration_id == 0x581)
        assert answer.data[0] == 0x43  # expedited upload response, 4 bytes
        assert answer.data[1:4] == bytearray([0x00, 0x10, 0x00])
        assert struct.unpack_from("<I", bytes(answer.data), 4)[0] == DEVICE_TYPE_402_SERVO
    finally:
        bus.shutdown()
    assert d.terminate() == 0


# --- MQTT ------------------------------------------------------------------------------------------
def test_mqtt_telemetry_move_and_refusals(tmp_path: Path, daemons: Callable[..., DaemonProcess],
                                          broker: tuple[str, int]) -> None:
    """Telemetry arrives; a valid move is answered ok and moves X1; malformed JSON, an unknown
    axis and a target beyond the software limit 0x607D are refused, and nothing moves; a stop
    cuts a move short and leaves the machine operational, homed and holding."""
    host, port = broker
    probe = MqttProbe(host, port)
    d = daemons("--config", str(machine_file(tmp_path, mqtt_port=port)), "--quiet",
                "--no-socketcand", "--allow-commands")
    try:
        d.wait_ready()
        probe.wait_for("state", lambda s: s["state"] == "operational" and s["homed"] and s["online"])
        probe.wait_for("axis/X1", lambda a: a["homed"] and a["state"] == "operation enabled")
        x1, y = probe.position("X1"), probe.position("Y")

        for bad, why in ((b"{not json", "malformed JSON"),
                         ({"id": "u", "cmd": "move", "targets": {"Z": 0.1}}, 'unknown axis "Z"'),
                         ({"id": "l", "cmd": "move", "targets": {"X1": 0.95}}, "beyond the software limit")):
            reply = probe.command(bad)
            assert reply["ok"] is False and why in reply["error"], reply
        # 0.3 s of the machine's time after the refusals: nothing moved
        t_refused = float(probe.wait_for("axis/X1", lambda _: True, 5.0, probe.mark())["t_s"])
        later = probe.wait_for("axis/Y", lambda a: a["t_s"] >= t_refused + 0.3, 10.0, probe.mark())
        assert abs(probe.position("X1") - x1) < 20e-6 and abs(later["position_m"] - y) < 20e-6

        reply = probe.command({"id": 7, "cmd": "move", "targets": {"X1": x1 + 0.05, "Y": y + 0.02},
                               "v_max": 0.2})
        assert reply == {"id": 7, "ok": True}
        mark = probe.mark()
        probe.wait_for("axis/X1", lambda a: abs(a["position_m"] - (x1 + 0.05)) < 50e-6, 10.0, mark)
        probe.wait_for("axis/Y", lambda a: abs(a["position_m"] - (y + 0.02)) < 50e-6, 10.0, mark)
        probe.wait_for("state", lambda s: s["state"] == "operational", 10.0, mark)

        # stop: a long move is cut short; the machine ends operational, homed, holding. The stop
        # is done when the axes are at rest: from the instant the machine says so (its own
        # clock, t_s), every X1 sample over the next 0.3 s of machine time is one position
        # (within a few counts of a resting encoder), whatever the host's speed.
        assert probe.command({"id": 8, "cmd": "move", "targets": {"X1": 0.7}, "v_max": 0.2})["ok"]
        probe.wait_for("axis/X1", lambda a: a["position_m"] > x1 + 0.1, 10.0, probe.mark())
        mark = probe.mark()
        assert probe.command({"id": 9, "cmd": "stop"}) == {"id": 9, "ok": True}
        done = probe.wait_for("state", lambda s: s["state"] == "operational" and s["homed"], 10.0, mark)
        t_done = float(done["t_s"])
        probe.wait_for("axis/X1", lambda a: a["t_s"] >= t_done + 0.3, 10.0, mark)
        after = [a["position_m"] for a in probe.on("axis/X1") if t_done <= a["t_s"] <= t_done + 0.3]
        assert after and x1 + 0.1 < after[0] < 0.7 - 0.01
        assert max(after) - min(after) < 5e-6, (min(after), max(after))
    finally:
        probe.close()
    assert d.terminate() == 0


def test_mqtt_commands_refused_without_allow_commands(
        tmp_path: Path, daemons: Callable[..., DaemonProcess], broker: tuple[str, int]) -> None:
    host, port = broker
    probe = MqttProbe(host, port)
    d = daemons("--config", str(machine_file(tmp_path, mqtt_port=port)), "--quiet", "--no-socketcand")
    try:
        d.wait_ready()
        probe.wait_for("state", lambda s: s["state"] == "operational" and s["online"])
        probe.wait_for("axis/X1", lambda a: a["homed"])
        x1 = probe.position("X1")
        reply = probe.command({"id": "m", "cmd": "move", "targets": {"X1": x1 + 0.05}})
        assert reply == {"id": "m", "ok": False, "error": COMMANDS_DISABLED}
        time.sleep(0.5)
        assert abs(probe.position("X1") - x1) < 20e-6
    finally:
        probe.close()
    assert d.terminate() == 0


# --- signals and the trace ------------------------------------------------------------------------
def test_sigterm_during_move_stops_at_rest_then_nmt_stop_in_trace(
        tmp_path: Path, daemons: Callable[..., DaemonProcess], broker: tuple[str, int]) -> None:
    """SIGTERM in the middle of a move: exit 0; the candump trace reads with can-utils'
    log2long and python-can; every axis's TPDO1 (0x180 + node) shows it at rest, within
    3 um, over its last five cycles in operation enabled (the move quick-stopped, CiA 402
    transition 11, then held), then switched off; and the NMT stop ``000#0200`` (CiA 301
    7.2.8.3.1) follows."""
    host, port = broker
    trace = tmp_path / "bus.log"
    probe = MqttProbe(host, port)
    d = daemons("--config", str(machine_file(tmp_path, mqtt_port=port)), "--quiet", "--no-socketcand",
                "--allow-commands", "--trace", str(trace))
    try:
        d.wait_ready()
        probe.wait_for("axis/X1", lambda a: a["homed"])
        x1 = probe.position("X1")
        assert probe.command({"id": 1, "cmd": "move", "targets": {"X1": x1 + 0.3}, "v_max": 0.3})["ok"]
        probe.wait_for("axis/X1", lambda a: abs(a["position_m"] - x1) > 0.03, start=probe.mark())
        assert d.terminate() == 0
    finally:
        probe.close()
    assert "machine stopped" in d.output

    log2long = subprocess.run(["log2long"], stdin=trace.open("rb"), capture_output=True, timeout=30)
    assert log2long.returncode == 0
    lines = log2long.stdout.decode().splitlines()
    frames = _read_trace(trace)
    assert len(lines) == len(frames) > 1000

    nmt = [i for i, m in enumerate(frames) if m.arbitration_id == 0 and bytes(m.data) == b"\x02\x00"]
    assert nmt, "no NMT stop (000#0200) in the trace"
    before_stop = frames[:nmt[-1]]
    for name, node in NODE_IDS.items():
        tpdos = [_tpdo1(m) for m in before_stop if m.arbitration_id == 0x180 + node]
        enabled = [k for k, (sw, _) in enumerate(tpdos) if sw & 0x6F == 0x27]  # operation enabled
        assert enabled, f"{name} never in operation enabled"
        held = [pos for _, pos in tpdos[enabled[-1] - 4: enabled[-1] + 1]]
        # at rest before the power stage went off: within 3 counts (3 um) over the last five
        # cycles in operation enabled, under 0.6 mm/s against the 300 mm/s of the move (the
        # last of them already under the quick stop, which lets the beam's preload act) ...
        assert max(held) - min(held) <= 3, f"{name} moving when switched off: {held}"
        # ... then switched off (not in operation enabled, quick stop done), the mechanics
        # barely settle (a gantry beam relaxing without its motors' holding force)
        sw_last, pos_last = tpdos[-1]
        assert sw_last & 0x6F != 0x27 and sw_last & 0x6F != 0x07, hex(sw_last)
        assert abs(pos_last - held[-1]) <= 50, (name, held[-1], pos_last)
    # X1 was stopped on its way, short of the target
    final_x1 = _tpdo1_positions(before_stop, NODE_IDS["X1"])[-1] / 1e6
    assert x1 + 0.03 < final_x1 < x1 + 0.3 - 1e-3


def test_sigkill_leaves_a_trace_readable_to_within_the_flush_bound(
        tmp_path: Path, daemons: Callable[..., DaemonProcess]) -> None:
    """SIGKILL: the trace reads to its last complete line, and its last frame is at most the
    flush bound (100 ms, or 100 frames, whichever comes first) older than the kill."""
    trace = tmp_path / "bus.log"
    d = daemons("--config", str(machine_file(tmp_path)), "--quiet", "--no-socketcand",
                "--trace", str(trace))
    d.wait_ready()
    time.sleep(1.0)
    killed_at = time.time()
    assert d.signal(signal.SIGKILL) == -signal.SIGKILL
    text = trace.read_text()
    complete = text[: text.rfind("\n") + 1]
    cut = tmp_path / "complete.log"
    cut.write_text(complete)
    frames = _read_trace(cut)
    assert len(frames) > 500
    # 50 ms of slack for the loop being preempted around the kill on a busy host
    assert frames[-1].timestamp > killed_at - FLUSH_INTERVAL_S - 0.05


# --- drives only: an external master ------------------------------------------------------------------
def test_drives_only_answers_the_canopen_package_over_socketcand(
        tmp_path: Path, daemons: Callable[..., DaemonProcess]) -> None:
    """``--drives-only``: no master of ours (no SYNC); the ``canopen`` package, over python-can's
    socketcand interface, reads 0x1000 and 0x1008 of every drive by SDO."""
    port = free_port()
    d = daemons("--config", str(machine_file(tmp_path)), "--quiet", "--drives-only",
                "--socketcand-port", str(port))
    d.wait_ready()
    network = canopen.Network()
    network.connect(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
    try:
        # No pause after connecting: the bridge holds what comes during its handshake (issue 12).
        for name, node_id in NODE_IDS.items():
            node = network.add_node(node_id, canopen.objectdictionary.ObjectDictionary())
            # canopen's 0.3 s default is a wall-clock verdict on the host's speed, not the drive's.
            node.sdo.RESPONSE_TIMEOUT = 10.0
            assert int.from_bytes(node.sdo.upload(0x1000, 0), "little") == DEVICE_TYPE_402_SERVO
            assert name in node.sdo.upload(0x1008, 0).decode()
    finally:
        network.disconnect()
    assert d.terminate() == 0
    assert "FAULT" not in d.output


# --- bad configuration ------------------------------------------------------------------------------
def test_bad_config_exits_2_naming_the_key(tmp_path: Path) -> None:
    path = machine_file(tmp_path, axes__X1__nod_id=1)
    result = subprocess.run([SERVONET, "run", "--config", str(path), "--quiet"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "axes.X1.nod_id" in result.stderr and "node_id" in result.stderr


SUBSCRIBERS = """
import json, signal, sys, threading
import paho.mqtt.client as paho
host, port, topic = sys.argv[1], int(sys.argv[2]), sys.argv[3]
counts = [0] * 10
done = threading.Event()
signal.signal(signal.SIGINT, lambda *_: done.set())
clients = []
for k in range(10):
    c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"dashboard{k}")
    c.on_message = lambda _c, _u, _m, k=k: counts.__setitem__(k, counts[k] + 1)
    c.connect(host, port)
    c.subscribe(topic, qos=0)
    c.loop_start()
    clients.append(c)
print("subscribed", flush=True)
done.wait()
for c in clients:
    c.loop_stop()
print(json.dumps(counts), flush=True)
"""


# --- load --------------------------------------------------------------------------------------------
def test_ten_subscribers_and_commands_at_50_hz_every_command_answered(
        tmp_path: Path, daemons: Callable[..., DaemonProcess], broker: tuple[str, int]) -> None:
    """Ten subscribers to every topic while 200 commands arrive at 50 Hz (4 s; each refused,
    by the parser or the machine, so nothing moves): each gets its reply, and the load
    causes no overruns: their rate in that span (from the daemon's status
    lines) is that of the idle machine before it, within 3 % of the cycles (the margin for a
    shared host that preempts the loop now and then)."""
    host, port = broker
    d = daemons("--config", str(machine_file(tmp_path, mqtt_port=port)), "--quiet", "--no-socketcand",
                "--allow-commands")
    d.wait_ready()
    n_commands = 200

    async def commands() -> dict[int, dict]:
        base = f"servonet/{MACHINE}"
        replies: dict[int, dict] = {}
        async with aiomqtt.Client(host, port, identifier="commander") as c:
            await c.subscribe(f"{base}/reply", qos=1)

            async def collect() -> None:
                async for m in c.messages:
                    doc = json.loads(m.payload)  # type: ignore[arg-type]
                    replies[doc["id"]] = doc
                    if len(replies) == n_commands:
                        return

            collector = asyncio.create_task(collect())
            t0 = time.monotonic()
            for k in range(n_commands):
                # answered, refused by the parser or by the machine, moving nothing: the load is
                # the MQTT traffic, not the motion it would cause
                command = ({"id": k, "cmd": "move", "targets": {"X1": 0.95}} if k % 2 else
                           {"id": k, "cmd": "reset"})
                await c.publish(f"{base}/cmd", json.dumps(command), qos=1)
                await asyncio.sleep(max(0.0, t0 + (k + 1) / 50 - time.monotonic()))
            await asyncio.wait_for(collector, 15)
        return replies

    def overruns_cycles() -> tuple[int, int]:
        line = [ln for ln in d.lines if "status: machine" in ln][-1]
        m = re.search(r"cycles=(\d+) overruns=(\d+)", line)
        assert m is not None
        return int(m.group(1)), int(m.group(2))

    d.wait_line(lambda ln: "status: machine" in ln)
    ca, oa = overruns_cycles()
    time.sleep(4.0)
    c0, o0 = overruns_cycles()  # the idle machine's own rate on this host: the baseline
    # the ten subscribers live in a process of their own, as a dashboard's would
    subscribers = subprocess.Popen([sys.executable, "-c", SUBSCRIBERS, host, str(port),
                                    f"servonet/{MACHINE}/#"], stdout=subprocess.PIPE, text=True)
    try:
        assert subscribers.stdout is not None
        assert subscribers.stdout.readline().strip() == "subscribed"
        replies = asyncio.run(commands())
        time.sleep(1.2)
    finally:
        subscribers.send_signal(signal.SIGINT)
        out, _ = subscribers.communicate(timeout=10)
    c1, o1 = overruns_cycles()
    received = json.loads(out.strip().splitlines()[-1])
    assert sorted(replies) == list(range(n_commands))
    assert all(not r["ok"] and ("software limit" in r["error"] or "nothing to reset" in r["error"])
               for r in replies.values())
    assert len(received) == 10 and min(received) > 200 + 3 * 20 * 4  # commands, replies, telemetry
    # no overruns caused: the rate under load is that of the idle machine on this host
    base_rate, load_rate = (o0 - oa) / (c0 - ca), (o1 - o0) / (c1 - c0)
    assert load_rate <= base_rate + 0.03, (c0 - ca, o0 - oa, c1 - c0, o1 - o0)
    assert d.terminate() == 0
