"""Mechanics that span several drives: a planar serial arm (the SCARA) on a compliant column.

A second machine of :func:`drives.plant.kernel.run_drives` beside the gantry of
:mod:`drives.plant.machine`: each member drive keeps its motor, loops and sensors; per plant step
:func:`arm_mechanics` moves the arm once under all the drives' torques and writes each drive's
motor and joint angle back. :func:`advance_arm` is one bus cycle of all members in one compiled
call. Member ``i`` turns joint ``i`` (the chain's order: joint 0 sits on the column).

The model (elastic joints, Spong's model, with a moving base)
-------------------------------------------------------------
Units are the drives' own: every coordinate of a joint is the LINK angle (rad), torques in N m,
inertias in kg m^2 (the drive's "m", "N", "kg"). Joint ``i`` has a motor side ``theta_m,i``
(the drive's motor encoder, ``J_m,i = N_i^2 J_rotor``, the drive force and the axis's friction:
the report lumps friction at the motor) and a link side ``theta_i`` (the joint angle), coupled
by the gear's spring ``k_i`` and damper ``c_i`` (the two-mass transmission; the rotor's gyroscopic
coupling to the link it sits on is neglected, ``N^2`` large). The gear has a transmission error:
the link sits where the motor puts it less ``e_i(theta_m) = A_i sin(kappa_i theta_m + phi_i)``
(periodic in the MOTOR angle, ``kappa = 2 pi cycles / lead``, a Harmonic Drive's two cycles per
wave-generator turn), so the motor encoder cannot see it::

    delta_i = theta_m,i - e_i(theta_m,i) - theta_i
    tau_i   = k_i delta_i + c_i d(delta_i)/dt

on the link, and ``tau_i (1 - e_i'(theta_m,i))`` on the motor (virtual work through the same
kinematics: the error is geometry, it neither makes nor takes energy).

The links move in the horizontal plane. Link ``i`` has length ``L_i``, mass ``m_i``, its
centre of mass at ``s_i`` along it from its joint and inertia ``I_i`` about that centre; its
absolute angle is ``phi_i = theta_0 + ... + theta_i``. The arm stands on a column whose top
(joint 0's housing, mass ``m_c``) sways in the plane, ``b = (x_b, y_b)``, on an isotropic spring
``k_c`` and damper ``c_c`` (the column's bending; with the joints held the arm rides along, so
``k_c = (2 pi f_c)^2 (m_c + sum m_i)`` for the column frequency ``f_c``). Coordinates
``q = (theta_0 .. theta_n-1, x_b, y_b)`` (no base coordinates without a column). With
``u(phi) = (cos, sin)``, ``u'(phi) = (-sin, cos)``, the centre of link ``i`` is
``p_i = b + sum_{j<i} L_j u(phi_j) + s_i u(phi_i)``, its Jacobian column for ``theta_j`` (``j <=
i``) is ``sum_{j<=l<i} L_l u'(phi_l) + s_i u'(phi_i)``, for the base the identity. Lagrange
(the Newton-Euler of a planar chain)::

    M(q) q'' + sum_i m_i J_i^T (dJ_i/dt q') = Q
    M(q) = diag(0.., m_c, m_c) + sum_i (m_i J_i^T J_i + I_i a_i a_i^T),  a_i = (1 .. 1, 0 .. 0)
    dJ_i/dt q' = -sum_{l<i} L_l phi_l'^2 u(phi_l) - s_i phi_i'^2 u(phi_i)    (centripetal)
    Q = (tau_0 .. tau_n-1,  -k_c x_b - c_c x_b',  -k_c y_b - c_c y_b')

and for each motor ``J_m,i theta_m,i'' = F_i - tau_i (1 - e_i') - friction_i - L_i(...)`` (the
axis's smooth load forces: cogging, offset, ...). Joint 0 of a two-link arm gets
``M_00 = Ia + 2 Ib cos(theta_1)``: its load inertia, and with it its resonance, follows the
elbow.

What follows from it: with the motors clamped and the joints' other motors held, the joint's
anti-resonance is ``sqrt(k / M_00)``; the linearised modes are the eigenvalues of
``(K, M)`` over (motors, links, base) (:func:`linear_modes_hz`), checked in
``tests/scara/test_arm_machine.py`` and over the bus in ``tests/scara/test_arm_bus.py``.

Integration
-----------
Fixed step ``h`` (the drives' plant step), deterministic. Each motor with
:func:`drives.plant.effects.friction_body_step` (its friction's stick/slip law, the other
forces held over the step, as the single drive's load body); the links and the column by
semi-implicit Euler (``v += h a``, ``q += h v``) on the coupled equations, mass matrix and forces
at the start of the step (M is symmetric positive definite: Gaussian elimination without
pivoting). The stiffest mode (~120 Hz with the motors free) has ``omega h ~ 0.05`` at 62.5 us.

Modelling limits: planar (no gravity, no z); the base does not turn (the column's torsion is
left out); no friction on the link side; the printed 1/49 coupling of joint 3 into joint 2's
motor is not modelled; no backlash or LuGre on an arm member.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drives import loops as _loops_module
from drives.plant import effects as _effects_module
from drives.plant import kernel as _kernel_module
from drives.plant import sensors as _sensors_module
from drives.plant.effects import N_FLAT, P_FV_MOTOR, friction_body_step, smooth_load_force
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

MAX_LINKS = 4
MAX_DOF = MAX_LINKS + 2

# ----------------------------------------------------------------------------------------------
# Arm parameters (float64 vector ``pa``)
# ----------------------------------------------------------------------------------------------
A_N = 0  # number of links (= member drives)
A_MC = 1  # column top mass, kg (0: no column, the base is fixed)
A_KC = 2  # column stiffness, N/m
A_CC = 3  # column damping, N s/m
A_LINKS = 4  # first link's block
# per link, at A_LINKS + LINK_STRIDE * i
L_LEN = 0  # length to the next joint, m
L_MASS = 1  # kg
L_COM = 2  # centre of mass from the joint, m
L_INERTIA = 3  # about its centre of mass, kg m^2
L_JM = 4  # motor side (reflected rotor), kg m^2
L_K = 5  # gear stiffness, N m/rad
L_C = 6  # gear damping, N m s/rad
L_GE_AMP = 7  # transmission error amplitude, rad
L_GE_KAPPA = 8  # its wavenumber in the motor angle, rad per rad (2 pi cycles / lead)
L_GE_PHASE = 9  # rad
LINK_STRIDE = 10
N_ARM = A_LINKS + LINK_STRIDE * MAX_LINKS

# ----------------------------------------------------------------------------------------------
# Arm state (float64 vector ``xa``): link and base coordinates, motors, scratch
# ----------------------------------------------------------------------------------------------
S_Q = 0  # q: joints 0..n-1, then x_b, y_b (MAX_DOF slots)
S_V = S_Q + MAX_DOF  # q'
S_TAU = S_V + MAX_DOF  # each joint's gear torque of the last step, N m (MAX_LINKS)
_W_M = S_TAU + MAX_LINKS  # mass matrix (MAX_DOF^2, row major, leading dimension MAX_DOF)
_W_R = _W_M + MAX_DOF * MAX_DOF  # right-hand side, then the accelerations
_W_PHI = _W_R + MAX_DOF  # absolute angles
_W_W = _W_PHI + MAX_LINKS  # absolute rates
_W_J = _W_W + MAX_LINKS  # one link's COM Jacobian (2 x MAX_DOF)
_W_RM = _W_J + 2 * MAX_DOF  # each gear's reaction on its motor, N m (MAX_LINKS)
N_ASTATE = _W_RM + MAX_LINKS

#: mechanics trace columns (one row per plant step)
AT_T = 0
AT_TCP_X = 1
AT_TCP_Y = 2
AT_XB = 3
AT_YB = 4
AT_Q = 5  # joints, MAX_LINKS columns
AT_QM = AT_Q + MAX_LINKS  # motors, MAX_LINKS columns
N_ATRACE = AT_QM + MAX_LINKS


@njit(cache=True, inline="always")
def gear_error(pa: np.ndarray, i: int, qm: float) -> tuple[float, float]:
    """Joint ``i``'s transmission error at motor angle ``qm`` and its slope d e / d qm."""
    o = A_LINKS + LINK_STRIDE * i
    amp = pa[o + L_GE_AMP]
    if amp == 0.0:
        return 0.0, 0.0
    arg = pa[o + L_GE_KAPPA] * qm + pa[o + L_GE_PHASE]
    return amp * math.sin(arg), amp * pa[o + L_GE_KAPPA] * math.cos(arg)


