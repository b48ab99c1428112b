"""The MQTT bridge against a real mosquitto broker, with a toy kinematic machine behind it.

``ToyMachine`` is a test double for the daemon's machine, not for the code under test: a
few axes that run toward their targets at a limited speed when the test advances them,
and the same run-time refusals a real machine gives (not homed, in fault).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import re
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import aiomqtt
import pytest

from master.commands import (
    AxisLimits,
    Command,
    CommandError,
    Disable,
    Enable,
    Home,
    MachineState,
    Move,
    Reset,
    Stop,
)
from servonetd.mqtt import (
    COMMANDS_DISABLED,
    QOS_RELIABLE,
    RETAINED_COMMAND,
    AxisSnapshot,
    BridgeStats,
    MachineSnapshot,
    MqttBridge,
    TlsOptions,
    _Outbox,
    _Outgoing,
)

T = TypeVar("T")
MACHINE = "gantry"
BASE = f"servonet/{MACHINE}"
TEST_TIMEOUT_S = 20.0
WAIT_S = 5.0
# The load run: 10 subscribers and commands at 50 Hz. 30 s is the acceptance figure; the
# suite runs a short one (SERVONET_MQTT_LOAD_S=30 for the full run by hand).
LOAD_DURATION_S = float(os.environ.get("SERVONET_MQTT_LOAD_S", "5"))
LOAD_SUBSCRIBERS = 10
LOAD_COMMAND_RATE_HZ = 50.0
NO_DELAY = [(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)]


@dataclass
class ToyAxis:
    """An axis that moves toward its target at ``speed_m_s`` when advanced; no dynamics."""

    limits: AxisLimits
    position_m: float = 0.0
    target_m: float = 0.0
    speed_m_s: float = 0.0
    velocity_m_s: float = 0.0

    def advance(self, dt_s: float) -> None:
        error = self.target_m - self.position_m
        step = min(abs(error), self.speed_m_s * dt_s)
        self.velocity_m_s = (step / dt_s if dt_s > 0 else 0.0) * (1 if error >= 0 else -1)
        self.position_m += step if error >= 0 else -step


@dataclass
class ToyMachine:
    """A three-axis gantry test double implementing the bridge's TelemetrySource."""

    toy_axes: dict[str, ToyAxis] = field(default_factory=lambda: {
        "X1": ToyAxis(AxisLimits(-0.5, 0.5, 0.5, 2.0)),
        "X2": ToyAxis(AxisLimits(-0.5, 0.5, 0.5, 2.0)),
        "Y": ToyAxis(AxisLimits(0.0, 0.3, 0.8, 4.0)),
    })
    homed: bool = False
    enabled: bool = False
    fault: bool = False
    t_s: float = 0.0
    executed: list[Command] = field(default_factory=list)

    @property
    def axes(self) -> Mapping[str, AxisLimits]:
        return {name: axis.limits for name, axis in self.toy_axes.items()}

    @property
    def state(self) -> MachineState:
        if self.fault:
            return MachineState.FAULT
        if not self.enabled:
            return MachineState.DISABLED
        if any(a.position_m != a.target_m for a in self.toy_axes.values()):
            return MachineState.MOVING
        return MachineState.OPERATIONAL

    def positions(self) -> dict[str, float]:
        return {name: axis.position_m for name, axis in self.toy_axes.items()}

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s
        for axis in self.toy_axes.values():
            axis.advance(dt_s)

    def snapshot(self) -> MachineSnapshot:
        pds = "fault" if self.fault else "operation enabled" if self.enabled else "switch on disabled"
        axes: dict[str, AxisSnapshot] = {
            name: {"position_m": a.position_m, "velocity_m_s": a.velocity_m_s,
                   "following_error_m": 0.0, "state": pds, "homed": self.homed}
            for name, a in self.toy_axes.items()
        }
        return {"state": self.state.value, "homed": self.homed, "t_s": self.t_s, "axes": axes}

    async def execute(self, command: Command) -> None:
        self.executed.append(command)
        if self.fault and not isinstance(command, Reset):
            raise CommandError("machine in fault: reset first")
        match command:
            case Enable():
                self.enabled = True
            case Disable():
                self.enabled = False
            case Reset():
                self.fault = False
            case Home():
                if not self.enabled:
                    raise CommandError("machine disabled: enable first")
                for axis in self.toy_axes.values():
                    axis.position_m = axis.target_m = 0.0
                self.homed = True
            case Move():
                if not self.homed:
                    raise CommandError("machine not homed: send home first")
                for name, target in command.targets_m.items():
                    axis = self.toy_axes[name]
                    axis.target_m = target
                    axis.speed_m_s = min(command.v_max_m_s or math.inf, axis.limits.max_velocity_m_s)
            case Stop():
                for axis in self.toy_axes.values():
                    axis.target_m = axis.position_m


