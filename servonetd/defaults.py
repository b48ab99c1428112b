"""The daemon's defaults that ``servonet run --help`` shows.

They live apart from the modules that use them so the CLI can declare its options without
importing python-can and the daemon (see :mod:`cli.run`).
"""

from __future__ import annotations

#: Address the socketcand server binds: this host only, unless asked otherwise.
SOCKETCAND_HOST = "127.0.0.1"
#: socketcand's default TCP port.
SOCKETCAND_PORT = 29536