@njit(cache=True)
def mass_matrix_into(xa: np.ndarray, pa: np.ndarray, q: np.ndarray, v: np.ndarray,
                     out_m: int, out_r: int) -> int:
    """M(q) at ``xa[out_m:]`` (leading dimension MAX_DOF) and minus the centripetal terms
    ``-sum m_i J_i^T (dJ_i/dt q')`` at ``xa[out_r:]``; returns the number of coordinates."""
    n = int(pa[A_N])
    column = pa[A_MC] > 0.0
    dof = n + 2 if column else n
    for r in range(MAX_DOF):
        xa[out_r + r] = 0.0
        for c in range(MAX_DOF):
            xa[out_m + MAX_DOF * r + c] = 0.0
    phi = 0.0
    w = 0.0
    for i in range(n):
        phi += q[i]
        w += v[i]
        xa[_W_PHI + i] = phi
        xa[_W_W + i] = w
    if column:
        xa[out_m + MAX_DOF * n + n] = pa[A_MC]
        xa[out_m + MAX_DOF * (n + 1) + n + 1] = pa[A_MC]
    for i in range(n):
        o = A_LINKS + LINK_STRIDE * i
        mi = pa[o + L_MASS]
        si = pa[o + L_COM]
        # the COM Jacobian of link i, and its centripetal acceleration
        for c in range(2 * MAX_DOF):
            xa[_W_J + c] = 0.0
        ax = 0.0
        ay = 0.0
        for j in range(i + 1):
            jx = -si * math.sin(xa[_W_PHI + i])
            jy = si * math.cos(xa[_W_PHI + i])
            for ll in range(j, i):
                lo = A_LINKS + LINK_STRIDE * ll
                jx -= pa[lo + L_LEN] * math.sin(xa[_W_PHI + ll])
                jy += pa[lo + L_LEN] * math.cos(xa[_W_PHI + ll])
            xa[_W_J + j] = jx
            xa[_W_J + MAX_DOF + j] = jy
        for ll in range(i):
            lo = A_LINKS + LINK_STRIDE * ll
            w2 = xa[_W_W + ll] * xa[_W_W + ll]
            ax -= pa[lo + L_LEN] * w2 * math.cos(xa[_W_PHI + ll])
            ay -= pa[lo + L_LEN] * w2 * math.sin(xa[_W_PHI + ll])
        w2 = xa[_W_W + i] * xa[_W_W + i]
        ax -= si * w2 * math.cos(xa[_W_PHI + i])
        ay -= si * w2 * math.sin(xa[_W_PHI + i])
        if column:
            xa[_W_J + n] = 1.0
            xa[_W_J + MAX_DOF + n + 1] = 1.0
        ii = pa[o + L_INERTIA]
        for r in range(dof):
            jxr = xa[_W_J + r]
            jyr = xa[_W_J + MAX_DOF + r]
            xa[out_r + r] -= mi * (jxr * ax + jyr * ay)
            ar = 1.0 if r <= i else 0.0
            for c in range(dof):
                ac = 1.0 if c <= i else 0.0
                xa[out_m + MAX_DOF * r + c] += (mi * (jxr * xa[_W_J + c]
                                                      + jyr * xa[_W_J + MAX_DOF + c])
                                                + ii * ar * ac)
    return dof


