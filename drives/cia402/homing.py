"""Homing mode (hm): the homing methods of CiA 402-2 clause 12 as a plain state machine.

The axis has a negative and a positive limit switch, a home switch and an
encoder index pulse. Positive direction is increasing counts ("right" in the
standard's figures). Switches used by the methods:

- methods 1, 2 (17, 18): the negative / positive limit switch;
- methods 3, 4 (19, 20): a *positive* home switch, active right of its edge;
- methods 5, 6 (21, 22): a *negative* home switch, active left of its edge;
- methods 7..14 (23..30): a home switch active over part of the travel (a cam
  with a left and a right edge); 7..10 start positive and reverse on the
  positive limit switch, 11..14 mirror them (negative start, negative limit);
- methods 33, 34: the index pulse only, moving negative / positive;
- methods 35, 37: the current position is home.

Each method is described by the crossing that defines home: from which region
of the switch, in which direction (the "final approach"); the table of them
(:data:`fieldbus.cia402.homing.METHOD_SPECS`) is the profile's vocabulary. Home
is the first index pulse after that crossing (1..14) or the crossing itself (17..30).

Speeds (0x6099): sub 1 while searching for the switch, sub 2 for the final
approach, the "search for zero". If the defining edge is first met at the
switch-search speed, the axis backs off over it and approaches it again at
sub 2, so the edge (or the index after it) is always found at the slow speed;
the approach is slow only once the axis has come back over the defining edge
(so crossing the far side of a cam is done at sub 1). Velocity changes
are ramped with the homing acceleration 0x609A.

Home offset (0x607C) sign convention: when homing completes, position actual
is set so that the home position reads ``home_offset``, i.e. the application
zero lies ``home_offset`` counts on the negative side of the home position
(position_actual = raw - home_raw + home_offset). This is the reading of
IEC 61800-7-201:2015 and what common drives do; the older DSP 402 sentence
"the zero position is offset from the home position by adding the home offset"
is ambiguous about the sign.

An index pulse in the same step as the defining edge is not taken: its order
relative to the edge is unknown within the step (the standard asks that the
switch edge not lie close to an index pulse).
"""

from __future__ import annotations

import math
from enum import Enum

from fieldbus.cia402.homing import METHOD_SPECS, Switch, is_supported


class HomingPhase(Enum):
    IDLE = "not started"
    SEARCHING = "searching"
    SEEKING_INDEX = "seeking the index pulse"
    ATTAINED = "homing attained"
    INTERRUPTED = "interrupted (halt)"
    ERROR = "homing error"


