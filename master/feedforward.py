"""Model-based feed-forward: the force the drive must make to follow the set-point exactly.

For the rigid axis ``M x'' + K1 x' = K2 u`` (u the drive command, K2 its force gain) the
feed-forward command is ``u_FF = (M/K2) x_d'' + (K1/K2) x_d'``. In SI, for a force-controlled
drive, that is the force ``F_ff = M a_d + D v_d`` (D = K1, the viscous coefficient), to which
the identified nonlinear load forces are added. Each term is switchable and has its own gain,
so the benefit of each can be measured by switching it alone:

========================  =========================================================
``acceleration``          ``M a_d``, the inertia
``velocity``              ``D v_d``, D the sum of the model's ``viscous_friction``
``friction``              dry friction: ``coulomb_friction``, ``stribeck_friction``,
                          ``asymmetric_friction``, with a smooth sign (below)
``cogging``               ``cogging`` harmonics ``A sin(2 pi x / p + phi)`` at ``x_d``
``load``                  ``force_offset`` and ``position_spring`` at ``x_d``
``timing``                not a force: the csp target's lead (see "Set-point timing")
========================  =========================================================

The models are the master's own (:mod:`master.load_model`: a controller's model, not the
plant): each term has its ``force(q, dq, t)``, with the names and parameters of the plant's
effect library, so the parameters the twin identifies drop straight in, and the sign
convention is theirs: a load force is a load the drive overcomes, hence it is *added* to the
command.
Viscous friction is linear in the velocity, so it is the velocity term (the book's K1), not
part of the friction term: every model parameter enters exactly one term.

Smooth sign. ``sign(v_d)`` steps by ``2 Fc`` at every reversal; fed forward, that step kicks
the mechanics, and near zero velocity it chatters with the set-point's rounding. The dry
friction term is therefore multiplied by ``tanh(|v_d| / v_eps)`` (so Coulomb becomes
``Fc tanh(v_d / v_eps)``): smooth, odd, bounded by the true value, 0 at rest, and at
``|v_d| = 3 v_eps`` within 0.5 % of it. ``v_eps`` (``friction_v_eps_m_s``, default 1 mm/s) is
chosen well below the speeds of a move and above the set-point noise.

Drive mapping (CiA 402-2). The force goes to the **torque offset 0x60B2** (INTEGER16, in per
mille of the motor rated torque 0x6076, converted at the screw: ``torque = F lead / 2 pi``;
:meth:`FeedForward.drive_offsets`). With ``velocity`` on, the set-point velocity also goes to
the **velocity offset 0x60B1** (INTEGER32, velocity units = counts/s through the factor group)
as the cascaded drive's kinematic feed-forward into its velocity loop; the force ``D v_d`` then
relieves the velocity loop's integrator. For a voltage-commanded plant (the EMPS benchmark)
:meth:`FeedForward.command_v` returns ``F_ff / K2`` in volts.

Set-point timing (``timing``). Without 0x60B1 in the process data (the default gantry's
8-byte RPDO1 has no room), the csp drive makes its velocity feed-forward from the target's
backward difference (0x2100): ``(x_k - x_(k-1)) / T`` over the cycle in which the position
loop already holds ``x_k``, where the axis must move ``(x_(k+1) - x_k) / T``. The velocity
feed-forward is one position period late, ``a T`` short in every acceleration phase, and the
P position loop makes that up with a following error ``a T / kp`` (less the velocity
estimate's own lag ``tau_v``, by which the axis runs ahead of the velocity loop's estimate):
5.2e-6 s^2 x a on the default gantry, 26 um at 5 m/s^2, whatever the force feed-forward does
(the velocity loop's integrator removes any force that does not fix the velocity). The master
knows the next set-point; :class:`SetpointLead` inverts the drive's csp loop (its P gain and
lags, :class:`DriveLoopTiming`, from ``[axes.X.loops]``) and sends the target ahead of the
trajectory by exactly the error that loop needs, ``delta_k (1 + kp T) = delta_(k-1) +
a_k T (T_ff - tau_v)``; the following error is still measured against the trajectory.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import numpy as np

from fieldbus.cia402.scaling import ScalingFactors
from master.config import AxisConfig, FeedForwardConfig
from master.load_model import (
    AsymmetricFriction,
    Cogging,
    CoulombFriction,
    ForceOffset,
    LoadForceModel,
    PositionSpring,
    StribeckFriction,
    ViscousFriction,
)

INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1

DRY_FRICTION = (CoulombFriction, StribeckFriction, AsymmetricFriction)
LOAD = (ForceOffset, PositionSpring)

Value = float | np.ndarray


@dataclass(frozen=True)
class FeedForwardTerms:
    """Which terms are on."""

    velocity: bool = True
    acceleration: bool = True
    friction: bool = True
    cogging: bool = True
    load: bool = True
    #: the set-point lead that makes up for the drive's one-cycle-late csp velocity
    #: feed-forward (:class:`SetpointLead`); acts with ``velocity`` only.
    timing: bool = True

    @classmethod
    def none(cls) -> FeedForwardTerms:
        return cls(**{f.name: False for f in fields(cls)})

    @classmethod
    def only(cls, *names: str) -> FeedForwardTerms:
        """Just the named terms, e.g. ``only("acceleration")``."""
        return replace(cls.none(), **{n: True for n in names})


@dataclass(frozen=True)
class FeedForwardForces:
    """Each term's contribution (N); a term that is off contributes 0."""

    velocity_n: Value
    acceleration_n: Value
    friction_n: Value
    cogging_n: Value
    load_n: Value

    @property
    def total_n(self) -> Value:
        return self.velocity_n + self.acceleration_n + self.friction_n + self.cogging_n + self.load_n


