"""``servonet dump FILE``: a bus trace, one frame a line, decoded with CANopen semantics.

The frames come from :func:`fieldbus.trace.can_trace.read_trace` (python-can's readers by the
file suffix: ``.log`` candump, ``.asc``, ``.blf``, ``.trc``, ``.csv``, ...; servonet's own for
``.pcap``), their meaning from :func:`fieldbus.trace.decode.decode` (CiA 301's pre-defined
connection set, PDOs through cantools and ``dbc/servonet.dbc``). This module is the command and
its output: one text line or one JSON object per frame.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    import can
    import cantools

    from fieldbus.trace.decode import Decoded

#: The DBC shipped with servonet, found relative to this file (a checkout or an editable install).
REPO_DBC = Path(__file__).resolve().parents[1] / "dbc" / "servonet.dbc"
#: Environment variable that overrides where the DBC is looked for (an installed, non-editable servonet).
DBC_ENV = "SERVONET_DBC"


def default_dbc() -> Path | None:
    """``$SERVONET_DBC``, else the repository's ``dbc/servonet.dbc``, else None."""
    env = os.environ.get(DBC_ENV)
    if env:
        return Path(env)
    return REPO_DBC if REPO_DBC.is_file() else None


def load_dbc(path: Path | None) -> cantools.database.can.Database | None:
    if path is None:
        return None
    import cantools  # here, not for `servonet --help`

    db = cantools.database.load_file(str(path))
    if not isinstance(db, cantools.database.can.Database):
        raise ValueError(f"{path} is not a CAN database")
    return db


def format_line(msg: can.Message, d: Decoded) -> str:
    can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    payload = "R" if msg.is_remote_frame else bytes(msg.data).hex(" ").upper()
    return f"{msg.timestamp:.6f}  {can_id:>8}  [{msg.dlc}]  {payload:<23}  {d.service} {d.text}".rstrip()


def as_json(msg: can.Message, d: Decoded) -> str:
    record: dict[str, Any] = {
        "t": round(float(msg.timestamp), 6),
        "id": msg.arbitration_id,
        "extended": msg.is_extended_id,
        "remote": msg.is_remote_frame,
        "error_frame": msg.is_error_frame,
        "dlc": msg.dlc,
        "data": bytes(msg.data).hex(),
        "service": d.service,
        "node": d.node,
        "text": d.text,
    }
    record.update(d.fields)
    return json.dumps(record)


def dump(
    file: Annotated[Path, typer.Argument(help="Trace: .log (candump), .asc, .blf, .pcap, ... by suffix.",
                                         exists=True, dir_okay=False, readable=True)],
    dbc: Annotated[Path | None, typer.Option(help="DBC for the PDOs (default: servonet's dbc/servonet.dbc).",
                                             exists=True, dir_okay=False)] = None,
    json_lines: Annotated[bool, typer.Option("--json", help="One JSON object per frame and line.")] = False,
) -> None:
    """Print a bus trace decoded with CANopen semantics (NMT, SYNC, EMCY, SDO, heartbeat, PDOs)."""
    from fieldbus.trace.can_trace import read_trace
    from fieldbus.trace.decode import decode

    try:
        db = load_dbc(dbc if dbc is not None else default_dbc())
    except Exception as err:
        raise typer.BadParameter(f"cannot load the DBC: {err}", param_hint="--dbc") from err
    if db is None:
        typer.echo(f"servonet dump: no DBC found (set --dbc or ${DBC_ENV}); PDOs are printed raw", err=True)
    out = sys.stdout
    try:
        for msg in read_trace(file):
            d = decode(msg, db)
            out.write((as_json(msg, d) if json_lines else format_line(msg, d)) + "\n")
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="FILE") from err
    except BrokenPipeError:  # `servonet dump x.log | head`
        sys.stderr.close()
