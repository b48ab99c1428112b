"""Set-point generation for point-to-point moves, in SI units (m, m/s, m/s^2, m/s^3).

Two generators, one interface (``duration_s`` and ``sample(t) -> (pos, vel, acc)``, one value
per axis):

- :class:`MultiAxisMove`: a jerk-limited, time-synchronised move computed by ruckig (its
  offline ``Ruckig.calculate`` -> ``Trajectory``). With ``Synchronization.Time`` every axis
  is stretched to the duration of the slowest, so all arrive together, as a gantry needs; with
  ``DurationDiscretization.Discrete`` that duration is a whole number of control cycles, so the
  last cyclic set-point is the target exactly.
- :class:`MinimumJerkMove`: the rest-to-rest fifth-order polynomial
  ``x(t) = x0 + D (10 s^3 - 15 s^4 + 6 s^5)``, ``s = t/T``, the motion that minimises the
  integrated squared jerk. Its peaks are closed-form: ``v = 1.875 D/T`` at ``s = 1/2``,
  ``a = 5.7735 D/T^2`` (``10/sqrt(3)``) at ``s = 1/2 -/+ sqrt(3)/6``, ``j = 60 D/T^3`` at the
  ends, so ``T`` follows directly from the limits.

:class:`OnlineTrajectory` wraps ruckig's online ``update()``, one call per control cycle, for
a target that may change while moving (jog, re-targeting, a stop).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import ruckig

Vector = float | Sequence[float] | np.ndarray

#: Peak velocity of the minimum-jerk polynomial, in units of D/T (at s = 1/2).
MIN_JERK_PEAK_VELOCITY = 1.875
#: Peak acceleration, in units of D/T^2: 10/sqrt(3), at s = 1/2 -/+ sqrt(3)/6.
MIN_JERK_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)
#: Peak jerk, in units of D/T^3 (at s = 0 and s = 1).
MIN_JERK_PEAK_JERK = 60.0


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One axis's set-point for one control cycle."""

    position_m: float
    velocity_m_s: float = 0.0
    acceleration_m_s2: float = 0.0
    jerk_m_s3: float = 0.0


def _per_axis(name: str, value: Vector, n: int, *, positive: bool) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or {n} values (one per axis), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite, got {arr.tolist()}")
    if positive:
        bad = np.flatnonzero(arr <= 0.0)
        if bad.size:
            raise ValueError(f"{name}[{int(bad[0])}]: limit must be positive, got {arr[bad[0]]}")
    return arr


