"""The SCARA ILC report, reproduced on the model of its three joints (seed-machines.md 3).

The PID / feed-forward / ILC rows run on the sampled MODEL of the joints, not over the bus. The
``bus.*`` rows run the same line over the emulated bus on the coupled arm of the machine file
(drives/plant/arm.py: joint 1's inertia by the pose, the column, the gear error), with the
drives' own loops and the master's feed-forward (``servonet learn --config
master/machines/scara.toml`` runs the master's ILC on that arm). The model, from
``master/machines/scara.toml``:

- each joint a two-mass system in link units (rad, N m): the motor side ``J_m = N^2 J_rotor``
  with the friction (static via Stribeck, Coulomb, viscous: lumped at the motor, as the report
  has it), the spring ``k`` and damping of the gear to the load ``J_l``; joint 1's load inertia
  follows the elbow, ``J_l1 = Ia + 2 Ib cos(theta2)`` (stretched: the file's value; folded: 5x
  lighter), so its resonance moves with the pose; ``k`` from the file's free-free frequency;
- the gear error: the load angle is off by ``A sin(2 phi_m)`` (the Harmonic Drive's two
  transmission-error cycles per wave-generator turn), in the load only: the motor encoders
  cannot see it (about 50 um at the tip);
- the 1/49 coupling of joint 3 into joint 2's motor (phi2 = N22 theta2 + N23 theta3);
- the motor encoders: 8192 increments per motor turn (the file's scaling).

The column mode (~15 Hz, a vertical-column motion the planar model has no degree of freedom
for) is left out.

The move (3.3): the tool point along the straight line x = 0 from y = 0.11 to 0.685 m and back,
a third-degree (cubic) time law at ``speed_mm_s`` peak, by the inverse kinematics (elbow branch,
the end-effector keeping its orientation), 0.3 s at rest before, between and after.

Controllers, at 1 kHz: per joint a PID with a first-order low-pass on its output, placed on the
rigid stretched-pose inertia for the report's 9 / 30 / 40 Hz bandwidths (crossover = kd / J);
the feed-forward: the rigid inverse model (inertia by the pose) and the nominal Coulomb + viscous
friction (not the Stribeck part, not the flexibility); the ILC (:mod:`master.learning`) on top
of both: L the ZPETC inverse of joint j's process sensitivity at the STRETCHED pose, Q 7th order
at 9 Hz (joint 1), 3rd order at 80 Hz (joints 2, 3), learning factor 0.6, 8 trials. The
convergence norm of joint 1 is the worst over three poses (stretched, right angle, folded).

The encoder error is the motor encoder's: (motor reference - motor encoder), mrad at the motor.
The TCP (straight-line) error is the tool point's distance from the line x = 0, from the true
load angles (gear error and deflection included), as the report's inductive sensor along its
straight edge measured it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emulator.machine_file import load_machine
from emulator.reproduce.rows import Row
from master.config import AxisConfig, MachineConfig, shipped_machine_path
from master.learning import AxisLearning, LearningSettings, ProcessSensitivity

MACHINE_FILE = "scara.toml"
PERIOD_S = 1e-3
SUBSTEPS = 10
L1_M = L2_M = 0.35
#: The arm's masses (not in the report; scara.toml's comment): Ia, Ib of joint 1's load inertia
#: Ia + 2 Ib cos(theta2) are scaled so that the stretched value is the file's.
ARM_IA_KG_M2 = 1.928333
ARM_IB_KG_M2 = 0.67375
N23 = 1.0 / 49.0
#: Gear (transmission) error amplitudes at the link, rad: about 50 um at the tip together.
GEAR_ERROR_RAD = (40e-6, 60e-6, 0.0)
GEAR_ERROR_CYCLES_PER_MOTOR_TURN = 2.0
BANDWIDTH_HZ = (9.0, 30.0, 40.0)
LOWPASS_FACTOR = 5.0  # the PID's output low-pass, x its bandwidth
Q_FILTERS = ((9.0, 7), (80.0, 3), (80.0, 3))
LEARNING_FACTOR = 0.6  # the report gives none; 0.5-1 suggested (3.5); at 1 joint 3 winds up on its stiction at the end of the record
TRIALS = 8
SPEED_MM_S = 200.0
Y_START_M, Y_END_M = 0.11, 0.685
DWELL_S = 0.3
FRICTION_SIGN_EPS_RAD_S = 2e-3  # smooth sign of the friction in the simulation
ENCODER_INCREMENTS = 16384

#: (published, unit, note)
PUBLISHED: dict[str, tuple[float | None, str, str]] = {
    "tcp_error_max_mm.pid": (0.50, "mm", "3.4: PID only"),
    "tcp_error_max_mm.feedforward": (0.25, "mm", "3.4: PID + friction and inverse-model feed-forward"),
    "tcp_error_max_mm.ilc": (0.20, "mm", "3.4: PID + ILC, spec +/-0.2 mm"),
    "tcp_error_max_mm.gear_error_only": (0.05, "mm", "3.4: the ~50 um gear inaccuracy leaves"),
    "ilc.encoder_error_max_mrad.axis2": (2.5, "mrad", "3.4: axes 2/3 at the motor after ~5 trials"),
    "ilc.encoder_error_max_mrad.axis3": (2.0, "mrad", "3.4"),
}


@dataclass(frozen=True)
class Joint:
    """One joint in link units: gear ratio, motor-side and stretched load inertia (kg m^2), the
    gear's stiffness (N m/rad) and damping (N m s/rad), motor-side friction (N m, rad/s)."""

    name: str
    gear: float
    jm: float
    jl: float
    k: float
    c: float
    fc: float
    dfs: float
    vs: float
    fv: float


