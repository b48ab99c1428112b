"""The emulated hardware of a machine configuration: its drive nodes, built from the TOML.

The master never touches a drive's plant; this module is the other side of the
bus, the "machine on the bench". It turns each ``[axes.*]`` entry into a
:class:`drives.node.DriveNode` whose motor, plant effects, encoder, switches,
index pulse and loops are those of the file, so the master and the emulated
drives agree on scaling by construction.
"""

from __future__ import annotations

import math

from drives.axis_sim import ServoAxisConfig
from drives.cia402.objects import AxisDefaults
from drives.machine_sim import ArmSim, GantryMember, GantryParams, GantrySim
from drives.node import DriveConfig, DriveNode, MachineLink
from drives.plant.sensors import SensorConfig
from emulator.machine_file import drive_loops, drive_motor, machine_arm, plant_effects
from master.config import AxisConfig, MachineConfig

#: Where a switch the configuration does not place is put: far beyond any travel.
_FAR_M = 1.0e3


def sensors_for(axis: AxisConfig, *, seed: int = 0) -> SensorConfig:
    h = axis.homing
    neg = h.negative_limit_m if h.negative_limit_m is not None else -_FAR_M
    pos = h.positive_limit_m if h.positive_limit_m is not None else _FAR_M
    window = h.home_switch_window_m()
    lo, hi = window if window is not None else (2 * _FAR_M, 3 * _FAR_M)  # never active
    lo, hi = max(lo, -2 * _FAR_M), min(hi, 3 * _FAR_M)
    return SensorConfig(
        counts_per_motor_rev=float(axis.scaling.factors().counts_per_motor_rev),
        linear_scale_counts_per_m=axis.counts_per_m,
        load_encoder_counts_per_m=axis.plant.load_encoder_counts_per_m,
        seed=seed,
        index_offset_m=h.index_offset_m,
        index_period_m=axis.index_period_m if h.index_pulse else 0.0,
        negative_limit_m=neg,
        positive_limit_m=pos,
        home_switch_low_m=lo,
        home_switch_high_m=hi,
    )


def drive_axis_config(axis: AxisConfig, cycle_s: float, *, seed: int = 0) -> ServoAxisConfig:
    """The drive's physical axis (motor, load, effects, sensors, loops) of a machine-file axis."""
    return ServoAxisConfig(
        motor=drive_motor(axis),
        load_mass_kg=axis.plant.mass_kg,
        effects=plant_effects(axis),
        sensors=sensors_for(axis, seed=seed),
        loops=drive_loops(axis, cycle_s),
    )


def drive_config(axis: AxisConfig, cycle_s: float, *, start_position_m: float = 0.0,
                 master_heartbeat: tuple[int, int] | None = None, seed: int = 0,
                 setpoint_loss_cycles: int | None = None,
                 reset_times_s: tuple[float, float] = (0.0, 0.0)) -> DriveConfig:
    """A drive node for one configured axis (homing, limits and windows come over SDO at boot);
    ``setpoint_loss_cycles``: :attr:`drives.node.DriveConfig.setpoint_loss_cycles`;
    ``reset_times_s``: its ``reset_node_s`` and ``reset_communication_s``."""
    cpm = axis.counts_per_m
    return DriveConfig(
        axis=drive_axis_config(axis, cycle_s, seed=seed),
        start_position_m=start_position_m,
        cycle_s=cycle_s,
        master_heartbeat=master_heartbeat,
        homing_timeout_s=axis.homing.timeout_s,
        setpoint_loss_cycles=setpoint_loss_cycles,
        reset_node_s=reset_times_s[0],
        reset_communication_s=reset_times_s[1],
        device_name=f"servonet CiA 402 drive {axis.name}",
        axis_defaults={
            "homing_method": axis.homing.method,
            "homing_speed_switch": max(1, round(axis.homing.speed_switch_m_s * cpm)),
            "homing_speed_zero": max(1, round(axis.homing.speed_zero_m_s * cpm)),
            "following_error_window": max(1, round(axis.limits.following_error_window_m * cpm)),
            "max_profile_velocity": round(axis.limits.velocity_m_s * cpm),
            **_ramp_defaults(axis),
        },
    )


