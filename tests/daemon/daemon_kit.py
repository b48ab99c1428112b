"""Helpers for the daemon tests: the machine file, ``servonet run`` as a process, an MQTT probe.

The mosquitto broker is the one of ``tests/servonetd/conftest.py`` (loaded from there, not
copied).
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho

from master.config import default_config_path
from servonetd.daemon import READY_TEXT

_spec = importlib.util.spec_from_file_location(
    "servonet_mqtt_fixtures", Path(__file__).resolve().parents[1] / "servonetd" / "conftest.py")
assert _spec is not None and _spec.loader is not None
mqtt_fixtures = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = mqtt_fixtures  # its dataclasses look their module up there
_spec.loader.exec_module(mqtt_fixtures)

SERVONET = str(Path(sys.executable).with_name("servonet"))
MACHINE = "default_gantry"
READY_TIMEOUT_S = 40.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def dump_toml(data: dict[str, Any]) -> str:
    """A small TOML writer for the machine files of these tests (tables and inline values)."""
    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) or prefix.endswith("effects")}
        tables = {k: v for k, v in d.items() if k not in scalars}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in tables.items():
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines) + "\n"


def machine_file(directory: Path, *, mqtt_port: int | None = None, **changes: Any) -> Path:
    """The shipped machine, homing by method 37 (current position) so a daemon is ready at
    once, with a following-error window of 20 mm: these tests check the daemon, not the
    tuning, on a CI host that may preempt the loop for milliseconds."""
    with default_config_path().open("rb") as fh:
        data = tomllib.load(fh)
    for axis in data["axes"].values():
        axis["homing"]["method"] = 37
        axis["limits"]["following_error_window_m"] = 0.02
    if mqtt_port is not None:
        data["mqtt"].update(enabled=True, host="127.0.0.1", port=mqtt_port, rate_hz=20.0,
                            client_id=f"servonet-test-{mqtt_port}-{time.monotonic_ns()}")
    for dotted, value in changes.items():
        node = data
        *parents, last = dotted.split("__")
        for p in parents:
            node = node[p]
        node[last] = value
    path = directory / f"machine_{time.monotonic_ns()}.toml"
    path.write_text(dump_toml(data))
    return path


class DaemonProcess:
    """``servonet run`` in a subprocess; its output lines are collected as they come."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.args = [SERVONET, "run", *args]
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._lock = threading.Lock()
        env = dict(os.environ, COLUMNS="200")
        self.process = subprocess.Popen(self.args, cwd=cwd, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True, env=env)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            with self._lock:
                self.lines.append(line.rstrip("\n"))
            if READY_TEXT in line:
                self._ready.set()

    @property
    def output(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.1):
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"servonet run not ready (rc {self.process.poll()}):\n{self.output}")

    def wait_line(self, pred: Callable[[str], bool], timeout_s: float = 10.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                for line in self.lines:
                    if pred(line):
                        return line
            time.sleep(0.05)
        raise AssertionError(f"no such line within {timeout_s} s:\n{self.output}")

    def signal(self, sig: int, timeout_s: float = 20.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(sig)
        rc = self.process.wait(timeout_s)
        self._reader.join(5.0)
        return rc

    def terminate(self) -> int:
        return self.signal(signal.SIGTERM)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(10)


class MqttProbe:
    """A plain MQTT client subscribed to the machine's topics (paho, on its own thread)."""

    def __init__(self, host: str, port: int, machine: str = MACHINE) -> None:
        self.base = f"servonet/{machine}"
        self.messages: list[tuple[str, dict[str, Any] | None, bool]] = []
        self._cond = threading.Condition()
        self.client = paho.Client(paho.CallbackAPIVersion.VERSION2)
        self.client.on_message = self._on_message
        self.client.connect(host, port)
        self.client.subscribe(f"{self.base}/#", qos=1)
        self.client.loop_start()

    def _on_message(self, _client: Any, _userdata: Any, message: Any) -> None:
        try:
            doc = json.loads(message.payload)
        except ValueError:
            doc = None
        with self._cond:
            self.messages.append((message.topic, doc, bool(message.retain)))
            self._cond.notify_all()

    def on(self, topic: str) -> list[dict[str, Any]]:
        with self._cond:
            return [d for t, d, _ in self.messages if t == f"{self.base}/{topic}" and d is not None]

    def wait_for(self, topic: str, pred: Callable[[dict[str, Any]], bool], timeout_s: float = 10.0,
                 start: int = 0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for t, d, _ in self.messages[start:]:
                    if t == f"{self.base}/{topic}" and d is not None and pred(d):
                        return d
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"nothing on {topic} matched within {timeout_s} s")
                self._cond.wait(left)

    def mark(self) -> int:
        with self._cond:
            return len(self.messages)

    def command(self, payload: dict[str, Any] | bytes, timeout_s: float = 10.0) -> dict[str, Any]:
        """Publish a command and return its reply (matched by id; id None for unreadable ones)."""
        start = self.mark()
        raw = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        cid = payload.get("id") if isinstance(payload, dict) else None
        self.client.publish(f"{self.base}/cmd", raw, qos=1).wait_for_publish(timeout_s)
        return self.wait_for("reply", lambda d: d.get("id") == cid, timeout_s, start)

    def position(self, axis: str, timeout_s: float = 5.0) -> float:
        """The position in the next telemetry sample of ``axis`` (not an older one)."""
        sample = self.wait_for(f"axis/{axis}", lambda _: True, timeout_s, self.mark())
        return float(sample["position_m"])

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


