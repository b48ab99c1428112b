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
"""

from __future__ import annotations

from dataclasses import dataclass, replace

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

    @classmethod
    def none(cls) -> FeedForwardTerms:
        return cls(False, False, False, False, False)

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


def smooth_sign_weight(v: Value, v_eps_m_s: float) -> Value:
    """``tanh(|v| / v_eps)``: the factor that turns ``F(v) sign(v)`` into a smooth law."""
    return np.tanh(np.abs(v) / v_eps_m_s)


class FeedForward:
    """Feed-forward force of one axis from its configuration (``AxisConfig`` or its
    ``FeedForwardConfig``); ``terms`` defaults to the configuration's switches and may be
    replaced at run time (``ff.terms = FeedForwardTerms.only("acceleration")``).
    """

    def __init__(self, config: AxisConfig | FeedForwardConfig, *,
                 terms: FeedForwardTerms | None = None,
                 scaling: ScalingFactors | None = None) -> None:
        if isinstance(config, AxisConfig):
            scaling = scaling or config.scaling.factors()
            config = config.feedforward
        self.config = config
        self.scaling = scaling
        self.terms = terms or FeedForwardTerms(config.velocity, config.acceleration,
                                               config.friction, config.cogging, config.load)
        if config.mass_kg is None or config.effects is None:
            missing = "mass_kg" if config.mass_kg is None else "effects"
            raise ValueError(f"feed-forward model incomplete: {missing} not set (a machine file "
                             "that leaves it out gets it from the emulated plant when "
                             "emulator.machine_file assembles the machine)")
        self.mass_kg = config.mass_kg
        self.v_eps_m_s = config.friction_v_eps_m_s
        effects: tuple[LoadForceModel, ...] = config.effects
        self.viscous = tuple(e for e in effects if isinstance(e, ViscousFriction))
        self.dry = tuple(e for e in effects if isinstance(e, DRY_FRICTION))
        self.cogs = tuple(e for e in effects if isinstance(e, Cogging))
        self.loads = tuple(e for e in effects if isinstance(e, LOAD))
        unused = [e.name for e in effects
                  if not isinstance(e, (ViscousFriction, Cogging, *DRY_FRICTION, *LOAD))]
        if unused:
            raise ValueError(f"feed-forward cannot model effect(s) {unused}")

    @property
    def damping_n_s_m(self) -> float:
        """D of the velocity term: the model's viscous friction."""
        return float(sum(e.fv_n_s_m for e in self.viscous))

    def forces(self, x_d: Value, v_d: Value, a_d: Value, t: Value = 0.0) -> FeedForwardForces:
        """Every term at the desired position (m), velocity (m/s), acceleration (m/s^2)."""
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

    def force_n(self, x_d: Value, v_d: Value, a_d: Value, t: Value = 0.0) -> Value:
        """The total feed-forward force (N)."""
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
