"""The command vocabulary: every refusal names what was wrong; a valid command parses to its dataclass."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field

import pytest
from hypothesis import given
from hypothesis import strategies as st

from master.commands import (
    COMMANDS,
    AxisLimits,
    Command,
    CommandError,
    Disable,
    Enable,
    Home,
    MachineState,
    MachineView,
    Move,
    Reset,
    Stop,
    command_id_of,
    parse_command,
)


@dataclass
class GantryDescription:
    """A fixed description of a three-axis gantry; records what would be executed."""

    axes: Mapping[str, AxisLimits] = field(default_factory=lambda: {
        "X1": AxisLimits(-0.5, 0.5, 0.5, 2.0),
        "X2": AxisLimits(-0.5, 0.5, 0.5, 2.0),
        "Y": AxisLimits(0.0, 0.3, 0.8, 4.0),
    })
    homed: bool = True
    state: MachineState = MachineState.OPERATIONAL
    executed: list[Command] = field(default_factory=list)

    async def execute(self, command: Command) -> None:
        self.executed.append(command)


MACHINE = GantryDescription()


def parse(document: object) -> Command:
    return parse_command(json.dumps(document).encode(), MACHINE)


def refusal(payload: bytes | object) -> CommandError:
    raw = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    with pytest.raises(CommandError) as info:
        parse_command(raw, MACHINE)
    return info.value


def test_gantry_description_is_a_machine_view() -> None:
    assert isinstance(MACHINE, MachineView)


def test_move_parses_targets_and_limits_in_si_units() -> None:
    command = parse({"id": "42", "cmd": "move", "targets": {"X1": 0.1, "Y": 0.05},
                     "v_max": 0.2, "a_max": 1.0})
    assert command == Move(id="42", targets_m={"X1": 0.1, "Y": 0.05}, v_max_m_s=0.2, a_max_m_s2=1.0)


def test_move_without_limits_uses_the_axis_limits() -> None:
    command = parse({"id": 7, "cmd": "move", "targets": {"X2": -0.5}})
    assert isinstance(command, Move)
    assert command.id == 7 and command.v_max_m_s is None and command.a_max_m_s2 is None


@pytest.mark.parametrize(("name", "expected"), [
    ("enable", Enable(id="a")), ("disable", Disable(id="a")), ("stop", Stop(id="a")),
    ("reset", Reset(id="a")), ("home", Home(id="a")),
])
def test_commands_without_arguments(name: str, expected: Command) -> None:
    assert parse({"id": "a", "cmd": name}) == expected


def test_home_may_name_axes() -> None:
    assert parse({"cmd": "home", "axes": ["Y", "X1"]}) == Home(axes=("Y", "X1"))


def test_the_vocabulary_is_the_six_commands() -> None:
    assert list(COMMANDS) == ["enable", "disable", "home", "move", "stop", "reset"]


def test_malformed_json_names_the_position() -> None:
    error = refusal(b'{"cmd": "move", "targets": {"X1": 0.1,}}')
    assert str(error).startswith("malformed JSON at position 38:")
    assert error.command_id is None


def test_non_utf8_payload_names_the_byte() -> None:
    assert str(refusal(b'{"cmd": "\xff"}')) == "payload is not UTF-8 text (invalid byte at position 9)"


def test_nan_is_not_a_json_number() -> None:
    assert "NaN" in str(refusal(b'{"cmd": "move", "targets": {"X1": NaN}}'))


def test_a_command_is_an_object() -> None:
    assert str(refusal([1, 2])) == "a command is a JSON object, got array"


def test_unknown_command_lists_the_vocabulary() -> None:
    error = refusal({"id": "9", "cmd": "jump"})
    assert str(error) == 'unknown command "jump" (expected one of enable, disable, home, move, stop, reset)'
    assert error.command_id == "9"


def test_missing_cmd() -> None:
    assert str(refusal({"id": "1"})).startswith("missing field cmd (expected one of enable,")


def test_unknown_axis_lists_the_machine_axes() -> None:
    error = refusal({"id": "3", "cmd": "move", "targets": {"Z": 0.1}})
    assert str(error) == 'unknown axis "Z" (machine has X1, X2, Y)'
    assert error.command_id == "3"


def test_target_beyond_the_upper_software_limit() -> None:
    error = refusal({"cmd": "move", "targets": {"X1": 0.9}})
    assert str(error) == "target X1=0.9 m is beyond the software limit 0.5 m"


def test_target_beyond_the_lower_software_limit() -> None:
    error = refusal({"cmd": "move", "targets": {"Y": -0.01}})
    assert str(error) == "target Y=-0.01 m is beyond the software limit 0.0 m"


@pytest.mark.parametrize(("document", "message"), [
    ({"cmd": "move", "targets": {"X1": 0.1}, "v_max": 0}, "v_max must be > 0, got 0 m/s"),
    ({"cmd": "move", "targets": {"X1": 0.1}, "v_max": -1.5}, "v_max must be > 0, got -1.5 m/s"),
    ({"cmd": "move", "targets": {"X1": 0.1}, "a_max": 0.0}, "a_max must be > 0, got 0.0 m/s^2"),
    ({"cmd": "move", "targets": {"X1": 0.1}, "v_max": "fast"}, "v_max must be a number, got string"),
    ({"cmd": "move", "targets": {"X1": 0.1, "Y": 0.1}, "v_max": 0.6},
     "v_max=0.6 m/s exceeds the limit 0.5 m/s of axis X1"),
    ({"cmd": "move", "targets": {"Y": 0.1}, "a_max": 5},
     "a_max=5 m/s^2 exceeds the limit 4.0 m/s^2 of axis Y"),
    ({"cmd": "move"}, "missing field targets (an object of axis name to position in m)"),
    ({"cmd": "move", "targets": {}}, "targets is empty: name at least one axis"),
    ({"cmd": "move", "targets": [0.1]},
     "targets must be an object of axis name to position in m, got array"),
    ({"cmd": "move", "targets": {"X1": True}}, "target X1 must be a number, got boolean"),
    ({"cmd": "move", "targets": {"X1": 0.1}, "vmax": 0.1},
     'unknown field "vmax" for move (accepts id, cmd, targets, v_max, a_max)'),
    ({"cmd": "stop", "targets": {"X1": 0.1}}, 'unknown field "targets" for stop (accepts id, cmd)'),
    ({"cmd": "home", "axes": "X1"}, "axes must be an array of axis names, got string"),
    ({"cmd": "home", "axes": ["X1", "W"]}, 'unknown axis "W" (machine has X1, X2, Y)'),
    ({"cmd": "home", "axes": ["Y", "Y"]}, "axes names an axis twice"),
    ({"cmd": 3}, "cmd must be a string, got number"),
    ({"id": [1], "cmd": "stop"}, "id must be a string or an integer, got array"),
])
def test_each_refusal_says_what_was_wrong(document: dict[str, object], message: str) -> None:
    assert str(refusal(document)) == message


def test_command_id_is_read_best_effort() -> None:
    assert command_id_of(b'{"id": "x", "cmd": "jump"}') == "x"
    assert command_id_of(b'{"id": 5}') == 5
    assert command_id_of(b"{not json") is None
    assert command_id_of(b'{"id": true}') is None


@given(st.dictionaries(st.sampled_from(["X1", "X2", "Y", "Z"]),
                       st.floats(allow_nan=False, allow_infinity=False, width=32), min_size=1))
def test_a_parsed_move_is_always_inside_the_software_limits(targets: dict[str, float]) -> None:
    """Whatever is asked, a Move that parses never leaves an axis's software travel."""
    try:
        command = parse({"cmd": "move", "targets": targets})
    except CommandError:
        return
    assert isinstance(command, Move)
    for axis, position in command.targets_m.items():
        limits = MACHINE.axes[axis]
        assert limits.min_position_m <= position <= limits.max_position_m
