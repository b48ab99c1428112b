"""Our frames as Wireshark's EtherCAT dissectors read them (pcap, LINKTYPE_ETHERNET 1).

Fields (``tshark -G fields``): ecat.cmd, ecat.idx, ecat.adp, ecat.ado, ecat.lad, ecat.subframe.length,
ecat.cnt (working counter), ecat.subframe.more; ecat_mailbox.type/.counter, ecat_mailbox.coe.type
(2 SDO request, 3 SDO response), ecat_mailbox.coe.sdoidx/.sdosub.
"""

from __future__ import annotations

import shutil
import struct
import subprocess
from pathlib import Path

import pytest

from fieldbus.cia301.sdo_client import SdoClientError
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame, auto_increment_address
from fieldbus.trace.pcap import EthernetPcapWriter

TSHARK = shutil.which("tshark") or "/usr/bin/tshark"


def tshark(pcap: Path, *args: str) -> str:
    out = subprocess.run([TSHARK, "-r", str(pcap), *args], capture_output=True, text=True, timeout=60, check=True)
    return out.stdout


def fields(pcap: Path, display_filter: str, *names: str) -> list[list[str]]:
    args = ["-Y", display_filter, "-T", "fields"]
    for n in names:
        args += ["-e", n]
    return [line.split("\t") for line in tshark(pcap, *args).splitlines()]


@pytest.fixture
def capture(make_line, tmp_path: Path) -> Path:  # noqa: ANN001
    pcap = tmp_path / "ecat.pcap"
    with pcap.open("wb") as fh:
        trace = EthernetPcapWriter(fh)
        line = make_line(3, trace=trace)
        m = line.master
        line.run(m.bring_up())
        line.run(m.run_cyclic(0.001, 2))
        line.bus.transfer(EthercatFrame([
            Datagram.physical(Command.BRD, 0, 0x0000, 1),
            Datagram.physical(Command.APRD, auto_increment_address(2), 0x0010, 2),
            Datagram.physical(Command.FPRD, 0x1002, 0x0130, 2),
            Datagram.physical(Command.BWR, 0, 0x0900, 4),
        ]))
        assert line.run(m.sdo_upload(1, 0x1018, 2)) == struct.pack("<I", 0)
        with pytest.raises(SdoClientError):
            line.run(m.sdo_upload(1, 0x3000, 0))
        trace.close()
    return pcap


def test_pcap_is_ethernet_and_every_frame_is_ecat(capture: Path) -> None:
    """tshark recognises the link type and dissects every record as EtherCAT, none malformed."""
    assert struct.unpack_from("<I", capture.read_bytes(), 20)[0] == 1  # pcap header: LINKTYPE_ETHERNET
    protocols = {r[0] for r in fields(capture, "frame", "frame.protocols")}
    assert protocols == {"eth:ethertype:ecatf:ecat", "eth:ethertype:ecatf:ecat:ecat_mailbox"}, protocols
    total = len(tshark(capture).splitlines())
    assert total > 50
    assert len(fields(capture, "ecat", "frame.number")) == total
    assert fields(capture, "_ws.malformed || _ws.expert.severity >= error", "frame.number") == []


def test_datagram_fields_as_we_meant_them(capture: Path) -> None:
    """The crafted frame comes back with BRD WKC 3, APRD 1 (ADP -2 + 3 = 1), FPRD 1, BWR 3."""
    rows = fields(capture, "ecat.cmd == 0x01", "ecat.cmd", "ecat.adp", "ecat.ado", "ecat.subframe.length",
                  "ecat.cnt", "ecat.subframe.more")
    sent, back = rows
    assert sent[0] == "0x07,0x01,0x04,0x08"
    assert sent[1] == "0x0000,0xfffe,0x1002,0x0000"
    assert sent[2] == "0x0000,0x0010,0x0130,0x0900"
    assert sent[3] == "1,2,2,4"
    assert sent[4] == "0,0,0,0"
    assert back[1] == "0x0003,0x0001,0x1002,0x0003"  # BRD/APRD/BWR: every slave incremented ADP
    assert back[4] == "3,1,1,3"
    assert back[5] == "1,1,1,0"  # "more follows" on all but the last


def test_cyclic_lrw_with_logical_address_and_working_counter(capture: Path) -> None:
    """LRW over the 30-byte image at logical 0x00010000; returned frames carry WKC 9 (3 x (2 + 1))."""
    rows = fields(capture, "ecat.cmd == 0x0c", "ecat.lad", "ecat.subframe.length", "ecat.cnt")
    assert len(rows) == 4  # two cycles, out and back
    assert [r[0] for r in rows] == ["0x00010000"] * 4
    assert [r[1] for r in rows] == ["30"] * 4
    assert [r[2] for r in rows] == ["0", "9", "0", "9"]
    verbose = tshark(capture, "-V", "-Y", "ecat.cmd == 0x0c && ecat.cnt == 9")
    assert "Logical ReadWrite" in verbose and "Working Cnt: 9" in verbose


def test_coe_sdo_mailboxes_are_dissected(capture: Path) -> None:
    """ecat_mailbox: type 3 (CoE); SDO request (2) for 0x1018:02 written to SM0, the response (3) read from SM1."""
    req = fields(capture, "ecat_mailbox.coe.sdoidx == 0x1018 && ecat_mailbox.coe.type == 2 && ecat.cnt == 1",
                 "ecat.cmd", "ecat.ado", "ecat_mailbox.type", "ecat_mailbox.length", "ecat_mailbox.coe.sdosub")
    assert req
    assert req[-1] == ["0x05", "0x1000", "3", "10", "0x02"]
    resp = fields(capture, "ecat_mailbox.coe.type == 3 && ecat.cnt == 1 && ecat.adp == 0x1002",
                  "ecat.cmd", "ecat.ado", "ecat_mailbox.type", "ecat_mailbox.address")
    assert resp and all(r[:3] == ["0x04", "0x1080", "3"] for r in resp)
    assert all(r[3] == "0x1002" for r in resp)  # the slave's station address as the mailbox source
    abort = fields(capture, "ecat_mailbox.coe.sdoidx == 0x3000", "ecat_mailbox.coe.type")
    assert abort and all(r == ["2"] for r in abort)
    counters = [int(r[0]) for r in fields(capture, "ecat_mailbox.coe.type == 2 && ecat.cnt == 1",
                                          "ecat_mailbox.counter")]
    assert set(counters) <= set(range(1, 8)) and len(set(counters)) > 1
