"""The CANopen meaning of a CAN frame, by its COB-ID in the pre-defined connection set
(CiA 301, 7.3.5, :mod:`fieldbus.cia301.cobid`); ``servonet dump`` prints it (:mod:`cli.dump`).

* NMT module control (command name, addressed node), SYNC (counter when 0x1019 > 1),
  TIME (CiA 301 7.2.6: ms after midnight, days since 1984-01-01);
* EMCY (node, error code with its name where servonet or CiA 301 table 21
  names it, error register bits, manufacturer field);
* SDO (CiA 301 7.2.4.3: direction, command specifier, index:sub, expedited
  data or indicated size, segment data, abort code with its name from
  :mod:`fieldbus.cia301.abort`);
* heartbeat and boot-up (node, NMT state), node-guarding requests;
* PDOs, decoded with cantools from a DBC (``dbc/servonet.dbc``: signal names and
  values); a PDO the DBC does not describe is given as raw hex;
* error frames, with the SocketCAN error class (linux/can/error.h).

A re-mapped PDO is still decoded with the DBC's default layout: the DBC
describes the default mapping, and the trace does not say what the mapping was.
The text then says how many bytes the frame had against the DBC's length.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from fieldbus.cia301.abort import SdoAbortCode
from fieldbus.cia301.cobid import COB_ID_SYNC, FunctionCode
from fieldbus.cia301.emcy import EmcyCode, ErrorRegister
from fieldbus.cia301.nmt import NmtCommand, NmtState
from fieldbus.trace.can_trace import CAN_EFF_MASK

if TYPE_CHECKING:
    import can
    import cantools

NMT_COMMAND_NAMES = {
    NmtCommand.START: "Start",
    NmtCommand.STOP: "Stop",
    NmtCommand.ENTER_PRE_OPERATIONAL: "Enter pre-operational",
    NmtCommand.RESET_NODE: "Reset node",
    NmtCommand.RESET_COMMUNICATION: "Reset communication",
}
NMT_STATE_NAMES = {
    NmtState.INITIALISING: "Boot-up",
    NmtState.STOPPED: "Stopped",
    NmtState.OPERATIONAL: "Operational",
    NmtState.PRE_OPERATIONAL: "Pre-operational",
}
#: CiA 301 table 21: the error code classes, by their high byte (or high nibble).
EMCY_CLASSES = [
    (0xFF00, 0xFF00, "device specific"),
    (0xFF00, 0xF000, "additional functions"),
    (0xF000, 0x9000, "external error"),
    (0xF000, 0x8000, "monitoring"),
    (0xF000, 0x7000, "additional modules"),
    (0xF000, 0x6000, "software"),
    (0xF000, 0x5000, "device hardware"),
    (0xF000, 0x4000, "temperature"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x2000, "current"),
    (0xFF00, 0x1000, "generic error"),
    (0xFF00, 0x0000, "error reset or no error"),
]
#: SDO command specifiers (CiA 301 7.2.4.3): client -> server (ccs) and server -> client (scs).
SDO_CLIENT_COMMANDS = {0: "download segment", 1: "initiate download", 2: "initiate upload",
                       3: "upload segment", 4: "abort", 5: "block upload", 6: "block download"}
SDO_SERVER_COMMANDS = {0: "upload segment", 1: "download segment", 2: "initiate upload",
                       3: "initiate download", 4: "abort", 5: "block download", 6: "block upload"}
#: SocketCAN error classes (linux/can/error.h), carried in an error frame's CAN ID.
CAN_ERROR_CLASSES = {
    0x001: "tx-timeout", 0x002: "lost-arbitration", 0x004: "controller", 0x008: "protocol-violation",
    0x010: "transceiver", 0x020: "no-ack", 0x040: "bus-off", 0x080: "bus-error", 0x100: "restarted",
    0x200: "counters",
}
CAN_ERROR_CONTROLLER = {0x01: "rx-overflow", 0x02: "tx-overflow", 0x04: "rx-warning", 0x08: "tx-warning",
                        0x10: "rx-passive", 0x20: "tx-passive", 0x40: "active"}
CAN_ERROR_PROTOCOL = {0x01: "bit", 0x02: "form", 0x04: "stuff", 0x08: "bit0", 0x10: "bit1",
                      0x20: "overload", 0x40: "active", 0x80: "tx"}
#: 1984-01-01, the epoch of the CANopen TIME_OF_DAY type (CiA 301 7.1.6.5).
_TIME_EPOCH = dt.datetime(1984, 1, 1, tzinfo=dt.UTC)


@dataclass
class Decoded:
    """One frame's meaning: the service, the node it concerns, a text and the fields for JSON."""

    service: str
    node: int | None
    text: str
    fields: dict[str, Any] = field(default_factory=dict)


