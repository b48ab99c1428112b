"""The raw-Ethernet transport of the emulated line (fieldbus.ethercat.raw_socket) and the errors of
``servonet run --ethercat-iface`` (exit code 2 naming what is missing).

The frame path is checked on simulated time with the bytes a master would send; the pysoem test
(test_soem_line.py) runs it on a veth pair against SOEM.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fieldbus.clock import SimClock
from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame, auto_increment_address
from fieldbus.ethercat.raw_socket import (
    SOURCE_MAC_RETURNED,
    RawEthercatLine,
    RawSocketError,
    open_raw_socket,
)
from fieldbus.ethercat.slave import EthercatSlave

SERVONET = str(Path(sys.executable).with_name("servonet"))
REPO = Path(__file__).resolve().parents[2]
GANTRY = str(REPO / "master" / "machines" / "ethercat_gantry.toml")


def servonet_run(*args: str, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*prefix, SERVONET, "run", *args], capture_output=True, text=True, timeout=300, cwd=REPO)


def test_no_such_interface_exits_2_naming_it() -> None:
    out = servonet_run("--config", GANTRY, "--drives-only", "--ethercat-iface", "snnosuch0")
    assert out.returncode == 2
    assert "snnosuch0" in out.stderr and "no network interface" in out.stderr


@pytest.mark.skipif(shutil.which("setpriv") is None or os.geteuid() != 0,
                    reason="needs root and setpriv to take CAP_NET_RAW away")
def test_without_cap_net_raw_exits_2_saying_so() -> None:
    """Root without CAP_NET_RAW (dropped from the bounding set) cannot open AF_PACKET sockets."""
    out = servonet_run("--config", GANTRY, "--drives-only", "--ethercat-iface", "lo",
                       prefix=("setpriv", "--bounding-set", "-net_raw"))
    assert out.returncode == 2
    assert "needs root or CAP_NET_RAW" in out.stderr


@pytest.mark.parametrize(("args", "says"), [
    (("--config", GANTRY, "--ethercat-iface", "lo"), "needs --drives-only"),
    (("--config", str(REPO / "master" / "machines" / "default_gantry.toml"), "--drives-only", "--ethercat-iface", "lo"),
     "bus.kind"),
    (("--config", GANTRY, "--drives-only", "--ethercat-iface", "lo", "--trace", "x.log"), ".pcap"),
])
def test_what_the_line_needs_is_checked_first(args: tuple[str, ...], says: str) -> None:
    out = servonet_run(*args)
    assert out.returncode == 2 and says in out.stderr, out.stderr


def test_the_exception_names_the_interface() -> None:
    with pytest.raises(RawSocketError) as err:
        open_raw_socket("snnosuch1")
    assert err.value.missing_interface and "snnosuch1" in str(err.value)


def test_a_frame_passes_every_slave_and_comes_back_marked(make_line) -> None:  # noqa: ANN001
    """serve(): the datagrams are processed by the slaves in line order (APRD -position reaches one
    slave, BRD counts all, ADP incremented by each), the returned frame's source MAC has bit 1 of its
    first byte set (ETG.1000.4, an ESC's port 0), and the firmware reacts after the frame has gone:
    an AL control write is seen in AL status by the next frame, not by the one that wrote it."""
    template = make_line(3)
    line = RawEthercatLine("lo", SimClock())
    for slave in template.slaves:
        line.attach(EthercatSlave(template.devices[template.slaves.index(slave)], dc=False))
    raw = EthercatFrame([
        Datagram.physical(Command.BRD, 0, 0x0000, 1),
        Datagram.physical(Command.APRD, auto_increment_address(1), 0x0130, 2),
        Datagram.physical(Command.BWR, 0, 0x0120, bytes([AlState.PRE_OP, 0])),
        Datagram.physical(Command.BRD, 0, 0x0130, 2),
    ], src=bytes.fromhex("010101010101")).encode()
    back = line.serve(raw)
    assert back is not None and len(back) == len(raw)
    frame = EthercatFrame.decode(back)
    assert frame.src[0] == 0x01 | SOURCE_MAC_RETURNED and frame.src[1:] == bytes.fromhex("0101010101")
    brd, aprd, bwr, status = frame.datagrams
    assert (brd.wkc, brd.adp) == (3, 3)
    assert (aprd.wkc, aprd.adp) == (1, 2)
    assert bwr.wkc == 3
    assert status.data[0] == AlState.INIT  # the firmware had not reacted yet while the frame passed
    again = EthercatFrame.decode(line.serve(raw) or b"")
    assert again.datagrams[3].data[0] == AlState.INIT | 0x10  # refused: no mailbox SyncManagers set up
    assert [s.state for s in line.slaves] == [AlState.INIT] * 3
    assert line.counters.frames == 2 and line.counters.malformed == 0
    assert line.serve(raw[:20]) is None and line.counters.malformed == 1


def test_frames_queued_behind_a_stall_do_not_throw_the_drift_loop() -> None:
    """On a real wire a host stall queues the master's frames, which then pass back to back, each
    with its FRMW 0x0910: two compensation samples microseconds apart carry no drift information.
    The ESC's rate correction stays within a clock trim (100 ppm), so SYNC0 keeps its grid."""
    from fieldbus.ethercat.dc import DcClock, DcUnit

    unit = DcUnit(DcClock(drift_ppm=12.0))
    t = 1_000_000_000
    unit.compensate(unit.system_ns(t) - 5_000, t)
    unit.compensate(unit.system_ns(t + 1_000) - 5_000, t + 1_000)  # 1 us later
    assert abs(unit._rate) <= DcUnit.MAX_RATE
    due = unit.system_ns(t) + 1_000_000
    assert abs(unit.true_ns_at_system(due) - (t + 1_000_000)) < 10_000  # the next pulse ~1 ms ahead
