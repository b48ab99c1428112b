"""The SCARA over the bus: its joints' frequency response and its tool point, as the master sees them.

The emulated SCARA of ``master/machines/scara.toml`` is one coupled arm
(:class:`drives.machine_sim.ArmSim`, mechanics in :mod:`drives.plant.arm`): joint 1's load
inertia follows the elbow, the column sways at ~15 Hz, the gears have a transmission error the
motor encoders cannot see. This module measures it the way a commissioning engineer would, with
the master on the emulated CAN bus and nothing else:

- :func:`identify_joint`: the process sensitivity ``PS = P / (1 + P C)`` of one joint, from the
  torque offset the master sends (0x60B2, one entry per cycle in step with the set-point) to the
  following error it reads back (motor encoder), with a periodic multisine on top of a slow
  constant-velocity move (the joint keeps sliding, so its Coulomb friction is a constant and the
  response linear; the report's FRFs lost coherence below 5 Hz to friction, 3.1). The zeros of
  ``PS`` are those of ``P``: the anti-resonances, the arm's modes with that motor held.
- :func:`tcp_move`: a joint move with the arm's truth (the tool point, the column, the joint and
  motor angles) sampled every bus cycle, for the gear error at the tool point.

Poses are physical joint angles (rad); the master homes where the arm stands (method 37), so
its coordinates are offsets from the start pose.
"""

from __future__ import annotations

import asyncio
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from drives.machine_sim import ArmSim, ArmTruth
from emulator.bench import Bench, make_bench
from emulator.machine_file import ARM_EFFECTS, load_machine, parse_machine
from master.config import MachineConfig, shipped_machine_path
from master.learning import ForceTable

MACHINE_FILE = "scara.toml"
#: Stretched and folded poses (joint 2 at 0 and at 162 deg, the start of the report's move).
STRETCHED_RAD = (0.0, 0.0, 0.0)
FOLDED_RAD = (0.0, math.radians(162.0), 0.0)


def scara_config(*, without: Sequence[str] = ()) -> MachineConfig:
    """The shipped SCARA, checked whole; ``without`` drops parts of its arm from every axis
    (``"column"``: a rigid base, ``"gear_error"``: perfect gears), to see what each does."""
    path = shipped_machine_path(MACHINE_FILE)
    if not without:
        return load_machine(path)
    with path.open("rb") as fh:
        data = tomllib.load(fh)
    for axis in data["axes"].values():
        effects = axis.get("plant", {}).get("effects", {})
        for name in without:
            if name not in ARM_EFFECTS:
                raise ValueError(f"without: {name!r} is not a part of the arm ({', '.join(ARM_EFFECTS)})")
            effects.pop(name, None)
    return parse_machine(data, f"{path} without {', '.join(without)}")


def arm_of(bench: Bench) -> ArmSim:
    """The arm mechanics behind a bench's drives (the emulator's side, not the master's)."""
    for drive in bench.drives.values():
        link = drive.machine
        if link is not None and isinstance(link.sim, ArmSim):
            return link.sim
    raise ValueError("the machine has no arm (no axis with arm_link)")


def scara_bench(config: MachineConfig | None = None,
                pose_rad: Sequence[float] = STRETCHED_RAD) -> Bench:
    cfg = config or scara_config()
    names = [a.name for a in cfg.axes]
    if len(pose_rad) != len(names):
        raise ValueError(f"pose_rad: {len(names)} joint angles ({', '.join(names)}), got {len(pose_rad)}")
    return make_bench(cfg, start_positions_m=dict(zip(names, map(float, pose_rad), strict=True)))


def multisine(f_hz: np.ndarray, period_n: int, cycle_s: float, rms: float) -> np.ndarray:
    """One period of a Schroeder-phased multisine on the lines ``f_hz`` (whole periods of the
    record), scaled to ``rms``: a flat spectrum with a low crest factor."""
    t = np.arange(period_n) * cycle_s
    k = np.arange(1, len(f_hz) + 1)
    phases = -np.pi * k * (k - 1) / len(f_hz)
    x = np.sum(np.cos(2 * np.pi * np.outer(f_hz, t) + phases[:, None]), axis=0)
    return np.asarray(rms * x / np.sqrt(np.mean(x ** 2)))


