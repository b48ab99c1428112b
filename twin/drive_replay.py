"""Closed-loop replay of a fieldbus experiment: the drive's own cascade on the twin's plant.

A trace recorded on the bus (:mod:`twin.trace`) carries what the master sent (RPDO1: target
position, torque offset) and what the drive measured (TPDO1: position actual, torque actual),
one of each per SYNC cycle. The controller between them is the drive's: the position P, the
velocity PI with its filter and the current PI of ``[axes.X.loops]``, the csp velocity
feed-forward of ``[axes.X.feedforward]`` (0x2100), the motor of ``[axes.X.motor]``. Rather
than a second model of that cascade, the replay runs the emulated drive's compiled cycle
(:func:`drives.plant.kernel.advance_cycle`, the code the emulator runs) once per recorded
cycle, with the twin's candidate plant in the effect library's flat vector. So a model the
twin fits here is a plant the emulator runs as it is (:mod:`twin.export`).

Timing (CiA 301 7.2.5, synchronous RPDOs; :mod:`drives.node`): the RPDO the master sends after
SYNC ``k-1`` takes effect at SYNC ``k`` and drives the cycle from SYNC ``k`` to SYNC ``k+1``;
the TPDO sent at SYNC ``k+1`` reports the position and the current sampled there. Sample ``i``
of a :class:`DriveExperiment` is one such cycle: ``qg`` the target the cycle ran on, ``qm`` and
``vir`` (the force, N) what the drive reported at its end.

The drive's gains are the recorded drive's, fixed: designed from the ``--config`` file's plant
(as the emulated drive designs them) or given there explicitly; a candidate mass changes the
plant, never the controller.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numba import njit, prange

from drives import loops as _loops_module
from drives.axis_sim import LoopGains, ServoAxisConfig
from drives.plant import effects as _effects_module
from drives.plant import kernel as K
from drives.plant import sensors as _sensors_module
from drives.plant.kernel import stamp_cache_with_sources
from twin.datasets import Experiment

#: effects of the twin's vocabulary the drive's plant does not model: the drive has its own
#: loop delays, bus-voltage limit and encoder (``drives.plant.kernel``, modelling limits)
DRIVE_SIDE_EFFECTS = frozenset({"time_delay", "saturation", "quantisation", "lugre_friction"})


@dataclass(frozen=True)
class DriveLoop:
    """The recorded drive's cascade, as the kernel's drive vector, and what the replay needs."""

    pd: np.ndarray  # drives.plant.kernel.D_* vector, gains included
    steps_per_cycle: int  # plant steps per bus cycle
    counts_per_m: float  # the motor encoder
    #: what the motor adds to the moving mass (reflected rotor inertia, forcer), kg; the
    #: twin's mass is the whole moving mass, the machine file's plant mass is the load's
    motor_mass_kg: float
    gains: LoopGains

    @classmethod
    def from_axis(cls, axis: ServoAxisConfig, cycle_s: float) -> DriveLoop:
        pd = axis.drive_flat()
        # the replay is of the drive's loops and plant alone: no limit or home switch may
        # act, and the sensors' noise is the recording's, not the replay's
        pd[K.D_NEG_LIMIT], pd[K.D_POS_LIMIT] = -1e9, 1e9
        pd[K.D_HOME_LO], pd[K.D_HOME_HI] = 2e9, 3e9
        pd[K.D_POS_NOISE] = pd[K.D_CUR_NOISE] = 0.0
        h = float(pd[K.D_H])
        n = round(cycle_s / h)
        if n < 1 or abs(n * h - cycle_s) > 1e-9 * cycle_s:
            raise ValueError(f"cycle_s = {cycle_s} s is not a whole number of plant steps ({h} s)")
        return cls(pd, int(n), float(pd[K.D_CPM_MOTOR]), axis.motor.reflected_mass_kg, axis.gains())


@njit(cache=True)
def drive_replay_kernel(target_m: np.ndarray, vff_m_s: np.ndarray, force_offset_n: np.ndarray,
                        pp: np.ndarray, pd: np.ndarray, n_steps: int, q0: float,
                        f_hold: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (m, quantised by the encoder) and forces (N, K_f times the measured current)
    at the end of each cycle, the drive in cyclic position mode from rest at ``q0`` holding
    ``f_hold`` (N) in its velocity integrator: a csp segment starts with the axis held, and an
    integrator started at zero would first have to wind up to the holding force."""
    n = target_m.shape[0]
    q_out = np.empty(n)
    f_out = np.empty(n)
    x = np.zeros(K.N_STATE)
    x[K.X_QM] = q0
    x[K.X_QL] = q0
    cpm = pd[K.D_CPM_MOTOR]
    q_meas = np.floor(q0 * cpm + 0.5) / cpm
    x[K.X_QM_MEAS] = q_meas
    x[K.X_QMEAS_PREV] = q_meas
    x[K.X_Q_DEMAND] = target_m[0]
    x[K.X_Q_PREV_TARGET] = target_m[0]
    x[K.X_VALID_VEL] = 1.0
    x[K.X_PREV_MODE] = K.MODE_POSITION
    x[K.X_VEL_INT] = f_hold
    x[K.X_F_DEMAND] = f_hold + force_offset_n[0]
    i0 = (f_hold + force_offset_n[0]) / pd[K.D_KF]
    x[K.X_I] = i0
    x[K.X_I_DEMAND] = i0
    x[K.X_CUR_INT] = pd[K.D_R] * i0
    x[K.X_U_APPLIED] = pd[K.D_R] * i0
    x[K.X_U_PENDING] = pd[K.D_R] * i0
    rng = np.zeros(1, dtype=np.uint64)
    cmd = np.zeros(K.N_CMD)
    cmd[K.C_MODE] = K.MODE_POSITION
    out = np.zeros(K.N_OUT)
    no_trace = np.zeros((0, K.N_TRACE))
    for k in range(n):
        cmd[K.C_POSITION] = target_m[k]
        cmd[K.C_VELOCITY] = vff_m_s[k]
        cmd[K.C_FORCE_OFFSET] = force_offset_n[k]
        K.advance_cycle(n_steps, x, rng, pp, pd, cmd, out, no_trace)
        q_out[k] = out[K.O_QM_COUNTS] / cpm
        f_out[k] = out[K.O_FORCE]
    return q_out, f_out


