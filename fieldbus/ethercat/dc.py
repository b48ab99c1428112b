"""Distributed clocks (ETG.1000.4, 9; ESC register block 0x0900): one system time for every slave.

Each ESC has a free-running local clock (:class:`DcClock`, with its own start
offset and drift). The master makes them agree in three steps:

1. **Propagation delay.** A broadcast write to 0x0900 makes every slave latch the
   local time at which the frame's first bit reached each port (port 0 on the
   way out, port 1 on the way back). On a line, the loop time seen by slave i is
   ``L_i = t1_i - t0_i`` (0 for the last slave, whose port 1 is closed), and the
   delay between neighbours is ``(L_i - L_{i+1}) / 2``:
   :func:`propagation_delays`. This is exact when the forwarding delay of a slave
   is the same in both directions, as on the bus model here; the real bus has the
   same assumption built in.
2. **Offset.** Slave k's system time offset (0x0920) is set so that its
   system time equals the reference clock's (the first DC slave) at the same
   instant: ``offset_k = t_ref + delay_k - t_k``: :func:`system_time_offsets`.
3. **Drift.** ARMW/FRMW on 0x0910 sends the reference's system time down the
   line; each slave compares it (plus its delay) with its own and corrects its
   rate: the ESC's control loop, here a small PI loop (:class:`DcUnit`).

SYNC0 (0x0981 activation, 0x0990 start time, 0x09A0 cycle time) is generated
by each slave at the instants its system time passes ``start + k * cycle``;
:class:`JitterModel` adds the output jitter (seeded, quantised to the ESC clock
period) and :func:`jitter_statistics` measures it.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

#: The ESC's DC runs on a 100 MHz clock: its SYNC outputs move in 10 ns steps.
ESC_CLOCK_PERIOD_NS = 10


@dataclass
class DcClock:
    """A slave's free-running local clock: ``local = start_ns + true * (1 + drift_ppm * 1e-6)``."""

    start_ns: int = 0
    drift_ppm: float = 0.0

    def local_ns(self, true_ns: int) -> int:
        return self.start_ns + true_ns + round(true_ns * self.drift_ppm * 1e-6)

    def true_ns(self, local_ns: int) -> int:
        return round((local_ns - self.start_ns) / (1.0 + self.drift_ppm * 1e-6))


@dataclass
class JitterModel:
    """SYNC0 output jitter: Gaussian with ``sigma_ns``, clipped to ``±limit_ns``, quantised to the ESC clock."""

    sigma_ns: float = 0.0
    seed: int = 0
    quantum_ns: int = ESC_CLOCK_PERIOD_NS
    limit_ns: float | None = None
    _rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)

    def sample_ns(self) -> int:
        if self.sigma_ns <= 0.0:
            return 0
        x = self._rng.gauss(0.0, self.sigma_ns)
        if self.limit_ns is not None:
            x = max(-self.limit_ns, min(self.limit_ns, x))
        q = max(1, self.quantum_ns)
        return round(x / q) * q


class Sync0Event(NamedTuple):
    """One SYNC0 pulse: its number, the system time it was due at, and when it happened (bus time, ns).

    A named tuple rather than a frozen dataclass: every slave records one per cycle (16 000 a
    second on the up-axis), and a tuple is made at a third of the cost."""

    number: int
    due_system_ns: int
    true_ns: int


@dataclass(frozen=True)
class JitterStats:
    n: int
    mean_ns: float
    std_ns: float
    min_ns: float
    max_ns: float

    @property
    def peak_to_peak_ns(self) -> float:
        return self.max_ns - self.min_ns


def jitter_statistics(deviations_ns: Sequence[float]) -> JitterStats:
    """Mean, standard deviation (population) and extremes of SYNC0 deviations from their ideal instants."""
    n = len(deviations_ns)
    if n == 0:
        raise ValueError("no SYNC0 events to measure")
    mean = sum(deviations_ns) / n
    var = sum((d - mean) ** 2 for d in deviations_ns) / n
    return JitterStats(n, mean, math.sqrt(var), float(min(deviations_ns)), float(max(deviations_ns)))


def sync0_deviations(reference: DcUnit, events: Sequence[Sync0Event]) -> list[int]:
    """Each pulse's time minus the instant the reference clock's system time passed its due time (ns).

    This is what a scope triggered by the reference's SYNC0 would show for another slave's SYNC0.
    """
    return [e.true_ns - reference.true_ns_at_system(e.due_system_ns) for e in events]


def period_deviations(events: Sequence[Sync0Event], cycle_ns: int) -> list[int]:
    """Pulse-to-pulse intervals minus the cycle time (ns): the cycle jitter of one slave's SYNC0."""
    return [b.true_ns - a.true_ns - cycle_ns * (b.number - a.number) for a, b in zip(events, events[1:],
                                                                                       strict=False)]


