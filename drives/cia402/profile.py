"""Profile position (pp) and profile velocity (pv) modes: the drive's own trajectory generator.

CiA 402-2 clause 11 (pp): the set-point handshake on controlword bit 4 (new
set-point) / statusword bit 12 (set-point acknowledge), bit 5 change set
immediately, bit 6 absolute/relative, bit 8 halt, statusword bit 10 target
reached with the position window 0x6067 / 0x6068; a set-point buffer of one.
The profile is the linear ramp (0x6086 = 0, trapezoidal velocity) from
0x6081 / 0x6083 / 0x6084 limited by 0x607F.

CiA 402-2 clause 13 (pv): ramp to 0x60FF with 0x6083 (speeding up) and 0x6084
(slowing down); bit 10 with the velocity window 0x606D / 0x606E, bit 12 "speed"
(1 = speed is equal 0) with the threshold 0x606F / 0x6070.

Units are whatever the caller uses consistently (the drive passes SI: m, m/s,
m/s^2). The trapezoid is written out here rather than taken from ruckig
because the profile modes' semantics are an asymmetric acceleration /
deceleration pair with infinite jerk, re-planned from any (position, velocity)
state; ruckig is used where jerk-limited master trajectories are wanted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fieldbus.cia402.pds import ControlwordBit


@dataclass(frozen=True)
class Demand:
    """The trajectory generator's output for one step."""

    position: float
    velocity: float
    acceleration: float


@dataclass(frozen=True)
class Segment:
    """Constant acceleration for ``duration_s`` from (p0, v0)."""

    duration_s: float
    p0: float
    v0: float
    a: float

    def at(self, t: float) -> Demand:
        return Demand(self.p0 + self.v0 * t + 0.5 * self.a * t * t, self.v0 + self.a * t, self.a)

    @property
    def end(self) -> Demand:
        return self.at(self.duration_s)


class Plan:
    """A sequence of constant-acceleration segments ending at rest at ``final_position``."""

    def __init__(self, segments: list[Segment], final_position: float) -> None:
        self.segments = segments
        self.final_position = final_position
        self.duration_s = sum(s.duration_s for s in segments)

    def sample(self, t: float) -> Demand:
        if t >= self.duration_s:
            # Pin the end exactly to the target: the sum of segments drifts by ulps.
            return Demand(self.final_position, 0.0, 0.0)
        for seg in self.segments:
            if t < seg.duration_s:
                return seg.at(max(t, 0.0))
            t -= seg.duration_s
        return Demand(self.final_position, 0.0, 0.0)  # pragma: no cover - guarded above


def _append(segments: list[Segment], duration: float, a: float, p: float, v: float) -> tuple[float, float]:
    if duration > 0.0:
        seg = Segment(duration, p, v, a)
        segments.append(seg)
        end = seg.end
        return end.position, end.velocity
    return p, v


def plan_stop(position: float, velocity: float, deceleration: float) -> Plan:
    """Ramp to rest with ``deceleration`` (> 0)."""
    if deceleration <= 0.0:
        raise ValueError(f"stop deceleration must be positive, got {deceleration}")
    if velocity == 0.0:
        return Plan([], position)
    t = abs(velocity) / deceleration
    a = -math.copysign(deceleration, velocity)
    seg = Segment(t, position, velocity, a)
    return Plan([seg], seg.end.position)