def _hex(data: bytes) -> str:
    return " ".join(f"{b:02X}" for b in data)


def _printable(data: bytes) -> str | None:
    text = data.rstrip(b"\x00")
    if text and all(32 <= b < 127 for b in text):
        return text.decode("ascii")
    return None


def emcy_code_name(code: int) -> str:
    """servonet's name for an EMCY code where it has one, else its CiA 301 class."""
    try:
        return EmcyCode(code).name
    except ValueError:
        pass
    for mask, value, name in EMCY_CLASSES:
        if code & mask == value:
            return name
    return "unknown"


def _bits(value: int, names: dict[int, str]) -> list[str]:
    return [name for bit, name in names.items() if value & bit]


def _decode_nmt(data: bytes) -> Decoded:
    if len(data) != 2:
        return Decoded("NMT", None, f"malformed ({len(data)} bytes, NMT is 2)", {"malformed": True})
    cmd, node = data[0], data[1]
    try:
        name = NMT_COMMAND_NAMES[NmtCommand(cmd)]
    except ValueError:
        name = f"unknown command 0x{cmd:02X}"
    target = "all nodes" if node == 0 else f"node {node}"
    return Decoded("NMT", node or None, f"{name} {target}", {"command": name, "target": node})


def _decode_sync(data: bytes) -> Decoded:
    if not data:
        return Decoded("SYNC", None, "", {})
    if len(data) == 1:
        return Decoded("SYNC", None, f"counter {data[0]}", {"counter": data[0]})
    return Decoded("SYNC", None, f"malformed ({len(data)} bytes)", {"malformed": True})


def _decode_emcy(node: int, data: bytes) -> Decoded:
    if len(data) < 3:
        return Decoded("EMCY", node, f"node {node} malformed ({len(data)} bytes)", {"malformed": True})
    code = int.from_bytes(data[:2], "little")
    register = data[2]
    manufacturer = bytes(data[3:8])
    name = emcy_code_name(code)
    reg_names = [f.name.lower() for f in ErrorRegister if register & f.value and f.name]
    text = f"node {node} 0x{code:04X} {name} register 0x{register:02X}"
    if reg_names:
        text += f" ({', '.join(reg_names)})"
    if any(manufacturer):
        text += f" manufacturer {_hex(manufacturer)}"
    return Decoded("EMCY", node, text, {"code": code, "code_name": name, "error_register": register,
                                        "manufacturer": manufacturer.hex()})


def _decode_time(data: bytes) -> Decoded:
    if len(data) != 6:
        return Decoded("TIME", None, f"malformed ({len(data)} bytes, TIME_OF_DAY is 6)", {"malformed": True})
    ms = int.from_bytes(data[:4], "little") & 0x0FFFFFFF
    days = int.from_bytes(data[4:6], "little")
    when = _TIME_EPOCH + dt.timedelta(days=days, milliseconds=ms)
    return Decoded("TIME", None, when.isoformat(timespec="milliseconds"), {"time": when.isoformat()})


