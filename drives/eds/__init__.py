"""The device description (CiA 306 EDS) that ships with the servonet CiA 402 drive.

``servonet_drive.eds`` is generated from :func:`drives.node.build_drive_od` by
:func:`write_shipped_eds`; a test keeps the two equal.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

SHIPPED_EDS = "servonet_drive.eds"


def shipped_eds_path() -> Path:
    return Path(str(files(__package__) / SHIPPED_EDS))


def drive_eds_text() -> str:
    """The EDS of a default drive (node-relative objects written as ``$NODEID+...``)."""
    from drives.node import build_drive_od
    from fieldbus.cia306.eds import eds_text

    return eds_text(build_drive_od(1), file_name=SHIPPED_EDS)


def write_shipped_eds(path: Path | None = None) -> Path:
    target = path or shipped_eds_path()
    target.write_text(drive_eds_text())
    return target
