"""Sensors of one drive: encoders, index pulse, limit and home switches, measurement noise.

Two sides, like the machine: the configuration (:class:`SensorConfig`, SI units and encoder
counts, resolved against the motor into a flat float vector by the kernel) and the compiled
scalar laws the kernel calls once per loop sample (``@njit``, no Python objects).

Conventions
-----------
- Positions are metres of load travel (SI inside). A rotary motor's encoder counts per motor
  revolution become counts per metre through the transmission (``m_per_motor_rev``); a linear
  motor's scale is given directly in counts per metre.
- The encoder reads ``round(q * counts_per_m)`` (nearest count, what an interpolating
  sin/cos or digital-absolute encoder delivers); noise, when configured, is added to the
  analogue position *before* quantisation, so it shows as count flicker, as on a real axis.
- The index pulse (reference mark) fires once per motor revolution at
  ``index_offset_m + n * index_period_m``. The kernel looks for a crossing inside every plant
  step and reports the exact crossing position (the value a touch probe latches, CiA 402
  0x60BA) and the time inside the cycle.
- Switches act on the true load position (a cam on the carriage): the negative limit is active
  at ``q <= negative_limit_m``, the positive at ``q >= positive_limit_m``, the home switch
  inside ``[home_switch_low_m, home_switch_high_m]``. The bits are the 0x60FD ones (bit 0
  negative limit, bit 1 positive limit, bit 2 home switch).

Noise comes from a per-drive splitmix64 generator held in the drive's own ``uint64`` array, so
each drive's noise depends only on its seed, never on how many other drives share the process
(numba's ``np.random`` is one global stream and would couple them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

#: 0x60FD bits (CiA 402-2, 6.6.5 digital inputs), duplicated from drives.cia402.objects so the
#: compiled kernel need not import the OD layer.
SWITCH_NEGATIVE_LIMIT = 1
SWITCH_POSITIVE_LIMIT = 2
SWITCH_HOME = 4


@dataclass(frozen=True)
class SensorConfig:
    """Encoders, index, switches and noise of one axis.

    Attributes:
        counts_per_motor_rev: motor encoder resolution, counts per motor revolution (rotary
            motors). 50 000 with a 10 mm lead gives 5e6 counts/m (0.2 um per count).
        linear_scale_counts_per_m: motor-side linear scale, counts per metre (linear motors;
            1e6 = a 1 um scale).
        load_encoder_counts_per_m: optional load-side linear scale in counts per metre; 0 means
            no load encoder (then ``Actuals.load_position_m`` is None).
        position_noise_m: standard deviation of the analogue position noise before
            quantisation, m (both encoders).
        current_noise_a: standard deviation of the current measurement noise, A.
        seed: seed of this drive's noise generator.
        index_offset_m: motor position of the first index mark, m.
        index_period_m: spacing of index marks, m; None = one per motor revolution (rotary) or a
            single reference mark at ``index_offset_m`` (linear scale). 0 = a single mark.
        negative_limit_m, positive_limit_m: limit-switch positions of the load, m.
        home_switch_low_m, home_switch_high_m: the home cam spans this load-position window, m.
            The default (from the negative limit up to 0 m) makes a switch with its edge at 0.
    """

    counts_per_motor_rev: float = 50_000.0
    linear_scale_counts_per_m: float = 1e6
    load_encoder_counts_per_m: float = 0.0
    position_noise_m: float = 0.0
    current_noise_a: float = 0.0
    seed: int = 0
    index_offset_m: float = 0.0025
    index_period_m: float | None = None
    negative_limit_m: float = -0.5
    positive_limit_m: float = 0.5
    home_switch_low_m: float = -0.5
    home_switch_high_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("counts_per_motor_rev", "linear_scale_counts_per_m"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"SensorConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("load_encoder_counts_per_m", "position_noise_m", "current_noise_a"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"SensorConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.negative_limit_m >= self.positive_limit_m:
            raise ValueError(
                f"SensorConfig.negative_limit_m ({self.negative_limit_m}) must be below "
                f"positive_limit_m ({self.positive_limit_m})")

    def motor_counts_per_m(self, m_per_motor_rev: float) -> float:
        """Motor encoder counts per metre of travel (``m_per_motor_rev`` 0 = linear motor)."""
        if m_per_motor_rev > 0.0:
            return self.counts_per_motor_rev / m_per_motor_rev
        return self.linear_scale_counts_per_m

    def resolved_index_period_m(self, m_per_motor_rev: float) -> float:
        if self.index_period_m is not None:
            return float(self.index_period_m)
        return m_per_motor_rev if m_per_motor_rev > 0.0 else 0.0


# ----------------------------------------------------------------------------------------------
# Compiled laws
# ----------------------------------------------------------------------------------------------
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_TWO_M53 = 1.0 / 9007199254740992.0


@njit(cache=True)
def uniform01(rng: np.ndarray) -> float:
    """splitmix64 step on ``rng[0]``; a float in (0, 1)."""
    s = rng[0] + _GOLDEN
    rng[0] = s
    z = (s ^ (s >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    z = z ^ (z >> _S31)
    return (float(z >> _S11) + 0.5) * _TWO_M53


@njit(cache=True)
def gaussian(rng: np.ndarray) -> float:
    """Standard normal sample (Box-Muller, one of the pair)."""
    u1 = uniform01(rng)
    u2 = uniform01(rng)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@njit(cache=True)
def encoder_counts(q_m: float, counts_per_m: float) -> float:
    """Nearest whole count of position ``q_m`` (as a float, exact up to 2**53)."""
    return math.floor(q_m * counts_per_m + 0.5)


@njit(cache=True)
def index_crossing(q0: float, q1: float, offset_m: float, period_m: float) -> float:
    """Fraction in [0, 1] of the step q0 -> q1 where an index mark is crossed, or -1.

    Marks sit at ``offset_m + n * period_m`` (``period_m <= 0``: one mark at ``offset_m``).
    A mark exactly at q0 belongs to the previous step, so one crossing is reported once.
    """
    if q1 == q0:
        return -1.0
    if period_m > 0.0:
        n0 = math.floor((q0 - offset_m) / period_m)
        n1 = math.floor((q1 - offset_m) / period_m)
        if n0 == n1:
            return -1.0
        mark = offset_m + period_m * max(n0, n1)
    else:
        if (q0 - offset_m) * (q1 - offset_m) > 0.0 or q0 == offset_m:
            return -1.0
        mark = offset_m
    return (mark - q0) / (q1 - q0)


@njit(cache=True)
def switch_bits(q_load: float, neg_m: float, pos_m: float, home_lo_m: float,
                home_hi_m: float) -> int:
    """0x60FD bits of the three switches at load position ``q_load``."""
    bits = 0
    if q_load <= neg_m:
        bits |= SWITCH_NEGATIVE_LIMIT
    if q_load >= pos_m:
        bits |= SWITCH_POSITIVE_LIMIT
    if home_lo_m <= q_load <= home_hi_m:
        bits |= SWITCH_HOME
    return bits
