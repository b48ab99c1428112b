"""One axis's closed loop in the master: reference shaping, the law, the current limit.

Per bus cycle, with the positions the drive returned by PDO (in the drive's position units)::

    reference target --(+ motor - load, if compensating)--> rate limiter --> law --> current

The law is :class:`master.controllers.state_feedback.IpdController` or
:class:`master.controllers.pid.PidController`, its gains from
:func:`master.controllers.config.design`; its input is the motor-derived position (0x6064)
or the load encoder (0x60E4:1), both scaled into the controller's unit. The output is the
current in A, clamped at the table's ``current_limit_a``; the axis turns it into target torque.

An excitation (:meth:`AxisLoop.excite`) replaces the law for a while: the loop then sends the
given current sequence open loop, one sample per cycle (identification), and holds the
reference where the axis is.

:attr:`AxisLoop.record` keeps one :class:`LoopSample` per cycle while :attr:`recording`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from master.controllers.config import ControllerConfig, Design, design
from master.controllers.pid import PidController
from master.controllers.reference import BacklashCompensation, RateLimiter
from master.controllers.state_feedback import IpdController


@dataclass(frozen=True, slots=True)
class LoopSample:
    """One cycle of the loop: time (s), the shaped reference, both positions (the controller's
    unit; load None without one), the current sent (A) and the current the drive measured
    (0x6078, A; None where it is not mapped)."""

    t_s: float
    reference: float
    motor: float
    load: float | None
    current_a: float
    measured_current_a: float | None = None


class AxisLoop:
    def __init__(self, config: ControllerConfig, period_s: float, units_per_count: float,
                 *, designed: Design | None = None) -> None:
        self.config = config
        self.period_s = period_s
        self.units_per_count = units_per_count
        self.design = designed or design(config, period_s)
        limit = config.current_limit_a
        if config.law == "state_feedback":
            self.law: IpdController | PidController = IpdController(self.design.state_feedback,
                                                                     period_s, limit)
        else:
            self.law = PidController(self.design.pid, self.design.derivative_filter_s, period_s,
                                     limit)
        self.limiter = RateLimiter(config.rate_limit_per_s, period_s)
        self.compensation = BacklashCompensation() if config.backlash_compensation else None
        self.target = 0.0
        self.current_a = 0.0
        self.recording = False
        self.record: list[LoopSample] = []
        self._excitation: Sequence[float] | np.ndarray | None = None
        self._excitation_k = 0

    def hold(self, position: float) -> None:
        """Take the axis where it is: reference, limiter and law at ``position``, no current."""
        self.target = position
        self.limiter.reset(position)
        self.law.reset(position)
        if self.compensation is not None:
            self.compensation.reset()
        self.current_a = 0.0

    def set_reference(self, target: float) -> None:
        """The reference the (rate-limited) loop moves to, in the controller's unit."""
        self.target = target

    def excite(self, currents_a: Sequence[float] | np.ndarray) -> None:
        """Send ``currents_a`` open loop, one per cycle, then close the loop again where the axis
        is then (the reference follows the axis meanwhile)."""
        self._excitation = currents_a
        self._excitation_k = 0

    @property
    def exciting(self) -> bool:
        return self._excitation is not None

    def position(self, counts: int) -> float:
        return counts * self.units_per_count

    def step(self, t_s: float, motor_counts: int, load_counts: int | None,
             measured_current_a: float | None = None) -> float:
        """The current (A) for this cycle from the positions of this cycle's SYNC
        (``measured_current_a`` only goes into the record)."""
        motor = motor_counts * self.units_per_count
        load = None if load_counts is None else load_counts * self.units_per_count
        feedback = motor if self.config.feedback == "motor" or load is None else load
        if self._excitation is not None:
            k = self._excitation_k
            if k < len(self._excitation):
                u = float(self._excitation[k])
                self._excitation_k = k + 1
                self.current_a = min(max(u, -self.config.current_limit_a), self.config.current_limit_a)
                reference = feedback
            else:
                self._excitation = None
                self.hold(feedback)
                reference = feedback
        else:
            target = self.target
            if self.compensation is not None and load is not None:
                target = self.compensation.step(target, motor, load)
            reference = self.limiter.step(target)
            self.current_a = self.law.step(reference, feedback)
        if self.recording:
            self.record.append(LoopSample(t_s, reference, motor, load, self.current_a,
                                          measured_current_a))
        return self.current_a
