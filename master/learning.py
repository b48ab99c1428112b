"""Iterative learning control in the master, for any machine file (issue 16; the SCARA report's
off-line ILC, seed-machines.md 3.2).

Between repetitions of one motion the master updates a feed-forward force table per axis,
one entry per bus cycle (6.9)::

    F(k+1) = Q( F(k) + lambda L E(k) )

- ``E(k)`` the following error record of trial k (set-point - position, the master's own
  measure, :meth:`master.axis.Axis.account`), ``F(k)`` the table played in trial k;
- ``PS`` the process sensitivity P/(1 + PC): from the force offset to the position, with the
  axis's feedback (here the drive's cascade) closed, so that ``E(k+1) = E(k) - PS dF``;
- ``L`` its inverse, made stable and causal by Tomizuka's zero-phase-error tracking controller
  (ZPETC): the zeros of PS outside (or too near) the unit circle are not inverted but
  mirrored, so that ``L PS = |B_u(e^jw)|^2 / B_u(1)^2``, real, without phase error; its
  preview (delay + the mirrored zeros) is available because the whole trial is known between
  trials;
- ``Q`` a zero-phase Butterworth low-pass (``scipy.signal.filtfilt``: forwards and backwards,
  the magnitude squared, no phase), which stops the learning where the model is wrong or the
  error does not repeat (quantisation, modes the model leaves out);
- ``lambda`` the learning factor.

The error evolves as ``E(k+1) = Q (1 - lambda L PS) E(k)`` (6.10) for a repeated reference,
so the learning converges monotonically in the 2-norm when ``max_w |Q (1 - lambda L PS)| < 1``
(6.11). :class:`AxisLearning` computes that norm before it learns and refuses a setting whose
norm is above 1, with the number in the message; ``PS`` for the check may be other models than
the one L is built on (other poses, a measured FRF), as the report checked its stretched-pose L
against the folded pose.

The model of an axis (:meth:`ProcessSensitivity.from_axis`) comes from the machine file: the
moving mass the feed-forward uses, the drive's cascade as its ``[axes.X.loops]`` describe it
(velocity PI and position P designed from the bandwidths as the drive profile designs them),
sampled with a zero-order hold at the bus cycle. An axis whose loop the master closes itself
(cst, ``[axes.X.controller]``) has its model from that loop (:meth:`ProcessSensitivity.
from_loop`: the law and gains as configured, on the identified plant of the controller table,
with the bus's one cycle of delay). A machine with another model (a two-mass joint, an
identified one) passes its own (:meth:`ProcessSensitivity.from_continuous`).

The table is played over the bus, in step with the set-point: :class:`ForceTable` hands the
axis one force per cycle, added to the model feed-forward in the torque offset 0x60B2 of the
RPDO (:meth:`master.axis.Axis._setpoint`), or on a cst axis to the current of the master's loop
in the same cycle, before the loop's current limit (:meth:`master.axis.Axis.loop_step`; sent
in the target torque 0x6071), and keeps the following error of each cycle. Tables are saved to
and loaded from a JSON file (:func:`save_tables`, :func:`load_tables`).

Three facts shape the repetitions (:func:`learn`). A trial is a repetition only if the bus's
acyclic traffic meets it at the same cycles: every trial starts at the same phase of the
heartbeat period (:func:`wait_repetition_phase`). It is one only if it starts from the state
the others start from: the motion is run once before trial 1, since homing leaves the
friction and the drive's integrators otherwise than the motion's own end does. And the law
assumes the table acts as the model says: before the first trial the drive's factor group is
read back and compared with the file's (:func:`check_table_scaling`), and from trial 2 on the
measured error change is compared with the model's prediction (:func:`response_gain`); an axis
on which the table does not act (a saturated drive, an offset the drive ignores) is not learned
on further, its last good table kept.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import signal

if TYPE_CHECKING:
    from fieldbus.cia402.scaling import ScalingFactors
    from master.axis import Axis
    from master.config import AxisConfig
    from master.machine import MachineController

#: The drive profile's loop defaults (what a machine file that leaves a key out runs with; the
#: drive's LoopConfig, which the master does not import: it knows the drive by its parameters).
DRIVE_LOOP_DEFAULTS = {"current_bandwidth_hz": 800.0, "velocity_bandwidth_hz": 100.0,
                       "velocity_integral_ratio": 4.0, "velocity_filter_hz": 1000.0,
                       "position_bandwidth_hz": 20.0, "velocity_rate_hz": 4000.0}
#: An axis whose error answers a table change with less than this fraction of what its model
#: predicts is not learned on further (the table does not act: saturation, an unmapped offset).
MIN_RESPONSE_GAIN = 0.25
#: The drive's and the master's force per mille of rated torque may differ by this fraction
#: (0x6076 is whole mN m: 9549 for 9549.3) before :func:`check_table_scaling` refuses.
SCALING_TOLERANCE = 0.01
#: The default motion keeps a cst loop's ramp lag (:func:`loop_lag_s`) within this fraction of
#: the axis's following-error window (trial 1 is unlearned: an I-PD lags by k1/ki x velocity).
LAG_WINDOW_FRACTION = 0.25
#: ... and an axis whose drive closes the loop (csp) to a speed at which one cycle's travel is
#: within this fraction of its window: the master's following error compares the target sent
#: last cycle with the position now (master/axis.py, "Timing of the following error"), so a
#: cycle's travel is in it at any speed (pmlm.toml at a 4 ms cycle faulted at 1.18 mm of its
#: 1 mm window 32 ms into the move at half its velocity limit).
CYCLE_TRAVEL_WINDOW_FRACTION = 0.5
#: A table change whose predicted effect is below this many encoder counts (rms over the
#: record) is not judged by :func:`response_gain`: late in learning the change is at the
#: count, and the ratio is the quantisation's (pmlm, learning factor 0.5: 0.11, a good table
#: given up).
MIN_RESOLVED_COUNTS = 1.0
#: Points of the frequency grid the convergence norm is taken on (0 to Nyquist).
NORM_GRID_POINTS = 4096
#: Zeros of PS at or beyond this radius (unstable, or on the unit circle), or on the left half of
#: the z-plane away from the origin (they ring at Nyquist when inverted), are not inverted by the
#: ZPETC but mirrored. A lightly damped zero inside (a flexible axis's anti-resonance) is
#: inverted: mirrored, its small B_u(1) would scale L PS far above 1 beyond it.
ZPETC_ZERO_RADIUS = 1.0
#: A zero this close to z = 1 is the feedback's integrator (see :func:`_unacceptable`).
ZPETC_UNIT_ZERO_TOLERANCE = 1e-3


class ConvergenceError(ValueError):
    """A learning setting whose convergence norm max_w |Q (1 - lambda L PS)| is not below 1."""

    def __init__(self, axis: str, norm: float, at_hz: float, detail: str = "") -> None:
        self.axis, self.norm, self.at_hz = axis, norm, at_hz
        super().__init__(f"learning on axis {axis}: convergence norm max|Q(1 - L PS)| = {norm:.3f} "
                         f"(at {at_hz:.1f} Hz) is above 1; the learning would not converge"
                         + (f" ({detail})" if detail else "") + ": lower the Q cut-off or the "
                         "learning factor")


# ---------------------------------------------------------------------------------------------
# the model: sampled process sensitivity
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProcessSensitivity:
    """PS(z) = num(z^-1) / den(z^-1), from the force table entry of cycle i (N) to the
    position change the following error record sees (m), at ``period_s``: a force added in
    cycle i changes error sample j >= i + 1 by ``-h[j - i]``."""

    num: np.ndarray
    den: np.ndarray
    period_s: float

    @classmethod
    def from_continuous(cls, num_s: Sequence[float] | np.ndarray, den_s: Sequence[float] | np.ndarray,
                        period_s: float,
                        delay_cycles: int = 0) -> ProcessSensitivity:
        """A continuous PS(s) (force -> position) sampled with a zero-order hold (the table
        entry is held over its cycle), plus ``delay_cycles`` whole cycles of transport."""
        numd, dend, _ = signal.cont2discrete((np.asarray(num_s, float), np.asarray(den_s, float)),
                                             period_s, method="zoh")
        b = np.trim_zeros(np.atleast_1d(np.squeeze(numd)), "f")
        a = np.atleast_1d(np.squeeze(dend))
        # lfilter form in z^-1: pad num to the length of den (the hold's one-sample delay)
        b = np.r_[np.zeros(len(a) - len(b)), b]
        b = np.r_[np.zeros(delay_cycles), b]
        a = np.r_[a, np.zeros(delay_cycles)]
        return cls(b / a[0], a / a[0], period_s)

    @classmethod
    def from_axis(cls, axis: AxisConfig, cycle_s: float) -> ProcessSensitivity:
        """The machine-file model of a drive-closed axis (csp): moving mass M with its
        viscous friction D (split in two masses by a ``resonance`` effect, the encoder on the
        motor side), current loop (first order at its bandwidth), velocity PI on the filtered
        velocity estimate (difference quotient at the velocity rate), position P;
        y/F = P Gc / (1 + P Gc Cv (kp + Hv s))."""
        ff = axis.feedforward
        if ff.mass_kg is None:
            raise ValueError(f"axes.{axis.name}.feedforward.mass_kg: the learning's model needs the "
                             "moving mass (load the file with emulator.machine_file.load_machine, "
                             "or give it)")
        if axis.mode != "csp":
            raise ValueError(f"axes.{axis.name}.mode: the machine-file model is of a drive-closed "
                             f"csp axis, not {axis.mode!r}; pass a ProcessSensitivity")
        lp = {**DRIVE_LOOP_DEFAULTS, **dict(axis.loops)}
        mass = float(ff.mass_kg)
        damping = sum(float(getattr(e, "fv_n_s_m", 0.0)) for e in (ff.effects or ()))
        wc = 2 * math.pi * lp["current_bandwidth_hz"]
        wv = 2 * math.pi * lp["velocity_bandwidth_hz"]
        kv = float(lp.get("velocity_kp_n_s_m", mass * wv))
        ki = float(lp.get("velocity_ki_n_m", kv * wv / lp["velocity_integral_ratio"]))
        kp = float(lp.get("position_kp_1_s", 2 * math.pi * lp["position_bandwidth_hz"]))
        wf = 2 * math.pi * lp["velocity_filter_hz"] if lp["velocity_filter_hz"] > 0 else 1e9
        # the difference quotient over one velocity period lags half of it
        wd = 2.0 * lp["velocity_rate_hz"]
        s = np.poly1d([1.0, 0.0])
        p_num, p_den = np.poly1d([1.0]), s * np.poly1d([mass, damping])
        res = next((e for e in axis.plant.effects if e.name == "resonance"), None)
        if res is not None:
            # the file's two-mass mode (free-free frequency, damping, load share), the encoder
            # on the motor side: y_m / F = (Jl s^2 + (c + D) s + k) / ((Jm s^2 + c s + k)
            # (Jl s^2 + (c + D) s + k) - (c s + k)^2)
            share = float(res.params.get("load_mass_fraction", 0.5))
            jl, jm = share * mass, (1.0 - share) * mass
            mu = jm * jl / mass
            k = (2 * math.pi * float(res.params.get("frequency_hz", 50.0))) ** 2 * mu
            c = 2 * float(res.params.get("damping_ratio", 0.05)) * math.sqrt(k * mu)
            load = np.poly1d([jl, c + damping, k])
            p_num = load
            p_den = np.poly1d([jm, c, k]) * load - np.poly1d([c, k]) * np.poly1d([c, k])
        gc_num, gc_den = np.poly1d([wc]), np.poly1d([1.0, wc])
        cv_num, cv_den = np.poly1d([kv, ki]), s
        hv_num, hv_den = np.poly1d([wf * wd]), np.poly1d([1.0, wf]) * np.poly1d([1.0, wd])
        # kp + Hv s  =  (kp hv_den + hv_num s) / hv_den
        fb_num, fb_den = kp * hv_den + hv_num * s, hv_den
        num = p_num * gc_num * cv_den * fb_den
        den = p_den * gc_den * cv_den * fb_den + p_num * gc_num * cv_num * fb_num
        return cls.from_continuous(num.coeffs, den.coeffs, cycle_s)

    @classmethod
    def from_loop(cls, axis: Axis) -> ProcessSensitivity:
        """The model of an axis whose loop the master closes (cst, ``[axes.X.controller]``):
        the identified plant of the controller table, ``q/i = K / (s (T s + 1))`` in the
        controller's unit, sampled with a zero-order hold; the law's feedback from the
        position to the current as the loop runs it (:class:`master.controllers.loop.AxisLoop`:
        its design's gains, the I-PD's forward-Euler integral and backward-difference velocity,
        the PID's Tustin form with its derivative filter); and the bus's transport delay in
        the loop, ``BUS_DELAY_CYCLES`` (the position of SYNC k comes back in cycle k, the
        current computed from it acts from SYNC k + 1)::

            PS = P / (1 + C z^-d P)        (table current -> the position the record sees)

        The table entry of cycle i goes out with that cycle's current, as the law's own does,
        so from the table the loop's delay is the feedback's alone: the record (whose sample
        i is the position one cycle after set-point i) sees it through P, as a csp axis's sees
        its 0x60B2. Scaled from N at the axis (the table, through the master's own torque
        conversion: 0x6071 per mille of 0x6076) to m (the following error)."""
        lp = _loop_polynomials(axis)
        # PS = Np Df z^d / (z^d Dp Df + Nf Np)
        shift = np.r_[1.0, np.zeros(lp.delay)]
        num = np.polymul(np.polymul(lp.np_z, lp.df), shift)
        den = np.polyadd(np.polymul(np.polymul(lp.dp_z, lp.df), shift), np.polymul(lp.nf, lp.np_z))
        b = np.r_[np.zeros(len(den) - len(num)), num] / (axis.newton_per_a * lp.units_per_m)
        return cls(b / den[0], den / den[0], lp.period_s)

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        w = 2 * math.pi * np.asarray(f_hz, float) * self.period_s
        _, h = signal.freqz(self.num, self.den, worN=w)
        return np.asarray(h)

    def response(self, force_n: np.ndarray) -> np.ndarray:
        """The position change of each error sample, m (the error changes by minus this)."""
        return np.asarray(signal.lfilter(self.num, self.den, np.asarray(force_n, float)))


@dataclass(frozen=True)
class _LoopPolynomials:
    """The master's cst loop as polynomials in z (highest power first): the sampled plant
    Np/Dp (controller unit per A), the law's feedback Nf/Df (A per unit, on the position) and
    reference path Nr/Dr (A per unit), the bus's delay in cycles."""

    np_z: np.ndarray
    dp_z: np.ndarray
    nf: np.ndarray
    df: np.ndarray
    nr: np.ndarray
    dr: np.ndarray
    delay: int
    period_s: float
    units_per_m: float


def _loop_polynomials(axis: Axis) -> _LoopPolynomials:
    from master.controllers.config import BUS_DELAY_CYCLES
    from master.controllers.pid import tustin_pid

    loop = axis.loop
    c = axis.config.controller
    if loop is None or c is None:
        raise ValueError(f"axes.{axis.name}.controller: the axis has no loop of the master's "
                         "(mode cst) to take the model from")
    law = c.law
    observer = getattr(c, "observer", None)
    if law not in ("state_feedback", "pid", "composite") or observer is not None:
        what = f"law {law!r}" + (" with a disturbance observer" if observer is not None else "")
        raise ValueError(f"axes.{axis.name}.controller.law: learning takes the model of a cst "
                         "loop from a linear feedback (state_feedback, pid, composite without "
                         f"observer), not {what}; pass a ProcessSensitivity")
    d = loop.design
    h = loop.period_s
    np_z, dp_z = c.model.zoh_transfer(h, 0)
    if law == "state_feedback":
        g = d.state_feedback
        # i = ki T/(z - 1) (r - q) - k1 q - k2 (z - 1)/(T z) q: the feedback over T z (z - 1)
        nf = np.polyadd(np.polyadd(g.ki * h * h * np.array([1.0, 0.0]),
                                   g.k1 * h * np.array([1.0, -1.0, 0.0])),
                        g.k2 * np.array([1.0, -2.0, 1.0]))
        df = h * np.array([1.0, -1.0, 0.0])
        nr, dr = np.array([g.ki * h]), np.array([1.0, -1.0])
    else:  # the PID on the error (the composite law's feedback; its feed-forward is open loop)
        nf, df = tustin_pid(d.pid, d.derivative_filter_s, h)
        nr, dr = nf, df
    delay = int(getattr(d, "delay_cycles", BUS_DELAY_CYCLES))
    return _LoopPolynomials(np.asarray(np_z, float), np.asarray(dp_z, float), np.asarray(nf, float),
                            np.asarray(df, float), np.asarray(nr, float), np.asarray(dr, float),
                            delay, h, loop.units_per_count * axis.cpm)


def loop_lag_s(axis: Axis, samples: int = 4000) -> float:
    """The following error per unit of set-point velocity (s) the master's cst loop settles
    to on a ramp, on its model: ``T = P Fr / (1 + z^-d P Fb)`` from the set-point to the
    position (Fr the law's reference path, Fb its feedback), in the record's terms (sample i
    the position one cycle after set-point i). An I-PD lags by k1/ki less that cycle (its
    reference enters through the integral alone); a PID on the error, around the plant's
    integrator, by minus the cycle."""
    lp = _loop_polynomials(axis)
    shift = np.r_[1.0, np.zeros(lp.delay)]
    num = np.polymul(np.polymul(np.polymul(lp.np_z, lp.nr), lp.df), shift)
    den = np.polymul(lp.dr, np.polyadd(np.polymul(np.polymul(lp.dp_z, lp.df), shift),
                                       np.polymul(lp.nf, lp.np_z)))
    b = np.r_[np.zeros(len(den) - len(num)), num]
    ramp = np.arange(samples) * lp.period_s  # 1 unit/s; the record's sample i is y_(i+1)
    e = ramp - signal.lfilter(b, den, ramp)
    return float(e[-1])


def _unacceptable(z: complex, radius: float) -> bool:
    """A zero the ZPETC mirrors rather than inverts: outside (or near) the unit circle, or one
    that would ring near Nyquist (left half plane, away from the origin). The zero at z = 1 of
    an axis whose feedback integrates (a constant force offset is rejected, PS(1) = 0) is
    inverted: its inverse is the running sum over the record, finite on a trial of finite
    length, and B_u(1) = 0 would leave the ZPETC's gain undefined."""
    if abs(z - 1.0) < ZPETC_UNIT_ZERO_TOLERANCE:
        return False
    return abs(z) >= radius or (z.real < 0.0 and abs(z) > 0.5)


@dataclass(frozen=True)
class Zpetc:
    """Tomizuka's ZPETC of PS = z^-d B_a B_u / A: ``L = A B_u* / (B_a B_u(1)^2)`` with the
    preview ``d + len(B_u) - 1`` samples (applied off line, between trials)."""

    a: np.ndarray
    b_acceptable: np.ndarray
    b_unacceptable: np.ndarray
    preview: int
    period_s: float

    @classmethod
    def of(cls, model: ProcessSensitivity, zero_radius: float = ZPETC_ZERO_RADIUS) -> Zpetc:
        b = np.asarray(model.num, float)
        d = 0
        while d < len(b) and abs(b[d]) < 1e-14 * max(1.0, float(np.max(np.abs(b)))):
            d += 1
        b = b[d:]
        zeros = np.roots(b) if len(b) > 1 else np.array([])
        flags = [_unacceptable(z, zero_radius) for z in zeros]
        bad = np.array([z for z, f in zip(zeros, flags, strict=True) if f])
        good = np.array([z for z, f in zip(zeros, flags, strict=True) if not f])
        b_u = np.real(np.poly(bad)) if len(bad) else np.array([1.0])
        b_a = b[0] * (np.real(np.poly(good)) if len(good) else np.array([1.0]))
        return cls(np.asarray(model.den, float), b_a, b_u, d + len(b_u) - 1, model.period_s)

    def apply(self, error: np.ndarray) -> np.ndarray:
        """``L e``: the force that would cancel the error ``e`` (non-causal: the preview is
        taken from later samples; beyond the record the error is taken as its last value)."""
        e = np.asarray(error, float)
        n = len(e)
        ahead = np.r_[e, np.full(self.preview, e[-1] if n else 0.0)]
        gain = float(np.sum(self.b_unacceptable)) ** 2
        u = signal.lfilter(self.a, self.b_acceptable, ahead)
        u = signal.lfilter(self.b_unacceptable[::-1], [gain], u)
        return np.asarray(u[self.preview:self.preview + n])

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        w = 2 * math.pi * np.asarray(f_hz, float) * self.period_s
        _, ha = signal.freqz(self.a, self.b_acceptable, worN=w)
        _, hu = signal.freqz(self.b_unacceptable[::-1], [float(np.sum(self.b_unacceptable)) ** 2], worN=w)
        return np.asarray(ha * hu * np.exp(1j * w * self.preview))


@dataclass(frozen=True)
class QFilter:
    """Zero-phase Butterworth low-pass of ``order`` at ``cutoff_hz`` (filtfilt: |H|^2)."""

    cutoff_hz: float
    order: int
    period_s: float

    def __post_init__(self) -> None:
        nyquist = 0.5 / self.period_s
        if not 0.0 < self.cutoff_hz < nyquist:
            raise ValueError(f"q_cutoff_hz ({self.cutoff_hz:g}) must lie between 0 and the Nyquist "
                             f"frequency {nyquist:g} Hz")
        if not 1 <= self.order <= 12:
            raise ValueError(f"q_order ({self.order}) must lie in 1..12")

    def _ba(self) -> tuple[np.ndarray, np.ndarray]:
        b, a = signal.butter(self.order, self.cutoff_hz * 2.0 * self.period_s)
        return np.asarray(b), np.asarray(a)

    def apply(self, x: np.ndarray) -> np.ndarray:
        b, a = self._ba()
        x = np.asarray(x, float)
        # padding of a record as long as the filter's transient allows (short records)
        padlen = min(3 * max(len(a), len(b)), len(x) - 1)
        return np.asarray(signal.filtfilt(b, a, x, padlen=padlen))

    def magnitude(self, f_hz: np.ndarray) -> np.ndarray:
        b, a = self._ba()
        _, h = signal.freqz(b, a, worN=2 * math.pi * np.asarray(f_hz, float) * self.period_s)
        return np.asarray(np.abs(h) ** 2)


# ---------------------------------------------------------------------------------------------
# one axis's learning
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LearningSettings:
    """Q-filter, learning factor and (optionally) the models the norm is checked against."""

    # The defaults learn nearly the whole band: on a CAN machine near its bus budget, each
    # heartbeat delays a set-point by a cycle at a fixed phase, a one-cycle kick whose answer
    # a Q below about 200 Hz leaves in the error (measured on default_gantry: 80 Hz leaves
    # 21 um of 46, 400 Hz 4 um).
    q_cutoff_hz: float = 400.0
    q_order: int = 2
    learning_factor: float = 1.0

    def __post_init__(self) -> None:
        # no upper bound here: whether a factor converges is the convergence norm's to say
        if not self.learning_factor > 0.0:
            raise ValueError(f"learning_factor ({self.learning_factor:g}) must be positive")


@dataclass
class AxisLearning:
    """The learning law of one axis: L from ``model``, the norm over ``check_models`` (the
    model itself when empty)."""

    axis: str
    model: ProcessSensitivity
    settings: LearningSettings = field(default_factory=LearningSettings)
    check_models: Sequence[ProcessSensitivity] = ()

    def __post_init__(self) -> None:
        self.q = QFilter(self.settings.q_cutoff_hz, self.settings.q_order, self.model.period_s)
        self.l_filter = Zpetc.of(self.model)

    def norm_curve(self, model: ProcessSensitivity | None = None,
                   points: int = NORM_GRID_POINTS) -> tuple[np.ndarray, np.ndarray]:
        """(f_hz, |Q (1 - lambda L PS)|) from 0 to Nyquist."""
        ps = model or self.model
        # from the first grid step up: at 0 Hz an inverted integrator is 0/0 (L PS -> 1)
        f = np.linspace(0.0, 0.5 / self.model.period_s, points + 1)[1:]
        lps = self.l_filter.frequency_response(f) * ps.frequency_response(f)
        return f, self.q.magnitude(f) * np.abs(1.0 - self.settings.learning_factor * lps)

    def convergence_norm(self) -> tuple[float, float]:
        """(max_w |Q (1 - lambda L PS)|, the frequency of the maximum, Hz), the worst over the
        check models."""
        worst = (-1.0, 0.0)
        for ps in (self.check_models or (self.model,)):
            f, mag = self.norm_curve(ps)
            i = int(np.argmax(mag))
            if mag[i] > worst[0]:
                worst = (float(mag[i]), float(f[i]))
        return worst

    def check(self) -> float:
        """The convergence norm, or :class:`ConvergenceError` when it is not below 1."""
        norm, at = self.convergence_norm()
        if not norm < 1.0:
            s = self.settings
            raise ConvergenceError(self.axis, norm, at, f"Q {s.q_order}th order at {s.q_cutoff_hz:g} Hz, "
                                   f"learning factor {s.learning_factor:g}")
        return norm

    def update(self, force_n: np.ndarray, error_m: np.ndarray) -> np.ndarray:
        """F(k+1) = Q(F(k) + lambda L E(k))."""
        f = np.asarray(force_n, float)
        e = np.asarray(error_m, float)
        if f.shape != e.shape or f.ndim != 1 or len(f) < 8:
            raise ValueError(f"axis {self.axis}: table {f.shape} and error record {e.shape} must be "
                             "equal 1-D records of 8 samples or more")
        return self.q.apply(f + self.settings.learning_factor * self.l_filter.apply(e))


# ---------------------------------------------------------------------------------------------
# playing a table over the bus
# ---------------------------------------------------------------------------------------------
class ForceTable:
    """A feed-forward force table played one entry per cycle from the cycle it is armed in
    (:attr:`master.axis.Axis.force_table`), zero after its end; it keeps the following error of
    every cycle it plays: ``errors_m[i]`` is the error the set-point of cycle i leaves (the
    axis's :attr:`last_following_error_m` one cycle later)."""

    def __init__(self, forces_n: np.ndarray | Sequence[float]) -> None:
        self.forces_n = np.asarray(forces_n, float)
        self.index = 0
        self.errors_m: list[float] = []

    def next_force_n(self, last_error_m: float) -> float:
        if self.index > 0:
            self.errors_m.append(last_error_m)
        i = self.index
        self.index += 1
        return float(self.forces_n[i]) if i < len(self.forces_n) else 0.0


async def drive_scaling(machine: MachineController, axis: str) -> ScalingFactors:
    """The drive's own factor group and rated torque, read by SDO (CiA 402-2: 0x608F position
    encoder resolution, 0x6091 gear ratio, 0x6092 feed constant, 0x6076 motor rated torque)."""
    from fieldbus.cia402.scaling import ScalingFactors

    node = machine.axes[axis].node_id
    read = machine.net.read_u32
    return ScalingFactors(
        encoder_increments=await read(node, 0x608F, 1), motor_revolutions=await read(node, 0x608F, 2),
        gear_motor_revolutions=await read(node, 0x6091, 1),
        gear_shaft_revolutions=await read(node, 0x6091, 2),
        feed_um=await read(node, 0x6092, 1), feed_shaft_revolutions=await read(node, 0x6092, 2),
        rated_torque_mnm=await read(node, 0x6076, 0))


async def check_table_scaling(machine: MachineController) -> None:
    """Refuse (ValueError naming ``axes.X.scaling``) an axis on which the master's table would
    not act as its model says: the master turns a table's force into per mille of rated torque
    (0x60B2, or 0x6071 on a cst axis) and its positions into counts by the machine file's
    ``[axes.X.scaling]``, the drive by its own factor group. Where the two differ, every entry
    acts scaled by their ratio (the pmlm file once said 0x6076 = 60 000 mN m over a 1 mm "feed",
    377 N per mille against the drive's 0.06 N: a table 6283 times too weak, which the learning
    measured as no response at all)."""
    for name, ax in machine.axes.items():
        drive = await drive_scaling(machine, name)
        master = ax.scaling
        c = ax.config.controller
        checks: list[tuple[str, float, float]]
        if c is not None and not c.linear_motor:  # 0x6071 from a motor torque: 0x6076 alone
            checks = [("rated torque 0x6076, mN m", master.rated_torque_mnm, drive.rated_torque_mnm)]
        else:
            checks = [("force per mille of 0x6076, N", master.newton_per_mille, drive.newton_per_mille)]
        checks.append(("counts per m", master.counts_per_m, drive.counts_per_m))
        for what, mine, theirs in checks:
            if not abs(mine / theirs - 1.0) <= SCALING_TOLERANCE:
                raise ValueError(f"axes.{name}.scaling: the machine file's {what} is {mine:.6g}, the "
                                 f"drive's (node {ax.node_id}, by SDO) {theirs:.6g}: a table would act "
                                 f"{theirs / mine:.4g} "
                                 "times as its model says; make the file's factor group the drive's")


# ---------------------------------------------------------------------------------------------
# tables on file
# ---------------------------------------------------------------------------------------------
def save_tables(path: str | Path, tables: Mapping[str, np.ndarray], *, machine: str, cycle_s: float,
                trials: int = 0) -> None:
    """The learned tables as JSON: ``{"machine", "cycle_s", "trials", "force_n": {axis: [...]}}``."""
    doc = {"machine": machine, "cycle_s": cycle_s, "trials": trials,
           "force_n": {a: [float(v) for v in t] for a, t in tables.items()}}
    Path(path).write_text(json.dumps(doc) + "\n")


def load_tables(path: str | Path, *, machine: str | None = None,
                cycle_s: float | None = None) -> dict[str, np.ndarray]:
    """Tables saved by :func:`save_tables`; refused if they were learned on another machine or
    cycle (a table is a force per cycle of one motion on one machine)."""
    p = Path(path)
    try:
        doc: dict[str, Any] = json.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"feed-forward table file {str(p)!r} not found") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"feed-forward table file {str(p)!r}: not JSON ({exc})") from None
    for key in ("machine", "cycle_s", "force_n"):
        if key not in doc:
            raise ValueError(f"feed-forward table file {str(p)!r}: missing key {key!r}")
    if machine is not None and doc["machine"] != machine:
        raise ValueError(f"feed-forward table file {str(p)!r}: machine {doc['machine']!r}, not {machine!r}")
    if cycle_s is not None and not math.isclose(float(doc["cycle_s"]), cycle_s):
        raise ValueError(f"feed-forward table file {str(p)!r}: cycle_s {doc['cycle_s']} s, not {cycle_s} s")
    return {a: np.asarray(v, float) for a, v in doc["force_n"].items()}


