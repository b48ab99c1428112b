"""One axis's closed loop in the master: reference shaping, the law, the current limit.

Per bus cycle, with the positions the drive returned by PDO (in the drive's position units)::

    reference target --(+ motor - load, if compensating)--> rate limiter --> law --> current

The law is :class:`master.controllers.state_feedback.IpdController` or
:class:`master.controllers.pid.PidController`, its gains from
:func:`master.controllers.config.design`; its input is the motor-derived position (0x6064)
or the load encoder (0x60E4:1), both scaled into the controller's unit. The output is the
current in A, clamped at the table's ``current_limit_a``; the axis turns it into target torque.

The book's laws (issue 17) run here too: ``law = "composite"`` and any law with an
``[observer]`` is :class:`master.controllers.composite.CompositeController` around the PID (or
the I-PD), the observer pairing each position with the current sent ``BUS_DELAY_CYCLES`` before
the last (the bus's transport delay); ``law = "sliding"`` is
:class:`master.controllers.sliding.SlidingController`. Both need the reference's velocity and
acceleration: :meth:`AxisLoop.track` plays a trajectory (position, velocity, acceleration per
cycle; the feed-forward read ``BUS_DELAY_CYCLES`` ahead, where the current it computes will
act), and a plain :meth:`AxisLoop.set_reference` gives the rate limiter's velocity and no
acceleration.

An excitation (:meth:`AxisLoop.excite`) replaces the law for a while: the loop then sends the
given current sequence open loop, one sample per cycle (identification), and holds the
reference where the axis is.

:attr:`AxisLoop.record` keeps one :class:`LoopSample` per cycle while :attr:`recording`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from master.controllers.composite import CompositeController
from master.controllers.config import ControllerConfig, Design, design, sliding_initial
from master.controllers.disturbance_observer import DisturbanceObserver
from master.controllers.pid import PidController
from master.controllers.reference import BacklashCompensation, RateLimiter
from master.controllers.sliding import SlidingController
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
        d = self.design
        feedback: IpdController | PidController
        if config.law == "state_feedback":
            feedback = IpdController(d.state_feedback, period_s, limit)
        else:
            feedback = PidController(d.pid, d.derivative_filter_s, period_s, limit)
        self.law: IpdController | PidController | CompositeController | SlidingController
        self.law = feedback
        if config.law == "sliding":
            assert d.sliding is not None and config.sliding is not None
            self.law = SlidingController(d.sliding, sliding_initial(config),
                                         config.sliding.ripple_period, period_s, limit,
                                         desired_compensation=config.sliding.desired_compensation)
        elif config.law == "composite" or config.observer is not None:
            observer = None
            if config.observer is not None:
                nominal = config.observer.model or config.model
                observer = DisturbanceObserver(nominal.gain_per_s_a, nominal.time_constant_s,
                                               config.observer.q_filter, period_s)
            self.law = CompositeController(
                feedback, limit,
                feedforward=config.model if config.law == "composite" else None,
                coulomb=config.coulomb_feedforward_a, observer=observer,
                observer_delay_cycles=d.delay_cycles)
        self.limiter = RateLimiter(config.rate_limit_per_s, period_s)
        self.compensation = BacklashCompensation() if config.backlash_compensation else None
        self.target = 0.0
        self.current_a = 0.0
        self.recording = False
        self.record: list[LoopSample] = []
        self._excitation: Sequence[float] | np.ndarray | None = None
        self._excitation_k = 0
        self._trajectory: np.ndarray | None = None  # rows: position, velocity, acceleration
        self._trajectory_k = 0
        self._previous_reference: float | None = None
        self._rates: tuple[float, float] | None = None  # given with set_reference

    def hold(self, position: float) -> None:
        """Take the axis where it is: reference, limiter and law at ``position``, no current."""
        self.target = position
        self.limiter.reset(position)
        self.law.reset(position)
        if self.compensation is not None:
            self.compensation.reset()
        self.current_a = 0.0
        self._trajectory = None
        self._previous_reference = None
        self._rates = None

    def set_reference(self, target: float, velocity: float | None = None,
                      acceleration: float | None = None) -> None:
        """The reference the (rate-limited) loop moves to, in the controller's unit; a set-point
        stream may give its velocity and acceleration for the feed-forward of the composite and
        sliding laws (else: the rate limiter's velocity, no acceleration)."""
        self.target = target
        self._rates = None if velocity is None else (velocity, acceleration or 0.0)

    def track(self, positions: Sequence[float] | np.ndarray, velocities: Sequence[float] | np.ndarray,
              accelerations: Sequence[float] | np.ndarray) -> None:
        """Follow a trajectory, one sample per cycle from the next (the controller's unit, /s,
        /s^2; the rate limiter bypassed: the trajectory is shaped already), then hold its last
        position."""
        rows = np.array([positions, velocities, accelerations], dtype=float)
        if rows.ndim != 2 or rows.shape[1] == 0:
            raise ValueError("track: three equally long, non-empty sequences are needed")
        self._trajectory = rows
        self._trajectory_k = 0

    @property
    def tracking(self) -> bool:
        return self._trajectory is not None

    def _next_reference(self, motor: float, load: float | None) -> tuple[float, float, float]:
        """This cycle's reference, and the velocity and acceleration the feed-forward takes.
        The backlash compensation (motor-derived less load angle) joins a set target before
        the rate limiter, a trajectory's sample after it (a trajectory is shaped already)."""
        compensation = self.compensation if load is not None else None
        traj = self._trajectory
        if traj is not None:
            k = self._trajectory_k
            n = traj.shape[1]
            if k < n:
                self._trajectory_k = k + 1
                ahead = min(k + self.design.delay_cycles, n - 1)
                reference = float(traj[0, k])
                self._previous_reference = reference
                if compensation is not None:
                    assert load is not None
                    reference = compensation.step(reference, motor, load)
                return reference, float(traj[1, ahead]), float(traj[2, ahead])
            self._trajectory = None
            self.target = float(traj[0, -1])
            self.limiter.reset(self.target)
        target = self.target
        if compensation is not None:
            assert load is not None
            target = compensation.step(target, motor, load)
        reference = self.limiter.step(target)
        previous = self._previous_reference
        self._previous_reference = reference
        if self._rates is not None:
            return reference, self._rates[0], self._rates[1]
        velocity = 0.0
        if previous is not None and self.config.rate_limit_per_s > 0.0:
            velocity = (reference - previous) / self.period_s
        return reference, velocity, 0.0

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
             measured_current_a: float | None = None, feedforward_a: float = 0.0) -> float:
        """The current (A) for this cycle from the positions of this cycle's SYNC
        (``measured_current_a`` only goes into the record). ``feedforward_a`` (a learned
        table's entry, master.learning) joins the law's current before the limit: the PID's and
        the I-PD's anti-windup judge the sum, what the motor gets."""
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
            reference, velocity, acceleration = self._next_reference(motor, load)
            law = self.law
            if isinstance(law, PidController | IpdController):
                self.current_a = law.step(reference, feedback, feedforward_a)
            else:
                if isinstance(law, SlidingController):
                    current = law.step(reference, velocity, acceleration, feedback)
                elif isinstance(law, CompositeController):
                    current = law.step(reference, feedback, velocity, acceleration)
                else:  # a law put in the loop's place (the relay of servonet tune relay)
                    current = law.step(reference, feedback)
                limit = self.config.current_limit_a
                self.current_a = min(max(current + feedforward_a, -limit), limit) \
                    if feedforward_a else current
        if self.recording:
            self.record.append(LoopSample(t_s, reference, motor, load, self.current_a,
                                          measured_current_a))
        return self.current_a
