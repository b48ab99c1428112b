"""Mechanics that span several drives: the gantry, a ``Machine`` mechanics object.

The machine owns the coupled state; each drive owns its motor, its loops and its sensors. At
each plant step every member drive computes its force (loops and electrics of
:func:`drives.plant.kernel.run_drives`), :func:`gantry_mechanics` moves the gantry one step
under the three forces and writes each drive's position back, then the drives look for their
index and switch events. :func:`advance_gantry` does a whole bus cycle of the three drives in
one compiled call. Member order everywhere: X1 = 0, X2 = 1, Y = 2.

The model (the chapter 4 Lagrangian gantry, small yaw)
------------------------------------------------------
Two parallel X carriages at ``x1`` (X1, at the ``-l/2`` end of the beam) and ``x2`` (X2, at
``+l/2``), each pushed by its own drive and resisting with its own axis's effects. A beam of
length ``l``, mass ``m_b`` and yaw inertia ``J_b`` about its centre spans them; its centre
translates with the carriages, ``x_c = (x1 + x2) / 2`` (stiff in translation), and it yaws by
``theta`` (positive when the X1 end leads: a beam point at distance ``s`` from the centre,
towards X2, sits at ``x_c - s theta``). Its own degree of freedom ``theta`` is tied to the
carriages' differential position ``phi = (x1 - x2) / l`` by a torsional spring ``k`` and
damper ``c`` (the compliance of the carriage bearings and the beam joints). The Y slider,
mass ``m_s``, sits at ``d = y - y0`` from the beam centre, ``y`` being the Y axis position and
``y0`` its value at the beam centre; it moves along the beam under the Y drive's force, against
the Y axis's effects. The Y motor is on the beam: its rotor's reflected inertia ``m_ry`` acts
along the beam only.

Generalised coordinates ``q = (x1, x2, theta, y)``. Slider position in the plane:
``p_s = (x_c - d theta, y)``, so ``J_s = dp_s/dq = [[1/2, 1/2, -d, -theta], [0, 0, 0, 1]]``.
Kinetic and potential energy, Rayleigh dissipation::

    T = 1/2 M1 x1'^2 + 1/2 M2 x2'^2 + 1/2 m_b x_c'^2 + 1/2 J_b theta'^2
        + 1/2 m_s |p_s'|^2 + 1/2 m_ry y'^2
    V = 1/2 k (theta - phi)^2,      R = 1/2 c (theta' - phi')^2

with ``M1 = m1 + m_rx1``, ``M2 = m2 + m_rx2`` (carriage + the X motor's reflected inertia).
Lagrange's equations, ``M(q) q'' + m_s J_s^T (dJ_s/dt) q' = Q``::

    M = diag(M1, M2, J_b, m_ry) + m_b a a^T + m_s J_s^T J_s,     a = (1/2, 1/2, 0, 0)

        [ M1 + (m_b + m_s)/4   (m_b + m_s)/4        -m_s d / 2   -m_s theta / 2       ]
      = [ (m_b + m_s)/4        M2 + (m_b + m_s)/4   -m_s d / 2   -m_s theta / 2       ]
        [ -m_s d / 2           -m_s d / 2           J_b + m_s d^2  m_s d theta        ]
        [ -m_s theta / 2       -m_s theta / 2       m_s d theta  m_s (1 + theta^2) + m_ry ]

    m_s J_s^T (dJ_s/dt) q' = -2 m_s y' theta' (1/2, 1/2, -d, -theta)    (Coriolis)

    tau = k (theta - phi) + c (theta' - phi')                           (yaw torque)
    Q = (F1 - L1 - Ff1 + tau / l,   F2 - L2 - Ff2 - tau / l,   -tau,   Fy - Ly - Ffy)

``F`` the drive forces, ``L`` each axis's smooth load forces (offset, cogging, spring, a
load-side external force: :func:`drives.plant.effects.smooth_load_force`), ``Ff`` its friction
(Coulomb, Stribeck, asymmetry and viscous: :func:`drives.plant.effects.dry_force` and the
viscous slots). Y's force and friction act between slider and beam, so they do work on ``y``
only.

What follows from it (checked in ``tests/drives/test_machine.py``):

- with a stiff yaw (``theta = phi``) the slider's mass is shared ``(l/2 - d)/l`` by X1 and
  ``(l/2 + d)/l`` by X2 (:func:`rigid_inertia`); an off-centre slider makes equal forces skew
  the beam, the heavier end lagging;
- the free yaw mode (drives off) has ``omega^2 = k (1/J_c + 1/J_b)`` with
  ``J_c = (M1 + M2)(l/2)^2`` for a centred slider and equal carriages; in general it is the
  non-zero eigenvalue of the linearised ``(M, K)`` (:func:`yaw_mode_hz`); with the carriages
  held it is ``k / (J_b + m_s d^2)``.

Integration
-----------
Fixed step ``h`` (the drives' plant step), deterministic: semi-implicit Euler
(``v += h a``, then ``q += h v``) on the coupled equations, the mass matrix and forces taken
at the start of the step. The dry friction of each axis follows the law of
:func:`drives.plant.effects.friction_body_step`, solved for the coupled set: a moving axis
feels the dry force of its direction (plus its viscous force); an axis at rest is held
(``a = 0``, its friction taking the reaction) unless the force its friction would have to
supply exceeds the breakaway force of that direction, in which case it is released in that
direction (the held set is settled with at most three re-solves of the 4 x 4 system per
step); an axis with dry friction whose velocity would cross zero within the step stops there
and the next step decides whether it sticks, a frictionless one passes through. The yaw mode
(~30 Hz) is resolved by the 62.5 us step with ``omega h ~ 0.01``.

Modelling limits: small yaw (the beam's centre does not move in y, the slider's x is
``x_c - d theta``); the screws are rigid (each drive's motor and load encoders read its own
axis coordinate); the two-mass effects (``resonance``, ``backlash``) and ``lugre_friction``
are not available on a gantry member; the slider is not stopped at the beam's ends.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drives import loops as _loops_module
from drives.plant import effects as _effects_module
from drives.plant import kernel as _kernel_module
from drives.plant import sensors as _sensors_module
from drives.plant.effects import (
    N_FLAT,
    P_ASYM_FV,
    P_FV,
    dry_force,
    smooth_load_force,
)
from drives.plant.kernel import (
    N_STATE,
    X_F_DRIVE,
    X_QL,
    X_QM,
    X_VL,
    X_VM,
    run_drives,
    stamp_cache_with_sources,
)

#: member order of the gantry's drives in every flat array
MEMBER_X1, MEMBER_X2, MEMBER_Y = 0, 1, 2
N_MEMBERS = 3

# ----------------------------------------------------------------------------------------------
# Gantry parameters (float64 vector ``pm``)
# ----------------------------------------------------------------------------------------------
G_L = 0  # beam length between the carriages, m
G_M1 = 1  # X1 carriage + X1 motor's reflected inertia, kg
G_M2 = 2  # X2 carriage + X2 motor's reflected inertia, kg
G_MB = 3  # beam mass, kg
G_JB = 4  # beam yaw inertia about its centre, kg m^2
G_MS = 5  # slider mass, kg
G_MRY = 6  # Y motor's reflected inertia (along the beam only), kg
G_K = 7  # yaw stiffness, N m/rad
G_C = 8  # yaw damping, N m s/rad
G_Y0 = 9  # Y axis position at the beam centre, m
N_GANTRY = 10

# ----------------------------------------------------------------------------------------------
# Gantry state (float64 vector ``xm``): the coordinates, then scratch space for the step
# ----------------------------------------------------------------------------------------------
M_X1 = 0  # X1 carriage, m
M_V1 = 1  # m/s
M_X2 = 2  # X2 carriage, m
M_V2 = 3  # m/s
M_TH = 4  # beam yaw, rad
M_W = 5  # yaw rate, rad/s
M_Y = 6  # Y axis position of the slider, m
M_VY = 7  # m/s
M_TAU = 8  # yaw spring + damper torque of the last step, N m
_W_A = 9  # mass matrix (4 x 4, row major)
_W_E = _W_A + 16  # elimination copy (4 x 4)
_W_BN = _W_E + 16  # generalised forces without dry friction (4)
_W_FR = _W_BN + 4  # friction of the moving axes (4)
_W_R = _W_FR + 4  # right-hand side (4)
_W_ACC = _W_R + 4  # accelerations (4)
_W_S = _W_ACC + 4  # direction of motion of each coordinate (4)
N_MSTATE = _W_S + 4

#: mechanics trace columns (one row per plant step)
(MT_T, MT_X1, MT_V1, MT_X2, MT_V2, MT_TH, MT_W, MT_Y, MT_VY, MT_F1, MT_F2, MT_FY,
 MT_TAU) = range(13)
N_MTRACE = 13


@njit(cache=True, inline="always")
def mass_matrix_into(a: np.ndarray, o: int, pm: np.ndarray, d: float, th: float) -> None:
    """Write M(q) (row major, 16 values) at ``a[o:]`` for slider offset ``d`` and yaw ``th``."""
    ms = pm[G_MS]
    shared = 0.25 * (pm[G_MB] + ms)
    a[o + 0] = pm[G_M1] + shared
    a[o + 1] = shared
    a[o + 2] = -0.5 * ms * d
    a[o + 3] = -0.5 * ms * th
    a[o + 4] = shared
    a[o + 5] = pm[G_M2] + shared
    a[o + 6] = -0.5 * ms * d
    a[o + 7] = -0.5 * ms * th
    a[o + 8] = -0.5 * ms * d
    a[o + 9] = -0.5 * ms * d
    a[o + 10] = pm[G_JB] + ms * d * d
    a[o + 11] = ms * d * th
    a[o + 12] = -0.5 * ms * th
    a[o + 13] = -0.5 * ms * th
    a[o + 14] = ms * d * th
    a[o + 15] = ms * (1.0 + th * th) + pm[G_MRY]


@njit(cache=True, inline="always")
def _solve_held(xm: np.ndarray, free: int) -> None:
    """Accelerations (``xm[_W_ACC:]``) of M a = rhs with the held coordinates' a = 0.

    ``free`` has bit i set for each coordinate that may accelerate. M is symmetric positive
    definite, and so is every principal sub-matrix: Gaussian elimination needs no pivoting.
    """
    for r in range(4):
        fr = (free >> r) & 1
        for c in range(4):
            if fr and (free >> c) & 1:
                xm[_W_E + 4 * r + c] = xm[_W_A + 4 * r + c]
            else:
                xm[_W_E + 4 * r + c] = 1.0 if r == c else 0.0
        xm[_W_ACC + r] = xm[_W_R + r] if fr else 0.0
    for k in range(4):
        piv = xm[_W_E + 5 * k]
        for r in range(k + 1, 4):
            f = xm[_W_E + 4 * r + k] / piv
            if f != 0.0:
                for c in range(k, 4):
                    xm[_W_E + 4 * r + c] -= f * xm[_W_E + 4 * k + c]
                xm[_W_ACC + r] -= f * xm[_W_ACC + k]
    for k in range(3, -1, -1):
        s = xm[_W_ACC + k]
        for c in range(k + 1, 4):
            s -= xm[_W_E + 4 * k + c] * xm[_W_ACC + c]
        xm[_W_ACC + k] = s / xm[_W_E + 5 * k]


@njit(cache=True, inline="always")
def _can_stick(p: np.ndarray) -> bool:
    """True when the axis's dry friction can hold it at rest (a breakaway band at v = 0)."""
    return dry_force(1.0, 0.0, p) > dry_force(-1.0, 0.0, p)