# ---------------------------------------------------------------------------------------------
# repetitions of a motion on a machine
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Move:
    """One move of a motion: absolute targets (m) and an optional velocity limit (m/s)."""

    targets_m: Mapping[str, float]
    v_max: float | None = None


@dataclass(frozen=True)
class Motion:
    """The repeated motion: moves one after the other, then a dwell (the error of the settling
    is learned too); it must end where it starts, so that every trial starts alike."""

    moves: tuple[Move, ...]
    dwell_s: float = 0.2
    description: str = ""


def default_motion(machine: MachineController) -> Motion:
    """The motion of a machine file that names none: every independently moved axis out by 40 %
    of its travel from where it stands (towards the far end) and back, together, at half its
    velocity limit (the gantry's second carriage follows its first by the scheme); no faster
    than keeps a cst loop's ramp lag within ``LAG_WINDOW_FRACTION`` of its following-error
    window (the fin's I-PD lags 11 ms x velocity: 0.045 m/s of its 0.25), nor, on an axis whose
    drive closes the loop, a cycle's travel within ``CYCLE_TRAVEL_WINDOW_FRACTION`` of it."""
    g = machine.gantry
    out: dict[str, float] = {}
    back: dict[str, float] = {}
    v = math.inf
    reason = ""  # what holds the speed below half the lowest velocity limit, if anything
    for name, ax in machine.axes.items():
        if g is not None and name == g.axes[1]:
            continue
        lim = ax.config.limits
        here = ax.target_m if ax.target_m is not None else ax.position_m
        lo, hi = lim.position_min_m, lim.position_max_m
        travel = hi - lo if math.isfinite(hi - lo) else 0.5  # an unbounded axis: 0.2 m
        # towards the end with more room (the larger side always holds 40 % of the travel)
        out[name] = here + 0.4 * travel if hi - here >= here - lo else here - 0.4 * travel
        back[name] = here
        if 0.5 * lim.velocity_m_s < v:
            v, reason = 0.5 * lim.velocity_m_s, ""
        window = lim.following_error_window_m
        if ax.loop is None and v * machine.cycle_s > CYCLE_TRAVEL_WINDOW_FRACTION * window:
            v = CYCLE_TRAVEL_WINDOW_FRACTION * window / machine.cycle_s
            reason = (f"where a {machine.cycle_s * 1e3:g} ms cycle's travel is "
                      f"{CYCLE_TRAVEL_WINDOW_FRACTION:g} of {name}'s following-error window")
        if ax.loop is not None:
            try:
                lag = loop_lag_s(ax)
            except ValueError:
                # a loop the linear model does not take (an observer's: learning refuses it
                # itself, later): no lag estimate, the motion keeps half the velocity limit
                lag = 0.0
            if lag > 0.0 and LAG_WINDOW_FRACTION * window / lag < v:
                v = LAG_WINDOW_FRACTION * window / lag
                reason = (f"where the master's loop lags by {LAG_WINDOW_FRACTION:g} of its "
                          "following-error window")
    speed = f"{v:.4g} m/s, {reason}" if reason else f"half the lowest velocity limit ({v:g} m/s)"
    desc = (f"out and back by 40 % of each axis's travel at {speed}: "
            + ", ".join(f"{n} {back[n]:.4g} -> {out[n]:.4g} m" for n in out))
    return Motion((Move(out, v), Move(back, v)), 0.2, desc)


