"""Python's command-line tools (``python -m can.logger``, ...) started as a terminal starts them.

Their Ctrl-C is Python's KeyboardInterrupt, and Python installs it only when it starts with
SIGINT at its default. A test run in the background of a non-interactive shell (``make test &``,
some CI runners' jobs) starts with SIGINT ignored, and every child inherits that: the SIGINT a
test sends for the tool's own stop (a logger closing its file) does nothing, and the test waits
out its timeout. So the tool starts with Python's default SIGINT handler, whatever its parent
ignores.
"""

from __future__ import annotations

import sys

_CTRL_C = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           "module = sys.argv.pop(1); runpy.run_module(module, run_name='__main__', alter_sys=True)")


def python_module(module: str, *args: str) -> list[str]:
    """The command line of ``python -m module args...``, its Ctrl-C (SIGINT) as at a terminal."""
    return [sys.executable, "-c", _CTRL_C, module, *args]
