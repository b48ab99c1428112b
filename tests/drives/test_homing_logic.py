"""Homing methods of CiA 402-2 clause 12 on a simulated kinematic axis.

The axis integrates the commanded velocity exactly. Layout (counts):
negative limit active at x <= -20500, positive limit at x >= 20500, index
pulses every 1000 counts, the one-edge home switch edge at 3500 (methods
3..6, 19..22), the home cam over [3500, 7500] (methods 7..14, 23..30). Edges
lie midway between index pulses, as the standard asks.
"""

from __future__ import annotations

import pytest

from drives.cia402.homing import Homing, HomingPhase, index_between
from fieldbus.cia402.homing import HomingMethod

NEG_LIMIT, POS_LIMIT, EDGE, CAM_LOW, CAM_HIGH, INDEX = -20500, 20500, 3500, 3500, 7500, 1000
DT = 2e-3
SPEEDS = (20_000.0, 250.0)  # 0x6099:1, 0x6099:2 counts/s
ACCEL = 1e6  # 0x609A counts/s^2


def switches(x: float, method: int, *, cam: bool = True) -> tuple[bool, bool, bool]:
    base = method - 16 if 17 <= method <= 30 else method
    if base in (3, 4):
        home = x >= EDGE  # positive home switch
    elif base in (5, 6):
        home = x <= EDGE  # negative home switch
    else:
        home = cam and CAM_LOW <= x <= CAM_HIGH
    return x <= NEG_LIMIT, x >= POS_LIMIT, home


def simulate(h: Homing, x0: float, *, cam: bool = True, max_steps: int = 100_000,
             halt_at_step: int | None = None) -> tuple[float, list[tuple[bool, bool, bool]]]:
    """Run until homing ends and the axis is at rest; returns (final x, status bits per step)."""
    h.start(x0)
    x, idx, steps, bits = x0, None, 0, []
    while (h.running or h.velocity != 0.0) and steps < max_steps:
        neg, pos, home = switches(x, h.method, cam=cam)
        v = h.step(DT, x, neg, pos, home, idx)
        bits.append(h.statusword_bits())
        x_new = x + v * DT
        idx = index_between(x, x_new, INDEX)
        x = x_new
        steps += 1
        if halt_at_step is not None and steps == halt_at_step:
            h.halt()
    assert steps < max_steps, f"method {h.method} did not finish"
    return x, bits


# Expected home (raw counts): the index pulse of each diagram, or the switch edge without index.
EXPECTED = {
    1: -20000, 2: 20000, 3: 3000, 4: 4000, 5: 4000, 6: 3000,
    7: 3000, 8: 4000, 9: 7000, 10: 8000, 11: 8000, 12: 7000, 13: 4000, 14: 3000,
    17: NEG_LIMIT, 18: POS_LIMIT, 19: EDGE, 20: EDGE, 21: EDGE, 22: EDGE,
    23: CAM_LOW, 24: CAM_LOW, 25: CAM_HIGH, 26: CAM_HIGH,
    27: CAM_HIGH, 28: CAM_HIGH, 29: CAM_LOW, 30: CAM_LOW,
}
STARTS = (-15_000, 0, 3_600, 5_000, 7_400, 15_000)


@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("method", sorted(EXPECTED))
def test_method_ends_on_its_edge_or_index_within_one_count(method: int, start: int) -> None:
    """Each method's diagram (12.x figures), from left of, on, and right of the switch."""
    h = Homing(method, SPEEDS, ACCEL, home_offset_counts=0)
    simulate(h, start)
    assert h.phase is HomingPhase.ATTAINED, h.error_reason
    assert h.home_position_counts is not None
    assert abs(h.home_position_counts - EXPECTED[method]) <= 1.0


@pytest.mark.parametrize(("method", "start"), [(1, -20_600), (17, -20_600), (2, 20_600),
                                               (18, 20_600), (7, 20_600), (11, -20_600),
                                               (23, 20_600), (27, -20_600)])
def test_start_on_the_limit_switch(method: int, start: int) -> None:
    """Starting on the method's limit switch (or on the reversal limit of 7..14)."""
    h = Homing(method, SPEEDS, ACCEL)
    simulate(h, start)
    assert h.phase is HomingPhase.ATTAINED, h.error_reason
    assert abs(h.home_position_counts - EXPECTED[method]) <= 1.0  # type: ignore[operator]


@pytest.mark.parametrize(("method", "start", "home"), [(33, 2_500, 2_000), (34, 2_500, 3_000),
                                                       (33, 3_000, 2_000), (34, -1, 0)])
