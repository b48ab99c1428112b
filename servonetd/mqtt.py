"""The MQTT face of the servonet daemon: telemetry out, commands in, through a broker.

Topic layout, for a machine named ``<m>``:

``servonet/<m>/state``       retained JSON :class:`StateMessage`, on change, at every (re)connect,
                             and a last ``online: false`` one from :meth:`MqttBridge.stop`; the
                             broker publishes ``{"state": "offline", ...}`` there (the MQTT will)
                             if the daemon vanishes without a clean disconnect.
``servonet/<m>/axis/<axis>`` JSON :class:`AxisMessage` at ``rate_hz``, QoS 0, not retained.
``servonet/<m>/events``      JSON :class:`MachineEvent` (faults, EMCY), QoS 1, not retained.
``servonet/<m>/cmd``         commands in (``master.commands``), QoS 1. Always subscribed: without
                             ``allow_commands`` each one is answered with a refusal, so a client
                             learns why nothing moves instead of waiting for a reply.
``servonet/<m>/reply``       ``{"id": ..., "ok": true}`` or ``{"id": ..., "ok": false, "error": ...}``,
                             one per command, malformed ones included (``id`` null when unreadable).

The bridge is an asyncio task. It never lets the broker stop its caller: every connection
problem is logged and retried with exponential back-off. Between the machine and the
network sits a bounded outbox: the telemetry lane drops its oldest sample when full (and
counts it), replies and state changes are never dropped, and nothing the machine calls
ever waits for the network.

Commands are served one at a time, in arrival order; ``MachineView.execute`` is awaited
(with ``command_timeout_s``) and must return once the command is accepted, not when the
motion ends. A retained command is refused (it would run again at every start), and
commands published while the bridge is offline are not queued for it (clean session):
a move must never arrive late.

The bridge may share the control loop's asyncio loop or run on its own thread's loop;
``snapshot()`` and ``execute()`` are called on the bridge's loop, ``post_event`` from
anywhere.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import math
import socket
import ssl
import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol, Self, TypedDict

import aiomqtt
from aiomqtt.exceptions import MqttConnectError

from master.commands import (
    Command,
    CommandError,
    CommandId,
    MachineView,
    command_id_of,
    parse_command,
)

TOPIC_ROOT = "servonet"
COMMANDS_DISABLED = "commands are disabled: start servonet with --allow-commands"
RETAINED_COMMAND = "retained command ignored: publish commands without the retain flag"

QOS_TELEMETRY = 0  # a lost sample is replaced by the next one 50 ms later
QOS_RELIABLE = 1  # state, events, commands and replies must arrive
MAX_IN_FLIGHT = 32  # publications awaiting their completion at once


class AxisSnapshot(TypedDict):
    """One axis as the master sees it at one instant."""

    position_m: float
    velocity_m_s: float
    following_error_m: float
    state: str  # CiA 402 power drive system state name, e.g. "operation enabled"
    homed: bool


class MachineSnapshot(TypedDict):
    """The whole machine at one instant; ``t_s`` is the machine's clock."""

    state: str  # a master.commands.MachineState value
    homed: bool
    t_s: float
    axes: dict[str, AxisSnapshot]


class MachineEvent(TypedDict):
    """A fault or EMCY worth telling an operator about (CiA 301 EMCY error code in ``code``)."""

    node: int
    code: int
    text: str
    t_s: float


class AxisMessage(AxisSnapshot):
    """The payload on ``servonet/<m>/axis/<axis>``: the snapshot, its time and a sample number.

    ``seq`` counts samples from 0 at bridge start, the same for every axis, so a subscriber
    can see a dropped sample as a gap.
    """

    t_s: float
    seq: int


class StateMessage(TypedDict):
    """The retained payload on ``servonet/<m>/state``."""

    state: str
    homed: bool | None
    t_s: float | None
    online: bool


class TelemetrySource(MachineView, Protocol):
    """A :class:`~master.commands.MachineView` that can also be sampled.

    ``snapshot`` is called on the bridge's loop at ``rate_hz``; it must be quick and must
    not block (the daemon returns a copy made under its own lock if the machine runs in
    another thread).
    """

    def snapshot(self) -> MachineSnapshot: ...


@dataclass(frozen=True)
class TlsOptions:
    """TLS to the broker, with mosquitto_pub's option names (--cafile, --cert, --key, --insecure)."""

    cafile: str | None = None
    certfile: str | None = None
    keyfile: str | None = None
    insecure: bool = False  # do not check the broker's host name against its certificate


