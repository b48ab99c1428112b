"""The compiled inner world of one servo drive: loops + motor electrics + mechanics + sensors.

:func:`advance_cycle` advances one drive by ``n_steps`` plant steps (one bus cycle) in a single
``@njit`` call. All state lives in flat numpy arrays whose slots are the constants below, so the
call has no Python objects inside and costs one dispatch per bus cycle, not per sub-step.

Time base
---------
The plant step ``h`` is the smallest period; every loop period is an integer number of plant
steps (``D_N_CUR``, ``D_N_VEL``, ``D_N_POS``). A global step counter (``X_TICK``) keeps the loop
phase across calls, so a call may be any whole number of plant steps (a 1 ms bus cycle, or a
single current period for a fine trace). At tick ``k`` (time ``k h``), in this order:

1. sensors sample the state at ``k h`` (encoder with noise + quantisation, current ADC);
2. position loop (``k % n_pos == 0``): P on the (interpolated) demand, + velocity feed-forward;
3. velocity loop (``k % n_vel == 0``): backward difference of the quantised position over
   the velocity period, first-order low pass, PI -> force demand + force feed-forward ->
   current demand, clamped at the current limit (sets the internal-limit flag); in cyclic
   torque mode the force demand goes to the current loop directly from the call's start;
4. current loop (``k % n_cur == 0``): PI + back-EMF feed-forward -> voltage, clamped at the
   bus limit; with ``D_CUR_DELAY`` = 1 the voltage is applied one current period later (the
   compute + PWM-update delay of a real drive);
5. plant step: the armature circuit exactly for a voltage held over ``h`` and a velocity frozen
   over ``h`` (``i(h) = i_inf + (i0 - i_inf) exp(-R h / L)``, and the force uses the exact mean
   current over the step), then :func:`drives.plant.effects.plant_substep` for the mechanics and
   every load effect.

One drive, or several on one mechanics
--------------------------------------
The cycle itself is :func:`run_drives`, written once for ``n`` drives whose vectors are blocks
of flat arrays, with the mechanics step passed in as a compiled function.
:func:`advance_cycle` is the one-drive case on the drive's own mechanics; a machine whose
mechanics span several drives (:mod:`drives.plant.machine`, the gantry) runs the same code
with its coupled mechanics: per plant step every drive computes its force (steps 1-5 up to
the electrics), the machine moves once under all the forces and hands each drive its new
position, then each drive looks for index and home-switch events.

Position demand within a cycle: linear interpolation from the previous cycle's target to this
cycle's, reaching the new target at the last position-loop tick of the call. With the default
rates (position loop = bus cycle = 1 ms) that is "the new target applies at once and is held".

The PI / P / low-pass maths is :mod:`drives.loops` (its pure functions, compiled here).

Modelling limits: with the power stage off the bridge is taken as open (no current, so no
back-EMF braking even above the bus voltage); the screw is ideal; ``time_delay`` (P_DELAY),
``saturation`` (P_UMAX) and ``quantisation`` (P_QUANT) are the twin's drive-side effects and
are not used here (the drive has its own bus-voltage limit, encoders and loop delays).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numba import njit
from numba.core.registry import CPUDispatcher

from drives import loops
from drives.plant import effects as _effects_module
from drives.plant import sensors as _sensors_module
from drives.plant.effects import (
    N_FLAT,
    P_EXT_AMP,
    P_EXT_AT_DRIVE,
    P_EXT_COUNT,
    P_EXT_ONSET,
    P_EXT_PERIOD,
    P_EXT_WIDTH,
    plant_substep,
    pulse_train,
)
from drives.plant.sensors import encoder_counts, gaussian, index_crossing, switch_bits


def _compiled(fn: Callable[..., Any]) -> Callable[..., Any]:
    """drives.loops keeps plain functions; compile them here unless they already are."""
    return fn if isinstance(fn, CPUDispatcher) else njit(cache=True)(fn)


pi_step = _compiled(loops.pi_step)
p_step = _compiled(loops.p_step)
lowpass1_step = _compiled(loops.lowpass1_step)

# ----------------------------------------------------------------------------------------------
# Loop modes (what the CiA 402 device asks of the cascade this cycle)
# ----------------------------------------------------------------------------------------------
MODE_DISABLED = 0  # power stage off: no current, the axis coasts
MODE_POSITION = 1  # cyclic position (csp and the profile/homing generators)
MODE_VELOCITY = 2  # cyclic velocity
MODE_TORQUE = 3  # cyclic torque (force)
MODE_RAMP_TO_STOP = 4  # velocity ramps to 0 at C_DECEL, then the position is held

# ----------------------------------------------------------------------------------------------
# Drive parameters (float64 vector ``pd``)
# ----------------------------------------------------------------------------------------------
D_H = 0  # plant step, s
D_N_CUR = 1  # current-loop period, plant steps
D_N_VEL = 2  # velocity-loop period, plant steps
D_N_POS = 3  # position-loop period, plant steps
D_KF = 4  # force constant at the load, N/A
D_KE = 5  # back-EMF constant at the load, V s/m
D_R = 6  # armature resistance, ohm
D_L = 7  # armature inductance, H
D_UMAX = 8  # voltage limit, V
D_IMAX = 9  # current limit, A
D_ICONT = 10  # continuous current (I2t), A
D_CUR_KP = 11  # V/A
D_CUR_KI = 12  # V/(A s)
D_CUR_DELAY = 13  # 1: voltage applied one current period after it is computed
D_EMF_FF = 14  # 1: back-EMF feed-forward in the current loop
D_VEL_KP = 15  # N s/m
D_VEL_KI = 16  # N/m
D_VEL_LPF_ALPHA = 17  # velocity-feedback low pass, alpha per velocity sample (1 = off)
D_POS_KP = 18  # 1/s
D_VFF_GAIN = 19  # velocity feed-forward gain, 1
D_FFF_GAIN = 20  # force feed-forward gain, 1
D_VMAX = 21  # velocity demand limit, m/s (0: none)
D_CPM_MOTOR = 22  # motor encoder, counts per metre
D_CPM_LOAD = 23  # load encoder, counts per metre (0: none)
D_POS_NOISE = 24  # m (std)
D_CUR_NOISE = 25  # A (std)
D_INDEX_OFFSET = 26  # m
D_INDEX_PERIOD = 27  # m (0: single mark)
D_NEG_LIMIT = 28  # m
D_POS_LIMIT = 29  # m
D_HOME_LO = 30  # m
D_HOME_HI = 31  # m
D_POS_FB_LOAD = 32  # 1: position loop closed on the load encoder
D_ELEC_A = 33  # exp(-R h / L)
D_ELEC_MEAN = 34  # mean of exp(-R t / L) over [0, h]: (1 - a) L / (R h)
N_DRIVE = 35

# ----------------------------------------------------------------------------------------------
# State (float64 vector ``x``); 0..4 are effects.plant_substep's state, in its order
# ----------------------------------------------------------------------------------------------
X_QM = 0  # motor-side position, m
X_VM = 1  # motor-side velocity, m/s
X_QL = 2  # load position, m
X_VL = 3  # load velocity, m/s
X_Z = 4  # LuGre bristle state, m
X_I = 5  # armature current, A
X_U_APPLIED = 6  # voltage on the terminals, V
X_U_PENDING = 7  # voltage computed, waiting for the next PWM period, V
X_CUR_INT = 8  # current PI integral, V
X_I_DEMAND = 9  # A
X_VEL_INT = 10  # velocity PI integral, N
X_F_DEMAND = 11  # force demand incl. feed-forward, after the limit, N
X_V_DEMAND = 12  # m/s
X_V_EST = 13  # filtered velocity estimate, m/s
X_QMEAS_PREV = 14  # motor encoder at the previous velocity sample, m
X_Q_PREV_TARGET = 15  # position target of the previous call, m
X_Q_DEMAND = 16  # interpolated position demand at the last position tick, m
X_FE = 17  # following error at the last position tick, m
X_V_RAMP = 18  # ramp-to-stop velocity, m/s
X_Q_HOLD = 19  # position held after a ramp to stop, m
X_RAMP_DONE = 20  # 1 once the ramp reached 0
X_PREV_MODE = 21
X_TICK = 22  # global plant-step counter (exact in a float64 up to 2**53)
X_I2T = 23  # A^2 s above the continuous current
X_I_MEAS = 24  # last current sample, A
X_QM_MEAS = 25  # last motor encoder sample, m
X_VALID_VEL = 26  # 1 once a previous encoder sample exists
X_F_DRIVE = 27  # force the drive applies over the current plant step, N
X_QM_STEP_START = 28  # motor-side position at the start of the current plant step, m
N_STATE = 29

# ----------------------------------------------------------------------------------------------
# Command (float64 vector ``cmd``), constant over one call
# ----------------------------------------------------------------------------------------------
C_MODE = 0
C_POSITION = 1  # position demand, m
C_VELOCITY = 2  # velocity demand (csv) or feed-forward (csp), m/s
C_FORCE = 3  # force demand (cst) or feed-forward (csp, csv), N
C_VEL_OFFSET = 4  # 0x60B1 in SI, m/s
C_FORCE_OFFSET = 5  # 0x60B2 in SI, N
C_DECEL = 6  # ramp-to-stop deceleration, m/s^2
N_CMD = 7

# ----------------------------------------------------------------------------------------------
# Actuals (float64 vector ``out``), written at the end of the call
# ----------------------------------------------------------------------------------------------
O_T = 0  # time at the end of the call, s
O_QM_COUNTS = 1  # motor encoder, counts
O_QL_COUNTS = 2  # load encoder, counts (0 without one)
O_V_EST = 3  # velocity estimate, m/s
O_CURRENT = 4  # measured current, A
O_FORCE = 5  # K_f * measured current, N
O_VOLTAGE = 6  # applied voltage, V
O_FE = 7  # following error (demand - feedback) at the last position tick, m
O_Q_DEMAND = 8
O_V_DEMAND = 9
O_F_DEMAND = 10
O_SWITCHES = 11  # 0x60FD bits at the end of the call
O_INDEX_FRAC = 12  # time of the first index crossing, s after the call's start (-1: none)
O_INDEX_POS = 13  # exact motor position of that crossing, m
O_HOME_EDGE_POS = 14  # load position at the first home-switch edge in the call, m
O_HOME_EDGE_SEEN = 15  # 0 none, 1 rising (switch became active), -1 falling
O_LIMIT_ACTIVE = 16  # 1 if the current limit clamped the demand in this call
O_VOLT_SAT = 17  # 1 if the voltage limit clamped the current loop in this call
O_I2T = 18  # A^2 s
O_RAMP_DONE = 19
N_OUT = 20

# trace columns (one row per plant step when a trace array with rows is passed)
T_T, T_I, T_U, T_QM, T_VM, T_QL, T_VL, T_F, T_I_DEMAND, T_V_DEMAND = range(10)
N_TRACE = 10


@njit(cache=True)
def _sample_position(q: float, cpm: float, noise: float, rng: np.ndarray) -> float:
    if noise > 0.0:
        q += noise * gaussian(rng)
    return encoder_counts(q, cpm) / cpm


@njit(cache=True)
def _enter_mode(mode: int, prev: int, x: np.ndarray, ox: int, cmd: np.ndarray, oc: int) -> None:
    """Bumpless transfer between modes (integrators and references) of the drive whose state
    starts at ``x[ox]`` and command at ``cmd[oc]``."""
    if mode == MODE_DISABLED:
        x[ox + X_CUR_INT] = 0.0
        x[ox + X_VEL_INT] = 0.0
        x[ox + X_I_DEMAND] = 0.0
        x[ox + X_F_DEMAND] = 0.0
        x[ox + X_V_DEMAND] = 0.0
        x[ox + X_U_APPLIED] = 0.0
        x[ox + X_U_PENDING] = 0.0
        return
    if prev == MODE_TORQUE and mode != MODE_TORQUE:
        # the velocity integral takes over the force the torque mode was producing
        x[ox + X_VEL_INT] = x[ox + X_F_DEMAND]
    if mode == MODE_POSITION:
        x[ox + X_Q_PREV_TARGET] = cmd[oc + C_POSITION]
    elif mode == MODE_RAMP_TO_STOP:
        x[ox + X_V_RAMP] = x[ox + X_V_EST]
        x[ox + X_RAMP_DONE] = 0.0


@njit(cache=True, inline="always")
def run_drives(n_steps, n_drives, x, rng, pp, pd, cmd, out, trace,  # numba infers the types
               mechanics, xm, pm, mtrace):
    """Advance ``n_drives`` drives by ``n_steps`` plant steps on one mechanics; fill ``out``.

    The one implementation of a drive's cycle (sensors, loops, electrics, events, actuals),
    shared by :func:`advance_cycle` (one drive on its own mechanics) and the machine kernels of
    :mod:`drives.plant.machine` (several drives on one coupled mechanics). Drive ``i``'s vectors
    are the ``i``-th blocks of the flat arrays: ``x[i * N_STATE:]``, ``pp[i * N_FLAT:]``,
    ``pd[i * N_DRIVE:]``, ``cmd[i * N_CMD:]``, ``out[i * N_OUT:]``, ``rng[i]``; with one drive
    they are its own vectors. All drives share the plant step ``pd[D_H]`` of drive 0.

    At every plant step each drive runs its sensors, loops and electrics on its mechanical
    state ``x[X_QM:X_Z]`` and leaves its force in ``x[X_F_DRIVE]``; then
    ``mechanics(j, n_drives, x, state0, t, h, pp, xm, pm, mtrace)`` moves the mechanics one
    step under those forces and writes every drive's new ``X_QM, X_VM, X_QL, X_VL`` back
    (``state0`` is ``x[0:5]``, ``xm``/``pm`` the machine's own state and parameters,
    ``mtrace`` its trace). ``mechanics`` is a compiled function passed in, so each caller gets
    this loop specialised for its mechanics, with no per-step dispatch; :func:`own_mechanics`
    is written out in place. ``trace`` records drive 0 when there is one drive.

    Inlined into its callers (``inline="always"``): the loop then works on the caller's own
    arrays, with no per-step array hand-over (numba reference counting, which cost ~50 %
    of the single-drive kernel when the per-step body was a called helper), and each cached
    caller carries the code of the mechanics it was built with.
    """
    h = pd[D_H]
    tracing = trace.shape[0] >= n_steps and n_steps > 0 and n_drives == 1
    # the noise generator of drive i is rng[i]; the sensor laws take a one-element array
    if n_drives == 1:
        r1 = rng
    else:
        r1 = np.empty(1, dtype=rng.dtype)
    k0 = int(x[X_TICK])
    t0 = k0 * h
    state0 = x[0:5]

    for i in range(n_drives):
        ox = i * N_STATE
        op = i * N_DRIVE
        oc = i * N_CMD
        oo = i * N_OUT
        kf = pd[op + D_KF]
        fmax = pd[op + D_IMAX] * kf
        mode = int(cmd[oc + C_MODE])
        prev = int(x[ox + X_PREV_MODE])
        if mode != prev:
            _enter_mode(mode, prev, x, ox, cmd, oc)
            x[ox + X_PREV_MODE] = mode
        limit_active = 0.0
        if mode == MODE_TORQUE:
            # the force demand goes straight to the current loop, from the first current tick
            f_cmd = cmd[oc + C_FORCE] + cmd[oc + C_FORCE_OFFSET]
            if f_cmd > fmax or f_cmd < -fmax:
                limit_active = 1.0
            f = min(max(f_cmd, -fmax), fmax)
            x[ox + X_V_DEMAND] = 0.0
            x[ox + X_F_DEMAND] = f
            x[ox + X_I_DEMAND] = f / kf
        # the call's accumulators live in the actuals they end up in
        out[oo + O_LIMIT_ACTIVE] = limit_active
        out[oo + O_VOLT_SAT] = 0.0
        out[oo + O_INDEX_FRAC] = -1.0
        out[oo + O_INDEX_POS] = 0.0
        out[oo + O_HOME_EDGE_SEEN] = 0.0
        out[oo + O_HOME_EDGE_POS] = 0.0
        # home-switch bit at the call's start, until the end of the call rewrites O_SWITCHES
        out[oo + O_SWITCHES] = switch_bits(x[ox + X_QL], pd[op + D_NEG_LIMIT],
                                           pd[op + D_POS_LIMIT], pd[op + D_HOME_LO],
                                           pd[op + D_HOME_HI]) & 4

    for j in range(n_steps):
        k = k0 + j
        t = k * h
        for i in range(n_drives):
            ox = i * N_STATE
            op = i * N_DRIVE
            opp = i * N_FLAT
            oc = i * N_CMD
            oo = i * N_OUT
            n_cur = int(pd[op + D_N_CUR])
            n_vel = int(pd[op + D_N_VEL])
            n_pos = int(pd[op + D_N_POS])
            kf = pd[op + D_KF]
            ke = pd[op + D_KE]
            pos_noise = pd[op + D_POS_NOISE]
            fb_load = pd[op + D_POS_FB_LOAD] > 0.5 and pd[op + D_CPM_LOAD] > 0.0
            mode = int(cmd[oc + C_MODE])
            enabled = mode != MODE_DISABLED
            pos_tick = k % n_pos == 0
            vel_tick = k % n_vel == 0
            cur_tick = k % n_cur == 0
            r1[0] = rng[i]

            # 1. sensors
            if pos_tick or vel_tick:
                x[ox + X_QM_MEAS] = _sample_position(x[ox + X_QM], pd[op + D_CPM_MOTOR],
                                                     pos_noise, r1)

            # 2. position loop
            if pos_tick:
                vmax = pd[op + D_VMAX] if pd[op + D_VMAX] > 0.0 else math.inf
                if fb_load:
                    q_fb = _sample_position(x[ox + X_QL], pd[op + D_CPM_LOAD], pos_noise, r1)
                else:
                    q_fb = x[ox + X_QM_MEAS]
                if mode == MODE_POSITION:
                    # position ticks in this call: so far (this one included), and in all
                    j_pos = k // n_pos - (k0 - 1) // n_pos
                    n_pos_ticks = (k0 + n_steps - 1) // n_pos - (k0 - 1) // n_pos
                    q_prev_target = x[ox + X_Q_PREV_TARGET]
                    qd = (q_prev_target
                          + (cmd[oc + C_POSITION] - q_prev_target) * j_pos / n_pos_ticks)
                    e = qd - q_fb
                    x[ox + X_Q_DEMAND] = qd
                    x[ox + X_FE] = e
                    v_cmd = cmd[oc + C_VELOCITY] + cmd[oc + C_VEL_OFFSET]
                    x[ox + X_V_DEMAND] = p_step(e, v_cmd, pd[op + D_POS_KP], pd[op + D_VFF_GAIN],
                                                -vmax, vmax)
                elif mode == MODE_RAMP_TO_STOP and x[ox + X_RAMP_DONE] > 0.5:
                    e = x[ox + X_Q_HOLD] - q_fb
                    x[ox + X_Q_DEMAND] = x[ox + X_Q_HOLD]
                    x[ox + X_FE] = e
                    x[ox + X_V_DEMAND] = p_step(e, 0.0, pd[op + D_POS_KP], 0.0, -vmax, vmax)
                else:
                    x[ox + X_Q_DEMAND] = q_fb
                    x[ox + X_FE] = 0.0

            # 3. velocity loop
            if vel_tick:
                t_vel = n_vel * h
                fmax = pd[op + D_IMAX] * kf
                qm = x[ox + X_QM_MEAS]
                if x[ox + X_VALID_VEL] > 0.5:
                    v_raw = (qm - x[ox + X_QMEAS_PREV]) / t_vel
                else:
                    v_raw = 0.0
                    x[ox + X_VALID_VEL] = 1.0
                x[ox + X_QMEAS_PREV] = qm
                x[ox + X_V_EST] = lowpass1_step(x[ox + X_V_EST], v_raw, pd[op + D_VEL_LPF_ALPHA])
                f_ff = 0.0
                closed = False
                if mode == MODE_POSITION:
                    f_ff = pd[op + D_FFF_GAIN] * (cmd[oc + C_FORCE] + cmd[oc + C_FORCE_OFFSET])
                    closed = True
                elif mode == MODE_VELOCITY:
                    vmax = pd[op + D_VMAX] if pd[op + D_VMAX] > 0.0 else math.inf
                    v_cmd = cmd[oc + C_VELOCITY] + cmd[oc + C_VEL_OFFSET]
                    x[ox + X_V_DEMAND] = min(max(v_cmd, -vmax), vmax)
                    f_ff = pd[op + D_FFF_GAIN] * (cmd[oc + C_FORCE] + cmd[oc + C_FORCE_OFFSET])
                    closed = True
                elif mode == MODE_RAMP_TO_STOP:
                    if x[ox + X_RAMP_DONE] < 0.5:
                        vr = x[ox + X_V_RAMP]
                        dv = abs(cmd[oc + C_DECEL]) * t_vel
                        if abs(vr) <= dv:
                            vr = 0.0
                            x[ox + X_RAMP_DONE] = 1.0
                            # hold where the ramp ended (the load encoder's last sample when
                            # the position loop is closed on it)
                            x[ox + X_Q_HOLD] = x[ox + X_Q_DEMAND] if fb_load else qm
                        else:
                            vr -= dv if vr > 0.0 else -dv
                        x[ox + X_V_RAMP] = vr
                        x[ox + X_V_DEMAND] = vr
                    closed = True
                if closed:
                    ev = x[ox + X_V_DEMAND] - x[ox + X_V_EST]
                    f_pi, x[ox + X_VEL_INT] = pi_step(x[ox + X_VEL_INT], ev, pd[op + D_VEL_KP],
                                                      pd[op + D_VEL_KI], t_vel, -fmax - f_ff,
                                                      fmax - f_ff)
                    f_unlimited = pd[op + D_VEL_KP] * ev + x[ox + X_VEL_INT] + f_ff
                    f = f_pi + f_ff
                    if f_unlimited > fmax or f_unlimited < -fmax:
                        out[oo + O_LIMIT_ACTIVE] = 1.0
                    f = min(max(f, -fmax), fmax)
                    x[ox + X_F_DEMAND] = f
                    x[ox + X_I_DEMAND] = f / kf

            # 4. current loop
            if cur_tick:
                i_meas = x[ox + X_I]
                cur_noise = pd[op + D_CUR_NOISE]
                if cur_noise > 0.0:
                    i_meas += cur_noise * gaussian(r1)
                x[ox + X_I_MEAS] = i_meas
                if enabled:
                    umax = pd[op + D_UMAX]
                    u_ff = ke * x[ox + X_V_EST] if pd[op + D_EMF_FF] > 0.5 else 0.0
                    ei = x[ox + X_I_DEMAND] - i_meas
                    u_pi, x[ox + X_CUR_INT] = pi_step(x[ox + X_CUR_INT], ei, pd[op + D_CUR_KP],
                                                      pd[op + D_CUR_KI], n_cur * h, -umax - u_ff,
                                                      umax - u_ff)
                    u_unlimited = pd[op + D_CUR_KP] * ei + x[ox + X_CUR_INT] + u_ff
                    if u_unlimited > umax or u_unlimited < -umax:
                        out[oo + O_VOLT_SAT] = 1.0
                    u = min(max(u_pi + u_ff, -umax), umax)
                    if pd[op + D_CUR_DELAY] > 0.5:
                        x[ox + X_U_APPLIED] = x[ox + X_U_PENDING]
                        x[ox + X_U_PENDING] = u
                    else:
                        x[ox + X_U_APPLIED] = u
            rng[i] = r1[0]

            # 5a. electrics: exact for a voltage held and a velocity frozen over h
            i0 = x[ox + X_I]
            if enabled:
                i_inf = (x[ox + X_U_APPLIED] - ke * x[ox + X_VM]) / pd[op + D_R]
                x[ox + X_I] = i_inf + (i0 - i_inf) * pd[op + D_ELEC_A]
                i_mean = i_inf + (i0 - i_inf) * pd[op + D_ELEC_MEAN]
            else:
                # power stage off: the bridge is open, no current can flow
                x[ox + X_I] = 0.0
                i_mean = 0.0
            f_drive = kf * i_mean
            if pp[opp + P_EXT_AT_DRIVE] >= 0.5 and pp[opp + P_EXT_AMP] != 0.0:
                f_drive += pp[opp + P_EXT_AMP] * pulse_train(
                    t, pp[opp + P_EXT_ONSET], pp[opp + P_EXT_WIDTH], pp[opp + P_EXT_PERIOD],
                    pp[opp + P_EXT_COUNT])
            icont = pd[op + D_ICONT]
            i2t = x[ox + X_I2T] + (i_mean * i_mean - icont * icont) * h
            x[ox + X_I2T] = i2t if i2t > 0.0 else 0.0
            x[ox + X_F_DRIVE] = f_drive
            # the motor position before the mechanics step, for the index crossing
            x[ox + X_QM_STEP_START] = x[ox + X_QM]

        # 5b. the mechanics: one step under every drive's force
        if mechanics is own_mechanics:
            # called here, not through own_mechanics, to keep array hand-overs (reference
            # counting) out of the single drive's inner loop
            plant_substep(state0, x[X_F_DRIVE], t, h, pp)
        else:
            mechanics(j, n_drives, x, state0, t, h, pp, xm, pm, mtrace)

        # 6. events over the step: the first index crossing and home-switch edge of the call
        for i in range(n_drives):
            ox = i * N_STATE
            op = i * N_DRIVE
            oo = i * N_OUT
            qm_old = x[ox + X_QM_STEP_START]
            qm = x[ox + X_QM]
            if out[oo + O_INDEX_FRAC] < 0.0:
                frac = index_crossing(qm_old, qm, pd[op + D_INDEX_OFFSET],
                                      pd[op + D_INDEX_PERIOD])
                if frac >= 0.0:
                    out[oo + O_INDEX_FRAC] = (t - t0) + frac * h
                    out[oo + O_INDEX_POS] = qm_old + frac * (qm - qm_old)
            if out[oo + O_HOME_EDGE_SEEN] == 0.0:
                ql = x[ox + X_QL]
                home_now = switch_bits(ql, pd[op + D_NEG_LIMIT], pd[op + D_POS_LIMIT],
                                       pd[op + D_HOME_LO], pd[op + D_HOME_HI]) & 4
                if home_now != int(out[oo + O_SWITCHES]):
                    out[oo + O_HOME_EDGE_SEEN] = 1.0 if home_now else -1.0
                    out[oo + O_HOME_EDGE_POS] = ql
        if tracing:
            enabled = int(cmd[C_MODE]) != MODE_DISABLED
            trace[j, T_T] = t + h
            trace[j, T_I] = x[X_I]
            trace[j, T_U] = x[X_U_APPLIED] if enabled else 0.0
            trace[j, T_QM] = x[X_QM]
            trace[j, T_VM] = x[X_VM]
            trace[j, T_QL] = x[X_QL]
            trace[j, T_VL] = x[X_VL]
            trace[j, T_F] = x[X_F_DRIVE]
            trace[j, T_I_DEMAND] = x[X_I_DEMAND]
            trace[j, T_V_DEMAND] = x[X_V_DEMAND]

    # actuals at the end of the call (what the next SYNC's TPDO carries)
    for i in range(n_drives):
        ox = i * N_STATE
        op = i * N_DRIVE
        oc = i * N_CMD
        oo = i * N_OUT
        cpm = pd[op + D_CPM_MOTOR]
        cpm_load = pd[op + D_CPM_LOAD]
        pos_noise = pd[op + D_POS_NOISE]
        enabled = int(cmd[oc + C_MODE]) != MODE_DISABLED
        x[ox + X_TICK] = float(k0 + n_steps)
        x[ox + X_Q_PREV_TARGET] = cmd[oc + C_POSITION]
        r1[0] = rng[i]
        out[oo + O_T] = (k0 + n_steps) * h
        qe = x[ox + X_QM] + (pos_noise * gaussian(r1) if pos_noise > 0.0 else 0.0)
        out[oo + O_QM_COUNTS] = encoder_counts(qe, cpm)
        if cpm_load > 0.0:
            ql = x[ox + X_QL] + (pos_noise * gaussian(r1) if pos_noise > 0.0 else 0.0)
            out[oo + O_QL_COUNTS] = encoder_counts(ql, cpm_load)
        else:
            out[oo + O_QL_COUNTS] = 0.0
        rng[i] = r1[0]
        out[oo + O_V_EST] = x[ox + X_V_EST]
        out[oo + O_CURRENT] = x[ox + X_I_MEAS] if enabled else 0.0
        out[oo + O_FORCE] = pd[op + D_KF] * out[oo + O_CURRENT]
        out[oo + O_VOLTAGE] = x[ox + X_U_APPLIED] if enabled else 0.0
        out[oo + O_FE] = x[ox + X_FE]
        out[oo + O_Q_DEMAND] = x[ox + X_Q_DEMAND]
        out[oo + O_V_DEMAND] = x[ox + X_V_DEMAND]
        out[oo + O_F_DEMAND] = x[ox + X_F_DEMAND]
        out[oo + O_SWITCHES] = switch_bits(x[ox + X_QL], pd[op + D_NEG_LIMIT],
                                           pd[op + D_POS_LIMIT], pd[op + D_HOME_LO],
                                           pd[op + D_HOME_HI])
        out[oo + O_I2T] = x[ox + X_I2T]
        out[oo + O_RAMP_DONE] = x[ox + X_RAMP_DONE]


@njit(cache=True)
def own_mechanics(j: int, n_drives: int, x: np.ndarray, state0: np.ndarray, t: float, h: float,
                  pp: np.ndarray, xm: np.ndarray, pm: np.ndarray, mtrace: np.ndarray) -> None:
    """A drive on its own mechanics: :func:`drives.plant.effects.plant_substep` (rigid or
    two-mass, with every load effect) under the drive's force."""
    plant_substep(state0, x[X_F_DRIVE], t, h, pp)


