"""One axis as the master sees it: its process data, set-points and the figures of merit.

The master closes nothing here by itself in CSP (the drive closes the position
loop); it sends each SYNC a target position with the feed-forward force in the
spare bytes (0x60B2), and measures the following error from the actual
positions the drive returns. In CSV the master closes the position loop and
sends a target velocity (RPDO mapping with 0x60FF) instead.

Timing of the following error. A set-point sent in cycle k (after SYNC k) is the
position the axis should have at SYNC k+1, where the drive takes it over (a
synchronous RPDO); the position the drive samples at that SYNC comes back in
TPDO1 of cycle k+1. So the following error of cycle k+1 is
``target_k - actual_(k+1)``: where the axis should be now against where it is.
The master keeps the previous target to compare like with like.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass, field

import can

from drives.cia402.state_machine import PdsState, state_from_statusword
from fieldbus.cia301.service import frame
from master.config import AxisConfig
from master.feedforward import FeedForward, FeedForwardTerms
from master.shaping import CausalShaper, make_shaper

#: Cycles from sending a target to reading the position that answers it (see the module doc).
FOLLOWING_ERROR_DELAY_CYCLES = 1


@dataclass
class Figures:
    """Following-error statistics of one axis over a recorded span."""

    samples: list[float] = field(default_factory=list)

    def add(self, error_m: float) -> None:
        self.samples.append(error_m)

    @property
    def rms_m(self) -> float:
        s = self.samples
        return math.sqrt(sum(e * e for e in s) / len(s)) if s else 0.0

    @property
    def peak_m(self) -> float:
        return max((abs(e) for e in self.samples), default=0.0)


class Axis:
    def __init__(self, config: AxisConfig, cycle_s: float = 0.001) -> None:
        self.config = config
        self.cycle_s = cycle_s
        self.name = config.name
        self.node_id = config.node_id
        self.scaling = config.scaling.factors()
        self.cpm = self.scaling.counts_per_m
        self.feedforward = FeedForward(config, scaling=self.scaling)
        self.shaper: CausalShaper | None = None
        #: The configured input shaper (ZV/ZVD against a load mode), active from the first hold.
        self.shaper_spec = (make_shaper(config.shaping.kind, config.shaping.frequency_hz,
                                        config.shaping.damping_ratio)
                            if config.shaping.kind != "none" else None)
        self.mode = config.mode
        # process data
        self.controlword = 0
        self.statusword = 0
        self.position_counts = 0
        self.torque_per_mille = 0
        self.tpdo_cycle = -1
        self.tpdo_count = 0
        # set-points, SI
        self.target_m: float | None = None  # None until the master takes over the axis
        self.velocity_m_s = 0.0
        self.acceleration_m_s2 = 0.0
        self.correction_force_n = 0.0  # from the gantry co-ordination
        self.correction_position_m = 0.0
        self.homed = False
        #: Whether the configured shaper is applied (on by default when one is configured).
        self.shaping = True
        self.recording = False
        self.figures = Figures()
        self._sent: deque[float] = deque(maxlen=FOLLOWING_ERROR_DELAY_CYCLES)
        self.last_following_error_m = 0.0
        self.max_following_error_m = config.limits.following_error_window_m

    # --- process data --------------------------------------------------------------
    _TPDO1 = struct.Struct("<Hih")
    _RPDO1 = struct.Struct("<Hih")

    def on_tpdo1(self, msg: can.Message, cycle: int) -> None:
        if len(msg.data) < 8:
            return
        self.statusword, self.position_counts, self.torque_per_mille = self._TPDO1.unpack_from(bytes(msg.data))
        self.tpdo_cycle = cycle
        self.tpdo_count += 1

    @property
    def state(self) -> PdsState | None:
        return state_from_statusword(self.statusword)

    @property
    def position_m(self) -> float:
        return self.position_counts / self.cpm

    @property
    def force_n(self) -> float:
        return self.torque_per_mille * self.scaling.newton_per_mille

    def statusword_bit(self, bit: int) -> bool:
        return bool(self.statusword >> bit & 1)

    def set_terms(self, terms: FeedForwardTerms) -> None:
        self.feedforward.terms = terms

    def enable_shaping(self, on: bool) -> None:
        """Switch the configured shaper on or off (e.g. to measure what it buys)."""
        self.shaping = on
        self._restart_shaper(self.target_m if self.target_m is not None else self.position_m)

    def _restart_shaper(self, at_m: float) -> None:
        """A fresh shaper at rest at ``at_m`` (its history must not carry an old position)."""
        on = self.shaping and self.shaper_spec is not None
        self.shaper = CausalShaper(self.shaper_spec, self.cycle_s, at_m) if on else None  # type: ignore[arg-type]

    # --- set-points ------------------------------------------------------------------
    def hold(self) -> None:
        """Take the axis where it is (after enabling, homing, a stop)."""
        self.target_m = self.position_m
        self.velocity_m_s = self.acceleration_m_s2 = 0.0
        self._sent.clear()
        self._restart_shaper(self.target_m)

    def rpdo1(self) -> can.Message:
        """controlword, target position (counts), torque offset (per mille): CiA 402 default RPDO1."""
        target_m = self.target_m if self.target_m is not None else self.position_m
        x, v, a = target_m, self.velocity_m_s, self.acceleration_m_s2
        if self.shaper is not None:
            x = float(self.shaper.step(x))
        x += self.correction_position_m
        force = float(self.feedforward.force_n(x, v, a)) + self.correction_force_n
        torque = min(max(self.scaling.force_to_per_mille(force), -32768), 32767)
        counts = min(max(round(x * self.cpm), -(2**31)), 2**31 - 1)
        self._sent.append(counts / self.cpm)
        return frame(0x200 + self.node_id, self._RPDO1.pack(self.controlword & 0xFFFF, counts, torque))

    def account(self) -> None:
        """Following error of this cycle: the target sent last cycle against the position now."""
        if len(self._sent) == FOLLOWING_ERROR_DELAY_CYCLES:
            error = self._sent[0] - self.position_m
            self.last_following_error_m = error
            if self.recording:
                self.figures.add(error)
