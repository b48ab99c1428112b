"""The shape every CiA 301 object follows, in the CANopenNode spirit.

A service is a plain object. It is fed received frames (``on_frame``) and the
passage of time (``process``); each call returns the frames it wants sent.
Nothing in it waits, sleeps or starts a thread, so it runs the same under
simulated time, wall time, and any transport. Whatever the application should
hear about (a heartbeat timeout, an NMT command, a received EMCY) is appended
to ``events`` for the owner to drain.

``next_deadline_s`` says when ``process`` next has something to do, so a
scheduler can sleep until then instead of polling; ``accepts`` is the
acceptance filter a host applies before ``on_frame``.
"""

from __future__ import annotations

from dataclasses import dataclass

import can


@dataclass(frozen=True)
class Event:
    """Base class of what a service reports to its owner."""


class Service:
    def __init__(self) -> None:
        self.events: list[Event] = []

    def on_frame(self, msg: can.Message, now_s: float) -> list[can.Message]:
        return []

    def accepts(self, cob_id: int) -> bool:
        """Whether ``on_frame`` has any use for this identifier (a host may filter on it)."""
        return True

    def process(self, now_s: float) -> list[can.Message]:
        return []

    def next_deadline_s(self) -> float | None:
        return None

    def drain_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out


def frame(cob_id: int, data: bytes | bytearray = b"", *, remote: bool = False, dlc: int | None = None) -> can.Message:
    """A base-frame (11-bit) CAN message as CANopen sends it."""
    # Positional: (timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame,
    # channel, dlc, data); keyword arguments double the cost of the most-made object here.
    return _Message(0.0, cob_id, False, remote, False, None, len(data) if dlc is None else dlc, bytes(data))


_Message = can.Message