@dataclass
class JointResponse:
    """``ps[i]``: the joint's process sensitivity at ``f_hz[i]``, rad per N m (link units);
    ``velocity_dip_rad_s``: how far the excitation pulled the joint's speed below the cruise
    (it must stay below ``cruise_rad_s`` for the friction to stay constant)."""

    joint: str
    pose_rad: tuple[float, ...]
    f_hz: np.ndarray
    ps: np.ndarray
    cruise_rad_s: float
    velocity_dip_rad_s: float
    #: the column's response (x_b, y_b), m per N m, on the same lines
    column: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), complex))

    def anti_resonance_hz(self, lo_hz: float, hi_hz: float) -> float:
        """The deepest minimum of |PS| in [lo, hi] against the band's trend (a straight line
        through log |PS| over log f: the loops' own slope), refined by a parabola."""
        idx = np.flatnonzero((self.f_hz >= lo_hz) & (self.f_hz <= hi_hz))
        if len(idx) < 3:
            raise ValueError(f"fewer than 3 lines in {lo_hz}..{hi_hz} Hz")
        lf = np.log(self.f_hz)
        mag = np.log(np.abs(self.ps))
        slope, icpt = np.polyfit(lf[idx], mag[idx], 1)
        mag = mag - (slope * lf + icpt)
        i = int(idx[np.argmin(mag[idx])])
        i = min(max(i, 1), len(mag) - 2)
        a, b, c = mag[i - 1], mag[i], mag[i + 1]
        shift = 0.5 * (a - c) / (a - 2 * b + c)
        return float(self.f_hz[i] + shift * (self.f_hz[i + 1] - self.f_hz[i]))


def identify_joint(config: MachineConfig | None = None, *, joint: str = "J1",
                   pose_rad: Sequence[float] = STRETCHED_RAD, f_lo_hz: float = 3.0,
                   f_hi_hz: float = 40.0, resolution_hz: float = 0.25, periods: int = 1,
                   lead_in_s: float = 1.0, cruise_rad_s: float = 0.05,
                   rms_n: float = 2.0) -> JointResponse:
    """``PS`` of ``joint`` at ``pose_rad`` over the bus (see the module docstring).

    The multisine has a line every ``resolution_hz`` in [f_lo, f_hi] (its period is
    1 / resolution_hz); it is played ``lead_in_s`` into its period first (the transient, not
    analysed), then ``periods`` whole periods, while the joint cruises at ``cruise_rad_s``. The
    cruise is chosen so that the gear error's own frequency (``2 N v / 2 pi``, 2.6 Hz on joint 1
    at 0.05 rad/s) lies below the band.
    """
    cfg = config or scara_config()
    bench = scara_bench(cfg, pose_rad)
    m = bench.master
    arm = arm_of(bench)
    cycle_s = cfg.cycle_s
    period_n = round(1.0 / (resolution_hz * cycle_s))
    lines = np.arange(math.ceil(f_lo_hz / resolution_hz), math.floor(f_hi_hz / resolution_hz) + 1)
    f_hz = lines * resolution_hz
    one = multisine(f_hz, period_n, cycle_s, rms_n)
    lead_n = round(lead_in_s / cycle_s)
    table = np.r_[one[period_n - lead_n:], np.tile(one, periods)] if lead_n else np.tile(one, periods)
    player = ForceTable(table)
    column: list[tuple[float, float]] = []
    total_s = len(table) * cycle_s

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        ax = m.axes[joint]
        start = ax.position_m
        move = asyncio.ensure_future(m.move({joint: start + cruise_rad_s * (total_s + 1.5)},
                                            v_max=cruise_rad_s))
        await m.wait_for_cycles(round(0.5 / cycle_s))  # at the cruise speed

        def sample() -> bool:
            truth: ArmTruth = arm.truth()
            column.append(truth.column_m)
            return player.index > len(table)

        ax.force_table = player
        try:
            await m.wait_cycles(sample, total_s + 1.0, "the multisine's end")
        finally:
            ax.force_table = None
        await move

    bench.run(session())
    err = np.asarray(player.errors_m[:len(table)], float)
    force = player.forces_n[:len(err)]
    e = err[lead_n:lead_n + periods * period_n].reshape(periods, period_n).mean(axis=0)
    u = force[lead_n:lead_n + periods * period_n].reshape(periods, period_n).mean(axis=0)
    # the following error is demand - position: the position's response is minus it
    uf = np.fft.rfft(u)[lines]
    ps = -np.fft.rfft(e)[lines] / uf
    # the arm's truth: sample i is taken in the cycle that plays entry i - 1 (the error's lag)
    col = np.asarray(column, float)[1:len(err) + 1]
    cb = col[lead_n:lead_n + periods * period_n].reshape(periods, period_n, 2).mean(axis=0)
    col_frf = np.stack([np.fft.rfft(cb[:, c])[lines] / uf for c in (0, 1)], axis=1)
    dip = float(np.max(np.diff(err) / cycle_s))  # error rising = the joint falling behind
    return JointResponse(joint, tuple(float(v) for v in pose_rad), f_hz, ps, cruise_rad_s, dip,
                         col_frf)