class MultiAxisMove:
    """A jerk-limited point-to-point move of several axes that all start and arrive together.

    ``start`` and ``target`` are positions (m); the limits are scalars or one per axis.
    ``start_velocity``/``start_acceleration`` allow starting from a moving state (a blended
    move); the target is always reached at rest. Before ``t = 0`` the move holds ``start``
    state, after ``duration_s`` it holds the target.
    """

    def __init__(self, start: Vector, target: Vector, v_max: Vector, a_max: Vector,
                 j_max: Vector, cycle_s: float, *, start_velocity: Vector = 0.0,
                 start_acceleration: Vector = 0.0, synchronise: bool = True) -> None:
        if not cycle_s > 0.0:
            raise ValueError(f"cycle_s: the control period must be positive, got {cycle_s}")
        start_arr = np.atleast_1d(np.asarray(start, dtype=float))
        n = start_arr.size
        self.n_axes = n
        self.cycle_s = float(cycle_s)
        self.start = _per_axis("start", start_arr, n, positive=False)
        self.target = _per_axis("target", target, n, positive=False)
        self.v_max = _per_axis("v_max", v_max, n, positive=True)
        self.a_max = _per_axis("a_max", a_max, n, positive=True)
        self.j_max = _per_axis("j_max", j_max, n, positive=True)
        inp = ruckig.InputParameter(n)
        inp.current_position = self.start.tolist()
        inp.current_velocity = _per_axis("start_velocity", start_velocity, n, positive=False).tolist()
        inp.current_acceleration = _per_axis("start_acceleration", start_acceleration, n,
                                             positive=False).tolist()
        inp.target_position = self.target.tolist()
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        inp.max_velocity = self.v_max.tolist()
        inp.max_acceleration = self.a_max.tolist()
        inp.max_jerk = self.j_max.tolist()
        inp.synchronization = (ruckig.Synchronization.Time if synchronise
                               else ruckig.Synchronization.No)
        # A duration that is a whole number of cycles: the last cyclic sample is the target.
        inp.duration_discretization = ruckig.DurationDiscretization.Discrete
        self._trajectory = ruckig.Trajectory(n)
        try:
            result = ruckig.Ruckig(n, self.cycle_s).calculate(inp, self._trajectory)
        except ruckig.RuckigError as exc:
            raise ValueError(f"ruckig refused the move: {str(exc).strip().splitlines()[0]}") from exc
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise ValueError(f"ruckig refused the move: {result}")
        self.duration_s = float(self._trajectory.duration)
        #: duration each axis would need alone (before time synchronisation)
        self.independent_durations_s = np.asarray(self._trajectory.independent_min_durations)
        self._jerk_tables = [self._phase_table(dof) for dof in range(n)]
        #: the same tables as lists, and the target as floats, for :meth:`setpoints`
        self._jerk_lists = [(ends.tolist(), jerks.tolist()) for ends, jerks in self._jerk_tables]
        self._at_rest = [Setpoint(p, 0.0, 0.0, 0.0) for p in self.target.tolist()]

    def _phase_table(self, dof: int) -> tuple[np.ndarray, np.ndarray]:
        """(phase end times, jerk of each phase) of one axis, brake pre-phase included."""
        profile = self._trajectory.profiles[0][dof]
        ends: list[float] = []
        jerks: list[float] = []
        elapsed = 0.0
        brake = profile.brake
        for dt, j in zip(brake.t, brake.j, strict=True):
            if dt > 0.0:
                elapsed += dt
                ends.append(elapsed)
                jerks.append(j)
        for dt, j in zip(profile.t, profile.j, strict=True):
            elapsed += dt
            ends.append(elapsed)
            jerks.append(j)
        return np.asarray(ends), np.asarray(jerks)

    @property
    def n_cycles(self) -> int:
        """Control cycles from start to target (``duration_s / cycle_s``, an integer)."""
        return round(self.duration_s / self.cycle_s)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position m, velocity m/s, acceleration m/s^2) of every axis at time ``t`` s."""
        if t >= self.duration_s:  # hold exactly at rest on the target
            return self.target.copy(), np.zeros(self.n_axes), np.zeros(self.n_axes)
        pos, vel, acc = self._trajectory.at_time(max(float(t), 0.0))
        return np.asarray(pos), np.asarray(vel), np.asarray(acc)

    def jerk(self, t: float) -> np.ndarray:
        """Jerk (m/s^3) of every axis at ``t``: piecewise constant, from ruckig's profile phases."""
        out = np.zeros(self.n_axes)
        if not 0.0 <= t < self.duration_s:
            return out
        for dof, (ends, jerks) in enumerate(self._jerk_tables):
            k = int(np.searchsorted(ends, t, side="right"))
            if k < jerks.size:
                out[dof] = jerks[k]
        return out

    def setpoints(self, t: float) -> list[Setpoint]:
        """:meth:`sample` and :meth:`jerk` at ``t`` as one set-point per axis: the same numbers,
        from ruckig's lists and the phase tables as they are (a bisection for the
        ``searchsorted``: the master asks every cycle)."""
        if t >= self.duration_s:
            return list(self._at_rest)
        pos, vel, acc = self._trajectory.at_time(max(float(t), 0.0))
        out = []
        for p, v, a, (ends, jerks) in zip(pos, vel, acc, self._jerk_lists, strict=True):
            j = 0.0
            if t >= 0.0:
                k = bisect_right(ends, t)
                if k < len(jerks):
                    j = jerks[k]
            out.append(Setpoint(p, v, a, j))
        return out

    def times(self) -> np.ndarray:
        """The cyclic sample times 0, cycle_s, ..., duration_s (n_cycles + 1 of them)."""
        return np.arange(self.n_cycles + 1) * self.cycle_s

    def sampled(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, pos, vel, acc) at every cycle; arrays of shape (n_cycles + 1, n_axes)."""
        t = self.times()
        pos = np.empty((t.size, self.n_axes))
        vel = np.empty_like(pos)
        acc = np.empty_like(pos)
        for k, tk in enumerate(t):
            pos[k], vel[k], acc[k] = self.sample(tk)
        return t, pos, vel, acc

    def __iter__(self) -> Iterator[list[Setpoint]]:
        """The set-points of every cycle, start to target inclusive."""
        for tk in self.times():
            yield self.setpoints(tk)


class MinimumJerkMove:
    """Rest-to-rest minimum-jerk move ``x0 -> x1`` of duration ``duration_s`` (one or more axes).

    All axes share ``T``, so they start and arrive together; the polynomial is
    ``x = x0 + D (10 s^3 - 15 s^4 + 6 s^5)``, ``v = D/T (30 s^2 - 60 s^3 + 30 s^4)``,
    ``a = D/T^2 (60 s - 180 s^2 + 120 s^3)``, ``j = D/T^3 (60 - 360 s + 360 s^2)``.
    """

    def __init__(self, x0: Vector, x1: Vector, duration_s: float) -> None:
        self.x0 = np.atleast_1d(np.asarray(x0, dtype=float))
        self.x1 = _per_axis("x1", x1, self.x0.size, positive=False)
        self.n_axes = self.x0.size
        self.distance = self.x1 - self.x0
        if not duration_s >= 0.0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        if duration_s == 0.0 and np.any(self.distance != 0.0):
            raise ValueError("a move over a non-zero distance needs a positive duration")
        self.duration_s = float(duration_s)

    @staticmethod
    def duration_for_limits(distance_m: Vector, v_max: Vector, a_max: Vector,
                            j_max: Vector | None = None, cycle_s: float | None = None) -> float:
        """Shortest ``T`` keeping every axis inside its limits, from the closed-form peaks.

        ``T >= 1.875 |D| / v_max``, ``T >= sqrt(5.7735 |D| / a_max)`` and, if given,
        ``T >= (60 |D| / j_max)^(1/3)``; rounded up to whole cycles if ``cycle_s`` is given.
        """
        d = np.abs(np.atleast_1d(np.asarray(distance_m, dtype=float)))
        n = d.size
        v = _per_axis("v_max", v_max, n, positive=True)
        a = _per_axis("a_max", a_max, n, positive=True)
        candidates = [MIN_JERK_PEAK_VELOCITY * d / v,
                      np.sqrt(MIN_JERK_PEAK_ACCELERATION * d / a)]
        if j_max is not None:
            j = _per_axis("j_max", j_max, n, positive=True)
            candidates.append(np.cbrt(MIN_JERK_PEAK_JERK * d / j))
        t = float(np.max(candidates))
        if cycle_s is not None and t > 0.0:
            # the tiny tolerance keeps an exact multiple from being rounded up by float noise
            t = math.ceil(t / cycle_s - 1e-9) * cycle_s
        return t

    @classmethod
    def from_limits(cls, x0: Vector, x1: Vector, v_max: Vector, a_max: Vector,
                    j_max: Vector | None = None, cycle_s: float | None = None) -> MinimumJerkMove:
        x0a = np.atleast_1d(np.asarray(x0, dtype=float))
        x1a = _per_axis("x1", x1, x0a.size, positive=False)
        return cls(x0a, x1a, cls.duration_for_limits(x1a - x0a, v_max, a_max, j_max, cycle_s))

    def _s(self, t: float) -> float:
        if self.duration_s == 0.0:
            return 1.0
        return min(max(float(t) / self.duration_s, 0.0), 1.0)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position m, velocity m/s, acceleration m/s^2) of every axis at ``t``."""
        s = self._s(t)
        T = self.duration_s
        d = self.distance
        pos = self.x0 + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
        if T == 0.0 or t <= 0.0 or t >= T:
            return pos, np.zeros(self.n_axes), np.zeros(self.n_axes)
        vel = d / T * (30 * s**2 - 60 * s**3 + 30 * s**4)
        acc = d / T**2 * (60 * s - 180 * s**2 + 120 * s**3)
        return pos, vel, acc

    def jerk(self, t: float) -> np.ndarray:
        T = self.duration_s
        if T == 0.0 or not 0.0 <= t <= T:
            return np.zeros(self.n_axes)
        s = self._s(t)
        return self.distance / T**3 * (60 - 360 * s + 360 * s**2)

    def setpoints(self, t: float) -> list[Setpoint]:
        pos, vel, acc = self.sample(t)
        jerk = self.jerk(t)
        return [Setpoint(float(p), float(v), float(a), float(j))
                for p, v, a, j in zip(pos, vel, acc, jerk, strict=True)]

    @property
    def peak_velocity(self) -> np.ndarray:
        return MIN_JERK_PEAK_VELOCITY * np.abs(self.distance) / self.duration_s

    @property
    def peak_acceleration(self) -> np.ndarray:
        return MIN_JERK_PEAK_ACCELERATION * np.abs(self.distance) / self.duration_s**2

    @property
    def peak_jerk(self) -> np.ndarray:
        return MIN_JERK_PEAK_JERK * np.abs(self.distance) / self.duration_s**3


