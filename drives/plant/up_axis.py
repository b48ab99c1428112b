"""The ultra-precision axis's mechanics: the Z slide, the X slide on its magnetic guide, the base.

Seed-machines.md 4.1 and 4.5: a planing machine whose Z slide runs on porous aerostatic
bearings (no friction along z), driven by two ironless linear motors whose stators sit on the
machine base; the X slide sits inside the Z slide (box-in-box) on an electromagnetic guide that
holds its fine degrees of freedom. The whole machine stands on its isolation: a rigid-body mode
at 9.2 Hz, "also seen as X-slide oscillation relative to the Z slide". Reduced to what the
results need (the brief's "qz and qa at least"), with coordinates along z:

- ``b``: the base (and everything rigid with it) on its isolators, stiffness ``k_b`` and damping
  ``c_b``; the motors' reaction ``-F`` acts on it;
- ``y = z - b``: the Z slide against the base, what Z's encoders (on the base) read;
- ``qz``: the X slide's lag behind the Z slide along z (``z - x``), held by the guide's own
  controller as a spring ``k_g`` and damper ``c_g`` (a PD guide: the document gives no guide
  model, 4.5);
- ``qa``: the X slide's roll; its centre of mass sits ``h`` from the guide's force line, so
  the force that accelerates it also turns it, held by the guide as ``k_a``, ``c_a``.

Equations (``F`` the Z motors' force, ``Q_z``, ``Q_a`` the guide's generalised force set-points
in the chapter's sign: positive along ``qz`` and ``qa``; ``F_ext`` a force on the base, the
hammer of a tap test)::

    G         = k_g qz + c_g qz' - Q_z                  (the guide's force on the X slide)
    m_x x''   = G,            x = z - qz
    m_z z''   = F - c_z y' - G                           (its reaction on the Z slide)
    M_b b''   = -k_b b - c_b b' - F + c_z y' + F_ext
    J_a qa''  = m_x h x'' - k_a qa - c_a qa' + Q_a

Accelerating Z by ``a`` needs ``G = m_x a``: without feed-forward the guide deflects
``qz = m_x a / k_g``; the chapter's feed-forward ``Q_ff = -z''_set P`` (4.2, (3)-(4)) with
``p_zz = m_x`` (kg) and ``p_za = m_x h`` (kg m) supplies that force and moment, so qz and qa
stay at rest. The rigid-body mode: with Z held on the base and the X slide on it, the whole
machine ``M = M_b + m_z + m_x`` rides on ``k_b``: ``k_b = (2 pi f)^2 M``, ``c_b = 2 zeta (2 pi f) M``.
Once Z has moved the base rings at that frequency; Z's servo keeps ``y`` on its set-point, so the
Z slide rings with the base, and the X slide, carried by the guide's spring, lags it by
``qz = -m_x b'' / k_g`` (well below the guide's own frequency): the 9.2 Hz ripple in qz whose
size follows from the mass ratio ``(m_z + m_x) / M`` and the guide's stiffness.

The model is linear; :class:`UpAxisMechanics` advances it exactly for inputs held over a step
(zero-order hold, ``scipy.linalg.expm`` of the augmented matrix), so one step per control cycle
is as exact as any number of smaller ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

#: State slots: positions, then velocities.
S_Y, S_B, S_QZ, S_QA = 0, 1, 2, 3
N_DOF = 4
N_STATE = 2 * N_DOF
#: Input slots: Z motor force, guide qz force, guide roll moment, external force on the base.
U_F, U_QZ, U_QA, U_EXT = 0, 1, 2, 3
N_INPUT = 4


@dataclass(frozen=True)
class MachineBase:
    """The machine on its isolation (``[axes.Z.plant.effects] machine_base``).

    ``frequency_hz``: the whole machine's rigid-body mode with Z held (seed-machines.md 4.1:
    9.2 Hz); ``damping_ratio``: not given (4.5 suggests 0.02-0.05); ``mass_kg``: the base and what
    is rigid with it, without the Z and X slides.
    """

    mass_kg: float
    frequency_hz: float
    damping_ratio: float

    def __post_init__(self) -> None:
        for name in ("mass_kg", "frequency_hz"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"machine_base.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.damping_ratio < 1.0:
            raise ValueError(f"machine_base.damping_ratio must be in [0, 1), got {self.damping_ratio}")


@dataclass(frozen=True)
class MagneticGuide:
    """The X slide on its electromagnetic guide (``[axes.Z.plant.effects] magnetic_guide``).

    ``slide_mass_kg`` is what the guide carries along z (``p_zz`` of the feed-forward);
    ``roll_lever_m`` the height of its centre of mass over the guide's force line (``p_za =
    m_x h``). The guide's own controller is a spring and damper per degree of freedom, given as
    the frequency and damping ratio of the slide on it.
    """

    slide_mass_kg: float
    frequency_hz: float
    damping_ratio: float
    roll_lever_m: float
    roll_inertia_kg_m2: float
    roll_frequency_hz: float
    roll_damping_ratio: float

    def __post_init__(self) -> None:
        for name in ("slide_mass_kg", "frequency_hz", "roll_inertia_kg_m2", "roll_frequency_hz"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"magnetic_guide.{name} must be positive, got {getattr(self, name)}")
        for name in ("damping_ratio", "roll_damping_ratio", "roll_lever_m"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"magnetic_guide.{name} must not be negative, got {getattr(self, name)}")

    @property
    def p_zz_kg(self) -> float:
        return self.slide_mass_kg

    @property
    def p_za_kg_m(self) -> float:
        return self.slide_mass_kg * self.roll_lever_m


@dataclass(frozen=True)
class UpAxisParams:
    """Z slide (``z_mass_kg``: slide and the two forcers), base and guide."""

    z_mass_kg: float
    base: MachineBase
    guide: MagneticGuide
    #: the air film's shear between the Z slide and its guideway (on the base), N s/m
    z_viscous_n_s_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.z_mass_kg > 0.0:
            raise ValueError(f"z_mass_kg must be positive, got {self.z_mass_kg}")
        if self.z_viscous_n_s_m < 0.0:
            raise ValueError(f"z_viscous_n_s_m must not be negative, got {self.z_viscous_n_s_m}")

    @property
    def moving_mass_kg(self) -> float:
        """What Z's motors accelerate: the Z slide and the X slide it carries."""
        return self.z_mass_kg + self.guide.slide_mass_kg

    @property
    def machine_mass_kg(self) -> float:
        return self.base.mass_kg + self.moving_mass_kg

    def base_stiffness_n_m(self) -> float:
        w = 2.0 * math.pi * self.base.frequency_hz
        return w * w * self.machine_mass_kg

    def base_damping_n_s_m(self) -> float:
        w = 2.0 * math.pi * self.base.frequency_hz
        return 2.0 * self.base.damping_ratio * w * self.machine_mass_kg

    def with_base(self, **changes: float) -> UpAxisParams:
        from dataclasses import replace

        return replace(self, base=replace(self.base, **changes))

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of ``x' = A x + B u`` (module docstring; slots ``S_*``, ``U_*``)."""
        g = self.guide
        mz, mx, mb = self.z_mass_kg, g.slide_mass_kg, self.base.mass_kg
        wg, wa = 2.0 * math.pi * g.frequency_hz, 2.0 * math.pi * g.roll_frequency_hz
        kg, cg = mx * wg * wg, 2.0 * g.damping_ratio * wg * mx
        ja = g.roll_inertia_kg_m2
        ka, ca = ja * wa * wa, 2.0 * g.roll_damping_ratio * wa * ja
        kb, cb = self.base_stiffness_n_m(), self.base_damping_n_s_m()
        h = g.roll_lever_m
        # accelerations as rows over [positions, velocities | inputs]
        n = N_STATE
        guide_force = np.zeros(n + N_INPUT)  # G
        guide_force[S_QZ], guide_force[N_DOF + S_QZ], guide_force[n + U_QZ] = kg, cg, -1.0
        f = np.zeros(n + N_INPUT)  # the motors' force and the air film's on the Z slide
        f[n + U_F] = 1.0
        f[N_DOF + S_Y] = -self.z_viscous_n_s_m
        x_acc = guide_force / mx
        z_acc = (f - guide_force) / mz
        b_acc = np.zeros(n + N_INPUT)
        b_acc[S_B], b_acc[N_DOF + S_B], b_acc[n + U_F], b_acc[n + U_EXT] = -kb, -cb, -1.0, 1.0
        b_acc[N_DOF + S_Y] = self.z_viscous_n_s_m  # both forces between slide and base react on it
        b_acc /= mb
        qa_acc = mx * h * x_acc
        qa_acc[S_QA] -= ka
        qa_acc[N_DOF + S_QA] -= ca
        qa_acc[n + U_QA] += 1.0
        qa_acc /= ja
        rows = {S_Y: z_acc - b_acc, S_B: b_acc, S_QZ: z_acc - x_acc, S_QA: qa_acc}
        a = np.zeros((n, n))
        bm = np.zeros((n, N_INPUT))
        for i in range(N_DOF):
            a[i, N_DOF + i] = 1.0
            a[N_DOF + i] = rows[i][:n]
            bm[N_DOF + i] = rows[i][n:]
        return a, bm

    def locked_mode_hz(self, hold_hz: float = 1000.0) -> float:
        """The lowest mode with Z held on the base (by a stiff, well-damped servo at
        ``hold_hz``): the whole machine on its isolation, the guide's spring included (a little
        below ``base.frequency_hz``, which takes the slide as rigid)."""
        a, b = self.state_space()
        w = 2.0 * math.pi * hold_hz
        m = self.moving_mass_kg
        gain = np.zeros((N_INPUT, N_STATE))
        gain[U_F, S_Y], gain[U_F, N_DOF + S_Y] = w * w * m, 2.0 * 0.7071 * w * m
        ev = np.linalg.eigvals(a - b @ gain)
        return float(np.min(np.abs(ev[np.abs(ev.imag) > 0])) / (2.0 * math.pi))