@njit(cache=True, inline="always")
def _moving_friction(xm: np.ndarray, c: int, v: float, p: np.ndarray) -> int:
    """Friction of coordinate ``c`` moving at ``v`` (N, in ``xm[_W_FR + c]``) and its direction;
    returns its bit in the free set (0 when at rest)."""
    s = 1.0 if v > 0.0 else -1.0 if v < 0.0 else 0.0
    xm[_W_S + c] = s
    if s == 0.0:
        xm[_W_FR + c] = 0.0
        return 0
    xm[_W_FR + c] = dry_force(s, abs(v), p) + (p[P_FV] + s * p[P_ASYM_FV]) * v
    return 1 << c


@njit(cache=True, inline="always")
def _breakaway(xm: np.ndarray, free: int, c: int, p: np.ndarray) -> int:
    """For a held coordinate ``c``: its bit if the force the friction would have to supply to
    hold it exceeds the breakaway force (then released, with that direction's dry friction),
    else 0."""
    if (free >> c) & 1:
        return 0
    need = xm[_W_BN + c]
    for cc in range(4):
        need -= xm[_W_A + 4 * c + cc] * xm[_W_ACC + cc]
    if need > dry_force(1.0, 0.0, p):
        s = 1.0
    elif need < dry_force(-1.0, 0.0, p):
        s = -1.0
    else:
        return 0
    xm[_W_S + c] = s
    xm[_W_FR + c] = dry_force(s, 0.0, p)
    return 1 << c


