"""The ZV shaper of the ultra-precision axis and its 9.2 Hz mode (seed-machines.md 4.1, 4.2, 4.6).

4.2's checks: T0/2 at 9.2 Hz = 54.35 ms; (A1, A2) = (0.500, 0.500) at zeta 0, (0.539, 0.461) at
0.05, (0.578, 0.422) at 0.1; strictly the delay is half the DAMPED period. 4.6: a 9.2 Hz peak in
the X-relative-to-Z response (here: qz after a tap on the base, Z held by the master's loop).
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from emulator.reproduce.up_axis import tap_mode_hz, up_axis
from master.shaping import zv_shaper


@pytest.mark.parametrize(("zeta", "a1", "a2"), [(0.0, 0.500, 0.500), (0.05, 0.539, 0.461),
                                                (0.1, 0.578, 0.422)])
def test_zv_amplitudes_of_4_2(zeta: float, a1: float, a2: float) -> None:
    sh = zv_shaper(9.2, zeta)
    assert sh.amplitudes == pytest.approx((a1, a2), abs=5e-4)
    assert sum(sh.amplitudes) == pytest.approx(1.0)


def test_zv_delay_is_half_the_damped_period() -> None:
    """54.35 ms at zeta 0 (4.2's check); at zeta > 0 T_d/2 = T0 / (2 sqrt(1 - zeta^2)), longer."""
    assert zv_shaper(9.2, 0.0).duration_s * 1e3 == pytest.approx(54.35, abs=0.005)
    for zeta in (0.03, 0.05):
        expected = 1.0 / (2.0 * 9.2 * math.sqrt(1.0 - zeta**2))
        assert zv_shaper(9.2, zeta).duration_s == pytest.approx(expected, rel=1e-12)
        assert zv_shaper(9.2, zeta).duration_s > zv_shaper(9.2, 0.0).duration_s


def test_machine_file_shaper_is_on_the_mode() -> None:
    m = up_axis()
    assert m.shaper.name == "ZV"
    assert m.shaper.frequency_hz == 9.2
    assert m.shaper.damping_ratio == m.params.base.damping_ratio  # the identified mode's
    assert m.cycle_s == pytest.approx(62.5e-6)


def test_mode_at_9_2_hz_in_x_relative_to_z() -> None:
    """4.6: the 9.2 Hz peak in qz after a tap on the base (the whole machine's rigid-body mode
    seen as X-slide motion relative to Z)."""
    m = up_axis()
    assert m.params.locked_mode_hz() == pytest.approx(9.2, abs=0.02)
    assert tap_mode_hz(m, record_s=2.0) == pytest.approx(9.2, abs=0.05)


def test_mode_moves_with_the_base() -> None:
    """Physics moves: a base tuned to 8 Hz rings at 8 Hz in qz."""
    m = up_axis()
    softer = m.with_params(m.params.with_base(frequency_hz=8.0))
    assert tap_mode_hz(softer, record_s=2.0) == pytest.approx(8.0, abs=0.05)


def test_guide_feed_forward_is_the_slide_mass() -> None:
    """4.5's reading of P: p_zz = 46 kg (the guided slide), p_za = 1.2 kg m (its mass times the
    lever of its centre of mass over the guide's force line)."""
    g = up_axis().params.guide
    assert g.p_zz_kg == pytest.approx(46.0)
    assert g.p_za_kg_m == pytest.approx(1.2, rel=1e-5)
    assert dataclasses.replace(g, roll_lever_m=0.0).p_za_kg_m == 0.0
