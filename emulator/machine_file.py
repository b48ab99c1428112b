"""A machine file read for an emulated machine: the master's schema, then the hardware in it.

``master.config`` reads the whole file, but keeps the hardware tables (``[axes.X.loops]``,
``[axes.X.motor]``, ``[axes.X.plant]``) as data: the master never touches a drive's plant, and
does not import the drive. Here, on the emulator's side, those tables are checked against the
drive's own vocabulary (its :class:`drives.axis_sim.LoopConfig`, its motor models and the
effect library ``drives.plant.effects.EFFECTS``), with errors that name the key
(``axes.X1.plant.effects.cogging.amplitude_n: ...``) as the master's do, and the drive objects
are built from them (:func:`drive_loops`, :func:`drive_motor`, :func:`plant_effects`).

Where the file leaves the feed-forward's model out (``[axes.X.feedforward]`` without
``mass_kg`` or ``effects``), the emulated machine gives the master the plant's values: the
moving mass (load and motor) and the plant's load forces in the master's model terms
(:mod:`master.load_model`), i.e. the perfectly identified case. A master facing a real machine
has no plant to ask, so only the emulator can do this.

:func:`load_machine` is what the CLI, the demo and the daemon call; :func:`emulated` does the
same to a configuration parsed already (the benches call it, so a test's ``parse_config``
works as it is), and leaves a configuration it has completed unchanged.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from drives.axis_sim import LoopConfig
from drives.machine_sim import ArmLink, ArmParams, ColumnParams, GearError
from drives.plant.effects import EFFECTS, Effect, effect_from_dict
from drives.plant.motor import LinearMotor, Motor, RotaryMotor
from drives.plant.up_axis import MachineBase, MagneticGuide, UpAxisParams
from master.config import (
    FEEDFORWARD_EFFECTS,
    AxisConfig,
    ConfigError,
    MachineConfig,
    default_config_path,
    load_config,
    parse_config,
)
from master.load_model import load_force_model

#: Parameters with a physical sign: must not be negative / must be positive.
_NONNEGATIVE = {"fc_n", "fv_n_s_m", "dfs_n", "gap_m", "counts_per_m", "delay_samples", "umax_v",
                "sigma0_n_m", "sigma1_n_s_m", "width_s", "period_s", "count", "damping_ratio",
                "half_amplitude_speed_m_s"}
_POSITIVE = {"period_m", "vs_m_s", "frequency_hz", "contact_frequency_hz", "delta", "arm_m",
             "pivot_distance_m"}
#: The loop keys a machine file may set: the drive's loop rates, bandwidths and gains.
LOOP_KEYS = ("current_rate_hz", "velocity_rate_hz", "position_rate_hz", "current_bandwidth_hz",
             "velocity_bandwidth_hz", "velocity_integral_ratio", "velocity_filter_hz",
             "position_bandwidth_hz", "current_kp_v_a", "current_ki_v_as", "velocity_kp_n_s_m",
             "velocity_ki_n_m", "position_kp_1_s")
_MOTORS: dict[str, type[RotaryMotor] | type[LinearMotor]] = {"rotary": RotaryMotor,
                                                              "linear": LinearMotor}
#: Entries of ``[axes.X.plant.effects]`` that are not the drive's own load effects but parts of
#: a mechanism spanning several drives (:class:`drives.machine_sim.ArmSim`): the axes with an
#: ``arm_link`` form a planar arm in the file's order; ``column`` (on the arm's first axis) is
#: the compliant column it stands on, ``gear_error`` a joint's transmission error.
ARM_EFFECTS: dict[str, type[ArmLink] | type[ColumnParams] | type[GearError]] = {
    "arm_link": ArmLink, "column": ColumnParams, "gear_error": GearError}
#: Entries of ``[axes.X.plant.effects]`` that describe the ultra-precision axis's mechanics
#: around its drive (:mod:`drives.plant.up_axis`): the base on its isolation and the X slide on
#: its magnetic guide; read by :func:`machine_up_axis`, not the drive's plant.
UP_AXIS_EFFECTS: dict[str, type[MachineBase] | type[MagneticGuide]] = {
    "machine_base": MachineBase, "magnetic_guide": MagneticGuide}


def load_machine(path: str | Path) -> MachineConfig:
    """Read a machine file and check it whole: the master's schema, then the hardware."""
    return emulated(load_config(path))


def parse_machine(data: dict[str, Any], source: str = "") -> MachineConfig:
    """:func:`load_machine` of a parsed TOML mapping."""
    return emulated(parse_config(data, source))


def default_machine() -> MachineConfig:
    """The shipped gantry (``master/machines/default_gantry.toml``), checked whole."""
    return load_machine(default_config_path())