@dataclass
class TcpRecord:
    """Per bus cycle: the tool point (m), the joints (link side) and the motors (rad)."""

    tcp_m: np.ndarray
    joints_rad: np.ndarray
    motors_rad: np.ndarray
    column_m: np.ndarray


def tcp_move(config: MachineConfig | None = None, *, pose_rad: Sequence[float] = STRETCHED_RAD,
             targets_rad: dict[str, float], v_max: float | None = None) -> TcpRecord:
    """Move joints by ``targets_rad`` (offsets from the start pose) over the bus, the arm's
    truth sampled every cycle of the move."""
    cfg = config or scara_config()
    bench = scara_bench(cfg, pose_rad)
    m = bench.master
    arm = arm_of(bench)
    rows: list[ArmTruth] = []

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        done = asyncio.Event()
        move = asyncio.ensure_future(m.move(targets_rad, v_max=v_max))
        move.add_done_callback(lambda _f: done.set())

        def sample() -> bool:
            rows.append(arm.truth())
            return done.is_set()

        await m.wait_cycles(sample, 60.0, "the move's end")
        await move

    bench.run(session())
    return TcpRecord(np.array([r.tcp_m for r in rows]), np.array([r.joints_rad for r in rows]),
                     np.array([r.motors_rad for r in rows]), np.array([r.column_m for r in rows]))


@dataclass
class LineRecord:
    """The report's straight line over the bus (3.3), per bus cycle: the tool point (m), and
    the master's following error per joint (link rad, at the motor encoder)."""

    t_s: np.ndarray
    tcp_m: np.ndarray
    following_error_rad: np.ndarray

    @property
    def tcp_error_max_m(self) -> float:
        """The largest distance of the tool point from the line x = 0 (the report's straight
        edge), m."""
        return float(np.max(np.abs(self.tcp_m[:, 0])))


def line_over_bus(config: MachineConfig | None = None, *, speed_mm_s: float = 200.0) -> LineRecord:
    """The tool point along x = 0 from y = 0.11 to 0.685 m and back (the reproduction's cubic
    time law and dwells, :func:`emulator.reproduce.scara.references`), over the bus: the master
    streams each cycle's joint set-point (position, velocity and acceleration for its
    feed-forward) from the inverse kinematics; the drives close their own loops on the motor
    encoders; the arm's truth gives the tool point (deflection, column sway and gear error in
    it)."""
    from emulator.reproduce.scara import PERIOD_S, references

    cfg = config or scara_config()
    if not math.isclose(cfg.cycle_s, PERIOD_S):
        raise ValueError(f"cycle_s: the line is sampled at {PERIOD_S} s, the machine runs {cfg.cycle_s} s")
    theta, _ = references(speed_mm_s)  # link angles (the bus arm has no 1/49 motor coupling)
    vel = np.gradient(theta, PERIOD_S, axis=1)
    acc = np.gradient(vel, PERIOD_S, axis=1)
    start = theta[:, 0]
    bench = scara_bench(cfg, tuple(float(v) for v in start))
    m = bench.master
    arm = arm_of(bench)
    names = [a.name for a in cfg.axes]
    n = theta.shape[1]
    tcp: list[tuple[float, float]] = []
    fe: list[list[float]] = []

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()  # where the arm stands: the master's zero is the start pose
        i = 0

        def stream() -> bool:
            # called once per master cycle after its RPDOs: this set-point goes out next cycle
            nonlocal i
            if i > 0:
                tcp.append(arm.truth().tcp_m)
                fe.append([m.axes[nm].last_following_error_m for nm in names])
            if i >= n:
                return True
            for j, nm in enumerate(names):
                ax = m.axes[nm]
                ax.target_m = float(theta[j, i] - start[j])
                ax.velocity_m_s = float(vel[j, i])
                ax.acceleration_m_s2 = float(acc[j, i])
            i += 1
            return False

        await m.wait_cycles(stream, n * cfg.cycle_s + 5.0, "the end of the line")
        for nm in names:
            m.axes[nm].velocity_m_s = m.axes[nm].acceleration_m_s2 = 0.0

    bench.run(session())
    return LineRecord(np.arange(1, len(tcp) + 1) * cfg.cycle_s, np.asarray(tcp), np.asarray(fe))