@dataclass
class Trial:
    """One repetition: the error record and the table played, per axis."""

    errors_m: dict[str, np.ndarray]
    forces_n: dict[str, np.ndarray]

    def peak_m(self) -> dict[str, float]:
        return {a: float(np.max(np.abs(e))) if len(e) else 0.0 for a, e in self.errors_m.items()}

    def rms_m(self) -> dict[str, float]:
        return {a: float(np.sqrt(np.mean(e ** 2))) if len(e) else 0.0 for a, e in self.errors_m.items()}


def repetition_period_cycles(machine: MachineController) -> int:
    """The period of the bus's acyclic traffic in cycles: the heartbeats (the master's and the
    drives', all at ``heartbeat_ms``, CiA 301 7.2.8.3.2.2)."""
    return max(1, round(machine.heartbeat_ms * 1e-3 / machine.cycle_s))


async def wait_repetition_phase(machine: MachineController) -> None:
    """Wait for the cycle at which the bus's acyclic traffic is in the phase every trial starts
    at. On a loaded bus a heartbeat delays a PDO by a cycle at a fixed phase of its period (a
    set-point the drive takes a cycle late is a real kick to the axis): a trial started at
    another phase meets it elsewhere, and what one trial learned lands on the next one's
    quiet cycles. Started on the same phase every trial, the bus's part repeats and is learned."""
    period = repetition_period_cycles(machine)
    await machine.wait_cycles(lambda: machine.stats.cycles % period == 0,
                              (period + 2) * machine.cycle_s + 1.0, "the trial's start phase")


