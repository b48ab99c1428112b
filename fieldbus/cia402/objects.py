"""Indices of the CiA 402 profile objects (CiA 402-2, clauses 6..16), by their standard names.

The drive's object dictionary (``drives/cia402/objects.py``) defines each object's type,
access and default at these indices; a master addresses the same objects by the same names.
"""

from __future__ import annotations

# --- device control (6.4, 6.5) ---------------------------------------------------------------
ABORT_CONNECTION_OPTION_CODE = 0x6007  # the reaction to a communication error (CiA 402-2)
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION_CODE = 0x605A
SHUTDOWN_OPTION_CODE = 0x605B
DISABLE_OPERATION_OPTION_CODE = 0x605C
HALT_OPTION_CODE = 0x605D
FAULT_REACTION_OPTION_CODE = 0x605E
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
SUPPORTED_DRIVE_MODES = 0x6502

# --- position (factor group, 11, 14) ------------------------------------------------------------
POSITION_DEMAND_VALUE = 0x6062
POSITION_ACTUAL_INTERNAL_VALUE = 0x6063
POSITION_ACTUAL_VALUE = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
FOLLOWING_ERROR_TIME_OUT = 0x6066
POSITION_WINDOW = 0x6067
POSITION_WINDOW_TIME = 0x6068
TARGET_POSITION = 0x607A
HOME_OFFSET = 0x607C
SOFTWARE_POSITION_LIMIT = 0x607D  # sub 1 min, sub 2 max
FOLLOWING_ERROR_ACTUAL_VALUE = 0x60F4
ADDITIONAL_POSITION_ACTUAL_VALUE = 0x60E4  # ARRAY, sub 1 the first additional encoder

# --- velocity (13, 15) -----------------------------------------------------------------------
VELOCITY_DEMAND_VALUE = 0x606B
VELOCITY_ACTUAL_VALUE = 0x606C
VELOCITY_WINDOW = 0x606D
VELOCITY_WINDOW_TIME = 0x606E
VELOCITY_THRESHOLD = 0x606F
VELOCITY_THRESHOLD_TIME = 0x6070
TARGET_VELOCITY = 0x60FF
VELOCITY_OFFSET = 0x60B1

# --- torque and current (16) -------------------------------------------------------------------
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
MAX_CURRENT = 0x6073
MOTOR_RATED_CURRENT = 0x6075
MOTOR_RATED_TORQUE = 0x6076
TORQUE_ACTUAL_VALUE = 0x6077
CURRENT_ACTUAL_VALUE = 0x6078
TORQUE_OFFSET = 0x60B2

# --- profile (11, 13) --------------------------------------------------------------------------
MAX_PROFILE_VELOCITY = 0x607F
MAX_MOTOR_SPEED = 0x6080
PROFILE_VELOCITY = 0x6081
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
MOTION_PROFILE_TYPE = 0x6086

# --- homing (12) -------------------------------------------------------------------------------
HOMING_METHOD = 0x6098
HOMING_SPEEDS = 0x6099  # sub 1 search for switch, sub 2 search for zero
HOMING_ACCELERATION = 0x609A
DIGITAL_INPUTS = 0x60FD

# --- factor group (6.x) ------------------------------------------------------------------------
POSITION_ENCODER_RESOLUTION = 0x608F
GEAR_RATIO = 0x6091
FEED_CONSTANT = 0x6092

# --- interpolation (14-16) ---------------------------------------------------------------------
INTERPOLATION_TIME_PERIOD = 0x60C2