class Homing:
    """The homing procedure of one axis, fed once per step.

    ``speeds_counts_s`` is 0x6099 (sub 1 switch search, sub 2 zero search),
    ``acceleration_counts_s2`` 0x609A, ``home_offset_counts`` 0x607C.
    """

    def __init__(self, method: int, speeds_counts_s: tuple[float, float],
                 acceleration_counts_s2: float, home_offset_counts: int = 0, *,
                 timeout_s: float | None = None) -> None:
        m = int(method)
        if not is_supported(m):
            raise ValueError(f"homing method 0x6098 = {m} is not supported (1..14, 17..30, 33, 34, 35, 37)")
        if speeds_counts_s[0] <= 0 or speeds_counts_s[1] <= 0 or acceleration_counts_s2 <= 0:
            raise ValueError("homing speeds 0x6099 and acceleration 0x609A must be positive, got "
                             f"{speeds_counts_s}, {acceleration_counts_s2}")
        self.method = m
        self.spec = METHOD_SPECS.get(m)
        self.speed_switch, self.speed_zero = float(speeds_counts_s[0]), float(speeds_counts_s[1])
        self.acceleration = float(acceleration_counts_s2)
        self.home_offset = int(home_offset_counts)
        self.timeout_s = timeout_s
        self.phase = HomingPhase.IDLE
        self.velocity = 0.0  # the ramped velocity command, counts/s
        self.home_position_counts: float | None = None
        self.error_reason = ""
        self._start_bit = False
        self._home_edge_latch: float | None = None
        self._reset_search()

    # --- control ------------------------------------------------------------------
    def _reset_search(self) -> None:
        self._elapsed_s = 0.0
        self._region: int | None = None
        self._near_edge = False
        self._edge_position = 0.0
        self._skip_index_step = False
        self._prev_position: float | None = None
        self._prev_limits = (False, False)
        self._reversals = 0
        self._last_direction = 0

    def start(self, position_counts: float) -> None:
        """Controlword bit 4 rising edge in hm mode (CiA 402-2, 12.x)."""
        self._reset_search()
        self.home_position_counts = None
        self.error_reason = ""
        if self.spec is None:  # 35, 37: the current position is home
            self._attain(position_counts)
            return
        self._prev_position = position_counts
        if self.spec.switch is Switch.NONE:
            self.phase = HomingPhase.SEEKING_INDEX
            self._edge_position = position_counts
        else:
            self.phase = HomingPhase.SEARCHING

    def update(self, controlword: int, position_counts: float) -> None:
        """Controlword in hm mode: bit 4 rising edge starts, bit 8 halts (CiA 402-2, 12.x)."""
        start = bool(controlword & 0x0010)
        if controlword & 0x0100:
            self.halt()
        elif start and not self._start_bit:
            self.start(position_counts)
        self._start_bit = start

    def halt(self) -> None:
        """Controlword bit 8: stop with the homing acceleration; homing is interrupted."""
        if self.phase in (HomingPhase.SEARCHING, HomingPhase.SEEKING_INDEX):
            self.phase = HomingPhase.INTERRUPTED

    # --- the step -----------------------------------------------------------------------
    def step(self, dt_s: float, position_counts: float, negative_limit: bool, positive_limit: bool,
             home_switch: bool, index_pulse_seen_at: float | None = None,
             home_edge_at: float | None = None) -> float:
        """One step with the inputs sampled now; returns the velocity command (counts/s).

        ``home_edge_at`` is the position latched by the drive's capture input when the home
        switch changed during this step (a touch-probe latch, as drives home on); without it
        the home switch edge is taken at the sampled position, one step's travel coarse.
        """
        self._home_edge_latch = home_edge_at
        target = 0.0
        if self.phase in (HomingPhase.SEARCHING, HomingPhase.SEEKING_INDEX):
            self._elapsed_s += dt_s
            target = self._search(position_counts, negative_limit, positive_limit, home_switch,
                                  index_pulse_seen_at)
            if self.timeout_s is not None and self._elapsed_s > self.timeout_s \
                    and self.phase in (HomingPhase.SEARCHING, HomingPhase.SEEKING_INDEX):
                self._fail(f"not completed within {self.timeout_s} s")
                target = 0.0
        self._prev_position = position_counts
        self._prev_limits = (negative_limit, positive_limit)
        dv = self.acceleration * dt_s
        self.velocity = min(max(target, self.velocity - dv), self.velocity + dv)
        return self.velocity

    def _moving_direction(self, position: float) -> int:
        if self._prev_position is not None and position != self._prev_position:
            self._last_direction = 1 if position > self._prev_position else -1
        elif self.velocity != 0.0:
            self._last_direction = 1 if self.velocity > 0 else -1
        return self._last_direction

    def _region_of(self, neg: bool, pos: bool, home: bool, moving: int) -> int | None:
        sw = self.spec.switch  # type: ignore[union-attr]
        if sw is Switch.NEGATIVE_LIMIT:
            return 0 if neg else 1
        if sw is Switch.POSITIVE_LIMIT:
            return 1 if pos else 0
        if sw is Switch.POSITIVE_HOME:
            return 1 if home else 0
        if sw is Switch.NEGATIVE_HOME:
            return 0 if home else 1
        if sw is Switch.HOME_CAM:
            if home:
                return 1
            if self._region == 1:
                return 2 if moving > 0 else 0
            return self._region
        return None

    def _search(self, position: float, neg: bool, pos: bool, home: bool,
                index_at: float | None) -> float:
        spec = self.spec
        assert spec is not None
        moving = self._moving_direction(position)
        if self._check_limits(neg, pos):
            return 0.0

        if self.phase is HomingPhase.SEEKING_INDEX:
            if index_at is not None and not self._skip_index_step \
                    and (index_at - self._edge_position) * spec.direction >= 0:
                self._attain(index_at)
                return 0.0
            self._skip_index_step = False
            return spec.direction * self.speed_zero

        prev = self._region
        region = self._region_of(neg, pos, home, moving)
        if region is None and spec.switch is Switch.HOME_CAM:
            if neg and spec.reversal_limit < 0:
                region = 0
            elif pos and spec.reversal_limit > 0:
                region = 2
        self._region = region
        if prev is not None and region is not None and region != prev:
            if prev == spec.final_from + spec.direction and region == spec.final_from:
                # Back over the defining edge: it is close, approach it slowly.
                self._near_edge = True
            if prev == spec.final_from and region == prev + spec.direction \
                    and moving == spec.direction:
                if abs(self.velocity) <= self.speed_zero * (1.0 + 1e-9):
                    return self._defining_edge(position)
                # Met at the switch-search speed: back off, approach again slowly.
        if region is None:
            return spec.initial_direction * self.speed_switch
        if region == spec.final_from:
            return spec.direction * (self.speed_zero if self._near_edge else self.speed_switch)
        toward = 1 if region < spec.final_from else -1
        return toward * self.speed_switch

    def _defining_edge(self, position: float) -> float:
        spec = self.spec
        assert spec is not None
        if self._home_edge_latch is not None and spec.switch in (
                Switch.POSITIVE_HOME, Switch.NEGATIVE_HOME, Switch.HOME_CAM):
            position = self._home_edge_latch
        if not spec.index:
            self._attain(position)
            return 0.0
        self.phase = HomingPhase.SEEKING_INDEX
        self._edge_position = position
        self._skip_index_step = True
        return spec.direction * self.speed_zero

    def _check_limits(self, neg: bool, pos: bool) -> bool:
        """Limit switches met on the way: part of the method, a reversal, or an error."""
        spec = self.spec
        assert spec is not None
        rising_neg = neg and not self._prev_limits[0]
        rising_pos = pos and not self._prev_limits[1]
        if neg and pos:
            self._fail("both limit switches active")
            return True
        for rising, side, sw in ((rising_neg, -1, Switch.NEGATIVE_LIMIT),
                                 (rising_pos, +1, Switch.POSITIVE_LIMIT)):
            if not rising or spec.switch is sw:
                continue
            if spec.switch is Switch.HOME_CAM and spec.reversal_limit == side \
                    and self._region is None and self._reversals == 0:
                self._reversals += 1
                continue
            self._fail(f"{'negative' if side < 0 else 'positive'} limit switch reached")
            return True
        return False

    def _attain(self, home_raw: float) -> None:
        self.home_position_counts = home_raw
        self.phase = HomingPhase.ATTAINED

    def _fail(self, reason: str) -> None:
        self.error_reason = f"homing method {self.method}: {reason}"
        self.phase = HomingPhase.ERROR

    # --- outputs ----------------------------------------------------------------------------
    @property
    def position_offset_counts(self) -> float:
        """Add to the raw position to get position actual after homing (0 before)."""
        if self.home_position_counts is None:
            return 0.0
        return self.home_offset - self.home_position_counts

    def position_actual(self, raw_counts: float) -> float:
        """Position actual value 0x6064: reads ``home_offset`` at the home position."""
        return raw_counts + self.position_offset_counts

    @property
    def attained(self) -> bool:
        """Statusword bit 12 homing attained."""
        return self.phase is HomingPhase.ATTAINED

    @property
    def error(self) -> bool:
        """Statusword bit 13 homing error."""
        return self.phase is HomingPhase.ERROR

    @property
    def target_reached(self) -> bool:
        """Statusword bit 10: not running and at rest (CiA 402-2, hm statusword table)."""
        if self.phase in (HomingPhase.SEARCHING, HomingPhase.SEEKING_INDEX):
            return False
        return self.velocity == 0.0

    @property
    def running(self) -> bool:
        return self.phase in (HomingPhase.SEARCHING, HomingPhase.SEEKING_INDEX)

    def statusword_bits(self) -> tuple[bool, bool, bool]:
        """(bit 10 target reached, bit 12 homing attained, bit 13 homing error)."""
        return self.target_reached, self.attained, self.error


def index_between(previous: float, current: float, spacing: int, phase: int = 0) -> float | None:
    """The first index position crossed moving from ``previous`` to ``current`` (a test/plant helper).

    Index pulses lie at ``phase + k * spacing``; a pulse exactly at ``previous``
    was already reported in the step that reached it.
    """
    if current == previous:
        return None
    if current > previous:
        k = math.floor((previous - phase) / spacing) + 1
        p = phase + k * spacing
        return float(p) if p <= current else None
    k = math.ceil((previous - phase) / spacing) - 1
    p = phase + k * spacing
    return float(p) if p >= current else None
