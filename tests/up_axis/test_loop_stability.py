"""Z's loop on the machine's mechanics at the file's cycle (seed-machines.md 4.1: position and
velocity loops in the master at 16 kHz, the drive's current loop only).

The master's design places the file's poles on the rigid 76 kg model with one cycle of bus delay
(master/controllers/config.py). On the machine the X slide hangs on its guide's 80 Hz mode:
above it Z's motors move the 30 kg Z slide alone, the loop crosses over higher than designed,
and the drive's lag and the delays cost more phase there. ``loop_poles`` writes the loop down
on the exact mechanics; the verdict is held against the simulated line (a second method), and
moved by the guide's stiffness and the poles as that physics says. A cycle at which the loop is
unstable gets a clear answer naming the keys, before any line is run."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.reproduce import app
from emulator.reproduce.up_axis import (
    SETTLE_ALLOWANCE_S,
    WORKPIECE_M,
    UpAxis,
    check_loop,
    loop_max_cycle_s,
    loop_poles,
    model_line,
    reproduce_up_axis,
    up_axis,
)

FILE = Path(__file__).resolve().parents[2] / "master" / "machines" / "up_axis.toml"
V_M_S = 5000 / 6e4


def _at_cycle(m: UpAxis, cycle_s: float) -> UpAxis:
    return dataclasses.replace(m, config=dataclasses.replace(m.config, cycle_s=cycle_s))


def _with_guide(m: UpAxis, frequency_hz: float) -> UpAxis:
    guide = dataclasses.replace(m.params.guide, frequency_hz=frequency_hz)
    return m.with_params(dataclasses.replace(m.params, guide=guide))


def _radius(m: UpAxis) -> float:
    poles = loop_poles(m)
    assert poles is not None
    return float(np.max(np.abs(poles)))


@pytest.fixture(scope="module")
def shipped_longest_s() -> float:
    """The shipped file's longest stable cycle (a search over ~160 loops: found once)."""
    return loop_max_cycle_s(up_axis())


def test_the_shipped_loop_is_stable_at_16_khz_with_room(shipped_longest_s: float) -> None:
    m = up_axis()
    assert _radius(m) < 1.0
    longest = shipped_longest_s
    assert 1.5 * m.cycle_s < longest < 4.0 * m.cycle_s  # 122 us: 8 kHz would not do
    assert _radius(_at_cycle(m, round(0.97 * longest, 9))) < 1.0
    assert _radius(_at_cycle(m, round(1.03 * longest, 9))) > 1.0
    check_loop(m)


def _ringing(m: UpAxis) -> tuple[float, float, float]:
    """Over the second half of a line's constant-velocity stretch: the velocity's largest
    departure from the feed (relative), the largest |current| against the limit, and the
    velocity's strongest frequency (Hz)."""
    line = model_line(m, V_M_S, 10.0, "none", constant_m=WORKPIECE_M + V_M_S * SETTLE_ALLOWANCE_S)
    end = line.setpoint.decel_start
    v = line.y_velocity_m_s[end // 2:end]
    spectrum = np.abs(np.fft.rfft(v - v.mean()))
    assert m.axis.controller is not None
    return (float(np.abs(v - V_M_S).max()) / V_M_S,
            float(np.abs(line.current_a[end // 2:end]).max()) / m.axis.controller.current_limit_a,
            float(np.fft.rfftfreq(v.size, m.cycle_s)[np.argmax(spectrum)]))


def test_the_poles_agree_with_the_simulated_line(shipped_longest_s: float) -> None:
    """Just inside the longest stable cycle the line settles to its feed; just beyond it, the
    mode the poles say grows rings up to the current limit (the line run with the loop's own
    code, a limit cycle near, not on, the linear mode's frequency)."""
    m = up_axis()
    longest = shipped_longest_s
    inside, outside = _at_cycle(m, round(0.97 * longest, 9)), _at_cycle(m, round(1.03 * longest, 9))
    dv_in, i_in, _ = _ringing(inside)
    dv_out, i_out, ringing_hz = _ringing(outside)
    assert dv_in < 1e-3 and i_in < 0.2
    assert dv_out > 0.02 and i_out == pytest.approx(1.0)
    poles = loop_poles(outside)
    assert poles is not None
    k = int(np.argmax(np.abs(poles)))
    mode_hz = abs(float(np.angle(poles[k]))) / (2 * math.pi * outside.cycle_s)
    assert 300.0 < mode_hz < 1000.0
    assert ringing_hz == pytest.approx(mode_hz, rel=0.05)


def test_a_stiffer_guide_keeps_the_loop_stable_to_a_longer_cycle(shipped_longest_s: float) -> None:
    m = up_axis()
    shipped = shipped_longest_s
    stiff = loop_max_cycle_s(_with_guide(m, 400.0))
    assert loop_max_cycle_s(_with_guide(m, 40.0)) < shipped < stiff
    assert stiff > 2.0 * shipped


def test_slower_poles_keep_the_loop_stable_to_a_longer_cycle(shipped_longest_s: float) -> None:
    m = up_axis()
    c = m.axis.controller
    assert c is not None
    slower = dataclasses.replace(c, poles_1_s=tuple(0.7 * p for p in c.poles_1_s))
    slow = dataclasses.replace(m, axis=dataclasses.replace(m.axis, controller=slower))
    assert loop_max_cycle_s(slow) > 1.3 * shipped_longest_s


def test_an_unstable_cycle_gets_a_clear_answer(tmp_path: Path) -> None:
    """Named keys and the cause: at 125 us the guide's mode (stable were the guide stiff); at
    300 us the poles themselves, even with the X slide rigid on Z."""
    m = _at_cycle(up_axis(), 125e-6)
    with pytest.raises(ValueError, match=r"cycle_s = 125 us: .*unstable.*Hz mode.*guide's 80 Hz"
                                         r".*poles_1_s"):
        reproduce_up_axis(m.config, bus=False)
    with pytest.raises(ValueError, match=r"cycle_s = 300 us: .*too fast for this cycle even with "
                                         r"the X slide rigid"):
        check_loop(_at_cycle(m, 300e-6))
    bad = tmp_path / "up8k.toml"
    bad.write_text(FILE.read_text().replace("cycle_s = 62.5e-6", "cycle_s = 125e-6"))
    out = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["up-axis", "--no-bus", "--config", str(bad), "--json", str(out)])
    assert res.exit_code == 2
    assert "unstable" in res.output and "poles_1_s" in res.output
    assert not out.exists()


def test_a_law_it_cannot_write_down_is_left_alone() -> None:
    m = up_axis()
    c = m.axis.controller
    assert c is not None
    state_feedback = dataclasses.replace(m, axis=dataclasses.replace(m.axis, controller=dataclasses.replace(
        c, law="state_feedback")))
    assert loop_poles(state_feedback) is None
    assert math.isnan(loop_max_cycle_s(state_feedback))
    check_loop(state_feedback)
