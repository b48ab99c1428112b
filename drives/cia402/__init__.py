"""The CiA 402 device profile of a servo drive: state machine, objects, modes, homing.

Plain objects without a plant or a bus; ``drives/node.py`` wires them to the OD
and the CiA 301 services. The vocabulary they share with a master (states, controlword
and statusword, mode codes, homing methods, object indices, the factor group) is
``fieldbus/cia402``.
"""

from drives.cia402.homing import Homing, HomingPhase
from drives.cia402.modes import LoopSetpoints, loop_setpoints
from drives.cia402.objects import AxisDefaults, add_cia402_objects
from drives.cia402.profile import Demand, FollowingErrorMonitor, ProfilePosition, ProfileVelocity
from drives.cia402.state_machine import DeviceStateMachine, StopAction, StopRamp

__all__ = [
    "AxisDefaults", "Demand", "DeviceStateMachine", "FollowingErrorMonitor", "Homing",
    "HomingPhase", "LoopSetpoints", "ProfilePosition", "ProfileVelocity", "StopAction",
    "StopRamp", "add_cia402_objects", "loop_setpoints",
]