def plan_trapezoid(position: float, velocity: float, target: float, *, max_velocity: float,
                   acceleration: float, deceleration: float) -> Plan:
    """The linear-ramp profile from (position, velocity) to rest at ``target``.

    If the current velocity points away from the target, or the target is closer
    than the stopping distance, the axis first stops with ``deceleration`` and
    then moves to the target (what CiA 402 drives do on change set immediately).
    """
    if max_velocity <= 0.0 or acceleration <= 0.0 or deceleration <= 0.0:
        raise ValueError("profile velocity, acceleration and deceleration must be positive "
                         f"(got {max_velocity}, {acceleration}, {deceleration})")
    segments: list[Segment] = []
    p, v = position, velocity
    distance = target - p
    if v != 0.0 and (v * distance < 0.0 or v * v / (2.0 * deceleration) > abs(distance)):
        stop = plan_stop(p, v, deceleration)
        segments.extend(stop.segments)
        p, v = stop.final_position, 0.0
        distance = target - p
    if distance == 0.0:
        return Plan(segments, target)
    s = 1.0 if distance > 0.0 else -1.0
    dist = abs(distance)
    u0 = s * v  # >= 0 here
    vm, aa, ad = max_velocity, acceleration, deceleration
    if u0 > vm:
        p, v = _append(segments, (u0 - vm) / ad, -s * ad, p, v)
        dist -= (u0 * u0 - vm * vm) / (2.0 * ad)
        u0 = vm
    d_acc = (vm * vm - u0 * u0) / (2.0 * aa)
    d_dec = vm * vm / (2.0 * ad)
    if d_acc + d_dec <= dist:
        peak = vm
        cruise = (dist - d_acc - d_dec) / vm
    else:
        peak = math.sqrt((2.0 * aa * ad * dist + ad * u0 * u0) / (aa + ad))
        cruise = 0.0
    p, v = _append(segments, (peak - u0) / aa, s * aa, p, v)
    p, v = _append(segments, cruise, 0.0, p, v)
    _append(segments, peak / ad, -s * ad, p, v)
    return Plan(segments, target)


class FollowingErrorMonitor:
    """Statusword bit 13 in pp/csp: the following error actual value (0x60F4) outside the window
    0x6065 for longer than 0x6066 (CiA 402-2, 0x6065: the window lies symmetrically around the
    position demand value; a position actual value outside it is a following error).

    The error is the drive's own, demand minus feedback at one position-loop sample (what 0x60F4
    publishes). Not the demand of that sample against the position at the cycle's end: in csp the
    demand is held over the loop's period while the axis moves on, so at speed that pair differs
    by a period's travel that no drive counts as error (1 mm at 1 m/s and a 1 ms loop: the book's
    stage, pmlm.toml, faulted with 0x8611 at its own velocity limit while 0x60F4 read 40 um).
    """

    def __init__(self, window: float, timeout_s: float, *, disabled_value: float | None = None) -> None:
        self.window = window
        self.timeout_s = timeout_s
        #: 0x6065 = 0xFFFFFFFF switches the check off (pass it scaled, or None).
        self.disabled_value = disabled_value
        self._outside_s = 0.0
        self.following_error = False

    def step(self, dt_s: float, following_error: float) -> bool:
        """One cycle of ``dt_s`` whose following error actual value is ``following_error`` (in the
        window's unit)."""
        if self.disabled_value is not None and self.window == self.disabled_value:
            self._outside_s, self.following_error = 0.0, False
            return False
        if abs(following_error) > self.window:
            self._outside_s += dt_s
        else:
            self._outside_s = 0.0
        self.following_error = self._outside_s > self.timeout_s
        return self.following_error