async def run_trial(machine: MachineController, motion: Motion,
                    tables: Mapping[str, np.ndarray], length: int | None = None) -> Trial:
    """One repetition of ``motion`` with ``tables`` played (axes without one get zeros). The
    tables are armed in the same cycle the first move is handed to the machine, so entry i goes
    out with the set-point of the move's i-th cycle. ``length``: the record length (a trial of
    the same motion is the same number of cycles; the first trial measures it)."""
    n = length or 0
    players = {}
    for name, ax in machine.axes.items():
        t = np.asarray(tables.get(name, np.zeros(n)), float)
        players[name] = ForceTable(t)
        ax.force_table = players[name]
    try:
        for mv in motion.moves:
            await machine.move(dict(mv.targets_m), v_max=mv.v_max)
        await machine.wait_for_cycles(max(1, round(motion.dwell_s / machine.cycle_s)))
    finally:
        for ax in machine.axes.values():
            ax.force_table = None
    errors: dict[str, np.ndarray] = {}
    for name, p in players.items():
        e = np.asarray(p.errors_m, float)
        if length is not None:
            e = e[:length] if len(e) >= length else np.r_[e, np.zeros(length - len(e))]
        errors[name] = e
    m = len(next(iter(errors.values())))
    forces = {name: (p.forces_n[:m] if len(p.forces_n) >= m else np.r_[p.forces_n, np.zeros(m - len(p.forces_n))])
              for name, p in players.items()}
    return Trial(errors, forces)


