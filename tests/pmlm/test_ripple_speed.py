"""The linear motor's force ripple falls with speed in the drive's plant (issue 17).

The book (seed-machines.md 1.1, "PMLM model", 2.130): the ripple ``Ar1 cos(w x) + Ar2 sin(w x)``
is periodic in position, independent of speed, and its amplitude falls with speed; the law of
the fall is not given (1.5: "amplitude a few % of rated force, falling with speed"). The plant's
``cogging`` effect takes it as ``A(v) = A0 / (1 + |v| / v_half)``
(``half_amplitude_speed_m_s``, drives/plant/effects.py); left out, the amplitude is fixed.

Each test runs the drive (:class:`drives.axis_sim.ServoAxisSim`, the compiled kernel) in cyclic
torque on a heavy carriage coasting through the ripple at a nearly constant speed, a constant
force balancing its viscous friction, and reads the ripple force back from the trace:
``F_ripple = F_drive - M dv/dt - Fv v`` per plant step, fitted by least squares in position.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from drives.axis_sim import AxisCommand, ServoAxisConfig, ServoAxisSim
from drives.plant import kernel as K
from drives.plant.effects import P_COG_HALF_SPEED, Cogging, ViscousFriction, model_to_flat
from drives.plant.motor import LinearMotor
from emulator.machine_file import emulated, load_machine, plant_effects
from master.config import ConfigError, parse_config

CYCLE_S = 1e-3
AMPLITUDE_N = 4.0  # pmlm.toml's ripple at rest
PERIOD_M = 0.03
PHASE_RAD = 0.5
HALF_SPEED_M_S = 0.05
MASS_KG = 5000.0  # heavy: the ripple moves the speed by well under 1 %
FV_N_S_M = 50.0
PMLM = Path(__file__).resolve().parents[2] / "master" / "machines" / "pmlm.toml"


def _coast(speed_m_s: float, half_speed_m_s: float, periods: float = 2.0) -> np.ndarray:
    """The drive's trace over ``periods`` ripple periods at ``speed_m_s``."""
    motor = LinearMotor()
    cfg = ServoAxisConfig(motor=motor, load_mass_kg=MASS_KG - motor.reflected_mass_kg,
                          effects=(Cogging(AMPLITUDE_N, PERIOD_M, PHASE_RAD, half_speed_m_s),
                                   ViscousFriction(FV_N_S_M)))
    sim = ServoAxisSim(cfg)
    sim.reset(0.0, speed_m_s)
    command = AxisCommand.torque(FV_N_S_M * speed_m_s)
    cycles = round(periods * PERIOD_M / speed_m_s / CYCLE_S)
    return np.vstack([sim.advance_traced(CYCLE_S, command)[1] for _ in range(cycles)])


def _ripple_amplitude_n(trace: np.ndarray) -> float:
    """Least-squares amplitude of the ripple force read back from the trace (module doc)."""
    t, q, v, f = trace[:, K.T_T], trace[:, K.T_QM], trace[:, K.T_VM], trace[:, K.T_F]
    skip = 20  # the current loop's rise from zero at the start
    h = np.diff(t)[skip:]
    # each plant step holds the force of its start: the step's mean speed for the friction
    residual = f[skip + 1:] - MASS_KG * np.diff(v)[skip:] / h - FV_N_S_M * 0.5 * (v[skip + 1:] + v[skip:-1])
    x = 2.0 * math.pi * q[skip:-1] / PERIOD_M + PHASE_RAD
    coef, *_ = np.linalg.lstsq(np.c_[np.sin(x), np.cos(x)], residual, rcond=None)
    return float(np.hypot(*coef))


def _formula_n(speed_m_s: float) -> float:
    return AMPLITUDE_N / (1.0 + speed_m_s / HALF_SPEED_M_S)


