"""An NMT reset takes time (CiA 301 7.3.2.1 sets none; a real device restarts first): the device
stays INITIALISING, deaf to SDO, then boots up (7.2.8.3.2.3)."""

from __future__ import annotations

import struct

import can

from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.nmt import NmtCommand, NmtMaster, NmtState
from fieldbus.cia301.od import ObjectDictionary
from fieldbus.cia301.service import frame

NODE = 5
MS = 1_000_000
UPLOAD_1017 = frame(0x600 + NODE, struct.pack("<BHB4x", 0x40, 0x1017, 0))


def device(reset_node_s: float, reset_communication_s: float) -> CanopenDevice:
    od = ObjectDictionary(NODE)
    add_communication_profile(od, NODE)
    return CanopenDevice(od, NODE, reset_node_s=reset_node_s, reset_communication_s=reset_communication_s)


def run_until(dev: CanopenDevice, t_ns: int, start_ns: int, inputs: dict[int, can.Message]) -> list[tuple[int, int, bytes]]:
    """Each deadline taken as the device names it, and the inputs at their times."""
    sent: list[tuple[int, int, bytes]] = []
    now = start_ns
    while now <= t_ns:
        out = dev.on_frame(inputs.pop(now), now) if now in inputs else []
        out += dev.process(now)
        sent += [(now, m.arbitration_id, bytes(m.data)) for m in out]
        deadline = dev.next_deadline_ns()
        nxt = min([d for d in (deadline, *inputs) if d is not None and d > now], default=None)
        if nxt is None:
            break
        now = nxt
    return sent


def test_power_on_and_reset_node_boot_up_after_the_reset_node_time() -> None:
    dev = device(0.2, 0.02)
    assert dev.boot(0) == []
    assert dev.state is NmtState.INITIALISING
    sent = run_until(dev, 300 * MS, 0, {50 * MS: UPLOAD_1017})  # asked while initialising: no answer
    assert sent == [(200 * MS, 0x700 + NODE, b"\x00")]
    assert dev.state is NmtState.PRE_OPERATIONAL


def test_reset_communication_takes_its_own_time() -> None:
    dev = device(0.2, 0.02)
    dev.boot(0)
    run_until(dev, 250 * MS, 0, {})
    reset = NmtMaster().command(NmtCommand.RESET_COMMUNICATION, NODE)
    sent = run_until(dev, 300 * MS, 250 * MS, {260 * MS: reset})
    boot = [(t, cob, d) for t, cob, d in sent if cob == 0x700 + NODE and d == b"\x00"]
    assert boot == [(280 * MS, 0x700 + NODE, b"\x00")]  # 20 ms after the command
    assert all(t >= 280 * MS for t, _, _ in sent)  # nothing while initialising


def test_zero_reset_time_boots_at_once_as_before() -> None:
    dev = device(0.0, 0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in dev.boot(0)] == [(0x700 + NODE, b"\x00")]