def homed_machine() -> ToyMachine:
    return ToyMachine(enabled=True, homed=True)


def run(coro: Awaitable[T], timeout_s: float = TEST_TIMEOUT_S) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


class Listener:
    """A separate aiomqtt client that records what arrives on the bridge's topics."""

    def __init__(self, client: aiomqtt.Client) -> None:
        self.client = client
        self.messages: list[aiomqtt.Message] = []
        self._new = asyncio.Event()
        self._task = asyncio.create_task(self._collect())

    async def _collect(self) -> None:
        async for message in self.client.messages:
            self.messages.append(message)
            self._new.set()

    async def wait_for(
        self, predicate: Callable[[aiomqtt.Message], bool], timeout_s: float = WAIT_S
    ) -> aiomqtt.Message:
        async def search() -> aiomqtt.Message:
            seen = 0
            while True:
                for message in self.messages[seen:]:
                    if predicate(message):
                        return message
                seen = len(self.messages)
                self._new.clear()
                await self._new.wait()

        return await asyncio.wait_for(search(), timeout_s)

    async def reply(self, command_id: Any) -> dict[str, Any]:
        message = await self.wait_for(
            lambda m: m.topic.matches(f"{BASE}/reply") and payload(m)["id"] == command_id
        )
        return payload(message)

    def on(self, topic: str) -> list[dict[str, Any]]:
        return [payload(m) for m in self.messages if m.topic.matches(topic)]

    def close(self) -> None:
        self._task.cancel()


def payload(message: aiomqtt.Message) -> dict[str, Any]:
    assert isinstance(message.payload, bytes | bytearray)
    return json.loads(message.payload)


async def listen(host: str, port: int, topic: str = f"{BASE}/#", **kwargs: Any) -> tuple[aiomqtt.Client, Listener]:
    client = aiomqtt.Client(host, port, **kwargs)
    await client.__aenter__()
    await client.subscribe(topic, qos=1)
    return client, Listener(client)


async def unlisten(client: aiomqtt.Client, listener: Listener) -> None:
    listener.close()
    await client.__aexit__(None, None, None)


def bridge_for(machine: ToyMachine, host: str, port: int, **kwargs: Any) -> MqttBridge:
    return MqttBridge(machine, host=host, port=port, machine_name=MACHINE, **kwargs)


async def connected(bridge: MqttBridge) -> None:
    await asyncio.wait_for(bridge.wait_connected(), WAIT_S)


# -- telemetry ----------------------------------------------------------------------------


def test_axis_telemetry_arrives_for_every_axis_with_the_toy_positions(
    mosquitto: tuple[str, int],
) -> None:
    host, port = mosquitto
    machine = homed_machine()
    machine.toy_axes["Y"].position_m = machine.toy_axes["Y"].target_m = 0.125

    async def scenario() -> None:
        client, listener = await listen(host, port, f"{BASE}/axis/+")
        async with bridge_for(machine, host, port, rate_hz=50.0) as bridge:
            await connected(bridge)
            for axis in ("X1", "X2", "Y"):
                await listener.wait_for(lambda m, a=axis: m.topic.matches(f"{BASE}/axis/{a}"))
            samples = await listener.wait_for(
                lambda m: m.topic.matches(f"{BASE}/axis/Y") and payload(m)["seq"] >= 3
            )
        await unlisten(client, listener)
        y = payload(samples)
        assert y["position_m"] == 0.125 and y["state"] == "operation enabled" and y["homed"] is True
        assert set(y) == {"position_m", "velocity_m_s", "following_error_m", "state", "homed", "t_s", "seq"}
        seqs = [m["seq"] for m in listener.on(f"{BASE}/axis/Y")]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert not samples.retain

    run(scenario())