@dataclass(frozen=True)
class DriveOffsets:
    """The values for the drive's offset objects."""

    velocity_offset: int  # 0x60B1, counts/s
    torque_offset: int  # 0x60B2, per mille of rated torque 0x6076
    force_n: float  # the force behind torque_offset, before rounding and limiting


#: The drive's loop defaults (``drives.axis_sim.LoopConfig``) for keys ``[axes.X.loops]``
#: leaves out: the master's model of the drive reads the same file the drive is built from.
DRIVE_LOOP_DEFAULTS: dict[str, float] = {
    "velocity_rate_hz": 4_000.0,
    "position_rate_hz": 1_000.0,
    "velocity_filter_hz": 1_000.0,
    "position_bandwidth_hz": 20.0,
}


@dataclass(frozen=True)
class DriveLoopTiming:
    """The drive's csp cascade as far as the set-point timing goes.

    ``position_kp_1_s``: the P position loop; ``feedforward_lag_s``: how late the drive's
    difference-quotient velocity feed-forward is against the demand it goes with (one position
    period: the target applies at once, its difference is the segment that ended there);
    ``velocity_estimate_lag_s``: how far the axis runs ahead of the velocity demand, held over
    the cycle: the velocity loop's integrator holds the mean of its samples' estimates on the
    demand, and those lag the axis by half a velocity period of backward difference plus the
    first-order filter's discrete delay ``T_v (1 - alpha) / alpha``, and their mean falls half
    a velocity period before the middle of the cycle: ``T_v + T_v (1 - alpha) / alpha`` in all.
    """

    position_kp_1_s: float
    feedforward_lag_s: float
    velocity_estimate_lag_s: float

    @classmethod
    def from_loops(cls, loops: Mapping[str, float]) -> DriveLoopTiming:
        """From ``[axes.X.loops]`` (keys as ``drives.axis_sim.LoopConfig``, missing ones at its
        defaults)."""
        def get(key: str) -> float:
            return float(loops.get(key, DRIVE_LOOP_DEFAULTS[key]))

        kp = loops.get("position_kp_1_s")
        kp_1_s = float(kp) if kp is not None else 2 * math.pi * get("position_bandwidth_hz")
        t_vel = 1.0 / get("velocity_rate_hz")
        f_hz = get("velocity_filter_hz")
        alpha = 1.0 - math.exp(-2 * math.pi * f_hz * t_vel) if f_hz > 0.0 else 1.0
        return cls(kp_1_s, 1.0 / get("position_rate_hz"), t_vel + t_vel * (1 - alpha) / alpha)


class SetpointLead:
    """How far ahead of the trajectory the csp target goes (m), one call per cycle.

    The drive's loop at SYNC k+1: ``v_d = (s_k - s_(k-1)) / T + kp (s_k - y)``; for the axis
    to be at ``x_k`` there, ``s_k = x_k + delta_k`` with ``delta_k (1 + kp T) = delta_(k-1) +
    g a_k T T_ff - a_k T tau_v`` (``g`` the 0x2100 gain): in a constant acceleration
    ``delta = a (g T_ff - tau_v) / kp``, and it builds up and decays with the position loop's
    own time constant through the jerk phases.
    """

    def __init__(self, timing: DriveLoopTiming, cycle_s: float, velocity_gain: float = 1.0) -> None:
        if not cycle_s > 0.0:
            raise ValueError(f"cycle_s must be positive, got {cycle_s}")
        self.timing = timing
        self.cycle_s = cycle_s
        self.net_lag_s = velocity_gain * timing.feedforward_lag_s - timing.velocity_estimate_lag_s
        self._den = 1.0 + timing.position_kp_1_s * cycle_s
        self.lead_m = 0.0

    def step(self, acceleration_m_s2: float) -> float:
        self.lead_m = (self.lead_m + acceleration_m_s2 * self.cycle_s * self.net_lag_s) / self._den
        return self.lead_m

    def reset(self) -> None:
        self.lead_m = 0.0