@njit(cache=True, inline="always")
def _solve_spd(xa: np.ndarray, dof: int) -> None:
    """Solve M a = r in place (``xa[_W_M]``, ``xa[_W_R]`` -> accelerations in ``xa[_W_R]``);
    M symmetric positive definite: no pivoting."""
    for k in range(dof):
        piv = xa[_W_M + MAX_DOF * k + k]
        for r in range(k + 1, dof):
            f = xa[_W_M + MAX_DOF * r + k] / piv
            if f != 0.0:
                for c in range(k, dof):
                    xa[_W_M + MAX_DOF * r + c] -= f * xa[_W_M + MAX_DOF * k + c]
                xa[_W_R + r] -= f * xa[_W_R + k]
    for k in range(dof - 1, -1, -1):
        s = xa[_W_R + k]
        for c in range(k + 1, dof):
            s -= xa[_W_M + MAX_DOF * k + c] * xa[_W_R + c]
        xa[_W_R + k] = s / xa[_W_M + MAX_DOF * k + k]


@njit(cache=True, inline="always")
def tcp_into(pa: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """The tool point (the last link's end) in the plane, the column's sway included, m."""
    n = int(pa[A_N])
    column = pa[A_MC] > 0.0
    x = q[n] if column else 0.0
    y = q[n + 1] if column else 0.0
    phi = 0.0
    for i in range(n):
        phi += q[i]
        ln = pa[A_LINKS + LINK_STRIDE * i + L_LEN]
        x += ln * math.cos(phi)
        y += ln * math.sin(phi)
    return x, y


@njit(cache=True)
def arm_mechanics(j: int, n_drives: int, x: np.ndarray, state0: np.ndarray, t: float,
                  h: float, pp: np.ndarray, xa: np.ndarray, pa: np.ndarray,
                  mtrace: np.ndarray) -> None:
    """One plant step of the arm under the member drives' torques ``x[i*N_STATE+X_F_DRIVE]``
    (the ``mechanics`` of :func:`drives.plant.kernel.run_drives`); see the module docstring."""
    n = n_drives
    q = xa[S_Q:S_Q + MAX_DOF]
    v = xa[S_V:S_V + MAX_DOF]
    dof = mass_matrix_into(xa, pa, q, v, _W_M, _W_R)
    # the gears: motor against link, less the transmission error
    for i in range(n):
        o = A_LINKS + LINK_STRIDE * i
        ox = i * N_STATE
        qm = x[ox + X_QM]
        vm = x[ox + X_VM]
        e, de = gear_error(pa, i, qm)
        tau = pa[o + L_K] * (qm - e - q[i]) + pa[o + L_C] * (vm - de * vm - v[i])
        xa[S_TAU + i] = tau
        xa[_W_R + i] += tau
        # the motor feels the gear's torque through the same kinematics (virtual work:
        # d(theta_m - e)/d theta_m = 1 - e'), so the error neither makes nor takes energy
        xa[_W_RM + i] = tau * (1.0 - de)
    if dof > n:
        xa[_W_R + n] -= pa[A_KC] * q[n] + pa[A_CC] * v[n]
        xa[_W_R + n + 1] -= pa[A_KC] * q[n + 1] + pa[A_CC] * v[n + 1]
    # each motor: its drive's torque against the gear and its axis's friction
    for i in range(n):
        o = A_LINKS + LINK_STRIDE * i
        ox = i * N_STATE
        p = pp[i * N_FLAT:(i + 1) * N_FLAT]
        qm = x[ox + X_QM]
        vm = x[ox + X_VM]
        fa = (x[ox + X_F_DRIVE] - xa[_W_RM + i] - smooth_load_force(qm, vm, t, p)
              - p[P_FV_MOTOR] * vm)
        vn, dq = friction_body_step(vm, fa, pa[o + L_JM], h, p)
        x[ox + X_QM] = qm + dq
        x[ox + X_VM] = vn
    # the links and the column: semi-implicit Euler on M q'' = Q - centripetal
    _solve_spd(xa, dof)
    for r in range(dof):
        v[r] += h * xa[_W_R + r]
        q[r] += h * v[r]
    for i in range(n):
        ox = i * N_STATE
        x[ox + X_QL] = q[i]
        x[ox + X_VL] = v[i]
    if j < mtrace.shape[0]:
        tx, ty = tcp_into(pa, q)
        mtrace[j, AT_T] = t + h
        mtrace[j, AT_TCP_X] = tx
        mtrace[j, AT_TCP_Y] = ty
        if dof > n:
            mtrace[j, AT_XB] = q[n]
            mtrace[j, AT_YB] = q[n + 1]
        for i in range(n):
            mtrace[j, AT_Q + i] = q[i]
            mtrace[j, AT_QM + i] = x[i * N_STATE + X_QM]


@njit(cache=True)
def advance_arm(n_steps: int, n_drives: int, x: np.ndarray, rng: np.ndarray, pp: np.ndarray,
                pd: np.ndarray, cmd: np.ndarray, out: np.ndarray, xa: np.ndarray,
                pa: np.ndarray, mtrace: np.ndarray) -> None:
    """Advance the ``n_drives`` member drives and the arm by ``n_steps`` plant steps, one call
    (the kernel vectors stacked in member order, as :func:`drives.plant.kernel.run_drives`
    takes them); ``mtrace`` an (n_steps, N_ATRACE) array, or (0, N_ATRACE)."""
    run_drives(n_steps, n_drives, x, rng, pp, pd, cmd, out, mtrace, arm_mechanics, xa, pa,
               mtrace)


# ----------------------------------------------------------------------------------------------
# Closed forms (numpy), for tests and tuning
# ----------------------------------------------------------------------------------------------
def mass_matrix(pa: np.ndarray, q: np.ndarray) -> np.ndarray:
    """M(q) over (joints, base) at joint angles (and base) ``q``."""
    xa = np.zeros(N_ASTATE)
    qq = np.zeros(MAX_DOF)
    qq[:len(q)] = q
    dof = mass_matrix_into(xa, pa, qq, np.zeros(MAX_DOF), _W_M, _W_R)
    return xa[_W_M:_W_M + MAX_DOF * MAX_DOF].reshape(MAX_DOF, MAX_DOF)[:dof, :dof].copy()


def tcp(pa: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    qq = np.zeros(MAX_DOF)
    qq[:len(q)] = q
    x, y = tcp_into(pa, qq)
    return float(x), float(y)


def linear_modes_hz(pa: np.ndarray, joints_rad: np.ndarray | list[float], *,
                    clamped_motors: tuple[int, ...] = ()) -> np.ndarray:
    """Undamped modes of the arm linearised at ``joints_rad`` (base centred), Hz, ascending;
    the motors in ``clamped_motors`` held (the others free, no friction). The anti-resonances
    of joint i's motor-side response are the modes with motor i clamped."""
    n = int(pa[A_N])
    ma = mass_matrix(pa, np.asarray(joints_rad, float))
    dof = ma.shape[0]
    size = n + dof
    m = np.zeros((size, size))
    k = np.zeros((size, size))
    m[n:, n:] = ma
    for i in range(n):
        o = A_LINKS + LINK_STRIDE * i
        m[i, i] = pa[o + L_JM]
        ki = pa[o + L_K]
        k[i, i] += ki
        k[n + i, n + i] += ki
        k[i, n + i] -= ki
        k[n + i, i] -= ki
    if dof > n:
        k[2 * n, 2 * n] = k[2 * n + 1, 2 * n + 1] = pa[A_KC]
    keep = [c for c in range(size) if c not in clamped_motors]
    w2 = np.linalg.eigvals(np.linalg.solve(m[np.ix_(keep, keep)], k[np.ix_(keep, keep)])).real
    return np.sort(np.sqrt(np.clip(w2, 0.0, None))) / (2.0 * math.pi)


# these kernels inline the drive cycle of kernel.py and the laws of effects.py, sensors.py and
# loops.py: a change there must be a cache miss here too
stamp_cache_with_sources((advance_arm, arm_mechanics, mass_matrix_into, gear_error, _solve_spd,
                          tcp_into),
                         (_kernel_module, _effects_module, _sensors_module, _loops_module))