def emulated(config: MachineConfig) -> MachineConfig:
    """``config`` with its hardware checked against the drive and the feed-forward's model
    completed from the plant where the file left it out; ``ConfigError`` names a bad key."""
    axes = []
    for axis in config.axes:
        drive_loops(axis, config.cycle_s, config.source)  # checked; the assembly builds them again
        motor = drive_motor(axis, config.source)
        effects = plant_effects(axis, config.source)
        ff = axis.feedforward
        if ff.mass_kg is None or ff.effects is None:
            mass = axis.plant.mass_kg + motor.reflected_mass_kg if ff.mass_kg is None else ff.mass_kg
            model = ff.effects
            if model is None:
                # the plant's load forces, every parameter as the plant has it (its defaults too)
                model = tuple(load_force_model(e.name, e.params()) for e in effects
                              if e.name in FEEDFORWARD_EFFECTS)
            ff = dataclasses.replace(ff, mass_kg=mass, effects=model)
            axis = dataclasses.replace(axis, feedforward=ff)
        axes.append(axis)
    machine_arm(config)  # checked; the assembly builds it again
    machine_up_axis(config)  # checked; the reproduction builds it again
    return dataclasses.replace(config, axes=tuple(axes))


def moving_mass_kg(axis: AxisConfig, source: str = "") -> float:
    """What the axis's mechanics move: the load mass and the motor's reflected inertia (or
    forcer), kg."""
    return axis.plant.mass_kg + drive_motor(axis, source).reflected_mass_kg


# ----------------------------------------------------------------------------------------------
# The hardware tables, checked against the drive and built into its objects
# ----------------------------------------------------------------------------------------------
def _fmt(value: float) -> str:
    return f"{value:g}"


def _unknown(key: str, name: str, known: list[str], source: str, what: str = "unknown key") -> ConfigError:
    hint = difflib.get_close_matches(name, sorted(known), n=1, cutoff=0.6)
    did = f" (did you mean {hint[0]}?)" if hint else ""
    return ConfigError(f"{key}.{name}", f"{what}{did}", source)


def drive_loops(axis: AxisConfig, cycle_s: float, source: str = "") -> LoopConfig:
    """``[axes.X.loops]`` as the drive's :class:`LoopConfig` (keys left out at its defaults)."""
    key = f"axes.{axis.name}.loops"
    for name in axis.loops:
        if name not in LOOP_KEYS:
            raise _unknown(key, name, list(LOOP_KEYS), source)
    for name, value in axis.loops.items():
        if not value > 0.0 and name != "velocity_filter_hz":
            raise ConfigError(f"{key}.{name}", f"{_fmt(value)} must be positive", source)
        if value < 0.0:
            raise ConfigError(f"{key}.{name}", f"{_fmt(value)} is below the minimum 0", source)
    kw: dict[str, Any] = dict(axis.loops)
    loops = LoopConfig(**kw)
    # the drive runs each loop on a whole number of periods of the loop inside it
    for outer, inner in (("velocity", "current"), ("position", "velocity")):
        ro = getattr(loops, f"{outer}_rate_hz")
        ri = getattr(loops, f"{inner}_rate_hz")
        ratio = ri / ro
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"{key}.{outer}_rate_hz", f"{_fmt(ro)} Hz does not divide "
                              f"{inner}_rate_hz = {_fmt(ri)} Hz", source)
    # a cascade works when each inner loop is clearly faster than the one around it
    for outer, inner in (("position", "velocity"), ("velocity", "current")):
        bo = getattr(loops, f"{outer}_bandwidth_hz")
        bi = getattr(loops, f"{inner}_bandwidth_hz")
        if not bo < bi:
            raise ConfigError(f"{key}.{outer}_bandwidth_hz", f"{_fmt(bo)} Hz must be below "
                              f"{inner}_bandwidth_hz = {_fmt(bi)} Hz (the inner loop must be "
                              "faster)", source)
    for loop in ("position", "velocity", "current"):
        bw = getattr(loops, f"{loop}_bandwidth_hz")
        rate = getattr(loops, f"{loop}_rate_hz")
        if not bw < rate / 2.0:
            raise ConfigError(f"{key}.{loop}_bandwidth_hz", f"{_fmt(bw)} Hz is not below half "
                              f"the loop rate {loop}_rate_hz = {_fmt(rate)} Hz", source)
    # the position loop takes each set-point: it runs at least once per bus cycle
    if not loops.position_rate_hz * cycle_s >= 1.0 - 1e-9:
        raise ConfigError(f"{key}.position_rate_hz", f"{_fmt(loops.position_rate_hz)} Hz is "
                          "slower than the bus cycle (cycle_s)", source)
    return loops


