"""The csp set-point lead (feed-forward term ``timing``, master/feedforward.py): the master's model
of the drive's csp loop against the drive's own loop.

CiA 402-2 csp: the target applies at the SYNC after it is sent; without 0x60B1 mapped the drive
makes its velocity feed-forward from the target's difference over the interpolation period
(drives/node.py, 0x2100), which is the segment that *ended* at the target: one cycle late, a T
short in an acceleration, made up by the P position loop with an error a (T - tau_v) / kp.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drives.axis_sim import AxisCommand, LoopConfig, ServoAxisConfig, ServoAxisSim
from emulator.machine_file import emulated
from master.axis import Axis
from master.config import default_config
from master.feedforward import (
    DRIVE_LOOP_DEFAULTS,
    DriveLoopTiming,
    FeedForwardTerms,
    SetpointLead,
)
from master.trajectory import MultiAxisMove

CYCLE_S = 0.001


def test_the_masters_loop_defaults_are_the_drives() -> None:
    """Keys ``[axes.X.loops]`` leaves out mean the same on both sides of the bus."""
    for key, value in DRIVE_LOOP_DEFAULTS.items():
        assert getattr(LoopConfig(), key) == value, key


def test_timing_of_the_default_gantry_x1() -> None:
    """20 Hz P loop, 1 kHz position / 4 kHz velocity loop, 1 kHz velocity filter."""
    t = DriveLoopTiming.from_loops(emulated(default_config()).axis("X1").loops)
    assert t.position_kp_1_s == pytest.approx(2 * math.pi * 20.0)
    assert t.feedforward_lag_s == pytest.approx(1e-3)
    alpha = 1 - math.exp(-2 * math.pi * 1000.0 * 0.25e-3)
    assert t.velocity_estimate_lag_s == pytest.approx(0.25e-3 + 0.25e-3 * (1 - alpha) / alpha)
    explicit = DriveLoopTiming.from_loops({"position_kp_1_s": 300.0, "velocity_filter_hz": 0.0})
    assert explicit.position_kp_1_s == 300.0
    assert explicit.velocity_estimate_lag_s == pytest.approx(0.25e-3)  # no filter: the samples only


def test_lead_settles_on_the_error_the_loop_needs_and_decays_at_rest() -> None:
    t = DriveLoopTiming(125.0, 1e-3, 0.3e-3)
    lead = SetpointLead(t, CYCLE_S)
    for _ in range(200):
        lead.step(5.0)
    assert lead.lead_m == pytest.approx(5.0 * 0.7e-3 / 125.0, rel=1e-6)
    for _ in range(200):
        lead.step(0.0)
    assert abs(lead.lead_m) < 1e-8
    lead.step(5.0)
    lead.reset()
    assert lead.lead_m == 0.0
    half = SetpointLead(t, CYCLE_S, velocity_gain=0.5)  # 0x2100 at 500 per mille
    assert half.net_lag_s == pytest.approx(0.5e-3 - 0.3e-3)


def _drive_following_error(lead: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The drive's cascade alone (no bus), driven as drives/node.py drives it in csp: the target
    of each cycle, the target's difference quotient as velocity feed-forward, the force
    M a + D v + Fc sign(v) as torque offset. The following error as the master measures it:
    the trajectory's target against the position at the SYNC the target applies."""
    config = ServoAxisConfig()
    sim = ServoAxisSim(config)
    sim.reset(0.0)
    timing = DriveLoopTiming.from_loops({})
    master_lead = SetpointLead(timing, CYCLE_S)
    move = MultiAxisMove([0.0], [0.1], [0.25], [5.0], [200.0], CYCLE_S)
    _, pos, vel, acc = move.sampled()
    mass, fc, fv = config.moving_mass_kg, 20.0, 100.0
    prev_sent = position_m = 0.0
    errors, accel, leads = [], [], []
    for k in range(pos.shape[0] + 20):
        x, v, a = (pos[k, 0], vel[k, 0], acc[k, 0]) if k < pos.shape[0] else (0.1, 0.0, 0.0)
        leads.append(master_lead.step(a))
        sent = x + (leads[-1] if lead else 0.0)
        sent = round(sent * 1e6) / 1e6
        force = mass * a + fv * v + fc * math.tanh(abs(v) / 1e-3) * np.sign(v)
        cmd = AxisCommand.position(sent, (sent - prev_sent) / CYCLE_S, 0.0)
        cmd.force_offset_n = force
        # the target against the position where its cycle starts (the SYNC it applies at)
        errors.append(round(x * 1e6) / 1e6 - position_m)
        accel.append(a)
        position_m = sim.advance(CYCLE_S, cmd).position_m
        prev_sent = sent
    return np.asarray(errors), np.asarray(accel), np.asarray(leads)


def test_lead_removes_the_acceleration_error_of_the_drives_csp_loop() -> None:
    """Without the lead the drive's error is the lead the master's model predicts (towards
    a (T - tau_v) / kp, 27 um at 5 m/s^2), cycle by cycle through the jerk phases, to within
    a few counts; with the lead sent, the error is at the encoder's counts."""
    e_off, a, predicted = _drive_following_error(lead=False)
    e_on, _, _ = _drive_following_error(lead=True)
    steady = np.abs(a) > 4.99  # inside the constant-acceleration phases
    assert steady.sum() > 40
    assert np.max(np.abs(e_off[steady])) > 20e-6
    assert np.max(np.abs(e_off - predicted)) <= 5e-6
    assert np.sqrt(np.mean((e_off - predicted) ** 2)) < 0.15 * np.sqrt(np.mean(e_off**2))
    assert np.max(np.abs(e_on)) <= 2e-6
    assert np.sqrt(np.mean(e_on**2)) < 0.1 * np.sqrt(np.mean(e_off**2))


def test_axis_sends_the_lead_but_measures_against_the_trajectory() -> None:
    ax = Axis(emulated(default_config()).axis("X1"))
    ax.target_m, ax.velocity_m_s, ax.acceleration_m_s2 = 0.1, 0.2, 5.0
    for _ in range(100):
        _, _, counts, _ = ax._setpoint()
    assert counts - 100_000 == round(ax.feedforward.lead.lead_m * 1e6) > 20  # type: ignore[union-attr]
    assert ax._sent[-1] == pytest.approx(0.1)
    ax.set_terms(dataclasses.replace(FeedForwardTerms(), timing=False))
    _, _, counts, _ = ax._setpoint()
    assert counts == 100_000
    ax.hold()
    assert ax.feedforward.lead.lead_m == 0.0  # type: ignore[union-attr]
