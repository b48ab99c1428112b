"""The ultra-precision axis chapter, reproduced: its cutting tests and its line time (seed-machines.md 4).

The grid and the productivity rows run on the MODEL of the machine (``master/machines/up_axis.toml``:
the mechanics of :mod:`drives.plant.up_axis`, advanced exactly per 62.5 us cycle) with the
master's own code at 16 kHz: the jerk-limited trajectory (ruckig, :class:`master.trajectory.
MultiAxisMove`), the ZV shaper (:mod:`master.shaping`, on the whole set-point: position,
velocity and acceleration), and the axis loop of the machine file's controller table
(:class:`master.controllers.loop.AxisLoop`: the composite law, its PID on the position error
being the P position / PI velocity cascade, plus the acceleration feed-forward read
``BUS_DELAY_CYCLES`` ahead). Between the loop and the plant the bus's timing: the position of
cycle k in 1 nm counts, the current computed then reaching the drive at the next SYNC, the
drive's current loop a first-order lag at the file's bandwidth behind one current period
(:class:`CurrentLoop`). The ``bus.*`` rows run the same lines over the EtherCAT-like bus
(:func:`bus_line`): Z and the guide's qz channel (GZ) in CST at 62.5 us, their compiled drive
kernels, the mechanics around them.

Methods (4.2): ``comp`` is ``none``, ``is`` (the ZV shaper on the 9.2 Hz mode) or ``ff_is``
(the shaper and the acceleration-force feed-forward into the guide, ``Q_ff = -z''_set P``,
``p_zz`` in kg and ``p_za`` in kg m, computed in the same cycle from the same shaped
acceleration sample as Z's own feed-forward, so both act in the same cycle: 4.2 "no extra
delay is needed").

A line (4.3): Z accelerates to the feed ``v``, runs at it and stops; a move long enough that the
constant-velocity stretch of the shaped set-point holds the 20 mm workpiece. The surface profile
is the X slide's qz along Z over the workpiece, which starts where the set-point's acceleration
zone ends (the acceleration and deceleration zones left out, 4.3), filtered by the ISO 16610-21
Gaussian with a 2 mm cut-off (the long-wave part: form and waviness kept, the roughness the
filter removes is not modelled); S_p2p and S_std of what is left.

Z's loop on the mechanics (``loop_max_cycle_us``, :func:`loop_poles`): the master's design places
the file's poles on the rigid 76 kg with one cycle of bus delay; written down on the coupled
mechanics with the drive's lag and the delays, the loop stays stable only up to a 122 us cycle (at
125 us a 549 Hz mode grows: above the guide's 80 Hz the motors move the 30 kg Z slide alone, and
the loop crosses over higher than designed). A machine file at such a cycle is refused before any
line runs (:func:`check_loop`), naming ``cycle_s``, the poles and the cause.

Productivity (4.3): ``t_total = t_fade + t_res + l_wp / v``: ``t_fade`` until Z's speed stays
within 2 % of the feed, ``t_res`` the further time until qz stays within 1 um; the travel is what
Z covers until the cut starts, the workpiece, and the stop. On this model the published 24.5 % /
15.7 % reduction at 5000 mm/min, 10 m/s^3 does not follow: that line's acceleration triangle
(2 sqrt(v/j) = 0.183 s, 1.7 periods of 9.2 Hz) sits near the first zero of its 9.2 Hz content
(sinc^2(f T / 2) = 0.033 of a step's), so the unshaped ripple stays about 14 nm, far inside
1 um: t_res is 0 either way and IS only adds to the fade. ``break_even_tol_nm.*`` give the
tolerance below which the methods pay off (the chapter's own break-even, 4.4).

The published pairs themselves, checked by kinematics alone (any model: Z at v from the cut's
start on, the ramp 2 sqrt(v/j) = 0.183 s long, the shaper's second half T_d/2 = 54.35 ms later):
the FF+IS line's 0.55 s puts the cut's start at 0.31 s, 25.8 mm of feed less the ramps' lag
(7.6 + 2.3 mm), so 16.0 mm before the 20 mm workpiece: 36.0 mm against the published 36.4 mm,
if the travel ends with the workpiece (with the stop, as here, 45.8 mm). The unshaped pair does
not close either way: 0.73 s puts the start at 0.49 s and the travel at 53.2 mm (60.8 mm with
the stop), while the published 43.2 mm puts the start at 0.37 s and the line at 0.61 s. So the
24.5 % and the 15.7 % cannot both hold at one feed of 5000 mm/min with the same definition of
travel as the FF+IS pair's; this model is not tuned towards either.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage, signal

from drives.plant.up_axis import S_Y, U_F, UpAxisMechanics, UpAxisParams
from emulator.machine_file import load_machine, machine_up_axis
from emulator.reproduce.rows import Row
from master.config import AxisConfig, MachineConfig, shipped_machine_path
from master.controllers.config import design
from master.controllers.loop import AxisLoop
from master.controllers.pid import tustin_pid
from master.shaping import InputShaper, make_shaper
from master.trajectory import MultiAxisMove

MACHINE_FILE = "up_axis.toml"
#: Table 1 and the productivity grid (4.3)
SPEEDS_MM_MIN = (300.0, 2000.0, 5000.0)
JERKS_M_S3 = (5.0, 20.0, 50.0)
COMPS = ("none", "is", "ff_is")
A_MAX_M_S2 = 5.0
WORKPIECE_M = 0.020
CUTOFF_M = 0.002  # ISO 16610-21 Gaussian, 2 mm
#: ISO 16610-21: s(x) = exp(-pi (x / (alpha lc))^2) / (alpha lc), alpha = sqrt(ln 2 / pi)
GAUSS_ALPHA = math.sqrt(math.log(2.0) / math.pi)
PROFILE_STEP_M = 5e-6  # the profile resampled along Z
#: the constant-velocity stretch a grid line has beyond the workpiece (the loop's lag, the
#: cycle grid)
MARGIN_M = 1e-3
VELOCITY_BAND = 0.02  # constant velocity: within 2 % of the feed (4.3)
QZ_TOLERANCE_M = 1e-6
PRODUCTIVITY_SPEED_MM_MIN = 5000.0
PRODUCTIVITY_JERK_M_S3 = 10.0
BREAK_EVEN_SPEED_MM_MIN = 500.0  # the chapter's IS break-even (4.4)
SETTLE_ALLOWANCE_S = 0.8  # constant velocity before the workpiece a productivity line allows
ENCODER_M = 1e-9
#: The bus run against the model: agreement within 10 % or 5 nm, whichever is larger (the
#: drives' discrete current PI at 16 kHz with its PWM delay on the bus against the model's
#: first-order lag; it shows in the guide's transient, the few nm a shaped line keeps)
BUS_TOLERANCE_REL = 0.10
BUS_TOLERANCE_NM = 5.0


def bus_agrees(bus_m: float, model_m: float) -> bool:
    return abs(bus_m - model_m) <= max(BUS_TOLERANCE_REL * abs(model_m), BUS_TOLERANCE_NM * 1e-9)

#: (published, unit, note)
PUBLISHED: dict[str, tuple[float | None, str, str]] = {
    "mode_hz": (9.2, "Hz", "tap on the base, qz spectrum (X relative to Z)"),
    "cycle_hz": (16000.0, "Hz", "position and velocity loops in the master"),
    "bus.ethercat": (1.0, "bool", "EtherCAT (4.1)"),
    "shaper.delay_ms": (54.35, "ms", "published at zeta 0; T_d/2 at the file's zeta"),
    "shaper.a1": (0.5, "1", "published at zeta 0 (0.539 at 0.05)"),
    "shaper.a2": (0.5, "1", ""),
    "wavelength_mm.5000": (9.0, "mm", "unshaped, 50 m/s^3"),
    "peak_acceleration_m_s2": (2.04, "m/s^2", "bound: sqrt(v j) of the largest set"),
    "line_time_s.none": (0.73, "s", "5000 mm/min, 10 m/s^3, 1 um qz"),
    "line_time_s.ff_is": (0.55, "s", ""),
    "line_time_reduction_pct": (24.5, "%", ""),
    "travel_mm.none": (43.2, "mm", ""),
    "travel_mm.ff_is": (36.4, "mm", ""),
    "travel_reduction_pct": (15.7, "%", ""),
    "break_even_tol_nm.500.10.is": (750.0, "nm", "IS pays off only below about 750 nm (4.4)"),
}


def default_up_axis_config() -> MachineConfig:
    return load_machine(shipped_machine_path(MACHINE_FILE))


@dataclass(frozen=True)
class UpAxis:
    """What a line needs of the machine file: the Z axis, its mechanics and its shaper."""

    config: MachineConfig
    axis: AxisConfig
    params: UpAxisParams
    shaper: InputShaper
    #: the feed-forward's P against the plant's slide (1: identified exactly, 4.2's 46 and 1.2)
    p_scale: float = 1.0

    @property
    def cycle_s(self) -> float:
        return self.config.cycle_s

    @property
    def p_zz_kg(self) -> float:
        return self.p_scale * self.params.guide.p_zz_kg

    @property
    def p_za_kg_m(self) -> float:
        return self.p_scale * self.params.guide.p_za_kg_m

    def with_params(self, params: UpAxisParams) -> UpAxis:
        return dataclasses.replace(self, params=params)


def up_axis(config: MachineConfig | None = None) -> UpAxis:
    config = config or default_up_axis_config()
    found = machine_up_axis(config)
    if found is None:
        raise ValueError(f"{config.source or config.name}: no axis has the up-axis mechanics "
                         "(machine_base and magnetic_guide in its plant effects)")
    name, params = found
    axis = next(a for a in config.axes if a.name == name)
    if axis.controller is None:
        raise ValueError(f"axes.{name}.controller: the master closes Z's loops (mode cst)")
    if axis.shaping.kind == "none":
        raise ValueError(f"axes.{name}.shaping.kind: the chapter's shaper is needed (zv)")
    shaper = make_shaper(axis.shaping.kind, axis.shaping.frequency_hz, axis.shaping.damping_ratio)
    return UpAxis(config, axis, params, shaper)


# ----------------------------------------------------------------------------------------------
# The set-point of a line
# ----------------------------------------------------------------------------------------------
def ramp_distance_m(v_m_s: float, jerk_m_s3: float, a_max_m_s2: float = A_MAX_M_S2) -> float:
    """Distance of a jerk-limited ramp from rest to ``v`` (trapezoidal acceleration, a
    triangle when ``sqrt(v j)`` stays below ``a_max``)."""
    a = min(math.sqrt(v_m_s * jerk_m_s3), a_max_m_s2)
    return 0.5 * v_m_s * (v_m_s / a + a / jerk_m_s3)


@dataclass(frozen=True)
class Setpoint:
    """The line's set-point per cycle (shaped where the method shapes), and where the workpiece
    starts (index of the first cycle after the acceleration zone)."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    accel_end: int
    decel_start: int


