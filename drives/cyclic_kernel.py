"""A drive's steady SYNC, compiled: its csp cycle, the lock to the SYNC, its RPDOs and TPDOs.

In the steady regime (``drives.cyclic``) the SYNC a drive receives ends its csp cycle (the
command read from the OD and scaled, the plant kernel, the following-error check, ten actual
values rounded and saturated to their data types, the statusword's bits), locks the drive's
cycle to it, applies the synchronous RPDOs and packs the synchronous TPDOs. :func:`csp_sync` does
all of it in one call around the kernel (:func:`drives.plant.kernel.advance_cycle`, called from
inside), on the drive's process image (``fieldbus.cia301.image``: the objects it reads and
writes, in the ``S_*`` slots and the PDO layouts' slots), leaving the node's state in two small
arrays (``ints``, ``floats``: the ``I_*``/``F_*`` slots).

It computes what the Python code computes, in the same order and with the same floating-point
operations (numba keeps IEEE semantics: no fast-math; ``round`` of a float is Python's, half to
even, once the value is clamped into the range where the conversion is defined). A cycle that is
not plain (a limit switch, the I2t limit, a following-error fault, a value that is not a number)
returns :data:`EXCEPTIONAL` having changed nothing but the plant's state, and the caller finishes
it in Python (``drives.cyclic._finish_csp_cycle``), as the reference does.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drives.plant import kernel as K

# --- the drive's process image (fieldbus.cia301.image): the objects the cycle reads and writes,
# bound in this order when the node is made (DriveNode.CYCLE_OBJECTS) ------------------------
S_CONTROLWORD = 0  # 0x6040
S_STATUSWORD = 1  # 0x6041
S_TARGET = 2  # 0x607A
S_SWLIM_LO = 3  # 0x607D:01
S_SWLIM_HI = 4  # 0x607D:02
S_VEL_OFFSET = 5  # 0x60B1
S_TORQUE_OFFSET = 6  # 0x60B2
S_FE_WINDOW = 7  # 0x6065
S_FE_TIMEOUT = 8  # 0x6066
S_VFF_GAIN = 9  # the csp velocity feed-forward gain, per mille
S_POS_INTERNAL = 10  # 0x6063
S_POS = 11  # 0x6064
S_POS_DEMAND = 12  # 0x6062
S_VEL = 13  # 0x606C
S_VEL_DEMAND = 14  # 0x606B
S_TORQUE = 15  # 0x6077
S_CURRENT = 16  # 0x6078
S_FE = 17  # 0x60F4
S_POS_ADDITIONAL = 18  # 0x60E4:01
S_INPUTS = 19  # 0x60FD
N_CYCLE_SLOTS = 20

# --- the node's state the call leaves (``ints``, ``floats``) ---------------------------------
I_LIMITED = 0  # the target was clamped by 0x607D (statusword bit 11)
I_FE_FLAG = 1  # following error (statusword bit 13)
I_T_NS = 2  # the drive's time after the cycle and the SYNC's lock (out)
I_PREV_TARGET = 3  # the last csp target, counts (if I_WROTE_TARGET)
I_PREV_TARGET_NS = 4  # the drive's time at it (if I_WROTE_TARGET)
I_SYNC_DUE_NS = 5
I_LAST_SYNC_NS = 6  # (-1: none)
I_WROTE_TARGET = 7  # an RPDO wrote the csp target (its hook ran)
N_INTS = 8
F_VELOCITY_FF = 0  # the csp velocity feed-forward, m/s
F_RATE = 1  # the csp target's rate, m/s
F_FE_OUTSIDE_S = 2  # time the following error has been outside its window, s
N_FLOATS = 3

# --- the PDO layouts (``rx_map``, ``tx_map``: one row per mapped object) ----------------------
M_PDO = 0  # the PDO's place among the synchronous RPDOs / TPDOs
M_SLOT = 1  # the object's image slot
M_OFFSET = 2  # its first byte in the payload (RPDOs: in the payloads joined)
M_BYTES = 3
M_SIGNED = 4
M_KIND = 5  # RPDO: what writing the object does (K_*)
N_MAP = 6
K_PLAIN = 0  # nothing else: the value is stored
K_CONTROLWORD = 1  # the drive's controlword hook: a no-op for the same word in the same state
# (the caller checks that the word is the same)
K_TARGET = 2  # the csp target hook (DriveNode._on_target_position)

# --- the cycle the SYNC ends (``mode``) ---
CYCLE_NONE = 0  # none: the drive's cycle ended before the SYNC came (at its deadline)
CYCLE_KERNEL = 1  # a cycle of ``dt_ns``, the kernel called here
CYCLE_PLANT_DONE = 2  # a cycle of ``dt_ns`` whose plant has advanced (a coupled mechanism's member)

PLAIN = 0
EXCEPTIONAL = 1  # the plant advanced, nothing else done: the caller finishes the cycle

_NS_PER_S = 1_000_000_000
_CSP_MAX_GAP_PERIODS = 8
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1
_POSITION_MODE = float(K.MODE_POSITION)
#: the outputs made integers
_ROUNDED = (K.O_QM_COUNTS, K.O_QL_COUNTS, K.O_Q_DEMAND, K.O_V_EST, K.O_V_DEMAND, K.O_FORCE, K.O_CURRENT,
            K.O_FE)


def new_ints() -> np.ndarray:
    return np.zeros(N_INTS, dtype=np.int64)


def new_floats() -> np.ndarray:
    return np.zeros(N_FLOATS, dtype=np.float64)


@njit(cache=True)
def _saturated(value: float, lo: int, hi: int) -> int:
    """Python's ``min(max(round(value), lo), hi)``; a value outside the range is clamped before
    the conversion, where numba's (C's) float-to-int is undefined and Python's is exact."""
    if value > hi:
        return hi
    if value < lo:
        return lo
    return round(value)


