"""The CiA 402 words a master writes decode to the commands they name (CiA 402-2, table
"Command coding"), and the drive's state machine answers them with the table's transitions."""

from __future__ import annotations

import pytest

from drives.cia402.state_machine import DeviceStateMachine
from fieldbus.cia402.modes import HOMING_OPERATION_START, ModesOfOperation
from fieldbus.cia402.pds import COMMAND_WORDS, Command, Controlword, PdsState, command_word


@pytest.mark.parametrize("command", list(COMMAND_WORDS))
def test_each_command_word_decodes_to_its_command(command: Command) -> None:
    assert Controlword(command_word(command)).command(previous=0) is command


def test_the_words_are_the_tables_bit_patterns() -> None:
    """Bits 7 3 2 1 0: shutdown 0 x110, switch on 0 0111, enable operation 0 1111,
    disable voltage 0 xx0x, quick stop 0 x01x, fault reset 0->1 xxxx (x written as 0)."""
    assert {c.name: command_word(c) for c in COMMAND_WORDS} == {
        "SHUTDOWN": 0x06, "SWITCH_ON": 0x07, "ENABLE_OPERATION": 0x0F, "DISABLE_VOLTAGE": 0x00,
        "QUICK_STOP": 0x02, "FAULT_RESET": 0x80}
    # homing start: operation enabled with bit 4 (CiA 402-2, 12.x)
    assert command_word(Command.ENABLE_OPERATION, HOMING_OPERATION_START) == 0x1F
    assert Controlword(0x1F).command() is Command.ENABLE_OPERATION
    assert int(ModesOfOperation.CYCLIC_SYNC_POSITION) == 8 and int(ModesOfOperation.HOMING) == 6


def test_the_masters_enable_sequence_walks_the_drive_to_operation_enabled_and_back() -> None:
    """Shutdown, switch on, enable operation: transitions 2, 3, 4; quick stop: 11."""
    sm = DeviceStateMachine()
    for command, state in ((Command.SHUTDOWN, PdsState.READY_TO_SWITCH_ON),
                           (Command.SWITCH_ON, PdsState.SWITCHED_ON),
                           (Command.ENABLE_OPERATION, PdsState.OPERATION_ENABLED),
                           (Command.QUICK_STOP, PdsState.QUICK_STOP_ACTIVE)):
        assert sm.apply(command_word(command)) is state
    assert sm.transitions[-4:] == [2, 3, 4, 11]