def line_setpoint(machine: UpAxis, v_m_s: float, jerk_m_s3: float, shaped: bool, *,
                  constant_m: float, tail_s: float = 0.05) -> Setpoint:
    """A line of ``constant_m`` at the feed (unshaped; the shaped one has ``v x T_d/2`` less),
    from rest to rest, plus ``tail_s`` at rest."""
    dt = machine.cycle_s
    extra = v_m_s * machine.shaper.duration_s  # the shaper's added ramp, same move for every comp
    length = 2.0 * ramp_distance_m(v_m_s, jerk_m_s3) + constant_m + extra
    move = MultiAxisMove(0.0, length, v_m_s, A_MAX_M_S2, jerk_m_s3, dt)
    _, pos, vel, acc = move.sampled()
    x = np.column_stack([pos[:, 0], vel[:, 0], acc[:, 0]])
    if shaped:
        x = machine.shaper.shape(x, dt)
    tail = np.repeat(x[-1:], round(tail_s / dt), axis=0)
    x = np.concatenate([x, tail])
    moving = np.abs(x[:, 2]) > 1e-9
    cruise = np.flatnonzero((~moving) & (np.abs(x[:, 1] - v_m_s) < 1e-3 * v_m_s))
    if cruise.size == 0:
        raise ValueError(f"the line at {v_m_s} m/s never cruises (constant_m {constant_m})")
    return Setpoint(x[:, 0], x[:, 1], x[:, 2], int(cruise[0]), int(cruise[-1]))