def _decode_sdo(node: int, data: bytes, *, from_client: bool) -> Decoded:
    direction = "C->S" if from_client else "S->C"
    out: dict[str, Any] = {"direction": "client->server" if from_client else "server->client"}
    if len(data) != 8:
        return Decoded("SDO", node, f"{direction} node {node} malformed ({len(data)} bytes, SDO is 8)",
                       {**out, "malformed": True})
    cs = data[0] >> 5
    names = SDO_CLIENT_COMMANDS if from_client else SDO_SERVER_COMMANDS
    command = names.get(cs, f"unknown command specifier {cs}")
    out["command"] = command
    index = int.from_bytes(data[1:3], "little")
    sub = data[3]
    where = f"0x{index:04X}:{sub:02X}"
    parts = [f"{direction} node {node}", command]
    initiate_with_data = (from_client and cs == 1) or (not from_client and cs == 2)
    if cs == 4:
        code = int.from_bytes(data[4:8], "little")
        try:
            abort_name = SdoAbortCode(code).name
        except ValueError:
            abort_name = "UNKNOWN"
        parts += [where, f"0x{code:08X}", abort_name]
        out.update(index=index, subindex=sub, abort_code=code, abort_name=abort_name)
    elif initiate_with_data:
        out.update(index=index, subindex=sub)
        parts.append(where)
        expedited, size_indicated = bool(data[0] & 0x02), bool(data[0] & 0x01)
        if expedited:
            n = (data[0] >> 2) & 0x03 if size_indicated else 0
            value = bytes(data[4 : 8 - n])
            parts += ["expedited", _hex(value), f"(0x{int.from_bytes(value, 'little'):0{2 * len(value)}X})"]
            out.update(expedited=True, data=value.hex(), value=int.from_bytes(value, "little"))
        elif size_indicated:
            size = int.from_bytes(data[4:8], "little")
            parts.append(f"size {size}")
            out.update(expedited=False, size=size)
        else:
            out.update(expedited=False)
    elif (from_client and cs == 2) or (not from_client and cs == 3):
        # initiate upload request / initiate download response: just the object.
        parts.append(where)
        out.update(index=index, subindex=sub)
    elif cs == 0:
        # download segment request / upload segment response: toggle, data, last segment.
        toggle = (data[0] >> 4) & 1
        n = (data[0] >> 1) & 0x07
        last = bool(data[0] & 0x01)
        segment = bytes(data[1 : 8 - n])
        parts.append(f"toggle {toggle}")
        text = _printable(segment)
        parts.append(repr(text) if text is not None else _hex(segment))
        if last:
            parts.append("last")
        out.update(toggle=toggle, data=segment.hex(), last=last)
    elif (from_client and cs == 3) or (not from_client and cs == 1):
        toggle = (data[0] >> 4) & 1
        parts.append(f"toggle {toggle}")
        out.update(toggle=toggle)
    else:
        parts.append(_hex(data[1:]))
    return Decoded("SDO", node, " ".join(parts), out)


def _decode_error_control(node: int, msg: can.Message) -> Decoded:
    if msg.is_remote_frame:
        return Decoded("NODE-GUARD", node, f"request node {node}", {})
    data = bytes(msg.data)
    if len(data) != 1:
        return Decoded("HEARTBEAT", node, f"node {node} malformed ({len(data)} bytes)", {"malformed": True})
    state_value = data[0] & 0x7F
    try:
        state = NMT_STATE_NAMES[NmtState(state_value)]
    except ValueError:
        state = f"unknown state 0x{state_value:02X}"
    if state_value == NmtState.INITIALISING:
        return Decoded("BOOT-UP", node, f"node {node}", {"state": state})
    text = f"node {node} {state}"
    fields: dict[str, Any] = {"state": state}
    if data[0] & 0x80:
        text += " toggle 1"  # a node-guarding response carries the toggle bit
        fields["toggle"] = 1
    return Decoded("HEARTBEAT", node, text, fields)


