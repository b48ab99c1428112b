"""The servonet command vocabulary: what a remote client may ask the machine to do.

A command is a small JSON object::

    {"id": "42", "cmd": "move", "targets": {"X1": 0.1, "Y": 0.05}, "v_max": 0.2, "a_max": 1.0}

``parse_command`` turns the bytes into one of the command dataclasses below, checking it
against the machine's own description (:class:`MachineView`): axis names, software
limits, velocity and acceleration limits. Anything wrong is a :class:`CommandError` whose
message names the field, the axis or the value, so a client can show it to an operator as
is. A command that fails here never reaches :meth:`MachineView.execute`; what only the
running machine can decide ("not homed", "in fault") is refused by ``execute`` itself with
the same exception type.

No MQTT here: the transport (``servonetd.mqtt``) only moves the bytes and the replies.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar, Protocol, runtime_checkable

CommandId = str | int | None


class CommandError(Exception):
    """A command was refused; the message says exactly why.

    ``command_id`` is the client's ``id`` when it could be read (``None`` for malformed
    JSON), so the reply can still be matched to the request.
    """

    def __init__(self, message: str, command_id: CommandId = None) -> None:
        super().__init__(message)
        self.command_id = command_id


class MachineState(StrEnum):
    """The machine as a whole, as a remote client sees it (the ``state`` topic)."""

    DISABLED = "disabled"  # power stages off (CiA 402 switch on disabled / ready to switch on)
    OPERATIONAL = "operational"  # all axes in operation enabled, standing or following set-points
    HOMING = "homing"
    MOVING = "moving"
    STOPPING = "stopping"  # quick stop or halt ramp in progress
    FAULT = "fault"  # at least one drive in fault or fault reaction active


@dataclass(frozen=True)
class AxisLimits:
    """What the machine allows one axis to do, in SI units."""

    min_position_m: float
    max_position_m: float
    max_velocity_m_s: float
    max_acceleration_m_s2: float

    def __post_init__(self) -> None:
        if not self.min_position_m <= self.max_position_m:
            raise ValueError(
                f"min_position_m {self.min_position_m} is above max_position_m {self.max_position_m}"
            )
        if not self.max_velocity_m_s > 0 or not self.max_acceleration_m_s2 > 0:
            raise ValueError("max_velocity_m_s and max_acceleration_m_s2 must be > 0")


@dataclass(frozen=True)
class Enable:
    """Bring every drive to CiA 402 operation enabled."""

    name: ClassVar[str] = "enable"
    id: CommandId = None


@dataclass(frozen=True)
class Disable:
    """Take every drive out of operation enabled (disable operation / shutdown)."""

    name: ClassVar[str] = "disable"
    id: CommandId = None


@dataclass(frozen=True)
class Home:
    """Run the homing method on the named axes (every axis when ``axes`` is empty)."""

    name: ClassVar[str] = "home"
    id: CommandId = None
    axes: tuple[str, ...] = ()


@dataclass(frozen=True)
class Move:
    """A synchronised point-to-point move to absolute targets.

    ``v_max_m_s`` / ``a_max_m_s2`` lower the machine's own limits for this move; ``None``
    means "the axis limits".
    """

    name: ClassVar[str] = "move"
    id: CommandId = None
    targets_m: Mapping[str, float] = field(default_factory=dict)
    v_max_m_s: float | None = None
    a_max_m_s2: float | None = None


@dataclass(frozen=True)
class Stop:
    """Stop every axis on its deceleration ramp (CiA 402 halt), staying enabled."""

    name: ClassVar[str] = "stop"
    id: CommandId = None


@dataclass(frozen=True)
class Reset:
    """Fault reset (Controlword bit 7 rising edge) on every drive in fault."""

    name: ClassVar[str] = "reset"
    id: CommandId = None


Command = Enable | Disable | Home | Move | Stop | Reset

COMMANDS: dict[str, type[Command]] = {c.name: c for c in (Enable, Disable, Home, Move, Stop, Reset)}

# Fields each command accepts besides "id" and "cmd"; anything else is most likely a typo
# ("vmax", "target") that would otherwise be silently ignored.
_FIELDS: dict[str, tuple[str, ...]] = {
    "enable": (),
    "disable": (),
    "home": ("axes",),
    "move": ("targets", "v_max", "a_max"),
    "stop": (),
    "reset": (),
}


@runtime_checkable
class MachineView(Protocol):
    """What the command layer needs to know about the machine; the daemon implements it.

    ``axes`` maps each axis name to its limits, in the machine's own axis order.
    ``execute`` is awaited on the caller's asyncio loop. It returns once the machine has
    accepted the command (a move is started, not finished), so that a ``stop`` can follow
    at once; it raises :class:`CommandError` when the running machine refuses it
    (e.g. ``"machine not homed: send home first"``, ``"machine in fault: reset first"``).
    """

    @property
    def axes(self) -> Mapping[str, AxisLimits]: ...

    @property
    def homed(self) -> bool: ...

    @property
    def state(self) -> MachineState: ...

    async def execute(self, command: Command) -> None: ...


def _reject_constant(name: str) -> float:
    # json.loads accepts NaN and Infinity by default; a target of NaN must not reach a drive.
    raise ValueError(f"{name} is not a number JSON allows")


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    return "object"


def _number(value: Any, what: str, command_id: CommandId) -> float:
    # bool is an int in Python but "true" is not a distance.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CommandError(f"{what} must be a number, got {_json_type(value)}", command_id)
    number = float(value)
    if not math.isfinite(number):
        raise CommandError(f"{what} must be finite, got {value}", command_id)
    return number


def _axis_names(axes: Mapping[str, AxisLimits]) -> str:
    return ", ".join(axes)


def _check_axis(axis: Any, machine: MachineView, command_id: CommandId) -> str:
    if not isinstance(axis, str):
        raise CommandError(f"axis names are strings, got {_json_type(axis)}", command_id)
    if axis not in machine.axes:
        raise CommandError(
            f'unknown axis "{axis}" (machine has {_axis_names(machine.axes)})', command_id
        )
    return axis


def _decode(payload: bytes) -> Any:
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CommandError(f"payload is not UTF-8 text (invalid byte at position {exc.start})") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise CommandError(f"malformed JSON at position {exc.pos}: {exc.msg}") from None
    except ValueError as exc:
        raise CommandError(f"malformed JSON: {exc}") from None


def command_id_of(payload: bytes) -> CommandId:
    """The ``id`` of a payload, best effort, for a reply to a command that is refused unread."""
    try:
        document = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError):
        return None
    if isinstance(document, dict):
        value = document.get("id")
        if isinstance(value, (str, int)) and not isinstance(value, bool):
            return value
    return None


def parse_command(payload: bytes, machine: MachineView) -> Command:
    """Decode and validate one command against ``machine``; raise :class:`CommandError`."""
    document = _decode(payload)
    if not isinstance(document, dict):
        raise CommandError(f"a command is a JSON object, got {_json_type(document)}")

    command_id = document.get("id")
    if command_id is not None and (
        isinstance(command_id, bool) or not isinstance(command_id, (str, int))
    ):
        raise CommandError(f"id must be a string or an integer, got {_json_type(command_id)}")

    expected = ", ".join(COMMANDS)
    if "cmd" not in document:
        raise CommandError(f"missing field cmd (expected one of {expected})", command_id)
    name = document["cmd"]
    if not isinstance(name, str):
        raise CommandError(f"cmd must be a string, got {_json_type(name)}", command_id)
    if name not in COMMANDS:
        raise CommandError(f'unknown command "{name}" (expected one of {expected})', command_id)

    allowed = _FIELDS[name]
    for key in document:
        if key not in ("id", "cmd") and key not in allowed:
            accepts = ", ".join(("id", "cmd", *allowed))
            raise CommandError(f'unknown field "{key}" for {name} (accepts {accepts})', command_id)

    if name == "move":
        return _parse_move(document, machine, command_id)
    if name == "home":
        return Home(id=command_id, axes=_parse_axis_list(document.get("axes"), machine, command_id))
    return COMMANDS[name](id=command_id)


def _parse_axis_list(value: Any, machine: MachineView, command_id: CommandId) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list):
        raise CommandError(f"axes must be an array of axis names, got {_json_type(value)}", command_id)
    axes = tuple(_check_axis(axis, machine, command_id) for axis in value)
    if len(set(axes)) != len(axes):
        raise CommandError("axes names an axis twice", command_id)
    return axes


def _parse_limit(
    value: Any, key: str, unit: str, axis_limit: Sequence[tuple[str, float]], command_id: CommandId
) -> float | None:
    if value is None:
        return None
    limit = _number(value, key, command_id)
    if not limit > 0:
        raise CommandError(f"{key} must be > 0, got {value} {unit}", command_id)
    for axis, axis_max in axis_limit:
        if limit > axis_max:
            raise CommandError(
                f"{key}={value} {unit} exceeds the limit {axis_max} {unit} of axis {axis}",
                command_id,
            )
    return limit


def _parse_move(document: dict[str, Any], machine: MachineView, command_id: CommandId) -> Move:
    if "targets" not in document:
        raise CommandError("missing field targets (an object of axis name to position in m)", command_id)
    raw = document["targets"]
    if not isinstance(raw, dict):
        raise CommandError(f"targets must be an object of axis name to position in m, got {_json_type(raw)}", command_id)
    if not raw:
        raise CommandError("targets is empty: name at least one axis", command_id)

    targets: dict[str, float] = {}
    for axis, value in raw.items():
        _check_axis(axis, machine, command_id)
        position = _number(value, f"target {axis}", command_id)
        limits = machine.axes[axis]
        if position > limits.max_position_m:
            raise CommandError(
                f"target {axis}={value} m is beyond the software limit {limits.max_position_m} m",
                command_id,
            )
        if position < limits.min_position_m:
            raise CommandError(
                f"target {axis}={value} m is beyond the software limit {limits.min_position_m} m",
                command_id,
            )
        targets[axis] = position

    moved = [(axis, machine.axes[axis]) for axis in targets]
    v_max = _parse_limit(
        document.get("v_max"), "v_max", "m/s",
        [(axis, lim.max_velocity_m_s) for axis, lim in moved], command_id,
    )
    a_max = _parse_limit(
        document.get("a_max"), "a_max", "m/s^2",
        [(axis, lim.max_acceleration_m_s2) for axis, lim in moved], command_id,
    )
    return Move(id=command_id, targets_m=targets, v_max_m_s=v_max, a_max_m_s2=a_max)
