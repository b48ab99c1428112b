"""The book's linear-motor stage (Precision Motion Control, Tan/Lee/Huang), reproduced: relay
auto-tuning, the disturbance observer, adaptive robust (sliding) control and learning control
(issue 17; seed-machines.md section 1).

Every row here runs on the model alone, not over the emulated bus (``servonet tune relay``,
cli/tune.py, is the relay over the bus): a sampled model of the stage at the book's own
simulation setting (1 ms sampling, the command held over each period, the plant integrated in
``SUBSTEPS`` compiled sub-steps with its friction's stick-slip), in the book's normalised form
(2.53-2.60, every force divided by the force gain K2, so in volts)::

    b x'' + a x' = u - F_friction(x') - F_ripple(x, x') - F_load(t),   b = M/K2, a = K1/K2

with ``Kp = 1/(a + fv)`` and ``Tp = b/(a + fv)``; positions in micrometres, the encoder's 1 um
counts, the command clipped at +/-10 V. The controllers are the master's own
(:mod:`master.controllers`: ``relay_tuning``, ``disturbance_observer``, ``sliding``, ``ilc``,
``pid``). The rows:

- ``relay.sim.*``: the book's simulation case, its own plant 10/(s (0.2685 s + 1)) with f1 0.5
  and f2 0.01 at the input, no quantisation; two experiments (h1, h2) = (2, 1.5) and (1, 0.7),
  20 s each, the limit cycle after 5 s fitted by least squares, Tp f1 f2 by the book's
  formulas (3.13) with Kp = 10 known. Each row carries the ``true`` value.
- ``relay.stage.*``: the same method on the stage of ``master/machines/pmlm.toml`` (its header
  says why the observer's nominal model 6.91e7/(s (s + 136.5)) um/V is the machine and the
  relay experiment's Tp = 0.073 s is not), heights ``STAGE_RELAY_HEIGHTS``; its f1 is the
  composite controller's Coulomb feed-forward below (the book: the relay's model initialises
  the PID and the friction feed-forward).
- ``dob`` / ``no_dob``: the rest-to-rest move with a load step; the composite controller
  (feed-forward b x_d'' + (a + fv) x_d' + f1 sgn(x_d'), PID placed at ``LOOP_BANDWIDTH_HZ``)
  without the observer, and with it in the integral's place (PD + observer: an integrator in
  both makes the stage hunt at every stop against the dry friction).
- ``sliding`` / ``pid``: out and back along the same move, no load; the PID (linear
  feed-forward, no friction compensation) against the adaptive robust law with the same poles,
  its Coulomb and ripple estimates from zero; the maximum over the return move.
- ``ilc``: a 20 mm out-and-back cosine over 2 s repeated 50 times, the PID alone at trial 1,
  the D-type update between trials (its gains the PID's times 0.5, a 50 Hz zero-phase Q).
- ``gantry.offset_peak_um.*``: the book's gantry schemes (ch. 4), not on this stage but on the
  default gantry over the emulated bus (:mod:`emulator.gantry_schemes`: slider off-centre, one
  carriage's friction worn beyond what the feed-forward knows).

The gains, the filter, the load, the moves and the ripple's fall with speed are not in the
book; the constants below say what was assumed (the fall is the machine file's
``cogging.half_amplitude_speed_m_s``, the drive plant's law). Over the bus, in cyclic torque,
the same composite, observer and sliding laws are ``[axes.X.controller]`` options
(master/machines/pmlm_cst.toml, tests/pmlm/test_cst_laws.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from emulator.gantry_schemes import offset_peaks_m
from emulator.machine_file import load_machine, moving_mass_kg, plant_effects
from emulator.reproduce.rows import Row
from master.config import AxisConfig, MachineConfig, shipped_machine_path
from master.controllers.composite import CompositeController
from master.controllers.disturbance_observer import DisturbanceObserver, QFilter
from master.controllers.ilc import DTypeIlc
from master.controllers.model import InertiaModel
from master.controllers.pid import PidController, PidGains, place_pid, smallest_derivative_filter
from master.controllers.relay_tuning import (
    RelayHeights,
    RelayIdentification,
    SinusoidFit,
    TwoChannelRelay,
    fit_sinusoid,
    identify_relay,
    whole_periods,
)
from master.controllers.sliding import SlidingController, SlidingGains
from master.controllers.state_feedback import design_radius

MACHINE_FILE = "pmlm.toml"
PERIOD_S = 1e-3  # the book's sampling (dSPACE DS1102 at 1 ms)
SUBSTEPS = 10  # plant sub-steps per period (0.1 ms: a tenth of the stage's 7.3 ms Tp)
UM = 1e6  # micrometres per metre


# ----------------------------------------------------------------------------------------------
# The stage model
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StageModel:
    """The normalised stage (module docstring): forces in command units (V), position in the
    record's unit (um for the stage, the book's unit-less one for the relay case).

    Tustin friction (2.56): ``[fc + (fs - fc) exp(-(|v|/vs)^2) + fv |v|] sgn(v)``, sticking while
    the other forces stay within fs. Ripple (2.130): ``A(v) (ar1 cos(w x) + ar2 sin(w x))``,
    w = 2 pi / pitch, its amplitude falling with speed as ``A(v) = 1 / (1 + |v| / v_ripple)``.
    ``load`` is a step of ``load_v`` at ``load_at_s``. ``counts_per_unit`` 0: no quantisation.
    """

    b: float
    a: float
    fc: float = 0.0
    fs: float = 0.0
    vs: float = 1.0
    fv: float = 0.0
    ar1: float = 0.0
    ar2: float = 0.0
    pitch: float = 1.0
    v_ripple: float = math.inf
    load_v: float = 0.0
    load_at_s: float = math.inf
    counts_per_unit: float = 0.0
    umax: float = 10.0

    @property
    def kp(self) -> float:
        return 1.0 / self.a

    @property
    def tp_s(self) -> float:
        return self.b / self.a

    def with_load(self, load_v: float, at_s: float) -> StageModel:
        return replace(self, load_v=load_v, load_at_s=at_s)


class Stage:
    """The model, sampled: :meth:`step` holds ``u`` over one period and returns the encoder."""

    def __init__(self, model: StageModel, period_s: float = PERIOD_S, x0: float = 0.0) -> None:
        self.m = model
        self.period_s = period_s
        self.t_s = 0.0
        self.x = x0
        self.v = 0.0

    def measured(self) -> float:
        c = self.m.counts_per_unit
        return float(round(self.x * c) / c) if c > 0.0 else self.x

    def step(self, u: float) -> float:
        m = self.m
        u = max(-m.umax, min(m.umax, u))
        self.x, self.v, self.t_s = _substeps(
            self.x, self.v, self.t_s, u, self.period_s / SUBSTEPS, SUBSTEPS, m.b, m.a + m.fv, m.fc,
            max(m.fs, m.fc), m.vs, m.ar1, m.ar2, 2.0 * math.pi / m.pitch, m.v_ripple, m.load_v,
            m.load_at_s)
        return self.measured()


@njit(cache=True)
def _substeps(x: float, v: float, t: float, u: float, dt: float, n: int, b: float, damping: float,
              fc: float, fs: float, vs: float, ar1: float, ar2: float, w: float, v_ripple: float,
              load_v: float, load_at_s: float) -> tuple[float, float, float]:
    """``n`` sub-steps of the mechanics under the held command ``u`` (compiled: the rows run
    some ten million of them)."""
    for _ in range(n):
        amp = 1.0 / (1.0 + abs(v) / v_ripple)
        drive = u - amp * (ar1 * math.cos(w * x) + ar2 * math.sin(w * x))
        if t >= load_at_s:
            drive -= load_v
        if v == 0.0:
            if abs(drive) <= fs:  # sticking: the dry friction takes whatever the rest is
                t += dt
                continue
            s = 1.0 if drive > 0.0 else -1.0
        else:
            s = 1.0 if v > 0.0 else -1.0
        dry = fc + (fs - fc) * math.exp(-((v / vs) ** 2))
        # the linear damping implicit (stable at any sub-step), the dry friction explicit
        vn = (v + dt / b * (drive - dry * s)) / (1.0 + dt * damping / b)
        if vn * s < 0.0:  # the friction stops the stage inside the sub-step
            vn = 0.0
        x += 0.5 * (v + vn) * dt
        v = vn
        t += dt
    return x, v, t


# ----------------------------------------------------------------------------------------------
# Relay auto-tuning: the book's simulation case
# ----------------------------------------------------------------------------------------------
BOOK_RELAY_KP = 10.0
BOOK_RELAY_TP_S = 0.2685
BOOK_RELAY_F1 = 0.5
BOOK_RELAY_F2 = 0.01
BOOK_RELAY_HEIGHTS = (RelayHeights(2.0, 1.5), RelayHeights(1.0, 0.7))
RELAY_RECORD_S = 20.0  # each experiment: 20 s, the first 5 s of transient left out
RELAY_SETTLE_S = 5.0


def relay_model(kp: float = BOOK_RELAY_KP, tp_s: float = BOOK_RELAY_TP_S,
                f1: float = BOOK_RELAY_F1, f2: float = BOOK_RELAY_F2) -> StageModel:
    """The relay simulation's plant (3.7) ``b x'' = -a x' + u - f1 sgn(x') - f2 x'``."""
    return StageModel(b=tp_s / kp, a=1.0 / kp, fc=f1, fs=f1, fv=f2)


@dataclass(frozen=True)
class RelayRecord:
    t_s: np.ndarray
    error: np.ndarray  # r - x
    command: np.ndarray
    fit: SinusoidFit
    window: tuple[float, float]  # the fitted span, s


def relay_experiment(model: StageModel, heights: RelayHeights, *, record_s: float = RELAY_RECORD_S,
                     settle_s: float = RELAY_SETTLE_S, period_s: float = PERIOD_S) -> RelayRecord:
    """The two-channel relay around a reference at rest, the limit cycle fitted."""
    stage = Stage(model, period_s)
    relay = TwoChannelRelay(heights, period_s)
    n = int(round(record_s / period_s))
    e = np.empty(n)
    u = np.empty(n)
    y = stage.measured()
    for k in range(n):
        e[k] = -y
        u[k] = relay.step(e[k])
        y = stage.step(u[k])
    t = np.arange(n) * period_s
    tw, ew = whole_periods(t, e, settle_s)
    return RelayRecord(t, e, u, fit_sinusoid(tw, ew), (float(tw[0]), float(tw[-1])))


def relay_tune(model: StageModel, heights: tuple[RelayHeights, RelayHeights], kp: float,
               **kw: Any) -> tuple[RelayIdentification, tuple[RelayRecord, RelayRecord]]:
    """Both experiments and the identification by the book's formulas as printed (no dead
    time: the model's relay acts in the sample it sees the error; the hold's half period is
    within the describing function's own few per cent, and correcting for it alone does not
    consistently help, tests/pmlm)."""
    r1 = relay_experiment(model, heights[0], **kw)
    r2 = relay_experiment(model, heights[1], **kw)
    return identify_relay(heights, (r1.fit, r2.fit), kp), (r1, r2)


# ----------------------------------------------------------------------------------------------
# The stage of the machine file
# ----------------------------------------------------------------------------------------------
COMMAND_SPAN_V = 10.0  # the +/-10 V command spans the amplifier's +/-bus voltage


def default_pmlm_config() -> MachineConfig:
    return load_machine(shipped_machine_path(MACHINE_FILE))


@dataclass(frozen=True)
class StagePhysics:
    """K1 (N s/m, electrical and viscous), K2 (N/V), M (kg) of the machine file's axis."""

    k1_n_s_m: float
    k2_n_v: float
    mass_kg: float

    @property
    def kp_m_s_v(self) -> float:
        return self.k2_n_v / self.k1_n_s_m

    @property
    def tp_s(self) -> float:
        return self.mass_kg / self.k1_n_s_m


