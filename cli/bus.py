"""``servonet bus``: CAN physical/link layer tools (frame length, bus capacity)."""

from __future__ import annotations

import json

import typer

app = typer.Typer(help="CAN physical/link layer tools", no_args_is_help=True)


def _parse_id(text: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise typer.BadParameter(f"CAN ID {text!r} is not a number (write it like 0x181)") from None


def _parse_data(text: str) -> bytes:
    if text == "-":
        return b""
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise typer.BadParameter(f"data {text!r} is not hex bytes (write it like 37021027, or - for none)") from None


@app.command("frame-bits")
def frame_bits_cmd(
    can_id: str = typer.Argument(..., metavar="ID", help="CAN identifier, e.g. 0x181"),
    data_hex: str = typer.Argument(..., metavar="DATA_HEX", help="payload as hex, e.g. 37021027; - for DLC 0"),
    extended: bool = typer.Option(False, "--extended", help="29-bit identifier"),
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
) -> None:
    """Exact length of a data frame on the bus (bits incl. 3 intermission bits) and its stuff bits."""
    from fieldbus.can.bits import frame_bits, worst_case_bits  # builds its tables: not for --help

    ident = _parse_id(can_id)
    data = _parse_data(data_hex)
    try:
        fb = frame_bits(ident, data, extended=extended)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    bound = worst_case_bits(len(data), extended=extended, intermission=True)
    if as_json:
        typer.echo(
            json.dumps(
                {
                    "bits": fb.total_bits,
                    "stuff_bits": fb.stuff_bits,
                    "bits_without_intermission": fb.bits_without_intermission,
                    "worst_case_bits": bound,
                    "crc": fb.crc,
                    "dlc": fb.dlc,
                    "extended": extended,
                }
            )
        )
        return
    kind = "extended" if extended else "base"
    typer.echo(
        f"{kind} frame 0x{ident:X} DLC {fb.dlc}: {fb.total_bits} bits on the bus "
        f"(incl. 3 intermission; {fb.bits_without_intermission} SOF..EOF), {fb.stuff_bits} stuff bits, "
        f"CRC 0x{fb.crc:04X}; worst case {bound} bits"
    )


@app.command("capacity")
def capacity_cmd(as_json: bool = typer.Option(False, "--json", help="machine-readable output")) -> None:
    """Cycle time and bus load for 1..64 axes (2 RPDO + 2 TPDO each) on CAN and an EtherCAT-like bus."""
    # python-can and the EtherCAT-like bus load here, not for `servonet bus frame-bits`
    from fieldbus.capacity import capacity_table, format_capacity_table

    rows = capacity_table()
    if as_json:
        typer.echo(json.dumps([r.as_dict() for r in rows], indent=1))
    else:
        typer.echo(format_capacity_table(rows))
