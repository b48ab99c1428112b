"""The CANopen frames an EtherCAT line carried, read back from a capture of the line.

On the EtherCAT-like bus the master speaks CiA 301 to its drives (CANopen over EtherCAT): its
PDOs are slices of the cyclic process image, its SDOs CoE mailbox messages, and the link
(:class:`fieldbus.ethercat.link.EthercatLink`) maps them to and from the COB-IDs the master
would use on CAN. A capture of the line (an Ethernet pcap, as ``servonet demo --trace`` writes
with ``[bus] kind = "ethercat"``, or one taken on the master's port) holds all of it, and this
module reads it back the way the link maps it, so that a tool written for CAN traces (the twin's
experiment reader) reads the line too:

* the configuration the master wrote, learnt from the capture itself: station addresses
  (APWR 0x0010, by auto-increment position), configured station aliases (FPRD 0x0012: a
  CANopen node ID when 1..127, else the position + 1, as :class:`fieldbus.ethercat.master.
  EthercatMaster` assigns them), the process-data FMMUs (FPWR 0x0600: each slave's outputs and
  inputs in the logical address space) and the mailbox SyncManager SM0 (FPWR 0x0800);
* per cycle, the frame that reads the inputs (LRD or LRW over the input FMMUs) is the cycle's
  SYNC (0x080), followed by each slave's TxPDOs from its input bytes (0x180 + 0x100 (n - 1) +
  node); the outputs written after it (LWR or LRW) are its RxPDOs (0x200 + ...), in the order
  the master's step sends them on CAN;
* CoE SDO requests written to a slave's SM0 are SDO client frames (0x600 + node), responses
  read from SM1 server frames (0x580 + node).

A datagram is taken from the copy that came back (working counter above zero: a slave
processed it), except the station address assignment, whose auto-increment address the slaves
count up on the way: that one is read from the copy sent. Each PDO's length within a slave's
image is the caller's (the machine file's mapping); without one, a slave's whole image is its
PDO 1 when it fits a CAN frame, and no PDO otherwise.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import can

from fieldbus.ethercat.coe import CoeService, Mailbox, MailboxType, split_coe
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame
from fieldbus.ethercat.slave import FMMU_BYTES, FMMU_TYPE_READ, FMMU_TYPE_WRITE, SM_BYTES, Reg
from fieldbus.trace.pcap import EthernetPcapReader

#: node ID -> (RxPDO lengths, TxPDO lengths) in bytes, in the order of the slave's image
PdoLengths = Mapping[int, tuple[Sequence[int], Sequence[int]]]

COB_SYNC = 0x080
_FMMU = struct.Struct("<IHBBHBBB3x")
_SM = struct.Struct("<HHBBBB")
_CAN_MAX_BYTES = 8
_LOGICAL = (Command.LRD, Command.LWR, Command.LRW)


@dataclass
class _Slave:
    station: int
    position: int
    alias: int = 0
    outputs: tuple[int, int] | None = None  # logical start, length
    inputs: tuple[int, int] | None = None
    mailbox_out: tuple[int, int] | None = None  # SM0: physical start, length
    mailbox_in: tuple[int, int] | None = None  # SM1

    @property
    def node_id(self) -> int:
        return self.alias if 1 <= self.alias <= 127 else self.position % 127 + 1


@dataclass
class LineCapture:
    """What the capture showed of the line's configuration, by station address."""

    slaves: dict[int, _Slave] = field(default_factory=dict)

    def node_ids(self) -> dict[int, int]:
        """Station address -> CANopen node ID."""
        return {s.station: s.node_id for s in self.slaves.values()}


def _pieces(lengths: Sequence[int] | None, image: int, what: str, node: int) -> list[tuple[int, int]]:
    """(offset, length) of each PDO in a slave image of ``image`` bytes."""
    if lengths is None:
        return [(0, image)] if 0 < image <= _CAN_MAX_BYTES else []
    if sum(lengths) > image:
        raise ValueError(f"node {node}: the {what} PDOs of {list(lengths)} bytes do not fit the "
                         f"{image} bytes its FMMU maps in the capture: the PDO mapping given "
                         "is not the line's")
    out, at = [], 0
    for n in lengths:
        if n > _CAN_MAX_BYTES:
            raise ValueError(f"node {node}: a {what} PDO of {n} bytes has no CAN frame (at most 8)")
        out.append((at, n))
        at += n
    return out


def _slice(dg: Datagram, start: int, length: int) -> bytes | None:
    """The bytes of the logical range ``start``..+``length`` in the logical datagram ``dg``."""
    lo = dg.address
    if start < lo or start + length > lo + len(dg.data):
        return None
    return bytes(dg.data[start - lo:start - lo + length])