class OnlineTrajectory:
    """Ruckig's online interface: one ``step()`` per control cycle towards a target that may change.

    Unlike :class:`MultiAxisMove` the state carries over: a new target set mid-move is
    reached from the current position, velocity and acceleration without a jump.
    """

    def __init__(self, position_m: Vector, v_max: Vector, a_max: Vector, j_max: Vector,
                 cycle_s: float, *, synchronise: bool = True) -> None:
        pos = np.atleast_1d(np.asarray(position_m, dtype=float))
        n = pos.size
        if not cycle_s > 0.0:
            raise ValueError(f"cycle_s: the control period must be positive, got {cycle_s}")
        self.n_axes = n
        self.cycle_s = float(cycle_s)
        self._otg = ruckig.Ruckig(n, self.cycle_s)
        self._inp = ruckig.InputParameter(n)
        self._out = ruckig.OutputParameter(n)
        self._inp.current_position = pos.tolist()
        self._inp.current_velocity = [0.0] * n
        self._inp.current_acceleration = [0.0] * n
        self._inp.target_position = pos.tolist()
        self._inp.target_velocity = [0.0] * n
        self._inp.max_velocity = _per_axis("v_max", v_max, n, positive=True).tolist()
        self._inp.max_acceleration = _per_axis("a_max", a_max, n, positive=True).tolist()
        self._inp.max_jerk = _per_axis("j_max", j_max, n, positive=True).tolist()
        self._inp.synchronization = (ruckig.Synchronization.Time if synchronise
                                     else ruckig.Synchronization.No)
        self.finished = True

    def set_target(self, position_m: Vector, velocity_m_s: Vector = 0.0) -> None:
        self._inp.target_position = _per_axis("target", position_m, self.n_axes, positive=False).tolist()
        self._inp.target_velocity = _per_axis("target_velocity", velocity_m_s, self.n_axes,
                                              positive=False).tolist()
        self.finished = False

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one cycle; returns the new (position, velocity, acceleration)."""
        try:
            result = self._otg.update(self._inp, self._out)
        except ruckig.RuckigError as exc:
            raise ValueError(f"ruckig refused the move: {str(exc).strip().splitlines()[0]}") from exc
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise ValueError(f"ruckig refused the move: {result}")
        self.finished = result == ruckig.Result.Finished
        self._out.pass_to_input(self._inp)
        return (np.asarray(self._out.new_position), np.asarray(self._out.new_velocity),
                np.asarray(self._out.new_acceleration))

    @property
    def jerk(self) -> np.ndarray:
        return np.asarray(self._out.new_jerk)


class StopMove:
    """Jerk-limited braking of several axes from a moving state to rest (ruckig's velocity
    interface, target velocity and acceleration zero): a PLC's "stop" of a move under way.

    Phase synchronisation (``Synchronization.Phase``) keeps the axes' profiles proportional
    where the state allows it, so a straight move brakes on its own line; ruckig falls back to
    time synchronisation (all at rest together) where it does not. The duration is a whole number
    of cycles (``DurationDiscretization.Discrete``). Same interface as :class:`MultiAxisMove`:
    iterate for the cyclic set-points, the last one at rest.
    """

    def __init__(self, position_m: Vector, velocity_m_s: Vector, acceleration_m_s2: Vector,
                 a_max: Vector, j_max: Vector, cycle_s: float) -> None:
        if not cycle_s > 0.0:
            raise ValueError(f"cycle_s: the control period must be positive, got {cycle_s}")
        pos = np.atleast_1d(np.asarray(position_m, dtype=float))
        n = pos.size
        self.n_axes = n
        self.cycle_s = float(cycle_s)
        inp = ruckig.InputParameter(n)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position = _per_axis("position", pos, n, positive=False).tolist()
        inp.current_velocity = _per_axis("velocity", velocity_m_s, n, positive=False).tolist()
        inp.current_acceleration = _per_axis("acceleration", acceleration_m_s2, n,
                                             positive=False).tolist()
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        inp.max_acceleration = _per_axis("a_max", a_max, n, positive=True).tolist()
        inp.max_jerk = _per_axis("j_max", j_max, n, positive=True).tolist()
        inp.synchronization = ruckig.Synchronization.Phase
        inp.duration_discretization = ruckig.DurationDiscretization.Discrete
        self._trajectory = ruckig.Trajectory(n)
        try:
            result = ruckig.Ruckig(n, self.cycle_s).calculate(inp, self._trajectory)
        except ruckig.RuckigError as exc:
            raise ValueError(f"ruckig refused the stop: {str(exc).strip().splitlines()[0]}") from exc
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise ValueError(f"ruckig refused the stop: {result}")
        self.duration_s = float(self._trajectory.duration)
        end, _v, _a = self._trajectory.at_time(self.duration_s)
        #: Where each axis comes to rest, m.
        self.rest_m = np.asarray(end)

    @property
    def n_cycles(self) -> int:
        return round(self.duration_s / self.cycle_s)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position m, velocity m/s, acceleration m/s^2) of every axis at ``t``; at rest after."""
        if t >= self.duration_s:
            return self.rest_m.copy(), np.zeros(self.n_axes), np.zeros(self.n_axes)
        pos, vel, acc = self._trajectory.at_time(max(float(t), 0.0))
        return np.asarray(pos), np.asarray(vel), np.asarray(acc)

    def __iter__(self) -> Iterator[list[Setpoint]]:
        """The set-points of every cycle after the present one, to rest inclusive."""
        for k in range(1, self.n_cycles + 1):
            pos, vel, acc = self.sample(k * self.cycle_s)
            yield [Setpoint(float(p), float(v), float(a)) for p, v, a in zip(pos, vel, acc, strict=True)]
