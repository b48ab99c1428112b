"""The master: boot the network, run the cyclic process-data exchange, and drive the machine.

One asyncio task runs the cycle on the one clock (simulated or wall):

1. at ``t_k`` send SYNC (CiA 301, 7.2.5); the drives sample their actual values
   and answer with TPDO1, and the set-points sent last cycle take effect;
2. at ``t_k + phase * cycle`` take stock: late or missing TPDOs are counted,
   following errors measured, faults detected; then the control step computes
   each axis's next set-point (trajectory, gantry co-ordination, feed-forward)
   and sends one RPDO1 per axis, which arrives well before SYNC ``k+1``;
3. a cycle whose work ends after ``t_(k+1)`` is an overrun.

On wall time, ``WallClock.sleep_until`` spins the last stretch so a 1 kHz cycle
keeps its period (asyncio's own timers wake a millisecond late); on simulated
time the same code takes no wall time at all.

Faults (a drive EMCY, a lost heartbeat, a following error beyond the window, a
limit switch, an E-stop) stop every axis in a controlled way: each drive gets the
CiA 402 quick-stop command and ramps down on its quick-stop deceleration 0x6085.
The machine is then in FAULT, refuses motion, and needs an explicit ``reset()``.
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import can

from fieldbus.can.confinement import ErrorState
from fieldbus.cia301.cobid import COB_ID_SYNC
from fieldbus.cia301.emcy import EmcyReceived
from fieldbus.cia301.heartbeat import (
    HeartbeatConsumer,
    HeartbeatProducer,
    HeartbeatTimeout,
    add_heartbeat_objects,
    consumer_entry,
)
from fieldbus.cia301.nmt import NmtCommand, NmtState
from fieldbus.cia301.od import ObjectDictionary
from fieldbus.cia301.service import frame
from fieldbus.cia402 import objects as cia402
from fieldbus.cia402.modes import (
    HOMING_ATTAINED,
    HOMING_ERROR,
    HOMING_OPERATION_START,
    ModesOfOperation,
)
from fieldbus.cia402.pds import Command, PdsState, StatuswordBit, command_word
from fieldbus.clock import Clock, s_to_ns
from fieldbus.transport import FrameTransport
from master.axis import Axis
from master.budget import check_budget
from master.commands import CommandError, MachineState
from master.config import MachineConfig
from master.network import MasterNetwork
from master.trajectory import MultiAxisMove, StopMove

log = logging.getLogger("servonet.master")

MASTER_NODE_ID = 0x7F
#: The controlwords the master writes (CiA 402-2, table "Command coding").
CW_SHUTDOWN = command_word(Command.SHUTDOWN)
CW_SWITCH_ON = command_word(Command.SWITCH_ON)
CW_ENABLE = command_word(Command.ENABLE_OPERATION)
CW_QUICK_STOP = command_word(Command.QUICK_STOP)
CW_DISABLE_VOLTAGE = command_word(Command.DISABLE_VOLTAGE)
CW_FAULT_RESET = command_word(Command.FAULT_RESET)
#: Operation enabled with bit 4 set: in homing mode, "homing operation start" (its rising edge).
CW_HOMING_START = command_word(Command.ENABLE_OPERATION, HOMING_OPERATION_START)
#: 0x6060 for each cyclic mode of the machine file (CiA 402-2, 6.5.1).
MODE_CODES = {"csp": ModesOfOperation.CYCLIC_SYNC_POSITION, "csv": ModesOfOperation.CYCLIC_SYNC_VELOCITY,
              "cst": ModesOfOperation.CYCLIC_SYNC_TORQUE}
HOMING_MODE = ModesOfOperation.HOMING


#: At standstill: every axis within this many counts (a resting beam's last vibration still
#: flips the encoder's last count) ...
STANDSTILL_COUNTS = 1
#: ... for this many cycles in a row.
STANDSTILL_CYCLES = 10


class MachineFault(Exception):
    """The machine went to FAULT while a command was waiting on it."""


class MotionStopped(Exception):
    """A move was cut short by :meth:`MachineController.stop` (not a fault)."""


@dataclass
class CycleStats:
    cycles: int = 0
    overruns: int = 0
    late_tpdos: int = 0
    max_work_s: float = 0.0


@dataclass(frozen=True)
class GantryGains:
    """Cross-coupling of the fully co-ordinated scheme: force on each carriage from x1 - x2.

    ``kp_n_m`` and ``kd_n_s_m`` act on the inter-axis offset and its rate; the X1 carriage
    gets ``-F`` and X2 ``+F`` so the pair closes the offset without moving the beam's mean.
    """

    kp_n_m: float = 2.0e5
    kd_n_s_m: float = 1.5e3


class MachineController:
    def __init__(self, config: MachineConfig, transport: FrameTransport, clock: Clock, *,
                 phase: float = 0.5, heartbeat_ms: int = 50, master_node_id: int = MASTER_NODE_ID,
                 gantry_gains: GantryGains | None = None) -> None:
        check_budget(config)
        self.config = config
        self.clock = clock
        self.cycle_s = config.cycle_s
        self.phase = phase
        self.net = MasterNetwork(transport, clock)
        self.axes: dict[str, Axis] = {a.name: Axis(a, config.cycle_s) for a in config.axes}
        self.by_node = {ax.node_id: ax for ax in self.axes.values()}
        self.state = MachineState.DISABLED
        self.homed = False
        self.fault_reason = ""
        self.stats = CycleStats()
        self.heartbeat_ms = heartbeat_ms
        self.master_node_id = master_node_id
        self.gantry = config.gantry
        self.gantry_gains = gantry_gains or GantryGains()
        self.sync_scheme = self.gantry.sync if self.gantry is not None else "setpoint"
        self._move: Iterator[list] | None = None
        self._move_axes: list[str] = []
        self._move_done: asyncio.Event | None = None
        # (condition, future, deadline on the machine's clock in ns, what it waits for)
        self._cycle_waiters: list[tuple[Callable[[], bool], asyncio.Future[None], int, str]] = []
        self._task: asyncio.Task[None] | None = None
        self._running = False
        self.booted = False
        self._k = 0
        self._events: list[tuple[float, str]] = []
        self.on_event: list[Callable[[dict], None]] = []
        self._prev_offset_m: float | None = None
        self._squaring = False  # the gantry's squaring move after homing (no skew supervision)
        self.offset_samples: list[float] = []
        # the master's own heartbeat, and the drives' heartbeats it consumes (CiA 301, 7.2.8.3.2)
        self._od = ObjectDictionary()
        add_heartbeat_objects(self._od, consumer_entries=max(1, len(self.axes)))
        self._od.set(0x1017, 0, heartbeat_ms)
        self._hb_producer = HeartbeatProducer(self._od, master_node_id, lambda: NmtState.OPERATIONAL)
        self._hb_consumer: HeartbeatConsumer | None = None
        for ax in self.axes.values():
            for n in range(1, len(ax.config.pdo.tpdo) + 1):  # TPDO n on 0x180 + 0x100 (n - 1)
                def on_tpdo(msg: can.Message, ax: Axis = ax, n: int = n) -> None:
                    ax.on_tpdo(n, msg, self._k)

                self.net.listen(0x80 + 0x100 * n + ax.node_id, on_tpdo)
        self.net.on_emcy(self._on_emcy)
        # the master's own CAN controller going bus-off (ISO 11898-1 12.1.4): it can command no
        # drive any more; stop (what it sends waits in the controller until the recovery)
        add_state_listener = getattr(transport, "add_state_listener", None)
        if add_state_listener is not None:
            add_state_listener(self._on_controller_state)

    # --- events -------------------------------------------------------------------------
    def _event(self, text: str, **data: object) -> None:
        self._events.append((self.clock.now(), text))
        log.info("%s", text)
        for cb in self.on_event:
            cb({"t_s": self.clock.now(), "text": text, **data})

    def _on_controller_state(self, state: ErrorState) -> None:
        if state is ErrorState.BUS_OFF and self.booted:
            self.fault("the master's CAN controller is bus-off")

    def _on_emcy(self, ev: EmcyReceived) -> None:
        if ev.is_reset:
            return
        ax = self.by_node.get(ev.node_id)
        name = ax.name if ax else f"node {ev.node_id}"
        self.fault(f"EMCY 0x{ev.code:04X} from {name}", node=ev.node_id, code=ev.code)

    # --- boot ---------------------------------------------------------------------------
    async def boot(self, *, boot_timeout_s: float = 2.0) -> None:
        """NMT reset, boot-ups, SDO configuration of every drive, heartbeats, then operational."""
        net = self.net
        node_ids = [ax.node_id for ax in self.axes.values()]
        await net.reset_and_wait_boot(node_ids, boot_timeout_s)
        for ax in self.axes.values():
            await self._configure(ax)
        self._od.set(0x1016, 1, 0)
        for sub, ax in enumerate(self.axes.values(), start=1):
            self._od.set(0x1016, sub, consumer_entry(ax.node_id, 3 * self.heartbeat_ms))
        self._hb_consumer = HeartbeatConsumer(self._od)
        for ax in self.axes.values():
            net.listen(0x700 + ax.node_id, self._on_heartbeat)
        net.command(NmtCommand.START)
        self.booted = True
        self._event("network operational")
        self.start()

    async def _configure(self, ax: Axis) -> None:
        net, n, c, cpm = self.net, ax.node_id, ax.config, ax.cpm
        await net.write(n, 0x1017, 0, "<H", self.heartbeat_ms)
        if not getattr(net.transport, "supervises_master", False):
            # where the bus supervises the master itself (EtherCAT: each slave's SM2 watchdog), the
            # drive never hears a master heartbeat and must not consume one
            await net.write(n, 0x1016, 1, "<I", consumer_entry(self.master_node_id, 4 * self.heartbeat_ms))
        await net.write(n, cia402.MODES_OF_OPERATION, 0, "<b", MODE_CODES[c.mode])
        await net.write(n, cia402.FOLLOWING_ERROR_WINDOW, 0, "<I", max(1, round(c.limits.following_error_window_m * cpm)))
        await net.write(n, cia402.FOLLOWING_ERROR_TIME_OUT, 0, "<H", 10)
        lo, hi = c.limits.position_min_m, c.limits.position_max_m
        if lo > -1e9 and hi < 1e9:
            await net.write(n, cia402.SOFTWARE_POSITION_LIMIT, 1, "<i", round(lo * cpm))
            await net.write(n, cia402.SOFTWARE_POSITION_LIMIT, 2, "<i", round(hi * cpm))
        h = c.homing
        await net.write(n, cia402.HOMING_METHOD, 0, "<b", h.method)
        await net.write(n, cia402.HOMING_SPEEDS, 1, "<I", max(1, round(h.speed_switch_m_s * cpm)))
        await net.write(n, cia402.HOMING_SPEEDS, 2, "<I", max(1, round(h.speed_zero_m_s * cpm)))
        await net.write(n, cia402.HOMING_ACCELERATION, 0, "<I", max(1, round(h.acceleration_m_s2 * cpm)))
        await net.write(n, cia402.HOME_OFFSET, 0, "<i", round(h.home_offset_m * cpm))
        await self.set_velocity_feedforward(ax)
        for number, mapping in enumerate(c.pdo.rpdo, start=1):
            await net.configure_pdo(n, "rpdo", number, list(mapping.entries), transmission_type=1)
        for number, mapping in enumerate(c.pdo.tpdo, start=1):
            await net.configure_pdo(n, "tpdo", number, list(mapping.entries), transmission_type=1)

    async def set_velocity_feedforward(self, ax: Axis) -> None:
        """The velocity term of the feed-forward lives in the drive's csp cascade (0x2100, its
        gain on the target's difference quotient): on with the axis's velocity term, else off."""
        gain = round(1000 * ax.config.feedforward.velocity_gain) if ax.feedforward.terms.velocity else 0
        await self.net.write(ax.node_id, 0x2100, 0, "<H", gain)

    def _on_heartbeat(self, msg: can.Message) -> None:
        if self._hb_consumer is None:
            return
        self._hb_consumer.on_frame(msg, self.clock.now_ns())
        self._drain_heartbeats()

    def _drain_heartbeats(self) -> None:
        assert self._hb_consumer is not None
        for ev in self._hb_consumer.drain_events():
            if isinstance(ev, HeartbeatTimeout):
                ax = self.by_node.get(ev.node_id)
                self.fault(f"heartbeat of {ax.name if ax else ev.node_id} lost", node=ev.node_id)

    # --- the cycle ------------------------------------------------------------------------
    def start(self) -> None:
        if self._task is None:
            self._running = True
            self._task = asyncio.get_running_loop().create_task(self._run(), name="servonet-cycle")

    async def stop_cycle(self) -> None:
        """End the cyclic task (the drives keep their state; ``start()`` resumes the cycle)."""
        self._running = False
        if self._task is not None:
            await self._task
            self._task = None

    async def shutdown(self) -> None:
        """Controlled stop: quick-stop every axis, wait for standstill, NMT stop, end the cycle."""
        if self._task is not None and self.state not in (MachineState.DISABLED,):
            for ax in self.axes.values():
                ax.controlword = CW_QUICK_STOP if ax.state is PdsState.OPERATION_ENABLED else ax.controlword
            self._move = None
            # done when every quick stop is: a drive ends it only at standstill (CiA 402
            # transition 12 after the ramp, the axis at rest), so not merely out of OPERATION
            # ENABLED, which a quick stop leaves at once
            stopping = (PdsState.OPERATION_ENABLED, PdsState.QUICK_STOP_ACTIVE,
                        PdsState.FAULT_REACTION_ACTIVE)
            try:
                await self.wait_cycles(lambda: all(ax.state not in stopping for ax in self.axes.values()),
                                       2.0, "end of the quick stops")
            except (TimeoutError, MachineFault):
                pass
            await self.wait_for_cycles(5)
        await self.stop_cycle()
        self.net.command(NmtCommand.STOP)

    async def _run(self) -> None:
        clock = self.clock
        cycle_ns = s_to_ns(self.cycle_s)
        phase_ns = round(self.phase * cycle_ns)
        t_ns = clock.now_ns()
        while self._running:
            await clock.sleep_until_ns(t_ns)
            self._k += 1
            self.net.send(frame(COB_ID_SYNC))
            await clock.sleep_until_ns(t_ns + phase_ns)
            work_start = clock.now_ns()
            self._step(clock.now_ns())
            work_end = clock.now_ns()
            self.stats.cycles += 1
            self.stats.max_work_s = max(self.stats.max_work_s, (work_end - work_start) / 1e9)
            t_ns += cycle_ns
            if work_end > t_ns:
                self.stats.overruns += 1
                t_ns = work_end - (work_end - t_ns) % cycle_ns + cycle_ns  # skip, keep the grid

    def _step(self, now_ns: int) -> None:
        k = self._k
        for msg in self._hb_producer.process(now_ns):
            self.net.send(msg)
        if self._hb_consumer is not None:
            self._hb_consumer.process(now_ns)
            self._drain_heartbeats()
        for ax in self.axes.values():
            if ax.tpdo_cycle != k:
                if ax.tpdo_count:
                    self.stats.late_tpdos += 1
                    # late is not lost: one that came after the last step (past its phase, on a
                    # loaded bus or behind a jittered SYNC) shows the drive alive
                    ax.missed_tpdo_cycles = ax.missed_tpdo_cycles + 1 \
                        if ax.tpdo_count == ax.tpdo_count_at_step else 0
                    ax.tpdo_count_at_step = ax.tpdo_count
                    self._supervise_tpdo(ax)
                continue
            ax.missed_tpdo_cycles = 0
            ax.tpdo_count_at_step = ax.tpdo_count
            ax.account()
            if ax.recording and self.state is MachineState.MOVING \
                    and abs(ax.last_following_error_m) > ax.max_following_error_m:
                self.fault(f"following error of {ax.name}: {ax.last_following_error_m * 1e6:.0f} um",
                           node=ax.node_id)
            if ax.state in (PdsState.FAULT, PdsState.FAULT_REACTION_ACTIVE) \
                    and self.state is not MachineState.FAULT:
                self.fault(f"{ax.name} is in {ax.state.name}", node=ax.node_id)
        self._control_step()
        self._loop_step(k, now_ns)
        for ax in self.axes.values():
            for msg in ax.rpdos():
                self.net.send(msg)
        waiters, self._cycle_waiters = self._cycle_waiters, []
        if waiters:
            now_ns = self.clock.now_ns()
        for waiter in waiters:
            cond, fut, deadline_ns, what = waiter
            if fut.done():
                continue
            if cond():
                fut.set_result(None)
            elif now_ns >= deadline_ns:
                fut.set_exception(TimeoutError(what))
            else:
                self._cycle_waiters.append(waiter)

    def _supervise_tpdo(self, ax: Axis) -> None:
        """A drive whose TPDO1 stopped coming (killed, bus-off, its frames dropped) is cut off
        from the master: the machine must not move on blind until the heartbeat consumer
        (0x1016, typically 3 heartbeat periods) notices. With SYNC-driven TPDOs (transmission
        type 1, CiA 301 7.2.2.2) one is due every cycle; ``[bus] missing_tpdo_cycles`` steps in
        a row with none received since the step before, while the machine moves or the axis is
        (last seen) enabled, is a fault. A late TPDO (past the step, as behind a jittered SYNC
        or a retransmission after an error frame) stays a counted event."""
        if ax.missed_tpdo_cycles < self.config.bus.missing_tpdo_cycles or self.state is MachineState.FAULT:
            return
        active = self.state in (MachineState.MOVING, MachineState.STOPPING, MachineState.HOMING) \
            or ax.state in (PdsState.OPERATION_ENABLED, PdsState.QUICK_STOP_ACTIVE)
        if active:
            self.fault(f"no TPDO1 from {ax.name} for {ax.missed_tpdo_cycles} cycles", node=ax.node_id)

    def _control_step(self) -> None:
        if self._move is not None:
            try:
                points = next(self._move)
            except StopIteration:
                self._move = None
                points = None
                if self.state is MachineState.MOVING:
                    self.state = MachineState.OPERATIONAL
                for name in self._move_axes:
                    ax = self.axes[name]
                    ax.velocity_m_s = ax.acceleration_m_s2 = 0.0
                if self._move_done is not None:
                    self._move_done.set()
            if points is not None:
                for name, sp in zip(self._move_axes, points, strict=True):
                    ax = self.axes[name]
                    ax.target_m, ax.velocity_m_s, ax.acceleration_m_s2 = (
                        sp.position_m, sp.velocity_m_s, sp.acceleration_m_s2)
        self._gantry_step()

    def _loop_step(self, k: int, now_ns: int) -> None:
        """The master's own loops (cst axes): a current from this cycle's positions. A cycle whose
        TPDOs did not all come keeps the last torque (a zero-order hold over the missing sample)."""
        for ax in self.axes.values():
            if ax.loop is None or not ax.fresh(k):
                continue
            run = (ax.state is PdsState.OPERATION_ENABLED and ax.controlword == CW_ENABLE
                   and self.state is not MachineState.FAULT)
            ax.loop_step(now_ns * 1e-9, run)

    def _gantry_step(self) -> None:
        g = self.gantry
        if g is None:
            return
        a1, a2 = self.axes[g.axes[0]], self.axes[g.axes[1]]
        # Both carriages' positions must be this cycle's. A TPDO that came late (retransmitted
        # after an error frame on a loaded bus) leaves last cycle's position in its axis: an
        # offset from it is off by a cycle's travel. Then the last correction is held for the
        # cycle (a zero-order hold, as for any missing sample) and nothing is recorded.
        fresh = a1.tpdo_cycle == self._k and a2.tpdo_cycle == self._k
        offset = a1.position_m - a2.position_m
        if fresh:
            rate = 0.0 if self._prev_offset_m is None else (offset - self._prev_offset_m) / self.cycle_s
            self._prev_offset_m = offset
            if a1.recording:
                self.offset_samples.append(offset)
            # The beam racks beyond what the machine file allows while it moves (a drive lost, a
            # carriage blocked): stop before the mechanics bind. Not while homing, where the
            # carriages run to their own references one by one, nor during the squaring move
            # that brings their frames together; nor at rest: a gantry racked by a stop is
            # enabled again after the reset to be squared (home), and any move before that
            # faults at once.
            if abs(offset) > g.max_skew_m and a1.homed and a2.homed and not self._squaring \
                    and self.state in (MachineState.MOVING, MachineState.STOPPING):
                self.fault(f"gantry skew {a1.name}-{a2.name} {offset * 1e3:.3f} mm beyond max_skew_m "
                           f"{g.max_skew_m * 1e3:.3f} mm", skew_m=offset)
                return
        held = (a1.correction_force_n, a2.correction_force_n)
        a1.correction_force_n = a2.correction_force_n = 0.0
        if (self.state is not MachineState.MOVING and self._move is None) \
                or self.sync_scheme == "independent":
            return
        if self.sync_scheme == "master_slave":
            # the slave follows the master's actual position (and its feed-forward)
            a2.target_m = a1.position_m
            a2.velocity_m_s, a2.acceleration_m_s2 = a1.velocity_m_s, a1.acceleration_m_s2
        elif self.sync_scheme == "setpoint":
            a2.target_m, a2.velocity_m_s, a2.acceleration_m_s2 = (
                a1.target_m, a1.velocity_m_s, a1.acceleration_m_s2)
        else:  # fully co-ordinated: the same set-point, and the offset fed back to both
            a2.target_m, a2.velocity_m_s, a2.acceleration_m_s2 = (
                a1.target_m, a1.velocity_m_s, a1.acceleration_m_s2)
            if not fresh:
                a1.correction_force_n, a2.correction_force_n = held
                return
            gg = self.gantry_gains
            force = gg.kp_n_m * offset + gg.kd_n_s_m * rate
            a1.correction_force_n, a2.correction_force_n = -force, force

    # --- waiting on the cycle ------------------------------------------------------------------
    def _all_axes_in(self, state: PdsState) -> Callable[[], bool]:
        def reached() -> bool:
            return all(ax.state is state for ax in self.axes.values())
        return reached

    async def wait_cycles(self, cond: Callable[[], bool], timeout_s: float, what: str = "") -> None:
        """Wait until ``cond()`` holds at a cycle, or raise TimeoutError naming ``what``.

        The timeout is the machine's time, judged at its cycles: on wall time a host that stalls
        the emulator must not fail a wait that the machine itself would have met.
        """
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        text = f"{what or 'condition'} not reached within {timeout_s} s"
        self._cycle_waiters.append((cond, fut, self.clock.now_ns() + s_to_ns(timeout_s), text))
        try:
            # Only a guard against a cycle that no longer runs (the loop's own time).
            await asyncio.wait_for(fut, max(10.0 * timeout_s, 60.0))
        except TimeoutError as err:
            raise TimeoutError(str(err) or text) from None

    async def wait_for_cycles(self, n: int) -> None:
        target = self._k + n
        await self.wait_cycles(lambda: self._k >= target, n * self.cycle_s * 10 + 1.0)

    # --- commands ------------------------------------------------------------------------------
    def _refuse_in_fault(self) -> None:
        if self.state is MachineState.FAULT:
            raise CommandError(f"machine in fault ({self.fault_reason}): reset first")

    async def enable(self, timeout_s: float = 2.0) -> None:
        """Every drive to OPERATION ENABLED (CiA 402 transitions 2, 3, 4), holding where it is."""
        self._refuse_in_fault()
        for ax in self.axes.values():
            ax.hold()
        for cw, state in ((CW_SHUTDOWN, PdsState.READY_TO_SWITCH_ON), (CW_SWITCH_ON, PdsState.SWITCHED_ON),
                          (CW_ENABLE, PdsState.OPERATION_ENABLED)):
            for ax in self.axes.values():
                ax.controlword = cw
            await self.wait_cycles(self._all_axes_in(state), timeout_s, f"all axes in {state.name}")
            for ax in self.axes.values():
                ax.hold()
        self.state = MachineState.OPERATIONAL
        self._event("machine enabled")

    async def disable(self) -> None:
        self._move = None
        for ax in self.axes.values():
            ax.controlword = CW_SHUTDOWN
        await self.wait_cycles(lambda: all(ax.state is PdsState.READY_TO_SWITCH_ON for ax in self.axes.values()),
                               2.0, "all axes disabled")
        self.state = MachineState.DISABLED

    async def home(self, axes: Sequence[str] = ()) -> None:
        """Home the axes by their CiA 402 methods; a gantry pair is homed together and squared."""
        self._refuse_in_fault()
        if self.state is MachineState.DISABLED:
            await self.enable()
        names = list(axes) or list(self.axes)
        self.state = MachineState.HOMING
        try:
            g = self.gantry
            pair = [n for n in (g.axes if g is not None else ()) if n in names]
            others = [n for n in names if n not in pair]
            await asyncio.gather(*(self._home_axis(self.axes[n]) for n in pair + others))
            if g is not None and len(pair) == 2:
                await self._square_gantry()
        finally:
            if self.state is MachineState.HOMING:
                self.state = MachineState.OPERATIONAL
        self.homed = all(ax.homed for ax in self.axes.values())
        self._event("machine homed" if self.homed else "axes homed: " + ", ".join(names))

    async def _set_mode(self, ax: Axis, code: int) -> None:
        await self.net.write(ax.node_id, cia402.MODES_OF_OPERATION, 0, "<b", code)

    async def _home_axis(self, ax: Axis, method: int | None = None) -> None:
        c = ax.config
        timeout = c.homing.timeout_s
        if method is not None:
            await self.net.write(ax.node_id, cia402.HOMING_METHOD, 0, "<b", method)
        await self._set_mode(ax, HOMING_MODE)
        ax.controlword = CW_ENABLE
        await self.wait_for_cycles(2)
        ax.controlword = CW_HOMING_START
        await self.wait_for_cycles(3)

        def attained_or_error() -> bool:
            return (ax.status(HOMING_ATTAINED) and ax.status(StatuswordBit.TARGET_REACHED)) \
                or ax.status(HOMING_ERROR) \
                or self.state is MachineState.FAULT

        try:
            await self.wait_cycles(attained_or_error, timeout, f"homing of {ax.name}")
        except TimeoutError:
            self.fault(f"homing of {ax.name} (method {c.homing.method}) not attained within {timeout} s")
            raise
        if self.state is MachineState.FAULT:
            raise MachineFault(self.fault_reason)
        if ax.status(HOMING_ERROR):
            self.fault(f"homing error on {ax.name} (method {c.homing.method})")
            raise MachineFault(self.fault_reason)
        ax.controlword = CW_ENABLE
        # Let the homing ramp end, and let a target at the axis's (new, homed) position reach the
        # drive before it leaves homing: a synchronous RPDO still in flight would otherwise
        # carry the old target into the cyclic mode.
        await self.wait_cycles(lambda: ax.status(StatuswordBit.TARGET_REACHED), 2.0, f"{ax.name} at rest after homing")
        ax.hold()
        await self.wait_for_cycles(3)
        ax.hold()
        await self._set_mode(ax, MODE_CODES[c.mode])
        await self.wait_for_cycles(2)
        ax.homed = True

    async def _square_gantry(self) -> None:
        """Both carriages homed to their own reference; make one frame of the two, then square.

        The references of X1 and X2 may not sit square to each other; ``gantry.home_skew_m``
        (where X2's reference lies relative to X1's, measured once at commissioning) is the
        correction. X2's frame is shifted by it, exactly, with homing method 35 and a home
        offset of its present reading plus the skew, so both frames stay tied to their index
        marks (whatever the carriages' hold errors). Then both go to one coordinate: square.
        """
        self._squaring = True
        try:
            await self._square_gantry_pair()
        finally:
            self._squaring = False

    async def _square_gantry_pair(self) -> None:
        g = self.gantry
        assert g is not None
        a1, a2 = self.axes[g.axes[0]], self.axes[g.axes[1]]
        skew_counts = round(g.home_skew_m * a2.cpm)
        if skew_counts:
            reading = a2.position_counts
            await self.net.write(a2.node_id, cia402.HOME_OFFSET, 0, "<i", reading + skew_counts)
            await self._home_axis(a2, 35)
            await self.net.write(a2.node_id, cia402.HOMING_METHOD, 0, "<b", a2.config.homing.method)
            await self.net.write(a2.node_id, cia402.HOME_OFFSET, 0, "<i", round(a2.config.homing.home_offset_m * a2.cpm))
        meet = max(a1.position_m, a2.position_m)
        await self._move_to({a1.name: meet, a2.name: meet}, gantry_scheme=False)
        await self.wait_for_cycles(50)
        self._event(f"gantry squared: {a1.name}/{a2.name} at {meet * 1e3:.3f} mm, offset "
                    f"{(a1.position_m - a2.position_m) * 1e6:.1f} um")

    async def move(self, targets_m: dict[str, float], *, v_max: float | None = None,
                   a_max: float | None = None, record: bool = True) -> None:
        """A jerk-limited, time-synchronised move (ruckig); returns when it is done."""
        self._refuse_in_fault()
        if not self.homed:
            raise CommandError("machine not homed: home first")
        if self.state is not MachineState.OPERATIONAL:
            raise CommandError(f"machine is {self.state.value}: a move needs it operational")
        for name in targets_m:
            if name not in self.axes:
                raise CommandError(f"unknown axis {name!r} (machine has {', '.join(self.axes)})")
        await self._move_to(targets_m, v_max=v_max, a_max=a_max, record=record)

    async def _move_to(self, targets_m: dict[str, float], *, v_max: float | None = None,
                       a_max: float | None = None, record: bool = False, gantry_scheme: bool = True) -> None:
        g = self.gantry
        names = list(targets_m)
        if gantry_scheme and g is not None and g.axes[0] in names and g.axes[1] in names:
            names.remove(g.axes[1])  # the slave of the pair is driven by the scheme
        elif gantry_scheme and g is not None and g.axes[1] in names and g.axes[0] not in names:
            raise CommandError(f"move the gantry by its first axis {g.axes[0]}")
        axes = [self.axes[n] for n in names]
        start = [ax.target_m if ax.target_m is not None else ax.position_m for ax in axes]
        lim = [ax.config.limits for ax in axes]
        move = MultiAxisMove(
            start, [targets_m[n] for n in names],
            [min(v_max or lm.velocity_m_s, lm.velocity_m_s) for lm in lim],
            [min(a_max or lm.acceleration_m_s2, lm.acceleration_m_s2) for lm in lim],
            [lm.jerk_m_s3 for lm in lim], self.cycle_s)
        self._move_axes = names
        self._move_done = asyncio.Event()
        previous_scheme = self.sync_scheme
        if not gantry_scheme:
            self.sync_scheme = "independent"
        for ax in self.axes.values():
            ax.recording = record
        self._move = iter(move)
        self.state = MachineState.MOVING
        try:
            await self._move_done.wait()  # set at the move's end, by fault(), at a stop's rest
            if self.state is MachineState.FAULT:
                raise MachineFault(self.fault_reason)
            if self.state is MachineState.STOPPING:
                raise MotionStopped("move stopped before its target")
            # settle: a few cycles for the drives to answer the last set-point
            await self.wait_for_cycles(5)
        finally:
            self.sync_scheme = previous_scheme
            for ax in self.axes.values():
                ax.recording = False

    async def stop(self, timeout_s: float = 10.0) -> None:
        """Stop what is moving and hold where it comes to rest; return at standstill.

        A move (csp/csv: the master generates the set-points) is braked by the master along its
        path: a jerk-limited ramp to zero velocity within each axis's acceleration and jerk
        limits (:class:`master.trajectory.StopMove`), the drives staying in OPERATION ENABLED,
        as a PLC's stop of a move does; the move's caller gets :class:`MotionStopped`. A homing
        run (the drive generates its own motion) is stopped the CiA 402 way: the quick stop of
        the fault path, then the fault reset, which enables the drives again holding where they
        stopped. Either way the stop is done, and the machine operational again, only once every
        axis has stood still (:meth:`wait_standstill`): "stopped" is a fact about the axes.
        """
        if self.state is MachineState.FAULT:
            raise CommandError(f"machine in fault ({self.fault_reason}): already stopped")
        if self.state is MachineState.MOVING and self._move is not None:
            names = list(self._move_axes)
            axes = [self.axes[n] for n in names]
            ramp = StopMove([ax.target_m if ax.target_m is not None else ax.position_m for ax in axes],
                            [ax.velocity_m_s for ax in axes], [ax.acceleration_m_s2 for ax in axes],
                            [ax.config.limits.acceleration_m_s2 for ax in axes],
                            [ax.config.limits.jerk_m_s3 for ax in axes], self.cycle_s)
            self.state = MachineState.STOPPING
            self._move = iter(ramp)  # the move's own set-points end here
            await self.wait_cycles(lambda: self._move is None or self.state is MachineState.FAULT,
                                   ramp.duration_s + timeout_s, "end of the stop ramp")
        elif self.state in (MachineState.HOMING, MachineState.STOPPING):
            self.fault("stop command")
            await self.reset()
        if self.state is MachineState.FAULT:
            raise MachineFault(self.fault_reason)
        if self.state is MachineState.DISABLED:
            return
        self.state = MachineState.STOPPING
        try:
            # the axes hold the set-points they stopped at (the ramp's last, or the re-enable's)
            await self.wait_standstill(timeout_s)
        finally:
            if self.state is MachineState.STOPPING:
                self.state = MachineState.OPERATIONAL
        self._event("machine stopped")

    async def wait_standstill(self, timeout_s: float = 2.0) -> None:
        """Wait until every axis has stayed within :data:`STANDSTILL_COUNTS` counts for
        :data:`STANDSTILL_CYCLES` cycles in a row (by the positions the drives report).

        Only a cycle whose TPDO1 came in time counts: on a host that stalls, the master's copy of
        a position stays what it was while the axis moves on, and ten stale copies of one
        reading are no standstill."""
        windows = {n: deque[int](maxlen=STANDSTILL_CYCLES) for n in self.axes}

        def at_rest() -> bool:
            for n, ax in self.axes.items():
                if ax.tpdo_cycle == self._k:
                    windows[n].append(ax.position_counts)
            return all(len(w) == STANDSTILL_CYCLES and max(w) - min(w) <= STANDSTILL_COUNTS
                       for w in windows.values())

        await self.wait_cycles(at_rest, timeout_s, "standstill of every axis")

    def fault(self, reason: str, **data: object) -> None:
        """Stop every axis by its quick-stop ramp and latch the machine in FAULT."""
        if self.state is MachineState.FAULT:
            return
        self.state = MachineState.FAULT
        self.fault_reason = reason
        self._move = None
        if self._move_done is not None:
            self._move_done.set()
        for ax in self.axes.values():
            ax.velocity_m_s = ax.acceleration_m_s2 = 0.0
            ax.correction_force_n = 0.0
            if ax.state is PdsState.OPERATION_ENABLED:
                ax.controlword = CW_QUICK_STOP
            ax.hold()
        self._event(f"FAULT: {reason}", fault=True, **data)

    def estop(self) -> None:
        self.fault("E-stop")

    async def reset(self, timeout_s: float = 2.0) -> None:
        """Fault reset (CiA 402 transition 15) of every drive, then enable again, holding position.

        The quick-stop ramps the fault started run to their end first: the reset's first word
        (disable voltage, for the fault-reset bit's rising edge) would otherwise switch a
        drive off in the middle of its ramp (transition 12), and the axis would coast on.
        """
        # a drive whose error behaviour 0x1029 took it to pre-operational on a communication
        # error (CiA 301 7.5.2.32) exchanges no PDO until it is started again
        self.net.command(NmtCommand.START)
        ramping = (PdsState.OPERATION_ENABLED, PdsState.QUICK_STOP_ACTIVE,
                   PdsState.FAULT_REACTION_ACTIVE)
        await self.wait_cycles(lambda: all(ax.state not in ramping for ax in self.axes.values()),
                               timeout_s, "end of the stop ramps")
        for ax in self.axes.values():
            ax.controlword = CW_DISABLE_VOLTAGE
        await self.wait_for_cycles(2)
        for ax in self.axes.values():
            ax.controlword = CW_FAULT_RESET
        await self.wait_cycles(lambda: all(ax.state in (PdsState.SWITCH_ON_DISABLED, PdsState.READY_TO_SWITCH_ON)
                                           for ax in self.axes.values()), timeout_s, "fault reset of all axes")
        self.state = MachineState.DISABLED
        self.fault_reason = ""
        self._event("fault reset")
        await self.enable(timeout_s)

    def follow_setpoints(self) -> list[str]:
        """Let the master's own loop on every cst axis follow the set-point a move plays
        (:attr:`Axis.loop_follows_setpoint`): what a machine-wide motion (a demo, a learning
        run) needs there; the names of those axes."""
        names = []
        for ax in self.axes.values():
            if ax.loop is not None:
                ax.loop_follows_setpoint = True
                names.append(ax.name)
        return names

    # --- views -------------------------------------------------------------------------------
    def figures(self) -> dict[str, object]:
        out: dict[str, object] = {
            "following_error_rms_m": {n: ax.figures.rms_m for n, ax in self.axes.items()},
            "following_error_peak_m": {n: ax.figures.peak_m for n, ax in self.axes.items()},
            "homed": self.homed,
            "cycles": self.stats.cycles,
            "overruns": self.stats.overruns,
        }
        s = self.offset_samples
        out["inter_axis_offset_peak_m"] = max((abs(v) for v in s), default=0.0)
        out["inter_axis_offset_rms_m"] = (sum(v * v for v in s) / len(s)) ** 0.5 if s else 0.0
        return out

    def reset_figures(self) -> None:
        for ax in self.axes.values():
            ax.figures.samples.clear()
        self.offset_samples.clear()