@pytest.mark.parametrize("speed_m_s", [0.02, 0.2])
def test_ripple_amplitude_at_speed_is_the_formula(speed_m_s: float) -> None:
    """At 20 and 200 mm/s the ripple the drive's plant applies is A0 / (1 + v / v_half): 2.857 N
    and 0.8 N for pmlm.toml's 4 N halving at 50 mm/s."""
    measured = _ripple_amplitude_n(_coast(speed_m_s, HALF_SPEED_M_S))
    assert measured == pytest.approx(_formula_n(speed_m_s), rel=0.01)


def test_ripple_falls_between_two_speeds_and_stays_without_the_key() -> None:
    """Tenfold the speed, the amplitude falls by (1 + 0.02/0.05) / (1 + 0.2/0.05) = 0.28; with
    ``half_amplitude_speed_m_s`` left out (0) it is A0 at both, today's cogging."""
    slow, fast = (_ripple_amplitude_n(_coast(v, HALF_SPEED_M_S)) for v in (0.02, 0.2))
    assert fast / slow == pytest.approx(1.4 / 5.0, rel=0.02)
    fixed = [_ripple_amplitude_n(_coast(v, 0.0)) for v in (0.02, 0.2)]
    assert fixed == pytest.approx([AMPLITUDE_N, AMPLITUDE_N], rel=0.01)


def test_trajectory_matches_an_independent_integration_of_the_falling_ripple() -> None:
    """The drive's position through the ripple at 20 mm/s is scipy's (RK45, tight tolerances) of
    M x'' = F - Fv x' - A0/(1 + |x'|/v_half) sin(2 pi x / p + phi) driven by the drive's own force
    to within a micrometre (measured 13 nm), and not that of a fixed amplitude (75 um away)."""
    speed = 0.02
    trace = _coast(speed, HALF_SPEED_M_S, periods=1.0)
    t, q, f = trace[:, K.T_T], trace[:, K.T_QM], trace[:, K.T_F]
    step_s = t[1] - t[0]
    start = t[0] - step_s  # the trace's rows are the ends of the plant steps

    def force(tt: float) -> float:  # the force held over each plant step
        return float(f[min(int((tt - start) / step_s), len(f) - 1)])

    def solve(half_speed: float) -> np.ndarray:
        def rhs(tt: float, y: np.ndarray) -> list[float]:
            scale = 1.0 / (1.0 + abs(y[1]) / half_speed) if half_speed > 0.0 else 1.0
            ripple = AMPLITUDE_N * scale * math.sin(2.0 * math.pi * y[0] / PERIOD_M + PHASE_RAD)
            return [y[1], (force(tt) - FV_N_S_M * y[1] - ripple) / MASS_KG]

        sol = solve_ivp(rhs, (start, t[-1]), [0.0, speed], t_eval=t, rtol=1e-10, atol=1e-13,
                        max_step=step_s)
        return np.asarray(sol.y[0])

    falling = float(np.max(np.abs(solve(HALF_SPEED_M_S) - q)))
    fixed = float(np.max(np.abs(solve(0.0) - q)))
    assert falling < 1e-6
    assert fixed > 10.0 * falling and fixed > 5e-6


def test_pmlm_machine_file_carries_the_fall_into_the_drive() -> None:
    """pmlm.toml's ``cogging.half_amplitude_speed_m_s`` reaches the plant's compiled parameters."""
    axis = load_machine(PMLM).axis("X")
    cog = next(e for e in plant_effects(axis) if isinstance(e, Cogging))
    assert cog.half_amplitude_speed_m_s == pytest.approx(HALF_SPEED_M_S)
    assert model_to_flat(2.0, [cog])[P_COG_HALF_SPEED] == pytest.approx(HALF_SPEED_M_S)


def test_negative_half_speed_is_refused_naming_the_key() -> None:
    data = tomllib.loads(PMLM.read_text())
    data["axes"]["X"]["plant"]["effects"]["cogging"]["half_amplitude_speed_m_s"] = -0.05
    with pytest.raises(ConfigError, match=r"axes\.X\.plant\.effects\.cogging\.half_amplitude_speed_m_s"):
        emulated(parse_config(data))