@njit(cache=True, parallel=True)
def drive_replay_batch(target_m: np.ndarray, vff_m_s: np.ndarray, force_offset_n: np.ndarray,
                       ps: np.ndarray, pd: np.ndarray, n_steps: int, q0: float,
                       f_hold: float) -> np.ndarray:
    """Forces of :func:`drive_replay_kernel` under many plants (rows of ps), in parallel."""
    m = ps.shape[0]
    out = np.empty((m, target_m.shape[0]))
    for i in prange(m):
        _, f = drive_replay_kernel(target_m, vff_m_s, force_offset_n, ps[i], pd, n_steps, q0,
                                   f_hold)
        out[i] = f
    return out


@dataclass
class DriveExperiment(Experiment):
    """A fieldbus experiment: :class:`twin.datasets.Experiment` with the drive's cascade as the
    controller. ``qg`` target (m), ``qm`` position actual (m), ``vir`` torque actual as the
    force at the load (N, so ``gtau`` is 1), all in the plant's frame (see
    :attr:`frame_offset_m`); ``kp``/``kv`` are the position gain (1/s) and the velocity gain
    (N s/m), for the record only: the replay is the drive's (:func:`drive_replay_kernel`)."""

    force_offset_n: np.ndarray | None = None  # RPDO1 torque offset (0x60B2), N
    vff_m_s: np.ndarray | None = None  # the drive's csp velocity feed-forward, m/s
    loop: DriveLoop | None = None
    #: the trace's position (homed, 0x6064) minus the plant's (the drive's raw encoder), m;
    #: the model's position-dependent effects are in the plant's frame
    frame_offset_m: float = 0.0
    #: force quantum of the torque actual (1 per mille of the rated torque), N
    force_step_n: float = 0.0

    def slice(self, start: int, stop: int) -> DriveExperiment:
        assert self.force_offset_n is not None and self.vff_m_s is not None
        return replace(
            self, t=self.t[start:stop] - self.t[start], qg=self.qg[start:stop],
            qm=self.qm[start:stop], vir=self.vir[start:stop], known_v=None,
            force_offset_n=self.force_offset_n[start:stop], vff_m_s=self.vff_m_s[start:stop])

    @property
    def hold_force_n(self) -> float:
        """Force the velocity integrator holds at the start (the axis at rest), N."""
        assert self.force_offset_n is not None
        m = min(10, self.n)
        return float(np.median(self.vir[:m] - self.force_offset_n[:m]))

    def _args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        assert self.force_offset_n is not None and self.vff_m_s is not None
        return (np.ascontiguousarray(self.qg, dtype=np.float64),
                np.ascontiguousarray(self.vff_m_s, dtype=np.float64),
                np.ascontiguousarray(self.force_offset_n, dtype=np.float64))

    def replay(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions m, forces N) of the drive on the plant ``p`` (flat vector)."""
        assert self.loop is not None
        return drive_replay_kernel(*self._args(), np.ascontiguousarray(p, dtype=np.float64),
                                   self.loop.pd, self.loop.steps_per_cycle, float(self.qm[0]),
                                   self.hold_force_n)

    def replay_batch(self, ps: np.ndarray) -> np.ndarray:
        assert self.loop is not None
        return drive_replay_batch(*self._args(),
                                  np.ascontiguousarray(np.atleast_2d(ps), dtype=np.float64),
                                  self.loop.pd, self.loop.steps_per_cycle, float(self.qm[0]),
                                  self.hold_force_n)


# the drive's sources these kernels compile in (drives.plant.kernel.stamp_cache_with_sources)
stamp_cache_with_sources((drive_replay_kernel, drive_replay_batch),
                         (K, _effects_module, _sensors_module, _loops_module))
