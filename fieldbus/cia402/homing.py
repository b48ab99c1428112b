"""The homing methods of 0x6098 (CiA 402-2, clause 12), as the standard's figures define them.

Each method is reduced to what decides the motion: which switch defines home, from which side
of its edge the final approach comes, and whether home is the next index pulse. The drive's
homing procedure (``drives/cia402/homing.py``) runs them; a master uses the table to know
which switches a method needs before it asks for it.

Switches: methods 1, 2 (17, 18) the negative / positive limit switch; 3, 4 (19, 20) a
*positive* home switch, active right of its edge; 5, 6 (21, 22) a *negative* home switch,
active left of its edge; 7..14 (23..30) a home switch active over part of the travel (a cam
with a left and a right edge), 7..10 starting positive and reversing on the positive limit
switch, 11..14 mirroring them; 33, 34 the index pulse only, moving negative / positive;
35, 37 the current position is home. Positive is increasing counts ("right" in the figures).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum


class HomingMethod(IntEnum):
    """Values of 0x6098 (CiA 402-2, 12.x)."""

    NEGATIVE_LIMIT_INDEX = 1
    POSITIVE_LIMIT_INDEX = 2
    POSITIVE_HOME_SWITCH_INDEX_LEFT = 3
    POSITIVE_HOME_SWITCH_INDEX_RIGHT = 4
    NEGATIVE_HOME_SWITCH_INDEX_RIGHT = 5
    NEGATIVE_HOME_SWITCH_INDEX_LEFT = 6
    HOME_SWITCH_POSITIVE_START_LEFT_EDGE_INDEX_LEFT = 7
    HOME_SWITCH_POSITIVE_START_LEFT_EDGE_INDEX_RIGHT = 8
    HOME_SWITCH_POSITIVE_START_RIGHT_EDGE_INDEX_LEFT = 9
    HOME_SWITCH_POSITIVE_START_RIGHT_EDGE_INDEX_RIGHT = 10
    HOME_SWITCH_NEGATIVE_START_RIGHT_EDGE_INDEX_RIGHT = 11
    HOME_SWITCH_NEGATIVE_START_RIGHT_EDGE_INDEX_LEFT = 12
    HOME_SWITCH_NEGATIVE_START_LEFT_EDGE_INDEX_RIGHT = 13
    HOME_SWITCH_NEGATIVE_START_LEFT_EDGE_INDEX_LEFT = 14
    NEGATIVE_LIMIT = 17
    POSITIVE_LIMIT = 18
    POSITIVE_HOME_SWITCH_FALLING = 19
    POSITIVE_HOME_SWITCH_RISING = 20
    NEGATIVE_HOME_SWITCH_FALLING = 21
    NEGATIVE_HOME_SWITCH_RISING = 22
    HOME_SWITCH_POSITIVE_START_LEFT_EDGE_FROM_RIGHT = 23
    HOME_SWITCH_POSITIVE_START_LEFT_EDGE_FROM_LEFT = 24
    HOME_SWITCH_POSITIVE_START_RIGHT_EDGE_FROM_RIGHT = 25
    HOME_SWITCH_POSITIVE_START_RIGHT_EDGE_FROM_LEFT = 26
    HOME_SWITCH_NEGATIVE_START_RIGHT_EDGE_FROM_LEFT = 27
    HOME_SWITCH_NEGATIVE_START_RIGHT_EDGE_FROM_RIGHT = 28
    HOME_SWITCH_NEGATIVE_START_LEFT_EDGE_FROM_LEFT = 29
    HOME_SWITCH_NEGATIVE_START_LEFT_EDGE_FROM_RIGHT = 30
    INDEX_NEGATIVE = 33
    INDEX_POSITIVE = 34
    CURRENT_POSITION_OBSOLETE = 35
    CURRENT_POSITION = 37


#: Methods whose home is the position where the axis stands (no motion).
CURRENT_POSITION_METHODS = (HomingMethod.CURRENT_POSITION_OBSOLETE, HomingMethod.CURRENT_POSITION)


class Switch(Enum):
    NEGATIVE_LIMIT = "negative limit switch"
    POSITIVE_LIMIT = "positive limit switch"
    POSITIVE_HOME = "home switch, active right of its edge"
    NEGATIVE_HOME = "home switch, active left of its edge"
    HOME_CAM = "home switch, active between a left and a right edge"
    NONE = "no switch"


@dataclass(frozen=True)
class MethodSpec:
    """One method's diagram, reduced to what decides the motion.

    Regions of the switch are numbered left to right: 0, 1 for one-edge
    switches; 0 (left of the cam), 1 (on it), 2 (right of it) for the cam.
    Home is defined by leaving region ``final_from`` in ``direction``.
    """

    switch: Switch
    final_from: int
    direction: int
    index: bool
    initial_direction: int = 0  # where the cam is unknown (7..14), or the index search (33, 34)
    reversal_limit: int = 0  # +1 / -1: the limit switch that may reverse the search (7..14)


def _specs() -> dict[int, MethodSpec]:
    base: dict[int, tuple[Switch, int, int, int, int]] = {
        1: (Switch.NEGATIVE_LIMIT, 0, +1, 0, 0),
        2: (Switch.POSITIVE_LIMIT, 1, -1, 0, 0),
        3: (Switch.POSITIVE_HOME, 1, -1, 0, 0),
        4: (Switch.POSITIVE_HOME, 0, +1, 0, 0),
        5: (Switch.NEGATIVE_HOME, 0, +1, 0, 0),
        6: (Switch.NEGATIVE_HOME, 1, -1, 0, 0),
        7: (Switch.HOME_CAM, 1, -1, +1, +1),  # left of the left edge
        8: (Switch.HOME_CAM, 0, +1, +1, +1),  # right of the left edge
        9: (Switch.HOME_CAM, 2, -1, +1, +1),  # left of the right edge
        10: (Switch.HOME_CAM, 1, +1, +1, +1),  # right of the right edge
        11: (Switch.HOME_CAM, 1, +1, -1, -1),  # right of the right edge
        12: (Switch.HOME_CAM, 2, -1, -1, -1),  # left of the right edge
        13: (Switch.HOME_CAM, 0, +1, -1, -1),  # right of the left edge
        14: (Switch.HOME_CAM, 1, -1, -1, -1),  # left of the left edge
    }
    specs: dict[int, MethodSpec] = {}
    for m, (sw, frm, d, init, rev) in base.items():
        specs[m] = MethodSpec(sw, frm, d, True, init, rev)
        specs[m + 16] = MethodSpec(sw, frm, d, False, init, rev)
    specs[33] = MethodSpec(Switch.NONE, 0, -1, True, -1)
    specs[34] = MethodSpec(Switch.NONE, 0, +1, True, +1)
    return specs


#: The methods that move, by 0x6098 value (35 and 37 do not move and have no entry).
METHOD_SPECS: dict[int, MethodSpec] = _specs()


def is_supported(method: int) -> bool:
    """A 0x6098 value this vocabulary describes: 1..14, 17..30, 33, 34, 35, 37."""
    return method in METHOD_SPECS or method in CURRENT_POSITION_METHODS
