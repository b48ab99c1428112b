"""The CLI starts without its heavy modules: ``servonet --help`` and ``servonet bus frame-bits``
load neither the emulator, the daemon, the master nor python-can, numpy, scipy or numba (issue 11).

Judged by what a fresh interpreter has imported, not by how long it took: the time is measured in
``benchmarks/cli_startup.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: Libraries a command that does not need them must not load (top-level names of sys.modules) ...
HEAVY_LIBRARIES = {"numpy", "scipy", "numba", "can", "cantools", "canopen", "matplotlib", "dask",
                   "pyarrow"}
#: ... nor any module of these rooms, except the defaults the options show.
HEAVY_ROOMS = {"emulator", "servonetd", "master", "drives", "twin", "campaign"}
OPTION_DEFAULTS = {"servonetd", "servonetd.defaults", "twin", "twin.defaults"}

_PROBE = """
import io, json, sys
from contextlib import redirect_stdout
from cli.app import app
code = None
with redirect_stdout(io.StringIO()) as out:
    try:
        app(args=sys.argv[1:], prog_name="servonet")
    except SystemExit as stop:
        code = stop.code
print(json.dumps({"code": code, "out": out.getvalue(), "modules": sorted(sys.modules)}))
"""


def _run(*args: str) -> dict[str, object]:
    proc = subprocess.run([sys.executable, "-c", _PROBE, *args], cwd=REPO, capture_output=True,
                          text=True, check=True, env={**os.environ, "COLUMNS": "100"})
    result: dict[str, object] = json.loads(proc.stdout.splitlines()[-1])
    return result


def _loaded_heavy(modules: object) -> set[str]:
    assert isinstance(modules, list)
    heavy = set()
    for name in modules:
        top = name.split(".")[0]
        if top in HEAVY_LIBRARIES or (top in HEAVY_ROOMS and name not in OPTION_DEFAULTS):
            heavy.add(name if top in HEAVY_ROOMS else top)
    return heavy


@pytest.mark.parametrize("args", [("--help",), ("bus", "--help"), ("run", "--help"), ("demo", "--help"),
                                  ("twin", "fit", "--help"), ("dump", "--help")])
def test_help_loads_no_heavy_module(args: tuple[str, ...]) -> None:
    result = _run(*args)
    assert result["code"] == 0
    assert "Usage" in str(result["out"])
    assert _loaded_heavy(result["modules"]) == set()


def test_frame_bits_loads_only_the_bit_layer() -> None:
    """The answer still comes: 0x181 with 37 02 10 27, a base data frame of DLC 4 (ISO 11898-1
    10.4: 19 + 32 + 15 + 1 + 2 + 7 = 76 unstuffed SOF..EOF bits, + 3 intermission)."""
    result = _run("bus", "frame-bits", "0x181", "37021027", "--json")
    assert result["code"] == 0
    figures = json.loads(str(result["out"]))
    assert figures["dlc"] == 4
    assert figures["bits"] == 76 + figures["stuff_bits"] + 3
    modules = result["modules"]
    assert _loaded_heavy(modules) == set()
    assert isinstance(modules, list) and "fieldbus.can.bits" in modules


def test_the_probe_sees_heavy_modules_where_a_command_needs_them() -> None:
    """The probe itself can fail: ``bus capacity`` needs python-can (bit timing) and the
    EtherCAT-like line, and they are seen loaded."""
    result = _run("bus", "capacity", "--json")
    assert result["code"] == 0
    assert "can" in _loaded_heavy(result["modules"])