# ----------------------------------------------------------------------------------------------
# The closed loop on the model
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Line:
    """One line's record, per cycle: time, the set-point, Z against the base, its speed, the
    base, the X slide's qz and qa, the current."""

    v_m_s: float
    jerk_m_s3: float
    comp: str
    setpoint: Setpoint
    t_s: np.ndarray
    y_m: np.ndarray
    y_velocity_m_s: np.ndarray
    base_m: np.ndarray
    qz_m: np.ndarray
    qa_rad: np.ndarray
    current_a: np.ndarray


class CurrentLoop:
    """The drive's current loop as the model sees it: the file's ``current_bandwidth_hz`` as a
    first-order lag (the drive's PI, kp = L wc and ki = R wc, cancels the winding's pole) behind
    one current period of compute delay; the force ``Kf i`` mean over each step."""

    def __init__(self, machine: UpAxis, cycle_s: float | None = None) -> None:
        from emulator.machine_file import drive_loops

        c = machine.axis.controller
        assert c is not None
        self.kf = c.model.current_gain
        # the file's bandwidth (checked against the file's cycle), sampled at ``cycle_s``
        bw = drive_loops(machine.axis, machine.cycle_s).current_bandwidth_hz
        h = machine.cycle_s if cycle_s is None else float(cycle_s)
        wc = 2.0 * math.pi * bw
        self._pole = math.exp(-wc * h)
        # the mean of the first-order response over the step, for a command held over it
        self._mean_gain = 1.0 - (1.0 - self._pole) / (wc * h)
        self.current_a = 0.0
        self._pending_a = 0.0

    @property
    def pole(self) -> float:
        """The lag's pole in z: ``current[k+1] = pole current[k] + (1 - pole) target``."""
        return self._pole

    @property
    def mean_gain(self) -> float:
        """The target's share of the step's mean current (the rest is the current's at the start)."""
        return self._mean_gain

    def step(self, command_a: float) -> float:
        """The mean force (N) over the step in which ``command_a`` arrives (it acts a step
        later)."""
        target = self._pending_a
        i0 = self.current_a
        mean = target + (i0 - target) * (1.0 - self._mean_gain)
        self.current_a = target + (i0 - target) * self._pole
        self._pending_a = command_a
        return self.kf * mean


def make_loop(machine: UpAxis) -> AxisLoop:
    c = machine.axis.controller
    assert c is not None
    return AxisLoop(c, machine.cycle_s, ENCODER_M)


# ----------------------------------------------------------------------------------------------
# Z's loop on the machine's mechanics
# ----------------------------------------------------------------------------------------------
#: Laws whose loop is the PID of the design alone (the composite's feed-forward acts on the
#: reference, outside the loop): what :func:`loop_poles` can write down.
PID_LAWS = ("pid", "composite")


def _pid_loop(machine: UpAxis) -> bool:
    """Z's law is the PID of the design alone: what :func:`loop_poles` writes down."""
    c = machine.axis.controller
    return c is not None and c.law in PID_LAWS and c.observer is None