class ProfilePosition:
    """The pp trajectory generator with its set-point handshake (CiA 402-2, 11).

    Call :meth:`update` whenever the controlword or 0x607A is written (at least
    once per cycle), then :meth:`step`. Profile parameters are the public
    attributes and are taken when a set-point is accepted.

    Bit 9 "change on set-point" is not implemented (taken as 0): a buffered
    set-point starts after the current one has come to rest.
    """

    def __init__(self, *, profile_velocity: float, profile_acceleration: float,
                 profile_deceleration: float, max_profile_velocity: float = math.inf,
                 position_window: float = 0.0, position_window_time_s: float = 0.0,
                 position: float = 0.0) -> None:
        self.profile_velocity = profile_velocity
        self.profile_acceleration = profile_acceleration
        self.profile_deceleration = profile_deceleration
        self.max_profile_velocity = max_profile_velocity
        self.position_window = position_window
        self.position_window_time_s = position_window_time_s
        self.reset(position)

    def reset(self, position: float) -> None:
        """Enter the mode (or operation enabled) at rest at ``position``: no set-points pending."""
        self._t = 0.0
        self._plan = Plan([], position)
        self._plan_t0 = 0.0
        self._demand = Demand(position, 0.0, 0.0)
        self.target = position
        self._buffer: float | None = None
        self.setpoint_acknowledge = False
        self._new_setpoint_bit = False
        self._halt = False
        self._halted_target_pending = False
        self._in_window_s = 0.0
        self.target_reached = True

    # --- inputs -------------------------------------------------------------------
    def update(self, controlword: int, target_position: float) -> None:
        """Controlword bits 4, 5, 6, 8 and the target position 0x607A."""
        new_sp = bool(controlword & ControlwordBit.OPERATION_MODE_SPECIFIC_4)
        immediately = bool(controlword & ControlwordBit.OPERATION_MODE_SPECIFIC_5)
        relative = bool(controlword & ControlwordBit.OPERATION_MODE_SPECIFIC_6)
        halt = bool(controlword & ControlwordBit.HALT)

        if new_sp and not self._new_setpoint_bit:
            self._accept(target_position, immediately=immediately, relative=relative)
        self._new_setpoint_bit = new_sp
        if halt != self._halt:
            self._halt = halt
            if halt:
                self._replan_stop(self.profile_deceleration)
            else:
                self._replan_to(self.target)
        self._release_acknowledge()

    def stop(self, deceleration: float) -> None:
        """Quick stop / fault reaction ramp from the current demand; set-points are dropped."""
        self._buffer = None
        self._replan_stop(deceleration)
        self.target = self._plan.final_position

    # --- the generator ------------------------------------------------------------------
    def step(self, dt_s: float, actual_position: float) -> Demand:
        self._t += dt_s
        while self._t - self._plan_t0 >= self._plan.duration_s and self._buffer is not None \
                and not self._halt:
            # The plan ended inside this step: start the buffered set-point where it ended.
            start = self._plan_t0 + self._plan.duration_s
            self.target, self._buffer = self._buffer, None
            self._plan = self._make_plan(self._plan.final_position, 0.0, self.target)
            self._plan_t0 = start
            self.target_reached = False
            self._in_window_s = 0.0
            self._release_acknowledge()
        self._demand = self._plan.sample(self._t - self._plan_t0)
        self._update_target_reached(dt_s, actual_position)
        return self._demand

    @property
    def demand(self) -> Demand:
        return self._demand

    @property
    def motion_done(self) -> bool:
        return self._t - self._plan_t0 >= self._plan.duration_s

    def statusword_bits(self) -> tuple[bool, bool]:
        """(bit 10 target reached, bit 12 set-point acknowledge)."""
        return self.target_reached, self.setpoint_acknowledge

    # --- internals -----------------------------------------------------------------------
    def _velocity_limit(self) -> float:
        return min(self.profile_velocity, self.max_profile_velocity)

    def _make_plan(self, p: float, v: float, target: float) -> Plan:
        return plan_trapezoid(p, v, target, max_velocity=self._velocity_limit(),
                              acceleration=self.profile_acceleration,
                              deceleration=self.profile_deceleration)

    def _accept(self, value: float, *, immediately: bool, relative: bool) -> None:
        if immediately:
            self.target = self.target + value if relative else value
            self._buffer = None
            self.setpoint_acknowledge = True
            if not self._halt:
                self._replan_to(self.target)
            return
        idle = self.motion_done and self._buffer is None
        if idle:
            self.target = self.target + value if relative else value
            self.setpoint_acknowledge = True
            if not self._halt:
                self._replan_to(self.target)
        elif self._buffer is None:
            # Relative to the preceding target (0x60F2 default): the one executing.
            self._buffer = self.target + value if relative else value
            self.setpoint_acknowledge = True
        # else: buffer full, bit 12 stays 1 and the set-point is not taken

    def _release_acknowledge(self) -> None:
        if not self._new_setpoint_bit and self._buffer is None:
            self.setpoint_acknowledge = False

    def _replan_to(self, target: float) -> None:
        d = self._demand
        self._plan = self._make_plan(d.position, d.velocity, target)
        self._plan_t0 = self._t
        self.target_reached = False
        self._in_window_s = 0.0

    def _replan_stop(self, deceleration: float) -> None:
        d = self._demand
        self._plan = plan_stop(d.position, d.velocity, deceleration)
        self._plan_t0 = self._t

    def _update_target_reached(self, dt_s: float, actual_position: float) -> None:
        if self._halt:
            # Halt: bit 10 = 1 once the axis is at rest (CiA 402-2, pp statusword).
            self.target_reached = self.motion_done
            return
        if self.motion_done and abs(actual_position - self.target) <= self.position_window:
            self._in_window_s += dt_s
        else:
            self._in_window_s = 0.0
        self.target_reached = self.motion_done and self._in_window_s >= self.position_window_time_s - 1e-12