def discretise(a: np.ndarray, b: np.ndarray, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: ``x[k+1] = Ad x[k] + Bd u[k]``."""
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b
    e = expm(aug * step_s)
    return e[:n, :n], e[:n, n:]


class UpAxisMechanics:
    """The mechanics advanced a step at a time, inputs held over the step (exact for that)."""

    def __init__(self, params: UpAxisParams, step_s: float) -> None:
        self.params = params
        self.step_s = float(step_s)
        self._a, self._b = params.state_space()
        self._ad, self._bd = discretise(self._a, self._b, self.step_s)
        self.x = np.zeros(N_STATE)
        self._u = np.zeros(N_INPUT)

    @property
    def discrete(self) -> tuple[np.ndarray, np.ndarray]:
        """(Ad, Bd) of ``x[k+1] = Ad x[k] + Bd u[k]`` at the step (slots ``S_*``, ``U_*``)."""
        return self._ad, self._bd

    def reset(self, y_m: float = 0.0) -> None:
        """At rest, Z at ``y_m`` on the base, the base and the guide relaxed."""
        self.x[:] = 0.0
        self.x[S_Y] = y_m

    def step(self, force_n: float, guide_qz_n: float = 0.0, guide_qa_n_m: float = 0.0,
             base_force_n: float = 0.0) -> None:
        u = self._u
        u[U_F], u[U_QZ], u[U_QA], u[U_EXT] = force_n, guide_qz_n, guide_qa_n_m, base_force_n
        self.x = self._ad @ self.x + self._bd @ u

    def accelerations(self, force_n: float, guide_qz_n: float = 0.0, guide_qa_n_m: float = 0.0,
                      base_force_n: float = 0.0) -> np.ndarray:
        """(y'', b'', qz'', qa'') now, under the given inputs."""
        u = np.array([force_n, guide_qz_n, guide_qa_n_m, base_force_n])
        return (self._a @ self.x + self._b @ u)[N_DOF:]

    @property
    def y_m(self) -> float:
        return float(self.x[S_Y])

    @property
    def base_m(self) -> float:
        return float(self.x[S_B])

    @property
    def qz_m(self) -> float:
        return float(self.x[S_QZ])

    @property
    def qa_rad(self) -> float:
        return float(self.x[S_QA])

    @property
    def y_velocity_m_s(self) -> float:
        return float(self.x[N_DOF + S_Y])