def loop_poles(machine: UpAxis, cycle_s: float | None = None) -> np.ndarray | None:
    """The poles (in z) of Z's closed loop as :func:`model_line` closes it at ``cycle_s``
    (default the file's), linearised (no current limit, no encoder steps): the coupled mechanics
    exactly discretised (base, guide and roll, where the design sees one rigid mass), the
    drive's current loop (:class:`CurrentLoop`: its lag, its step's mean, one current period of
    compute delay), the bus's cycle between the position's sample and the current it gives, and
    the Tustin PID designed for that cycle from the file's poles. None for a law that is not
    the PID's alone (state feedback, sliding mode, a disturbance observer in the loop).

    The design's own check (:func:`master.controllers.config.design`) places the poles on the
    rigid model with the bus's delay: above the guide's mode the motors move the Z slide
    without the X slide, so the loop crosses over higher than its poles say, where the drive's
    lag and the delays take more phase; what is stable there need not be on the mechanics."""
    h = machine.cycle_s if cycle_s is None else float(cycle_s)
    c = machine.axis.controller
    if c is None or not _pid_loop(machine):
        return None
    d = design(c, h)
    ac, bc, cc, dc = signal.tf2ss(*tustin_pid(d.pid, d.derivative_filter_s, h))
    ad, bd = UpAxisMechanics(machine.params, h).discrete
    bf = bd[:, U_F]
    drive = CurrentLoop(machine, h)
    g, p, kf = drive.mean_gain, drive.pole, drive.kf
    # the state: the mechanics, the drive's current, its target (last cycle's command, acting
    # now), the command it has received for the next step, the PID's own states
    n, m = ad.shape[0], ac.shape[0]
    i, target, received, pid = n, n + 1, n + 2, n + 3
    a = np.zeros((n + 3 + m, n + 3 + m))
    a[:n, :n] = ad
    a[:n, target] = bf * kf * g  # the step's mean force: kf (g target + (1 - g) current)
    a[:n, i] = bf * kf * (1.0 - g)
    a[i, i], a[i, target] = p, 1.0 - p
    a[target, received] = 1.0
    a[received, pid:] = cc[0]  # this cycle's command from this cycle's position (error -y)
    a[received, S_Y] -= dc[0, 0]
    a[pid:, pid:] = ac
    a[pid:, S_Y] -= bc[:, 0]
    return np.linalg.eigvals(a)


def loop_max_cycle_s(machine: UpAxis, *, top_s: float = 1e-3) -> float:
    """The longest cycle (to 0.1 us) up to which Z's loop (:func:`loop_poles`) stays stable,
    every cycle shorter than it included (on a grid of 2 % steps from an eighth of the file's
    cycle); NaN for a law :func:`loop_poles` cannot write down or a loop unstable on the whole
    grid, ``top_s`` if stable to there."""
    def stable(h: float) -> bool:
        poles = loop_poles(machine, h)
        assert poles is not None
        return bool(np.max(np.abs(poles)) < 1.0)

    if not _pid_loop(machine):
        return math.nan
    lo = machine.cycle_s / 8.0
    if not stable(lo):
        return math.nan
    hi = lo * 1.02
    while stable(hi):
        if hi > top_s:
            return top_s
        lo, hi = hi, hi * 1.02
    while hi - lo > 1e-7:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def check_loop(machine: UpAxis) -> None:
    """A clear answer, before any line is run, for a machine file whose Z loop is unstable at its
    cycle (it would ring up to the current limit, and no line would settle)."""
    poles = loop_poles(machine)
    if poles is None:
        return
    k = int(np.argmax(np.abs(poles)))
    radius = float(abs(poles[k]))
    if radius < 1.0:
        return
    h = machine.cycle_s
    mode_hz = abs(float(np.angle(poles[k]))) / (2.0 * math.pi * h)
    longest = loop_max_cycle_s(machine)
    within = f"; it is stable up to a {longest * 1e6:.1f} us cycle" if math.isfinite(longest) else ""
    guide = machine.params.guide
    stiff = dataclasses.replace(guide, frequency_hz=50.0 * guide.frequency_hz,
                                roll_frequency_hz=50.0 * guide.roll_frequency_hz)
    stiff_poles = loop_poles(machine.with_params(dataclasses.replace(machine.params, guide=stiff)))
    if stiff_poles is not None and float(np.max(np.abs(stiff_poles))) < 1.0:
        why = (f" Above the guide's {guide.frequency_hz:g} Hz mode the motors move the "
               f"{machine.params.z_mass_kg:g} kg Z slide without the {guide.slide_mass_kg:g} kg X "
               "slide, so the loop crosses over higher than its poles say (with the guide 50x as "
               "stiff it would be stable);")
    else:
        why = " The poles are too fast for this cycle even with the X slide rigid on Z;"
    raise ValueError(
        f"cycle_s = {h * 1e6:g} us: {machine.axis.name}'s loop (axes.{machine.axis.name}.controller) "
        f"is unstable on this machine's mechanics, a {mode_hz:.0f} Hz mode grows by {radius:.4f} a "
        f"cycle{within}.{why} a shorter cycle_s or slower "
        f"axes.{machine.axis.name}.controller.poles_1_s")


def model_line(machine: UpAxis, v_m_s: float, jerk_m_s3: float, comp: str, *,
               constant_m: float = WORKPIECE_M + MARGIN_M) -> Line:
    """The line on the model (module docstring), from rest at y = 0."""
    if comp not in COMPS:
        raise ValueError(f"comp {comp!r}: one of {', '.join(COMPS)}")
    sp = line_setpoint(machine, v_m_s, jerk_m_s3, comp != "none", constant_m=constant_m)
    dt = machine.cycle_s
    mech = UpAxisMechanics(machine.params, dt)
    mech.reset(0.0)
    loop = make_loop(machine)
    loop.hold(0.0)
    loop.track(sp.position_m, sp.velocity_m_s, sp.acceleration_m_s2)
    drive = CurrentLoop(machine)
    ahead = loop.design.delay_cycles
    ff = comp == "ff_is"
    pzz, pza = machine.p_zz_kg, machine.p_za_kg_m
    n = sp.position_m.size
    acc = sp.acceleration_m_s2
    out = np.empty((n, 6))
    current = qz_force = qa_moment = 0.0  # sent the cycle before: acts over this one
    for k in range(n):
        x = mech.x
        out[k] = (x[0], x[4], x[1], x[2], x[3], loop.current_a)
        counts = math.floor(x[0] / ENCODER_M + 0.5)
        force = drive.step(current)
        current = loop.step(k * dt, counts, None)
        mech.step(force, qz_force, qa_moment)
        if ff:  # the same shaped acceleration sample as Z's own feed-forward takes
            a_ff = float(acc[min(k + ahead, n - 1)])
            qz_force, qa_moment = -a_ff * pzz, -a_ff * pza
        else:
            qz_force = qa_moment = 0.0
    t = np.arange(n) * dt
    return Line(v_m_s, jerk_m_s3, comp, sp, t, out[:, 0], out[:, 1], out[:, 2], out[:, 3],
                out[:, 4], out[:, 5])