class ProfileVelocity:
    """The pv ramp generator (CiA 402-2, 13)."""

    def __init__(self, *, profile_acceleration: float, profile_deceleration: float,
                 max_profile_velocity: float = math.inf, velocity_window: float = 0.0,
                 velocity_window_time_s: float = 0.0, velocity_threshold: float = 0.0,
                 velocity_threshold_time_s: float = 0.0, position: float = 0.0) -> None:
        self.profile_acceleration = profile_acceleration
        self.profile_deceleration = profile_deceleration
        self.max_profile_velocity = max_profile_velocity
        self.velocity_window = velocity_window
        self.velocity_window_time_s = velocity_window_time_s
        self.velocity_threshold = velocity_threshold
        self.velocity_threshold_time_s = velocity_threshold_time_s
        self.reset(position)

    def reset(self, position: float, velocity: float = 0.0) -> None:
        self._p, self._v, self._a = position, velocity, 0.0
        self.target_velocity = 0.0
        self._halt = False
        self._stop_decel: float | None = None
        self._in_window_s = 0.0
        self._above_threshold_s = 0.0
        self.target_reached = False
        self.speed_is_zero = velocity == 0.0

    def update(self, controlword: int, target_velocity: float) -> None:
        self._halt = bool(controlword & ControlwordBit.HALT)
        self.target_velocity = target_velocity

    def stop(self, deceleration: float) -> None:
        """Quick stop / fault reaction: ramp to zero with ``deceleration``, ignoring 0x60FF."""
        self._stop_decel = deceleration

    def _goal(self) -> tuple[float, float, float]:
        """(goal velocity, acceleration used when speeding up, when slowing down)."""
        if self._stop_decel is not None:
            return 0.0, self._stop_decel, self._stop_decel
        if self._halt:
            return 0.0, self.profile_deceleration, self.profile_deceleration
        lim = self.max_profile_velocity
        goal = min(max(self.target_velocity, -lim), lim)
        return goal, self.profile_acceleration, self.profile_deceleration

    def step(self, dt_s: float, actual_velocity: float | None = None) -> Demand:
        goal, acc, dec = self._goal()
        remaining = dt_s
        a = 0.0
        # Piecewise-exact: at most two phases per step (slow down through zero, speed up).
        for _ in range(3):
            v = self._v
            if remaining <= 0.0 or v == goal:
                break
            if v == 0.0 or ((v > 0.0) == (goal > 0.0) and abs(goal) > abs(v)):
                a, bp = math.copysign(acc, goal - v), goal  # speeding up
            else:
                # Slowing down: to the goal if it has the same sign, else to zero first.
                a, bp = math.copysign(dec, goal - v), (goal if goal * v > 0.0 else 0.0)
            t_need = abs(bp - v) / abs(a)
            t = min(t_need, remaining)
            self._p += v * t + 0.5 * a * t * t
            self._v = bp if t_need <= remaining else v + a * t
            remaining -= t
        if remaining > 0.0:
            self._p += self._v * remaining
        self._a = 0.0 if self._v == goal else a
        va = self._v if actual_velocity is None else actual_velocity
        if abs(va - goal) <= self.velocity_window and self._v == goal:
            self._in_window_s += dt_s
        else:
            self._in_window_s = 0.0
        self.target_reached = self._v == goal and self._in_window_s >= self.velocity_window_time_s - 1e-12
        # Bit 12: 1 as soon as |v| is within 0x606F; back to 0 only after |v| has stayed
        # above it for 0x6070 (the time filters the "moving" report, not standstill).
        if abs(va) <= self.velocity_threshold:
            self._above_threshold_s = 0.0
            self.speed_is_zero = True
        else:
            self._above_threshold_s += dt_s
            if self._above_threshold_s >= self.velocity_threshold_time_s - 1e-12:
                self.speed_is_zero = False
        return Demand(self._p, self._v, self._a)

    @property
    def stopped(self) -> bool:
        return self._v == 0.0

    def statusword_bits(self) -> tuple[bool, bool, bool]:
        """(bit 10 target reached, bit 12 speed is zero, bit 13 max slippage (never here))."""
        return self.target_reached, self.speed_is_zero, False
