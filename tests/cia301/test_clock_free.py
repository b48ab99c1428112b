"""The CiA 301 services are fed the time; none reads a clock or keeps a "now" of its own.

The services follow the CANopenNode shape: every call brings the time (``now_ns``, integer
nanoseconds) and the frames, and returns frames. Read from the source: no module of
:mod:`fieldbus.cia301` imports a way to read the time (``time``, ``datetime``, ``asyncio``,
threads, the clocks of :mod:`fieldbus.clock`, a host), and no service assigns an attribute
named for the present instant (``self.now_s``, ``self._last_now_s``: what ``CanopenDevice``
and ``PdoService`` kept before). Behaviourally: a device run twice on the same frames and
times, once at a time origin far from zero (where float seconds no longer hold a
nanosecond), answers with the same frames at the same offsets.
"""

from __future__ import annotations

import ast
import struct
from pathlib import Path

import pytest

import fieldbus.cia301
from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.heartbeat import consumer_entry
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.cia301.service import frame

CIA301 = Path(fieldbus.cia301.__file__).parent
MODULES = sorted(CIA301.glob("*.py"))
#: Modules that read the time or wait for it.
CLOCK_READERS = {"time", "datetime", "asyncio", "threading", "sched", "fieldbus.host", "fieldbus.aio",
                 "fieldbus.background", "fieldbus.transport"}
#: What of fieldbus.clock a service may use: unit conversion, not a clock.
CLOCK_UNITS = {"s_to_ns", "NS_PER_S"}


def _imports(tree: ast.Module) -> list[tuple[str, list[str]]]:
    found: list[tuple[str, list[str]]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            found.append((node.module, [alias.name for alias in node.names]))
    return found


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_cia301_module_imports_a_clock(path: Path) -> None:
    tree = ast.parse(path.read_text(), filename=str(path))
    for module, names in _imports(tree):
        assert module not in CLOCK_READERS and not module.startswith("fieldbus.ethercat"), \
            f"{path.name} imports {module}"
        if module == "fieldbus.clock":
            assert set(names) <= CLOCK_UNITS, f"{path.name} imports {sorted(set(names) - CLOCK_UNITS)} of fieldbus.clock"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_service_stores_the_present_instant(path: Path) -> None:
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        targets: list[ast.expr] = []
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, (ast.AnnAssign, ast.AugAssign)):
            targets = [node.target]
        for target in targets:
            if isinstance(target, ast.Attribute) and "now" in target.attr.lower():
                pytest.fail(f"{path.name}:{target.lineno} stores {ast.unparse(target)}")


def _device() -> CanopenDevice:
    od = ObjectDictionary(5)
    add_communication_profile(od, 5)
    od.add_variable(0x6041, "Statusword", DataType.UNSIGNED16, access=AccessType.RO, pdo_mappable=True)
    # an event-driven TPDO with an event timer (0x1800:05) and an inhibit time (0x1800:03)
    configure_pdo(od, "tpdo", 1, [(0x6041, 0, 16)], transmission_type=254, event_timer_ms=7,
                  inhibit_time_100us=20)
    od.set(0x1017, 0, 10)  # producer heartbeat every 10 ms (CiA 301 7.2.8.3.2.2)
    od.set(0x1016, 1, consumer_entry(9, 25))
    return CanopenDevice(od, 5)


def _session(t0_ns: int) -> list[tuple[int, int, bytes]]:
    """Boot, start, heartbeats heard and then lost (EMCY 0x8130), an SDO write: every deadline
    taken as the device names it; (time - t0_ns, CAN-ID, data) of every frame sent."""
    device = _device()
    sent: list[tuple[int, int, bytes]] = []

    def take(t_ns: int, frames: list) -> None:  # noqa: ANN001 - can.Message list
        sent.extend((t_ns - t0_ns, m.arbitration_id, bytes(m.data)) for m in frames)

    inputs = [(1_000_000, NmtMaster().command(NmtCommand.START, 5)), (3_000_000, frame(0x709, b"\x05")),
              (20_000_000, frame(0x709, b"\x05")),
              (40_000_000, frame(0x605, struct.pack("<BHBI", 0x2B, 0x1017, 0, 4)))]
    now = t0_ns
    take(now, device.boot(now))
    end_ns = t0_ns + 120_000_000
    while True:
        deadline = device.next_deadline_ns()
        due_frame = t0_ns + inputs[0][0] if inputs else None
        if due_frame is not None and (deadline is None or due_frame <= deadline):
            _, msg = inputs.pop(0)
            now = due_frame
            take(now, device.on_frame(msg, now))
        elif deadline is not None and deadline <= end_ns:
            now = max(now, deadline)  # a deadline passed already (AT_ONCE_NS) is due now, as a host runs it
            take(now, device.process(now))
        else:
            return sent


def test_a_device_answers_the_same_whatever_the_time_origin() -> None:
    """The same frames at the same offsets give the same frames at the same offsets: the device
    keeps no time but what it is given, in integer ns (231 days on, float seconds step by 4 ns)."""
    near, far = _session(0), _session(20_000_000 * 1_000_000_000 + 123)
    assert near == far
    ids = [cob for _, cob, _ in near]
    assert 0x705 in ids and 0x185 in ids and 0x585 in ids  # heartbeats, the TPDO, the SDO answer
    assert any(cob == 0x85 and data[:2] == b"\x30\x81" for _, cob, data in near)  # EMCY 0x8130
