"""The ESC's logical datagrams through a plan worked out once (EthercatSlave._logical_plan) against
the general walk over the FMMUs and SyncManagers (ETG.1000.4: FMMU mapping, SyncManager access
rules, the working counter of LRD +1, LWR +1, LRW +1/+2 per slave).

Randomly set-up FMMUs (read, write, both; overlapping, partly outside the datagram) and
SyncManagers (process data and mailboxes, either direction, enabled or not, deactivated by the
PDI or not), random LRD/LWR/LRW datagrams: the data that comes back, the working counter, the
ESC's memory and the firmware's flags are the same either way, and the plan follows a change of
the set-up (a SyncManager deactivated, an FMMU moved) as the general walk does.
"""

from __future__ import annotations

import random
import struct

from fieldbus.ethercat.frame import Command, Datagram
from fieldbus.ethercat.slave import (
    FMMU_BYTES,
    N_FMMU,
    N_SM,
    SM_BYTES,
    EthercatSlave,
    Reg,
)
from tests.ethercat.conftest import device_od

_LOGICAL_BASE = 0x10000


def _slave() -> EthercatSlave:
    return EthercatSlave(od=device_od(1), node_id=1)


def _configure(slave: EthercatSlave, rng: random.Random) -> None:
    mem = slave.mem
    for n in range(N_SM):
        start = rng.choice((0x0F80, 0x1000, 0x1008, 0x1010, 0x1100, 0x1104))
        length = rng.choice((0, 4, 8, 16))
        control = rng.choice((0x00, 0x02, 0x04, 0x06, 0x20, 0x24, 0x26))  # buffered/mailbox, read/write
        activate = rng.choice((0, 1))
        pdi = rng.choice((0, 0, 1))
        status = rng.choice((0, 0x08))  # mailbox full or not
        struct.pack_into("<HHBBBB", mem, Reg.SM + SM_BYTES * n, start, length, control, status, activate, pdi)
    for n in range(N_FMMU):
        logical = _LOGICAL_BASE + rng.choice((0, 2, 4, 8, 12, 40))
        length = rng.choice((0, 2, 4, 8))
        phys = rng.choice((0x0F7E, 0x1000, 0x1004, 0x1008, 0x1010, 0x1100, 0xFFFC))
        typ = rng.choice((1, 2, 3, 0))
        act = rng.choice((0, 1, 1))
        struct.pack_into("<IHBBHBBB", mem, Reg.FMMU + FMMU_BYTES * n, logical, length, 0, 7, phys, 0, typ, act)
    slave._sms = None
    slave._fmmus = None
    for a in range(0x1000, 0x1200):
        mem[a] = rng.randrange(256)


def _flags(slave: EthercatSlave) -> tuple[bool, bool]:
    return slave._outputs_written, slave._inputs_read


def _run(slave: EthercatSlave, dg: Datagram, *, planned: bool) -> tuple[bytes, int, bytes, tuple[bool, bool]]:
    copy = Datagram(dg.cmd, dg.address, bytearray(dg.data), wkc=dg.wkc)
    slave._reset_frame_flags()
    if planned:
        slave._logical(copy)
    else:
        slave._logical_through_fmmus(copy, slave._fmmu_list())
    return bytes(copy.data), copy.wkc, bytes(slave.mem), _flags(slave)


def test_logical_plan_matches_the_general_walk_on_random_set_ups() -> None:
    rng = random.Random(20261224)
    slave = _slave()
    compared = planned_cases = 0
    for _case in range(400):
        _configure(slave, rng)
        for _ in range(6):
            cmd = rng.choice((Command.LRD, Command.LWR, Command.LRW))
            address = _LOGICAL_BASE + rng.choice((0, 1, 2, 4, 6, 10))
            data = bytes(rng.randrange(256) for _ in range(rng.choice((1, 2, 4, 8, 12))))
            dg = Datagram.logical(cmd, address, data, idx=0)
            dg.wkc = rng.choice((0, 5))
            before = bytes(slave.mem)
            reference = _run(slave, dg, planned=False)
            slave.mem[:] = before
            got = _run(slave, dg, planned=True)
            assert got[:2] == reference[:2], (cmd, hex(address), data.hex())
            assert got[2] == reference[2]
            assert got[3] == reference[3]
            compared += 1
            key = (cmd, address, address + len(data))
            planned_cases += slave._plans.get(key) is not None
            # and once more from the plan kept (the cyclic case: the same datagram every cycle)
            slave.mem[:] = before
            assert _run(slave, dg, planned=True) == reference
    assert compared == 2400
    # the plan is used for most set-ups; the rest (a mailbox or a register touched) go the general way
    assert planned_cases > compared // 3, planned_cases


def test_a_plan_follows_the_syncmanagers_and_fmmus_as_they_change() -> None:
    """The outputs SM deactivated by the firmware (out of OP): the same LWR is refused (WKC 0) and
    its data not stored; re-activated it is taken again; an FMMU moved elsewhere moves the write."""
    slave = _slave()
    mem = slave.mem
    struct.pack_into("<HHBBBB", mem, Reg.SM + SM_BYTES * 2, 0x1100, 4, 0x24, 0, 1, 0)  # SM2: ECAT writes
    struct.pack_into("<IHBBHBBB", mem, Reg.FMMU, _LOGICAL_BASE, 4, 0, 7, 0x1100, 0, 2, 1)  # write FMMU
    slave._sms = slave._fmmus = None

    def lwr(payload: bytes) -> int:
        dg = Datagram.logical(Command.LWR, _LOGICAL_BASE, payload)
        slave._logical(dg)
        return dg.wkc

    assert lwr(b"\x01\x02\x03\x04") == 1 and mem[0x1100:0x1104] == b"\x01\x02\x03\x04"
    slave._set_pdi_deactivated(2, True)
    assert lwr(b"\x05\x06\x07\x08") == 0 and mem[0x1100:0x1104] == b"\x01\x02\x03\x04"
    slave._set_pdi_deactivated(2, False)
    assert lwr(b"\x05\x06\x07\x08") == 1 and mem[0x1100:0x1104] == b"\x05\x06\x07\x08"
    struct.pack_into("<IHBBHBBB", mem, Reg.FMMU, _LOGICAL_BASE, 4, 0, 7, 0x1200, 0, 2, 1)
    slave._fmmus = None
    assert lwr(b"\x09\x0a\x0b\x0c") == 1
    assert mem[0x1200:0x1204] == b"\x09\x0a\x0b\x0c" and mem[0x1100:0x1104] == b"\x05\x06\x07\x08"
