"""benchmarks.cycle_instructions: what it reads from cachegrind and what it makes of it (the valgrind
runs themselves are the benchmark's, minutes each)."""

from __future__ import annotations

import pytest

from benchmarks import cycle_instructions as CI

#: the summary line cachegrind writes to stderr (valgrind 3.19)
CACHEGRIND_STDERR = """==12947== Cachegrind, a cache and branch-prediction profiler
==12947== Command: python -m benchmarks.cycle_instructions --child up-axis 2000
==12947==
==12947== I   refs:      18,601,114,383
"""


def test_the_instruction_count_is_read_from_cachegrinds_summary() -> None:
    match = CI._REFS.search(CACHEGRIND_STDERR)
    assert match is not None and int(match.group(1).replace(",", "")) == 18_601_114_383


def test_the_cost_per_cycle_is_the_difference_over_the_difference() -> None:
    # start-up (1000 instructions here) is in both runs and drops out
    assert CI.per_cycle((1000 + 10 * 50, 10.0), (1000 + 40 * 50, 40.0)) == (50.0, 30.0)


def test_an_unknown_case_is_named() -> None:
    with pytest.raises(ValueError, match="unknown case 'gantry'"):
        CI.child("gantry", "1")


@pytest.mark.parametrize("case,arg,cycles", [("physics", "0.05", 50.0), ("local", "0.05", 60.0)])
def test_a_child_runs_its_case_for_the_cycles_it_reports(case: str, arg: str, cycles: float) -> None:
    assert CI.child(case, arg) == cycles


def test_the_cycles_a_child_reports_are_the_cycles_the_bus_carried() -> None:
    """The drive-network children report the cycles by their simulated length: the runs do carry
    one SYNC, three RPDOs and three TPDOs per 1 ms more for each millisecond longer, so the
    difference of two runs is that many cycles (what the benchmark divides by)."""
    from benchmarks import drive_network_rtf as D

    short, long = D.local_bus_rtf(0.05)[1], D.local_bus_rtf(0.10)[1]
    assert long - short == 7 * (CI.child("local", "0.10") - CI.child("local", "0.05"))
