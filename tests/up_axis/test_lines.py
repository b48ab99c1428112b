"""The cutting tests on the model (emulator/reproduce/up_axis.py; seed-machines.md 4.3, 4.4, 4.6).

Table 1's lines with the master's loop code at 16 kHz: without IS at 5000 mm/min, 50 m/s^3 the
9.2 Hz mode leaves > 300 nm of about 9 mm waviness; with IS S_p2p < 100 nm; the peak
acceleration of every set is sqrt(v j) <= 2.04 m/s^2 (4.2's check). Then the inputs change and
the profile moves as the physics says: more damping, less ripple; a slower line, less; no feed-
forward into the guide (P = 0), the guide deflects m_x a / k_g during the acceleration again.
"""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest

from emulator.reproduce.up_axis import (
    GAUSS_ALPHA,
    Line,
    gaussian_mean_line,
    model_line,
    surface_profile,
    up_axis,
    wavelength_m,
)

V_FAST = 5000 / 6e4


@cache
def _line(v_mm_min: float, jerk: float, comp: str, zeta: float | None = None) -> Line:
    m = up_axis()
    if zeta is not None:
        m = m.with_params(m.params.with_base(damping_ratio=zeta))
    return model_line(m, v_mm_min / 6e4, jerk, comp)


def _p2p_nm(v_mm_min: float, jerk: float, comp: str, zeta: float | None = None) -> float:
    return surface_profile(_line(v_mm_min, jerk, comp, zeta)).p2p_m * 1e9


def test_unshaped_fast_line_leaves_9_mm_waviness_above_300_nm() -> None:
    prof = surface_profile(_line(5000, 50, "none"))
    assert prof.p2p_m > 300e-9
    # 4.2's check: 83.3 mm/s / 9.2 Hz = 9.06 mm
    assert wavelength_m(prof) == pytest.approx(V_FAST / 9.2, rel=0.05)


@pytest.mark.parametrize("comp", ["is", "ff_is"])
def test_shaped_fast_line_below_100_nm(comp: str) -> None:
    assert _p2p_nm(5000, 50, comp) < 100.0
    assert _p2p_nm(5000, 50, comp) < 0.2 * _p2p_nm(5000, 50, "none")


def test_ripple_grows_with_speed_and_jerk() -> None:
    """Unshaped, the mode's share of the move grows with the feed and with the jerk (a shorter
    acceleration triangle has more 9.2 Hz content)."""
    assert _p2p_nm(5000, 50, "none") > _p2p_nm(2000, 50, "none") > _p2p_nm(300, 50, "none")
    assert _p2p_nm(5000, 50, "none") > _p2p_nm(5000, 20, "none") > _p2p_nm(5000, 5, "none")


def test_feed_forward_takes_the_guide_transient_out_of_the_first_mm() -> None:
    """4.4: FF reduces the X slide's tilt in the first mm: with IS alone the guide's own
    transient from the acceleration zone is still in the profile's start."""
    assert _p2p_nm(5000, 50, "ff_is") < 0.5 * _p2p_nm(5000, 50, "is")


def test_more_damping_less_ripple() -> None:
    """Physics moves: the base at zeta 0.05 rings less than at 0.02 (the shaper redesigned on
    each is not needed here: unshaped)."""
    assert _p2p_nm(5000, 50, "none", zeta=0.05) < _p2p_nm(5000, 50, "none", zeta=0.02)


def test_guide_deflection_follows_the_feed_forward_p() -> None:
    """Physics moves with P: without FF (IS alone) qz in the acceleration zone is about
    m_x a_peak / k_g; with P at half the slide's mass about half of it; with the file's P
    (46 kg, 1.2 kg m) a small fraction."""
    m = up_axis()
    g = m.params.guide
    shaped = _line(5000, 50, "is")
    acc_zone = slice(0, shaped.setpoint.accel_end)
    a_peak = float(np.max(np.abs(shaped.setpoint.acceleration_m_s2)))
    quasi_static = a_peak / (2 * math.pi * g.frequency_hz) ** 2

    def peak_qz(line: Line) -> float:
        return float(np.max(np.abs(line.qz_m[acc_zone])))

    half = model_line(dataclasses.replace(m, p_scale=0.5), V_FAST, 50, "ff_is")
    full = _line(5000, 50, "ff_is")
    assert peak_qz(shaped) == pytest.approx(quasi_static, rel=0.25)
    assert peak_qz(half) == pytest.approx(0.5 * peak_qz(shaped), rel=0.15)
    assert peak_qz(full) < 0.05 * peak_qz(shaped)


def test_peak_acceleration_is_sqrt_v_j() -> None:
    """4.2: a jerk-limited ramp to v peaks at sqrt(v j): 2.04 m/s^2 at 5000 mm/min, 50 m/s^3,
    below a_max = 5; the shaped one lower still (two half ramps)."""
    bound = math.sqrt(V_FAST * 50)
    assert bound == pytest.approx(2.04, abs=0.005)
    for comp in ("none", "is", "ff_is"):
        peak = float(np.max(np.abs(_line(5000, 50, comp).setpoint.acceleration_m_s2)))
        assert peak <= bound + 1e-9
    assert float(np.max(np.abs(_line(5000, 50, "is").setpoint.acceleration_m_s2))) < 0.9 * bound


def test_gaussian_filter_transmits_half_at_the_cut_off() -> None:
    """ISO 16610-21: the mean line passes 50 % of a sine at the cut-off wavelength, ~97 % at 9 mm."""
    step = 5e-6
    x = np.arange(0.0, 0.04, step)
    for wavelength, gain in ((0.002, 0.5), (0.009, math.exp(-math.pi * (GAUSS_ALPHA * 2 / 9) ** 2))):
        out = gaussian_mean_line(np.sin(2 * np.pi * x / wavelength), step)
        mid = slice(len(x) // 4, 3 * len(x) // 4)
        assert float(np.max(np.abs(out[mid]))) == pytest.approx(gain, rel=0.01)