@dataclass
class LearningResult:
    trials: list[Trial]
    norms: dict[str, float]
    norm_at_hz: dict[str, float]
    tables: dict[str, np.ndarray]
    motion: Motion
    cycle_s: float
    #: per axis, from trial 2: the error change as a fraction of the model's (:func:`response_gain`)
    response_gain_by_trial: dict[str, list[float]] = field(default_factory=dict)
    #: why the learning stopped on an axis (empty: it ran on every axis)
    stopped: list[str] = field(default_factory=list)

    def peak_by_trial_m(self) -> dict[str, list[float]]:
        names = self.trials[0].errors_m if self.trials else {}
        return {a: [t.peak_m()[a] for t in self.trials] for a in names}

    def rms_by_trial_m(self) -> dict[str, list[float]]:
        names = self.trials[0].errors_m if self.trials else {}
        return {a: [t.rms_m()[a] for t in self.trials] for a in names}


def settings_for(axis: AxisConfig, q_cutoff_hz: float | None = None, q_order: int | None = None,
                 learning_factor: float | None = None) -> LearningSettings:
    """The axis's learning settings: what the command gives, else the machine file's
    ``[axes.X.learning]``, else the defaults of :class:`LearningSettings`."""
    d, f = LearningSettings(), axis.learning

    def pick(given: Any, filed: Any, default: Any) -> Any:
        return given if given is not None else (filed if filed is not None else default)

    return LearningSettings(pick(q_cutoff_hz, f.q_cutoff_hz, d.q_cutoff_hz),
                            pick(q_order, f.q_order, d.q_order),
                            pick(learning_factor, f.learning_factor, d.learning_factor))