@dataclass
class BridgeStats:
    """Counters, for the daemon's status line and for load tests."""

    connects: int = 0
    connect_failures: int = 0
    samples: int = 0
    states_published: int = 0
    telemetry_published: int = 0
    telemetry_dropped: int = 0
    events_published: int = 0
    events_dropped: int = 0
    commands_received: int = 0
    commands_executed: int = 0
    replies_published: int = 0


@dataclass
class _Outgoing:
    topic: str
    payload: bytes
    qos: int
    retain: bool = False


class _Outbox:
    """Bounded, thread-safe hand-over from the machine side to the publishing task.

    Three lanes, served in priority order: replies and state (never dropped: each is an
    answer a client waits for, or the one fact a late subscriber sees), events (bounded,
    oldest dropped), telemetry (bounded, oldest dropped: the newest sample is the useful one).
    """

    def __init__(self, telemetry_capacity: int, events_capacity: int, stats: BridgeStats) -> None:
        self._lock = threading.Lock()
        self._priority: deque[_Outgoing] = deque()
        self._events: deque[_Outgoing] = deque()
        self._telemetry: deque[_Outgoing] = deque()
        self._telemetry_capacity = telemetry_capacity
        self._events_capacity = events_capacity
        self._stats = stats
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = asyncio.Event()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._ready = asyncio.Event()

    def _notify(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._ready.set()
        else:
            loop.call_soon_threadsafe(self._ready.set)

    def put_priority(self, item: _Outgoing, *, front: bool = False, latest: bool = False) -> None:
        """Queue a never-dropped message; ``latest`` first removes queued ones on its topic."""
        with self._lock:
            if latest:
                self._priority = deque(i for i in self._priority if i.topic != item.topic)
            if front:
                self._priority.appendleft(item)
            else:
                self._priority.append(item)
        self._notify()

    def put_event(self, item: _Outgoing) -> None:
        with self._lock:
            if len(self._events) >= self._events_capacity:
                self._events.popleft()
                self._stats.events_dropped += 1
            self._events.append(item)
        self._notify()

    def put_telemetry(self, items: list[_Outgoing]) -> None:
        with self._lock:
            for item in items:
                if len(self._telemetry) >= self._telemetry_capacity:
                    self._telemetry.popleft()
                    self._stats.telemetry_dropped += 1
                self._telemetry.append(item)
        self._notify()

    def pop(self, *, telemetry: bool = True) -> tuple[str, _Outgoing] | None:
        with self._lock:
            lanes = [("priority", self._priority), ("event", self._events)]
            if telemetry:
                lanes.append(("telemetry", self._telemetry))
            for lane, queue in lanes:
                if queue:
                    return lane, queue.popleft()
            self._ready.clear()
            return None

    def wake(self) -> None:
        self._notify()

    async def wait(self) -> None:
        await self._ready.wait()


def _plain(value: Any) -> Any:
    """JSON-ready: numpy scalars as Python numbers, NaN/inf as null (JSON has neither)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _dumps(document: Mapping[str, Any]) -> bytes:
    return json.dumps(_plain(document), separators=(",", ":"), allow_nan=False).encode()


def _check_topic_level(name: str, what: str) -> None:
    if not name or any(c in name for c in "/+#\0"):
        raise ValueError(f"{what} {name!r} cannot be an MQTT topic level (empty, or has / + # NUL)")


class MqttBridge:
    """Publishes a machine's telemetry to an MQTT broker and feeds it commands from there.

    Use it as ``async with MqttBridge(...)``, or ``start()`` then ``await stop()``.
    ``post_event`` may be called from any thread.
    """

    def __init__(
        self,
        machine: TelemetrySource,
        *,
        host: str,
        port: int = 1883,
        machine_name: str,
        rate_hz: float = 20.0,
        allow_commands: bool = False,
        username: str | None = None,
        password: str | None = None,
        tls: TlsOptions | None = None,
        client_id: str | None = None,
        logger: logging.Logger | None = None,
        retry_initial_s: float = 0.5,
        retry_max_s: float = 10.0,
        command_timeout_s: float = 5.0,
        telemetry_capacity: int = 256,
        events_capacity: int = 256,
        keepalive_s: int = 10,
    ) -> None:
        _check_topic_level(machine_name, "machine name")
        for axis in machine.axes:
            _check_topic_level(axis, "axis name")
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
        if not 0 < retry_initial_s <= retry_max_s:
            raise ValueError("retry back-off needs 0 < retry_initial_s <= retry_max_s")
        self.machine = machine
        self.host = host
        self.port = port
        self.machine_name = machine_name
        self.period_s = 1.0 / rate_hz
        self.allow_commands = allow_commands
        self._username = username
        self._password = password
        self._tls = tls
        self._client_id = client_id
        self.log = logger or logging.getLogger(__name__)
        self.retry_initial_s = retry_initial_s
        self.retry_max_s = retry_max_s
        self.command_timeout_s = command_timeout_s
        self._keepalive_s = keepalive_s

        base = f"{TOPIC_ROOT}/{machine_name}"
        self.topic_state = f"{base}/state"
        self.topic_events = f"{base}/events"
        self.topic_cmd = f"{base}/cmd"
        self.topic_reply = f"{base}/reply"
        self.topic_axis = {axis: f"{base}/axis/{axis}" for axis in machine.axes}

        self.stats = BridgeStats()
        self._outbox = _Outbox(telemetry_capacity, events_capacity, self.stats)
        self._last_state: StateMessage | None = None
        self._connected = asyncio.Event()
        self._stopping = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._running = False
        self._finished = asyncio.Event()
        self._send_failure: aiomqtt.MqttError | None = None
        self._sample_failures = 0
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- public API -----------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    async def wait_connected(self) -> None:
        await self._connected.wait()

    def start(self) -> asyncio.Task[None]:
        """Run the bridge as a task on the running loop."""
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self.run(), name="mqtt-bridge")
        return self._task

    async def stop(self) -> None:
        """Publish a final retained state (``online: false``), disconnect cleanly, end the task."""
        self._stopping.set()
        self._outbox.wake()
        if self._task is not None:
            await self._task
        elif self._running:
            await self._finished.wait()

    async def __aenter__(self) -> Self:
        self.start()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.stop()

    def post_event(self, event: MachineEvent) -> None:
        """Queue a fault/EMCY event for ``servonet/<m>/events``; never blocks, any thread."""
        self._outbox.put_event(_Outgoing(self.topic_events, _dumps(event), QOS_RELIABLE))

    async def run(self) -> None:
        """Sample, publish and serve commands until :meth:`stop`; broker errors never escape."""
        if self._running:
            raise RuntimeError(f"MqttBridge for {self.machine_name} is already running")
        self._running = True
        self._finished.clear()
        self._loop = asyncio.get_running_loop()
        self._outbox.bind(self._loop)
        sampler = asyncio.create_task(self._sample_loop(), name="mqtt-sampler")
        try:
            await self._connection_loop()
        finally:
            sampler.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sampler
            self._running = False
            self._finished.set()

    # -- connection -----------------------------------------------------------------------

    def _make_client(self) -> aiomqtt.Client:
        tls_params = None
        if self._tls is not None:
            tls_params = aiomqtt.TLSParameters(
                ca_certs=self._tls.cafile,
                certfile=self._tls.certfile,
                keyfile=self._tls.keyfile,
                cert_reqs=ssl.CERT_REQUIRED,
            )
        offline: StateMessage = {"state": "offline", "homed": None, "t_s": None, "online": False}
        return aiomqtt.Client(
            self.host,
            self.port,
            username=self._username,
            password=self._password,
            identifier=self._client_id,
            tls_params=tls_params,
            tls_insecure=self._tls.insecure if self._tls is not None else None,
            will=aiomqtt.Will(self.topic_state, _dumps(offline), QOS_RELIABLE, retain=True),
            keepalive=self._keepalive_s,
            timeout=self.command_timeout_s,
            # Small JSON messages, one at a time: Nagle's algorithm against the peer's delayed
            # ACK would hold each reply for tens of milliseconds.
            socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)],
        )

    async def _connection_loop(self) -> None:
        delay_s = self.retry_initial_s
        where = f"{self.host}:{self.port}"
        while not self._stopping.is_set():
            try:
                client = self._make_client()
                async with client:
                    self.stats.connects += 1
                    self.log.info("MQTT connected to %s as servonet/%s", where, self.machine_name)
                    delay_s = self.retry_initial_s
                    await self._session(client)
                if self._stopping.is_set():
                    return
                raise aiomqtt.MqttError("connection closed")
            except MqttConnectError as exc:
                # A CONNACK refusal (bad credentials, not authorised): say who refused.
                self._lost(where, f"connection refused: {exc}", delay_s)
            except (aiomqtt.MqttError, OSError) as exc:
                self._lost(where, str(exc) or type(exc).__name__, delay_s)
            except Exception as exc:  # a bug must not take the daemon down with it
                self.log.exception("MQTT bridge error")
                self._lost(where, f"{type(exc).__name__}: {exc}", delay_s)
            finally:
                self._connected.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stopping.wait(), delay_s)
            delay_s = min(delay_s * 2.0, self.retry_max_s)

    def _lost(self, where: str, reason: str, delay_s: float) -> None:
        self.stats.connect_failures += 1
        if self._stopping.is_set():
            self.log.info("MQTT broker %s: %s while stopping", where, reason)
            return
        self.log.warning("MQTT broker %s unreachable (%s), retry in %.1f s", where, reason, delay_s)

    async def _session(self, client: aiomqtt.Client) -> None:
        await client.subscribe(self.topic_cmd, qos=QOS_RELIABLE)
        # The state goes first on every connection (the broker may have lost its retained
        # copy). Marking the link up first means a change the sampler sees from now on is
        # queued behind this one, never lost between the two.
        self._connected.set()
        state = self._state_message(self._safe_snapshot())
        if state is not None:
            self._last_state = state
        if self._last_state is not None:
            self._outbox.put_priority(
                _Outgoing(self.topic_state, _dumps(self._last_state), QOS_RELIABLE, retain=True),
                front=True, latest=True,
            )

        sender = asyncio.create_task(self._send_loop(client), name="mqtt-sender")
        receiver = asyncio.create_task(self._receive_loop(client), name="mqtt-receiver")
        stopping = asyncio.create_task(self._stopping.wait(), name="mqtt-stop")
        try:
            done, _ = await asyncio.wait(
                {sender, receiver, stopping}, return_when=asyncio.FIRST_COMPLETED
            )
            for task in (sender, receiver):
                if task in done:
                    task.result()  # re-raise the connection error into the retry loop
            receiver.cancel()
            # The sender sees the stop, sends the replies and events still queued, and ends.
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(sender), self.command_timeout_s)
            final = dict(self._last_state or {"state": "offline", "homed": None, "t_s": None})
            final["online"] = False
            await client.publish(self.topic_state, _dumps(final), QOS_RELIABLE, retain=True)
        finally:
            for pending in (sender, receiver, stopping):
                pending.cancel()
            for pending in (sender, receiver, stopping):
                with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                    await pending

    # -- outgoing -------------------------------------------------------------------------

    async def _send_loop(self, client: aiomqtt.Client) -> None:
        # Publications run as concurrent tasks so that a QoS 1 reply waiting for its PUBACK
        # does not hold back the telemetry behind it. Order on the wire is still the queue
        # order: aiomqtt hands each message to paho when its task first runs, and tasks
        # first run in creation order.
        in_flight: set[asyncio.Task[None]] = set()
        slots = asyncio.Semaphore(MAX_IN_FLIGHT)
        self._send_failure = None
        try:
            while True:
                if self._send_failure is not None:
                    raise self._send_failure  # the link is gone: reconnect
                stopping = self._stopping.is_set()
                entry = self._outbox.pop(telemetry=not stopping)
                if entry is None:
                    if stopping:
                        await asyncio.gather(*in_flight, return_exceptions=True)
                        return
                    await self._outbox.wait()
                    continue
                await slots.acquire()
                lane, item = entry
                task = asyncio.create_task(self._publish(client, lane, item))
                in_flight.add(task)
                task.add_done_callback(functools.partial(self._published, lane=lane, item=item,
                                                         in_flight=in_flight, slots=slots))
        finally:
            for task in in_flight:
                task.cancel()

    def _published(
        self, task: asyncio.Task[None], lane: str, item: _Outgoing,
        in_flight: set[asyncio.Task[None]], slots: asyncio.Semaphore,
    ) -> None:
        in_flight.discard(task)
        slots.release()
        if not task.cancelled() and task.exception() is None:
            return
        if not task.cancelled():
            failure = task.exception()
            self._send_failure = failure if isinstance(failure, aiomqtt.MqttError) else (
                aiomqtt.MqttError(f"publish failed: {failure!r}"))
            self._outbox.wake()
        if lane == "telemetry":
            self.stats.telemetry_dropped += 1
        elif item.topic != self.topic_state:
            # Keep it for the next connection; a reply must not vanish with the link. (A state
            # is not kept: the next connection publishes the state of that moment.)
            self._outbox.put_priority(item, front=True)

    async def _publish(self, client: aiomqtt.Client, lane: str, item: _Outgoing) -> None:
        await client.publish(item.topic, item.payload, item.qos, item.retain)
        if lane == "telemetry":
            self.stats.telemetry_published += 1
        elif lane == "event":
            self.stats.events_published += 1
        elif item.topic == self.topic_reply:
            self.stats.replies_published += 1
        elif item.topic == self.topic_state:
            self.stats.states_published += 1

    def _safe_snapshot(self) -> MachineSnapshot | None:
        try:
            return self.machine.snapshot()
        except Exception:
            self._sample_failed("machine snapshot failed; telemetry sample skipped")
            return None

    def _sample_failed(self, what: str) -> None:
        # At 20 Hz a persistent failure would flood the log: the first one, then every 100th.
        self._sample_failures += 1
        if self._sample_failures % 100 == 1:
            self.log.exception("%s (%d so far)", what, self._sample_failures)

    def _state_message(self, snapshot: MachineSnapshot | None) -> StateMessage | None:
        if snapshot is None:
            return None
        return {"state": str(snapshot["state"]), "homed": bool(snapshot["homed"]),
                "t_s": snapshot["t_s"], "online": True}

    async def _sample_loop(self) -> None:
        loop = asyncio.get_running_loop()
        next_s = loop.time()
        seq = 0
        while True:
            snapshot = self._safe_snapshot()
            if snapshot is not None:
                try:
                    self._sample(snapshot, seq)
                except Exception:
                    self._sample_failed("machine snapshot not publishable; sample skipped")
                seq += 1
            # Fixed-rate schedule, not "sleep period after the work": the rate does not drift
            # with the snapshot's cost; a late wake-up skips samples instead of bunching them.
            next_s += self.period_s
            now_s = loop.time()
            if next_s < now_s:
                next_s = now_s + self.period_s
            await asyncio.sleep(next_s - now_s)

    def _sample(self, snapshot: MachineSnapshot, seq: int) -> None:
        self.stats.samples += 1
        state = self._state_message(snapshot)
        assert state is not None
        last = self._last_state
        if last is None or (state["state"], state["homed"]) != (last["state"], last["homed"]):
            self._last_state = state
            if self._connected.is_set():
                self._outbox.put_priority(
                    _Outgoing(self.topic_state, _dumps(state), QOS_RELIABLE, retain=True)
                )
        if not self._connected.is_set():
            # Samples taken while offline would only be stale on arrival; the state
            # (published on connect) and the events lane carry what matters.
            return
        items: list[_Outgoing] = []
        for axis, axis_snapshot in snapshot["axes"].items():
            topic = self.topic_axis.get(axis)
            if topic is None:
                continue
            message: AxisMessage = {**axis_snapshot, "t_s": snapshot["t_s"], "seq": seq}
            items.append(_Outgoing(topic, _dumps(message), QOS_TELEMETRY))
        self._outbox.put_telemetry(items)

    # -- incoming -------------------------------------------------------------------------

    def _reply(self, command_id: CommandId, error: str | None = None) -> None:
        reply: dict[str, Any] = {"id": command_id, "ok": error is None}
        if error is not None:
            reply["error"] = error
        self._outbox.put_priority(_Outgoing(self.topic_reply, _dumps(reply), QOS_RELIABLE))

    async def _receive_loop(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            if not message.topic.matches(self.topic_cmd):
                continue
            payload = message.payload
            if isinstance(payload, str):
                payload = payload.encode()
            elif not isinstance(payload, (bytes, bytearray)):
                payload = b"" if payload is None else str(payload).encode()
            await self.handle_command(bytes(payload), retained=bool(message.retain))

    async def handle_command(self, payload: bytes, *, retained: bool = False) -> None:
        """Validate, execute and answer one command payload (the ``cmd`` topic's handler)."""
        self.stats.commands_received += 1
        if retained:
            # A retained command would run again at every daemon start.
            self._reply(command_id_of(payload), RETAINED_COMMAND)
            return
        if not self.allow_commands:
            self._reply(command_id_of(payload), COMMANDS_DISABLED)
            return
        try:
            command = parse_command(payload, self.machine)
        except CommandError as exc:
            self.log.info("command refused: %s", exc)
            self._reply(exc.command_id, str(exc))
            return
        self._reply(command.id, await self._execute(command))

    async def _execute(self, command: Command) -> str | None:
        try:
            await asyncio.wait_for(self.machine.execute(command), self.command_timeout_s)
        except CommandError as exc:
            self.log.info("%s refused by the machine: %s", command.name, exc)
            return str(exc)
        except TimeoutError:
            return f"{command.name} not accepted by the machine within {self.command_timeout_s} s"
        except Exception as exc:
            self.log.exception("%s failed in the machine", command.name)
            return f"internal error in {command.name}: {type(exc).__name__}: {exc}"
        self.stats.commands_executed += 1
        return None


__all__ = [
    "AxisMessage",
    "AxisSnapshot",
    "BridgeStats",
    "COMMANDS_DISABLED",
    "MachineEvent",
    "MachineSnapshot",
    "MqttBridge",
    "RETAINED_COMMAND",
    "StateMessage",
    "TelemetrySource",
    "TlsOptions",
]