class EthercatCanopenReader:
    """Iterate the CANopen frames of an EtherCAT capture (see the module doc), in line order.

    ``pdo_lengths`` gives each node's PDO lengths (node ID -> (RxPDO lengths, TxPDO lengths)).
    After the iteration :attr:`capture` holds the configuration that was learnt.
    """

    def __init__(self, path: str | os.PathLike[str], pdo_lengths: PdoLengths | None = None) -> None:
        self.path = path
        self.pdo_lengths = dict(pdo_lengths or {})
        self.capture = LineCapture()
        self._pieces: dict[tuple[int, int, tuple[int, int], int], list[tuple[int, int]]] = {}

    def _lengths(self, slave: _Slave, kind: int) -> list[tuple[int, int]]:
        rng = slave.outputs if kind == 0 else slave.inputs
        if rng is None:
            return []
        # every cycle asks; the answer changes only with the slave's FMMU (a new set-up)
        key = (slave.station, kind, rng, slave.node_id)
        pieces = self._pieces.get(key)
        if pieces is None:
            given = self.pdo_lengths.get(slave.node_id)
            pieces = self._pieces[key] = _pieces(None if given is None else given[kind], rng[1],
                                                 "RxPDO" if kind == 0 else "TxPDO", slave.node_id)
        return pieces

    def __iter__(self) -> Iterator[can.Message]:
        slaves = self.capture.slaves
        for t_ns, raw in EthernetPcapReader(self.path):
            try:
                frame = EthercatFrame.decode(raw)
            except ValueError:
                continue  # not an EtherCAT frame (another protocol on the port)
            t_s = t_ns * 1e-9
            for dg in frame.datagrams:
                cmd = dg.cmd
                if cmd is Command.APWR and dg.ado == Reg.STATION_ADDRESS and dg.wkc == 0 \
                        and len(dg.data) == 2:
                    station = int.from_bytes(dg.data, "little")
                    slaves[station] = _Slave(station, (-dg.adp) & 0xFFFF)
                    continue
                if dg.wkc == 0:
                    continue
                if cmd in _LOGICAL:
                    yield from self._cyclic(dg, t_s)
                    continue
                slave = slaves.get(dg.adp) if cmd in (Command.FPRD, Command.FPWR, Command.FPRW) else None
                if slave is None:
                    continue
                if cmd is Command.FPRD and dg.ado == Reg.STATION_ALIAS and len(dg.data) == 2:
                    slave.alias = int.from_bytes(dg.data, "little")
                elif cmd is Command.FPWR and Reg.FMMU <= dg.ado < Reg.SM:
                    self._fmmus(slave, dg)
                elif cmd is Command.FPWR and Reg.SM <= dg.ado < Reg.SM + 2 * SM_BYTES:
                    self._mailbox_sms(slave, dg)
                else:
                    yield from self._mailbox(slave, dg, t_s)

    def _fmmus(self, slave: _Slave, dg: Datagram) -> None:
        if (dg.ado - Reg.FMMU) % FMMU_BYTES:
            return  # a part of an FMMU: not a set-up
        data = bytes(dg.data)
        for k in range(len(data) // FMMU_BYTES):
            logical, length, _sb, _eb, _phys, _pb, kind, active = _FMMU.unpack_from(data, k * FMMU_BYTES)
            if not active or not length:
                continue
            if kind & FMMU_TYPE_WRITE:
                slave.outputs = (logical, length)
            elif kind & FMMU_TYPE_READ:
                slave.inputs = (logical, length)

    def _mailbox_sms(self, slave: _Slave, dg: Datagram) -> None:
        data = bytes(dg.data)
        if (dg.ado - Reg.SM) % SM_BYTES:
            return
        for k in range(len(data) // SM_BYTES):
            number = (dg.ado - Reg.SM) // SM_BYTES + k
            start, length, _control, _status, activate, _pdi = _SM.unpack_from(data, k * SM_BYTES)
            if number == 0:
                slave.mailbox_out = (start, length) if activate & 1 else None
            elif number == 1:
                slave.mailbox_in = (start, length) if activate & 1 else None

    def _mailbox(self, slave: _Slave, dg: Datagram, t_s: float) -> Iterator[can.Message]:
        out, back = slave.mailbox_out, slave.mailbox_in
        if dg.cmd is Command.FPWR and out is not None and dg.ado == out[0]:
            service_wanted, cob = CoeService.SDO_REQUEST, 0x600
        elif dg.cmd is Command.FPRD and back is not None and dg.ado == back[0]:
            service_wanted, cob = CoeService.SDO_RESPONSE, 0x580
        else:
            return
        try:
            mbx = Mailbox.decode(dg.data)
            if mbx.type != MailboxType.COE:
                return
            service, _number, payload = split_coe(mbx.data)
        except ValueError:
            return
        if service == service_wanted and len(payload) >= 8:
            yield can.Message(timestamp=t_s, arbitration_id=cob + slave.node_id, is_extended_id=False,
                              data=payload[:8])

    def _cyclic(self, dg: Datagram, t_s: float) -> Iterator[can.Message]:
        slaves = list(self.capture.slaves.values())
        if dg.cmd in (Command.LRD, Command.LRW):
            read: list[tuple[_Slave, bytes]] = []
            for s in slaves:
                image = None if s.inputs is None else _slice(dg, *s.inputs)
                if image is not None:
                    read.append((s, image))
            if read:
                yield can.Message(timestamp=t_s, arbitration_id=COB_SYNC, is_extended_id=False, data=b"")
                for s, image in read:
                    for k, (at, n) in enumerate(self._lengths(s, 1)):
                        yield can.Message(timestamp=t_s, arbitration_id=0x180 + 0x100 * k + s.node_id,
                                          is_extended_id=False, data=image[at:at + n])
        if dg.cmd in (Command.LWR, Command.LRW):
            for s in slaves:
                if s.outputs is None:
                    continue
                image = _slice(dg, *s.outputs)
                if image is None:
                    continue
                for k, (at, n) in enumerate(self._lengths(s, 0)):
                    yield can.Message(timestamp=t_s, arbitration_id=0x200 + 0x100 * k + s.node_id,
                                      is_extended_id=False, data=image[at:at + n])
