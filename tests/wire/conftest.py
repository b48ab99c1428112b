"""One ``servonet run --drives-only`` process per module, driven from outside over socketcand.

The process is started as users start it (``daemon_kit.DaemonProcess``, the daemon tests'
launcher); every test of a module talks to the same daemon, each with its own node
or putting its node back the way it found it (NMT reset).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "daemon"))

from daemon_kit import DaemonProcess, free_port, machine_file  # noqa: E402


@dataclass
class WireDaemon:
    process: DaemonProcess | None
    port: int
    directory: Path


#: Start-up includes the drives' numba compilation; this host is at times stopped for seconds.
READY_TIMEOUT_S = 180.0


@pytest.fixture(scope="module")
def wire_daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[WireDaemon]:
    directory = tmp_path_factory.mktemp("wire")
    if os.environ.get("SERVONET_WIRE_PORT"):  # a daemon already running (--drives-only), e.g. yours
        yield WireDaemon(None, int(os.environ["SERVONET_WIRE_PORT"]), directory)
        return
    port = free_port()
    d = DaemonProcess(["--config", str(machine_file(directory)), "--quiet", "--drives-only",
                       "--no-uplink", "--no-mqtt", "--socketcand-port", str(port)], directory)
    try:
        d.wait_ready(READY_TIMEOUT_S)
        yield WireDaemon(d, port, directory)
        assert d.terminate() == 0, d.output
    finally:
        d.close()