def smooth_sign_weight(v: Value, v_eps_m_s: float) -> Value:
    """``tanh(|v| / v_eps)``: the factor that turns ``F(v) sign(v)`` into a smooth law."""
    if type(v) is float:  # (every cycle: abs() is np.abs's value without the array, tanh numpy's)
        return np.tanh(abs(v) / v_eps_m_s)
    return np.tanh(np.abs(v) / v_eps_m_s)


class FeedForward:
    """Feed-forward force of one axis from its configuration (``AxisConfig`` or its
    ``FeedForwardConfig``); ``terms`` defaults to the configuration's switches and may be
    replaced at run time (``ff.terms = FeedForwardTerms.only("acceleration")``).
    """

    def __init__(self, config: AxisConfig | FeedForwardConfig, *,
                 terms: FeedForwardTerms | None = None,
                 scaling: ScalingFactors | None = None, cycle_s: float = 0.001) -> None:
        #: the csp set-point lead (``timing``): only for an axis whose drive closes the loop in
        #: csp, from its ``[axes.X.loops]``
        self.lead: SetpointLead | None = None
        if isinstance(config, AxisConfig):
            scaling = scaling or config.scaling.factors()
            if config.mode == "csp" and config.controller is None:
                self.lead = SetpointLead(DriveLoopTiming.from_loops(config.loops), cycle_s,
                                         config.feedforward.velocity_gain)
            config = config.feedforward
        self.config = config
        self.scaling = scaling
        self.terms = terms or FeedForwardTerms(config.velocity, config.acceleration,
                                               config.friction, config.cogging, config.load,
                                               config.timing)
        if config.mass_kg is None or config.effects is None:
            missing = "mass_kg" if config.mass_kg is None else "effects"
            raise ValueError(f"feed-forward model incomplete: {missing} not set (a machine file "
                             "that leaves it out gets it from the emulated plant when "
                             "emulator.machine_file assembles the machine)")
        self.mass_kg = config.mass_kg
        self.v_eps_m_s = config.friction_v_eps_m_s
        effects: tuple[LoadForceModel, ...] = config.effects
        self.viscous = tuple(e for e in effects if isinstance(e, ViscousFriction))
        self._damping_n_s_m = float(sum(e.fv_n_s_m for e in self.viscous))
        self.dry = tuple(e for e in effects if isinstance(e, DRY_FRICTION))
        self.cogs = tuple(e for e in effects if isinstance(e, Cogging))
        self.loads = tuple(e for e in effects if isinstance(e, LOAD))
        unused = [e.name for e in effects
                  if not isinstance(e, (ViscousFriction, Cogging, *DRY_FRICTION, *LOAD))]
        if unused:
            raise ValueError(f"feed-forward cannot model effect(s) {unused}")

    def position_lead_m(self, a_d: float) -> float:
        """This cycle's csp set-point lead (m) at the set-point's acceleration; 0 with the
        ``timing`` or ``velocity`` term off (then the state restarts from rest)."""
        if self.lead is None:
            return 0.0
        if not (self.terms.timing and self.terms.velocity):
            self.lead.reset()
            return 0.0
        return self.lead.step(a_d)

    def reset_lead(self) -> None:
        """At a hold: the axis at rest, no lead."""
        if self.lead is not None:
            self.lead.reset()

    @property
    def damping_n_s_m(self) -> float:
        """D of the velocity term: the model's viscous friction."""
        return self._damping_n_s_m  # (the effects are frozen: summed once)

    def forces(self, x_d: Value, v_d: Value, a_d: Value, t: Value = 0.0) -> FeedForwardForces:
        """Every term at the desired position (m), velocity (m/s), acceleration (m/s^2)."""
        if type(x_d) is float and type(v_d) is float and type(a_d) is float:
            return self._forces_at(x_d, v_d, a_d, t)
        c, on = self.config, self.terms
        x = np.asarray(x_d, dtype=float)
        v = np.asarray(v_d, dtype=float)
        a = np.asarray(a_d, dtype=float)
        zero = np.zeros(np.broadcast(x, v, a).shape)
        vel = c.velocity_gain * self.damping_n_s_m * v + zero if on.velocity else zero
        acc = c.acceleration_gain * self.mass_kg * a + zero if on.acceleration else zero
        fric = zero
        if on.friction and self.dry:
            raw = sum((e.force(x, v, t) for e in self.dry), zero)
            fric = c.friction_gain * raw * smooth_sign_weight(v, self.v_eps_m_s)
        cog = zero
        if on.cogging and self.cogs:
            cog = c.cogging_gain * sum((e.force(x, v, t) for e in self.cogs), zero)
        load = zero
        if on.load and self.loads:
            load = c.load_gain * sum((e.force(x, v, t) for e in self.loads), zero)
        scalar = zero.ndim == 0
        out = (vel, acc, fric, cog, load)
        if scalar:
            return FeedForwardForces(*(float(f) for f in out))
        return FeedForwardForces(*out)

    def _forces_at(self, x: float, v: float, a: float, t: Value) -> FeedForwardForces:
        """:meth:`forces` at one instant (floats), as every cycle of every axis asks: the same
        terms in the same order, without the arrays (bit-identical: IEEE arithmetic either way,
        the transcendental functions numpy's in both; ``tests/master/test_feedforward.py``)."""
        return FeedForwardForces(*self._terms_at(x, v, a, t))

    def _terms_at(self, x: float, v: float, a: float, t: Value) -> tuple[float, float, float, float, float]:
        """:meth:`_forces_at`'s five terms, in :class:`FeedForwardForces`' order."""
        c, on = self.config, self.terms
        vel = c.velocity_gain * self.damping_n_s_m * v + 0.0 if on.velocity else 0.0
        acc = c.acceleration_gain * self.mass_kg * a + 0.0 if on.acceleration else 0.0
        fric: Value = 0.0
        cog: Value = 0.0
        load: Value = 0.0
        if on.friction and self.dry:
            raw: Value = 0.0
            for dry in self.dry:
                raw = raw + dry.force(x, v, t)
            fric = c.friction_gain * raw * smooth_sign_weight(v, self.v_eps_m_s)
        if on.cogging and self.cogs:
            ripple: Value = 0.0
            for cogging in self.cogs:
                ripple = ripple + cogging.force(x, v, t)
            cog = c.cogging_gain * ripple
        if on.load and self.loads:
            loads: Value = 0.0
            for term in self.loads:
                loads = loads + term.force(x, v, t)
            load = c.load_gain * loads
        return float(vel), float(acc), float(fric), float(cog), float(load)

    def force_n(self, x_d: Value, v_d: Value, a_d: Value, t: Value = 0.0) -> Value:
        """The total feed-forward force (N)."""
        if type(x_d) is float and type(v_d) is float and type(a_d) is float:
            # FeedForwardForces.total_n's sum, in its order, without the record (every cycle)
            vel, acc, fric, cog, load = self._terms_at(x_d, v_d, a_d, t)
            return vel + acc + fric + cog + load
        return self.forces(x_d, v_d, a_d, t).total_n

    def command_v(self, x_d: Value, v_d: Value, a_d: Value, gtau_n_v: float,
                  t: Value = 0.0) -> Value:
        """``u_FF = F_ff / K2`` for a drive commanded in volts, K2 = ``gtau_n_v`` (N/V)."""
        return self.force_n(x_d, v_d, a_d, t) / gtau_n_v

    def drive_offsets(self, x_d: float, v_d: float, a_d: float, t: float = 0.0) -> DriveOffsets:
        """0x60B1 velocity offset (counts/s) and 0x60B2 torque offset (per mille), limited to
        their data types."""
        if self.scaling is None:
            raise ValueError("drive_offsets needs the axis scaling (build FeedForward from the "
                             "AxisConfig, or pass scaling=)")
        force = float(self.force_n(x_d, v_d, a_d, t))
        vel = self.config.velocity_gain * v_d if self.terms.velocity else 0.0
        velocity_offset = min(max(self.scaling.velocity_to_counts(vel), INT32_MIN), INT32_MAX)
        torque_offset = min(max(self.scaling.force_to_per_mille(force), INT16_MIN), INT16_MAX)
        return DriveOffsets(velocity_offset, torque_offset, force)
