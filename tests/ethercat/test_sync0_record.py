"""The SYNC0 record of a slave is bounded: a daemon runs for days at up to 16 kHz (ETG.1020 DC).

The record keeps at least the last ``SYNC0_EVENTS_KEPT`` pulses, in order, numbered without a gap.
"""

from __future__ import annotations

import pytest

from fieldbus.ethercat import slave as slave_module


def test_the_sync0_record_keeps_the_last_pulses_and_stays_bounded(
        make_line, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    monkeypatch.setattr(slave_module, "SYNC0_EVENTS_KEPT", 20)
    line = make_line(2)
    m = line.master
    line.run(m.bring_up(dc_cycle_s=0.001))
    line.run(m.run_cyclic(0.001, 120))
    for s in line.slaves:
        ev = s.sync0_events
        assert 20 <= len(ev) <= 40
        numbers = [e.number for e in ev]
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
        # the newest pulse is the last cycle's: nothing at the end was dropped
        assert s.cycles >= numbers[-1] - numbers[0] + 1
        assert numbers[-1] >= 100
