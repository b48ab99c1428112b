"""Helpers for the tests with a real EtherCAT master: a veth pair, the emulated line as a process.

``servonet run --drives-only --ethercat-iface B`` serves the drives on one end of a veth pair;
pysoem (SOEM's Python binding) is the master on the other end. Creating the pair needs root (CI
runs as root); the names are unique per process so parallel runs do not clash.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

SERVONET = str(Path(sys.executable).with_name("servonet"))
REPO = Path(__file__).resolve().parents[2]
GANTRY = REPO / "master" / "machines" / "ethercat_gantry.toml"
READY_TEXT = "servonet ready"
#: Start-up compiles the drives' kernels (numba): generous, a busy machine is slow at it.
READY_TIMEOUT_S = 240.0


def ip_command() -> str | None:
    return shutil.which("ip") or next((p for p in ("/usr/sbin/ip", "/sbin/ip") if os.path.exists(p)), None)


def can_make_veth() -> str | None:
    """None when a veth pair can be made here; else why not (the reason of a skip)."""
    if os.geteuid() != 0:
        return "a veth pair and raw sockets need root (CI runs as root)"
    if ip_command() is None:
        return "no `ip` command (iproute2; .ci/run installs it)"
    return None


class VethPair:
    """Two ends of a virtual Ethernet cable, up, without IPv6 chatter; removed by :meth:`close`."""

    def __init__(self, tag: str) -> None:
        ip = ip_command()
        assert ip is not None
        self.ip = ip
        stem = f"sn{tag}{os.getpid() % 100000}"[:12]
        self.master_end, self.line_end = f"{stem}m", f"{stem}s"
        subprocess.run([ip, "link", "add", self.master_end, "type", "veth", "peer", "name", self.line_end],
                       check=True, capture_output=True, timeout=30)
        for end in (self.master_end, self.line_end):
            disable = Path(f"/proc/sys/net/ipv6/conf/{end}/disable_ipv6")
            if disable.exists():
                disable.write_text("1")
            subprocess.run([ip, "link", "set", end, "up"], check=True, capture_output=True, timeout=30)

    def close(self) -> None:
        subprocess.run([self.ip, "link", "del", self.master_end], capture_output=True, timeout=30)


class LineProcess:
    """``servonet run --drives-only --ethercat-iface IFACE`` as a child process, its output kept."""

    def __init__(self, iface: str, *extra: str, config: Path = GANTRY) -> None:
        self.args = [SERVONET, "run", "--config", str(config), "--drives-only", "--ethercat-iface", iface,
                     "--quiet", *extra]
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=REPO, start_new_session=True)
        self.lines: deque[str] = deque(maxlen=2000)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if READY_TEXT in line:
                self._ready.set()

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"the line did not come up (exit {self.proc.poll()}):\n" + self.output())

    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM, then wait; the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        self._reader.join(timeout_s)
        return self.proc.returncode


def generous_soem_timeouts() -> None:
    """SOEM's defaults (2 ms for a frame to come back, 20 ms for a SII word) suit an ESC in silicon;
    an emulator in a Python process on a busy 2-core machine needs ten to twenty-five times that. A master
    configuration, not a change of protocol: the frames and their order stay the same."""
    import pysoem

    t = pysoem.settings.timeouts
    t.ret = 50_000
    t.safe = 200_000
    t.eeprom = 200_000
    t.tx_mailbox = 200_000
    t.rx_mailbox = 3_000_000
    t.state = 10_000_000