def propagation_delays(port0_ns: Sequence[int], port1_ns: Sequence[int | None]) -> list[int]:
    """Delay of each slave after the reference (the first), from the latched receive times of a line.

    ``port0_ns[i]``/``port1_ns[i]`` are slave i's local receive times at port 0
    and port 1 (None where port 1 is closed). Returns the system time delay
    (0x0928) of each slave: 0 for the first.
    """
    if len(port0_ns) != len(port1_ns):
        raise ValueError("one port 1 time (or None) per slave is needed")
    loops = [0 if p1 is None else p1 - p0 for p0, p1 in zip(port0_ns, port1_ns, strict=True)]
    delays = [0]
    for i in range(1, len(loops)):
        delays.append(delays[-1] + round((loops[i - 1] - loops[i]) / 2))
    return delays


def system_time_offsets(ecat_receive_ns: Sequence[int], delays_ns: Sequence[int], reference: int = 0) -> list[int]:
    """System time offsets (0x0920) that align every slave with the reference's local clock.

    ``ecat_receive_ns[k]`` is slave k's local time latched at port 0 by the same
    BWR 0x0900 (register 0x0918); the reference saw the frame ``delays_ns[k]``
    earlier than slave k did.
    """
    ref_local = ecat_receive_ns[reference] - delays_ns[reference]
    return [ref_local + d - t for t, d in zip(ecat_receive_ns, delays_ns, strict=True)]


class DcUnit:
    """The DC part of one ESC: local clock, latched receive times, offset/delay, drift loop, SYNC0 timing."""

    #: Gains of the drift loop (per compensation sample); the ESC's own filter is not published.
    KP = 0.5
    KI = 0.1
    #: The largest rate correction, 1e-4 (100 ppm): crystal errors are tens of ppm.
    MAX_RATE = 1e-4
    #: Compensation samples closer than this give no rate step.
    MIN_RATE_SAMPLE_NS = 100_000

    def __init__(self, clock: DcClock | None = None, jitter: JitterModel | None = None) -> None:
        self.clock = clock or DcClock()
        self.jitter = jitter or JitterModel()
        self.receive_port0 = 0
        self.receive_port1 = 0
        self.receive_ecat = 0
        self.offset_ns = 0
        self.delay_ns = 0
        self.difference_ns = 0
        # Drift correction: system = local + offset + corr0 + rate * (true - corr_t0).
        self._corr0 = 0.0
        self._rate = 0.0
        self._corr_t0 = 0
        self._last_sample_true: int | None = None

    def _correction(self, true_ns: int) -> float:
        return self._corr0 + self._rate * (true_ns - self._corr_t0)

    def system_ns(self, true_ns: int) -> int:
        """The slave's system time (0x0910) at bus time ``true_ns``."""
        return self.clock.local_ns(true_ns) + self.offset_ns + round(self._correction(true_ns))

    def true_ns_at_system(self, system_ns: int) -> int:
        """The bus time at which this slave's system time reads ``system_ns`` (two fixed-point steps)."""
        clock = self.clock
        if type(clock) is not DcClock:
            t = clock.true_ns(system_ns - self.offset_ns - round(self._correction(0)))
            for _ in range(2):
                t += system_ns - self.system_ns(t)
            return t
        # The same steps with DcClock.true_ns, local_ns and _correction written out: every SYNC0
        # pulse of every slave is scheduled here (16 000 a second per slave on the up-axis).
        start, ppm = clock.start_ns, clock.drift_ppm
        offset, corr0, rate, corr_t0 = self.offset_ns, self._corr0, self._rate, self._corr_t0
        t = round((system_ns - offset - round(corr0 + rate * (0 - corr_t0)) - start) / (1.0 + ppm * 1e-6))
        for _ in range(2):
            t += system_ns - (start + t + round(t * ppm * 1e-6) + offset + round(corr0 + rate * (t - corr_t0)))
        return t

    def latch(self, port0_true_ns: int, port1_true_ns: int | None) -> None:
        """A write to 0x0900 passed: latch the local receive times (port 1 stays 0 when closed)."""
        self.receive_port0 = self.clock.local_ns(port0_true_ns)
        self.receive_ecat = self.receive_port0
        self.receive_port1 = 0 if port1_true_ns is None else self.clock.local_ns(port1_true_ns)

    def compensate(self, received_system_ns: int, arrival_true_ns: int) -> None:
        """ARMW/FRMW wrote the reference's system time to 0x0910: correct our rate and phase."""
        err = self.system_ns(arrival_true_ns) - (received_system_ns + self.delay_ns)
        self.difference_ns = err
        corr_now = self._correction(arrival_true_ns)
        if self._last_sample_true is not None:
            dt = arrival_true_ns - self._last_sample_true
            # Samples closer than MIN_RATE_SAMPLE_NS (frames queued back to back behind a host stall
            # on a real wire) say nothing about drift: the phase is still corrected, the rate not.
            # The rate stays within what the ESC's clock can be trimmed by (MAX_RATE), as silicon does.
            if dt >= self.MIN_RATE_SAMPLE_NS:
                self._rate = max(-self.MAX_RATE, min(self.MAX_RATE, self._rate - self.KI * err / dt))
        self._corr0 = corr_now - self.KP * err
        self._corr_t0 = arrival_true_ns
        self._last_sample_true = arrival_true_ns

    def set_offset(self, offset_ns: int) -> None:
        self.offset_ns = offset_ns
        self._corr0 = 0.0
        self._rate = 0.0
        self._last_sample_true = None