def test_state_is_retained_for_a_late_subscriber(mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    machine = homed_machine()

    async def scenario() -> None:
        async with bridge_for(machine, host, port) as bridge:
            await connected(bridge)
            while bridge.stats.states_published < 1:  # QoS 1: counted once the broker has it
                await asyncio.sleep(0.01)
            client, late = await listen(host, port, f"{BASE}/state")
            state = await late.wait_for(lambda m: True)
            await unlisten(client, late)
        assert state.retain
        assert payload(state) == {"state": "operational", "homed": True, "t_s": 0.0, "online": True}

    run(scenario())


def test_state_change_and_events_are_published(mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    machine = homed_machine()

    async def scenario() -> None:
        client, listener = await listen(host, port)
        async with bridge_for(machine, host, port, rate_hz=50.0) as bridge:
            await connected(bridge)
            await listener.wait_for(lambda m: m.topic.matches(f"{BASE}/state"))
            machine.fault = True
            # post_event is the machine side's: it may come from the control thread.
            poster = threading.Thread(target=bridge.post_event, args=(
                {"node": 2, "code": 0x7500, "text": "communication error", "t_s": 1.5},))
            poster.start()
            poster.join()
            fault = await listener.wait_for(
                lambda m: m.topic.matches(f"{BASE}/state") and payload(m)["state"] == "fault"
            )
            event = await listener.wait_for(lambda m: m.topic.matches(f"{BASE}/events"))
        await unlisten(client, listener)
        assert payload(fault)["homed"] is True
        assert payload(event) == {"node": 2, "code": 0x7500, "text": "communication error", "t_s": 1.5}
        assert not event.retain

    run(scenario())


def test_stop_leaves_a_final_retained_state_marked_offline(mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    machine = homed_machine()

    async def scenario() -> None:
        async with bridge_for(machine, host, port) as bridge:
            await connected(bridge)
        client, late = await listen(host, port, f"{BASE}/state")
        state = await late.wait_for(lambda m: True)
        await unlisten(client, late)
        assert bridge.connected is False
        assert state.retain
        assert payload(state) == {"state": "operational", "homed": True, "t_s": 0.0, "online": False}

    run(scenario())


def test_outbox_drops_the_oldest_telemetry_and_counts_it_but_never_a_reply() -> None:
    stats = BridgeStats()
    outbox = _Outbox(telemetry_capacity=3, events_capacity=2, stats=stats)
    outbox.put_telemetry([_Outgoing(f"axis/{i}", b"", 0) for i in range(5)])
    for i in range(50):
        outbox.put_priority(_Outgoing("reply", str(i).encode(), QOS_RELIABLE))
    for i in range(3):
        outbox.put_event(_Outgoing("events", str(i).encode(), QOS_RELIABLE))
    drained = []
    while (entry := outbox.pop()) is not None:
        drained.append((entry[0], entry[1].topic, entry[1].payload))
    assert drained[:50] == [("priority", "reply", str(i).encode()) for i in range(50)]
    assert drained[50:] == [("event", "events", b"1"), ("event", "events", b"2"),
                            ("telemetry", "axis/2", b""), ("telemetry", "axis/3", b""),
                            ("telemetry", "axis/4", b"")]
    assert (stats.telemetry_dropped, stats.events_dropped) == (2, 1)


KILLED_DAEMON = """
import asyncio, sys
from master.commands import AxisLimits, MachineState
from servonetd.mqtt import MqttBridge

class Still:
    axes = {"X1": AxisLimits(-1.0, 1.0, 1.0, 1.0)}
    homed = True
    state = MachineState.OPERATIONAL
    async def execute(self, command): ...
    def snapshot(self):
        axis = {"position_m": 0.0, "velocity_m_s": 0.0, "following_error_m": 0.0,
                "state": "operation enabled", "homed": True}
        return {"state": "operational", "homed": True, "t_s": 0.0, "axes": {"X1": axis}}

async def main():
    bridge = MqttBridge(Still(), host=sys.argv[1], port=int(sys.argv[2]), machine_name=sys.argv[3])
    bridge.start()
    await asyncio.wait_for(bridge.wait_connected(), 10)
    print("connected", flush=True)
    await asyncio.sleep(60)

asyncio.run(main())
"""


def test_a_daemon_that_dies_leaves_the_will_offline_state(mosquitto: tuple[str, int]) -> None:
    """MQTT 3.1.1 clause 3.1.2.5: the broker publishes the will when the link drops unannounced."""
    host, port = mosquitto
    daemon = subprocess.Popen([sys.executable, "-c", KILLED_DAEMON, host, str(port), MACHINE],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert daemon.stdout is not None and daemon.stdout.readline() == "connected\n"

        async def scenario() -> list[dict[str, Any]]:
            client, listener = await listen(host, port, f"{BASE}/state")
            await listener.wait_for(lambda m: payload(m)["online"] is True)
            daemon.kill()
            await listener.wait_for(lambda m: payload(m)["online"] is False)
            await unlisten(client, listener)
            return listener.on(f"{BASE}/state")

        states = run(scenario())
    finally:
        daemon.kill()
        daemon.wait()
    assert states[-1] == {"state": "offline", "homed": None, "t_s": None, "online": False}


# -- commands -----------------------------------------------------------------------------


async def send(host: str, port: int, document: dict[str, Any] | bytes, *, retain: bool = False) -> None:
    raw = document if isinstance(document, bytes) else json.dumps(document).encode()
    async with aiomqtt.Client(host, port) as client:
        await client.publish(f"{BASE}/cmd", raw, qos=1, retain=retain)


def test_a_valid_move_is_accepted_and_the_toy_axes_move(mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    machine = homed_machine()

    async def scenario() -> None:
        client, listener = await listen(host, port)
        async with bridge_for(machine, host, port, allow_commands=True, rate_hz=50.0) as bridge:
            await connected(bridge)
            await send(host, port, {"id": "42", "cmd": "move", "targets": {"X1": 0.1, "Y": 0.05},
                                    "v_max": 0.2, "a_max": 1.0})
            assert await listener.reply("42") == {"id": "42", "ok": True}
            machine.advance(0.25)  # 0.2 m/s for 0.25 s: X1 reaches 0.05 m on the way to 0.1 m
            assert machine.positions() == pytest.approx({"X1": 0.05, "X2": 0.0, "Y": 0.05})
            machine.advance(1.0)
            assert machine.positions() == pytest.approx({"X1": 0.1, "X2": 0.0, "Y": 0.05})
            at_target = await listener.wait_for(
                lambda m: m.topic.matches(f"{BASE}/axis/X1") and payload(m)["position_m"] == 0.1
            )
        await unlisten(client, listener)
        assert payload(at_target)["t_s"] == pytest.approx(1.25)
        assert [type(c) for c in machine.executed] == [Move]

    run(scenario())


def test_invalid_commands_are_refused_with_a_clear_error_and_no_motion(
    mosquitto: tuple[str, int],
) -> None:
    """Malformed JSON, unknown axis, a target beyond the software limit: ok=false, never executed."""
    host, port = mosquitto
    machine = homed_machine()
    cases: list[tuple[Any, bytes | dict[str, Any], str]] = [
        (None, b'{"id": "1", "cmd": "move", "targets": {"X1": 0.1,}}', r"^malformed JSON at position 49: "),
        ("2", {"id": "2", "cmd": "move", "targets": {"Z": 0.1}},
         r'^unknown axis "Z" \(machine has X1, X2, Y\)$'),
        ("3", {"id": "3", "cmd": "move", "targets": {"X1": 0.9}},
         r"^target X1=0.9 m is beyond the software limit 0.5 m$"),
        ("4", {"id": "4", "cmd": "jump"}, r'^unknown command "jump" \(expected one of enable,'),
        ("5", {"id": "5", "cmd": "move", "targets": {"X1": 0.1}, "v_max": 0},
         r"^v_max must be > 0, got 0 m/s$"),
    ]

    async def scenario() -> None:
        client, listener = await listen(host, port)
        async with bridge_for(machine, host, port, allow_commands=True) as bridge:
            await connected(bridge)
            for command_id, document, pattern in cases:
                await send(host, port, document)
                reply = await listener.reply(command_id)
                assert reply["ok"] is False
                assert re.search(pattern, reply["error"]), reply["error"]
        await unlisten(client, listener)

    before = machine.positions()
    run(scenario())
    machine.advance(1.0)
    assert machine.executed == []
    assert machine.positions() == before


def test_a_refusal_by_the_running_machine_is_the_reply(mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    machine = ToyMachine(enabled=True, homed=False)

    async def scenario() -> dict[str, Any]:
        client, listener = await listen(host, port)
        async with bridge_for(machine, host, port, allow_commands=True) as bridge:
            await connected(bridge)
            await send(host, port, {"id": 8, "cmd": "move", "targets": {"X2": 0.2}})
            reply = await listener.reply(8)
        await unlisten(client, listener)
        return reply

    assert run(scenario()) == {"id": 8, "ok": False, "error": "machine not homed: send home first"}
    machine.advance(1.0)
    assert machine.positions()["X2"] == 0.0


def test_a_command_without_allow_commands_is_refused_with_no_motion(
    mosquitto: tuple[str, int],
) -> None:
    host, port = mosquitto
    machine = homed_machine()

    async def scenario() -> list[dict[str, Any]]:
        client, listener = await listen(host, port)
        async with bridge_for(machine, host, port) as bridge:
            await connected(bridge)
            await send(host, port, {"id": "m1", "cmd": "move", "targets": {"X1": 0.2}})
            await send(host, port, b"not json")
            replies = [await listener.reply("m1"), await listener.reply(None)]
        await unlisten(client, listener)
        return replies

    replies = run(scenario())
    assert replies == [{"id": "m1", "ok": False, "error": COMMANDS_DISABLED},
                       {"id": None, "ok": False, "error": COMMANDS_DISABLED}]
    assert COMMANDS_DISABLED == "commands are disabled: start servonet with --allow-commands"
    machine.advance(1.0)
    assert machine.executed == [] and machine.positions()["X1"] == 0.0


def test_a_retained_command_is_not_executed_at_connect(mosquitto: tuple[str, int]) -> None:
    """A command left retained on the broker would otherwise run at every daemon start."""
    host, port = mosquitto
    machine = homed_machine()

    async def scenario() -> dict[str, Any]:
        await send(host, port, {"id": "old", "cmd": "move", "targets": {"X1": 0.3}}, retain=True)
        client, listener = await listen(host, port, f"{BASE}/reply")
        async with bridge_for(machine, host, port, allow_commands=True) as bridge:
            await connected(bridge)
            reply = await listener.reply("old")
        await unlisten(client, listener)
        return reply

    assert run(scenario()) == {"id": "old", "ok": False, "error": RETAINED_COMMAND}
    assert machine.executed == []


def test_a_machine_that_does_not_accept_in_time_is_a_refusal(mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto

    class StuckHoming(ToyMachine):
        async def execute(self, command: Command) -> None:
            if isinstance(command, Home):
                await asyncio.Event().wait()
            await super().execute(command)

    machine = StuckHoming(enabled=True)

    async def scenario() -> list[dict[str, Any]]:
        client, listener = await listen(host, port)
        async with bridge_for(machine, host, port, allow_commands=True,
                              command_timeout_s=0.2) as bridge:
            await connected(bridge)
            await send(host, port, {"id": "h", "cmd": "home"})
            await send(host, port, {"id": "s", "cmd": "stop"})
            replies = [await listener.reply("h"), await listener.reply("s")]
        await unlisten(client, listener)
        return replies

    assert run(scenario()) == [
        {"id": "h", "ok": False, "error": "home not accepted by the machine within 0.2 s"},
        {"id": "s", "ok": True},
    ]


# -- connection: credentials, an unreachable broker ---------------------------------------


def test_credentials_let_the_bridge_in(mosquitto_with_passwords: Any) -> None:
    broker = mosquitto_with_passwords
    machine = homed_machine()

    async def scenario() -> dict[str, Any]:
        client, listener = await listen(broker.host, broker.port,
                                        username=broker.username, password=broker.password)
        async with bridge_for(machine, broker.host, broker.port, allow_commands=True,
                              username=broker.username, password=broker.password) as bridge:
            await connected(bridge)
            async with aiomqtt.Client(broker.host, broker.port, username=broker.username,
                                      password=broker.password) as commander:
                await commander.publish(f"{BASE}/cmd", b'{"id": "c", "cmd": "stop"}', qos=1)
            reply = await listener.reply("c")
        await unlisten(client, listener)
        return reply

    assert run(scenario()) == {"id": "c", "ok": True}
    assert [type(c) for c in machine.executed] == [Stop]


def test_a_wrong_password_is_logged_and_retried_not_raised(
    mosquitto_with_passwords: Any, caplog: pytest.LogCaptureFixture,
) -> None:
    broker = mosquitto_with_passwords
    caplog.set_level(logging.INFO, logger="servonetd.mqtt")

    async def scenario() -> MqttBridge:
        bridge = bridge_for(homed_machine(), broker.host, broker.port, username=broker.username,
                            password="wrong", retry_initial_s=0.05, retry_max_s=0.2)
        task = bridge.start()
        while bridge.stats.connect_failures < 3:
            assert not task.done()
            await asyncio.sleep(0.02)
        await bridge.stop()
        return bridge

    bridge = run(scenario())
    assert bridge.stats.connects == 0
    refusals = [r.getMessage() for r in caplog.records if "connection refused" in r.getMessage()]
    assert len(refusals) >= 3
    assert refusals[0].startswith(f"MQTT broker {broker.host}:{broker.port} unreachable (connection refused: ")
    assert "Bad user name or password" in refusals[0] or "Not authori" in refusals[0]


def test_an_unreachable_broker_is_retried_with_growing_back_off_until_it_starts(
    free_tcp_port: int,
    mosquitto_launcher: Callable[[int], Any],
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="servonetd.mqtt")
    machine = homed_machine()
    host = "127.0.0.1"

    async def scenario() -> tuple[dict[str, Any], MqttBridge]:
        bridge = bridge_for(machine, host, free_tcp_port, retry_initial_s=0.1, retry_max_s=0.4,
                            rate_hz=50.0)
        task = bridge.start()
        while bridge.stats.connect_failures < 4:
            assert not task.done()
            await asyncio.sleep(0.02)
        mosquitto_launcher(free_tcp_port)
        await connected(bridge)
        client, listener = await listen(host, free_tcp_port, f"{BASE}/axis/X1")
        sample = payload(await listener.wait_for(lambda m: True))
        await unlisten(client, listener)
        await bridge.stop()
        return sample, bridge

    sample, bridge = run(scenario())
    assert sample["homed"] is True
    assert bridge.stats.connects == 1
    retries = [r.getMessage() for r in caplog.records if "unreachable" in r.getMessage()]
    assert all(m.startswith(f"MQTT broker {host}:{free_tcp_port} unreachable (") for m in retries)
    delays = [float(re.search(r"retry in ([0-9.]+) s$", m).group(1)) for m in retries]  # type: ignore[union-attr]
    assert delays[:4] == [0.1, 0.2, 0.4, 0.4]


def test_a_broker_restart_is_survived_and_the_state_republished(
    free_tcp_port: int, mosquitto_launcher: Callable[[int], Any], caplog: pytest.LogCaptureFixture,
) -> None:
    """The broker goes away mid-session (its retained state with it: no persistence) and comes back."""
    caplog.set_level(logging.INFO, logger="servonetd.mqtt")
    machine = homed_machine()

    async def scenario() -> tuple[dict[str, Any], MqttBridge]:
        broker = mosquitto_launcher(free_tcp_port)
        bridge = bridge_for(machine, broker.host, free_tcp_port, retry_initial_s=0.05,
                            retry_max_s=0.2, keepalive_s=1)
        task = bridge.start()
        await connected(bridge)
        broker.stop()
        while bridge.stats.connect_failures < 2:
            assert not task.done()
            await asyncio.sleep(0.02)
        machine.fault = True  # changes while the broker is away must be there on return
        mosquitto_launcher(free_tcp_port)
        while bridge.stats.connects < 2:
            await asyncio.sleep(0.02)
        client, late = await listen(broker.host, free_tcp_port, f"{BASE}/state")
        state = payload(await late.wait_for(lambda m: True))
        await unlisten(client, late)
        await bridge.stop()
        return state, bridge

    state, bridge = run(scenario())
    assert state == {"state": "fault", "homed": True, "t_s": 0.0, "online": True}
    assert any("unreachable" in r.getMessage() for r in caplog.records)


def test_tls_with_the_broker_certificate_as_ca(mosquitto_tls: Any) -> None:
    broker = mosquitto_tls
    machine = homed_machine()

    async def scenario() -> dict[str, Any]:
        tls = aiomqtt.TLSParameters(ca_certs=str(broker.cafile))
        client, listener = await listen(broker.host, broker.port, f"{BASE}/state", tls_params=tls)
        async with bridge_for(machine, broker.host, broker.port,
                              tls=TlsOptions(cafile=str(broker.cafile))) as bridge:
            await connected(bridge)
            state = payload(await listener.wait_for(lambda m: True))
        await unlisten(client, listener)
        return state

    assert run(scenario())["state"] == "operational"


def test_tls_with_an_untrusted_certificate_is_logged_and_retried(
    mosquitto_tls: Any, caplog: pytest.LogCaptureFixture,
) -> None:
    broker = mosquitto_tls
    caplog.set_level(logging.INFO, logger="servonetd.mqtt")

    async def scenario() -> MqttBridge:
        bridge = bridge_for(homed_machine(), broker.host, broker.port, retry_initial_s=0.05,
                            tls=TlsOptions(cafile=str(broker.untrusted_cafile)))
        task = bridge.start()
        while bridge.stats.connect_failures < 2:
            assert not task.done()
            await asyncio.sleep(0.02)
        await bridge.stop()
        return bridge

    bridge = run(scenario())
    assert bridge.stats.connects == 0
    failures = [r.getMessage() for r in caplog.records if "unreachable" in r.getMessage()]
    assert failures and "CERTIFICATE_VERIFY_FAILED" in failures[0]


# -- load ---------------------------------------------------------------------------------


@dataclass
class SubscriberLog:
    seqs: dict[str, list[int]] = field(default_factory=dict)
    arrivals_s: list[float] = field(default_factory=list)
    wanted_seq: int = 0
    caught_up: asyncio.Event = field(default_factory=asyncio.Event)

    def record(self, axis: str, seq: int) -> None:
        self.seqs.setdefault(axis, []).append(seq)
        self.arrivals_s.append(time.perf_counter())
        if len(self.seqs) == 3 and min(s[-1] for s in self.seqs.values()) >= self.wanted_seq:
            self.caught_up.set()

    def wait_until(self, seq: int) -> Awaitable[bool]:
        self.wanted_seq = seq
        self.caught_up.clear()
        return self.caught_up.wait()


def test_ten_subscribers_and_commands_at_50_hz_every_command_answered_no_telemetry_stall(
    mosquitto: tuple[str, int],
) -> None:
    """Load: every command gets its one reply, and every subscriber keeps receiving telemetry.

    Latency and drop figures are printed (``-s``), not asserted: they depend on the host.
    """
    host, port = mosquitto
    machine = homed_machine()
    n_commands = int(LOAD_DURATION_S * LOAD_COMMAND_RATE_HZ)

    async def subscriber(index: int, log: SubscriberLog, ready: asyncio.Event) -> None:
        async with aiomqtt.Client(host, port, identifier=f"load-sub-{index}",
                                  socket_options=NO_DELAY) as client:
            await client.subscribe(f"{BASE}/axis/+", qos=0)
            ready.set()
            async for message in client.messages:
                log.record(str(message.topic).rsplit("/", 1)[1], payload(message)["seq"])

    async def scenario() -> tuple[MqttBridge, list[SubscriberLog], dict[int, list[dict[str, Any]]],
                                  list[float], int, int]:
        logs = [SubscriberLog() for _ in range(LOAD_SUBSCRIBERS)]
        readies = [asyncio.Event() for _ in logs]
        subs = [asyncio.create_task(subscriber(i, log, r))
                for i, (log, r) in enumerate(zip(logs, readies, strict=True))]
        for ready in readies:
            await asyncio.wait_for(ready.wait(), WAIT_S)
        replies: dict[int, list[dict[str, Any]]] = {}
        sent_s: dict[int, float] = {}
        latencies_s: list[float] = []
        all_replied = asyncio.Event()

        async with bridge_for(machine, host, port, allow_commands=True) as bridge, \
                aiomqtt.Client(host, port, identifier="load-commander",
                                       socket_options=NO_DELAY) as commander:
            await connected(bridge)
            await commander.subscribe(f"{BASE}/reply", qos=1)

            async def collect() -> None:
                async for message in commander.messages:
                    reply = payload(message)
                    replies.setdefault(reply["id"], []).append(reply)
                    latencies_s.append(time.perf_counter() - sent_s[reply["id"]])
                    if len(replies) == n_commands:
                        all_replied.set()

            async def toy_clock() -> None:
                while True:
                    machine.advance(0.01)
                    await asyncio.sleep(0.01)

            collector = asyncio.create_task(collect())
            ticker = asyncio.create_task(toy_clock())
            # Every subscriber is receiving before the first command.
            await asyncio.wait_for(asyncio.gather(*(log.wait_until(0) for log in logs)), WAIT_S)
            first_seq = bridge.stats.samples
            loop = asyncio.get_running_loop()
            start_s = loop.time()
            for i in range(n_commands):
                await asyncio.sleep(max(0.0, start_s + i / LOAD_COMMAND_RATE_HZ - loop.time()))
                target = 0.2 if i % 2 else -0.2
                document = {"id": i, "cmd": "move", "targets": {"X1": target, "X2": target,
                                                                 "Y": 0.1}, "v_max": 0.4}
                sent_s[i] = time.perf_counter()
                await commander.publish(f"{BASE}/cmd", json.dumps(document).encode(), qos=1)
            last_seq = bridge.stats.samples - 1
            await asyncio.wait_for(all_replied.wait(), 10.0)
            # No stall: every subscriber gets the samples taken up to the last command.
            await asyncio.wait_for(
                asyncio.gather(*(log.wait_until(last_seq) for log in logs)), WAIT_S
            )
            for task in (collector, ticker):
                task.cancel()
        for task in subs:
            task.cancel()
        await asyncio.gather(*subs, return_exceptions=True)
        return bridge, logs, replies, latencies_s, first_seq, last_seq

    bridge, logs, replies, latencies_s, first_seq, last_seq = run(scenario(), 30.0 + 2 * LOAD_DURATION_S)

    assert sorted(replies) == list(range(n_commands))
    assert all(r == [{"id": i, "ok": True}] for i, r in replies.items())
    assert bridge.stats.commands_executed == n_commands
    dropped = bridge.stats.telemetry_dropped
    gaps_s: list[float] = []
    for log in logs:
        assert set(log.seqs) == {"X1", "X2", "Y"}
        for seqs in log.seqs.values():
            # No stall: each subscriber sees the whole command phase, with no gap beyond drops.
            assert seqs[0] <= first_seq and seqs[-1] >= last_seq
            assert seqs == sorted(seqs)
            missing = (seqs[-1] - seqs[0] + 1) - len(set(seqs))
            assert missing <= dropped
        gaps_s.append(max(b - a for a, b in zip(log.arrivals_s, log.arrivals_s[1:], strict=False)))
    ms = sorted(1e3 * t for t in latencies_s)
    print(
        f"\nMQTT load {LOAD_DURATION_S:.0f} s, {LOAD_SUBSCRIBERS} subscribers, "
        f"{n_commands} commands at {LOAD_COMMAND_RATE_HZ:.0f} Hz: reply latency ms "
        f"p50 {statistics.median(ms):.2f} p99 {ms[int(0.99 * (len(ms) - 1))]:.2f} max {ms[-1]:.2f}; "
        f"telemetry published {bridge.stats.telemetry_published} dropped {dropped}; "
        f"worst telemetry gap at a subscriber {1e3 * max(gaps_s):.1f} ms"
    )