@njit(cache=True)
def advance_cycle(n_steps: int, x: np.ndarray, rng: np.ndarray, pp: np.ndarray,
                  pd: np.ndarray, cmd: np.ndarray, out: np.ndarray,
                  trace: np.ndarray) -> None:
    """Advance one drive by ``n_steps`` plant steps under ``cmd``; fill ``out``.

    ``pp`` is the effect library's flat vector (``drives.plant.effects.P_*``), ``pd`` the drive
    vector (``D_*``), ``x`` the state (``X_*``), ``rng`` the drive's noise generator state,
    ``trace`` an (n_steps, N_TRACE) array to record every plant step, or (0, N_TRACE) for none.
    """
    run_drives(n_steps, 1, x, rng, pp, pd, cmd, out, trace, own_mechanics, pp, pp, trace)


@njit(cache=True)
def run_plant(state: np.ndarray, f_drive: np.ndarray, t0: float, h: float, pp: np.ndarray,
              trace: np.ndarray) -> None:
    """Open-loop mechanics under a given drive force per step (N), for physics checks.

    ``trace[j] = (q_motor, v_motor, q_load, v_load)`` after step ``j``.
    """
    for j in range(f_drive.shape[0]):
        plant_substep(state, f_drive[j], t0 + j * h, h, pp)
        trace[j, 0] = state[0]
        trace[j, 1] = state[1]
        trace[j, 2] = state[2]
        trace[j, 3] = state[3]


def stamp_cache_with_sources(dispatchers: tuple[object, ...], sources: tuple[ModuleType, ...]) -> None:
    """Make the on-disk cache of these kernels depend on the sources they inline.

    numba's ``cache=True`` checks only the file that defines the cached function; a change in
    a callee from another module (effects.py, sensors.py, loops.py) would silently load stale
    machine code (numba issue #1833, listed in numba's caching notes). Folding a digest of
    those sources into the cache's source stamp makes such a change a cache miss. Uses
    numba's private cache attributes; if they move, caching simply falls back to numba's
    own rule. Every module with compiled kernels that inline the drive's calls this (the
    gantry's, the arm's, the twin's drive replay).
    """
    digest = hashlib.sha256()
    for mod in sources:
        digest.update(Path(str(mod.__file__)).read_bytes())
    for d in dispatchers:
        cache_file = getattr(getattr(d, "_cache", None), "_cache_file", None)
        if cache_file is not None and hasattr(cache_file, "_source_stamp"):
            cache_file._source_stamp = (cache_file._source_stamp, digest.hexdigest())


stamp_cache_with_sources((advance_cycle, run_drives, own_mechanics, run_plant, _sample_position,
                          _enter_mode), (_effects_module, _sensors_module, loops))