# ----------------------------------------------------------------------------------------------
# The profile and its figures
# ----------------------------------------------------------------------------------------------
def gaussian_mean_line(profile: np.ndarray, step_m: float, cutoff_m: float = CUTOFF_M) -> np.ndarray:
    """ISO 16610-21 Gaussian profile filter (the mean line, long-wave part) of a profile sampled
    every ``step_m``; the ends by mirroring. The weighting function
    ``exp(-pi (x / (alpha lc))^2)`` is a normal density of ``sigma = alpha lc / sqrt(2 pi)``."""
    sigma = GAUSS_ALPHA * cutoff_m / math.sqrt(2.0 * math.pi) / step_m
    return np.asarray(ndimage.gaussian_filter1d(profile, sigma, mode="reflect", truncate=4.0))


@dataclass(frozen=True)
class Profile:
    x_m: np.ndarray  # along Z from the workpiece's start
    raw_m: np.ndarray  # qz
    filtered_m: np.ndarray

    @property
    def p2p_m(self) -> float:
        return float(np.ptp(self.filtered_m))

    @property
    def std_m(self) -> float:
        return float(np.std(self.filtered_m))


def surface_profile(line: Line, workpiece_m: float = WORKPIECE_M) -> Profile:
    """qz along Z over the workpiece (from the end of the set-point's acceleration zone),
    resampled every ``PROFILE_STEP_M`` and filtered."""
    sp = line.setpoint
    k0, k1 = sp.accel_end, sp.decel_start
    y, qz = line.y_m[k0:k1 + 1], line.qz_m[k0:k1 + 1]
    if y[-1] - y[0] < workpiece_m - 1e-9:
        raise ValueError(f"the constant-velocity stretch ({(y[-1] - y[0]) * 1e3:.2f} mm) is "
                         f"shorter than the workpiece ({workpiece_m * 1e3:g} mm)")
    x = np.arange(0.0, workpiece_m + 1e-12, PROFILE_STEP_M)
    raw = np.interp(y[0] + x, y, qz)
    return Profile(x, raw, gaussian_mean_line(raw - np.mean(raw), PROFILE_STEP_M))


def wavelength_m(profile: Profile) -> float:
    """The waviness's wavelength: twice the mean spacing of the filtered profile's zero
    crossings (its mean removed), linearly interpolated."""
    f = profile.filtered_m - np.mean(profile.filtered_m)
    s = np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)
    if s.size < 2:
        return math.nan
    xc = profile.x_m[s] - f[s] * (profile.x_m[s + 1] - profile.x_m[s]) / (f[s + 1] - f[s])
    return float(2.0 * np.mean(np.diff(xc)))


# ----------------------------------------------------------------------------------------------
# Productivity
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LineTime:
    t_fade_s: float
    t_res_s: float
    line_time_s: float
    travel_m: float


def _stays_from(ok: np.ndarray) -> int:
    """The first index from which ``ok`` holds to the end (len if it never settles)."""
    bad = np.flatnonzero(~ok)
    return 0 if bad.size == 0 else int(bad[-1]) + 1


def line_time(line: Line, *, tolerance_m: float = QZ_TOLERANCE_M,
              workpiece_m: float = WORKPIECE_M, strict: bool = True) -> LineTime:
    """4.3's ``t_total = t_fade + t_res + l_wp / v`` and the travel it takes. A line that does
    not settle within its constant-velocity stretch is an error, or (``strict`` false) endless
    (infinite time and travel)."""
    sp = line.setpoint
    v = line.v_m_s
    end = sp.decel_start
    k_fade = _stays_from(np.abs(line.y_velocity_m_s[:end] - v) <= VELOCITY_BAND * v)
    k_res = _stays_from(np.abs(line.qz_m[:end]) <= tolerance_m)
    k_start = max(k_fade, k_res)
    if k_start >= end:
        if not strict:
            return LineTime(math.inf, math.inf, math.inf, math.inf)
        raise ValueError(f"the line at {v * 6e4:g} mm/min never settles within its "
                         "constant-velocity stretch (longer settle allowance needed)")
    dt = float(line.t_s[1] - line.t_s[0])
    t_fade, t_start = k_fade * dt, k_start * dt
    # the stop mirrors the start of the set-point: v t_e - x(t_e) at the end of its ramp
    ke = sp.accel_end
    stop_m = v * ke * dt - float(sp.position_m[ke])
    travel = float(sp.position_m[k_start]) + workpiece_m + stop_m
    return LineTime(t_fade, t_start - t_fade, t_start + workpiece_m / v, travel)


