"""A gantry of three servo drives on one coupled mechanics, a bus cycle per call.

:class:`GantrySim` is the Python side of :mod:`drives.plant.machine`: X1 and X2 drive the two
ends of a beam, Y carries the slider along it. Each member is a full drive (its motor, its
loops, its sensors and its axis effects, from its :class:`drives.axis_sim.ServoAxisConfig`); the
beam, the yaw compliance and the load split between X1 and X2 are the machine's. One call
advances all three drives in a single compiled call::

    gantry = GantrySim(x1_config, x2_config, y_config, GantryParams(...))
    actuals = gantry.advance(0.001, [cmd_x1, cmd_x2, cmd_y])  # -> [Actuals X1, X2, Y]

For the CiA 402 nodes each member is also a :class:`GantryMember` (``gantry.members[i]``),
a :class:`drives.axis_sim.ServoAxisSim` whose arrays live in the machine: the run-time
settings (current limit, velocity limit, gains), ``truth()``, ``time_s`` and ``plant_step_s``
work as on a single drive; only advancing goes through the machine.

Masses: the carriages and the slider are :class:`GantryParams`'; each motor adds its reflected
inertia to its own axis. A member's ``ServoAxisConfig.load_mass_kg`` is then used only to design
that drive's default gains (give the X axes their share of beam and slider, as
``master/machines/default_gantry.toml`` does).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drives.axis_sim import Actuals, AxisCommand, ServoAxisConfig, ServoAxisSim
from drives.plant import arm as ARM
from drives.plant import kernel as K
from drives.plant import machine as MK
from drives.plant.effects import (
    N_FLAT,
    Backlash,
    Effect,
    Linkage,
    LuGreFriction,
    MotorViscousFriction,
    Resonance,
    model_to_flat,
)
from drives.plant.motor import RotaryMotor
from drives.plant.up_axis import UpAxisMechanics, UpAxisParams

MEMBER_NAMES = ("X1", "X2", "Y")


@dataclass(frozen=True)
class GantryParams:
    """The gantry's own mechanics (names as ``[gantry]`` in the machine TOML).

    Attributes:
        beam_length_m: distance between the two carriages' joints, m.
        m1_kg, m2_kg: X1 and X2 carriages (the X motors' reflected inertia comes on top), kg.
        beam_mass_kg: the beam, kg.
        slider_mass_kg: the Y slider and its payload, kg (moves with the beam in x and along it
            in y; the Y motor's reflected inertia comes on top along the beam only).
        yaw_stiffness_n_m_rad: torsional stiffness between beam yaw and the carriages'
            differential position (x1 - x2)/l, N m/rad.
        yaw_damping_n_m_s_rad: damping of the same, N m s/rad.
        beam_yaw_inertia_kg_m2: yaw inertia of the beam about its centre, kg m^2 (None: a
            uniform rod, beam_mass_kg * beam_length_m^2 / 12).
        slider_centre_m: the Y axis position at which the slider is at the beam centre, m.
    """

    beam_length_m: float = 0.6
    m1_kg: float = 15.0
    m2_kg: float = 15.0
    beam_mass_kg: float = 10.0
    slider_mass_kg: float = 5.0
    yaw_stiffness_n_m_rad: float = 1.0e4
    yaw_damping_n_m_s_rad: float = 5.0
    beam_yaw_inertia_kg_m2: float | None = None
    slider_centre_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("beam_length_m", "m1_kg", "m2_kg", "beam_mass_kg", "slider_mass_kg",
                     "yaw_stiffness_n_m_rad"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"GantryParams.{name} must be positive, got {getattr(self, name)}")
        if self.yaw_damping_n_m_s_rad < 0.0:
            raise ValueError("GantryParams.yaw_damping_n_m_s_rad must be >= 0, got "
                             f"{self.yaw_damping_n_m_s_rad}")
        if self.beam_yaw_inertia_kg_m2 is not None and not self.beam_yaw_inertia_kg_m2 > 0.0:
            raise ValueError("GantryParams.beam_yaw_inertia_kg_m2 must be positive, got "
                             f"{self.beam_yaw_inertia_kg_m2}")

    @property
    def beam_inertia_kg_m2(self) -> float:
        if self.beam_yaw_inertia_kg_m2 is not None:
            return self.beam_yaw_inertia_kg_m2
        return self.beam_mass_kg * self.beam_length_m**2 / 12.0

    @classmethod
    def from_config(cls, gantry: object, *, slider_centre_m: float | None = None) -> GantryParams:
        """From a ``master.config.GantryConfig`` (duck-typed: the drive does not import the
        master). ``slider_centre_m`` defaults to the config's own, else 0."""
        def get(name: str) -> float:
            return float(getattr(gantry, name))

        centre = slider_centre_m
        if centre is None:
            centre = float(getattr(gantry, "slider_centre_m", 0.0))
        inertia = getattr(gantry, "beam_yaw_inertia_kg_m2", None)
        return cls(beam_length_m=get("beam_length_m"), m1_kg=get("m1_kg"), m2_kg=get("m2_kg"),
                   beam_mass_kg=get("beam_mass_kg"), slider_mass_kg=get("slider_mass_kg"),
                   yaw_stiffness_n_m_rad=get("yaw_stiffness_n_m_rad"),
                   yaw_damping_n_m_s_rad=get("yaw_damping_n_m_s_rad"),
                   beam_yaw_inertia_kg_m2=None if inertia is None else float(inertia),
                   slider_centre_m=centre)

    @classmethod
    def from_machine_config(cls, machine: object) -> GantryParams:
        """From a ``master.config.MachineConfig`` with a ``[gantry]``; without a
        ``slider_centre_m`` key the beam centre is taken at the middle of the slider axis's
        travel limits."""
        gantry = getattr(machine, "gantry", None)
        if gantry is None:
            raise ValueError("the machine configuration has no [gantry] section")
        centre = getattr(gantry, "slider_centre_m", None)
        if centre is None:
            limits = machine.axis(gantry.slider_axis).limits  # type: ignore[attr-defined]
            centre = 0.5 * (limits.position_min_m + limits.position_max_m)
        return cls.from_config(gantry, slider_centre_m=float(centre))


@dataclass(frozen=True, slots=True)
class GantryTruth:
    """The gantry's physical state (not visible to the drives), SI.

    ``skew_m = x1 - x2``; ``yaw_rad`` the beam's own yaw (positive when X1 leads);
    ``yaw_twist_rad = yaw_rad - skew_m / beam_length`` the deflection of the yaw compliance;
    ``slider_position_m`` the Y axis coordinate, ``slider_offset_m`` its distance from the beam
    centre (towards X2), ``slider_x_m`` the slider's position along x.
    """

    time_s: float
    x1_m: float
    x1_velocity_m_s: float
    x2_m: float
    x2_velocity_m_s: float
    beam_x_m: float
    yaw_rad: float
    yaw_rate_rad_s: float
    slider_position_m: float
    slider_velocity_m_s: float
    slider_offset_m: float
    slider_x_m: float
    skew_m: float
    yaw_twist_rad: float
    yaw_torque_n_m: float
    currents_a: tuple[float, float, float]


class GantryMember(ServoAxisSim):
    """One drive of a :class:`GantrySim`: a :class:`ServoAxisSim` whose kernel arrays are
    views into the machine's, so its settings and ``truth()`` work as on a single drive.
    It is advanced only by the machine."""

    def __init__(self, config: ServoAxisConfig, machine: CoupledDrives, index: int, *,
                 position_m: float = 0.0) -> None:
        super().__init__(config, position_m=position_m)
        self.machine = machine
        self.index = index
        self.name = machine.member_names[index]
        i = index
        for attr, flat, n in (("_x", machine._x, K.N_STATE), ("_pp", machine._pp, N_FLAT),
                              ("_pd", machine._pd, K.N_DRIVE), ("_cmd", machine._cmd, K.N_CMD),
                              ("_out", machine._out, K.N_OUT), ("_rng", machine._rng, 1)):
            view = flat[i * n:(i + 1) * n]
            view[:] = getattr(self, attr)
            setattr(self, attr, view)
        self._bound = True

    def reset(self, position_m: float = 0.0, velocity_m_s: float = 0.0) -> None:
        """This drive at ``position_m`` (moving at ``velocity_m_s``), disabled, and its axis of
        the machine with it (an X axis keeps the beam's yaw spring relaxed)."""
        super().reset(position_m, velocity_m_s)
        if getattr(self, "_bound", False):
            self.machine._place_member(self.index, position_m, velocity_m_s)

    def advance(self, cycle_s: float, command: AxisCommand) -> Actuals:
        raise self._advanced_by_machine("advance")

    def advance_loaded(self, cycle_s: float) -> float:
        raise self._advanced_by_machine("advance")

    def advance_traced(self, cycle_s: float, command: AxisCommand) -> tuple[Actuals, np.ndarray]:
        raise self._advanced_by_machine("advance_traced")

    def _advanced_by_machine(self, method: str) -> RuntimeError:
        return RuntimeError(f"member {self.name} is advanced by its machine: "
                            f"{type(self.machine).__name__}.{method}(cycle_s, commands)")

    def set_effects(self, effects: list[Effect] | tuple[Effect, ...]) -> None:
        """Replace this axis's load effects (in the machine's arrays); the state is kept."""
        self.machine._check_effects(self.name, effects)
        self._pp[:] = model_to_flat(self.config.moving_mass_kg, list(effects))


def _check_member_effects(name: str, effects: Sequence[Effect]) -> None:
    for e in effects:
        if isinstance(e, (Resonance, Backlash, LuGreFriction, Linkage, MotorViscousFriction)):
            raise ValueError(f"gantry member {name}: effect {e.name!r} is not available on a "
                             "gantry axis (its mechanics are the machine's rigid axes)")


class CoupledDrives:
    """What the coupled machines share (:class:`GantrySim`, :class:`ArmSim`): member drives
    whose kernel states lie side by side in flat arrays, so that one compiled call per bus cycle
    (the machine's kernel, :meth:`_kernel`) runs every drive and the mechanics between them."""

    #: the machine's word in messages ("gantry", "arm")
    kind = ""
    member_names: tuple[str, ...]
    members: tuple[GantryMember, ...]
    _no_trace: np.ndarray  # (0, the kernel's trace columns)

    def _init_members(self, configs: Sequence[ServoAxisConfig]) -> None:
        n = len(configs)
        self._x = np.zeros(n * K.N_STATE)
        self._pp = np.zeros(n * N_FLAT)
        self._pd = np.zeros(n * K.N_DRIVE)
        self._cmd = np.zeros(n * K.N_CMD)
        self._out = np.zeros(n * K.N_OUT)
        self._rng = np.zeros(n, dtype=np.uint64)
        self.members = tuple(GantryMember(cfg, self, i) for i, cfg in enumerate(configs))
        steps = {m.name: m.plant_step_s for m in self.members}
        if len(set(steps.values())) != 1:
            raise ValueError(f"the {self.kind}'s drives need one plant step (loop rates and "
                             f"plant_steps_per_current alike), got {steps}")
        self.plant_step_s = self.members[0].plant_step_s
        self._cycle_s = -1.0
        self._steps = 0

    def _kernel(self, steps: int, trace: np.ndarray) -> None:
        """``steps`` plant steps of every member and the mechanics (one compiled call)."""
        raise NotImplementedError

    def _place_member(self, index: int, position_m: float, velocity_m_s: float) -> None:
        raise NotImplementedError

    @staticmethod
    def _check_effects(name: str, effects: Sequence[Effect]) -> None:
        raise NotImplementedError

    def steps_per_cycle(self, cycle_s: float) -> int:
        return self.members[0].steps_per_cycle(cycle_s)

    @property
    def time_s(self) -> float:
        return self.members[0].time_s

    # -- the hot path --------------------------------------------------------------------------
    def advance(self, cycle_s: float, commands: Sequence[AxisCommand]) -> list[Actuals]:
        """Run every member drive and the mechanics for one bus cycle; actuals in member order."""
        if cycle_s != self._cycle_s:
            self._steps = self.steps_per_cycle(cycle_s)
            self._cycle_s = cycle_s
        self._load(commands)
        self._kernel(self._steps, self._no_trace)
        return [m._actuals(cycle_s) for m in self.members]

    def advance_traced(self, cycle_s: float,
                       commands: Sequence[AxisCommand]) -> tuple[list[Actuals], np.ndarray]:
        """:meth:`advance`, also returning the mechanics of every plant step (the kernel's
        trace columns: ``drives.plant.machine.MT_*``, ``drives.plant.arm.AT_*``)."""
        n = self.steps_per_cycle(cycle_s)
        trace = np.zeros((n, self._no_trace.shape[1]))
        self._load(commands)
        self._kernel(n, trace)
        return [m._actuals(cycle_s) for m in self.members], trace

    def _load(self, commands: Sequence[AxisCommand]) -> None:
        if len(commands) != len(self.members):
            raise ValueError(f"{type(self).__name__}.advance needs {len(self.members)} commands "
                             f"({', '.join(self.member_names)}), got {len(commands)}")
        for m, c in zip(self.members, commands, strict=True):
            m._load_command(c)


class GantrySim(CoupledDrives):
    """X1, X2 and Y drives on the gantry mechanics of :mod:`drives.plant.machine`."""

    kind = "gantry"

    def __init__(self, x1: ServoAxisConfig, x2: ServoAxisConfig, y: ServoAxisConfig, gantry: GantryParams,
                 *, positions_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.gantry = gantry
        self.member_configs: tuple[ServoAxisConfig, ServoAxisConfig, ServoAxisConfig] = (x1, x2, y)
        self.member_names = MEMBER_NAMES
        for name, cfg in zip(MEMBER_NAMES, self.member_configs, strict=True):
            _check_member_effects(name, cfg.effects)
        self._init_members(self.member_configs)
        self._xm = np.zeros(MK.N_MSTATE)
        self._pm = self._gantry_flat()
        self._no_trace = np.zeros((0, MK.N_MTRACE))
        self.reset(positions_m)
        # Compile (or load) the coupled kernel now, not in the first control cycle (see
        # ServoAxisSim._warm_up): scratch copies, state untouched.
        MK.advance_gantry(1, self._x.copy(), self._rng.copy(), self._pp.copy(), self._pd.copy(),
                          self._cmd.copy(), self._out.copy(), self._xm.copy(), self._pm.copy(),
                          self._no_trace)

    @staticmethod
    def _check_effects(name: str, effects: Sequence[Effect]) -> None:
        _check_member_effects(name, effects)

    def _gantry_flat(self) -> np.ndarray:
        g = self.gantry
        x1, x2, y = self.member_configs
        pm = np.zeros(MK.N_GANTRY)
        pm[MK.G_L] = g.beam_length_m
        pm[MK.G_M1] = g.m1_kg + x1.motor.reflected_mass_kg
        pm[MK.G_M2] = g.m2_kg + x2.motor.reflected_mass_kg
        pm[MK.G_MB] = g.beam_mass_kg
        pm[MK.G_JB] = g.beam_inertia_kg_m2
        pm[MK.G_MS] = g.slider_mass_kg
        pm[MK.G_MRY] = y.motor.reflected_mass_kg
        pm[MK.G_K] = g.yaw_stiffness_n_m_rad
        pm[MK.G_C] = g.yaw_damping_n_m_s_rad
        pm[MK.G_Y0] = g.slider_centre_m
        return pm

    @property
    def params_flat(self) -> np.ndarray:
        """The gantry parameter vector (``drives.plant.machine.G_*``), for its closed forms."""
        return self._pm.copy()

    def yaw_mode_hz(self, slider_position_m: float | None = None, *,
                    carriages_held: bool = False) -> float:
        """Undamped yaw-mode frequency at a slider position (default: where it is now), Hz
        (:func:`drives.plant.machine.yaw_mode_hz`)."""
        y = float(self._xm[MK.M_Y]) if slider_position_m is None else slider_position_m
        return MK.yaw_mode_hz(self._pm, y, carriages_held=carriages_held)

    # -- state ---------------------------------------------------------------------------------
    def reset(self, positions_m: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
              yaw_rad: float | None = None) -> None:
        """All axes at rest at (x1, x2, y), drives disabled, time 0; the yaw spring relaxed
        unless ``yaw_rad`` is given."""
        self._xm[:] = 0.0
        for m, q in zip(self.members, positions_m, strict=True):
            m.reset(float(q))
        if yaw_rad is not None:
            self._xm[MK.M_TH] = yaw_rad

    def _place_member(self, index: int, position_m: float, velocity_m_s: float) -> None:
        xm = self._xm
        q_slot, v_slot = ((MK.M_X1, MK.M_V1), (MK.M_X2, MK.M_V2), (MK.M_Y, MK.M_VY))[index]
        xm[q_slot] = position_m
        xm[v_slot] = velocity_m_s
        if index != MK.MEMBER_Y:
            xm[MK.M_TH] = (xm[MK.M_X1] - xm[MK.M_X2]) / self.gantry.beam_length_m
            xm[MK.M_W] = (xm[MK.M_V1] - xm[MK.M_V2]) / self.gantry.beam_length_m

    def truth(self) -> GantryTruth:
        xm = self._xm
        x1, x2, th = float(xm[MK.M_X1]), float(xm[MK.M_X2]), float(xm[MK.M_TH])
        y = float(xm[MK.M_Y])
        d = y - self.gantry.slider_centre_m
        xc = 0.5 * (x1 + x2)
        skew = x1 - x2
        return GantryTruth(
            self.time_s, x1, float(xm[MK.M_V1]), x2, float(xm[MK.M_V2]), xc, th,
            float(xm[MK.M_W]), y, float(xm[MK.M_VY]), d, xc - d * th, skew,
            th - skew / self.gantry.beam_length_m, float(xm[MK.M_TAU]),
            tuple(float(self._x[i * K.N_STATE + K.X_I]) for i in range(MK.N_MEMBERS)),  # type: ignore[arg-type]
        )

    def _kernel(self, steps: int, trace: np.ndarray) -> None:
        MK.advance_gantry(steps, self._x, self._rng, self._pp, self._pd, self._cmd, self._out,
                          self._xm, self._pm, trace)


# ----------------------------------------------------------------------------------------------
# The SCARA: a planar arm of elastic joints on a compliant column (drives.plant.arm)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmLink:
    """One link of a planar arm, turned by its member drive's joint (machine file:
    ``[axes.X.plant.effects] arm_link``).

    Attributes:
        length_m: from its joint to the next joint (or the tool point), m.
        mass_kg: the link with what it carries (the next joint's motor; the last link the
            end-effector and its load), kg.
        centre_of_mass_m: distance of its centre of mass from its joint, along the link, m.
        inertia_kg_m2: about its centre of mass, kg m^2.
    """

    length_m: float
    mass_kg: float
    centre_of_mass_m: float
    inertia_kg_m2: float

    def __post_init__(self) -> None:
        for name in ("length_m", "mass_kg", "centre_of_mass_m", "inertia_kg_m2"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"ArmLink.{name} must not be negative, got {getattr(self, name)}")
        if self.mass_kg == 0.0 and self.inertia_kg_m2 == 0.0:
            raise ValueError("ArmLink needs mass_kg or inertia_kg_m2 (a link without inertia "
                             "leaves its joint's load side undefined)")


@dataclass(frozen=True)
class GearError:
    """A transmission error periodic in the motor angle (``gear_error``): the load sits at the
    motor-derived position less ``amplitude_m sin(2 pi cycles_per_motor_turn * turns + phase_rad)``
    (amplitude in the axis's position unit: the link angle in rad on a joint)."""

    amplitude_m: float
    cycles_per_motor_turn: float = 2.0
    phase_rad: float = 0.0


@dataclass(frozen=True)
class ColumnParams:
    """The column the arm stands on (``column``), swaying in the plane under the arm's reaction.

    Attributes:
        frequency_hz: its sway with every joint held (the arm riding along), Hz.
        mass_kg: the column top's own moving mass (the first joint's housing), kg.
        damping_ratio: of that mode, 1.
    """

    frequency_hz: float
    mass_kg: float
    damping_ratio: float = 0.02

    def __post_init__(self) -> None:
        if not (self.frequency_hz > 0.0 and self.mass_kg > 0.0):
            raise ValueError("ColumnParams.frequency_hz and mass_kg must be positive")
        if self.damping_ratio < 0.0:
            raise ValueError("ColumnParams.damping_ratio must not be negative")


@dataclass(frozen=True)
class ArmParams:
    """The arm of an :class:`ArmSim`: one link per member (chain order), each joint's gear
    error (None: none) and the column (None: a rigid base)."""

    links: tuple[ArmLink, ...]
    gear_errors: tuple[GearError | None, ...] = ()
    column: ColumnParams | None = None

    def __post_init__(self) -> None:
        if not 1 <= len(self.links) <= ARM.MAX_LINKS:
            raise ValueError(f"ArmParams.links: 1 to {ARM.MAX_LINKS} links, got {len(self.links)}")
        if self.gear_errors and len(self.gear_errors) != len(self.links):
            raise ValueError("ArmParams.gear_errors: one entry (or None) per link")

    @property
    def mass_kg(self) -> float:
        return sum(link.mass_kg for link in self.links)


@dataclass(frozen=True, slots=True)
class ArmTruth:
    """The arm's physical state (not visible to the drives): joint (link-side) and motor
    angles in the drives' unit (rad), the column's sway and the tool point, m."""

    time_s: float
    joints_rad: tuple[float, ...]
    joint_rates_rad_s: tuple[float, ...]
    motors_rad: tuple[float, ...]
    column_m: tuple[float, float]
    tcp_m: tuple[float, float]
    gear_torques_n_m: tuple[float, ...]


class ArmSim(CoupledDrives):
    """Member drives on the arm mechanics of :mod:`drives.plant.arm` (one drive per joint).

    Each member's two-mass transmission is its own axis's ``resonance`` effect, as on a single
    drive (motor side ``(1 - r) M``, stiffness ``(2 pi f)^2 mu`` and damping ``2 zeta omega mu``
    of the file's moving mass ``M`` and load share ``r``), so the joint is the drive's plant with
    its load replaced by the arm: ``M_00 = Ia + 2 Ib cos(theta_1)`` for the first joint of a
    two-link arm. The axis's friction and smooth load forces act on the motor side.
    """

    kind = "arm"

    def __init__(self, configs: Sequence[ServoAxisConfig], arm: ArmParams, *,
                 names: Sequence[str] | None = None,
                 positions_m: Sequence[float] | None = None) -> None:
        n = len(configs)
        if n != len(arm.links):
            raise ValueError(f"ArmSim: {n} drives for {len(arm.links)} links")
        self.arm = arm
        self.member_configs = tuple(configs)
        self.member_names = tuple(names) if names is not None else tuple(f"J{i + 1}" for i in range(n))
        for name, cfg in zip(self.member_names, configs, strict=True):
            self._check_effects(name, cfg.effects)
        self.n = n
        self._xa = np.zeros(ARM.N_ASTATE)
        self._pa = self._arm_flat()
        self._init_members(configs)
        self._no_trace = np.zeros((0, ARM.N_ATRACE))
        self.reset(tuple(positions_m) if positions_m is not None else (0.0,) * n)
        # compile (or load) the coupled kernel now, not in the first control cycle
        ARM.advance_arm(1, n, self._x.copy(), self._rng.copy(), self._pp.copy(), self._pd.copy(),
                        self._cmd.copy(), self._out.copy(), self._xa.copy(), self._pa.copy(),
                        self._no_trace)

    @staticmethod
    def _check_effects(name: str, effects: Sequence[Effect]) -> None:
        if not any(isinstance(e, Resonance) for e in effects):
            raise ValueError(f"arm member {name}: needs its transmission's compliance (the "
                             "resonance effect)")
        for e in effects:
            if isinstance(e, (Backlash, LuGreFriction, Linkage)):
                raise ValueError(f"arm member {name}: effect {e.name!r} is not available on an "
                                 "arm joint")

    def _arm_flat(self) -> np.ndarray:
        pa = np.zeros(ARM.N_ARM)
        pa[ARM.A_N] = self.n
        col = self.arm.column
        if col is not None:
            w = 2.0 * math.pi * col.frequency_hz
            carried = col.mass_kg + self.arm.mass_kg
            pa[ARM.A_MC] = col.mass_kg
            pa[ARM.A_KC] = w * w * carried
            pa[ARM.A_CC] = 2.0 * col.damping_ratio * w * carried
        for i, (cfg, link) in enumerate(zip(self.member_configs, self.arm.links, strict=True)):
            o = ARM.A_LINKS + ARM.LINK_STRIDE * i
            res = next(e for e in cfg.effects if isinstance(e, Resonance))
            m = cfg.moving_mass_kg
            r = min(max(res.load_mass_fraction, 0.02), 0.98)  # as the single drive's plant
            jm, jl = m * (1.0 - r), m * r
            mu = jm * jl / m
            w = 2.0 * math.pi * res.frequency_hz
            pa[o + ARM.L_LEN] = link.length_m
            pa[o + ARM.L_MASS] = link.mass_kg
            pa[o + ARM.L_COM] = link.centre_of_mass_m
            pa[o + ARM.L_INERTIA] = link.inertia_kg_m2
            pa[o + ARM.L_JM] = jm
            pa[o + ARM.L_K] = w * w * mu
            pa[o + ARM.L_C] = 2.0 * res.damping_ratio * w * mu
            ge = self.arm.gear_errors[i] if self.arm.gear_errors else None
            if ge is not None:
                if not isinstance(cfg.motor, RotaryMotor):
                    raise ValueError(f"arm member {self.member_names[i]}: a gear error is periodic "
                                     "in the motor's turns: it needs a rotary motor")
                pa[o + ARM.L_GE_AMP] = ge.amplitude_m
                pa[o + ARM.L_GE_KAPPA] = ge.cycles_per_motor_turn * cfg.motor.rad_per_m
                pa[o + ARM.L_GE_PHASE] = ge.phase_rad
        return pa

    @property
    def params_flat(self) -> np.ndarray:
        """The arm parameter vector (``drives.plant.arm.A_*``), for its closed forms."""
        return self._pa.copy()

    def linear_modes_hz(self, joints_rad: Sequence[float] | None = None, *,
                        clamped_motors: tuple[int, ...] = ()) -> np.ndarray:
        """:func:`drives.plant.arm.linear_modes_hz` at ``joints_rad`` (default: where it is)."""
        q = np.asarray(self.truth().joints_rad if joints_rad is None else joints_rad, float)
        return ARM.linear_modes_hz(self._pa, q, clamped_motors=clamped_motors)

    # -- state ---------------------------------------------------------------------------------
    def reset(self, positions_m: Sequence[float]) -> None:
        """Every joint at rest at its position (motor angle), the gears and the column relaxed,
        drives disabled, time 0."""
        self._xa[:] = 0.0
        for m, q in zip(self.members, positions_m, strict=True):
            m.reset(float(q))

    def _place_member(self, index: int, position_m: float, velocity_m_s: float) -> None:
        # the link sits where the gear puts it: the motor angle less the transmission error
        o = ARM.A_LINKS + ARM.LINK_STRIDE * index
        amp, kappa = self._pa[o + ARM.L_GE_AMP], self._pa[o + ARM.L_GE_KAPPA]
        arg = kappa * position_m + self._pa[o + ARM.L_GE_PHASE]
        self._xa[ARM.S_Q + index] = position_m - amp * math.sin(arg)
        self._xa[ARM.S_V + index] = velocity_m_s * (1.0 - amp * kappa * math.cos(arg))
        x = self._x[index * K.N_STATE:(index + 1) * K.N_STATE]
        x[K.X_QL] = self._xa[ARM.S_Q + index]
        x[K.X_VL] = self._xa[ARM.S_V + index]

    def truth(self) -> ArmTruth:
        n = self.n
        xa = self._xa
        q = xa[ARM.S_Q:ARM.S_Q + ARM.MAX_DOF]
        column = (float(q[n]), float(q[n + 1])) if self.arm.column is not None else (0.0, 0.0)
        return ArmTruth(
            self.time_s, tuple(float(v) for v in q[:n]),
            tuple(float(v) for v in xa[ARM.S_V:ARM.S_V + n]),
            tuple(float(self._x[i * K.N_STATE + K.X_QM]) for i in range(n)), column,
            ARM.tcp(self._pa, q[:n + 2] if self.arm.column is not None else q[:n]),
            tuple(float(v) for v in xa[ARM.S_TAU:ARM.S_TAU + n]))

    def _kernel(self, steps: int, trace: np.ndarray) -> None:
        ARM.advance_arm(steps, self.n, self._x, self._rng, self._pp, self._pd, self._cmd,
                        self._out, self._xa, self._pa, trace)


class UpAxisSim(ServoAxisSim):
    """The ultra-precision axis's Z drive on the mechanics around it (:mod:`drives.plant.up_axis`):
    the drive's loops, motor and sensors as any drive's, its load the Z slide on the ringing base
    with the X slide on its magnetic guide.

    The drive's kernel runs each plant step as usual (the current loop, the electrics, the
    encoder sampled at the step's start); the force it applied over the step then moves the
    coupled mechanics exactly (inputs held over a step), and the Z slide's position and speed
    against the base are written back as the drive's motor state, so the next step's encoder
    reads the coupled truth. The guide's generalised-force set-points are ``guide_qz_n`` /
    ``guide_qa_n_m`` (held until changed), or, with a :class:`UpAxisGuideSim` attached
    (:meth:`attach_guide`), the force that drive applies: the mechanics then step once both
    drives have run the step (whichever of the two runs its cycle first).
    """

    def __init__(self, config: ServoAxisConfig, params: UpAxisParams, *,
                 position_m: float = 0.0) -> None:
        super().__init__(config, position_m=position_m)
        self.up_axis = UpAxisMechanics(params, self.plant_step_s)
        self.up_axis.reset(position_m)
        self.guide_qz_n = 0.0
        self.guide_qa_n_m = 0.0
        self.guide: UpAxisGuideSim | None = None
        self._z_forces: list[float] = []
        #: per plant step while not None: (time s, y m, y' m/s, base m, qz m, qa rad)
        self.trace: list[tuple[float, float, float, float, float, float]] | None = None

    def attach_guide(self, guide: UpAxisGuideSim) -> None:
        self.guide = guide
        guide.z = self

    def reset(self, position_m: float = 0.0, velocity_m_s: float = 0.0) -> None:
        super().reset(position_m, velocity_m_s)
        mech = getattr(self, "up_axis", None)
        if mech is not None:
            mech.reset(position_m)

    def advance_loaded(self, cycle_s: float) -> float:
        # one plant step at a time: the mechanics take each step's force (a cycle is one step
        # when the current loop runs at the bus rate; a late SYNC's catch-up may be several);
        # the record is the last step's
        steps = self.steps_per_cycle(cycle_s)
        h = self.plant_step_s
        run_step = super().advance_loaded
        forces = self._z_forces
        x = self._x
        for _ in range(steps):
            run_step(h)
            forces.append(float(x[K.X_F_DRIVE]))
            self._step_mechanics()
        return h

    def _step_mechanics(self) -> None:
        """Step the mechanics for every plant step both drives have run (Z alone: each)."""
        mech = self.up_axis
        guide = self.guide
        while self._z_forces and (guide is None or guide.forces):
            f = self._z_forces.pop(0)
            qz_force = guide.forces.pop(0) if guide is not None else self.guide_qz_n
            mech.step(f, qz_force, self.guide_qa_n_m)
            x, m = self._x, mech.x
            x[K.X_QM] = x[K.X_QL] = m[0]
            x[K.X_VM] = x[K.X_VL] = m[4]
            if guide is not None:
                gx = guide._x
                gx[K.X_QM] = gx[K.X_QL] = m[2]
                gx[K.X_VM] = gx[K.X_VL] = m[6]
            if self.trace is not None:
                self.trace.append((self.time_s, float(m[0]), float(m[4]), float(m[1]),
                                   float(m[2]), float(m[3])))


class UpAxisGuideSim(ServoAxisSim):
    """The magnetic guide's qz channel as a drive of its own: its current loop turns the
    master's torque set-point (the guide's feed-forward ``Q_z``) into the force the X slide's
    guide adds along qz; its encoder reads qz (the guide's gap sensors). The guide's own
    stabilising controller is part of the mechanics (:mod:`drives.plant.up_axis`). Attach it to
    the Z drive's :class:`UpAxisSim` (:meth:`UpAxisSim.attach_guide`)."""

    def __init__(self, config: ServoAxisConfig, *, position_m: float = 0.0) -> None:
        super().__init__(config, position_m=position_m)
        self.z: UpAxisSim | None = None
        self.forces: list[float] = []

    def advance_loaded(self, cycle_s: float) -> float:
        z = self.z
        if z is None:
            raise ValueError("UpAxisGuideSim: attach it to the Z drive's UpAxisSim first")
        steps = self.steps_per_cycle(cycle_s)
        h = self.plant_step_s
        run_step = super().advance_loaded
        for _ in range(steps):
            run_step(h)
            self.forces.append(float(self._x[K.X_F_DRIVE]))
            z._step_mechanics()
        return h


__all__ = ["MEMBER_NAMES", "ArmLink", "ArmParams", "ArmSim", "ArmTruth", "ColumnParams",
           "CoupledDrives", "GantryMember", "GantryParams", "GantrySim", "GantryTruth", "GearError",
           "UpAxisGuideSim", "UpAxisSim"]