def test_methods_33_34_index_pulse_only(method: int, start: int, home: int) -> None:
    h = Homing(method, SPEEDS, ACCEL)
    simulate(h, start)
    assert h.home_position_counts == home


@pytest.mark.parametrize("method", [35, 37])
def test_methods_35_37_current_position_is_home(method: int) -> None:
    h = Homing(method, SPEEDS, ACCEL, home_offset_counts=-250)
    h.start(1234)
    assert h.attained and h.home_position_counts == 1234
    assert h.position_actual(1234) == -250
    assert h.statusword_bits() == (True, True, False)


def test_home_offset_0x607c_is_the_position_actual_at_home() -> None:
    """After homing, position actual reads the home offset at the home position."""
    h = Homing(HomingMethod.POSITIVE_HOME_SWITCH_INDEX_RIGHT, SPEEDS, ACCEL, home_offset_counts=500)
    x, _ = simulate(h, 0)
    assert h.position_actual(4000) == 500
    assert h.position_actual(x) == pytest.approx(x - 4000 + 500)


def test_search_speed_then_zero_speed() -> None:
    """0x6099:1 toward the switch, 0x6099:2 for the final approach."""
    h = Homing(HomingMethod.NEGATIVE_LIMIT_INDEX, SPEEDS, ACCEL)
    h.start(0)
    x, idx, velocities = 0.0, None, []
    while h.running:
        neg, pos, home = switches(x, 1)
        v = h.step(DT, x, neg, pos, home, idx)
        velocities.append(v)
        x_new = x + v * DT
        idx = index_between(x, x_new, INDEX)
        x = x_new
    assert min(velocities) == -SPEEDS[0]
    assert max(velocities) == SPEEDS[1]
    # Velocity changes are ramped with 0x609A.
    assert max(abs(b - a) for a, b in zip(velocities, velocities[1:], strict=False)) <= ACCEL * DT + 1e-9


def test_statusword_bits_through_a_homing_run() -> None:
    """Clause 12 statusword table: in progress (10, 12, 13) = 000, completed = 110 (bit order 10, 12, 13)."""
    h = Homing(HomingMethod.POSITIVE_HOME_SWITCH_INDEX_LEFT, (2000.0, 250.0), 5e4)
    assert h.statusword_bits() == (True, False, False)  # not started
    _, bits = simulate(h, 0)
    assert bits[0] == (False, False, False)
    assert bits[-1] == (True, True, False)
    assert (False, True, False) in bits  # attained while still decelerating


def test_homing_error_when_a_limit_switch_is_met_by_a_home_switch_method() -> None:
    """Method 3 with the home switch missing runs into a limit: bit 13 homing error."""
    h = Homing(3, SPEEDS, ACCEL)
    h.start(0)
    x = 0.0
    for _ in range(20_000):
        v = h.step(DT, x, x <= NEG_LIMIT, x >= POS_LIMIT, False, None)
        x += v * DT
        if not h.running and v == 0.0:
            break
    assert h.error and "positive limit" in h.error_reason
    assert h.statusword_bits() == (True, False, True)


def test_homing_error_when_both_limits_are_hit_without_finding_the_cam() -> None:
    h = Homing(8, SPEEDS, ACCEL)
    simulate(h, 0, cam=False)
    assert h.error and "negative limit" in h.error_reason


def test_homing_error_on_timeout() -> None:
    h = Homing(33, (10.0, 10.0), ACCEL, timeout_s=0.5)
    h.start(1)
    x = 1.0
    for _ in range(1000):
        v = h.step(DT, x, False, False, False, None)  # no index ever
        x += v * DT
    assert h.error and "0.5 s" in h.error_reason


def test_halt_interrupts_homing() -> None:
    h = Homing(1, SPEEDS, ACCEL)
    simulate(h, 0, halt_at_step=50)
    assert h.phase is HomingPhase.INTERRUPTED
    assert h.statusword_bits() == (True, False, False)  # interrupted, at rest


def test_unsupported_method_is_named() -> None:
    with pytest.raises(ValueError, match="0x6098 = 15"):
        Homing(15, SPEEDS, ACCEL)


def test_index_between_reports_each_pulse_once() -> None:
    assert index_between(999.5, 1000.0, 1000) == 1000.0
    assert index_between(1000.0, 1000.5, 1000) is None
    assert index_between(1000.5, 999.0, 1000) == 1000.0
    assert index_between(1000.0, 999.0, 1000) is None