@njit(cache=True)
def _decode(rx: bytes, row: np.ndarray) -> int:
    """One mapped object from the joined RPDO payloads, as ``struct`` unpacks it (little endian)."""
    offset, n = row[M_OFFSET], row[M_BYTES]
    value = 0
    for k in range(n - 1, -1, -1):
        value = (value << 8) | rx[offset + k]
    if row[M_SIGNED] != 0 and value >= 1 << (8 * n - 1):
        value -= 1 << (8 * n)
    return value


@njit(cache=True)
def csp_sync(img: np.ndarray, ints: np.ndarray, floats: np.ndarray, x: np.ndarray, rng: np.ndarray,
             pp: np.ndarray, pd: np.ndarray, cmd: np.ndarray, out: np.ndarray, trace: np.ndarray,
             rx_map: np.ndarray, tx: np.ndarray, tx_map: np.ndarray, cpm: float,
             n_per_mille: float, rated_a: float, load_cpm: float,
             i2t_budget: float,
             n_steps: int, rx: bytes, rx_present: int, now_ns: int, t_ns: int, dt_ns: int,
             step_ns: int, sw_base: int, fe_on: bool, position_offset: float, interp_s: float,
             dt: float, fe_disabled: float, prev_target: int, prev_target_ns: int,
             sync_due_ns: int, last_sync_ns: int, fe_flag_in: bool, velocity_ff: float,
             fe_outside_s: float, mode: int, limited_in: bool, late: bool,
             sync: bool) -> int:
    """A SYNC of the steady regime, or a cycle alone.

    The csp cycle of ``dt_ns`` the SYNC ends (``mode``, ``CYCLE_*``: none, a whole or part cycle
    with the kernel called here, or one whose plant has advanced already, a coupled mechanism's
    member whose command ``drives.cyclic.member_csp_cycle`` loaded, its outputs in ``out``);
    ``DriveNode._on_sync``'s lock to the SYNC (``late``: the SYNC keeps the drive's grid, as the
    caller judged it); the synchronous RPDOs applied (with the csp target's hook); the
    synchronous TPDOs packed into ``tx`` (8 bytes each). ``sync`` False: the cycle alone, ended at
    its deadline (no lock, no PDO).

    In: the image ``img`` and the arguments, first those fixed for the drive (bound once by the
    caller: its arrays, layouts and scales), then the node's state (``t_ns``: the drive's time at
    the cycle's start; -1 for a time that is None) and the RPDOs' payloads joined in ``rx`` (bit
    ``k`` of ``rx_present`` set if the k-th has one). Out: the image, ``ints``/``floats`` and ``tx``.
    """
    limited = 1 if limited_in else 0
    velocity = velocity_ff
    if mode == CYCLE_KERNEL:
        # --- the command (DriveNode._command's csp branch, no set-point loss due) ---
        target = img[S_TARGET]
        lo, hi = img[S_SWLIM_LO], img[S_SWLIM_HI]
        limited = 0
        if lo < hi:
            if not lo <= target <= hi:
                limited = 1
            target = min(max(target, lo), hi)
        target_m = (target - position_offset) / cpm
        if velocity != 0.0 and prev_target_ns >= 0 \
                and t_ns - prev_target_ns > _CSP_MAX_GAP_PERIODS * interp_s * _NS_PER_S:
            velocity = 0.0
        cmd[K.C_MODE] = _POSITION_MODE
        cmd[K.C_POSITION] = target_m
        cmd[K.C_VELOCITY] = velocity
        cmd[K.C_FORCE] = 0.0
        cmd[K.C_VEL_OFFSET] = img[S_VEL_OFFSET] / cpm
        cmd[K.C_FORCE_OFFSET] = img[S_TORQUE_OFFSET] * n_per_mille
        cmd[K.C_DECEL] = 0.0
        K.advance_cycle(n_steps, x, rng, pp, pd, cmd, out, trace)
    # (the command's side effects, kept whatever the cycle's end)
    ints[I_LIMITED] = limited
    floats[F_VELOCITY_FF] = velocity
    if mode == CYCLE_NONE:
        ints[I_FE_FLAG] = 1 if fe_flag_in else 0
        floats[F_FE_OUTSIDE_S] = fe_outside_s
    else:
        # --- the end of the cycle (_finish_csp_cycle) ---
        switches = int(out[K.O_SWITCHES])
        if switches & _LIMIT_SWITCHES or out[K.O_I2T] / i2t_budget >= 1.0:
            return EXCEPTIONAL
        for k in _ROUNDED:
            if not -9e18 < out[k] < 9e18:
                # NaN, on which Python's round raises, or beyond an int64, where the reference's
                # Python ints saturate: the reference does it
                return EXCEPTIONAL
        counts = int(out[K.O_QM_COUNTS])
        fe_flag = 1 if fe_flag_in else 0
        outside = fe_outside_s
        if fe_on:
            window = float(img[S_FE_WINDOW])
            if fe_disabled == fe_disabled and window == fe_disabled:
                outside, fe_flag = 0.0, 0
            else:
                if abs(out[K.O_FE] * cpm) > window:  # (0x60F4's error: FollowingErrorMonitor)
                    outside += dt
                else:
                    outside = 0.0
                fe_flag = 1 if outside > img[S_FE_TIMEOUT] * 1e-3 else 0
                if fe_flag != 0:
                    return EXCEPTIONAL  # the fault: the reference raises it
        floats[F_FE_OUTSIDE_S] = outside
        ints[I_FE_FLAG] = fe_flag
        # DriveNode._publish_values
        off = position_offset
        img[S_POS_INTERNAL] = min(max(counts, _I32_MIN), _I32_MAX)
        img[S_POS] = _saturated(counts + off, _I32_MIN, _I32_MAX)
        img[S_POS_DEMAND] = _saturated(out[K.O_Q_DEMAND] * cpm + off, _I32_MIN, _I32_MAX)
        img[S_VEL] = _saturated(out[K.O_V_EST] * cpm, _I32_MIN, _I32_MAX)
        img[S_VEL_DEMAND] = _saturated(out[K.O_V_DEMAND] * cpm, _I32_MIN, _I32_MAX)
        img[S_TORQUE] = _saturated(out[K.O_FORCE] / n_per_mille, _I16_MIN, _I16_MAX)
        img[S_CURRENT] = _saturated(1000.0 * out[K.O_CURRENT] / rated_a, _I16_MIN, _I16_MAX)
        img[S_FE] = _saturated(out[K.O_FE] * cpm, _I32_MIN, _I32_MAX)
        if load_cpm > 0.0:
            load_m = int(out[K.O_QL_COUNTS]) / load_cpm
            img[S_POS_ADDITIONAL] = _saturated(load_m * cpm + off, _I32_MIN, _I32_MAX)
        img[S_INPUTS] = switches
        # DriveNode._publish_status, csp, enabled
        word = sw_base | _SW_BIT12
        if out[K.O_RAMP_DONE] > 0.0:
            word |= _SW_TARGET_REACHED
        if out[K.O_LIMIT_ACTIVE] > 0.0 or limited != 0:
            word |= _SW_INTERNAL_LIMIT
        if fe_flag != 0:
            word |= _SW_BIT13
        img[S_STATUSWORD] = word
    if not sync:
        return PLAIN  # (a cycle that ended at its deadline: DriveNode.process; no SYNC state)
    # --- DriveNode._on_sync: the lock to the SYNC (no part cycle left: the caller checked) ---
    t_end = t_ns + dt_ns
    due, last = sync_due_ns, last_sync_ns
    if late:
        # a SYNC late by less than a plant step (the caller judged it as _on_sync does): the grid kept
        ints[I_SYNC_DUE_NS] = 2 * due - last
        ints[I_LAST_SYNC_NS] = due
    else:
        t_end = now_ns
        n_pos = int(pd[K.D_N_POS])
        tick = int(x[K.X_TICK])
        x[K.X_TICK] = float(tick - tick % n_pos)
        ints[I_SYNC_DUE_NS] = -1 if last < 0 else 2 * now_ns - last
        ints[I_LAST_SYNC_NS] = now_ns
    ints[I_T_NS] = t_end
    # --- the synchronous RPDOs (Rpdo.apply: every value stored, then the hooks) ---
    wrote_target = False
    for r in range(rx_map.shape[0]):
        row = rx_map[r]
        if (rx_present >> row[M_PDO]) & 1:
            img[row[M_SLOT]] = _decode(rx, row)
            if row[M_KIND] == K_TARGET:
                wrote_target = True
    if wrote_target:
        # DriveNode._on_target_position, csp
        new_target = img[S_TARGET]
        gain = img[S_VFF_GAIN] * 1e-3
        period = interp_s
        if prev_target_ns >= 0 and t_end - prev_target_ns > 1.5 * period * _NS_PER_S:
            period *= min(_CSP_MAX_GAP_PERIODS, round((t_end - prev_target_ns) / _NS_PER_S / interp_s))
        rate = (new_target - prev_target) / cpm / period
        ints[I_PREV_TARGET_NS] = t_end
        ints[I_PREV_TARGET] = new_target
        floats[F_RATE] = rate
        floats[F_VELOCITY_FF] = gain * rate
        ints[I_WROTE_TARGET] = 1
    else:
        ints[I_WROTE_TARGET] = 0  # (I_PREV_TARGET*, F_RATE: not written, the caller keeps its own)
    # --- the synchronous TPDOs (PdoMap.pack) ---
    for r in range(tx_map.shape[0]):
        row = tx_map[r]
        value = img[row[M_SLOT]]
        at = 8 * row[M_PDO] + row[M_OFFSET]
        for k in range(row[M_BYTES]):
            tx[at + k] = (value >> (8 * k)) & 0xFF
    return PLAIN


def _constants() -> tuple[int, int, int, int, int]:
    from drives.axis_sim import SWITCH_NEGATIVE_LIMIT, SWITCH_POSITIVE_LIMIT
    from drives.cia402 import state_machine as sm

    return (int(sm._SW_TARGET_REACHED), int(sm._SW_INTERNAL_LIMIT), int(sm._SW_BIT12),
            int(sm._SW_BIT13), int(SWITCH_NEGATIVE_LIMIT | SWITCH_POSITIVE_LIMIT))


_SW_TARGET_REACHED, _SW_INTERNAL_LIMIT, _SW_BIT12, _SW_BIT13, _LIMIT_SWITCHES = _constants()
