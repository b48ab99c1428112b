"""benchmarks.cycle_cost: the per-cycle cost it reports is a property of the code, not of the host.

Issue 13's real-time factors move with the host's load; the calls and clock events per cycle must
not, or they could not be compared between sessions and machines.
"""

from __future__ import annotations

from benchmarks import cycle_cost as CC


def test_the_count_is_the_same_on_a_second_run_and_scales_with_the_cycles() -> None:
    a = CC.drive_network("local", 0.05)
    b = CC.drive_network("local", 0.05)
    assert a.calls == b.calls and a.timers == b.timers
    assert a.cycles == 50
    # per cycle, whatever the length: twice the run, the same cost per cycle within a call
    c = CC.drive_network("local", 0.1)
    assert abs(c.calls - a.calls) < 1.0
    # SYNC + 3 RPDO + 3 TPDO on the in-process bus: the frames cost calls in the hosts and the
    # CiA 301 services, every layer is named, and the layers add up to the whole
    assert a.by_layer["fieldbus (clock, hosts, local bus)"] > 0 and a.by_layer["fieldbus/cia301"] > 0
    assert abs(sum(a.by_layer.values()) - a.calls) < 1e-6


def test_the_bit_exact_link_costs_more_events_than_the_in_process_bus() -> None:
    # the CAN link schedules each frame's arbitration and delivery on the clock (7 frames a
    # cycle); the in-process bus delivers at once and leaves the hosts' own timers alone
    local, can = CC.drive_network("local", 0.05), CC.drive_network("can", 0.05)
    assert can.timers >= local.timers + 7
    assert can.calls > local.calls