@njit(cache=True)
def gantry_mechanics(j: int, n_drives: int, x: np.ndarray, state0: np.ndarray, t: float,
                     h: float, pp: np.ndarray, xm: np.ndarray, pm: np.ndarray,
                     mtrace: np.ndarray) -> None:
    """One plant step of the gantry under the member drives' forces ``x[i*N_STATE+X_F_DRIVE]``
    (the ``mechanics`` of :func:`drives.plant.kernel.run_drives`); see the module docstring."""
    l_beam = pm[G_L]
    ms = pm[G_MS]
    x1, v1 = xm[M_X1], xm[M_V1]
    x2, v2 = xm[M_X2], xm[M_V2]
    th, w = xm[M_TH], xm[M_W]
    y, vy = xm[M_Y], xm[M_VY]
    d = y - pm[G_Y0]
    f1 = x[X_F_DRIVE]
    f2 = x[N_STATE + X_F_DRIVE]
    fy = x[2 * N_STATE + X_F_DRIVE]
    p1 = pp[0:N_FLAT]
    p2 = pp[N_FLAT:2 * N_FLAT]
    py = pp[2 * N_FLAT:3 * N_FLAT]

    tau = pm[G_K] * (th - (x1 - x2) / l_beam) + pm[G_C] * (w - (v1 - v2) / l_beam)
    gyro = 2.0 * ms * vy * w  # minus the Coriolis term, along (1/2, 1/2, -d, -theta)
    mass_matrix_into(xm, _W_A, pm, d, th)
    xm[_W_BN + 0] = f1 - smooth_load_force(x1, v1, t, p1) + tau / l_beam + 0.5 * gyro
    xm[_W_BN + 1] = f2 - smooth_load_force(x2, v2, t, p2) - tau / l_beam + 0.5 * gyro
    xm[_W_BN + 2] = -tau - d * gyro
    xm[_W_BN + 3] = fy - smooth_load_force(y, vy, t, py) - th * gyro

    # dry friction: direction of each member axis (0: at rest, held until it breaks away)
    xm[_W_FR + 2] = 0.0
    xm[_W_S + 2] = 0.0
    free = (1 << 2) | _moving_friction(xm, 0, v1, p1) | _moving_friction(xm, 1, v2, p2)
    free |= _moving_friction(xm, 3, vy, py)
    for _ in range(N_MEMBERS + 1):
        for r in range(4):
            xm[_W_R + r] = xm[_W_BN + r] - xm[_W_FR + r]
        _solve_held(xm, free)
        released = _breakaway(xm, free, 0, p1) | _breakaway(xm, free, 1, p2)
        released |= _breakaway(xm, free, 3, py)
        if released == 0:
            break
        free |= released

    # semi-implicit Euler; an axis with dry friction whose velocity would cross zero stops
    # there (the next step decides whether it sticks), a frictionless one passes through
    v1n = v1 + h * xm[_W_ACC + 0]
    v2n = v2 + h * xm[_W_ACC + 1]
    wn = w + h * xm[_W_ACC + 2]
    vyn = vy + h * xm[_W_ACC + 3]
    if not (free & 1) or (v1n * xm[_W_S + 0] < 0.0 and _can_stick(p1)):
        v1n = 0.0
    if not (free & 2) or (v2n * xm[_W_S + 1] < 0.0 and _can_stick(p2)):
        v2n = 0.0
    if not (free & 8) or (vyn * xm[_W_S + 3] < 0.0 and _can_stick(py)):
        vyn = 0.0
    x1 += h * v1n
    x2 += h * v2n
    th += h * wn
    y += h * vyn
    xm[M_X1], xm[M_V1] = x1, v1n
    xm[M_X2], xm[M_V2] = x2, v2n
    xm[M_TH], xm[M_W] = th, wn
    xm[M_Y], xm[M_VY] = y, vyn
    xm[M_TAU] = tau

    # each drive's encoder sits on its own axis (rigid screw: motor side = load side)
    x[X_QM] = x[X_QL] = x1
    x[X_VM] = x[X_VL] = v1n
    x[N_STATE + X_QM] = x[N_STATE + X_QL] = x2
    x[N_STATE + X_VM] = x[N_STATE + X_VL] = v2n
    x[2 * N_STATE + X_QM] = x[2 * N_STATE + X_QL] = y
    x[2 * N_STATE + X_VM] = x[2 * N_STATE + X_VL] = vyn
    if j < mtrace.shape[0]:
        mtrace[j, MT_T] = t + h
        mtrace[j, MT_X1] = x1
        mtrace[j, MT_V1] = v1n
        mtrace[j, MT_X2] = x2
        mtrace[j, MT_V2] = v2n
        mtrace[j, MT_TH] = th
        mtrace[j, MT_W] = wn
        mtrace[j, MT_Y] = y
        mtrace[j, MT_VY] = vyn
        mtrace[j, MT_F1] = f1
        mtrace[j, MT_F2] = f2
        mtrace[j, MT_FY] = fy
        mtrace[j, MT_TAU] = tau