def with_load_mass(axis: AxisConfig, load_mass_kg: float) -> AxisConfig:
    """The axis with another load mass on the same motor and transmission: a joint at another
    pose (its load inertia), a carriage with another payload. With a ``resonance`` the gear's
    stiffness and the motor side stay, so the mode moves as sqrt(k / mu) does; the feed-forward's
    moving mass follows."""
    import dataclasses

    ff, plant = axis.feedforward, axis.plant
    if ff.mass_kg is None:
        raise ValueError(f"axes.{axis.name}.feedforward.mass_kg: needed for the other load masses")
    moving = float(ff.mass_kg)
    effects = list(plant.effects)
    res = plant.effect("resonance")
    if res is None:
        new_moving = moving - plant.mass_kg + load_mass_kg
    else:
        share = float(res.params.get("load_mass_fraction", 0.5))
        jl, jm = share * moving, (1.0 - share) * moving
        k = (2 * math.pi * float(res.params.get("frequency_hz", 50.0))) ** 2 * jm * jl / moving
        new_moving = jm + load_mass_kg
        mu = jm * load_mass_kg / new_moving
        params = {**res.params, "load_mass_fraction": load_mass_kg / new_moving,
                  "frequency_hz": math.sqrt(k / mu) / (2 * math.pi)}
        effects = [dataclasses.replace(e, params=params) if e is res else e for e in effects]
    return dataclasses.replace(
        axis, feedforward=dataclasses.replace(ff, mass_kg=new_moving),
        plant=dataclasses.replace(plant, mass_kg=load_mass_kg, effects=tuple(effects)))