def break_even_tolerance_m(none: Line, method: Line, *, top_m: float = 2e-6) -> float:
    """The largest qz tolerance (1 nm .. ``top_m``: the chapter swept up to 2 um) at which
    ``method``'s line is shorter than the unshaped one's (NaN if at none): the chapter's "IS pays
    off only below about 750 nm allowance" (4.4). On a log grid of 4 % steps; a line that does
    not settle within its allowance counts as endless."""
    best = math.nan
    for tol in np.geomspace(1e-9, top_m, 200):
        a = line_time(none, tolerance_m=float(tol), strict=False).line_time_s
        b = line_time(method, tolerance_m=float(tol), strict=False).line_time_s
        if b < a:
            best = float(tol)
    return best


# ----------------------------------------------------------------------------------------------
# The mode, by a tap on the base
# ----------------------------------------------------------------------------------------------
def tap_mode_hz(machine: UpAxis, record_s: float = 4.0, tap_n_s: float = 50.0) -> float:
    """The peak of qz's spectrum (X relative to Z) after a hammer tap on the base, Z held by
    its loop at rest; parabolic interpolation on the log magnitude."""
    dt = machine.cycle_s
    mech = UpAxisMechanics(machine.params, dt)
    mech.reset(0.0)
    loop = make_loop(machine)
    loop.hold(0.0)
    drive = CurrentLoop(machine)
    n = round(record_s / dt)
    qz = np.empty(n)
    current = 0.0
    for k in range(n):
        qz[k] = mech.qz_m
        force = drive.step(current)
        current = loop.step(k * dt, math.floor(mech.y_m / ENCODER_M + 0.5), None)
        mech.step(force, base_force_n=tap_n_s / dt if k == 0 else 0.0)
    spec = np.abs(np.fft.rfft((qz - qz.mean()) * np.hanning(n)))
    f = np.fft.rfftfreq(n, dt)
    band = (f > 2.0) & (f < 30.0)
    i = int(np.flatnonzero(band)[np.argmax(spec[band])])
    a, b, c3 = np.log(spec[i - 1:i + 2])
    shift = 0.5 * (a - c3) / (a - 2 * b + c3)
    return float(f[i] + shift * (f[1] - f[0]))


# ----------------------------------------------------------------------------------------------
# The reproduction
# ----------------------------------------------------------------------------------------------
@dataclass
class UpAxisReproduction:
    rows: list[Row]
    lines: dict[str, Line]
    profiles: dict[str, Profile]
    productivity: dict[str, LineTime]
    #: top-level keys of the JSON beside the rows (rows hold numbers): ``bus``, the file's kind
    facts: dict[str, str] = field(default_factory=dict)


def cell_key(v_mm_min: float, jerk: float, comp: str) -> str:
    return f"{v_mm_min:g}.{jerk:g}.{comp}"


def reproduce_up_axis(config: MachineConfig | None = None, *,
                      speeds_mm_min: tuple[float, ...] = SPEEDS_MM_MIN,
                      jerks_m_s3: tuple[float, ...] = JERKS_M_S3, bus: bool = True) -> UpAxisReproduction:
    """Every cell of the grid, the productivity line, the mode; with ``bus`` also the 5000 mm/min,
    50 m/s^3 line over the EtherCAT-like bus at 16 kHz."""
    machine = up_axis(config)
    check_loop(machine)
    lines: dict[str, Line] = {}
    profiles: dict[str, Profile] = {}
    emulated: dict[str, tuple[float, str, str]] = {}
    emulated["mode_hz"] = (tap_mode_hz(machine), "Hz", "")
    emulated["cycle_hz"] = (1.0 / machine.cycle_s, "Hz", "")
    emulated["loop_max_cycle_us"] = (loop_max_cycle_s(machine) * 1e6, "us",
                                     f"Z's loop on the mechanics; {machine.cycle_s * 1e6:g} us used")
    # rows hold numbers: the bus as a flag, its kind in the note
    kind = machine.config.bus.kind
    emulated["bus.ethercat"] = (1.0 if kind == "ethercat" else 0.0, "bool", f'[bus] kind = "{kind}"')
    sh = machine.shaper
    emulated["shaper.delay_ms"] = (sh.times_s[-1] * 1e3, "ms", "")
    emulated["shaper.a1"] = (sh.amplitudes[0], "1", "")
    emulated["shaper.a2"] = (sh.amplitudes[1], "1", "")
    peak_acc = 0.0
    for v_mm in speeds_mm_min:
        for j in jerks_m_s3:
            for comp in COMPS:
                key = cell_key(v_mm, j, comp)
                line = model_line(machine, v_mm / 6e4, j, comp)
                prof = surface_profile(line)
                lines[key], profiles[key] = line, prof
                peak_acc = max(peak_acc, float(np.max(np.abs(line.setpoint.acceleration_m_s2))))
                emulated[f"p2p_nm.{key}"] = (prof.p2p_m * 1e9, "nm", "")
                emulated[f"std_nm.{key}"] = (prof.std_m * 1e9, "nm", "")
    emulated["peak_acceleration_m_s2"] = (peak_acc, "m/s^2", "")
    fast = cell_key(max(speeds_mm_min), max(jerks_m_s3), "none")
    if fast in profiles:
        emulated[f"wavelength_mm.{max(speeds_mm_min):g}"] = (wavelength_m(profiles[fast]) * 1e3,
                                                             "mm", "")
    productivity: dict[str, LineTime] = {}
    v, j = PRODUCTIVITY_SPEED_MM_MIN / 6e4, PRODUCTIVITY_JERK_M_S3
    for comp in ("none", "ff_is"):
        line = model_line(machine, v, j, comp, constant_m=WORKPIECE_M + v * SETTLE_ALLOWANCE_S)
        lines[f"productivity.{comp}"] = line
        productivity[comp] = lt = line_time(line)
        emulated[f"line_time_s.{comp}"] = (lt.line_time_s, "s", f"t_fade {lt.t_fade_s:.3f} s, "
                                           f"t_res {lt.t_res_s:.3f} s")
        emulated[f"travel_mm.{comp}"] = (lt.travel_m * 1e3, "mm", "")
    none, best = productivity["none"], productivity["ff_is"]
    emulated["line_time_reduction_pct"] = (100.0 * (1.0 - best.line_time_s / none.line_time_s), "%", "")
    emulated["travel_reduction_pct"] = (100.0 * (1.0 - best.travel_m / none.travel_m), "%", "")
    emulated[f"break_even_tol_nm.{PRODUCTIVITY_SPEED_MM_MIN:g}.{j:g}.ff_is"] = (
        1e9 * break_even_tolerance_m(lines["productivity.none"], lines["productivity.ff_is"]),
        "nm", "FF+IS shortens the line only below this qz tolerance")
    vb = BREAK_EVEN_SPEED_MM_MIN / 6e4
    pair = [model_line(machine, vb, j, comp, constant_m=WORKPIECE_M + vb * SETTLE_ALLOWANCE_S)
            for comp in ("none", "is")]
    emulated[f"break_even_tol_nm.{BREAK_EVEN_SPEED_MM_MIN:g}.{j:g}.is"] = (
        1e9 * break_even_tolerance_m(*pair), "nm", "IS alone; the chapter's jerk not given (10)")
    if bus:
        emulated.update(bus_rows(machine, lines, profiles))
    rows = []
    for key, (value, unit, note) in emulated.items():
        published, _unit, pnote = PUBLISHED.get(key, (None, unit, ""))
        if key.startswith("p2p_nm.") and published is None:
            pnote = _p2p_bound(key)
        rows.append(Row(key, published, float(value), unit, "; ".join(x for x in (pnote, note) if x)))
    return UpAxisReproduction(rows, lines, profiles, productivity, {"bus": kind})