def default_scara_config() -> MachineConfig:
    return load_machine(shipped_machine_path(MACHINE_FILE))


def _effect(axis: AxisConfig, name: str) -> dict[str, float]:
    for e in axis.plant.effects:
        if e.name == name:
            return dict(e.params)
    return {}


def joints_from_machine(config: MachineConfig) -> list[Joint]:
    if len(config.axes) != 3:
        raise ValueError(f"axes: the SCARA model needs three joints, the file has {len(config.axes)}")
    out = []
    for ax in config.axes:
        sc = ax.scaling
        gear = 2 * math.pi / (sc.feed_um * 1e-6 / sc.feed_shaft_revolutions)
        rotor = float(ax.motor.params.get("rotor_inertia_kg_m2", 0.0))
        if not rotor > 0.0:
            raise ValueError(f"axes.{ax.name}.motor.rotor_inertia_kg_m2 must be positive")
        jm = rotor * gear ** 2
        jl = ax.plant.mass_kg
        res = _effect(ax, "resonance")
        if "frequency_hz" not in res:
            raise ValueError(f"axes.{ax.name}.plant.effects.resonance: the joint's two-mass mode is needed")
        wr = 2 * math.pi * res["frequency_hz"]
        mu = jm * jl / (jm + jl)
        k = wr ** 2 * mu
        c = 2 * res.get("damping_ratio", 0.05) * math.sqrt(k * mu)
        st = _effect(ax, "stribeck_friction")
        out.append(Joint(ax.name, gear, jm, jl, k, c, _effect(ax, "coulomb_friction").get("fc_n", 0.0),
                         st.get("dfs_n", 0.0), st.get("vs_m_s", 0.01),
                         _effect(ax, "viscous_friction").get("fv_n_s_m", 0.0)))
    return out


def load_inertia(joints: list[Joint], theta2: float) -> list[float]:
    """Each joint's load inertia at the elbow angle ``theta2`` (joint 1 pose-dependent)."""
    scale = joints[0].jl / (ARM_IA_KG_M2 + 2 * ARM_IB_KG_M2)
    return [scale * (ARM_IA_KG_M2 + 2 * ARM_IB_KG_M2 * math.cos(theta2)), joints[1].jl, joints[2].jl]


