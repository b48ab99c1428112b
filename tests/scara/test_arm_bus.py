"""The emulated SCARA over the bus: one coupled arm, not three fixed plants (issue 16, "the machine";
seed-machines.md 3.1 and 3.5; the model in drives/plant/arm.py, its keys in master/machines/scara.toml).

Everything is measured the way the master can: the joint's process sensitivity from the torque
offset (0x60B2) it sends to the following error it reads back (emulator/scara_bus.py), on a slow
constant-velocity move with a multisine on top. Checked against the physics, not against numbers
copied from the file's comment:

1. joint 1's anti-resonance moves with the elbow (3.1: "axis-1 anti-resonance/resonance shift
   with pose"): on a rigid column it is the two-mass formula sqrt(k / (Ia + 2 Ib cos theta2))
   with Ia, Ib from the links' masses and k from the joint's resonance in the file (12 Hz
   stretched, 27 Hz folded); on the file's column it is where the linearised coupled arm puts it;
2. the column mode (3.1: "further modes about 15 Hz (vertical column)") is in the response;
3. the gear error (3.4: "gear inaccuracy ... about 50 um over the whole path"; 3.5: invisible to
   the motor encoders) moves the tool point and not the motors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drives.machine_sim import ArmSim
from drives.node import DriveNode
from drives.plant import arm as A
from emulator.build import build_drives
from emulator.reproduce.scara import inverse
from emulator.scara_bus import (
    FOLDED_RAD,
    STRETCHED_RAD,
    JointResponse,
    identify_joint,
    scara_config,
    tcp_move,
)
from master.config import AxisConfig, MachineConfig

POSES = {"stretched": STRETCHED_RAD, "folded": FOLDED_RAD}

def _arm(drives: dict[str, DriveNode]) -> ArmSim:
    link = drives["J1"].machine
    assert link is not None and isinstance(link.sim, ArmSim)
    return link.sim



def _effect(axis: AxisConfig, name: str) -> dict[str, float]:
    e = axis.plant.effect(name)
    assert e is not None, f"axes.{axis.name}.plant.effects.{name}"
    return dict(e.params)


def two_mass_anti_resonance_hz(config: MachineConfig, theta2_rad: float) -> float:
    """sqrt(k / J_load) of joint 1, from the file's numbers by hand: k from the resonance (free-free
    frequency on the motor and the stretched load inertia), J_load = Ia + 2 Ib cos(theta2) from
    the links (uniform rods, the end-effector a mass at the tip with its roll inertia)."""
    j1, j2, j3 = config.axes
    l1, l2, l3 = (_effect(a, "arm_link") for a in (j1, j2, j3))
    ia = (l1["inertia_kg_m2"] + l1["mass_kg"] * l1["centre_of_mass_m"] ** 2 + l2["inertia_kg_m2"]
          + l2["mass_kg"] * (l1["length_m"] ** 2 + l2["centre_of_mass_m"] ** 2)
          + l3["mass_kg"] * (l1["length_m"] ** 2 + l2["length_m"] ** 2) + l3["inertia_kg_m2"])
    ib = (l2["mass_kg"] * l2["centre_of_mass_m"] + l3["mass_kg"] * l2["length_m"]) * l1["length_m"]
    # the file's plant.mass_kg is the stretched load inertia: the links must agree with it
    assert ia + 2 * ib == pytest.approx(j1.plant.mass_kg, rel=1e-4)
    res = _effect(j1, "resonance")
    gear = 2 * math.pi / (j1.scaling.feed_um * 1e-6)
    jm = float(j1.motor.params["rotor_inertia_kg_m2"]) * gear ** 2
    jl = j1.plant.mass_kg
    k = (2 * math.pi * res["frequency_hz"]) ** 2 * jm * jl / (jm + jl)
    return math.sqrt(k / (ia + 2 * ib * math.cos(theta2_rad))) / (2 * math.pi)


@pytest.fixture(scope="module")
def rigid_column() -> dict[str, JointResponse]:
    cfg = scara_config(without=("column",))
    return {name: identify_joint(cfg, pose_rad=pose, rms_n=8.0, resolution_hz=0.5) for name, pose in POSES.items()}


@pytest.fixture(scope="module")
def shipped() -> dict[str, JointResponse]:
    return {name: identify_joint(pose_rad=pose, rms_n=8.0, resolution_hz=0.5) for name, pose in POSES.items()}


def _modes_hz(config: MachineConfig, pose: tuple[float, ...], clamped: tuple[int, ...]) -> np.ndarray:
    drives = build_drives(config, start_positions_m=dict(zip(config.axis_names, pose, strict=True)))
    return A.linear_modes_hz(_arm(drives).params_flat, np.asarray(pose), clamped_motors=clamped)


def test_the_excitation_keeps_joint_1_sliding(shipped: dict[str, JointResponse],
                                              rigid_column: dict[str, JointResponse]) -> None:
    # friction is a constant only while the joint never stops: the speed dip below the cruise
    for r in (*shipped.values(), *rigid_column.values()):
        assert r.velocity_dip_rad_s < 0.5 * r.cruise_rad_s


def test_joint_1_anti_resonance_follows_the_elbow_as_the_two_mass_formula(
        rigid_column: dict[str, JointResponse]) -> None:
    cfg = scara_config(without=("column",))
    f_stretched = two_mass_anti_resonance_hz(cfg, 0.0)
    f_folded = two_mass_anti_resonance_hz(cfg, FOLDED_RAD[1])
    assert f_stretched == pytest.approx(12.0, abs=0.1)  # the file's header: 12 and 27 Hz
    assert f_folded == pytest.approx(27.0, abs=0.2)
    got_stretched = rigid_column["stretched"].anti_resonance_hz(8.0, 18.0)
    got_folded = rigid_column["folded"].anti_resonance_hz(18.0, 36.0)
    assert got_stretched == pytest.approx(f_stretched, rel=0.05)
    assert got_folded == pytest.approx(f_folded, rel=0.05)
    # the shift itself, sqrt(J stretched / J folded) = 2.25: a fixed plant would give 1
    assert got_folded / got_stretched == pytest.approx(f_folded / f_stretched, rel=0.06)


def test_on_the_column_joint_1_anti_resonance_is_the_coupled_arms(
        shipped: dict[str, JointResponse]) -> None:
    # the zeros of joint 1's response are the arm's modes with motor 1 held; joints 2 and 3 sit
    # under their own loops, between held (all motors clamped) and free (motor 1 only)
    cfg = scara_config()
    for name, band in (("stretched", (8.0, 13.5)), ("folded", (24.0, 36.0))):
        held = _modes_hz(cfg, POSES[name], (0, 1, 2))
        free = _modes_hz(cfg, POSES[name], (0,))
        lo, hi = band
        h = held[(held > lo) & (held < hi)]
        f = free[(free > lo) & (free < hi)]
        assert len(h) == 1 and len(f) == 1, (held, free)
        got = shipped[name].anti_resonance_hz(lo, hi)
        assert min(h[0], f[0]) * 0.97 <= got <= max(h[0], f[0]) * 1.03, (name, got, h, f)
    # and the column moved it off the rigid-base value: folded 27 -> ~29.5 Hz
    assert shipped["folded"].anti_resonance_hz(24.0, 36.0) > 1.05 * two_mass_anti_resonance_hz(
        cfg, FOLDED_RAD[1])


def test_the_column_mode_near_15_hz(shipped: dict[str, JointResponse],
                                    rigid_column: dict[str, JointResponse]) -> None:
    # the column top answers joint 1's torque at the column's mode. Folded, the arm's centre of
    # mass is near the column and joint 1's anti-resonance far above (27 Hz): the mode stands
    # alone at the file's 15 Hz (its sway with the joints held). Stretched, the heavy outstretched
    # arm couples it to joint 1's 12 Hz anti-resonance and the two split (the report's "moving
    # several Hz"); either way the peak is where the linearised arm with motor 1 held has it.
    cfg = scara_config()
    column_hz = 15.0
    for name, lo, hi in (("stretched", 16.0, 20.0), ("folded", 13.5, 16.0)):
        r = shipped[name]
        band = (r.f_hz >= 12.0) & (r.f_hz <= 20.0)
        mag = np.linalg.norm(np.abs(r.column), axis=1)
        peak_hz = float(r.f_hz[band][np.argmax(mag[band])])
        # the coupled mode, joints 2 and 3 held or free (the sway along the arm, exactly the
        # column's 15 Hz in the linearised arm, is not excited by joint 1: left out)
        modes = np.r_[_modes_hz(cfg, POSES[name], (0, 1, 2)), _modes_hz(cfg, POSES[name], (0,))]
        coupled = modes[(modes > lo) & (modes < hi) & (np.abs(modes - column_hz) > 0.1)]
        assert len(coupled) == 2, (name, modes)
        assert coupled.min() - 0.5 <= peak_hz <= coupled.max() + 0.5, (name, peak_hz, coupled)
        if name == "folded":
            assert peak_hz == pytest.approx(column_hz, abs=1.0)
        assert np.max(np.abs(rigid_column[name].column)) == 0.0  # a rigid base does not sway
    # and it is in joint 1's motor-side response (what the report's FRF of axis 1 showed): folded,
    # a notch where the coupled arm with motor 1 held has its column mode, absent on a rigid base
    modes = np.r_[_modes_hz(cfg, FOLDED_RAD, (0, 1, 2)), _modes_hz(cfg, FOLDED_RAD, (0,))]
    column = modes[(modes > 13.0) & (modes < 16.0)]
    ratio = np.abs(shipped["folded"].ps / rigid_column["folded"].ps)
    f = shipped["folded"].f_hz
    near = (f > 12.0) & (f < 17.0)
    f_dip = f[near][np.argmin(ratio[near])]
    assert column.min() - 0.5 <= f_dip <= column.max() + 0.5, (f_dip, column)
    # a weak feature (folded, the arm's centre of mass is close to the column: ~7 %), yet some
    # ten times what the measurement scatters by away from it
    swing = float(ratio[near].max() - ratio[near].min())
    away = (f > 4.0) & (f < 10.0)  # below both modes the column changes nothing
    scatter = float(np.max(np.abs(ratio[away] - 1.0)))
    assert swing > 0.05 and scatter < 0.01 and swing > 5 * scatter, (swing, scatter)


# ------------------------------------------------------------------------------------------------
# 3. the gear error: at the tool point, not on the motor encoders
# ------------------------------------------------------------------------------------------------
def _line_poses() -> tuple[tuple[float, ...], dict[str, float]]:
    """The outer part of the report's line (3.3), where the arm's reach makes the most of the
    gear error, in joint space: the tool point from (0, 0.685) back to (0, 0.66) m."""
    t1, t2, t3 = inverse(np.array([0.0, 0.0]), np.array([0.685, 0.66]))
    start = (float(t1[0]), float(t2[0]), float(t3[0]))
    return start, {"J1": float(t1[1] - t1[0]), "J2": float(t2[1] - t2[0]), "J3": float(t3[1] - t3[0])}


def _tip_from(joints: np.ndarray) -> np.ndarray:
    phi1 = joints[:, 0]
    phi2 = joints[:, 0] + joints[:, 1]
    return np.stack([0.35 * (np.cos(phi1) + np.cos(phi2)), 0.35 * (np.sin(phi1) + np.sin(phi2))], axis=1)


def test_the_gear_error_moves_the_tool_point_not_the_motor_encoders() -> None:
    # slowly (0.08 rad/s: the error's own frequency, 2 N v / 2 pi, stays below the arm's modes),
    # so that the tool point shows the gear's geometry; fast, it rings the arm (the report's
    # "vibration proportional to motor speed", 3.2)
    start, targets = _line_poses()
    with_gear = tcp_move(pose_rad=start, targets_rad=targets, v_max=0.08)
    perfect = tcp_move(scara_config(without=("gear_error",)), pose_rad=start, targets_rad=targets,
                       v_max=0.08)
    n = min(len(with_gear.tcp_m), len(perfect.tcp_m))
    d_tcp = with_gear.tcp_m[:n] - perfect.tcp_m[:n]
    d_motor_tip = _tip_from(with_gear.motors_rad[:n]) - _tip_from(perfect.motors_rad[:n])
    tcp_um = float(np.max(np.linalg.norm(d_tcp, axis=1))) * 1e6
    motor_um = float(np.max(np.linalg.norm(d_motor_tip, axis=1))) * 1e6
    # about 50 um at the tip (3.4), on the load side only: the motors go where they are told
    assert 30.0 < tcp_um < 80.0, tcp_um
    assert motor_um < 0.2 * tcp_um, (motor_um, tcp_um)
    # and it is the gear's law: the links lag the motors by A sin(2 N theta_m + phase)
    cfg = scara_config()
    amp, gear, phase = [], [], []
    for ax in cfg.axes[:2]:
        ge = _effect(ax, "gear_error")
        amp.append(ge["amplitude_m"])
        gear.append(ge["cycles_per_motor_turn"] * 2 * math.pi / (ax.scaling.feed_um * 1e-6))
        phase.append(ge["phase_rad"])
    qm = with_gear.motors_rad[:n]
    e = np.stack([amp[j] * np.sin(gear[j] * qm[:, j] + phase[j]) for j in range(2)], axis=1)
    joints = with_gear.motors_rad[:n, :2]
    predicted = _tip_from(joints - e) - _tip_from(joints)
    slope = float(np.sum(predicted * d_tcp) / np.sum(predicted * predicted))
    assert slope == pytest.approx(1.0, abs=0.15)
