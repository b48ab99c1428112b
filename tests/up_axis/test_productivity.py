"""Line time and travel (emulator/reproduce/up_axis.py; seed-machines.md 4.3, 4.4, 4.6).

4.3: t_total = t_fade + t_res + l_wp / v, l_wp = 20 mm, constant velocity within 2 % of the feed,
qz within 1 um. On the model the 9.2 Hz ripple of a 5000 mm/min, 10 m/s^3 line stays far inside
1 um (its 0.18 s acceleration triangle lies near the first zero of the mode's excitation), so
t_res is 0 without IS and FF, and FF+IS only adds its T_d/2 to the fade: the published 24.5 % /
15.7 % are NOT reproduced (a finding, reported); what the model does give is the chapter's
break-even (4.4: IS pays off only below some allowance), at a tolerance far below 1 um.
"""

from __future__ import annotations

import math
from functools import cache

import pytest

from emulator.reproduce.up_axis import (
    SETTLE_ALLOWANCE_S,
    WORKPIECE_M,
    Line,
    break_even_tolerance_m,
    line_time,
    model_line,
    up_axis,
)

V = 5000 / 6e4
J = 10.0


@cache
def _line(comp: str) -> Line:
    return model_line(up_axis(), V, J, comp, constant_m=WORKPIECE_M + V * SETTLE_ALLOWANCE_S)


def test_fade_is_the_ramp_reaching_98_percent() -> None:
    """Unshaped: the triangle of acceleration (peak sqrt(v j) below a_max) reaches 0.98 v at
    T - sqrt(0.04 v / j), T = 2 sqrt(v / j); the loop's lag adds well under a millisecond."""
    t_ramp = 2.0 * math.sqrt(V / J)
    expected = t_ramp - math.sqrt(0.04 * V / J)
    assert line_time(_line("none")).t_fade_s == pytest.approx(expected, abs=1e-3)


def test_shaper_delays_the_fade_by_less_than_its_delay() -> None:
    """With IS the second half of the ramp comes T_d/2 later; 98 % is reached a little before
    the whole T_d/2 (the first half ramp is there already)."""
    ts = up_axis().shaper.duration_s
    d = line_time(_line("ff_is")).t_fade_s - line_time(_line("none")).t_fade_s
    assert 0.5 * ts < d < ts


def test_line_time_and_travel_at_the_chapter_tolerance() -> None:
    none, best = line_time(_line("none")), line_time(_line("ff_is"))
    assert none.t_res_s == 0.0 and best.t_res_s == 0.0
    assert none.line_time_s == pytest.approx(none.t_fade_s + WORKPIECE_M / V)
    # travel: where the cut starts, the workpiece, and the stop (v T / 2 unshaped)
    assert none.travel_m == pytest.approx(
        V * none.t_fade_s - V * math.sqrt(V / J) + WORKPIECE_M + V * math.sqrt(V / J), rel=0.02)
    assert best.line_time_s > none.line_time_s  # not the published 24.5 % less: see the module


def test_ff_is_pays_off_below_a_break_even_tolerance() -> None:
    """4.4's break-even: below a tolerance under the unshaped ripple's size, FF+IS shortens the
    line (no t_res), above it the unshaped line is shorter."""
    tol = break_even_tolerance_m(_line("none"), _line("ff_is"))
    assert 1e-9 < tol < 1e-6
    none = line_time(_line("none"), tolerance_m=0.5 * tol, strict=False)
    best = line_time(_line("ff_is"), tolerance_m=0.5 * tol, strict=False)
    assert best.line_time_s < none.line_time_s
    assert none.t_res_s > 0.0


def test_break_even_moves_with_the_coupling() -> None:
    """Physics moves: a lighter base (more of the moves' momentum into its mode) rings more, so
    FF+IS pays off up to a larger tolerance."""
    m = up_axis()
    light = m.with_params(m.params.with_base(mass_kg=0.25 * m.params.base.mass_kg))
    pair = [model_line(light, V, J, c, constant_m=WORKPIECE_M + V * SETTLE_ALLOWANCE_S)
            for c in ("none", "ff_is")]
    assert break_even_tolerance_m(*pair) > 2.0 * break_even_tolerance_m(_line("none"), _line("ff_is"))
