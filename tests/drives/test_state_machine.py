"""CiA 402-2 (IEC 61800-7-201) 6.3 "PDS states": the command table, transitions 0..16, statusword coding.

The reference below is written from the standard's tables, independently of
drives/cia402/state_machine.py: commands as (mask, value) over controlword bits
7, 3, 2, 1, 0; transitions as (state, command) -> next state.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drives.cia402.state_machine import (
    AfterStop,
    DeviceStateMachine,
    StopRamp,
    fault_reaction_action,
    halt_action,
    quick_stop_action,
)
from fieldbus.cia402.pds import Command, Controlword, PdsState, state_from_statusword

S = PdsState

# --- the standard's command table (bits 7 3 2 1 0; x = don't care) -------------------
COMMAND_TABLE = {
    "shutdown": "0x110",
    "switch on": "00111",
    "switch on + enable operation": "01111",
    "disable voltage": "0xx0x",
    "quick stop": "0x01x",
    "disable operation": "00111",
    "enable operation": "01111",
}
BIT_ORDER = (7, 3, 2, 1, 0)


def _mask_value(pattern: str) -> tuple[int, int]:
    mask = value = 0
    for ch, bit in zip(pattern, BIT_ORDER, strict=True):
        if ch != "x":
            mask |= 1 << bit
            value |= int(ch) << bit
    return mask, value


def ref_command(cw: int, prev: int) -> str | None:
    """The command a controlword gives, per the table; bit 7 acts on its rising edge."""
    if cw & 0x80:
        return "fault reset" if not prev & 0x80 else None
    for name in ("shutdown", "switch on", "disable voltage", "quick stop", "enable operation"):
        mask, value = _mask_value(COMMAND_TABLE[name])
        if cw & mask == value:
            return name
    raise AssertionError(f"controlword 0x{cw:04X} matches no command")


# (state, command) -> (next state, transition numbers) from the state diagram.
REF = {
    (S.SWITCH_ON_DISABLED, "shutdown"): (S.READY_TO_SWITCH_ON, [2]),
    (S.READY_TO_SWITCH_ON, "switch on"): (S.SWITCHED_ON, [3]),
    (S.READY_TO_SWITCH_ON, "enable operation"): (S.OPERATION_ENABLED, [3, 4]),
    (S.SWITCHED_ON, "enable operation"): (S.OPERATION_ENABLED, [4]),
    (S.OPERATION_ENABLED, "switch on"): (S.SWITCHED_ON, [5]),  # disable operation
    (S.SWITCHED_ON, "shutdown"): (S.READY_TO_SWITCH_ON, [6]),
    (S.READY_TO_SWITCH_ON, "disable voltage"): (S.SWITCH_ON_DISABLED, [7]),
    (S.READY_TO_SWITCH_ON, "quick stop"): (S.SWITCH_ON_DISABLED, [7]),
    (S.OPERATION_ENABLED, "shutdown"): (S.READY_TO_SWITCH_ON, [8]),
    (S.OPERATION_ENABLED, "disable voltage"): (S.SWITCH_ON_DISABLED, [9]),
    (S.SWITCHED_ON, "disable voltage"): (S.SWITCH_ON_DISABLED, [10]),
    (S.SWITCHED_ON, "quick stop"): (S.SWITCH_ON_DISABLED, [10]),
    (S.OPERATION_ENABLED, "quick stop"): (S.QUICK_STOP_ACTIVE, [11]),
    (S.QUICK_STOP_ACTIVE, "disable voltage"): (S.SWITCH_ON_DISABLED, [12]),
    (S.FAULT, "fault reset"): (S.SWITCH_ON_DISABLED, [15]),
}

#: Every edge of the state diagram (13 from all non-fault states).
DIAGRAM_EDGES = {
    (S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED), (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, S.SWITCHED_ON), (S.SWITCHED_ON, S.OPERATION_ENABLED),
    (S.OPERATION_ENABLED, S.SWITCHED_ON), (S.SWITCHED_ON, S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED), (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON),
    (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED), (S.SWITCHED_ON, S.SWITCH_ON_DISABLED),
    (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE), (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED),
    (S.FAULT_REACTION_ACTIVE, S.FAULT), (S.FAULT, S.SWITCH_ON_DISABLED),
    (S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED),
} | {(s, S.FAULT_REACTION_ACTIVE) for s in S if s not in (S.FAULT_REACTION_ACTIVE, S.FAULT)}
#: Two commands run two transitions in one go: 3+4 (switch on + enable operation), 11+12 (code 0).
COMPOSITE_EDGES = {(S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED),
                   (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED)}

#: Statusword state coding, bits 15..0 as the standard prints them.
STATUS_PATTERNS = {
    S.NOT_READY_TO_SWITCH_ON: "xxxx xxxx x0xx 0000",
    S.SWITCH_ON_DISABLED: "xxxx xxxx x1xx 0000",
    S.READY_TO_SWITCH_ON: "xxxx xxxx x01x 0001",
    S.SWITCHED_ON: "xxxx xxxx x01x 0011",
    S.OPERATION_ENABLED: "xxxx xxxx x01x 0111",
    S.QUICK_STOP_ACTIVE: "xxxx xxxx x00x 0111",
    S.FAULT_REACTION_ACTIVE: "xxxx xxxx x0xx 1111",
    S.FAULT: "xxxx xxxx x0xx 1000",
}


def _matches(word: int, pattern: str) -> bool:
    bits = pattern.replace(" ", "")
    for i, ch in enumerate(reversed(bits)):
        if ch != "x" and (word >> i & 1) != int(ch):
            return False
    return True


def machine_in(state: PdsState, *, quick_stop_option: int = 2) -> DeviceStateMachine:
    m = DeviceStateMachine()
    m.quick_stop_option_code = quick_stop_option
    path = {
        S.SWITCH_ON_DISABLED: [],
        S.READY_TO_SWITCH_ON: [0x06],
        S.SWITCHED_ON: [0x06, 0x07],
        S.OPERATION_ENABLED: [0x06, 0x07, 0x0F],
        S.QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02],
    }
    if state in path:
        for cw in path[state]:
            m.apply(cw)
    elif state is S.FAULT_REACTION_ACTIVE:
        m.fault(0x2310)
    elif state is S.FAULT:
        m.fault(0x2310)
        m.fault_reaction_done()
    elif state is S.NOT_READY_TO_SWITCH_ON:
        m = DeviceStateMachine(auto_initialise=False)
    assert m.state is state
    m.transitions.clear()
    return m


# --- the command table -----------------------------------------------------------------------


def test_command_table_decodes_every_controlword_to_exactly_one_command() -> None:
    """CiA 402-2 table "Command coding": with bit 7 = 0 the patterns cover bits 0..3 without overlap."""
    for low in range(16):
        names = {n for n in ("shutdown", "switch on", "disable voltage", "quick stop",
                             "enable operation")
                 if low & _mask_value(COMMAND_TABLE[n])[0] == _mask_value(COMMAND_TABLE[n])[1]}
        assert len(names) == 1, (low, names)


def test_controlword_decoding_matches_the_table_including_dont_care_bits() -> None:
    """Bits 4..6, 8..15 are mode specific / manufacturer and never change the command (6.4.1)."""
    names = {Command.SHUTDOWN: "shutdown", Command.SWITCH_ON: "switch on",
             Command.ENABLE_OPERATION: "enable operation",
             Command.DISABLE_VOLTAGE: "disable voltage", Command.QUICK_STOP: "quick stop",
             Command.FAULT_RESET: "fault reset"}
    for cw in range(0x10000):
        assert names[Controlword(cw).command(0)] == ref_command(cw, 0), hex(cw)


def test_command_aliases_share_the_bit_patterns() -> None:
    assert Command.DISABLE_OPERATION is Command.SWITCH_ON
    assert Command.SWITCH_ON_ENABLE_OPERATION is Command.ENABLE_OPERATION
    assert Controlword(0x0002).quick_stop is True  # bit 2 is active low
    assert Controlword(0x0006).quick_stop is False


# --- the transitions, one test each, with the standard's controlword values --------------------


def test_transition_0_and_1_power_on_enters_switch_on_disabled_automatically() -> None:
    m = DeviceStateMachine()
    assert m.transitions == [0, 1]
    assert m.state is S.SWITCH_ON_DISABLED


def test_transition_1_waits_for_initialisation_when_not_automatic() -> None:
    m = DeviceStateMachine(auto_initialise=False)
    assert m.state is S.NOT_READY_TO_SWITCH_ON
    m.apply(0x06)  # commands are not accepted before initialisation
    assert m.state is S.NOT_READY_TO_SWITCH_ON
    m.initialised()
    assert m.state is S.SWITCH_ON_DISABLED and m.transitions == [0, 1]


@pytest.mark.parametrize("cw", [0x06, 0x0E, 0x0276])
def test_transition_2_shutdown_from_switch_on_disabled(cw: int) -> None:
    m = machine_in(S.SWITCH_ON_DISABLED)
    assert m.apply(cw) is S.READY_TO_SWITCH_ON and m.transitions == [2]


def test_transition_3_switch_on_from_ready_to_switch_on() -> None:
    m = machine_in(S.READY_TO_SWITCH_ON)
    assert m.apply(0x07) is S.SWITCHED_ON and m.transitions == [3]


def test_transition_3_4_switch_on_enable_operation_from_ready_to_switch_on() -> None:
    m = machine_in(S.READY_TO_SWITCH_ON)
    assert m.apply(0x0F) is S.OPERATION_ENABLED and m.transitions == [3, 4]


def test_transition_4_enable_operation_from_switched_on() -> None:
    m = machine_in(S.SWITCHED_ON)
    assert m.apply(0x0F) is S.OPERATION_ENABLED and m.transitions == [4]


def test_transition_5_disable_operation_from_operation_enabled() -> None:
    m = machine_in(S.OPERATION_ENABLED)
    m.disable_operation_option_code = 1
    assert m.apply(0x07) is S.SWITCHED_ON and m.transitions == [5]
    assert m.stop_action is not None and m.stop_action.ramp is StopRamp.SLOW_DOWN  # 0x605C = 1


def test_transition_6_shutdown_from_switched_on() -> None:
    m = machine_in(S.SWITCHED_ON)
    assert m.apply(0x06) is S.READY_TO_SWITCH_ON and m.transitions == [6]


@pytest.mark.parametrize("cw", [0x00, 0x01, 0x04, 0x0D, 0x02, 0x0B])
def test_transition_7_disable_voltage_or_quick_stop_from_ready_to_switch_on(cw: int) -> None:
    m = machine_in(S.READY_TO_SWITCH_ON)
    assert m.apply(cw) is S.SWITCH_ON_DISABLED and m.transitions == [7]


def test_transition_8_shutdown_from_operation_enabled() -> None:
    m = machine_in(S.OPERATION_ENABLED)
    m.shutdown_option_code = 0
    assert m.apply(0x06) is S.READY_TO_SWITCH_ON and m.transitions == [8]
    assert m.stop_action is not None and m.stop_action.ramp is StopRamp.NONE  # 0x605B = 0


@pytest.mark.parametrize("cw", [0x00, 0x0D, 0x08])
def test_transition_9_disable_voltage_from_operation_enabled(cw: int) -> None:
    m = machine_in(S.OPERATION_ENABLED)
    assert m.apply(cw) is S.SWITCH_ON_DISABLED and m.transitions == [9]


@pytest.mark.parametrize("cw", [0x00, 0x0D, 0x02, 0x0B])
def test_transition_10_disable_voltage_or_quick_stop_from_switched_on(cw: int) -> None:
    m = machine_in(S.SWITCHED_ON)
    assert m.apply(cw) is S.SWITCH_ON_DISABLED and m.transitions == [10]


@pytest.mark.parametrize("cw", [0x02, 0x0B, 0x0A])
def test_transition_11_quick_stop_from_operation_enabled(cw: int) -> None:
    m = machine_in(S.OPERATION_ENABLED)
    assert m.apply(cw) is S.QUICK_STOP_ACTIVE and m.transitions == [11]
    assert m.stop_action is not None and m.stop_action.ramp is StopRamp.QUICK_STOP  # 0x605A = 2


@pytest.mark.parametrize("option", [1, 2, 3, 4])
def test_transition_12_quick_stop_completed_with_option_1_to_4(option: int) -> None:
    m = machine_in(S.QUICK_STOP_ACTIVE, quick_stop_option=option)
    assert m.stop_action is not None and m.stop_action.after is AfterStop.DISABLE
    assert m.stop_done() is S.SWITCH_ON_DISABLED and m.transitions == [12]


def test_transition_12_disable_voltage_from_quick_stop_active() -> None:
    m = machine_in(S.QUICK_STOP_ACTIVE, quick_stop_option=6)
    assert m.apply(0x00) is S.SWITCH_ON_DISABLED and m.transitions == [12]


def test_transition_11_12_quick_stop_option_0_disables_at_once() -> None:
    m = machine_in(S.OPERATION_ENABLED, quick_stop_option=0)
    assert m.apply(0x02) is S.SWITCH_ON_DISABLED and m.transitions == [11, 12]


@pytest.mark.parametrize("state", [s for s in S if s not in (S.FAULT_REACTION_ACTIVE, S.FAULT)])
def test_transition_13_fault_from_every_non_fault_state(state: PdsState) -> None:
    m = machine_in(state)
    m.fault(0x3210)
    assert m.state is S.FAULT_REACTION_ACTIVE and m.transitions == [13]
    assert m.error_code == 0x3210


def test_transition_14_fault_reaction_done_enters_fault() -> None:
    m = machine_in(S.OPERATION_ENABLED)
    m.fault_reaction_option_code = 1
    action = m.fault(0x7121)
    assert action is not None and action.ramp is StopRamp.SLOW_DOWN  # 0x605E = 1
    assert m.apply(0x0F) is S.FAULT_REACTION_ACTIVE  # commands are ignored during the reaction
    assert m.fault_reaction_done() is S.FAULT and m.transitions == [13, 14]


def test_transition_15_fault_reset_from_fault() -> None:
    m = machine_in(S.FAULT)
    assert m.apply(0x80) is S.SWITCH_ON_DISABLED and m.transitions == [15]
    assert m.error_code == 0


@pytest.mark.parametrize("option", [5, 6, 7, 8])
def test_transition_16_enable_operation_from_quick_stop_active_with_option_5_to_8(option: int) -> None:
    m = machine_in(S.QUICK_STOP_ACTIVE, quick_stop_option=option)
    assert m.stop_action is not None and m.stop_action.after is AfterStop.STAY
    assert m.stop_done() is S.QUICK_STOP_ACTIVE  # stays after the ramp
    assert m.apply(0x0F) is S.OPERATION_ENABLED and m.transitions == [16]


def test_quick_stop_reaction_is_latched_when_the_stop_begins() -> None:
    """Changing 0x605A during quick stop active does not change the reaction under way."""
    m = machine_in(S.QUICK_STOP_ACTIVE, quick_stop_option=6)
    m.quick_stop_option_code = 2
    assert m.stop_done() is S.QUICK_STOP_ACTIVE
    assert m.apply(0x0F) is S.OPERATION_ENABLED


@pytest.mark.parametrize("option", [1, 2, 3, 4])
def test_no_transition_16_with_quick_stop_option_1_to_4(option: int) -> None:
    m = machine_in(S.QUICK_STOP_ACTIVE, quick_stop_option=option)
    assert m.apply(0x0F) is S.QUICK_STOP_ACTIVE and m.transitions == []


# --- fault reset edge ---------------------------------------------------------------------


def test_fault_reset_acts_only_on_the_rising_edge_of_bit_7() -> None:
    """6.4.1: "fault reset 0 -> 1"; holding bit 7 at 1 is no command at all."""
    m = machine_in(S.FAULT)
    m._last_controlword = 0x80  # the master already held bit 7 when the fault came
    assert m.apply(0x80) is S.FAULT
    assert m.apply(0x86) is S.FAULT  # bit 7 still 1: no command (not even shutdown)
    assert m.apply(0x00) is S.FAULT
    assert m.apply(0x80) is S.SWITCH_ON_DISABLED
    assert m.apply(0x86) is S.SWITCH_ON_DISABLED  # bit 7 held: shutdown not executed
    assert m.apply(0x06) is S.READY_TO_SWITCH_ON


def test_fault_reset_edge_outside_fault_changes_no_state() -> None:
    m = machine_in(S.OPERATION_ENABLED)
    m.warning = True
    assert m.apply(0x8F) is S.OPERATION_ENABLED
    assert m.warning is False


# --- statusword -----------------------------------------------------------------------------


def test_every_statusword_reads_as_the_table_says() -> None:
    """CiA 402-2 table "State coding", read by the master for all 65 536 statusword values: the
    one state whose pattern the word matches (bits 0-3, 5 and 6 count), or none."""
    for word in range(0x10000):
        matching = [state for state, pattern in STATUS_PATTERNS.items() if _matches(word, pattern)]
        assert len(matching) <= 1, (f"{word:016b}", matching)
        assert state_from_statusword(word) is (matching[0] if matching else None), f"{word:016b}"


@pytest.mark.parametrize("state", list(S))
def test_statusword_state_bits_per_state(state: PdsState) -> None:
    """CiA 402-2 table "State coding"; bit 9 remote and bit 4 voltage enabled are set."""
    m = machine_in(state)
    word = m.statusword()
    assert _matches(word, STATUS_PATTERNS[state]), f"{state}: {word:016b}"
    assert state_from_statusword(word) is state
    assert word & (1 << 9)
    assert word & (1 << 4)
    for other, pattern in STATUS_PATTERNS.items():
        if other is not state:
            assert not _matches(word, pattern), (state, other)


def test_statusword_bit_5_is_active_low_quick_stop() -> None:
    assert machine_in(S.OPERATION_ENABLED).statusword() & (1 << 5)
    assert not machine_in(S.QUICK_STOP_ACTIVE).statusword() & (1 << 5)


def test_statusword_passes_mode_and_manufacturer_bits() -> None:
    m = machine_in(S.OPERATION_ENABLED)
    word = m.statusword(target_reached=True, internal_limit=True, bit12=True, bit13=True,
                        manufacturer=0xFFFF)
    assert word & 0xFF00 == 0xFF00  # 8, 9, 10, 11, 12, 13, 14, 15
    m.dc_link_present = False
    assert not m.statusword() & (1 << 4)


# --- option codes -----------------------------------------------------------------------------


def test_option_code_reactions() -> None:
    """0x605A codes 0..8, 0x605D halt, 0x605E fault reaction as decided stop actions."""
    assert quick_stop_action(0).ramp is StopRamp.NONE
    expected = [StopRamp.SLOW_DOWN, StopRamp.QUICK_STOP, StopRamp.CURRENT_LIMIT,
                StopRamp.VOLTAGE_LIMIT]
    for code in range(1, 5):
        assert quick_stop_action(code).ramp is expected[code - 1]
        assert quick_stop_action(code).after is AfterStop.DISABLE
        assert quick_stop_action(code + 4).ramp is expected[code - 1]
        assert quick_stop_action(code + 4).after is AfterStop.STAY
        assert halt_action(code).ramp is expected[code - 1]
        assert halt_action(code).after is AfterStop.STAY
        assert fault_reaction_action(code).ramp is expected[code - 1]
    assert fault_reaction_action(0).ramp is StopRamp.NONE


# --- property: nothing the standard forbids ----------------------------------------------------

_COMMAND_WORDS = st.tuples(st.just("cw"), st.sampled_from(
    [0x00, 0x02, 0x06, 0x07, 0x0F, 0x80, 0x86, 0x8F, 0x0B, 0x0D, 0x0E, 0x1F, 0x10F]))
#: The master's enable sequence (shutdown, switch on, enable operation), so that random walks
#: reach the deep states; every word in it is still checked one by one.
_ENABLE_SEQUENCE = st.just([("cw", 0x06), ("cw", 0x07), ("cw", 0x0F)])
_SINGLE = st.one_of(
    _COMMAND_WORDS, _COMMAND_WORDS, _COMMAND_WORDS, _COMMAND_WORDS,
    st.tuples(st.just("cw"), st.integers(0, 0xFFFF)),
    st.tuples(st.just("fault"), st.integers(1, 0xFFFF)),
    st.tuples(st.just("reaction_done"), st.just(0)),
    st.tuples(st.just("stop_done"), st.just(0)),
    st.tuples(st.just("qs_option"), st.integers(0, 8)),
)
EVENTS = st.lists(st.one_of(_SINGLE.map(lambda e: [e]), _ENABLE_SEQUENCE),
                  min_size=10, max_size=60).map(lambda chunks: [e for c in chunks for e in c])


@settings(max_examples=500, deadline=None)
@given(EVENTS)
def test_no_event_sequence_leaves_the_state_diagram(events: list[tuple[str, int]]) -> None:
    """Every step matches the reference built from the standard, and only diagram edges are taken."""
    m = DeviceStateMachine()
    ref_state, prev_cw, qs_option = S.SWITCH_ON_DISABLED, 0, 2
    qs_latched = qs_option  # 0x605A as it was when quick stop active was entered
    for kind, value in events:
        before = m.state
        if kind == "cw":
            m.apply(value)
            cmd = ref_command(value, prev_cw)
            prev_cw = value
            nxt = REF.get((ref_state, cmd), (ref_state, []))[0]
            if (ref_state, cmd) == (S.QUICK_STOP_ACTIVE, "enable operation") and qs_latched >= 5:
                nxt = S.OPERATION_ENABLED  # 16
            if (ref_state, cmd) == (S.OPERATION_ENABLED, "quick stop"):
                qs_latched = qs_option
                if qs_option == 0:
                    nxt = S.SWITCH_ON_DISABLED  # 11 then 12
            ref_state = nxt
        elif kind == "fault":
            m.fault(value)
            if ref_state not in (S.FAULT_REACTION_ACTIVE, S.FAULT):
                ref_state = S.FAULT_REACTION_ACTIVE
        elif kind == "reaction_done":
            m.fault_reaction_done()
            if ref_state is S.FAULT_REACTION_ACTIVE:
                ref_state = S.FAULT
        elif kind == "stop_done":
            m.stop_done()
            if ref_state is S.QUICK_STOP_ACTIVE and 1 <= qs_latched <= 4:
                ref_state = S.SWITCH_ON_DISABLED
        else:
            m.quick_stop_option_code = qs_option = value
        assert m.state is ref_state, (kind, hex(value), before)
        if m.state is not before:
            assert (before, m.state) in DIAGRAM_EDGES | COMPOSITE_EDGES
        assert state_from_statusword(m.statusword()) is m.state
        if m.state in (S.FAULT_REACTION_ACTIVE, S.FAULT):
            assert m.error_code != 0