def learners_for(machine: MachineController, settings: LearningSettings | Mapping[str, LearningSettings]
                 | None = None, models: Mapping[str, ProcessSensitivity] | None = None) -> dict[str, AxisLearning]:
    """An :class:`AxisLearning` per axis: the model given, else the machine file's; its norm is
    also checked at every other load mass of ``[axes.X.learning] check_load_mass_kg``."""
    out = {}
    for name, ax in machine.axes.items():
        s = settings.get(name, settings_for(ax.config)) if isinstance(settings, Mapping) \
            else (settings or settings_for(ax.config))
        given = (models or {}).get(name)
        model = given or (ProcessSensitivity.from_loop(ax) if ax.loop is not None
                          else ProcessSensitivity.from_axis(ax.config, machine.cycle_s))
        checks: tuple[ProcessSensitivity, ...] = ()
        if given is None and ax.loop is None and ax.config.learning.check_load_mass_kg:
            checks = (model, *(ProcessSensitivity.from_axis(with_load_mass(ax.config, m), machine.cycle_s)
                               for m in ax.config.learning.check_load_mass_kg))
        out[name] = AxisLearning(name, model, s, check_models=checks)
    return out


async def learn(machine: MachineController, motion: Motion, trials: int,
                learners: Mapping[str, AxisLearning], *,
                initial_tables: Mapping[str, np.ndarray] | None = None,
                pause_s: float = 0.3, warmup: bool = True) -> LearningResult:
    """``trials`` repetitions of ``motion`` on a homed machine, learning between them (none after
    the last). The convergence norm of every axis is checked first (:class:`ConvergenceError`).

    ``warmup``: the motion is run once, unrecorded, before the first trial. A trial starts in
    the state the previous one's end left: the friction stuck where the return stopped, the
    drive's velocity integrator holding what it held then. After homing that state is another
    one (on the pmlm stage, its 33 N of Coulomb friction, a 100 um error at the start of every
    trial but the first), and what trial 1 taught would be wrong for trial 2 on."""
    if trials < 1:
        raise ValueError(f"trials ({trials}) must be at least 1")
    norms: dict[str, float] = {}
    at_hz: dict[str, float] = {}
    for name, lr in learners.items():
        norms[name] = lr.check()
        at_hz[name] = lr.convergence_norm()[1]
    tables = {a: np.asarray(t, float) for a, t in (initial_tables or {}).items()}
    length = max((len(t) for t in tables.values()), default=0) or None
    done: list[Trial] = []
    gains: dict[str, list[float]] = {a: [] for a in learners}
    frozen: dict[str, str] = {}
    pause = max(1, round(pause_s / machine.cycle_s))
    if warmup:
        await wait_repetition_phase(machine)
        first = await run_trial(machine, motion, tables, length)
        length = len(next(iter(first.errors_m.values())))
        await machine.wait_for_cycles(pause)
    for k in range(trials):
        await wait_repetition_phase(machine)
        trial = await run_trial(machine, motion, tables, length)
        length = len(next(iter(trial.errors_m.values())))
        reverted: dict[str, np.ndarray] = {}
        if done:
            for a, lr in learners.items():
                g = response_gain(lr.model, done[-1], trial, a, 1.0 / machine.axes[a].cpm)
                gains[a].append(g)
                if a not in frozen and math.isfinite(g) and g < MIN_RESPONSE_GAIN:
                    frozen[a] = (f"axis {a}: the error answered the table change with {g:.2f} of the "
                                 f"model's response (below {MIN_RESPONSE_GAIN}); learning stopped on "
                                 "it, back to the table before (the drive saturated, or it does not "
                                 "apply 0x60B2?)")
                    reverted[a] = done[-1].forces_n[a]
        done.append(trial)
        if k < trials - 1:
            tables = {a: (reverted.get(a, tables.get(a, trial.forces_n[a])) if a in frozen
                          else lr.update(trial.forces_n[a], trial.errors_m[a]))
                      for a, lr in learners.items()}
        # the axes at rest again before the next repetition (the same start for every trial)
        await machine.wait_for_cycles(pause)
    last = {a: done[-1].forces_n[a] for a in learners}
    final = {a: (tables.get(a, last[a]) if a in frozen else lr.update(last[a], done[-1].errors_m[a]))
             for a, lr in learners.items()}
    return LearningResult(done, norms, at_hz, final, motion, machine.cycle_s, gains, list(frozen.values()))


def response_gain(model: ProcessSensitivity, before: Trial, after: Trial, axis: str,
                  resolution_m: float = 0.0) -> float:
    """How much of the model's predicted error change the axis showed between two trials:
    ``<dE, -PS dF> / |PS dF|^2`` (1: as the model says; 0: the table did nothing; NaN: the
    table did not change, or its predicted effect is below ``MIN_RESOLVED_COUNTS`` of the
    encoder's ``resolution_m`` in rms, where the record's quantisation, not the table, sets
    the ratio)."""
    df = after.forces_n[axis] - before.forces_n[axis]
    predicted = -model.response(df)
    de = after.errors_m[axis] - before.errors_m[axis]
    power = float(np.dot(predicted, predicted))
    if not power > 0.0 or power < len(predicted) * (MIN_RESOLVED_COUNTS * resolution_m) ** 2:
        return math.nan
    return float(np.dot(de, predicted) / power)
