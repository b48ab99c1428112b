"""MQTT fixtures: a real mosquitto broker per test, on a free loopback port.

Only MQTT-related fixtures belong here.
"""

from __future__ import annotations

import getpass
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
OPENSSL = shutil.which("openssl") or "/usr/bin/openssl"
HOST = "127.0.0.1"
START_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class BrokerCredentials:
    host: str
    port: int
    username: str
    password: str


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((HOST, 0))
        return int(sock.getsockname()[1])


def _accepts(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.2):
            return True
    except OSError:
        return False


class _Mosquitto:
    """One mosquitto process with a generated configuration file."""

    def __init__(
        self, directory: Path, port: int, password_file: Path | None = None,
        extra: tuple[str, ...] = (),
    ) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.host = HOST
        self.port = port
        self.log_path = directory / "mosquitto.log"
        lines = [
            f"listener {port} {HOST}",
            # Started as root (CI containers), mosquitto would switch to user "mosquitto",
            # who cannot read pytest's private tmp directory; as anyone else it ignores this.
            f"user {getpass.getuser()}",
            "persistence false",
            "set_tcp_nodelay true",
            "log_dest stderr",
            "log_type error",
            "log_type warning",
        ]
        if password_file is None:
            lines.append("allow_anonymous true")
        else:
            lines += ["allow_anonymous false", f"password_file {password_file}"]
        lines += extra
        config = directory / "mosquitto.conf"
        config.write_text("\n".join(lines) + "\n")
        self._log = self.log_path.open("wb")
        self.process = subprocess.Popen(
            [MOSQUITTO, "-c", str(config)], stdout=self._log, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while not _accepts(port):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(
                    f"mosquitto did not start on {HOST}:{port}: {self.log_path.read_text()}"
                )
            time.sleep(0.02)

    def stop(self) -> None:
        if self._log.closed:
            return
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()


@pytest.fixture
def free_tcp_port() -> int:
    """A loopback port nothing listens on (yet)."""
    return _free_port()


@pytest.fixture
def mosquitto_launcher(tmp_path: Path) -> Iterator[Callable[[int], _Mosquitto]]:
    """Start an anonymous mosquitto on a given port when the test chooses (``.stop()`` to end
    it early); every one still running is stopped at teardown."""
    brokers: list[_Mosquitto] = []

    def launch(port: int) -> _Mosquitto:
        brokers.append(_Mosquitto(tmp_path / f"broker{len(brokers)}", port))
        return brokers[-1]

    yield launch
    for broker in brokers:
        broker.stop()


@pytest.fixture
def mosquitto(tmp_path: Path) -> Iterator[tuple[str, int]]:
    """An anonymous mosquitto broker: yields (host, port)."""
    broker = _Mosquitto(tmp_path / "broker", _free_port(), None)
    try:
        yield HOST, broker.port
    finally:
        broker.stop()


@pytest.fixture
def mosquitto_with_passwords(tmp_path: Path) -> Iterator[BrokerCredentials]:
    """A mosquitto broker that only lets in one user, from a ``mosquitto_passwd`` file."""
    directory = tmp_path / "broker"
    directory.mkdir()
    password_file = directory / "passwords"
    username, password = "servonet", "s3rv0-pass"
    subprocess.run(
        [MOSQUITTO_PASSWD, "-b", "-c", str(password_file), username, password],
        check=True, capture_output=True,
    )
    broker = _Mosquitto(directory, _free_port(), password_file)
    try:
        yield BrokerCredentials(HOST, broker.port, username, password)
    finally:
        broker.stop()


@dataclass(frozen=True)
class TlsBroker:
    host: str
    port: int
    cafile: Path  # the broker's self-signed certificate: its own trust anchor
    untrusted_cafile: Path  # a certificate that did not sign the broker's


def _self_signed(directory: Path, name: str) -> tuple[Path, Path]:
    cert, key = directory / f"{name}.crt", directory / f"{name}.key"
    subprocess.run(
        [OPENSSL, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-days", "2", "-subj", f"/CN={name}", "-addext", f"subjectAltName=IP:{HOST}",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )
    return cert, key


@pytest.fixture
def mosquitto_tls(tmp_path: Path) -> Iterator[TlsBroker]:
    """A mosquitto broker that speaks only TLS, with a self-signed certificate for 127.0.0.1."""
    directory = tmp_path / "broker"
    directory.mkdir()
    cert, key = _self_signed(directory, "servonet-broker")
    other, _ = _self_signed(directory, "someone-else")
    broker = _Mosquitto(directory, _free_port(), extra=(f"certfile {cert}", f"keyfile {key}"))
    try:
        yield TlsBroker(HOST, broker.port, cert, other)
    finally:
        broker.stop()
