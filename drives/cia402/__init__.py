"""The CiA 402 device profile of a servo drive: state machine, objects, modes, homing.

Plain objects without a plant or a bus; ``drives/node.py`` wires them to the OD
and the CiA 301 services.
"""

from drives.cia402.homing import Homing, HomingMethod, HomingPhase
from drives.cia402.modes import (
    LoopSetpoints,
    ModesOfOperation,
    loop_setpoints,
    supported_modes_mask,
)
from drives.cia402.objects import AxisDefaults, ScalingFactors, add_cia402_objects
from drives.cia402.profile import Demand, FollowingErrorMonitor, ProfilePosition, ProfileVelocity
from drives.cia402.state_machine import (
    Command,
    Controlword,
    DeviceStateMachine,
    PdsState,
    Statusword,
    StopAction,
    StopRamp,
)

__all__ = [
    "AxisDefaults", "Command", "Controlword", "Demand", "DeviceStateMachine",
    "FollowingErrorMonitor", "Homing", "HomingMethod", "HomingPhase", "LoopSetpoints",
    "ModesOfOperation", "PdsState", "ProfilePosition", "ProfileVelocity", "ScalingFactors",
    "Statusword", "StopAction", "StopRamp", "add_cia402_objects", "loop_setpoints",
    "supported_modes_mask",
]