def drive_motor(axis: AxisConfig, source: str = "") -> Motor:
    """``[axes.X.motor]`` as the drive's motor model; a rotary motor's lead and gear are the
    scaling's (0x6092 feed, 0x6091 gear)."""
    key = f"axes.{axis.name}.motor"
    cls = _MOTORS[axis.motor.kind]
    fields = [f.name for f in dataclasses.fields(cls) if f.name not in ("lead_m", "gear_ratio")]
    for name in axis.motor.params:
        if name not in fields:
            raise _unknown(key, name, [*fields, "kind"], source)
    kw = dict(axis.motor.params)
    if cls is RotaryMotor:
        sc = axis.scaling
        kw["lead_m"] = sc.feed_um * 1e-6 / sc.feed_shaft_revolutions
        kw["gear_ratio"] = sc.gear_motor_revolutions / sc.gear_shaft_revolutions
    try:
        return cls(**kw)
    except ValueError as exc:  # the motor's own check names the field: map it to its key
        text = str(exc)
        field_name = next((n for n in kw if f".{n} " in text), "")
        raise ConfigError(f"{key}.{field_name}" if field_name else key, text, source) from None


def plant_effects(axis: AxisConfig, source: str = "") -> tuple[Effect, ...]:
    """``[axes.X.plant.effects]`` as the effect library's objects (``drives/plant/effects.py``)."""
    key = f"axes.{axis.name}.plant.effects"
    out: list[Effect] = []
    counts: dict[str, int] = {}
    for e in axis.plant.effects:
        counts[e.name] = counts.get(e.name, 0) + 1
    for e in axis.plant.effects:
        if e.name in ARM_EFFECTS or e.name in UP_AXIS_EFFECTS:
            continue  # the machine's mechanism, not the drive's plant: machine_arm, machine_up_axis
        if e.name not in EFFECTS:
            hint = difflib.get_close_matches(e.name, sorted([*EFFECTS, *ARM_EFFECTS,
                                                             *UP_AXIS_EFFECTS]), n=1)
            did = f" (did you mean {hint[0]}?)" if hint else ""
            raise ConfigError(f"{key}.{e.name}", f"unknown effect{did}; effects are named as in "
                              "drives/plant/effects.py", source)
        if e.index is not None:
            if e.name != "cogging":
                raise ConfigError(f"{key}.{e.name}", "only cogging may list several harmonics",
                                  source)
            if counts[e.name] > 1:
                raise ConfigError(f"{key}.{e.name}", "the drive plant models one cogging harmonic "
                                  "(one slot in the compiled plant); list harmonics in the "
                                  "feed-forward model", source)
        item = f"{key}.{e.name}" if e.index is None else f"{key}.{e.name}[{e.index}]"
        known = [f.name for f in dataclasses.fields(EFFECTS[e.name])]
        for name in e.params:
            if name not in known:
                raise _unknown(item, name, known, source)
        effect = effect_from_dict(e.name, dict(e.params))
        params = effect.params()
        for name, value in params.items():
            if name in _NONNEGATIVE and value < 0.0:
                raise ConfigError(f"{item}.{name}", f"{_fmt(value)} must not be negative", source)
            if name in _POSITIVE and not value > 0.0:
                raise ConfigError(f"{item}.{name}", f"{_fmt(value)} must be positive", source)
            if name == "load_mass_fraction" and not 0.0 < value < 1.0:
                raise ConfigError(f"{item}.{name}", f"{_fmt(value)} is outside the open "
                                  "interval 0..1", source)
        if e.name == "linkage" and not params["pivot_distance_m"] > params["arm_m"]:
            raise ConfigError(f"{item}.pivot_distance_m", "must exceed arm_m (the arm turns "
                              "inside the trunnion's reach)", source)
        out.append(effect)
    names = {e.name for e in out}
    if "linkage" in names and not names & {"resonance", "backlash"}:
        raise ConfigError(f"{key}.linkage", "needs the transmission's compliance: add resonance "
                          "(or backlash) to the effects", source)
    return tuple(out)


def _mechanism_tables(axis: AxisConfig, vocabulary: Mapping[str, type], source: str,
                      check: Callable[[str, str, str, float], None] | None = None) -> dict[str, Any]:
    """The entries of ``[axes.X.plant.effects]`` that name ``vocabulary``'s tables (a machine's
    mechanism around its drives, not the drive's plant), each built from its parameters: one
    table per name, every key known, every field without a default given, ``check(item, table,
    key, value)`` on each value; ``ConfigError`` names the key."""
    key = f"axes.{axis.name}.plant.effects"
    parts: dict[str, Any] = {}
    for e in axis.plant.effects:
        if e.name not in vocabulary:
            continue
        item = f"{key}.{e.name}"
        if e.index is not None or e.name in parts:
            raise ConfigError(item, "one table per axis", source)
        cls = vocabulary[e.name]
        fields = dataclasses.fields(cls)
        known = [f.name for f in fields]
        for name in e.params:
            if name not in known:
                raise _unknown(item, name, known, source)
        for f in fields:
            if f.default is dataclasses.MISSING and f.name not in e.params:
                raise ConfigError(f"{item}.{f.name}", "missing (required)", source)
        if check is not None:
            for name, value in e.params.items():
                check(item, e.name, name, value)
        try:
            parts[e.name] = cls(**{k: float(v) for k, v in e.params.items()})
        except ValueError as exc:
            name = str(exc).split(" ")[0].split(".")[-1]
            raise ConfigError(f"{item}.{name}" if name in known else item, str(exc), source) from None
    return parts