@njit(cache=True)
def advance_gantry(n_steps: int, x: np.ndarray, rng: np.ndarray, pp: np.ndarray,
                   pd: np.ndarray, cmd: np.ndarray, out: np.ndarray, xm: np.ndarray,
                   pm: np.ndarray, mtrace: np.ndarray) -> None:
    """Advance the three member drives and the gantry by ``n_steps`` plant steps, one call.

    ``x``, ``rng``, ``pp``, ``pd``, ``cmd``, ``out``: the members' kernel vectors stacked in
    member order (X1, X2, Y), as :func:`drives.plant.kernel.run_drives` takes them; ``xm`` the
    gantry state (``M_*``), ``pm`` its parameters (``G_*``), ``mtrace`` an
    (n_steps, N_MTRACE) array for the mechanics of every plant step, or (0, N_MTRACE).
    """
    run_drives(n_steps, N_MEMBERS, x, rng, pp, pd, cmd, out, mtrace, gantry_mechanics, xm, pm,
               mtrace)


# ----------------------------------------------------------------------------------------------
# The Lagrangian's closed forms (numpy), for tests and for the master's tuning
# ----------------------------------------------------------------------------------------------
def mass_matrix(pm: np.ndarray, y_m: float, theta_rad: float = 0.0) -> np.ndarray:
    """M(q) of the module docstring (4 x 4, coordinates x1, x2, theta, y)."""
    a = np.zeros(16)
    mass_matrix_into(a, 0, pm, y_m - pm[G_Y0], theta_rad)
    return a.reshape(4, 4)