# ---------------------------------------------------------------------------------------------
# kinematics and the move
# ---------------------------------------------------------------------------------------------
def forward(theta1: np.ndarray, theta2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (L1_M * np.cos(theta1) + L2_M * np.cos(theta1 + theta2),
            L1_M * np.sin(theta1) + L2_M * np.sin(theta1 + theta2))


def inverse(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elbow branch (theta2 > 0); the end-effector keeps its roll R = pi/2 - (t1 + t2 + t3) = 0."""
    c2 = (x ** 2 + y ** 2 - L1_M ** 2 - L2_M ** 2) / (2 * L1_M * L2_M)
    if np.any(np.abs(c2) > 1.0):
        raise ValueError("the path leaves the arm's workspace")
    t2 = np.arccos(c2)
    t1 = np.arctan2(y, x) - np.arctan2(L2_M * np.sin(t2), L1_M + L2_M * np.cos(t2))
    t3 = math.pi / 2 - t1 - t2
    return t1, t2, t3


def straight_line(speed_mm_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) of the tool point: cubic out and back, peak speed ``speed_mm_s``, dwells."""
    if not speed_mm_s > 0.0:
        raise ValueError(f"speed_mm_s ({speed_mm_s}) must be positive")
    dist = Y_END_M - Y_START_M
    leg_s = 1.5 * dist / (speed_mm_s * 1e-3)  # the cubic's peak velocity is 1.5 x the mean
    n_leg = round(leg_s / PERIOD_S)
    n_dwell = round(DWELL_S / PERIOD_S)
    tau = np.arange(n_leg + 1) / n_leg
    s = 3 * tau ** 2 - 2 * tau ** 3
    y = np.r_[np.full(n_dwell, Y_START_M), Y_START_M + dist * s, np.full(n_dwell, Y_END_M),
              Y_END_M - dist * s, np.full(n_dwell, Y_START_M)]
    return np.arange(len(y)) * PERIOD_S, y


def references(speed_mm_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(theta_ref (3, n) the link angles, qm_ref (3, n) the motor angles in link units)."""
    _, y = straight_line(speed_mm_s)
    t1, t2, t3 = inverse(np.zeros_like(y), y)
    theta = np.vstack([t1, t2, t3])
    qm = theta.copy()
    qm[1] = t2 + (N23 / (3621 / 23)) * t3  # motor 2 also turns with joint 3 (phi2 = N22 t2 + N23 t3)
    return theta, qm


# ---------------------------------------------------------------------------------------------
# the controllers and the sampled model
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pid:
    kp: float
    ki: float
    kd: float
    lowpass_alpha: float


def place_pid(joint: Joint, bandwidth_hz: float) -> Pid:
    """Triple pole at -w0 on the rigid stretched inertia, w0 = 2 pi bw / 3 (crossover kd/J =
    the bandwidth); output low-pass at ``LOWPASS_FACTOR`` x the bandwidth."""
    j = joint.jm + joint.jl
    w0 = 2 * math.pi * bandwidth_hz / 3.0
    alpha = 1.0 - math.exp(-2 * math.pi * LOWPASS_FACTOR * bandwidth_hz * PERIOD_S)
    return Pid(3 * j * w0 ** 2, j * w0 ** 3, 3 * j * w0, alpha)


def process_sensitivity(joint: Joint, pid: Pid, jl: float) -> ProcessSensitivity:
    """PS = P / (1 + P C) at the motor encoder: the two-mass motor side with viscous friction,
    sampled with a hold, and the discrete PID + low-pass; table force in N m -> rad."""
    jm, k, c, fv = joint.jm, joint.k, joint.c, joint.fv
    # H1 = (jl s^2 + c s + k) / (s (jm jl s^3 + ((jm + jl) c + fv jl) s^2 + ((jm + jl) k + fv c) s + fv k))
    num_s = [jl, c, k]
    den_s = np.polymul([1.0, 0.0], [jm * jl, (jm + jl) * c + fv * jl, (jm + jl) * k + fv * c, fv * k])
    p = ProcessSensitivity.from_continuous(num_s, den_s, PERIOD_S)
    h = PERIOD_S
    # C = alpha [kp (1 - z^-1) + ki h + kd (1 - z^-1)^2 / h] / ((1 - z^-1)(1 - (1 - alpha) z^-1))
    d1 = np.array([1.0, -1.0])
    bc = pid.lowpass_alpha * (np.r_[pid.kp * d1, 0.0] + np.array([pid.ki * h, 0.0, 0.0])
                              + pid.kd / h * np.polymul(d1, d1))
    ac = np.polymul(d1, [1.0, -(1.0 - pid.lowpass_alpha)])
    num = np.polymul(p.num, ac)
    den = _polyadd(np.polymul(p.den, ac), np.polymul(p.num, bc))
    return ProcessSensitivity(num / den[0], den / den[0], PERIOD_S)


def _polyadd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum of two polynomials in z^-1 (aligned at z^0, not at the highest power)."""
    n = max(len(a), len(b))
    return np.r_[a, np.zeros(n - len(a))] + np.r_[b, np.zeros(n - len(b))]


@dataclass
class Run:
    """One trial: the encoder error (3, n) in link rad, the TCP x error (n,) m, the torque (3, n)."""

    encoder_error: np.ndarray
    tcp_error_m: np.ndarray
    torque: np.ndarray

    def encoder_max_mrad(self, joints: list[Joint]) -> list[float]:
        return [float(np.max(np.abs(self.encoder_error[j])) * joints[j].gear * 1e3) for j in range(3)]


def simulate(joints: list[Joint], pids: list[Pid], qm_ref: np.ndarray, feedforward: np.ndarray,
             *, gear_error: bool = True, controlled: bool = True,
             motion: tuple[np.ndarray, np.ndarray] | None = None) -> Run:
    """The three joints under their PIDs plus ``feedforward`` (3, n) N m, at 1 kHz with
    ``SUBSTEPS`` plant steps per sample. ``controlled`` false: the joints follow the reference
    exactly (the gear error alone, for the floor row)."""
    n = qm_ref.shape[1]
    if not controlled:
        qm = qm_ref.copy()
        theta = qm.copy()
        theta[1] = qm[1] - (N23 / joints[1].gear) * qm[2]
        if gear_error:
            theta += _gear(joints, qm)
        x, _ = forward(theta[0], theta[1])
        return Run(np.zeros_like(qm), x, np.zeros_like(qm))
    jm = np.array([j.jm for j in joints])
    k = np.array([j.k for j in joints])
    c = np.array([j.c for j in joints])
    fc = np.array([j.fc for j in joints])
    dfs = np.array([j.dfs for j in joints])
    vs = np.array([j.vs for j in joints])
    fv = np.array([j.fv for j in joints])
    counts = np.array([ENCODER_INCREMENTS * j.gear / (2 * math.pi) for j in joints])
    kp = np.array([p.kp for p in pids])
    ki = np.array([p.ki for p in pids])
    kd = np.array([p.kd for p in pids])
    al = np.array([p.lowpass_alpha for p in pids])
    scale = joints[0].jl / (ARM_IA_KG_M2 + 2 * ARM_IB_KG_M2)
    jl_fixed = np.array([joints[0].jl, joints[1].jl, joints[2].jl])
    qm = qm_ref[:, 0].copy()
    ql = qm.copy()
    # start at rest, the springs relaxed
    vm = np.zeros(3)
    vl = np.zeros(3)
    integ = np.zeros(3)
    e_prev = np.zeros(3)
    u_lp = np.zeros(3)
    h = PERIOD_S / SUBSTEPS
    err = np.zeros((3, n))
    qm_log = np.zeros((3, n))
    ql_log = np.zeros((3, n))
    tq = np.zeros((3, n))
    eps = FRICTION_SIGN_EPS_RAD_S
    for i in range(n):
        meas = np.round(qm * counts) / counts
        e = qm_ref[:, i] - meas
        integ += e * PERIOD_S
        u_pid = kp * e + ki * integ + kd * (e - e_prev) / PERIOD_S
        e_prev = e
        u_lp += al * (u_pid - u_lp)
        u = u_lp + feedforward[:, i]
        err[:, i] = e
        tq[:, i] = u
        theta2 = ql[1] - (N23 / joints[1].gear) * ql[2]
        jl = jl_fixed.copy()
        jl[0] = scale * (ARM_IA_KG_M2 + 2 * ARM_IB_KG_M2 * math.cos(theta2))
        for _ in range(SUBSTEPS):
            fr = (fc + dfs * np.exp(-(vm / vs) ** 2)) * np.tanh(vm / eps) + fv * vm
            spring = k * (qm - ql) + c * (vm - vl)
            vm += (u - fr - spring) / jm * h
            vl += spring / jl * h
            qm += vm * h
            ql += vl * h
        qm_log[:, i] = qm
        ql_log[:, i] = ql
    theta = ql_log.copy()
    theta[1] = ql_log[1] - (N23 / joints[1].gear) * ql_log[2]
    if gear_error:
        theta += _gear(joints, qm_log)
    x, _ = forward(theta[0], theta[1])
    return Run(err, x, tq)


def _gear(joints: list[Joint], qm: np.ndarray) -> np.ndarray:
    """The transmission error at each link: A sin(2 phi_motor), phi_motor = N qm."""
    out = np.zeros_like(qm)
    for j, jt in enumerate(joints):
        out[j] = GEAR_ERROR_RAD[j] * np.sin(GEAR_ERROR_CYCLES_PER_MOTOR_TURN * jt.gear * qm[j] + 0.7 * j)
    return out


def inverse_model_feedforward(joints: list[Joint], theta_ref: np.ndarray, qm_ref: np.ndarray) -> np.ndarray:
    """Rigid inverse model (inertia by the reference pose) and nominal Coulomb + viscous
    friction at the reference speed (the feed-forward of the report's earlier work)."""
    v = np.gradient(qm_ref, PERIOD_S, axis=1)
    a = np.gradient(v, PERIOD_S, axis=1)
    scale = joints[0].jl / (ARM_IA_KG_M2 + 2 * ARM_IB_KG_M2)
    jl1 = scale * (ARM_IA_KG_M2 + 2 * ARM_IB_KG_M2 * np.cos(theta_ref[1]))
    out = np.zeros_like(qm_ref)
    for j, jt in enumerate(joints):
        inertia = jt.jm + (jl1 if j == 0 else jt.jl)
        out[j] = inertia * a[j] + jt.fc * np.tanh(v[j] / FRICTION_SIGN_EPS_RAD_S) + jt.fv * v[j]
    return out


# ---------------------------------------------------------------------------------------------
# the reproduction
# ---------------------------------------------------------------------------------------------
@dataclass
class ScaraReproduction:
    rows: list[Row]
    joints: list[Joint]
    pid: Run
    feedforward: Run
    ilc: list[Run]
    norms: list[float]
    encoder_max_mrad_by_trial: list[list[float]] = field(default_factory=list)
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))


def learners(joints: list[Joint], pids: list[Pid]) -> list[AxisLearning]:
    """L at the stretched pose; joint 1's norm checked at stretched, right-angle and folded."""
    out = []
    for j, (jt, pid) in enumerate(zip(joints, pids, strict=True)):
        q_hz, order = Q_FILTERS[j]
        model = process_sensitivity(jt, pid, jt.jl)
        checks = [model]
        if j == 0:
            checks = [process_sensitivity(jt, pid, load_inertia(joints, t2)[0])
                      for t2 in (0.0, math.pi / 2, math.radians(162.0))]
        out.append(AxisLearning(f"axis{j + 1}", model, LearningSettings(q_hz, order, LEARNING_FACTOR),
                                check_models=checks))
    return out


def reproduce_scara(config: MachineConfig | None = None, *, trials: int = TRIALS,
                    speed_mm_s: float = SPEED_MM_S, bus: bool = True) -> ScaraReproduction:
    """The joint model's rows; with ``bus`` also the same line over the emulated bus on the
    coupled arm (:func:`emulator.scara_bus.line_over_bus`, about 10 s of simulation): the
    ``bus.*`` rows."""
    if trials < 1:
        raise ValueError(f"trials ({trials}) must be at least 1")
    cfg = config or default_scara_config()
    joints = joints_from_machine(cfg)
    pids = [place_pid(j, bw) for j, bw in zip(joints, BANDWIDTH_HZ, strict=True)]
    theta_ref, qm_ref = references(speed_mm_s)
    zero = np.zeros_like(qm_ref)
    pid_run = simulate(joints, pids, qm_ref, zero)
    ff = inverse_model_feedforward(joints, theta_ref, qm_ref)
    ff_run = simulate(joints, pids, qm_ref, ff)
    gear_only = simulate(joints, pids, qm_ref, zero, controlled=False)
    lrs = learners(joints, pids)
    norms = [lr.check() for lr in lrs]
    table = np.zeros_like(qm_ref)
    runs: list[Run] = []
    for k in range(trials):
        run = ff_run if k == 0 else simulate(joints, pids, qm_ref, ff + table)
        runs.append(run)
        table = np.vstack([lrs[j].update(table[j], run.encoder_error[j]) for j in range(3)])
    by_trial = [r.encoder_max_mrad(joints) for r in runs]
    pid_max = pid_run.encoder_max_mrad(joints)
    last = by_trial[-1]
    rows: list[Row] = []
    conditions = speed_mm_s == SPEED_MM_S

    def row(key: str, value: float, unit: str, note: str = "") -> None:
        pub, _, pnote = PUBLISHED.get(key, (None, unit, ""))
        rows.append(Row(key, pub if conditions else None, value, unit, note or pnote))

    for j in range(3):
        row(f"pid.encoder_error_max_mrad.axis{j + 1}", pid_max[j], "mrad", "at the motor, PID alone")
    for j in range(3):
        row(f"ilc.encoder_error_max_mrad.axis{j + 1}", last[j], "mrad", f"after trial {trials}")
    for j in range(3):
        row(f"ilc.encoder_error_reduction.axis{j + 1}", pid_max[j] / max(last[j], 1e-12), "x",
            "PID / ILC; 3.4: 10 to 25 x")
    for j in range(3):
        row(f"ilc.convergence_norm.axis{j + 1}", norms[j], "1",
            "max over stretched, right-angle, folded" if j == 0 else "")
    for key, run in (("pid", pid_run), ("feedforward", ff_run), ("ilc", runs[-1])):
        row(f"tcp_error_max_mm.{key}", float(np.max(np.abs(run.tcp_error_m))) * 1e3, "mm")
    row("tcp_error_max_mm.gear_error_only", float(np.max(np.abs(gear_only.tcp_error_m))) * 1e3, "mm",
        "the joints on their references: the gear error alone")
    if bus:
        rows += bus_rows(cfg, speed_mm_s, joints)
    t, _ = straight_line(speed_mm_s)
    return ScaraReproduction(rows, joints, pid_run, ff_run, runs, norms, by_trial, t)


def bus_rows(config: MachineConfig, speed_mm_s: float, joints: list[Joint]) -> list[Row]:
    """The line over the bus on the coupled arm (pose-dependent joint 1, the column, the gear
    error; drives/plant/arm.py): the drives' own cascades on the motor encoders with the
    master's feed-forward (velocity, acceleration, friction of the file), no learning. Not the
    report's controller (its PID and feed-forward ran in the dSPACE), so no published figure."""
    from emulator.scara_bus import line_over_bus

    rec = line_over_bus(config, speed_mm_s=speed_mm_s)
    note = "over the bus, coupled arm; drive cascade + master feed-forward (the report: PID + FF 0.25 mm)"
    out = [Row("bus.tcp_error_max_mm.drive_feedforward", None, rec.tcp_error_max_m * 1e3, "mm", note)]
    for j, jt in enumerate(joints):
        out.append(Row(f"bus.encoder_error_max_mrad.axis{j + 1}", None,
                       float(np.max(np.abs(rec.following_error_rad[:, j]))) * jt.gear * 1e3, "mrad",
                       "over the bus: the master's following error, at the motor"))
    return out


def plot_scara(result: ScaraReproduction, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.t_s
    fig, ax = plt.subplots(5, 1, figsize=(9, 13))
    for j in range(3):
        g = result.joints[j].gear * 1e3
        ax[j].plot(t, result.pid.encoder_error[j] * g, label="PID")
        ax[j].plot(t, result.ilc[-1].encoder_error[j] * g, label=f"ILC trial {len(result.ilc)}")
        ax[j].set_ylabel(f"axis {j + 1} encoder error (mrad)")
        ax[j].legend(loc="upper right")
    by = np.array(result.encoder_max_mrad_by_trial)
    for j in range(3):
        ax[3].semilogy(range(1, len(by) + 1), by[:, j], "o-", label=f"axis {j + 1}")
    ax[3].set_xlabel("trial")
    ax[3].set_ylabel("max encoder error (mrad)")
    ax[3].legend()
    for name, run in (("PID", result.pid), ("feed-forward", result.feedforward), ("ILC", result.ilc[-1])):
        ax[4].plot(t, run.tcp_error_m * 1e3, label=name)
    ax[4].axhline(0.2, color="k", ls=":")
    ax[4].axhline(-0.2, color="k", ls=":")
    ax[4].set_xlabel("t (s)")
    ax[4].set_ylabel("TCP straight-line error (mm)")
    ax[4].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

