"""The network layer of CANopen: node IDs and the pre-defined connection set (CiA 301, 7.3.5)."""

from __future__ import annotations

from enum import IntEnum

NODE_ID_MIN = 1
NODE_ID_MAX = 127
BROADCAST_NODE_ID = 0  # in an NMT command, addresses all nodes


class FunctionCode(IntEnum):
    """Upper four bits of an 11-bit COB-ID in the pre-defined connection set."""

    NMT = 0x000
    SYNC = 0x080  # EMCY shares it: 0x080 + node ID
    EMCY = 0x080
    TIME = 0x100
    TPDO1 = 0x180
    RPDO1 = 0x200
    TPDO2 = 0x280
    RPDO2 = 0x300
    TPDO3 = 0x380
    RPDO3 = 0x400
    TPDO4 = 0x480
    RPDO4 = 0x500
    SDO_TX = 0x580  # server -> client
    SDO_RX = 0x600  # client -> server
    NMT_ERROR_CONTROL = 0x700  # heartbeat, boot-up


#: The pre-defined COB-IDs of the broadcast objects: the function code with node ID 0.
COB_ID_NMT = int(FunctionCode.NMT)
COB_ID_SYNC = int(FunctionCode.SYNC)

# Bits of a COB-ID entry in the communication objects (0x1005, 0x1014, 0x1400.., 0x1800..).
COB_ID_INVALID = 1 << 31  # PDO/EMCY/SDO "not valid"
COB_ID_NO_RTR = 1 << 30  # PDO: no RTR allowed; SYNC 0x1005: node generates SYNC
COB_ID_EXTENDED = 1 << 29  # 29-bit identifier


def check_node_id(node_id: int) -> int:
    if not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise ValueError(f"node ID {node_id} is outside {NODE_ID_MIN}..{NODE_ID_MAX}")
    return node_id


def cob_id(function: FunctionCode, node_id: int) -> int:
    return int(function) + check_node_id(node_id)


def split(cob: int) -> tuple[int, int]:
    """(function code, node ID) of an 11-bit COB-ID."""
    return cob & 0x780, cob & 0x7F
