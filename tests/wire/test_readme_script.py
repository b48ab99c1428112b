"""The README's drives-only ``canopen`` script, extracted from README.md and run as it stands.

It connects over socketcand, enables node 3 (CiA 402 6.2.1), homes it (method 37, 6.2.5.2),
makes a PP move with target and new set-point in one RPDO (6.2.5; issue 12, defect 2) and a
CSP ramp at a 1 ms SYNC (6.2.9), against ``servonet run --drives-only`` in a subprocess.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

#: Over-the-wire suite (issue 12): `make wire`, run by .ci/run after `make test`.
pytestmark = pytest.mark.wire

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_script() -> str:
    text = README.read_text()
    section = text[text.index("### Your own master: `--drives-only`"):]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match is not None, "no python block in the README's drives-only section"
    return match.group(1)


def test_the_readme_script_runs_as_written(wire_daemon: Any, tmp_path: Path) -> None:
    script = tmp_path / "readme_master.py"
    script.write_text(readme_script())
    env = dict(os.environ, SERVONET_SOCKETCAND_PORT=str(wire_daemon.port),
               PYTHONPATH=str(README.parent))
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                            timeout=600, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    pp = re.search(r"PP at (-?\d+)", result.stdout)
    csp = re.search(r"CSP at (-?\d+)", result.stdout)
    assert pp is not None and csp is not None, result.stdout
    assert abs(int(csp.group(1)) - int(pp.group(1)) - 10000) < 50  # the CSP ramp's 10 000 counts
