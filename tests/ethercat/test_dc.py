"""Distributed clocks (ETG.1000.4 9.x; ESC registers 0x0900..0x09A7): delays, offsets, drift, SYNC0."""

from __future__ import annotations

import pytest

from fieldbus.ethercat.dc import (
    DcClock,
    DcUnit,
    JitterModel,
    jitter_statistics,
    period_deviations,
    propagation_delays,
    sync0_deviations,
    system_time_offsets,
)

CABLES_NS = [25, 60, 115, 40]  # in front of each slave: 5, 12, 23, 8 m
FORWARDING_NS = 450


def test_propagation_delay_formula_on_a_line() -> None:
    """Delay(i, i+1) = (loop_i - loop_{i+1}) / 2, the last slave's loop being 0 (port 1 closed)."""
    # port 0 / port 1 local times of three slaves with arbitrary clock offsets
    p0 = [1000, 50_000 + 600, 7_000 + 1300]
    p1 = [1000 + 2 * (600 + 700), 50_000 + 600 + 2 * 700, None]
    assert propagation_delays(p0, p1) == [0, 600, 1300]
    assert system_time_offsets([10, 500, 70], [0, 600, 1300]) == [0, 10 + 600 - 500, 10 + 1300 - 70]


def test_measured_delays_match_the_configured_line(make_line) -> None:  # noqa: ANN001
    """BWR 0x0900 latches the port receive times; the master's delays are the bus's forwarding + cable."""
    line = make_line(4, cables_ns=CABLES_NS, forwarding_delay_ns=FORWARDING_NS)
    m = line.master
    line.run(m.assign_station_addresses())
    delays = line.run(m.configure_dc(drift_frames=0))
    expected = [0]
    for c in CABLES_NS[1:]:
        expected.append(expected[-1] + FORWARDING_NS + c)
    assert delays == expected
    # and what the bus model says: a_k - a_1
    assert [a - line.bus.timing(60).port0_ns[0] for a in line.bus.timing(60).port0_ns] == expected
    assert [s.read_register(0x0928, 4) for s in line.slaves] == expected


def test_offsets_make_every_system_time_equal(make_line) -> None:  # noqa: ANN001
    """After 0x0920/0x0928 are written, every slave's system time reads the reference's at the same instant."""
    line = make_line(3, cables_ns=CABLES_NS[:3])
    m = line.master
    line.run(m.assign_station_addresses())
    line.run(m.configure_dc(drift_frames=0))
    t = line.clock.now_ns()
    times = [s.dc.system_ns(t) for s in line.slaves]
    assert max(times) - min(times) <= 2  # ns, rounding only; the local clocks started seconds apart
    assert abs(times[0] - t) < 1000  # the system time follows the master's clock


def test_drift_compensation_holds_the_clocks_together(make_line) -> None:  # noqa: ANN001
    """FRMW 0x0910 each cycle: slaves drifting by +-50 ppm stay within a few ns of the reference (0x092C)."""
    line = make_line(3, drift_ppm=[0.0, 50.0, -40.0])
    m = line.master
    line.run(m.bring_up(dc_cycle_s=0.001))
    line.run(m.run_cyclic(0.001, 100))
    assert m.events == []
    diffs = line.run(m.read_system_time_differences())
    assert all(abs(d) <= 5 for d in diffs)
    t = line.clock.now_ns()
    times = [s.dc.system_ns(t) for s in line.slaves]
    assert max(times) - min(times) <= 10
    # without compensation the 90 ppm spread would have grown to ~9 us over those 100 ms
    free = [DcClock(0, p).local_ns(100_000_000) for p in (50.0, -40.0)]
    assert free[0] - free[1] == 9000


def test_sync0_events_at_the_cycle_time_in_every_slave(make_line) -> None:  # noqa: ANN001
    """0x0990 start, 0x09A0 cycle, 0x0981 = 0x03: SYNC0 every cycle, simultaneous in all slaves (no jitter)."""
    line = make_line(3, cables_ns=CABLES_NS[:3], drift_ppm=[0.0, 20.0, -20.0])
    m = line.master
    line.run(m.bring_up(dc_cycle_s=0.001))
    line.run(m.run_cyclic(0.001, 50))
    ref = line.slaves[0].dc
    assert ref is not None
    counts = {len(s.sync0_events) for s in line.slaves}
    assert len(counts) == 1 and counts.pop() >= 45  # SYNC0 starts 2 ms after it is configured
    for s in line.slaves:
        ev = s.sync0_events
        assert all(b.due_system_ns - a.due_system_ns == 1_000_000 for a, b in zip(ev, ev[1:], strict=False))
        stats = jitter_statistics(sync0_deviations(ref, ev[10:]))
        assert stats.peak_to_peak_ns <= 10 and abs(stats.mean_ns) <= 5
        assert max(abs(d) for d in period_deviations(ev[10:], 1_000_000)) <= 10
    # the application runs at SYNC0 in DC mode: one cycle hook call per SYNC0 once in SAFE-OP/OP
    for s, calls in zip(line.slaves, line.hook_calls, strict=True):
        assert calls == [e.true_ns for e in s.sync0_events]


def test_sync0_jitter_statistics_follow_the_model(make_line) -> None:  # noqa: ANN001
    """A seeded Gaussian jitter of 20 ns (quantised to the 10 ns ESC clock) is measured back as ~20 ns RMS."""
    line = make_line(2, jitter_ns=20.0)
    m = line.master
    line.run(m.bring_up(dc_cycle_s=0.0005))
    line.run(m.run_cyclic(0.0005, 400))
    ref = line.slaves[0].dc
    assert ref is not None
    for s in line.slaves:
        deviation = sync0_deviations(ref, s.sync0_events)
        stats = jitter_statistics(deviation)
        # two independent draws per interval: the cycle-to-cycle jitter is sqrt(2) larger
        assert 20.0 < jitter_statistics(period_deviations(s.sync0_events, 500_000)).std_ns < 36.0
        assert stats.n >= 390
        assert 15.0 < stats.std_ns < 25.0
        assert abs(stats.mean_ns) < 5.0
        assert all(d % 10 in (0, 9, 1) for d in deviation)  # 10 ns steps (+-1 ns of clock rounding)
    # seeded: the same run gives the same numbers
    again = make_line(2, jitter_ns=20.0)
    again.run(again.master.bring_up(dc_cycle_s=0.0005))
    again.run(again.master.run_cyclic(0.0005, 400))
    assert [e.true_ns for e in again.slaves[1].sync0_events] == [e.true_ns for e in line.slaves[1].sync0_events]


def test_jitter_statistics_and_model_basics() -> None:
    stats = jitter_statistics([-10.0, 0.0, 10.0, 0.0])
    assert stats.mean_ns == 0.0 and stats.peak_to_peak_ns == 20.0
    assert stats.std_ns == pytest.approx(7.0710678)
    with pytest.raises(ValueError, match="no SYNC0"):
        jitter_statistics([])
    model = JitterModel(sigma_ns=100.0, seed=1, limit_ns=30.0)
    assert all(abs(model.sample_ns()) <= 30 for _ in range(200))
    assert JitterModel().sample_ns() == 0


def test_dc_unit_inverts_its_system_time() -> None:
    unit = DcUnit(DcClock(start_ns=123_456_789, drift_ppm=35.0))
    unit.set_offset(-123_000_000)
    for t in (0, 1_000_000, 987_654_321):
        assert unit.true_ns_at_system(unit.system_ns(t)) == pytest.approx(t, abs=1)
