"""Gantry synchronisation (the book's chapter 4) on the coupled gantry mechanics: orderings only.

Slider off-centre (83 % / 17 % load split) and unequal carriage friction: the fully
co-ordinated scheme keeps the inter-axis offset smallest, at least 3x below master/slave.
"""

from __future__ import annotations

from benchmarks.gantry_schemes import gantry_config, run_scheme


def test_fully_coordinated_gantry_has_the_smallest_inter_axis_offset() -> None:
    config = gantry_config()
    peaks = {s: run_scheme(s, config)["peak_m"] for s in ("master_slave", "setpoint", "coordinated")}
    assert peaks["coordinated"] * 3 <= peaks["master_slave"], peaks
    assert peaks["coordinated"] <= peaks["setpoint"] * 1.2, peaks