def _p2p_bound(key: str) -> str:
    _, v, j, comp = key.split(".")
    if comp != "none":
        return "published < 100 nm (every set with IS)"
    if float(v) >= 5000 and float(j) >= 50:
        return "published > 300 nm (about 9 mm waviness)"
    return ""


def plot_up_axis(result: UpAxisReproduction, path: Path) -> None:
    """The profiles of the 5000 mm/min cells and qz of the productivity lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a_prof, a_qz) = plt.subplots(2, 1, figsize=(11, 8))
    for key, prof in result.profiles.items():
        if key.startswith("5000.50."):
            a_prof.plot(prof.x_m * 1e3, prof.filtered_m * 1e9, label=key)
    a_prof.set_xlabel("along Z over the workpiece, mm")
    a_prof.set_ylabel("qz, Gaussian 2 mm, nm")
    a_prof.set_title("surface profile, 5000 mm/min, 50 m/s^3")
    for comp in ("none", "ff_is"):
        line = result.lines.get(f"productivity.{comp}")
        if line is not None:
            a_qz.plot(line.t_s, line.qz_m * 1e6, label=f"qz, {comp}")
    a_qz.axhline(QZ_TOLERANCE_M * 1e6, color="k", ls="--", lw=0.8)
    a_qz.axhline(-QZ_TOLERANCE_M * 1e6, color="k", ls="--", lw=0.8)
    a_qz.set_xlabel("time, s")
    a_qz.set_ylabel("qz, um")
    a_qz.set_title("productivity line, 5000 mm/min, 10 m/s^3")
    for a in (a_prof, a_qz):
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# Over the bus
# ----------------------------------------------------------------------------------------------
HOLD_BEFORE_LINE_S = 0.01
BUS_CELL = (5000.0, 50.0)
BUS_COMPS = ("none", "is", "ff_is")


@dataclass(frozen=True)
class BusLine:
    line: Line
    wall_s: float
    simulated_s: float

    @property
    def rtf(self) -> float:
        """Simulated seconds per wall-clock second of the bus run (real time: 1)."""
        return self.simulated_s / self.wall_s


def guide_axis(machine: UpAxis) -> AxisConfig | None:
    """The guide's qz channel on the line: the machine's other axis (up_axis.toml's GZ), if any."""
    others = [a for a in machine.config.axes if a.name != machine.axis.name]
    if len(others) > 1:
        raise ValueError(f"{machine.config.source}: one guide axis beside {machine.axis.name}, "
                         f"got {', '.join(a.name for a in others)}")
    return others[0] if others else None


def bus_line(machine: UpAxis, v_m_s: float, jerk_m_s3: float, comp: str) -> BusLine:
    """The line over the EtherCAT-like bus: the machine file's bench (the drives in CST behind
    their ESCs, the master's loops at the file's cycle), Z's load the coupled mechanics
    (:class:`drives.machine_sim.UpAxisSim`), the guide's qz channel (GZ) its force on the X slide
    (:class:`drives.machine_sim.UpAxisGuideSim`); boot, enable, hold, then Z's loop tracks the
    same (shaped) set-point as the model's line and, with ``ff_is``, GZ's loop plays the guide's
    feed-forward ``-p_zz z''_set`` open loop (zero otherwise), sample for sample with the
    acceleration Z's own feed-forward takes: both leave in the same cycle's frame."""
    import time

    from drives.machine_sim import UpAxisGuideSim, UpAxisSim
    from emulator.bench import make_bench

    if comp not in COMPS:
        raise ValueError(f"comp {comp!r}: one of {', '.join(COMPS)}")
    gz = guide_axis(machine)
    if comp == "ff_is" and gz is None:
        raise ValueError(f"{machine.config.source}: the guide's feed-forward needs the guide's "
                         "qz channel as an axis on the bus (up_axis.toml's GZ)")
    name = machine.axis.name
    bench = make_bench(machine.config, start_positions_m={a.name: 0.0 for a in machine.config.axes})
    drive = bench.drives[name]
    sim = UpAxisSim(drive.sim.config, machine.params, position_m=0.0)
    drive.sim = sim
    m = bench.master
    loop = m.axes[name].loop
    assert loop is not None
    guide_loop: AxisLoop | None = None
    if gz is not None:
        gdrive = bench.drives[gz.name]
        gsim = UpAxisGuideSim(gdrive.sim.config, position_m=0.0)
        gdrive.sim = gsim
        sim.attach_guide(gsim)
        guide_loop = m.axes[gz.name].loop
        assert guide_loop is not None and gz.controller is not None
    sp = line_setpoint(machine, v_m_s, jerk_m_s3, comp != "none",
                       constant_m=WORKPIECE_M + MARGIN_M)
    n = sp.position_m.size
    duration_s = n * machine.cycle_s
    guide_a = np.zeros(n + 16)
    if comp == "ff_is" and gz is not None:
        assert gz.controller is not None
        ahead = loop.design.delay_cycles
        acc = sp.acceleration_m_s2[np.minimum(np.arange(n) + ahead, n - 1)]
        guide_a[:n] = -acc * machine.p_zz_kg / gz.controller.model.current_gain
    timing: dict[str, float] = {}

    async def session() -> None:
        await m.boot()
        await m.enable()
        if guide_loop is not None:  # the guide's set-point is the feed-forward alone
            guide_loop.excite(np.zeros(round(HOLD_BEFORE_LINE_S / machine.cycle_s) + 16))
        await bench.clock.sleep(HOLD_BEFORE_LINE_S)
        start = loop.position(m.axes[name].loop_feedback_counts)
        sim.trace = []
        loop.record.clear()
        loop.recording = True
        loop.track(sp.position_m + start, sp.velocity_m_s, sp.acceleration_m_s2)
        if guide_loop is not None:
            guide_loop.excite(guide_a)
        t0 = time.perf_counter()
        await bench.clock.sleep(duration_s)
        timing["wall_s"] = time.perf_counter() - t0
        loop.recording = False

    bench.run(session())
    tr = np.asarray(sim.trace, dtype=float)
    sim.trace = None
    n = min(n, tr.shape[0])
    if n < sp.decel_start + 1:
        raise ValueError(f"the bus run recorded {tr.shape[0]} cycles of {sp.position_m.size}")
    y0 = tr[0, 1]
    cur = np.array([s.current_a for s in loop.record], dtype=float)
    current = np.full(n, np.nan)
    current[:min(n, cur.size)] = cur[:n]
    sp_n = Setpoint(sp.position_m[:n], sp.velocity_m_s[:n], sp.acceleration_m_s2[:n],
                    sp.accel_end, sp.decel_start)
    line = Line(v_m_s, jerk_m_s3, comp, sp_n, tr[:n, 0] - tr[0, 0], tr[:n, 1] - y0, tr[:n, 2],
                tr[:n, 3], tr[:n, 4], tr[:n, 5], current)
    return BusLine(line, timing["wall_s"], duration_s)


def bus_rows(machine: UpAxis, lines: dict[str, Line],
             profiles: dict[str, Profile]) -> dict[str, tuple[float, str, str]]:
    """``bus.p2p_nm.<cell>`` of :data:`BUS_CELL` for :data:`BUS_COMPS`, each beside the model's
    (the model line run here if the grid left it out), and the bus run's real-time factor."""
    out: dict[str, tuple[float, str, str]] = {}
    v_mm, j = BUS_CELL
    for comp in BUS_COMPS:
        key = cell_key(v_mm, j, comp)
        if key not in profiles:
            lines[key] = model_line(machine, v_mm / 6e4, j, comp)
            profiles[key] = surface_profile(lines[key])
        run = bus_line(machine, v_mm / 6e4, j, comp)
        lines[f"bus.{key}"] = run.line
        prof = surface_profile(run.line)
        profiles[f"bus.{key}"] = prof
        model = profiles[key].p2p_m
        verdict = "agrees" if bus_agrees(prof.p2p_m, model) else "DISAGREES"
        out[f"bus.p2p_nm.{key}"] = (prof.p2p_m * 1e9, "nm", f"model {model * 1e9:.2f} nm: "
                                    f"{verdict} (within {100 * BUS_TOLERANCE_REL:g} % or "
                                    f"{BUS_TOLERANCE_NM:g} nm)")
        out[f"bus.rtf.{key}"] = (run.rtf, "1", f"{run.simulated_s:.3f} s simulated in "
                                 f"{run.wall_s:.1f} s wall")
    return out