def _json_value(value: Any) -> Any:
    if isinstance(value, (int, float, str, bool)) or value is None:
        return value
    name = getattr(value, "name", None)  # cantools' NamedSignalValue
    return str(name) if name is not None else str(value)


def _decode_pdo(kind: str, number: int, node: int, msg: can.Message,
                db: cantools.database.can.Database | None) -> Decoded:
    label = f"{kind}{number}"
    data = bytes(msg.data)
    head = f"{label} node {node}"
    fields: dict[str, Any] = {"pdo": label}
    if msg.is_remote_frame:
        return Decoded("PDO", node, f"{head} remote request", fields)
    message = None
    if db is not None:
        try:
            message = db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            message = None
    if message is None:
        why = "no DBC" if db is None else "not in the DBC"
        return Decoded("PDO", node, f"{head} {_hex(data)} ({why})", {**fields, "data": data.hex()})
    try:
        # a PDO is a plain message (decode_simple: not an AUTOSAR container, which it refuses)
        signals = message.decode_simple(data, decode_choices=True, allow_truncated=True)
    except Exception as err:  # cantools raises its own DecodeError and others on bad data
        return Decoded("PDO", node, f"{head} {_hex(data)} (DBC {message.name}: {err})",
                       {**fields, "data": data.hex(), "message": message.name})
    text = " ".join(f"{k}={_json_value(v)}" for k, v in signals.items())
    if len(data) != message.length:
        text += f" ({len(data)} of the DBC's {message.length} bytes)"
    return Decoded("PDO", node, f"{head} {text}".rstrip(),
                   {**fields, "message": message.name, "signals": {k: _json_value(v) for k, v in signals.items()}})


_PDOS = {0x180: ("TPDO", 1), 0x200: ("RPDO", 1), 0x280: ("TPDO", 2), 0x300: ("RPDO", 2),
         0x380: ("TPDO", 3), 0x400: ("RPDO", 3), 0x480: ("TPDO", 4), 0x500: ("RPDO", 4)}


def decode(msg: can.Message, db: cantools.database.can.Database | None = None) -> Decoded:
    """The CANopen meaning of one frame (pre-defined connection set, CiA 301 7.3.5)."""
    if msg.is_error_frame:
        cls = msg.arbitration_id & CAN_EFF_MASK
        names = _bits(cls, CAN_ERROR_CLASSES)
        data = bytes(msg.data)
        details = []
        if len(data) > 1 and data[1]:
            details += _bits(data[1], CAN_ERROR_CONTROLLER)
        if len(data) > 2 and data[2]:
            details += _bits(data[2], CAN_ERROR_PROTOCOL)
        text = f"class 0x{cls:03X}"
        if names:
            text += " " + ",".join(names)
        if details:
            text += " (" + ", ".join(details) + ")"
        return Decoded("ERROR-FRAME", None, text, {"error_class": cls, "classes": names, "details": details})
    data = bytes(msg.data)
    if msg.is_extended_id:
        return Decoded("RAW", None, f"29-bit frame {_hex(data)}", {})
    cob = msg.arbitration_id
    function, node = cob & 0x780, cob & 0x7F
    if cob == 0x000:
        return _decode_nmt(data)
    if cob == COB_ID_SYNC:
        return _decode_sync(data)
    if function == FunctionCode.EMCY and node:
        return _decode_emcy(node, data)
    if cob == 0x100:
        return _decode_time(data)
    if cob in (0x7E4, 0x7E5):
        return Decoded("LSS", None, f"{'slave->master' if cob == 0x7E4 else 'master->slave'} {_hex(data)}", {})
    if node and function in _PDOS:
        kind, number = _PDOS[function]
        return _decode_pdo(kind, number, node, msg, db)
    if node and function == 0x580:
        return _decode_sdo(node, data, from_client=False)
    if node and function == 0x600:
        return _decode_sdo(node, data, from_client=True)
    if node and function == 0x700:
        return _decode_error_control(node, msg)
    return Decoded("RAW", None, _hex(data), {})
