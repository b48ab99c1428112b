"""What shapes the reference before the control law: a rate limiter and dual-sensor compensation.

- :class:`RateLimiter`: the reference moves towards its target at most ``rate`` per second
  (thesis: +/-300 deg/s, below the 385 deg/s the motor's no-load speed gives at the fin), so a
  step becomes a ramp and the current stays within what the amplifier can give.
- :class:`BacklashCompensation` (thesis Figs 5.9-5.11): the loop closes on the motor-derived
  position (fine, collocated, stable), and the lost motion between motor and load (backlash,
  the transmission's elastic deflection, and the ratio's departure from its nominal value) is
  measured as ``motor-derived - load encoder`` and added to the reference, so at rest the
  load encoder reads the reference. The thesis states no filtering or hold of the difference;
  none is applied. With a coarse load encoder (the fin's 0.35 deg per count) the loop then
  hunts between the two counts around the reference: its steady error is below one count.
"""

from __future__ import annotations


class RateLimiter:
    """A reference that follows its target at most ``rate_per_s`` per second (0: unlimited)."""

    def __init__(self, rate_per_s: float, period_s: float, value: float = 0.0) -> None:
        if rate_per_s < 0.0 or not period_s > 0.0:
            raise ValueError(f"rate_per_s ({rate_per_s}) must be >= 0 and period_s ({period_s}) "
                             "positive")
        self.max_step = rate_per_s * period_s
        self.value = value

    def reset(self, value: float) -> None:
        self.value = value

    def step(self, target: float) -> float:
        d = target - self.value
        m = self.max_step
        if m > 0.0 and d > m:
            d = m
        elif m > 0.0 and d < -m:
            d = -m
        self.value += d
        return self.value


class BacklashCompensation:
    """``reference + (motor-derived - load)``: the load then settles where the reference says."""

    def __init__(self) -> None:
        self.offset = 0.0

    def reset(self) -> None:
        self.offset = 0.0

    def step(self, reference: float, motor_derived: float, load: float) -> float:
        self.offset = motor_derived - load
        return reference + self.offset
