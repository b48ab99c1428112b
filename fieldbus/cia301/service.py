"""The shape every CiA 301 object follows, in the CANopenNode spirit.

A service is a plain object. It is fed received frames (``on_frame``) and the
passage of time (``process``); each call returns the frames it wants sent.
Nothing in it waits, sleeps, starts a thread or reads a clock, so it runs the
same under simulated time, wall time, and any transport. Whatever the application
should hear about (a heartbeat timeout, an NMT command, a received EMCY) is
appended to ``events`` for the owner to drain.

Time. Every call takes the time as an argument, ``now_ns``: integer nanoseconds on
the owner's clock (:meth:`fieldbus.clock.Clock.now_ns`), the form the clock keeps,
so that deadlines on a grid (``start + k * period``) are exact and a deadline is
compared and armed without a round trip through float seconds. No service keeps a
"now" of its own between calls: what it needs of the time it derives from the
argument (a deadline, the instant of the last SYNC received).

``next_deadline_ns`` says when ``process`` next has something to do, so a
scheduler can sleep until then instead of polling. A deadline at or before the
time of the next call is due at once: a service with work for its next call
whatever the time (a configuration written between calls, a frame waiting in a
queue) says :data:`AT_ONCE_NS`. ``accepts`` is the acceptance filter a host applies
before ``on_frame``. ``has_deadline`` is the cheap question before it: a service
that keeps it up to date sets it False only while ``next_deadline_ns`` is None and
``process`` has nothing to do, so an owner asking after every frame
(:class:`fieldbus.cia301.device.CanopenDevice`) can pass an idle service by without
a call.
"""

from __future__ import annotations

from dataclasses import dataclass

import can

#: What ``next_deadline_ns`` answers for work due at the next call, whatever its time: an
#: instant no clock reading comes before, so a host calls ``process`` at once.
AT_ONCE_NS = 0


@dataclass(frozen=True)
class Event:
    """Base class of what a service reports to its owner."""


class Service:
    #: False: ``next_deadline_ns()`` is None and ``process()`` has no timed work (True: ask
    #: them). A plain attribute, kept current by the services that can tell, so that reading it
    #: costs no call; True, the default, is always a correct answer.
    has_deadline = True

    def __init__(self) -> None:
        self.events: list[Event] = []

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        return []

    def accepts(self, cob_id: int) -> bool:
        """Whether ``on_frame`` has any use for this identifier (a host may filter on it)."""
        return True

    def process(self, now_ns: int) -> list[can.Message]:
        return []

    def next_deadline_ns(self) -> int | None:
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