def stage_physics(axis: AxisConfig) -> tuple[StagePhysics, float, float]:
    """(K1, K2, M), and the electrical and viscous parts of K1 (N s/m), from the axis's motor
    and plant (the machine file's header: K1 = Ke Kf / Ra + D, K2 = G Kf / Ra)."""
    p = axis.motor.params
    if axis.motor.kind != "linear":
        raise ValueError(f"axes.{axis.name}.motor.kind: the book's stage is a linear motor "
                         f"(is {axis.motor.kind!r})")
    kf, ke, ra = (float(p[k]) for k in ("force_constant_n_a", "back_emf_v_s_m", "resistance_ohm"))
    gain = float(p["bus_voltage_v"]) * float(p.get("max_modulation", 1.0)) / COMMAND_SPAN_V
    viscous = sum(e.params()["fv_n_s_m"] for e in plant_effects(axis)
                  if e.name in ("viscous_friction", "motor_viscous_friction"))
    electrical = ke * kf / ra
    return StagePhysics(electrical + viscous, gain * kf / ra, moving_mass_kg(axis)), electrical, viscous


def stage_from_machine(config: MachineConfig | None = None, axis_name: str = "X") -> StageModel:
    """The axis as the normalised model in um and V (forces / K2, positions x 1e6)."""
    config = config or default_pmlm_config()
    axis = config.axis(axis_name)
    phys, electrical, viscous = stage_physics(axis)
    k2 = phys.k2_n_v
    fc = fs = 0.0
    vs, ar1, ar2, pitch, v_ripple = 1.0, 0.0, 0.0, 1.0, math.inf
    for e in plant_effects(axis):
        q = e.params()
        if e.name == "coulomb_friction":
            fc += q["fc_n"] / k2
        elif e.name == "stribeck_friction":
            fs += q["dfs_n"] / k2
            vs = q["vs_m_s"] * UM
        elif e.name == "cogging":
            # A sin(w x + phi) = A sin(phi) cos(w x) + A cos(phi) sin(w x)
            ar1 = q["amplitude_n"] * math.sin(q["phase_rad"]) / k2
            ar2 = q["amplitude_n"] * math.cos(q["phase_rad"]) / k2
            pitch = q["period_m"] * UM
            # the ripple's fall with speed, as the drive's plant has it (drives/plant/effects.py)
            half = q.get("half_amplitude_speed_m_s", 0.0)
            v_ripple = half * UM if half > 0.0 else math.inf
    return StageModel(b=phys.mass_kg / k2 / UM, a=electrical / k2 / UM, fc=fc, fs=fc + fs, vs=vs,
                      fv=viscous / k2 / UM, ar1=ar1, ar2=ar2, pitch=pitch,
                      v_ripple=v_ripple, counts_per_unit=axis.scaling.counts_per_m / UM)


