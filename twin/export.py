"""The twin's model as a machine file: ``servonet twin fit ... --export FILE.toml``.

The file written is the ``--config`` file as it is, comments included, with the axis's
``[axes.X.plant]`` table (and its ``[axes.X.plant.effects]``) replaced by the fitted model, so
that ``servonet demo --config FILE.toml`` runs the twin in the emulator. The plant table is
the emulator's (:mod:`emulator.machine_file`): ``mass_kg`` is the load's, without the motor
(the drive adds the rotor's reflected inertia), and each effect is an inline table named as in
``drives/plant/effects.py`` with the units in its keys.

The controller stays the recorded one. The emulated drive designs its velocity PI from the
plant's moving mass (``velocity_kp_n_s_m = M * 2 pi * velocity_bandwidth_hz``), so a fitted
mass other than the file's would change the drive's gains; where it would, the recorded
drive's gains are written into ``[axes.X.loops]`` explicitly (the drive's own keys), and the
exported machine runs the plant the twin found under the controller that was measured.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import replace
from pathlib import Path

from drives.axis_sim import LoopGains
from master.config import AxisConfig, ConfigError, MachineConfig
from twin.drive_replay import DRIVE_SIDE_EFFECTS
from twin.fit import Model

_HEADER = re.compile(r"^\s*\[\[?\s*([^\[\]]+?)\s*\]\]?\s*(#.*)?$")
#: the velocity-loop gains the drive designs from the moving mass (drives.axis_sim.LoopConfig)
_MASS_GAINS = ("velocity_kp_n_s_m", "velocity_ki_n_m")


def _key(header: str) -> str:
    return ".".join(part.strip().strip('"').strip("'") for part in header.split("."))


def _number(v: float) -> str:
    # repr keeps every digit and is a TOML float (inf and nan included)
    return repr(float(v))


def plant_lines(axis: AxisConfig, model: Model, motor_mass_kg: float, note: str) -> list[str]:
    """``[axes.X.plant]`` and ``[axes.X.plant.effects]`` of ``model`` (the moving mass less the
    motor's), as lines of TOML."""
    load_kg = model.mass_kg - motor_mass_kg
    key = f"axes.{axis.name}.plant"
    if not load_kg > 0.0:
        raise ConfigError(f"{key}.mass_kg", f"the fitted moving mass {model.mass_kg:.4g} kg is not "
                          f"above the motor's reflected {motor_mass_kg:.4g} kg: no load left")
    lines = [f"[{key}]"]
    lines += [f"# {line}" for line in note.splitlines()]
    lines.append(f"# moving mass {model.mass_kg:.6g} kg less the motor's reflected "
                 f"{motor_mass_kg:.6g} kg")
    lines.append(f"mass_kg = {_number(load_kg)}")
    if axis.plant.load_encoder_counts_per_m:
        lines.append(f"load_encoder_counts_per_m = {_number(axis.plant.load_encoder_counts_per_m)}")
    lines.append(f"[{key}.effects]")
    for name, eff in model.effects.items():
        if name in DRIVE_SIDE_EFFECTS:
            continue  # the drive's own (its delays, bus voltage, encoder), not the plant's
        params = ", ".join(f"{k} = {_number(v)}" for k, v in eff.params().items())
        lines.append(f"{name} = {{ {params} }}")
    return [*lines, ""]


def machine_text(source_text: str, axis: AxisConfig, model: Model, motor_mass_kg: float,
                 recorded_gains: LoopGains | None, designed_gains: LoopGains | None,
                 note: str = "") -> str:
    """``source_text`` (a machine file) with the axis's plant replaced by ``model``; the
    recorded drive's velocity gains pinned in its loops where the new mass would change them
    (``designed_gains``: what the drive would design for the exported plant)."""
    plant = f"axes.{axis.name}.plant"
    loops = f"axes.{axis.name}.loops"
    out: list[str] = []
    skipping = False
    placed = False
    loops_at: int | None = None
    for line in source_text.splitlines():
        m = _HEADER.match(line)
        if m:
            k = _key(m.group(1))
            in_plant = k == plant or k.startswith(plant + ".")
            if in_plant and not placed:
                out += plant_lines(axis, model, motor_mass_kg, note)
                placed = True
            skipping = in_plant
            if k == loops:
                loops_at = len(out) + 1
        if not skipping:
            out.append(line)
    if not placed:
        out += ["", *plant_lines(axis, model, motor_mass_kg, note)]
    pins: list[str] = []
    if recorded_gains is not None and designed_gains is not None:
        for name in _MASS_GAINS:
            rec, new = getattr(recorded_gains, name), getattr(designed_gains, name)
            if name not in axis.loops and abs(rec - new) > 1e-9 * abs(rec):
                pins.append(f"{name} = {_number(rec)}  # the recorded drive's gain (the "
                            f"exported mass would design {new:.6g})")
    if pins:
        if loops_at is not None:
            out[loops_at:loops_at] = pins
        else:
            out += ["", f"[{loops}]", *pins]
    return "\n".join(out) + "\n"


def export_machine(config: MachineConfig, axis: AxisConfig, model: Model, motor_mass_kg: float,
                   recorded_gains: LoopGains, path: str | Path, note: str = "") -> MachineConfig:
    """Write the machine file of :func:`machine_text` to ``path`` and read it back whole (the
    emulator's checks); the machine it describes."""
    from emulator.build import drive_axis_config
    from emulator.machine_file import parse_machine

    if not config.source:
        raise ConfigError("--config", "the machine was not read from a file: nothing to export into")
    source_text = Path(config.source).read_text()
    # the gains the emulated drive would design for the exported plant, from the axis as
    # exported (its loops as the file gives them)
    exported = replace(axis, plant=replace(axis.plant, mass_kg=model.mass_kg - motor_mass_kg))
    designed = drive_axis_config(exported, config.cycle_s).gains()
    text = machine_text(source_text, axis, model, motor_mass_kg, recorded_gains, designed, note)
    machine = parse_machine(tomllib.loads(text), str(path))
    Path(path).write_text(text)
    return machine
