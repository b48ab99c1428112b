"""Fixtures of the daemon tests; the helpers are in ``daemon_kit`` (next to this file).

The mosquitto broker is started once per module, since the daemons of a module share it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from daemon_kit import DaemonProcess, free_port, mqtt_fixtures  # noqa: E402


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, int]]:
    """One anonymous mosquitto for the module (``tests/servonetd/conftest.py``'s launcher)."""
    b = mqtt_fixtures._Mosquitto(tmp_path_factory.mktemp("broker"), free_port())
    try:
        yield b.host, b.port
    finally:
        b.stop()


@pytest.fixture
def daemons(tmp_path: Path) -> Iterator[Callable[..., DaemonProcess]]:
    """Start ``servonet run`` processes; any still running is killed at teardown."""
    started: list[DaemonProcess] = []

    def start(*args: str) -> DaemonProcess:
        started.append(DaemonProcess(list(args), tmp_path))
        return started[-1]

    yield start
    for d in started:
        d.close()