#: The drive's ramps: profile velocity 0x6081, acceleration 0x6083, deceleration 0x6084 (the
#: slow-down ramp of a halt, a shutdown or a disable), quick stop 0x6085 (the quick stop and the
#: fault reaction). Its defaults (drives.cia402.objects.AxisDefaults) are counts meant at
#: 1e6 counts/m: 1 m/s, 10 m/s^2, 10 m/s^2, 50 m/s^2.
_RAMPS = ("profile_velocity", "profile_acceleration", "profile_deceleration", "quick_stop_deceleration")
_DEFAULTS_COUNTS_PER_M = 1e6
_U32_MAX = 2**32 - 1


def _ramp_defaults(axis: AxisConfig) -> dict[str, int]:
    """The ramps' objects in the axis's counts: the drive's default speeds and decelerations in
    m/s and m/s^2 whatever its encoder (in counts they were 1000x too slow at the up-axis's
    1 nm), the quick stop's from the file if it sets one; each within its UNSIGNED32 (the
    up-axis's 0x6085 holds at most 4.29 m/s^2)."""
    cpm = axis.counts_per_m
    defaults = AxisDefaults()
    si = {name: getattr(defaults, name) / _DEFAULTS_COUNTS_PER_M for name in _RAMPS}
    if axis.limits.quick_stop_deceleration_m_s2 is not None:
        si["quick_stop_deceleration"] = axis.limits.quick_stop_deceleration_m_s2
    return {name: min(max(1, round(value * cpm)), _U32_MAX) for name, value in si.items()}


def build_drives(config: MachineConfig, *, start_positions_m: dict[str, float] | None = None,
                 master_heartbeat: tuple[int, int] | None = None,
                 coupled: bool = True, setpoint_loss_cycles: int | None = None,
                 reset_times_s: tuple[float, float] = (0.0, 0.0)) -> dict[str, DriveNode]:
    """One drive node per configured axis, by axis name.

    With a ``[gantry]`` (and ``coupled``), the two gantry axes and the slider axis share one
    mechanism (:class:`drives.machine_sim.GantrySim`): the beam couples the carriages and the
    slider's position sets the load split; each drive keeps its own motor, loops and sensors.
    With axes that carry an ``arm_link`` (and ``coupled``), those axes are the joints of one
    planar arm (:class:`drives.machine_sim.ArmSim`): the first joint's load inertia follows the
    elbow, the column sways under the arm, each gear has its transmission error.
    """
    starts = start_positions_m or {}
    configs = {axis.name: drive_config(axis, config.cycle_s, start_position_m=starts.get(axis.name, _default_start(axis)),
                                       master_heartbeat=master_heartbeat, seed=k + 1,
                                       setpoint_loss_cycles=setpoint_loss_cycles,
                                       reset_times_s=reset_times_s)
               for k, axis in enumerate(config.axes)}
    sims: dict[str, GantryMember] = {}
    link: MachineLink | None = None
    g = config.gantry
    if g is not None and coupled:
        names = (g.axes[0], g.axes[1], g.slider_axis)
        x1, x2, y = (configs[n] for n in names)
        gantry = GantrySim(x1.axis, x2.axis, y.axis, GantryParams.from_machine_config(config),
                           positions_m=(x1.start_position_m, x2.start_position_m, y.start_position_m))
        sims = dict(zip(names, gantry.members, strict=True))
        link = MachineLink(gantry)
    links: list[tuple[MachineLink, tuple[str, ...]]] = []
    if link is not None and g is not None:
        links.append((link, (g.axes[0], g.axes[1], g.slider_axis)))
    arm = machine_arm(config) if coupled else None
    if arm is not None:
        arm_names, arm_params = arm
        shared = set(arm_names) & set(sims)
        if shared:
            raise ValueError(f"axes {sorted(shared)}: an axis is in the gantry or in the arm, "
                             "not in both")
        arm_sim = ArmSim([configs[n].axis for n in arm_names], arm_params, names=arm_names,
                         positions_m=[configs[n].start_position_m for n in arm_names])
        sims.update(zip(arm_names, arm_sim.members, strict=True))
        links.append((MachineLink(arm_sim), arm_names))
    member_link = {n: lk for lk, linked in links for n in linked}
    drives: dict[str, DriveNode] = {}
    for axis in config.axes:
        member = sims.get(axis.name)
        drives[axis.name] = DriveNode(axis.node_id, configs[axis.name], sim=member,
                                      machine=member_link.get(axis.name))
    for lk, linked in links:
        lk.members = [drives[n] for n in linked]
    return drives


def _default_start(axis: AxisConfig) -> float:
    lo, hi = axis.limits.position_min_m, axis.limits.position_max_m
    if math.isfinite(lo) and math.isfinite(hi):
        return lo + 0.1 * (hi - lo)
    return 0.0