def minimum_jerk(t_s: np.ndarray, distance: float, start_s: float, duration_s: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration of the rest-to-rest minimum-jerk move."""
    s = np.clip((t_s - start_s) / duration_s, 0.0, 1.0)
    x = distance * (10 * s**3 - 15 * s**4 + 6 * s**5)
    v = distance / duration_s * (30 * s**2 - 60 * s**3 + 30 * s**4)
    a = distance / duration_s**2 * (60 * s - 180 * s**2 + 120 * s**3)
    inside = (t_s >= start_s) & (t_s <= start_s + duration_s)
    return x, np.where(inside, v, 0.0), np.where(inside, a, 0.0)


@dataclass(frozen=True)
class Reference:
    t_s: np.ndarray
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray


def move(distance_um: float, duration_s: float, record_s: float, start_s: float = 0.5,
         period_s: float = PERIOD_S) -> Reference:
    t = np.arange(int(round(record_s / period_s))) * period_s
    return Reference(t, *minimum_jerk(t, distance_um, start_s, duration_s))


@dataclass(frozen=True)
class Tracking:
    t_s: np.ndarray
    reference: np.ndarray
    position: np.ndarray  # encoder, um
    command: np.ndarray  # V
    estimate: np.ndarray  # the observer's d_hat (V), or zeros

    @property
    def error(self) -> np.ndarray:
        return self.reference - self.position

    @property
    def max_error_um(self) -> float:
        return float(np.max(np.abs(self.error)))

    @property
    def rms_error_um(self) -> float:
        return float(np.sqrt(np.mean(self.error**2)))


@dataclass(frozen=True)
class Composite:
    """The book's composite controller (2.2.5): u = u_FF + PID(e) [- d_hat], the feed-forward
    b x_d'' + (a + fv) x_d'' on the nominal model, optionally + fc^ sgn(x_d') (friction)."""

    nominal: InertiaModel  # gain 1/(a + fv) um/(V s), time constant
    gains: PidGains
    observer: QFilter | None = None
    coulomb_v: float = 0.0
    derivative_filter_s: float = 0.0


def composite_for(stage: StageModel, poles_1_s: tuple[complex, ...], *,
                  observer: QFilter | None = None, coulomb_v: float = 0.0) -> Composite:
    nominal = InertiaModel.from_transfer_function(1.0 / (stage.a + stage.fv),
                                                  stage.b / (stage.a + stage.fv))
    gains = place_pid(nominal, poles_1_s)
    radius = design_radius(poles_1_s, PERIOD_S)
    # the Tustin derivative alone has its pole at z = -1 (pid.py): the smallest filter that
    # keeps the sampled loop as fast as its design
    tf = smallest_derivative_filter(gains, nominal, PERIOD_S, radius=radius)
    return Composite(nominal, gains, observer, coulomb_v, tf)


def run_composite(stage_model: StageModel, ref: Reference, ctl: Composite,
                  feedforward: np.ndarray | None = None) -> Tracking:
    """One trial of the composite controller (``feedforward``: a learned one added, ILC)."""
    h = float(ref.t_s[1] - ref.t_s[0])
    stage = Stage(stage_model, h, float(ref.x[0]))
    pid = PidController(ctl.gains, ctl.derivative_filter_s, h, stage_model.umax)
    nominal = ctl.nominal
    dob = None
    if ctl.observer is not None:
        dob = DisturbanceObserver(nominal.gain_per_s_a, nominal.time_constant_s, ctl.observer, h)
    # the master's composite law (no bus here: the observer pairs each position with the last
    # command; it estimates what the friction feed-forward leaves)
    law = CompositeController(pid, stage_model.umax, feedforward=nominal, coulomb=ctl.coulomb_v,
                              observer=dob, observer_delay_cycles=0)
    law.reset(float(ref.x[0]))
    n = len(ref.t_s)
    y = np.empty(n)
    u = np.empty(n)
    d = np.zeros(n)
    pos = stage.measured()
    for k in range(n):
        y[k] = pos
        extra = 0.0 if feedforward is None else float(feedforward[k])
        u[k] = law.step(float(ref.x[k]), pos, float(ref.v[k]), float(ref.a[k]), extra)
        d[k] = law.estimate
        pos = stage.step(u[k])
    return Tracking(ref.t_s, ref.x, y, u, d)


def run_sliding(stage_model: StageModel, ref: Reference, gains: SlidingGains,
                initial: dict[str, float]) -> tuple[Tracking, dict[str, float]]:
    """One run of the adaptive robust controller; the estimates at the end."""
    h = float(ref.t_s[1] - ref.t_s[0])
    stage = Stage(stage_model, h, float(ref.x[0]))
    ctl = SlidingController(gains, initial, stage_model.pitch, h, stage_model.umax)
    ctl.reset(float(ref.x[0]))
    n = len(ref.t_s)
    y = np.empty(n)
    u = np.empty(n)
    pos = stage.measured()
    for k in range(n):
        y[k] = pos
        u[k] = ctl.step(float(ref.x[k]), float(ref.v[k]), float(ref.a[k]), pos)
        pos = stage.step(u[k])
    return Tracking(ref.t_s, ref.x, y, u, np.zeros(n)), dict(ctl.estimates)


def sliding_gains_for(stage: StageModel, bandwidth_hz: float, *, boundary_layer: float,
                      k_robust: float, rates: dict[str, float]) -> SlidingGains:
    """The sliding law's three poles at one bandwidth w: s -> 0 at Kv/b = w, then
    p^2 + lambda2 p + lambda1 with lambda2 = 2 zeta w, lambda1 = w^2 (zeta 0.7071): the PID
    of :func:`composite_for` has the same three poles' magnitude."""
    w = 2.0 * math.pi * bandwidth_hz
    return SlidingGains(lambda1=w * w, lambda2=2.0 * 0.7071 * w, kv=stage.b * w, k_robust=k_robust,
                        boundary_layer=boundary_layer, rates=rates)


def out_and_back(distance_um: float, duration_s: float, pause_s: float = 1.0,
                 start_s: float = 0.5, period_s: float = PERIOD_S) -> Reference:
    """The rest-to-rest move out, a pause, and the same move back; then ``pause_s`` at rest."""
    record_s = start_s + 2.0 * (duration_s + pause_s)
    t = np.arange(int(round(record_s / period_s))) * period_s
    x1, v1, a1 = minimum_jerk(t, distance_um, start_s, duration_s)
    x2, v2, a2 = minimum_jerk(t, -distance_um, start_s + duration_s + pause_s, duration_s)
    return Reference(t, x1 + x2, v1 + v2, a1 + a2)


# ----------------------------------------------------------------------------------------------
# The experiments and their rows
# ----------------------------------------------------------------------------------------------
#: Closed-loop poles of the composite controller's PID: 40 Hz, one real, a pair at zeta 0.7071
#: (the book gives no gains; the document's assumption is 20-50 Hz at 1 kHz).
LOOP_BANDWIDTH_HZ = 40.0
#: The observer's Q-filter: 150 Hz, zeta 0.7071 (the book gives no values).
Q_FILTER = QFilter(150.0, 0.7071)
#: The relay on the stage: heights (V) whose limit cycles (25 and 53 rad/s) stay well below the
#: 1 kHz sampling's reach, h2 above the Coulomb level (the book: a cycle needs h2 > f1).
STAGE_RELAY_HEIGHTS = (RelayHeights(0.1, 0.8), RelayHeights(0.05, 0.4))
STAGE_RELAY_RECORD_S = 5.0
#: The book's observer experiment (Figs 2.33, 2.43-2.44): about 0 -> 2.5e5 um over 10 s with a
#: load disturbance. Assumed: a minimum-jerk move of 8 s from t = 0.5 s, the load a 4 N step
#: (the book gives no size) at 5 s, mid-move at full speed.
MOVE_UM = 2.5e5
MOVE_S = 8.0
RECORD_S = 10.0
LOAD_STEP_N = 4.0
LOAD_AT_S = 5.0
#: The sliding experiment: the same move out and back (not given); the rows are the return
#: move's, the estimates having adapted on the way out.
SLIDING_PAUSE_S = 1.0
SLIDING_RATE = 1e-4  # each friction and ripple estimate's adaptation rate (V per um/s per s)
SLIDING_BOUNDARY_UM_S = 500.0  # Phi: a few encoder counts' worth of velocity noise
#: The learning experiment (not given): a 20 mm out-and-back cosine over 2 s from rest,
#: 50 trials, the composite PID without friction feed-forward, the learning gains the PID's
#: scaled by 0.5, the Q-filter a 50 Hz second-order zero-phase Butterworth.
ILC_DISTANCE_UM = 2.0e4
ILC_PERIOD_S = 2.0
ILC_TRIALS = 50
ILC_GAMMA = 0.5
ILC_Q_HZ = 50.0


def loop_poles(bandwidth_hz: float = LOOP_BANDWIDTH_HZ) -> tuple[complex, ...]:
    w = 2.0 * math.pi * bandwidth_hz
    return (complex(-w, 0.0), complex(-0.7071 * w, 0.7071 * w), complex(-0.7071 * w, -0.7071 * w))


def cosine_trial(distance_um: float, period_s: float, step_s: float = PERIOD_S) -> Reference:
    """``x_d = D/2 (1 - cos(2 pi t / T))``: out and back once, from rest."""
    t = np.arange(int(round(period_s / step_s))) * step_s
    w = 2.0 * math.pi / period_s
    half = 0.5 * distance_um
    return Reference(t, half * (1.0 - np.cos(w * t)), half * w * np.sin(w * t),
                     half * w * w * np.cos(w * t))


class TrueRow(Row):
    """A row with the simulation's ``true`` value beside the published and emulated ones."""

    def __init__(self, key: str, published: float | None, emulated: float, unit: str,
                 true: float, note: str = "") -> None:
        super().__init__(key, published, emulated, unit, note)
        object.__setattr__(self, "true", true)

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["true"] = float(self.true)  # type: ignore[attr-defined]
        return d


@dataclass
class PmlmReproduction:
    rows: list[Row]
    relay_sim: tuple[RelayRecord, RelayRecord]
    relay_stage: tuple[RelayRecord, RelayRecord]
    runs: dict[str, Tracking] = field(default_factory=dict)
    ilc_max_um: list[float] = field(default_factory=list)
    estimates: dict[str, float] = field(default_factory=dict)


def reproduce_pmlm(config: MachineConfig | None = None, *, load_step_n: float = LOAD_STEP_N,
                   ilc_trials: int = ILC_TRIALS, relay_true: tuple[float, float, float, float] = (
                       BOOK_RELAY_KP, BOOK_RELAY_TP_S, BOOK_RELAY_F1, BOOK_RELAY_F2),
                   gantry: bool = True, gantry_config: MachineConfig | None = None,
                   ) -> PmlmReproduction:
    """Run the experiments (module docstring) and return the rows.

    With ``gantry`` the ``gantry.offset_peak_um.*`` rows too: the book's three synchronisation
    schemes on the default gantry over the emulated bus (:mod:`emulator.gantry_schemes`;
    ``gantry_config`` instead of its machine), about 15 s of simulation."""
    if ilc_trials < 1:
        raise ValueError(f"ilc_trials ({ilc_trials}) must be at least 1")
    config = config or default_pmlm_config()
    rows: list[Row] = []
    # relay, the book's simulation case
    kp, tp, f1, f2 = relay_true
    book = (kp, tp, f1, f2) == (BOOK_RELAY_KP, BOOK_RELAY_TP_S, BOOK_RELAY_F1, BOOK_RELAY_F2)
    sim, sim_records = relay_tune(relay_model(kp, tp, f1, f2), BOOK_RELAY_HEIGHTS, kp)
    for key, pub, value, true, unit in (("relay.sim.tp_s", 0.265, sim.tp_s, tp, "s"),
                                        ("relay.sim.f1", 0.5104, sim.f1, f1, "command"),
                                        ("relay.sim.f2", 0.0065, sim.f2, f2, "command s/unit")):
        rows.append(TrueRow(key, pub if book else None, value, unit, true,
                            "book's simulation, Kp known" if key.endswith("tp_s") else ""))
    # the stage
    stage = stage_from_machine(config)
    phys, _, _ = stage_physics(config.axis("X"))
    k2 = phys.k2_n_v
    linear_kp = 1.0 / (stage.a + stage.fv)
    found, stage_records = relay_tune(stage, STAGE_RELAY_HEIGHTS, 1.0 / stage.a,
                                      record_s=STAGE_RELAY_RECORD_S, settle_s=2.0)
    rows += [
        TrueRow("relay.stage.tp_s", None, found.tp_s, "s", stage.b * linear_kp,
                "book's experiment (another set-up): 0.073"),
        TrueRow("relay.stage.f1_v", None, found.f1, "V", stage.fc, "book's experiment: 0.238"),
    ]
    loaded = stage.with_load(load_step_n / k2, LOAD_AT_S)
    ref = move(MOVE_UM, MOVE_S, RECORD_S)
    with_dob = composite_for(loaded, loop_poles(), observer=Q_FILTER, coulomb_v=found.f1)
    # the observer takes the integral's place (an integrator in each fights the dry friction:
    # the stage hunts at every stop)
    with_dob = replace(with_dob, gains=replace(with_dob.gains, ki=0.0))
    no_dob = composite_for(loaded, loop_poles(), coulomb_v=found.f1)
    runs = {"dob": run_composite(loaded, ref, with_dob), "no_dob": run_composite(loaded, ref, no_dob)}
    load_note = f"{load_step_n:g} N step at {LOAD_AT_S:g} s"
    rows += [
        Row("dob.tracking_error_max_um", None, runs["dob"].max_error_um, "um",
            f"published < 7 um; {load_note}"),
        Row("no_dob.tracking_error_max_um", None, runs["no_dob"].max_error_um, "um",
            "the load step shows"),
    ]
    # sliding against the PID it contains, out and back, the return move's maximum
    back = out_and_back(MOVE_UM, MOVE_S, SLIDING_PAUSE_S)
    ret = back.t_s >= 0.5 + MOVE_S + 0.5 * SLIDING_PAUSE_S
    pid = composite_for(stage, loop_poles())
    runs["pid"] = run_composite(stage, back, pid)
    rates = {k: SLIDING_RATE for k in ("fc", "ar1", "ar2")}
    gains = sliding_gains_for(stage, LOOP_BANDWIDTH_HZ, boundary_layer=SLIDING_BOUNDARY_UM_S,
                              k_robust=0.0, rates=rates)
    runs["sliding"], estimates = run_sliding(stage, back, gains,
                                             {"a": stage.a + stage.fv, "b": stage.b})
    rows += [
        Row("sliding.tracking_error_max_um", None,
            float(np.max(np.abs(runs["sliding"].error[ret]))), "um", "published < 8 um; return move"),
        Row("pid.tracking_error_max_um", 15.0, float(np.max(np.abs(runs["pid"].error[ret]))), "um",
            "return move"),
        TrueRow("sliding.fc_hat_v", None, estimates["fc"], "V", stage.fc, "adapted Coulomb level"),
    ]
    # learning
    trial = cosine_trial(ILC_DISTANCE_UM, ILC_PERIOD_S)
    ilc_pid = composite_for(stage, loop_poles())
    ilc = DTypeIlc(ilc_pid.gains.kp, ilc_pid.gains.kd, PERIOD_S, ILC_GAMMA, ILC_Q_HZ,
                   ki=ilc_pid.gains.ki)
    uf = np.zeros(len(trial.t_s))
    by_trial: list[float] = []
    for _ in range(ilc_trials):
        r = run_composite(stage, trial, ilc_pid, uf)
        by_trial.append(r.max_error_um)
        uf = ilc.update(uf, r.error)
    runs["ilc.first"] = run_composite(stage, trial, ilc_pid)
    runs["ilc.last"] = r
    published_ilc = 15.0 if ilc_trials == ILC_TRIALS else None
    rows.append(Row(f"ilc.tracking_error_max_um_at_iteration_{ilc_trials}", published_ilc,
                    by_trial[-1], "um", "published 15 um at iteration 50"))
    rows.append(Row("ilc.tracking_error_max_um_at_iteration_1", None, by_trial[0], "um",
                    "the composite PID alone"))
    if gantry:
        rows += gantry_rows(gantry_config)
    return PmlmReproduction(rows, sim_records, stage_records, runs, by_trial, estimates)


def gantry_rows(config: MachineConfig | None = None) -> list[Row]:
    """``gantry.offset_peak_um.<scheme>``: peak x1 - x2 of one beam move under each scheme (the
    book, ch. 4: about 5 um fully co-ordinated, the best of the three)."""
    peaks_m = offset_peaks_m(config)
    notes = {"master_slave": "X2 follows X1's actual position; book: the worst",
             "setpoint": "one trajectory to both; book: between the two",
             "fully_coordinated": "one trajectory, offset fed back as force; book: about 5 um"}
    return [Row(f"gantry.offset_peak_um.{name}", 5.0 if name == "fully_coordinated" else None,
                peak * 1e6, "um", notes[name]) for name, peak in peaks_m.items()]


def plot_pmlm(result: PmlmReproduction, path: Path) -> None:
    """The relay limit cycles with their fitted sinusoids; dob against no_dob; sliding against
    pid; the learning's maximum error by iteration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 8))
    for a, records, title in ((axes[0, 0], result.relay_sim, "relay, the book's simulation"),
                              (axes[0, 1], result.relay_stage, "relay on the stage (um)")):
        for rec, colour in zip(records, ("C0", "C1"), strict=True):
            sel = (rec.t_s >= rec.window[0]) & (rec.t_s <= rec.window[1])
            a.plot(rec.t_s[sel], rec.error[sel], colour, lw=0.8, label="error (limit cycle)")
            a.plot(rec.t_s[sel], rec.fit(rec.t_s[sel]), colour + "--", lw=1.2,
                   label=f"fit: a {rec.fit.amplitude:.4g}, w {rec.fit.omega_rad_s:.4g} rad/s")
        a.set_title(title)
        a.set_xlabel("time, s")
        a.legend(fontsize=7)
    r = result.runs
    a = axes[0, 2]
    for name, colour in (("no_dob", "C3"), ("dob", "C2")):
        a.plot(r[name].t_s, r[name].error, colour, lw=0.8, label=name)
    a.set_title("rest-to-rest move with a load step: error, um")
    a.set_xlabel("time, s")
    a = axes[1, 0]
    for name, colour in (("pid", "C3"), ("sliding", "C0")):
        a.plot(r[name].t_s, r[name].error, colour, lw=0.8, label=name)
    a.set_title("out and back: error, um")
    a.set_xlabel("time, s")
    a = axes[1, 1]
    for name, colour in (("ilc.first", "C3"), ("ilc.last", "C2")):
        a.plot(r[name].t_s, r[name].error, colour, lw=0.8, label=name)
    a.set_title("learning trial: error, um (first, last)")
    a.set_xlabel("time, s")
    a = axes[1, 2]
    a.plot(np.arange(1, len(result.ilc_max_um) + 1), result.ilc_max_um, "o-", ms=3)
    a.axhline(15.0, color="k", ls="--", lw=0.8, label="book: 15 um at 50")
    a.set_title("learning: maximum error by iteration, um")
    a.set_xlabel("iteration")
    for a in axes.flat:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
