"""``gantry.offset_peak_um.*`` of ``servonet reproduce pmlm`` (issue 17; Tan/Lee/Huang ch. 4): the
three synchronisation schemes on the default gantry over the emulated bus.

The book's order: master/slave worst, set-point co-ordinated between, fully co-ordinated best
at about 5 um. The rows come from the runs (emulator/gantry_schemes.py), not from the figures.
"""

from __future__ import annotations

import pytest

from emulator.gantry_schemes import ROW_NAMES, SCHEMES, gantry_config, run_scheme
from emulator.reproduce.pmlm import gantry_rows
from emulator.reproduce.rows import Row


@pytest.fixture(scope="module")
def rows() -> dict[str, Row]:
    return {r.key: r for r in gantry_rows()}


def test_rows_are_named_and_published_as_the_issue_asks(rows: dict[str, Row]) -> None:
    assert set(rows) == {f"gantry.offset_peak_um.{ROW_NAMES[s]}" for s in SCHEMES}
    assert rows["gantry.offset_peak_um.fully_coordinated"].published == 5.0
    assert all(r.unit == "um" for r in rows.values())


def test_schemes_in_the_books_order_fully_coordinated_at_5_um(rows: dict[str, Row]) -> None:
    """The peaks are whole encoder counts (1 um): set-point and fully co-ordinated may tie on
    them, and the order between those two is then taken from the offset's RMS."""
    peak = {k.rsplit(".", 1)[1]: r.emulated for k, r in rows.items()}
    assert peak["master_slave"] > peak["setpoint"] >= peak["fully_coordinated"], peak
    if peak["setpoint"] - peak["fully_coordinated"] < 1.5:  # within a count
        config = gantry_config()
        rms = {s: run_scheme(s, config)["rms_m"] for s in ("setpoint", "coordinated")}
        assert rms["setpoint"] > rms["coordinated"], rms
    assert peak["fully_coordinated"] <= 5.0, peak
    # master/slave follows X1's *actual* position, a cycle old: v T at the move's 0.5 m/s
    assert peak["master_slave"] > 100.0, peak
