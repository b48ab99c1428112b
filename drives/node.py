"""The CiA 402 servo drive node: the drive's "firmware main loop".

It wires one object dictionary, the CiA 301 services (:class:`CanopenDevice`),
the CiA 402 device state machine and modes, and the compiled cascade on its
plant (:class:`ServoAxisSim`). The node is a plain object fed frames and time
(``on_frame``, ``process``, ``next_deadline_ns``; the time in integer ns), so it runs under
:class:`fieldbus.host.NodeHost` on any clock and transport, and it never knows
which bus it is on.

Time. The drive runs its position-loop cycle (1 ms by default) on its own
grid, advancing the plant lazily up to whatever instant an event needs. A SYNC
(CiA 301, 7.2.5) first brings the plant up to the SYNC instant, then the
actual values are sampled into the OD and the synchronous TPDOs packed, and only
then do the set-points received by RPDO take effect: that is the order a real
drive synchronised to SYNC keeps. The first SYNC re-aligns the drive's cycle
grid to the SYNC (a PLL-locked drive does the same), so with a steady SYNC the
cycles are whole.

Units. SI inside; counts and per-mille only at the OD boundary, through the
factor group 0x608F/0x6091/0x6092, which the node derives from the plant's
encoder and screw so that the OD and the physics agree.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import can

from drives.axis_sim import Actuals, AxisCommand, LoopMode, ServoAxisConfig, ServoAxisSim
from drives.cia402.homing import Homing
from drives.cia402.objects import (
    AxisDefaults,
    add_cia402_objects,
    attach_state_machine_options,
    homing_from_od,
    interpolation_period_s,
    profile_position_from_od,
    profile_velocity_from_od,
)
from drives.cia402.profile import FollowingErrorMonitor, ProfilePosition, ProfileVelocity
from drives.cia402.state_machine import DeviceStateMachine, StopAction, StopRamp
from drives.cyclic import CyclicPath, csp_cycle, member_csp_cycle
from drives.plant.motor import LinearMotor, RotaryMotor
from fieldbus.can.confinement import ErrorState
from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.emcy import EmcyCode, ErrorRegister
from fieldbus.cia301.heartbeat import HeartbeatTimeout, consumer_entry
from fieldbus.cia301.image import ProcessImage
from fieldbus.cia301.nmt import NmtState, NmtStateChanged
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, Variable
from fieldbus.cia301.pdo import RpdoTimeout, configure_pdo
from fieldbus.cia301.sync import SyncLost, SyncReceived
from fieldbus.cia402.modes import ModesOfOperation, supported_modes_mask
from fieldbus.cia402.objects import ABORT_CONNECTION_OPTION_CODE
from fieldbus.cia402.pds import Command, PdsState, command_word
from fieldbus.cia402.scaling import ScalingFactors
from fieldbus.clock import NS_PER_S, s_to_ns

if TYPE_CHECKING:
    from fieldbus.ethercat.slave import CycleOffer

#: CiA 301 0x1000: device profile 402 in bits 0..15, "servo drive" (2) in bits 16..23.
DEVICE_TYPE_CIA402_SERVO = 0x00020192

#: Manufacturer-specific EMCY code for a lost SYNC (CiA 402 defines none; 0xFF00.. is ours).
EMCY_SYNC_LOST = 0xFF03

#: CiA 301 0x1029 error behaviour (7.5.2.32), sub 1 "communication error" (bus-off, heartbeat or
#: life guarding event): 0 pre-operational (only from operational), 1 no state change, 2 stopped.
ERROR_BEHAVIOUR = 0x1029
_COMM_ERROR_NMT = {0: NmtState.PRE_OPERATIONAL, 2: NmtState.STOPPED}
#: CiA 402-2 0x6007 abort connection option codes.
ABORT_NO_ACTION, ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 0, 1, 2, 3

#: Manufacturer object: gain of the csp velocity feed-forward the drive derives from the
#: target's difference, per mille (1000 = the full difference quotient; 0 = off).
CSP_VELOCITY_FEEDFORWARD = 0x2100
#: The longest gap between csp targets the drive bridges, in interpolation periods: a target after
#: a gap has its feed-forward spread over at most this many periods, and a feed-forward lasts at
#: most this long without a new target (a master that has stopped writing brings the demand to
#: rest at its last target, not on a velocity held for ever).
CSP_MAX_GAP_PERIODS = 8

#: A stop ramp is complete (transitions 12, 14) once the motor has stood still this many cycles.
STANDSTILL_CYCLES = 2

_HALT = 0x0100
_CSP, _CSV, _CST = (ModesOfOperation.CYCLIC_SYNC_POSITION, ModesOfOperation.CYCLIC_SYNC_VELOCITY,
                    ModesOfOperation.CYCLIC_SYNC_TORQUE)
_PP, _PV, _HM = ModesOfOperation.PROFILE_POSITION, ModesOfOperation.PROFILE_VELOCITY, ModesOfOperation.HOMING


@dataclass(frozen=True)
class DriveConfig:
    """One drive node.

    Attributes:
        axis: motor, plant effects, sensors and loop rates/gains (SI).
        start_position_m: where the carriage is at power-on, m.
        cycle_s: the drive's control cycle (its position-loop period), s.
        master_heartbeat: (master node ID, consumer time ms) put in 0x1016:01 at boot, or None.
            A timeout is a fault (EMCY 0x8130).
        sync_loss_periods: SYNC loss after this many 0x1006 periods without SYNC is a fault
            (manufacturer EMCY 0xFF03); None = not watched.
        homing_timeout_s: a homing run not attained within this time ends in homing error.
        device_name: 0x1008.
        axis_defaults: overrides of CiA 402 object defaults (profile speeds, windows, homing).
        setpoint_loss_cycles: in csp, enabled, a cycle without a new target (0x607A: its RPDO or
            its SYNC lost, the master cut off) extrapolates the target at its last rate, and
            this many cycles in a row are a fault (EMCY 0x8250, the fault reaction's quick-stop
            ramp), instead of holding the last target, which stops the axis dead from speed
            while its gantry partner ramps down on its quick-stop ramp and racks the beam.
            None: not watched (the last target is held).
        reset_node_s, reset_communication_s: how long an NMT reset node / reset communication
            keeps the drive initialising before its boot-up. A real drive restarts its firmware
            (a fraction of a second to seconds) or its CAN stack (milliseconds) first; a master
            that sends the reset and then starts waiting for the boot-up (the ``canopen``
            package's ``nmt.state = "RESET"`` then ``wait_for_bootup``) relies on that time.
            0 (the default): the boot-up at once, as the emulated machines' own master expects.
    """

    axis: ServoAxisConfig = field(default_factory=ServoAxisConfig)
    start_position_m: float = 0.0
    cycle_s: float = 0.001
    master_heartbeat: tuple[int, int] | None = None
    sync_loss_periods: float | None = None
    homing_timeout_s: float = 60.0
    device_name: str = "servonet CiA 402 drive"
    axis_defaults: dict[str, int] = field(default_factory=dict)
    reset_node_s: float = 0.0
    reset_communication_s: float = 0.0
    setpoint_loss_cycles: int | None = None


def factor_group(axis: ServoAxisConfig) -> dict[str, int]:
    """0x608F/0x6091/0x6092/0x6075/0x6076 from the plant, so counts in the OD are encoder counts."""
    motor = axis.motor
    if isinstance(motor, RotaryMotor):
        increments = round(axis.sensors.counts_per_motor_rev)
        feed_um = round(motor.lead_m * 1e6)
        gear = motor.gear_ratio
        gear_motor, gear_shaft = (round(gear * 1000), 1000) if gear != round(gear) else (round(gear), 1)
        rated_torque_mnm = round(motor.torque_constant_nm_a * motor.continuous_current_a * 1e3)
    elif isinstance(motor, LinearMotor):
        # One "revolution" = one metre of travel; torque means force here (CiA 402 for linear motors).
        increments = round(axis.sensors.linear_scale_counts_per_m)
        feed_um, gear_motor, gear_shaft = 1_000_000, 1, 1
        rated_force_n = motor.force_constant_n_a * motor.continuous_current_a
        # newton_per_mille uses torque*2pi/lead with lead = 1 m: store force/(2 pi) as "torque".
        rated_torque_mnm = round(rated_force_n / (2.0 * math.pi) * 1e3)
    else:  # pragma: no cover - the motor types are closed
        raise TypeError(f"unknown motor model {type(motor).__name__}")
    return {
        "encoder_increments": increments, "motor_revolutions": 1,
        "gear_motor_revolutions": gear_motor, "gear_shaft_revolutions": gear_shaft,
        "feed_um": feed_um, "feed_shaft_revolutions": 1,
        "rated_torque_mnm": max(1, rated_torque_mnm),
        "rated_current_ma": round(motor.continuous_current_a * 1e3),
        "max_current_per_mille": round(1000 * motor.max_current_a / motor.continuous_current_a),
    }


def build_drive_od(node_id: int, config: DriveConfig | None = None) -> ObjectDictionary:
    """The drive's object dictionary: CiA 301 communication, CiA 402 profile, default PDO mapping."""
    config = config or DriveConfig()
    od = ObjectDictionary(node_id)
    add_communication_profile(od, node_id, device_type=DEVICE_TYPE_CIA402_SERVO,
                              device_name=config.device_name, product_code=0x402)
    od.device_info.update({"VendorName": "servonet", "ProductName": config.device_name})
    defaults = {**factor_group(config.axis), **config.axis_defaults}
    defaults.setdefault("supported_modes", supported_modes_mask())
    add_cia402_objects(od, axis_defaults=AxisDefaults(**defaults))
    # CiA 402 default: one 8-byte frame each way per axis, SYNC-driven (every SYNC).
    configure_pdo(od, "rpdo", 1, [(0x6040, 0, 16), (0x607A, 0, 32), (0x60B2, 0, 16)], transmission_type=1)
    configure_pdo(od, "tpdo", 1, [(0x6041, 0, 16), (0x6064, 0, 32), (0x6077, 0, 16)], transmission_type=1)
    configure_pdo(od, "rpdo", 2, [(0x60FF, 0, 32), (0x60B1, 0, 32)], transmission_type=1, enabled=False)
    configure_pdo(od, "tpdo", 2, [(0x606C, 0, 32), (0x60F4, 0, 32)], transmission_type=1, enabled=False)
    od.add_array(ERROR_BEHAVIOUR, "Error behaviour", DataType.UNSIGNED8, 1, access=AccessType.RW)
    comm = od.find(ERROR_BEHAVIOUR, 1)
    comm.name = "Communication error"
    comm.default = comm.value = 0
    od.add_variable(CSP_VELOCITY_FEEDFORWARD, "CSP velocity feed-forward gain", DataType.UNSIGNED16,
                    access=AccessType.RW, default=1000, high_limit=2000, unit="per mille",
                    description="velocity feed-forward from the csp target's difference over 0x60C2")
    if config.master_heartbeat is not None:
        master_id, time_ms = config.master_heartbeat
        entry = od.find(0x1016, 1)
        entry.default = consumer_entry(master_id, time_ms)
        entry.value = entry.default
    return od


class DriveNode:
    """A CiA 402 servo drive on a CANopen network (the emulated embedded controller)."""

    #: The cyclic fast path (:mod:`drives.cyclic`) for a SYNC, an RPDO and a csp cycle in the
    #: steady regime. False: every frame and cycle through the full path (the reference the
    #: fast path is tested against, bit for bit).
    cyclic_fast_path = True
    #: The ESC this drive sits behind offers its cycle's process data here (set by
    #: ``fieldbus.ethercat.node_host.SlaveNodeHost``): the compiled SYNC applies and packs it.
    esc_offer: CycleOffer | None = None

    def __init__(self, node_id: int, config: DriveConfig | None = None, *,
                 sim: ServoAxisSim | None = None, machine: MachineLink | None = None) -> None:
        self.config = config = config or DriveConfig()
        self.node_id = node_id
        #: Mechanics shared with other drives (a gantry beam): advanced by the machine, once
        #: per interval for all its members, with each member's command of that interval.
        self.machine = machine
        self.od = build_drive_od(node_id, config)
        self.device = CanopenDevice(self.od, node_id, sync_loss_periods=config.sync_loss_periods,
                                     consume_emcy=False, reset_node_s=config.reset_node_s,
                                     reset_communication_s=config.reset_communication_s)
        self.scaling = ScalingFactors.from_od(self.od)
        self.sim = sim if sim is not None else ServoAxisSim(config.axis, position_m=config.start_position_m)
        self.cpm = self.scaling.counts_per_m
        self.sm = DeviceStateMachine()
        attach_state_machine_options(self.od, self.sm)
        self.cycle_ns = s_to_ns(config.cycle_s)
        self.step_ns = s_to_ns(self.sim.plant_step_s)
        if self.cycle_ns % self.step_ns:
            raise ValueError(f"node {node_id}: cycle_s {config.cycle_s} is not a whole number of "
                             f"plant steps ({self.sim.plant_step_s} s)")
        #: How long past its end a cycle that ends where a SYNC is expected waits for it
        #: (next_deadline_ns): less than a plant step, and at most half a cycle.
        self.sync_wait_ns = min(self.step_ns, self.cycle_ns // 2)
        self.t_ns = 0
        #: The instant of the frame or deadline being handled (or the last one handled): an
        #: EMCY the drive raises on the way (a fault found in a cycle, a fault reset by the
        #: controlword) is sent at it.
        self._event_ns = 0
        self._booted = False
        # A SYNC-locked drive's next cycle ends where the next SYNC is expected (the last SYNC
        # plus the last SYNC interval); see next_deadline_ns.
        self._last_sync_ns: int | None = None
        self._sync_due_ns = -1
        self._outbox: list[can.Message] = []
        self._actuals: Actuals | None = None
        #: The kernel's outputs of the last cycle and its length, not yet made an Actuals record
        #: (the fast csp cycle publishes from the outputs; the record is built when asked for).
        self._lazy_actuals: tuple[list[float], float] | None = None
        self._cyclic: CyclicPath | None = None
        self.mode = 0
        #: Raw encoder counts + this = 0x6064 (set by homing; CiA 402 home offset convention).
        self.position_offset_counts = 0.0
        self.homed = False
        self._pp: ProfilePosition | None = None
        self._pv: ProfileVelocity | None = None
        self._homing: Homing | None = None
        self._fe = FollowingErrorMonitor(1.0, 1.0)
        self._hold_position_m: float | None = None
        self._prev_cw = 0
        #: The last csp target was clamped by the software limits 0x607D (statusword bit 11).
        self._limited = False
        self._csp_prev_target = 0
        self._csp_prev_target_ns: int | None = None
        self._csp_velocity_ff_m_s = 0.0
        #: the target's rate (its difference quotient, without the 0x2100 gain): extrapolation
        self._csp_rate_m_s = 0.0
        #: standstill detection at the end of a stop ramp (_at_standstill)
        self._standstill_counts: int | None = None
        self._standstill_cycles = 0
        self._cache_objects()
        #: The objects the cycle reads and writes, in one array (the slots of drives.cyclic_kernel)
        # (bound by the compiled SYNC when it is built: a drive that never runs it, a gantry's
        # member, keeps plain objects, which Python reads a little faster)
        self.image = ProcessImage()
        self.image.reserve([(v.index, v.subindex) for v in self._cycle_objects()])
        self._interp_period_s = interpolation_period_s(self.od)
        self._install_hooks()
        # Fixed for the node's life (the factor group is read once, above): cached for the cycle.
        self._n_per_mille = self.scaling.newton_per_mille
        self._rated_current_a = config.axis.motor.continuous_current_a
        self._state_after_cw: PdsState | None = None
        # The host asks the acceptance filter for every frame on the bus: hand it the device's own.
        self.accepts = self.device.accepts  # type: ignore[method-assign]
        self._publish_status()

    # --- OD wiring ---------------------------------------------------------------------------
    def _cache_objects(self) -> None:
        f = self.od.find
        self._v_controlword = f(0x6040)
        self._v_statusword = f(0x6041)
        self._v_error_code = f(0x603F)
        self._v_mode = f(0x6060)
        self._v_mode_display = f(0x6061)
        self._v_pos = f(0x6064)
        self._v_pos_internal = f(0x6063)
        self._v_pos_demand = f(0x6062)
        self._v_vel = f(0x606C)
        self._v_vel_demand = f(0x606B)
        self._v_torque = f(0x6077)
        self._v_current = f(0x6078)
        self._v_fe = f(0x60F4)
        self._v_pos_additional = f(0x60E4, 1)
        self._v_inputs = f(0x60FD)
        self._v_target_pos = f(0x607A)
        self._v_target_vel = f(0x60FF)
        self._v_target_torque = f(0x6071)
        self._v_vel_offset = f(0x60B1)
        self._v_torque_offset = f(0x60B2)
        self._v_swlim_min = f(0x607D, 1)
        self._v_swlim_max = f(0x607D, 2)
        self._v_fe_window = f(0x6065)
        self._v_fe_timeout = f(0x6066)
        self._v_vff_gain = f(CSP_VELOCITY_FEEDFORWARD)

    def _cycle_objects(self) -> list[Variable]:
        """The objects of the image slots ``drives.cyclic_kernel.S_*``, in slot order."""
        return [self._v_controlword, self._v_statusword, self._v_target_pos, self._v_swlim_min,
                self._v_swlim_max, self._v_vel_offset, self._v_torque_offset, self._v_fe_window,
                self._v_fe_timeout, self._v_vff_gain, self._v_pos_internal, self._v_pos,
                self._v_pos_demand, self._v_vel, self._v_vel_demand, self._v_torque, self._v_current,
                self._v_fe, self._v_pos_additional, self._v_inputs]

    def _install_hooks(self) -> None:
        self._v_controlword.change_hooks.append(self._on_controlword)
        self._v_mode.change_hooks.append(self._on_mode)
        self._v_target_pos.change_hooks.append(self._on_target_position)
        self._v_target_vel.change_hooks.append(self._on_target_velocity)
        self.device.add_sync_hook(self._on_sync)
        self.device.add_reset_hook(self._on_reset)

    # --- the Processable interface ------------------------------------------------------------
    def boot(self, now_ns: int) -> list[can.Message]:
        self.t_ns = self._event_ns = now_ns
        self._booted = True
        out = self.device.boot(now_ns)
        return out + self._take_outbox()

    @property
    def actuals(self) -> Actuals | None:
        """The last cycle's actual values (None before the first cycle)."""
        lazy = self._lazy_actuals
        if lazy is not None:
            self._actuals = self.sim._actuals(lazy[1], lazy[0])
            self._lazy_actuals = None
        return self._actuals

    @actuals.setter
    def actuals(self, act: Actuals | None) -> None:
        self._actuals = act
        self._lazy_actuals = None

    def set_lazy_actuals(self, outputs: list[float], cycle_s: float) -> None:
        """The last cycle's actuals are these kernel outputs (``ServoAxisSim._actuals``)."""
        self._lazy_actuals = (outputs, cycle_s)

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if self.cyclic_fast_path:
            path = self._cyclic
            if path is None or not path.current():
                path = self._cyclic = CyclicPath(self)
            cob = msg.arbitration_id
            if cob == path.sync_id:
                fast = path.on_sync(msg, now_ns)
                if fast is not None:
                    return fast
            elif cob in path.rpdos:
                fast = path.on_rpdo(msg, now_ns)
                if fast is not None:
                    return fast
        # No plant step here: like firmware, the drive acts on new commands at its next cycle
        # (or at the SYNC, for synchronous RPDOs), and what it reports is the last cycle's.
        # A cycle that ended at or before this frame runs first, as if its deadline had come
        # first (it is due a moment after an expected SYNC, so the SYNC usually brings it:
        # see next_deadline_ns); what it sends goes out before the frame's replies.
        self._event_ns = now_ns
        if self._booted and now_ns - self.t_ns >= self.cycle_ns:
            self.advance_to(now_ns)
            out = self._take_outbox()
            out += self.device.on_frame(msg, now_ns)
        else:
            out = self.device.on_frame(msg, now_ns)
        device = self.device
        app_events = device.app_events
        if app_events:
            if len(app_events) == 1 and type(app_events[0]) is SyncReceived:
                device.app_events = []  # _react would drain it and pass it by (every SYNC)
            else:
                self._react()
        if self._outbox:
            out += self._take_outbox()
        return out

    def process(self, now_ns: int) -> list[can.Message]:
        self._event_ns = now_ns
        self.advance_to(now_ns)
        out = self.device.process(now_ns)
        if self.device.app_events:
            self._react()
        if self._outbox:
            out += self._take_outbox()
        return out

    def accepts(self, cob_id: int) -> bool:
        return self.device.accepts(cob_id)

    def on_controller_state(self, state: ErrorState, now_ns: int) -> list[can.Message]:
        """The CAN controller's error state changed (its interrupt, ISO 11898-1 12.1.4). Bus-off
        is a communication error (CiA 301 7.5.2.32): the reaction of 0x6007 and 0x1029:1. The
        EMCY it raises waits in the controller's queue until the bus-off recovery."""
        if state is not ErrorState.BUS_OFF or not self._booted:
            return []
        self._event_ns = now_ns
        self.advance_to(now_ns)
        self._communication_error(EmcyCode.RECOVERED_FROM_BUS_OFF, "bus-off")
        out = self._take_outbox()
        if self.device.app_events:
            self._react()
            out += self._take_outbox()
        return out

    def next_deadline_ns(self) -> int | None:
        """The end of the current cycle, or the device's next deadline if earlier. A cycle
        that ends where the next SYNC is expected (within :attr:`sync_wait_ns` of it) is due
        that long after its end: a SYNC up to then runs the cycle itself (``_on_sync``), and
        the host makes no separate call for it. SYNCs that jitter (the daemon's master on wall
        time wakes microseconds late, a SYNC waits behind a frame on the wire) otherwise came
        about every other cycle just after the cycle's end: its own deadline ran it and the
        SYNC only locked, two wake-ups where one does (``tests/drives/test_sync_wait.py``).
        Either way the same whole cycle runs and the grid locks to the same SYNC. On a SYNC
        that does not come, the cycle runs that much later, and the drive runs free on its
        grid from there as before (a missing SYNC costs no step of the plant, and SYNC loss
        supervision is the device's own deadline).
        """
        if not self._booted:
            return None
        own = self.t_ns + self.cycle_ns
        due = self._sync_due_ns
        wait = self.sync_wait_ns
        if due >= 0 and -wait < due - own < wait:
            own += wait
        dev = self.device.next_deadline_ns()
        return own if dev is None or own <= dev else dev

    def _take_outbox(self) -> list[can.Message]:
        if not self._outbox:
            return []
        out, self._outbox = self._outbox, []
        return out

    # --- time ----------------------------------------------------------------------------------
    def advance_to(self, now_ns: int, *, partial: bool = False) -> None:
        """Run whole drive cycles up to ``now_ns``; with ``partial``, also the part-cycle left."""
        if not self._booted:
            return
        cycle_ns = self.cycle_ns
        while now_ns - self.t_ns >= cycle_ns:
            self._cycle(cycle_ns)
        if partial and now_ns - self.t_ns >= self.step_ns:
            self._cycle((now_ns - self.t_ns) // self.step_ns * self.step_ns)

    def _on_sync(self, counter: int | None, now_ns: int) -> None:
        due, last = self._sync_due_ns, self._last_sync_ns
        if last is not None and self.t_ns == due and 0 <= now_ns - due < self.step_ns:
            # A SYNC late by less than a plant step (a frame was on the wire when it was due):
            # the cycle already ran to the expected instant, and the drive's synchronisation (a
            # PLL, not a re-trigger) keeps its grid. Re-locking to this SYNC would drop the
            # part-step between, plant time the mechanics never lose (one step of motion
            # missing at every such SYNC: a following-error spike of v x step).
            self._sync_due_ns = 2 * due - last
            self._last_sync_ns = due
            return
        if now_ns - self.t_ns >= self.step_ns:  # (on_frame ran the cycle, if it was due)
            self.advance_to(now_ns, partial=True)
        # Lock the cycle grid to the SYNC (what is left below one plant step is dropped), and
        # the loops with it: the position loop runs at the start of every SYNC-locked cycle.
        self.t_ns = now_ns
        self.sim.lock_loops_to_now()
        last = self._last_sync_ns
        self._sync_due_ns = -1 if last is None else 2 * now_ns - last  # SYNCs keep their interval
        self._last_sync_ns = now_ns

    # --- the control cycle ---------------------------------------------------------------------
    def _cycle(self, dt_ns: int) -> None:
        sm = self.sm
        stop = sm.stop_action
        if stop is None and self.mode == _CSP and self.cyclic_fast_path and sm.state is PdsState.OPERATION_ENABLED \
                and (csp_cycle(self, dt_ns) if self.machine is None else member_csp_cycle(self, dt_ns)):
            return
        dt = dt_ns / NS_PER_S
        if self.machine is not None:
            command, act = self.machine.advance_member(self, self.t_ns, dt_ns)
        else:
            command = self._command(dt, stop)
            act = self.sim.advance(dt, command)
        self.actuals = act
        self.t_ns += dt_ns
        if stop is not None and sm.stop_action is stop:
            if stop.ramp is StopRamp.NONE or command.mode is LoopMode.DISABLED \
                    or (act.stopped and self._at_standstill(act, dt_ns)):
                self._stop_complete()
        else:
            self._standstill_cycles = 0
            self._standstill_counts = None
        self._check_faults(dt, act)
        self._publish(act)

    def _at_standstill(self, act: Actuals, dt_ns: int) -> bool:
        """The motor at rest after a stop ramp: the ramp's demand reaching zero is not enough
        (the axis lags it; a quick stop with 0x605A = 2 disables the drive next, and a motor
        still turning would coast on, a gantry carriage pushed on by its beam). At rest: at
        most one encoder count per cycle (the quantisation), :data:`STANDSTILL_CYCLES` cycles
        in a row, held by the position loop at the ramp's end meanwhile."""
        prev, self._standstill_counts = self._standstill_counts, act.position_counts
        if prev is None or dt_ns <= 0:
            return False
        still = abs(act.position_counts - prev) * self.cycle_ns <= dt_ns
        self._standstill_cycles = self._standstill_cycles + 1 if still else 0
        return self._standstill_cycles >= STANDSTILL_CYCLES

    def machine_command(self, dt_ns: int) -> AxisCommand:
        """This cycle's command, for a machine that advances all its members together."""
        return self._command(dt_ns / NS_PER_S, self.sm.stop_action)

    def _command(self, dt: float, stop: StopAction | None) -> AxisCommand:
        sm = self.sm
        if stop is not None and stop.ramp is not StopRamp.NONE and sm.drive_function_enabled:
            if self._pp is not None:
                self._pp.stop(self._stop_deceleration(stop.ramp))
            return AxisCommand.ramp_to_stop(self._stop_deceleration(stop.ramp))
        if sm.state is not PdsState.OPERATION_ENABLED:
            self._hold_position_m = None
            return AxisCommand.disabled()
        mode = self.mode
        if mode == _CSP:
            target_counts = int(self._v_target_pos.value)
            last_ns = self._csp_prev_target_ns
            loss = self.config.setpoint_loss_cycles
            if loss is not None and last_ns is not None and sm.state is PdsState.OPERATION_ENABLED:
                missing = (self.t_ns - last_ns) // self.cycle_ns  # whole cycles without a target
                if missing >= loss:
                    self.fault(EmcyCode.RPDO_TIMEOUT, ErrorRegister.COMMUNICATION)
                    return self._command(dt, sm.stop_action)
                if missing > 0:
                    target_counts += round(self._csp_rate_m_s * missing * self.cycle_ns / NS_PER_S * self.cpm)
            target_m = (self._clamped_target(target_counts) - self.position_offset_counts) / self.cpm
            if self._csp_velocity_ff_m_s and last_ns is not None and self.t_ns - last_ns \
                    > CSP_MAX_GAP_PERIODS * self._interp_period_s * NS_PER_S:
                self._csp_velocity_ff_m_s = 0.0  # no target for longer than a gap: the master stopped
            return AxisCommand(LoopMode.POSITION, target_m, self._csp_velocity_ff_m_s, 0.0,
                               self._v_vel_offset.value / self.cpm,
                               self._v_torque_offset.value * self._n_per_mille)
        if mode == _CSV:
            return AxisCommand(LoopMode.VELOCITY, 0.0, self._v_target_vel.value / self.cpm, 0.0,
                               self._v_vel_offset.value / self.cpm,
                               self._v_torque_offset.value * self._n_per_mille)
        if mode == _CST:
            return AxisCommand(LoopMode.TORQUE, 0.0, 0.0,
                               self.scaling.per_mille_to_force(self._v_target_torque.value), 0.0,
                               self._v_torque_offset.value * self._n_per_mille)
        # (after the cyclic modes, which do not need it: they run every cycle)
        act = self.actuals
        raw_counts = act.position_counts if act is not None else self.sim.truth().motor_position_m * self.cpm
        if mode == _PP and self._pp is not None:
            demand = self._pp.step(dt, raw_counts / self.cpm)
            return AxisCommand(LoopMode.POSITION, demand.position, demand.velocity,
                               self.config.axis.moving_mass_kg * demand.acceleration)
        if mode == _PV and self._pv is not None:
            demand = self._pv.step(dt, act.velocity_m_s if act is not None else 0.0)
            return AxisCommand(LoopMode.VELOCITY, 0.0, demand.velocity,
                               self.config.axis.moving_mass_kg * demand.acceleration)
        if mode == _HM and self._homing is not None and (self._homing.running or self._homing.velocity != 0.0):
            # while searching, and after it while the homing ramp brings the speed to zero
            index_at = act.index_counts if act is not None else None
            edge_at = (act.home_edge_position_m * self.cpm
                       if act is not None and act.home_edge_position_m is not None else None)
            v_counts = self._homing.step(
                dt, raw_counts, bool(act and act.negative_limit), bool(act and act.positive_limit),
                bool(act and act.home_switch), index_at, edge_at)
            if self._homing.attained and not self.homed:
                self._homing_attained()
            self._hold_position_m = None
            return AxisCommand.velocity(v_counts / self.cpm)
        # no mode, or a finished homing run: hold where we are
        if self._hold_position_m is None:
            self._hold_position_m = raw_counts / self.cpm
        return AxisCommand.position(self._hold_position_m)

    def _clamped_target(self, target_counts: int) -> int:
        """0x607D software position limits bound the target (CiA 402-2, 12.x; 0/0 = off)."""
        lo, hi = int(self._v_swlim_min.value), int(self._v_swlim_max.value)
        if lo < hi:
            self._limited = not lo <= target_counts <= hi
            return min(max(target_counts, lo), hi)
        self._limited = False
        return target_counts

    def _stop_deceleration(self, ramp: StopRamp) -> float:
        od = self.od
        if ramp is StopRamp.SLOW_DOWN:
            return float(od.get(0x6084)) / self.cpm
        if ramp is StopRamp.QUICK_STOP:
            return float(od.get(0x6085)) / self.cpm
        # current / voltage limit: the hardest stop the motor can make
        axis = self.config.axis
        return axis.motor.max_current_a * axis.force_constant_n_a / axis.moving_mass_kg

    def _stop_complete(self) -> None:
        if self.sm.state is PdsState.FAULT_REACTION_ACTIVE:
            self.sm.fault_reaction_done()
        else:
            self.sm.stop_done()
        self._publish_status()

    # --- faults --------------------------------------------------------------------------------
    def fault(self, code: int, register: int = ErrorRegister.GENERIC) -> None:
        """A fault the drive detected: EMCY, then the fault reaction (CiA 402-2, 6.3 transition 13)."""
        if self.sm.state in (PdsState.FAULT_REACTION_ACTIVE, PdsState.FAULT):
            return
        self._outbox += self.device.raise_error(code, register, now_ns=self._event_ns)
        self.sm.fault(code)
        self._v_error_code.value = code
        if self._homing is not None and self._homing.running:
            self._homing.halt()
        self._publish_status()

    def _check_faults(self, dt: float, act: Actuals) -> None:
        sm = self.sm
        if sm.state is not PdsState.OPERATION_ENABLED:
            self._fe = FollowingErrorMonitor(self._fe.window, self._fe.timeout_s)
            return
        if act.negative_limit or act.positive_limit:  # (the test below is false without one)
            homing = self.mode == _HM and self._homing is not None and self._homing.running
            if not homing:
                moving_neg = act.velocity_demand_m_s < 0.0 or act.velocity_m_s < -1e-6
                moving_pos = act.velocity_demand_m_s > 0.0 or act.velocity_m_s > 1e-6
                if (act.negative_limit and moving_neg) or (act.positive_limit and moving_pos):
                    self.fault(EmcyCode.LIMIT_SWITCH_ACTIVE, ErrorRegister.MANUFACTURER)
                    return
        if act.i2t_ratio >= 1.0:
            self.fault(EmcyCode.CONTINUOUS_OVER_CURRENT, ErrorRegister.CURRENT)
            return
        if self.mode in (_CSP, _PP):
            window = float(self._v_fe_window.get())
            if window != 0xFFFFFFFF:
                fe = self._fe
                fe.window, fe.timeout_s = window, float(self._v_fe_timeout.get()) * 1e-3
                if fe.step(dt, act.following_error_m * self.cpm):
                    self.fault(EmcyCode.FOLLOWING_ERROR, ErrorRegister.DEVICE_PROFILE)

    def _react(self) -> None:
        for ev in self.device.drain_app_events():
            if type(ev) is SyncReceived:
                continue  # every SYNC brings one; the drive acted on it in _on_sync
            if isinstance(ev, HeartbeatTimeout):
                self._communication_error(EmcyCode.HEARTBEAT_ERROR, "heartbeat")
            elif isinstance(ev, RpdoTimeout):
                self.fault(EmcyCode.RPDO_TIMEOUT, ErrorRegister.COMMUNICATION)
            elif isinstance(ev, SyncLost):
                self.fault(EMCY_SYNC_LOST, ErrorRegister.COMMUNICATION)
            elif isinstance(ev, NmtStateChanged) and ev.old is NmtState.OPERATIONAL:
                # CiA 402: leaving operational while the drive is enabled is a communication fault
                # (the master can no longer command it): the abort connection reaction 0x6007.
                if self.sm.state is PdsState.OPERATION_ENABLED:
                    self._abort_connection(EmcyCode.HEARTBEAT_ERROR)

    def _communication_error(self, code: int, what: str) -> None:
        """Bus-off or a heartbeat consumer timeout: the drive's reaction by 0x6007 (CiA 402-2,
        abort connection option code), then the NMT state change of 0x1029:1 (CiA 301 7.5.2.32;
        default 0: an operational device goes pre-operational, so no PDO moves it any more)."""
        self._abort_connection(code)
        behaviour = int(self.od.get(ERROR_BEHAVIOUR, 1))
        nmt = self.device.nmt
        target = _COMM_ERROR_NMT.get(behaviour)
        if target is NmtState.PRE_OPERATIONAL and nmt.state is NmtState.OPERATIONAL:
            nmt.enter(target)
        elif target is NmtState.STOPPED and nmt.state is not NmtState.INITIALISING:
            nmt.enter(target)

    def _abort_connection(self, code: int) -> None:
        option = int(self.od.get(ABORT_CONNECTION_OPTION_CODE))
        sm = self.sm
        if option == ABORT_NO_ACTION:
            return
        if option == ABORT_DISABLE_VOLTAGE:
            if sm.state not in (PdsState.FAULT, PdsState.FAULT_REACTION_ACTIVE):
                sm.apply(_CW_DISABLE_VOLTAGE)  # transition 9/12: the power stage off, the motor coasts
                self._publish_status()
        elif option == ABORT_QUICK_STOP:
            if sm.state is PdsState.OPERATION_ENABLED:
                sm.apply(_CW_QUICK_STOP)  # transition 11: the quick-stop ramp of 0x605A
                self._publish_status()
        else:  # 1, or a manufacturer-specific (negative) code: the fault signal, transition 13
            self.fault(code, ErrorRegister.COMMUNICATION)

    # --- OD hooks ----------------------------------------------------------------------------
    def _on_controlword(self, var: Variable) -> None:
        cw = int(var.value)
        # A cyclic master writes the same controlword every cycle (RPDO). In a cyclic-sync mode,
        # the same word in the same state as right after the last one changes nothing: the
        # state machine takes no transition (only bit 7's rising edge is an edge), and the
        # statusword was published since.
        if cw == self._prev_cw and self.sm.state is self._state_after_cw and self.mode in _CYCLIC_MODES:
            return
        before = self.sm.state
        after = self.sm.apply(cw)
        if before is PdsState.FAULT and after is not PdsState.FAULT:
            self._outbox += self.device.emcy.reset(self._event_ns)
            self._v_error_code.value = 0
        if after is PdsState.OPERATION_ENABLED and before is not PdsState.OPERATION_ENABLED:
            self._enter_mode(self.mode)
        if self.mode == _PP and self._pp is not None:
            self._pp.update(cw, (int(self._v_target_pos.value) - self.position_offset_counts) / self.cpm)
        elif self.mode == _PV and self._pv is not None:
            self._pv.update(cw, int(self._v_target_vel.value) / self.cpm)
        elif self.mode == _HM:
            self._homing_controlword(cw)
        self._prev_cw = cw
        self._state_after_cw = self.sm.state
        self._publish_status()

    def _on_mode(self, var: Variable) -> None:
        mode = int(var.value)
        if mode == self.mode:
            return
        self.mode = mode
        self._v_mode_display.value = mode
        self._enter_mode(mode)
        self._publish_status()

    def _on_target_position(self, var: Variable) -> None:
        if self.mode == _CSP:
            # Velocity feed-forward from the target's difference over the interpolation period
            # 0x60C2, as drives do when 0x60B1 is not mapped: the demand moves that fast while
            # the position loop interpolates to the new target (CiA 402-2, 14.x csp).
            # A target written after cycles that brought none (a master that missed its cycles,
            # or a host that stalled the emulator) moved over all of them: the difference is
            # divided by the whole interval since the last write (at most 8 periods), not one,
            # which would command a velocity spike the trajectory never had. Judged by writes,
            # not by changes: a target held through a dwell is written every cycle.
            target = int(var.value)
            gain = self._v_vff_gain.value * 1e-3
            period = self._interp_period_s
            last = self._csp_prev_target_ns
            if last is not None and self.t_ns - last > 1.5 * period * NS_PER_S:
                period *= min(CSP_MAX_GAP_PERIODS, round((self.t_ns - last) / NS_PER_S / self._interp_period_s))
            self._csp_prev_target_ns = self.t_ns
            self._csp_rate_m_s = (target - self._csp_prev_target) / self.cpm / period
            self._csp_velocity_ff_m_s = gain * self._csp_rate_m_s
            self._csp_prev_target = target
        if self.mode == _PP and self._pp is not None:
            self._pp.update(int(self._v_controlword.value),
                            (int(var.value) - self.position_offset_counts) / self.cpm)

    def _on_target_velocity(self, var: Variable) -> None:
        if self.mode == _PV and self._pv is not None:
            self._pv.update(int(self._v_controlword.value), int(var.value) / self.cpm)

    def _position_now_m(self) -> float:
        return self.actuals.position_m if self.actuals is not None else self.sim.truth().motor_position_m

    def _enter_mode(self, mode: int) -> None:
        position = self._position_now_m()
        self._hold_position_m = None
        self._pp = self._pv = None
        if mode == _PP:
            self._pp = profile_position_from_od(self.od, self.scaling, position)
        elif mode == _PV:
            self._pv = profile_velocity_from_od(self.od, self.scaling, position)
        elif mode == _CSP:
            # Take over without a jump: the target starts where the axis is.
            self._v_target_pos.value = round(position * self.cpm + self.position_offset_counts)
        self._csp_prev_target = int(self._v_target_pos.value)
        self._csp_prev_target_ns = None
        self._csp_velocity_ff_m_s = 0.0
        self._csp_rate_m_s = 0.0

    def _homing_controlword(self, cw: int) -> None:
        start_edge = bool(cw & 0x10) and not self._prev_cw & 0x10
        if start_edge and self.sm.state is PdsState.OPERATION_ENABLED:
            self._homing = homing_from_od(self.od, timeout_s=self.config.homing_timeout_s)
            self.homed = False
            raw = self.actuals.position_counts if self.actuals is not None else round(self._position_now_m() * self.cpm)
            self._homing.start(raw)
            if self._homing.attained:  # methods 35/37
                self._homing_attained()
        elif self._homing is not None and cw & _HALT:
            self._homing.halt()

    def _homing_attained(self) -> None:
        assert self._homing is not None
        self.position_offset_counts = self._homing.position_offset_counts
        self.homed = True
        self._hold_position_m = None

    def _on_reset(self, kind: object) -> None:
        # NMT reset node restores the profile area: the drive leaves its modes and homing.
        self.mode = int(self._v_mode.value)
        self._pp = self._pv = self._homing = None

    # --- outputs -----------------------------------------------------------------------------
    def _publish(self, act: Actuals) -> None:
        self._publish_values(act.position_counts, act.position_demand_m, act.velocity_m_s,
                             act.velocity_demand_m_s, act.force_n, act.current_a,
                             act.following_error_m, act.load_position_m, act.digital_inputs)
        self._publish_status()

    def _publish_values(self, position_counts: int, position_demand_m: float, velocity_m_s: float,
                        velocity_demand_m_s: float, force_n: float, current_a: float,
                        following_error_m: float, load_position_m: float | None,
                        digital_inputs: int) -> None:
        """The cycle's actual values into the OD (0x6063, 0x6064, 0x6062, 0x606C, 0x606B,
        0x6077, 0x6078, 0x60F4, 0x60E4:01, 0x60FD), from an Actuals record or, on the fast
        path, straight from the kernel's outputs (drives.cyclic)."""
        # Saturation to INTEGER32/INTEGER16 written out, not called: nine values per cycle
        # (ten with a load encoder).
        cpm, off = self.cpm, self.position_offset_counts
        lo32, hi32, lo16, hi16 = _I32_MIN, _I32_MAX, _I16_MIN, _I16_MAX
        v = int(position_counts)
        self._v_pos_internal.value = lo32 if v < lo32 else hi32 if v > hi32 else v
        v = round(position_counts + off)
        self._v_pos.value = lo32 if v < lo32 else hi32 if v > hi32 else v
        v = round(position_demand_m * cpm + off)
        self._v_pos_demand.value = lo32 if v < lo32 else hi32 if v > hi32 else v
        v = round(velocity_m_s * cpm)
        self._v_vel.value = lo32 if v < lo32 else hi32 if v > hi32 else v
        v = round(velocity_demand_m_s * cpm)
        self._v_vel_demand.value = lo32 if v < lo32 else hi32 if v > hi32 else v
        v = round(force_n / self._n_per_mille)
        self._v_torque.value = lo16 if v < lo16 else hi16 if v > hi16 else v
        v = round(1000.0 * current_a / self._rated_current_a)
        self._v_current.value = lo16 if v < lo16 else hi16 if v > hi16 else v
        v = round(following_error_m * cpm)
        self._v_fe.value = lo32 if v < lo32 else hi32 if v > hi32 else v
        if load_position_m is not None:
            # the load encoder in the position unit of 0x6064, in the same (homed) frame
            v = round(load_position_m * cpm + off)
            self._v_pos_additional.value = lo32 if v < lo32 else hi32 if v > hi32 else v
        self._v_inputs.value = digital_inputs

    def _publish_status(self) -> None:
        sm, mode, act = self.sm, self.mode, self.actuals
        target_reached = bit12 = bit13 = False
        internal_limit = bool(act is not None and act.internal_limit_active) or self._limited
        if mode == _PP and self._pp is not None:
            target_reached, bit12 = self._pp.statusword_bits()
            bit13 = self._fe.following_error
        elif mode == _PV and self._pv is not None:
            target_reached, bit12, bit13 = self._pv.statusword_bits()
        elif mode == _HM:
            if self._homing is not None:
                target_reached, bit12, bit13 = self._homing.statusword_bits()
            else:
                target_reached = True
        elif mode in (_CSP, _CSV, _CST):
            # bit 12: "drive follows the command value" while enabled; bit 13: following error (csp)
            bit12 = sm.state is PdsState.OPERATION_ENABLED
            bit13 = mode == _CSP and self._fe.following_error
            target_reached = act is not None and act.stopped
        if sm.state is PdsState.QUICK_STOP_ACTIVE and sm.stop_action is None:
            target_reached = True  # quick stop done: CiA 402 sets target reached
        self._v_statusword.value = sm.statusword(target_reached=target_reached,
                                                 internal_limit=internal_limit, bit12=bit12, bit13=bit13)

    # --- views for tests and the master's tools ---------------------------------------------------
    @property
    def state(self) -> PdsState:
        return self.sm.state

    def position_m(self) -> float:
        """0x6064 in metres (after homing, the homed frame)."""
        return int(self._v_pos.value) / self.cpm


_CW_DISABLE_VOLTAGE = command_word(Command.DISABLE_VOLTAGE)
_CW_QUICK_STOP = command_word(Command.QUICK_STOP)
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1
_CYCLIC_MODES = (_CSP, _CSV, _CST)


class CoupledMechanics(Protocol):
    """One mechanism that several drives move (:class:`drives.machine_sim.GantrySim`)."""

    def advance(self, cycle_s: float, commands: Sequence[AxisCommand]) -> list[Actuals]: ...


class MachineLink:
    """Drives whose plants are one mechanism (``drives.machine_sim.GantrySim``).

    Each member drive runs its own firmware cycle. The mechanism has one time line: when a
    member's cycle ends later than the mechanism has got to, every member is asked for its
    command and the mechanism advances all of them together, in one compiled call, by the
    whole plant steps up to that instant. A member whose cycle is already covered gets the
    latest actuals. Events that happened in an advance a member has not seen yet (an index
    crossing, a home-switch edge) are carried into the actuals it gets next, so none is lost
    when the members' cycles are not aligned with each other (a drive that lost SYNC keeps
    running on its own clock, and the beam still couples it to the others).
    """

    def __init__(self, machine: CoupledMechanics, members: list[DriveNode] | None = None) -> None:
        self.sim = machine
        self.members: list[DriveNode] = list(members or [])
        self.t_ns: int | None = None
        self._latest: dict[int, tuple[AxisCommand, Actuals]] = {}
        self._unseen: set[int] = set()
        #: the last advance's record of each member when the cyclic fast path made it
        #: (drives.cyclic.member_csp_cycle): the kernel's outputs, the advance's length (s) and
        #: the csp command (position, velocity, velocity and force offsets); turned into
        #: ``_latest`` records when a member takes the full path
        self._fast: dict[int, tuple[list[float], float, tuple[float, float, float, float]]] = {}

    def advance_member(self, member: DriveNode, t_ns: int, dt_ns: int) -> tuple[AxisCommand, Actuals]:
        if self._fast:
            self._records_of_fast_advance()
        step_ns = member.step_ns
        if self.t_ns is None:
            self.t_ns = t_ns
        steps = (t_ns + dt_ns - self.t_ns + step_ns // 2) // step_ns
        if steps > 0 or id(member) not in self._latest:
            span_ns = max(1, steps) * step_ns
            commands = [m.machine_command(span_ns) for m in self.members]
            actuals = self.sim.advance(span_ns / NS_PER_S, commands)
            self.t_ns += span_ns
            for m, c, a in zip(self.members, commands, actuals, strict=True):
                key = id(m)
                if key in self._unseen:
                    a = _carry_events(self._latest[key][1], a)
                self._latest[key] = (c, a)
                self._unseen.add(key)
        self._unseen.discard(id(member))
        return self._latest[id(member)]

    def _records_of_fast_advance(self) -> None:
        """The (command, actuals) records the full path keeps, of an advance the fast path made."""
        for m in self.members:
            key = id(m)
            entry = self._fast.get(key)
            if entry is None:
                continue
            outputs, cycle_s, (position, velocity, vel_offset, force_offset) = entry
            command = AxisCommand(LoopMode.POSITION, position, velocity, 0.0, vel_offset, force_offset)
            self._latest[key] = (command, m.sim._actuals(cycle_s, outputs))
        self._fast.clear()


def _carry_events(old: Actuals, new: Actuals) -> Actuals:
    """``new`` with the index crossing / home edge of ``old`` if ``new`` has none of its own."""
    out = new
    if new.index_position_m is None and old.index_position_m is not None:
        out = dataclasses.replace(out, index_position_m=old.index_position_m, index_counts=old.index_counts,
                                  index_time_s=old.index_time_s)
    if new.home_edge_position_m is None and old.home_edge_position_m is not None:
        out = dataclasses.replace(out, home_edge_position_m=old.home_edge_position_m,
                                  home_edge_rising=old.home_edge_rising)
    return out