def stiffness_matrix(pm: np.ndarray) -> np.ndarray:
    """K of the yaw spring, V = 1/2 q^T K q (only x1, x2, theta take part)."""
    g = np.array([-1.0 / pm[G_L], 1.0 / pm[G_L], 1.0, 0.0])  # theta - (x1 - x2) / l
    return pm[G_K] * np.outer(g, g)


def rigid_inertia(pm: np.ndarray, y_m: float) -> np.ndarray:
    """The 2 x 2 inertia seen by the carriages (x1, x2) with a stiff yaw, theta = (x1 - x2)/l.

    ``F = M_r a`` for the carriage accelerations (the slider held still on the beam); the
    slider's part of column sums is ``m_s (l/2 -/+ d) / l``: the static load share.
    """
    l_beam = pm[G_L]
    t = np.array([[1.0, 0.0], [0.0, 1.0], [1.0 / l_beam, -1.0 / l_beam]])
    return t.T @ mass_matrix(pm, y_m)[:3, :3] @ t


def yaw_mode_hz(pm: np.ndarray, y_m: float, *, carriages_held: bool = False) -> float:
    """Undamped yaw-mode frequency of the linearised gantry at slider position ``y_m``, Hz.

    Free carriages (drives off, no friction): the non-zero eigenvalue of (K, M) over
    (x1, x2, theta); held carriages (an infinitely stiff servo): ``k / (J_b + m_s d^2)``.
    """
    m = mass_matrix(pm, y_m)[:3, :3]
    if carriages_held:
        return math.sqrt(pm[G_K] / m[2, 2]) / (2.0 * math.pi)
    k = stiffness_matrix(pm)[:3, :3]
    w2 = np.linalg.eigvals(np.linalg.solve(m, k)).real
    return math.sqrt(float(np.max(w2))) / (2.0 * math.pi)


# these kernels inline the drive cycle of kernel.py and the laws of effects.py, sensors.py and
# loops.py: a change there must be a cache miss here too
stamp_cache_with_sources((advance_gantry, gantry_mechanics, mass_matrix_into, _solve_held, _can_stick,
                          _moving_friction, _breakaway),
                         (_kernel_module, _effects_module, _sensors_module, _loops_module))
