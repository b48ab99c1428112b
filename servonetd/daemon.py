"""``servonet run`` (its options: :mod:`cli.run`): the machine on wall time, until SIGINT/SIGTERM.

One asyncio loop on one thread carries everything: the emulated drives (under one
:class:`fieldbus.host.LockstepHost`), the master (:class:`MachineController`, which
boots, enables and homes the machine, unless ``--drives-only``), the socketcand
server, the MQTT bridge, the trace flusher and the status view. They meet on a
:class:`fieldbus.local_bus.LocalBus` (synchronous delivery on the loop thread; see that
module for why not one python-can ``virtual`` bus per node), which is bridged to one
python-can bus of the configured ``[bus]`` interface for the world outside.

On SIGINT/SIGTERM the daemon stops motion in a controlled way: the trajectory
is dropped, every enabled drive gets the CiA 402 quick-stop command and ramps down on
0x6085 to standstill, then :meth:`MachineController.shutdown` (NMT stop), the bridges
stop, and the traces are flushed and closed; the exit code is 0.

The status view shows, per axis, the CiA 402 state, position, following error and
homed flag; the SYNC jitter (p99 of ``|period - cycle_s|`` over the last second of
SYNCs, as the loop sent them) and the bus load (frames/s, and bits/s from the exact
stuffed frame lengths of :func:`fieldbus.can.bits.frame_bits`, against the bit rate).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import signal
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can

from drives.node import DriveNode
from emulator.build import build_drives
from emulator.machine_file import emulated
from fieldbus.can.bits import INTERMISSION_BITS, TAIL_BITS, stuffed_bits
from fieldbus.cia301.cobid import COB_ID_SYNC
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia402.pds import PdsState
from fieldbus.clock import FrameTimeClock, WallClock
from fieldbus.faults.local import LocalBusFaults, install_on_local_bus
from fieldbus.faults.rules import FaultPlan
from fieldbus.faults.spec import resolve_names
from fieldbus.host import LockstepHost
from fieldbus.local_bus import LocalBus, PythonCanUplink
from fieldbus.trace.can_trace import Trace, fault_marker
from fieldbus.trace.rotation import (
    FLUSH_EVERY_FRAMES,
    FLUSH_INTERVAL_S,
    RotatingTrace,
    flush_periodically,
)
from master.commands import MachineState
from master.config import MachineConfig, MqttConfig
from master.machine import MASTER_NODE_ID, MachineController, MachineFault
from servonetd.host_lag import LAG_THRESHOLD_S, LagWindow, watch_loop_lag
from servonetd.machine_view import ControllerView, pds_name
from servonetd.mqtt import MachineEvent, MqttBridge, TlsOptions
from servonetd.socketcand import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, SocketcandBridge

log = logging.getLogger("servonet.daemon")

READY_TEXT = "servonet ready"
#: The master's cycle wakes up at most this late (in cycles) in the machine's time; a host stall
#: beyond it is slipped over. A quarter cycle is the jitter a real-time master may show (and
#: the p99 target of the wall-time benchmark), and leaves the step its half cycle of work.
LATE_WAKE_TOLERANCE_CYCLES = 0.1
#: With --drives-only, how long an NMT reset node (and the power-on) and a reset communication
#: keep a drive initialising before its boot-up: of the order of what a servo drive's firmware
#: and its CAN stack take to restart (CiA 301 sets no time).
DRIVES_ONLY_RESET_NODE_S = 0.2
DRIVES_ONLY_RESET_COMMUNICATION_S = 0.02
#: A full garbage collection (the old generation too) this often.
FULL_GC_INTERVAL_S = 60.0
#: The suffix of a trace file for each ``[trace] formats`` name.
FORMAT_SUFFIX = {"candump": ".log", "asc": ".asc", "blf": ".blf", "pcap": ".pcap"}


@dataclass(frozen=True)
class DaemonOptions:
    drives_only: bool = False
    quiet: bool = False
    allow_commands: bool = False
    traces: tuple[Path, ...] = ()
    trace_max_bytes: int = 0
    socketcand_port: int | None = DEFAULT_PORT  # None: no socketcand server
    socketcand_host: str = DEFAULT_HOST
    socketcand_channel: str = DEFAULT_CHANNEL
    mqtt: MqttConfig | None = None  # None or not enabled: no MQTT
    uplink: bool = True  # bridge the local bus to the configured python-can interface
    status_hz: float = 5.0
    #: Garbage collection by the daemon, every this many seconds after a cycle (0: Python's own).
    gc_interval_s: float = 0.1
    #: The emulated machine slips over host stalls: gaps between its clock readings longer
    #: than this many cycles and the master's wake-ups later than LATE_WAKE_TOLERANCE_CYCLES
    #: (0: none of it; see FrameTimeClock). Not with --drives-only: there the machine keeps
    #: wall time, as the external master does, and the host's stalls are measured instead.
    stall_gap_cycles: float = 1.5
    log_interval_s: float = 1.0
    #: When in the cycle the master takes stock and computes (a share of the cycle after SYNC).
    #: On a CAN wire 0.5 leaves the TPDOs of several axes time to arrive (the bench's default).
    #: Here the drives are in-process and their TPDOs reach the master within the SYNC's own
    #: delivery, so 0.3 gives the step 0.7 of the cycle: measured, it halves the overruns that
    #: a host slowing down for a few ms (see FrameTimeClock) leaves. The RPDOs are synchronous
    #: and take effect at the next SYNC either way.
    master_phase: float = 0.3
    #: ``--fault`` rules and node faults, injected on the bus once the machine is ready.
    faults: FaultPlan = field(default_factory=FaultPlan)
    fault_seed: int = 0


#: The names of the daemon's own ports on its bus (a drive's port is its axis name).
MASTER_PORT = "master"
SOCKETCAND_PORT = "socketcand"


def fault_targets(config: MachineConfig, *, drives_only: bool) -> tuple[list[str], dict[int, str]]:
    """What a ``--fault`` may name on the daemon's bus: its ports (as :meth:`Daemon.start`
    attaches them), and the node ID of each node that has one."""
    ports = [a.name for a in config.axes] + [SOCKETCAND_PORT, PythonCanUplink.PORT_NAME]
    node_names = {a.node_id: a.name for a in config.axes}
    if not drives_only:
        ports.append(MASTER_PORT)
        node_names[MASTER_NODE_ID] = MASTER_PORT
    return ports, node_names


def trace_paths(config: MachineConfig) -> tuple[Path, ...]:
    """The trace files of a ``[trace]`` section: ``<directory>/<machine name><suffix>``."""
    if not config.trace.enabled:
        return ()
    directory = Path(config.trace.directory)
    return tuple(directory / f"{config.name}{FORMAT_SUFFIX[f]}" for f in config.trace.formats)


# ----------------------------------------------------------------------------------------------
# Bus statistics: SYNC jitter and load
# ----------------------------------------------------------------------------------------------
@dataclass
class BusStats:
    """A :class:`LocalBus` monitor: frame and bit counts, and the recent SYNC periods."""

    cycle_s: float
    bitrate: int
    frames: int = 0
    bits: int = 0
    syncs: int = 0
    periods_s: deque[float] = field(default_factory=deque)
    _last_sync_s: float | None = None
    _mark: tuple[float, int, int] | None = None
    frames_per_s: float = 0.0
    bits_per_s: float = 0.0

    def __post_init__(self) -> None:
        # the last second of SYNCs
        self.periods_s = deque(maxlen=max(1, round(1.0 / self.cycle_s)))

    def monitor(self, msg: can.Message, t_s: float) -> None:
        self.frames += 1
        if msg.is_error_frame or msg.is_fd:
            return
        # frame_bits().total_bits, from the one number the link layer uses (an int, not a
        # FrameBits: this runs for every frame of every cycle)
        self.bits += stuffed_bits(msg.arbitration_id, b"" if msg.is_remote_frame else bytes(msg.data),
                                  msg.is_extended_id, msg.is_remote_frame, msg.dlc) \
            + TAIL_BITS + INTERMISSION_BITS
        if msg.arbitration_id == COB_ID_SYNC and not msg.is_extended_id:
            self.syncs += 1
            if self._last_sync_s is not None:
                self.periods_s.append(t_s - self._last_sync_s)
            self._last_sync_s = t_s

    def sample_rates(self, now_s: float) -> None:
        """Frames/s and bits/s since the previous call."""
        if self._mark is not None:
            t0, f0, b0 = self._mark
            dt = now_s - t0
            if dt > 0:
                self.frames_per_s = (self.frames - f0) / dt
                self.bits_per_s = (self.bits - b0) / dt
        self._mark = (now_s, self.frames, self.bits)

    def median_period_s(self) -> float:
        """The median of the recent SYNC periods: an external master's own SYNC period."""
        if not self.periods_s:
            return math.nan
        ordered = sorted(self.periods_s)
        return ordered[len(ordered) // 2]

    @property
    def load(self) -> float:
        return self.bits_per_s / self.bitrate

    def jitter_s(self, quantile: float = 0.99, nominal_s: float | None = None) -> float:
        """The ``quantile`` of ``|SYNC period - nominal_s|`` (default ``cycle_s``) over the
        recent SYNCs (NaN: no SYNC)."""
        if not self.periods_s:
            return math.nan
        nominal = self.cycle_s if nominal_s is None else nominal_s
        dev = sorted(abs(p - nominal) for p in self.periods_s)
        return dev[min(len(dev) - 1, int(quantile * len(dev)))]


def _log_failure(task: asyncio.Task[Any]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("task %s failed", task.get_name(), exc_info=task.exception())


def _freeze_heap() -> None:
    """Take the garbage collector off the cycle's path (see :meth:`Daemon.collect_garbage`).

    The heap after start-up (numba, numpy, the drives' object dictionaries) lives for the
    whole run: ``gc.freeze`` moves it out of the collector's reach. The automatic
    collections are then switched off: triggered by allocation counts, they start in the
    middle of a cycle, and measured on the daemon they cost 90 overruns in 10 s of moves
    against 6 without them (``benchmarks/wall_cycle.py``). Reference counting frees all
    but cyclic garbage at once; :meth:`Daemon.collect_garbage` collects that, right after
    a cycle's work.
    """
    gc.collect()
    gc.freeze()
    gc.disable()


# ----------------------------------------------------------------------------------------------
# The daemon
# ----------------------------------------------------------------------------------------------
class Daemon:
    """Everything ``servonet run`` runs; :meth:`start` inside the loop, then :meth:`stop`."""

    def __init__(self, config: MachineConfig, options: DaemonOptions | None = None) -> None:
        self.config = emulated(config)  # the hardware checked, the feed-forward's model complete
        self.options = options or DaemonOptions()
        self.clock = WallClock()
        #: Unix time of the clock's zero, for trace and socketcand timestamps.
        self.epoch_offset_s = time.time() - self.clock.now()
        self.bus = LocalBus(self.clock)
        self.stats = BusStats(config.cycle_s, config.bus.bitrate)
        self.bus.add_monitor(self.stats.monitor)
        self.drives: dict[str, DriveNode] = {}
        self.drive_host: LockstepHost | None = None
        #: The emulated machine's time (drives and master): wall time less the host's stalls.
        self.machine_clock: FrameTimeClock | None = None
        self.master: MachineController | None = None
        self.view: ControllerView | None = None
        self.uplink: PythonCanUplink | None = None
        self.socketcand: SocketcandBridge | None = None
        self.mqtt: MqttBridge | None = None
        self.traces: list[Trace] = []
        self.ready = asyncio.Event()
        self.bring_up_error: BaseException | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._bring_up: asyncio.Task[None] | None = None
        self.faults: LocalBusFaults | None = None
        self.faults_logged = 0
        #: The host's stalls per second, as the loop saw them (measured with --drives-only,
        #: where the machine keeps wall time and nothing slips over them).
        self.host_lag = LagWindow(round(LAG_THRESHOLD_S * 1e9))

    # --- start ---------------------------------------------------------------------------------
    async def start(self) -> None:
        opts, config, clock = self.options, self.config, self.clock
        loop = asyncio.get_running_loop()
        for path in opts.traces:
            path.parent.mkdir(parents=True, exist_ok=True)
            trace = RotatingTrace(path, max_bytes=opts.trace_max_bytes, channel=opts.socketcand_channel,
                                  clock=clock, epoch_offset_s=self.epoch_offset_s)
            self.traces.append(trace)
            self.bus.add_monitor(trace.record)
            log.info("tracing to %s (flushed every %d frames or %.0f ms)", trace.name,
                     FLUSH_EVERY_FRAMES, FLUSH_INTERVAL_S * 1e3)
        if self.traces:
            self._spawn(flush_periodically(self.traces, clock), "trace-flush")
        if opts.uplink:
            b = config.bus
            bus = can.Bus(interface=b.interface, channel=b.channel, bitrate=b.bitrate)
            self.uplink = PythonCanUplink(self.bus, bus, loop)
            log.info("bus bridged to python-can %s channel %s", b.interface, b.channel)
        # An external master (--drives-only) meets the drives as it would meet real ones: an NMT
        # reset takes them a while (a master that sends it, then starts waiting for the boot-up,
        # relies on that); the master in the process waits for the boot-ups it asked for.
        self.drives = build_drives(config, reset_times_s=(
            (DRIVES_ONLY_RESET_NODE_S, DRIVES_ONLY_RESET_COMMUNICATION_S) if opts.drives_only else (0.0, 0.0)))
        # One host for all drives, on the frames' time: coupled drives (a gantry) run in step.
        # The in-process master runs on the same clock, so a host stall stops the whole emulated
        # machine at once instead of reaching it as overruns, SYNC loss and lost heartbeats.
        #
        # With an external master (--drives-only) the machine keeps wall time: that master runs
        # on wall time, and drives whose time fell behind it would not be drives it can trust.
        # No slip rule applies there (the gap rule assumes the dense clock readings of a master
        # in the process, which idle drives do not make: every gap between two heartbeats was
        # counted as a stall; and the SYNC re-gridding knew only the machine file's cycle, not
        # the external master's period). What the host costs is then measured, not hidden: the
        # loop-lag monitor (servonetd.host_lag) reports it per second on the status line.
        absorb = opts.stall_gap_cycles > 0 and not opts.drives_only
        self.machine_clock = FrameTimeClock(
            clock, self.bus, max_gap_s=opts.stall_gap_cycles * config.cycle_s if absorb else None,
            master_cycle_s=config.cycle_s if absorb else None,
            late_wake_tolerance_s=LATE_WAKE_TOLERANCE_CYCLES * config.cycle_s)
        if opts.drives_only:
            self._spawn(watch_loop_lag(self.host_lag, clock), "host-lag")
        self.drive_host = LockstepHost(self.machine_clock,
                                       [(d, self.bus.attach(n)) for n, d in self.drives.items()])
        t0_ns = self.machine_clock.now_ns()
        boots = {name: drive.boot(t0_ns) for name, drive in self.drives.items()}
        self.drive_host.start()
        for name, drive in self.drives.items():
            self.drive_host.emit(drive, boots[name])
        if opts.socketcand_port is not None:
            self.socketcand = SocketcandBridge(
                self.bus.attach(SOCKETCAND_PORT), clock, host=opts.socketcand_host,
                port=opts.socketcand_port, channel=opts.socketcand_channel,
                epoch_offset_s=self.epoch_offset_s)
            await self.socketcand.start()
            log.info("socketcand on %s:%d, bus %s", opts.socketcand_host, self.socketcand.port,
                     opts.socketcand_channel)
        if not opts.drives_only:
            self.master = MachineController(config, self.bus.attach(MASTER_PORT), self.machine_clock,
                                            master_node_id=MASTER_NODE_ID, phase=opts.master_phase)
            self.view = ControllerView(self.master)
            self.master.on_event.append(self._on_machine_event)
            mq = opts.mqtt
            if mq is not None and mq.enabled:
                tls = TlsOptions(mq.cafile, mq.certfile or None, mq.keyfile or None,
                                 mq.insecure) if mq.tls else None
                self.mqtt = MqttBridge(
                    self.view, host=mq.host, port=mq.port, machine_name=config.name,
                    rate_hz=mq.rate_hz, allow_commands=opts.allow_commands,
                    username=mq.username or None, password=mq.password or None, tls=tls,
                    client_id=mq.client_id or None, keepalive_s=mq.keepalive_s,
                    logger=logging.getLogger("servonet.mqtt"))
                self.mqtt.start()
            self._bring_up = loop.create_task(self._bring_up_machine(), name="bring-up")
        else:
            if opts.mqtt is not None and opts.mqtt.enabled:
                log.warning("--drives-only: no master, so no MQTT telemetry or commands")
            # ready once the drives have booted up (their power-on takes the reset node time):
            # an outside master's first SDO must find them listening
            while any(d.device.state is NmtState.INITIALISING for d in self.drives.values()):
                await self.machine_clock.sleep(0.01)
            self._ready_now()
            log.info("%s: %d drive(s) %s, no master (--drives-only)", READY_TEXT, len(self.drives),
                     ", ".join(f"{n}=node {d.node_id}" for n, d in self.drives.items()))
            self.ready.set()

    async def _bring_up_machine(self) -> None:
        m = self.master
        assert m is not None
        try:
            await m.boot()
            await m.enable()
            await m.home()
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the daemon keeps running (and reporting) with a faulted machine
            self.bring_up_error = exc
            log.error("bring-up failed: %s: %s", type(exc).__name__, exc)
            return
        self._ready_now()
        log.info("%s: machine %s %s, homed=%s, cycle %.0f us", READY_TEXT, self.config.name,
                 m.state.value, m.homed, self.config.cycle_s * 1e6)
        self.ready.set()

    def _ready_now(self) -> None:
        if self.options.faults:
            self._install_faults()
        if self.options.gc_interval_s > 0:
            _freeze_heap()
            self._spawn(self.collect_garbage(self.options.gc_interval_s), "gc")

    def _install_faults(self) -> None:
        """``--fault``: from now on on the bus. The times in the specs count from here on the
        machine's clock, as the machine's own timeouts do: a host stall, which the machine's time
        stands still over, moves them as it moves the machine."""
        _ports, node_names = fault_targets(self.config, drives_only=self.master is None)
        plan = resolve_names(self.options.faults, (p.name for p in self.bus.ports), node_names)
        assert self.machine_clock is not None
        self.faults = install_on_local_bus(plan, self.bus, self.machine_clock, seed=self.options.fault_seed,
                                           report=self._on_fault_injected)
        log.warning("fault injection on: %d rule(s), %d node fault(s), seed %d", len(plan.rules),
                    len(plan.node_faults), self.options.fault_seed)

    def _on_fault_injected(self, text: str, t_s: float, error_frame: bool) -> None:
        # Every injected fault is in the trace: an error frame (candump has no comment line)
        for trace in self.traces:
            trace.record(fault_marker(), t_s)
        if self.mqtt is not None:
            self.mqtt.post_event({"node": 0, "code": 0, "text": text, "t_s": t_s})
        self.faults_logged += 1
        if self.faults_logged <= 100 or self.faults_logged % 1000 == 0:
            log.warning("%s%s", text, "" if self.faults_logged < 100 else
                        f" ({self.faults_logged} injected faults so far; logging every 1000th)")

    async def collect_garbage(self, interval_s: float) -> None:
        """Collect cyclic garbage every ``interval_s``, in the half cycle after a cycle's work.

        A collection of the young generations costs about 1.5 ms per second of the daemon's
        allocations, so it runs often (0.1 s: ~0.15 ms, inside the half cycle the loop has
        after its work); the old generation (what survived, not frozen) every
        :data:`FULL_GC_INTERVAL_S`, which may cost one overrun.
        """
        n_full = max(1, round(FULL_GC_INTERVAL_S / interval_s))
        k = 0
        try:
            while True:
                await asyncio.sleep(interval_s)
                await self._after_cycle()
                k += 1
                gc.collect(2 if k % n_full == 0 else 1)
        finally:
            gc.enable()

    def _on_machine_event(self, event: dict[str, Any]) -> None:
        if self.mqtt is not None and event.get("fault"):
            message: MachineEvent = {"node": int(event.get("node", 0) or 0),
                                     "code": int(event.get("code", 0) or 0),
                                     "text": str(event["text"]), "t_s": float(event["t_s"])}
            self.mqtt.post_event(message)

    def _spawn(self, coro: Any, name: str) -> None:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        task.add_done_callback(_log_failure)
        self._tasks.append(task)

    # --- stop ----------------------------------------------------------------------------------
    async def stop(self) -> None:
        """Stop motion (quick stop to standstill), NMT stop, bridges, traces: in that order."""
        if self._bring_up is not None and not self._bring_up.done():
            self._bring_up.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._bring_up
        if self.view is not None:
            await self.view.cancel()
        if self.master is not None:
            await self._stop_motion(self.master)
            await self.master.shutdown()
            log.info("machine stopped: %d cycles, %d overruns, %d late TPDOs; NMT stop sent",
                     self.master.stats.cycles, self.master.stats.overruns,
                     self.master.stats.late_tpdos)
        if self.mqtt is not None:
            await self.mqtt.stop()
        if self.socketcand is not None:
            await self.socketcand.stop()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        # Let the drives see the NMT stop (it is delivered at once) before their hosts stop.
        if self.drive_host is not None:
            self.drive_host.stop()
        if self.uplink is not None:
            self.uplink.stop()
        for trace in self.traces:
            trace.close()

    async def _stop_motion(self, m: MachineController) -> None:
        """Bring a moving machine to rest, powered and holding, before ``shutdown``.

        ``MachineController.shutdown`` quick-stops every drive and waits only until none is in
        operation enabled, which a quick stop reaches at once while its ramp is still running;
        and a drive whose ramp has ended switches its power stage off (0x605A = 2), leaving a
        gantry's beam to push its carriages on until friction holds them. So a machine that is
        moving or homing is first stopped by the controller's own stop path (``fault``: the
        trajectory dropped, every drive on its quick-stop ramp 0x6085), then, once the ramps
        have ended, reset and enabled again holding where it stopped, until every axis stands
        still (:meth:`MachineController.wait_standstill`). Only then does ``shutdown`` switch the drives off
        and send NMT stop: the last TPDOs of the trace are of a machine at rest.
        """
        if not m.booted:
            return
        for ax in m.axes.values():
            ax.recording = False  # a drive ramping down is no following error
        if m.state in (MachineState.MOVING, MachineState.HOMING):
            m.fault("stop for shutdown")
            ramping = (PdsState.OPERATION_ENABLED, PdsState.QUICK_STOP_ACTIVE,
                       PdsState.FAULT_REACTION_ACTIVE)
            try:
                await m.wait_cycles(lambda: all(ax.state not in ramping for ax in m.axes.values()),
                                    2.0, "end of the quick-stop ramps")
                await m.reset()
            except (TimeoutError, MachineFault) as exc:
                log.warning("controlled stop: %s", exc)
                return
        if not all(ax.state is PdsState.OPERATION_ENABLED for ax in m.axes.values()):
            return
        try:
            await m.wait_standstill(2.0)
        except TimeoutError as exc:
            log.warning("%s", exc)

    # --- status ----------------------------------------------------------------------------------
    def status_rows(self) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = []
        if self.master is not None:
            for name, ax in self.master.axes.items():
                rows.append({"axis": name, "node": ax.node_id, "state": pds_name(ax.state),
                             "position_m": ax.position_m, "following_error_m": ax.last_following_error_m,
                             "homed": ax.homed})
        else:
            for name, drive in self.drives.items():
                rows.append({"axis": name, "node": drive.node_id, "state": pds_name(drive.state),
                             "position_m": drive.position_m(), "following_error_m": math.nan,
                             "homed": drive.homed})
        return rows

    def status_line(self) -> str:
        s = self.stats
        parts = []
        if self.master is not None:
            m = self.master
            parts.append(f"machine {m.state.value} homed={m.homed} cycles={m.stats.cycles} "
                         f"overruns={m.stats.overruns} late_tpdos={m.stats.late_tpdos}")
        for r in self.status_rows():
            parts.append(f"{r['axis']}[{r['state']}] {r['position_m'] * 1e3:.3f} mm "
                         f"fe {r['following_error_m'] * 1e6:.1f} um")
        if self.master is None:
            # an external master's SYNC: its own period (as measured), not the machine file's cycle
            parts.append(f"SYNC {s.median_period_s() * 1e3:.2f} ms, jitter p99 "
                         f"{s.jitter_s(nominal_s=s.median_period_s()) * 1e6:.0f} us"
                         if s.periods_s else "no SYNC")
            parts.append(self.host_lag.describe())
        else:
            parts.append(f"jitter p99 {s.jitter_s() * 1e6:.0f} us" if s.periods_s else "no SYNC")
        mc = self.machine_clock
        if mc is not None and mc.stalls:
            parts.append(f"host stalls {mc.stalls} ({mc.slipped_s * 1e3:.1f} ms slipped, "
                         f"longest {mc.max_stall_s * 1e3:.1f} ms)")
        parts.append(f"bus {s.frames_per_s:.0f} frames/s {s.bits_per_s / 1e3:.0f} kbit/s "
                     f"({100 * s.load:.1f} % of {s.bitrate // 1000} kbit/s)")
        if self.mqtt is not None:
            st = self.mqtt.stats
            parts.append(f"mqtt {'up' if self.mqtt.connected else 'down'} cmds={st.commands_received} "
                         f"replies={st.replies_published}")
        if self.socketcand is not None:
            parts.append(f"socketcand clients={len(self.socketcand.clients)}")
        return "; ".join(parts)

    def status_table(self) -> Any:
        from rich.table import Table

        s = self.stats
        title = self.config.name
        if self.master is not None:
            m = self.master
            title += f": {m.state.value}, homed={m.homed}, overruns {m.stats.overruns}"
        table = Table(title=title, caption=(
            f"SYNC jitter p99 {s.jitter_s() * 1e6:.0f} us over 1 s  |  bus {s.frames_per_s:.0f} frames/s, "
            f"{s.bits_per_s / 1e3:.0f} kbit/s = {100 * s.load:.1f} % of {s.bitrate // 1000} kbit/s"))
        for col, justify in (("axis", "left"), ("node", "right"), ("state", "left"),
                             ("position", "right"), ("following error", "right"), ("homed", "center")):
            table.add_column(col, justify=justify)  # type: ignore[arg-type]
        for r in self.status_rows():
            fe = r["following_error_m"]
            table.add_row(r["axis"], str(r["node"]), r["state"], f"{r['position_m'] * 1e3:9.3f} mm",
                          "-" if math.isnan(fe) else f"{fe * 1e6:8.1f} um", "yes" if r["homed"] else "no")
        return table

    async def _after_cycle(self) -> None:
        # The status is drawn right after a cycle's work, in the half cycle the loop has left
        # before the next SYNC, so that drawing it delays no SYNC.
        m = self.master
        if m is not None and m.booted and m.state is not MachineState.FAULT:
            with contextlib.suppress(TimeoutError):
                await m.wait_for_cycles(1)

    async def run_status_log(self, interval_s: float) -> None:
        while True:
            await asyncio.sleep(interval_s)
            await self._after_cycle()
            self.stats.sample_rates(self.clock.now())
            log.info("status: %s", self.status_line())

    async def run_status_live(self, live: Any, interval_s: float) -> None:
        while True:
            await asyncio.sleep(interval_s)
            await self._after_cycle()
            self.stats.sample_rates(self.clock.now())
            live.update(self.status_table(), refresh=True)


# ----------------------------------------------------------------------------------------------
# The process: logging, signals, exit code
# ----------------------------------------------------------------------------------------------
def _setup_logging(quiet: bool, console: Any) -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    if quiet or console is None:
        handler: logging.Handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    else:
        from rich.logging import RichHandler

        handler = RichHandler(console=console, show_path=False)
    root.addHandler(handler)
    root.setLevel(logging.INFO)


async def serve(config: MachineConfig, options: DaemonOptions) -> int:
    """Run the daemon until SIGINT or SIGTERM; return the exit code."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    daemon = Daemon(config, options)
    live = None
    if not options.quiet:
        from rich.console import Console
        from rich.live import Live

        console = Console(stderr=True)
        _setup_logging(False, console)
        live = Live(console=console, auto_refresh=False, transient=False)
        live.start()
    else:
        _setup_logging(True, None)
    try:
        await daemon.start()
        if live is not None:
            daemon._spawn(daemon.run_status_live(live, 1.0 / options.status_hz), "status")
        else:
            daemon._spawn(daemon.run_status_log(options.log_interval_s), "status")
        await stop.wait()
        log.info("signal received: stopping")
    finally:
        await daemon.stop()
        if live is not None:
            live.stop()
    log.info("servonet stopped")
    return 0


def with_mqtt_overrides(mqtt: MqttConfig, **overrides: Any) -> MqttConfig:
    """The config's ``[mqtt]`` with the CLI's values (None: not given); a host given enables it."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if "host" in given and "enabled" not in given:
        given["enabled"] = True
    return replace(mqtt, **given)

