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
from pathlib import Path

import numpy as np
from numba import njit
from numba.core.registry import CPUDispatcher

from drives import loops
from drives.plant import effects as _effects_module
from drives.plant import sensors as _sensors_module
from drives.plant.effects import (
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


def _compiled(fn):  # type: ignore[no-untyped-def]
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
N_STATE = 27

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
def _enter_mode(mode: int, prev: int, x: np.ndarray, cmd: np.ndarray) -> None:
    """Bumpless transfer between modes (integrators and references)."""
    if mode == MODE_DISABLED:
        x[X_CUR_INT] = 0.0
        x[X_VEL_INT] = 0.0
        x[X_I_DEMAND] = 0.0
        x[X_F_DEMAND] = 0.0
        x[X_V_DEMAND] = 0.0
        x[X_U_APPLIED] = 0.0
        x[X_U_PENDING] = 0.0
        return
    if prev == MODE_TORQUE and mode != MODE_TORQUE:
        # the velocity integral takes over the force the torque mode was producing
        x[X_VEL_INT] = x[X_F_DEMAND]
    if mode == MODE_POSITION:
        x[X_Q_PREV_TARGET] = cmd[C_POSITION]
    elif mode == MODE_RAMP_TO_STOP:
        x[X_V_RAMP] = x[X_V_EST]
        x[X_RAMP_DONE] = 0.0


@njit(cache=True)
def advance_cycle(n_steps: int, x: np.ndarray, rng: np.ndarray, pp: np.ndarray,
                  pd: np.ndarray, cmd: np.ndarray, out: np.ndarray,
                  trace: np.ndarray) -> None:
    """Advance one drive by ``n_steps`` plant steps under ``cmd``; fill ``out``.

    ``pp`` is the effect library's flat vector (``drives.plant.effects.P_*``), ``pd`` the drive
    vector (``D_*``), ``x`` the state (``X_*``), ``rng`` the drive's noise generator state,
    ``trace`` an (n_steps, N_TRACE) array to record every plant step, or (0, N_TRACE) for none.
    """
    h = pd[D_H]
    n_cur = int(pd[D_N_CUR])
    n_vel = int(pd[D_N_VEL])
    n_pos = int(pd[D_N_POS])
    t_vel = n_vel * h
    t_cur = n_cur * h
    kf = pd[D_KF]
    ke = pd[D_KE]
    r_a = pd[D_R]
    umax = pd[D_UMAX]
    imax = pd[D_IMAX]
    fmax = imax * kf
    icont2 = pd[D_ICONT] * pd[D_ICONT]
    cpm = pd[D_CPM_MOTOR]
    cpm_load = pd[D_CPM_LOAD]
    pos_noise = pd[D_POS_NOISE]
    cur_noise = pd[D_CUR_NOISE]
    fb_load = pd[D_POS_FB_LOAD] > 0.5 and cpm_load > 0.0
    vmax = pd[D_VMAX] if pd[D_VMAX] > 0.0 else math.inf
    elec_a = pd[D_ELEC_A]
    elec_mean = pd[D_ELEC_MEAN]
    delay = pd[D_CUR_DELAY] > 0.5
    emf_ff = pd[D_EMF_FF] > 0.5
    ext_at_drive = pp[P_EXT_AT_DRIVE] >= 0.5 and pp[P_EXT_AMP] != 0.0
    tracing = trace.shape[0] >= n_steps and n_steps > 0

    mode = int(cmd[C_MODE])
    prev = int(x[X_PREV_MODE])
    if mode != prev:
        _enter_mode(mode, prev, x, cmd)
        x[X_PREV_MODE] = mode
    enabled = mode != MODE_DISABLED
    q_target = cmd[C_POSITION]
    v_cmd = cmd[C_VELOCITY] + cmd[C_VEL_OFFSET]
    f_cmd = cmd[C_FORCE] + cmd[C_FORCE_OFFSET]
    decel = abs(cmd[C_DECEL])

    limit_active = 0.0
    if mode == MODE_TORQUE:
        # the force demand goes straight to the current loop, from the first current tick
        if f_cmd > fmax or f_cmd < -fmax:
            limit_active = 1.0
        f = min(max(f_cmd, -fmax), fmax)
        x[X_V_DEMAND] = 0.0
        x[X_F_DEMAND] = f
        x[X_I_DEMAND] = f / kf

    k0 = int(x[X_TICK])
    # position ticks in [k0, k0 + n_steps): the interpolation denominator
    n_pos_ticks = (k0 + n_steps - 1) // n_pos - (k0 - 1) // n_pos
    j_pos = 0
    q_prev_target = x[X_Q_PREV_TARGET]

    state = x[0:5]
    volt_sat = 0.0
    index_t = -1.0
    index_pos = 0.0
    home_seen = 0.0
    home_pos = 0.0
    home_prev = switch_bits(x[X_QL], pd[D_NEG_LIMIT], pd[D_POS_LIMIT], pd[D_HOME_LO],
                            pd[D_HOME_HI]) & 4
    t0 = k0 * h

    for j in range(n_steps):
        k = k0 + j
        t = k * h
        pos_tick = k % n_pos == 0
        vel_tick = k % n_vel == 0
        cur_tick = k % n_cur == 0

        # 1. sensors
        if pos_tick or vel_tick:
            x[X_QM_MEAS] = _sample_position(state[0], cpm, pos_noise, rng)

        # 2. position loop
        if pos_tick:
            if fb_load:
                q_fb = _sample_position(state[2], cpm_load, pos_noise, rng)
            else:
                q_fb = x[X_QM_MEAS]
            if mode == MODE_POSITION:
                j_pos += 1
                qd = q_prev_target + (q_target - q_prev_target) * j_pos / n_pos_ticks
                e = qd - q_fb
                x[X_Q_DEMAND] = qd
                x[X_FE] = e
                x[X_V_DEMAND] = p_step(e, v_cmd, pd[D_POS_KP], pd[D_VFF_GAIN], -vmax, vmax)
            elif mode == MODE_RAMP_TO_STOP and x[X_RAMP_DONE] > 0.5:
                e = x[X_Q_HOLD] - q_fb
                x[X_Q_DEMAND] = x[X_Q_HOLD]
                x[X_FE] = e
                x[X_V_DEMAND] = p_step(e, 0.0, pd[D_POS_KP], 0.0, -vmax, vmax)
            else:
                x[X_Q_DEMAND] = q_fb
                x[X_FE] = 0.0

        # 3. velocity loop
        if vel_tick:
            qm = x[X_QM_MEAS]
            if x[X_VALID_VEL] > 0.5:
                v_raw = (qm - x[X_QMEAS_PREV]) / t_vel
            else:
                v_raw = 0.0
                x[X_VALID_VEL] = 1.0
            x[X_QMEAS_PREV] = qm
            x[X_V_EST] = lowpass1_step(x[X_V_EST], v_raw, pd[D_VEL_LPF_ALPHA])
            f_ff = 0.0
            closed = False
            if mode == MODE_POSITION:
                f_ff = pd[D_FFF_GAIN] * f_cmd
                closed = True
            elif mode == MODE_VELOCITY:
                x[X_V_DEMAND] = min(max(v_cmd, -vmax), vmax)
                f_ff = pd[D_FFF_GAIN] * f_cmd
                closed = True
            elif mode == MODE_RAMP_TO_STOP:
                if x[X_RAMP_DONE] < 0.5:
                    vr = x[X_V_RAMP]
                    dv = decel * t_vel
                    if abs(vr) <= dv:
                        vr = 0.0
                        x[X_RAMP_DONE] = 1.0
                        # hold where the ramp ended (the load encoder's last sample when
                        # the position loop is closed on it)
                        x[X_Q_HOLD] = x[X_Q_DEMAND] if fb_load else qm
                    else:
                        vr -= dv if vr > 0.0 else -dv
                    x[X_V_RAMP] = vr
                    x[X_V_DEMAND] = vr
                closed = True
            if closed:
                ev = x[X_V_DEMAND] - x[X_V_EST]
                f_pi, x[X_VEL_INT] = pi_step(x[X_VEL_INT], ev, pd[D_VEL_KP], pd[D_VEL_KI],
                                             t_vel, -fmax - f_ff, fmax - f_ff)
                f_unlimited = pd[D_VEL_KP] * ev + x[X_VEL_INT] + f_ff
                f = f_pi + f_ff
                if f_unlimited > fmax or f_unlimited < -fmax:
                    limit_active = 1.0
                f = min(max(f, -fmax), fmax)
                x[X_F_DEMAND] = f
                x[X_I_DEMAND] = f / kf

        # 4. current loop
        if cur_tick:
            i_meas = x[X_I]
            if cur_noise > 0.0:
                i_meas += cur_noise * gaussian(rng)
            x[X_I_MEAS] = i_meas
            if enabled:
                u_ff = ke * x[X_V_EST] if emf_ff else 0.0
                ei = x[X_I_DEMAND] - i_meas
                u_pi, x[X_CUR_INT] = pi_step(x[X_CUR_INT], ei, pd[D_CUR_KP], pd[D_CUR_KI],
                                             t_cur, -umax - u_ff, umax - u_ff)
                u_unlimited = pd[D_CUR_KP] * ei + x[X_CUR_INT] + u_ff
                if u_unlimited > umax or u_unlimited < -umax:
                    volt_sat = 1.0
                u = min(max(u_pi + u_ff, -umax), umax)
                if delay:
                    x[X_U_APPLIED] = x[X_U_PENDING]
                    x[X_U_PENDING] = u
                else:
                    x[X_U_APPLIED] = u

        # 5. plant: electrics (exact for held u, frozen v), then mechanics and effects
        i0 = x[X_I]
        if enabled:
            i_inf = (x[X_U_APPLIED] - ke * state[1]) / r_a
            x[X_I] = i_inf + (i0 - i_inf) * elec_a
            i_mean = i_inf + (i0 - i_inf) * elec_mean
        else:
            # power stage off: the bridge is open, no current can flow
            x[X_I] = 0.0
            i_mean = 0.0
        f_drive = kf * i_mean
        if ext_at_drive:
            f_drive += pp[P_EXT_AMP] * pulse_train(t, pp[P_EXT_ONSET], pp[P_EXT_WIDTH],
                                                   pp[P_EXT_PERIOD], pp[P_EXT_COUNT])
        i2t = x[X_I2T] + (i_mean * i_mean - icont2) * h
        x[X_I2T] = i2t if i2t > 0.0 else 0.0
        qm_old = state[0]
        plant_substep(state, f_drive, t, h, pp)

        if index_t < 0.0:
            frac = index_crossing(qm_old, state[0], pd[D_INDEX_OFFSET], pd[D_INDEX_PERIOD])
            if frac >= 0.0:
                index_t = (t - t0) + frac * h
                index_pos = qm_old + frac * (state[0] - qm_old)
        if home_seen == 0.0:
            home_now = switch_bits(state[2], pd[D_NEG_LIMIT], pd[D_POS_LIMIT], pd[D_HOME_LO],
                                   pd[D_HOME_HI]) & 4
            if home_now != home_prev:
                home_seen = 1.0 if home_now else -1.0
                home_pos = state[2]
        if tracing:
            trace[j, T_T] = t + h
            trace[j, T_I] = x[X_I]
            trace[j, T_U] = x[X_U_APPLIED] if enabled else 0.0
            trace[j, T_QM] = state[0]
            trace[j, T_VM] = state[1]
            trace[j, T_QL] = state[2]
            trace[j, T_VL] = state[3]
            trace[j, T_F] = f_drive
            trace[j, T_I_DEMAND] = x[X_I_DEMAND]
            trace[j, T_V_DEMAND] = x[X_V_DEMAND]

    x[X_TICK] = float(k0 + n_steps)
    x[X_Q_PREV_TARGET] = q_target

    # actuals at the end of the call (what the next SYNC's TPDO carries)
    out[O_T] = (k0 + n_steps) * h
    qe = state[0] + (pos_noise * gaussian(rng) if pos_noise > 0.0 else 0.0)
    out[O_QM_COUNTS] = encoder_counts(qe, cpm)
    if cpm_load > 0.0:
        ql = state[2] + (pos_noise * gaussian(rng) if pos_noise > 0.0 else 0.0)
        out[O_QL_COUNTS] = encoder_counts(ql, cpm_load)
    else:
        out[O_QL_COUNTS] = 0.0
    out[O_V_EST] = x[X_V_EST]
    out[O_CURRENT] = x[X_I_MEAS] if enabled else 0.0
    out[O_FORCE] = kf * out[O_CURRENT]
    out[O_VOLTAGE] = x[X_U_APPLIED] if enabled else 0.0
    out[O_FE] = x[X_FE]
    out[O_Q_DEMAND] = x[X_Q_DEMAND]
    out[O_V_DEMAND] = x[X_V_DEMAND]
    out[O_F_DEMAND] = x[X_F_DEMAND]
    out[O_SWITCHES] = switch_bits(state[2], pd[D_NEG_LIMIT], pd[D_POS_LIMIT], pd[D_HOME_LO],
                                  pd[D_HOME_HI])
    out[O_INDEX_FRAC] = index_t
    out[O_INDEX_POS] = index_pos
    out[O_HOME_EDGE_POS] = home_pos
    out[O_HOME_EDGE_SEEN] = home_seen
    out[O_LIMIT_ACTIVE] = limit_active
    out[O_VOLT_SAT] = volt_sat
    out[O_I2T] = x[X_I2T]
    out[O_RAMP_DONE] = x[X_RAMP_DONE]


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


def _stamp_cache_with_dependencies(*dispatchers: object) -> None:
    """Make the on-disk cache of these kernels depend on the sources they inline.

    numba's ``cache=True`` checks only the file that defines the cached function; a change in
    a callee from another module (effects.py, sensors.py, loops.py) would silently load stale
    machine code (numba issue #1833, listed in numba's caching notes). Folding a digest of
    those sources into the cache's source stamp makes such a change a cache miss. Uses
    numba's private cache attributes; if they move, caching simply falls back to numba's
    own rule.
    """
    digest = hashlib.sha256()
    for mod in (_effects_module, _sensors_module, loops):
        digest.update(Path(str(mod.__file__)).read_bytes())
    for d in dispatchers:
        cache_file = getattr(getattr(d, "_cache", None), "_cache_file", None)
        if cache_file is not None and hasattr(cache_file, "_source_stamp"):
            cache_file._source_stamp = (cache_file._source_stamp, digest.hexdigest())


_stamp_cache_with_dependencies(advance_cycle, run_plant, _sample_position, _enter_mode)