def machine_arm(config: MachineConfig) -> tuple[tuple[str, ...], ArmParams] | None:
    """The planar arm of a machine file: the axes with an ``arm_link`` (in the file's order,
    the first standing on the column) and their :class:`ArmParams`; None without any.
    ``ConfigError`` names a bad key."""
    source = config.source
    names: list[str] = []
    links: list[ArmLink] = []
    gears: list[GearError | None] = []
    column: ColumnParams | None = None

    def check(item: str, table: str, name: str, value: float) -> None:
        if name in ("phase_rad", "amplitude_m"):
            return
        if name in ("frequency_hz", "mass_kg") and table == "column" and not value > 0.0:
            raise ConfigError(f"{item}.{name}", f"{_fmt(value)} must be positive", source)
        if name == "cycles_per_motor_turn" and not value > 0.0:
            raise ConfigError(f"{item}.{name}", f"{_fmt(value)} must be positive", source)
        if value < 0.0:
            raise ConfigError(f"{item}.{name}", f"{_fmt(value)} must not be negative", source)

    for axis in config.axes:
        key = f"axes.{axis.name}.plant.effects"
        parts = _mechanism_tables(axis, ARM_EFFECTS, source, check)
        if "arm_link" not in parts:
            for name in ("column", "gear_error"):
                if name in parts:
                    raise ConfigError(f"{key}.{name}", "only on an arm joint (an axis with "
                                      "arm_link)", source)
            continue
        if axis.motor.kind != "rotary":
            raise ConfigError(f"{key}.arm_link", "an arm joint needs a rotary motor", source)
        if axis.plant.effect("resonance") is None:
            raise ConfigError(f"{key}.arm_link", "needs the joint's compliance: add resonance "
                              "(the gear's two-mass mode) to the effects", source)
        for bad in ("backlash", "lugre_friction", "linkage"):
            if axis.plant.effect(bad) is not None:
                raise ConfigError(f"{key}.{bad}", "not available on an arm joint", source)
        if "column" in parts:
            if names:
                raise ConfigError(f"{key}.column", f"the column carries the arm's first joint "
                                  f"(axes.{names[0]}), not a later one", source)
            column = parts["column"]
        names.append(axis.name)
        links.append(parts["arm_link"])
        gears.append(parts.get("gear_error"))
    if not names:
        return None
    if len(names) > 4:
        raise ConfigError(f"axes.{names[4]}.plant.effects.arm_link", "an arm has at most 4 "
                          "links", source)
    return tuple(names), ArmParams(tuple(links), tuple(gears), column)


def machine_up_axis(config: MachineConfig) -> tuple[str, UpAxisParams] | None:
    """The ultra-precision axis's mechanics: the axis with a ``machine_base`` and a
    ``magnetic_guide`` and its :class:`UpAxisParams` (the Z slide's mass: the axis's moving mass
    less the guided slide's); None without. ``ConfigError`` names a bad key."""
    source = config.source
    found: tuple[str, UpAxisParams] | None = None
    for axis in config.axes:
        key = f"axes.{axis.name}.plant.effects"
        parts = _mechanism_tables(axis, UP_AXIS_EFFECTS, source)
        if not parts:
            continue
        for name in UP_AXIS_EFFECTS:
            if name not in parts:
                other = next(iter(parts))
                raise ConfigError(f"{key}.{name}", f"missing: {other} needs it (the up-axis "
                                  "mechanics are the base and the guided slide together)", source)
        if found is not None:
            raise ConfigError(f"{key}.machine_base", f"one up-axis mechanics per machine "
                              f"(axes.{found[0]} has it already)", source)
        guide: MagneticGuide = parts["magnetic_guide"]
        z_mass = moving_mass_kg(axis, source) - guide.slide_mass_kg
        if not z_mass > 0.0:
            raise ConfigError(f"{key}.magnetic_guide.slide_mass_kg", f"{_fmt(guide.slide_mass_kg)} "
                              f"kg is not less than the axis's moving mass", source)
        viscous = axis.plant.effect("viscous_friction")
        fv = float(viscous.params.get("fv_n_s_m", 0.0)) if viscous is not None else 0.0
        found = (axis.name, UpAxisParams(z_mass, parts["machine_base"], guide, fv))
    return found
