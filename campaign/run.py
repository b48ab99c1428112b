"""One campaign run: the machine's motion on simulated time, faults on the CAN link layer, and
an observer outside the machine that records what a judge needs.

The session is ``servonet demo``'s (:func:`emulator.gantry_demo.run_gantry_demo`): boot,
configure, enable, home (and square the gantry), the figures reset, the ``--fault`` plan
installed on the bit-exact link (its times counting from there), the moves; then the machine
is held for the longest heartbeat consumer time (0x1016) and a little more, so that a fault late
in the motion still meets the supervision that must catch it, and, when it stopped, as long
past the latch, so that every drive has had the time to stop by itself (its own heartbeat
consumer of the master).

The observer (:class:`Observer`) sees what no node sees:

* on the bus, every transmission a sender had confirmed (its TX listener: acknowledged and
  without error, ISO 11898-1) against the frames each live receiver's software got at that
  instant: a confirmed frame that no receiver got is *lost*; one a live receiver missed is a
  *missed reception*. Either is *injected* when the link reported a silent drop (an RX overflow
  the fault language asked for) on that frame, otherwise *unexplained* -- a defect;
* the heartbeats each consumer received (CiA 301, 7.2.8.3.2: the master consumes every
  drive's, each drive the master's), and each axis's TPDO1 at the master, as the longest gap
  per pair and where it began;
* the controllers' error states (bus-off episodes);
* once a cycle, the plant's truth (position, velocity of each axis, in the master's homed
  frame), the drives' CiA 402 states and the master's set-points: the physical following
  error, the gantry's skew, the software limits, and each axis's stop.

A run from a snapshot: booting and homing take most of a run's time and are the same for every
run of a campaign (simulated time is deterministic). So each worker process homes a machine
once, keeps it pickled (cloudpickle: the drives' closures are part of the state), and starts
every run from a copy. ``tests/campaign`` checks that a run from the snapshot and a run homed
afresh give the same figures, bit for bit.
"""

from __future__ import annotations

import asyncio
import hashlib
import io
import json
import math
import os
import pickle
import struct
import time
import traceback
from collections import ChainMap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cloudpickle
import numpy as np

#: After the moves, the machine is held for the longest heartbeat consumer time of the machine
#: (150 ms at the master, 200 ms at the drives on the default gantry) plus this, s: a fault at
#: the end of the motion still meets the supervision that must catch it.
HOLD_MARGIN_S = 0.05
#: After a stop, the run goes on for the longest consumer time plus this past the latch, s: a
#: drive cut off from the master stops by its own heartbeat consumer, then ramps.
AFTER_STOP_MARGIN_S = 0.1
#: An axis slower than this is at rest, m/s.
AT_REST_M_S = 1e-3


# ----------------------------------------------------------------------------------------------
# the observer
# ----------------------------------------------------------------------------------------------
@dataclass
class AxisWatch:
    """One axis as the observer sees it (SI, the master's homed frame)."""

    name: str
    offset_m: float = 0.0  # plant frame - master frame, measured at rest after homing
    min_m: float = -math.inf
    max_m: float = math.inf
    quick_stop_m_s2: float = math.inf  # 0x6085 of the drive, in m/s^2
    window_m: float = math.inf  # 0x6065, the following-error window
    window_time_s: float = 0.0  # 0x6066, how long beyond it is a following error (CiA 402-2)
    over_window_since_s: float | None = None
    peak_physical_error_m: float = 0.0  # |set-point - truth| while moving, before any stop
    error_over_window_at_s: float | None = None
    beyond_limits_m: float = 0.0  # how far beyond its software limits the axis went
    stop_at_s: float | None = None  # its drive left OPERATION ENABLED
    stop_state: str = ""
    stop_velocity_m_s: float = 0.0
    stop_position_m: float = 0.0
    stop_drive_error_m: float = 0.0  # |the drive's position demand - its actual| when it began
    stop_travel_m: float = 0.0  # the largest distance from stop_position_m until at rest
    rest_at_s: float | None = None  # first at rest (|v| < 1 mm/s) after stop_at_s
    rest_position_m: float = 0.0
    # motion after that rest: a disabled drive (quick stop option 2: ramp, then disable) lets
    # the mechanics move, e.g. the racked gantry beam spring back; no brake is modelled
    drift_after_rest_m: float = 0.0
    final_velocity_m_s: float = 0.0
    final_state: str = ""
    last_position_m: float = 0.0
    last_velocity_m_s: float = 0.0


@dataclass
class Gap:
    """Heartbeats of ``producer`` as ``consumer`` received them."""

    consumer: str
    producer: str
    consumer_time_s: float
    last_s: float | None = None
    longest_s: float = 0.0
    longest_from_s: float | None = None
    #: "heartbeat" (0x1016's consumer time), or "tpdo": an axis's TPDO1 at the master, whose
    #: supervision (``[bus] missing_tpdo_cycles``) is the consumer time
    kind: str = "heartbeat"

    def seen(self, t_s: float) -> None:
        if self.last_s is not None and t_s - self.last_s > self.longest_s:
            self.longest_s, self.longest_from_s = t_s - self.last_s, self.last_s
        self.last_s = t_s

    def close(self, t_s: float) -> None:
        """The gap still open at the end of the run counts too."""
        if self.last_s is not None and t_s - self.last_s > self.longest_s:
            self.longest_s, self.longest_from_s = t_s - self.last_s, self.last_s


@dataclass
class Observation:
    """What the observer recorded after the faults were installed (times from then on, s)."""

    t0_s: float = 0.0
    confirmed: int = 0
    lost: int = 0
    lost_injected: int = 0
    missed: int = 0
    missed_injected: int = 0
    error_frames: int = 0
    bus_off: dict[str, int] = field(default_factory=dict)  # port -> episodes
    bus_off_first_s: float | None = None
    fault_events: int = 0
    latched_at_s: float | None = None
    latch_reason: str = ""
    peak_skew_m: float = 0.0
    skew_over_limit_at_s: float | None = None
    # the master could not transmit (killed, frozen, bus-off) when the first following error
    # beyond the window or the skew beyond its limit began: only the drives can stop the axes
    master_cut_off_at_onset: bool = False
    axes: dict[str, AxisWatch] = field(default_factory=dict)
    gaps: list[Gap] = field(default_factory=list)


class Observer:
    """Watches a :class:`emulator.bench.Bench` from outside (see the module text)."""

    def __init__(self, bench: Any) -> None:
        self.bench = bench
        self.obs = Observation()
        self.on = False  # recording (after the faults are installed)
        net = bench.net
        self._last_rx: dict[str, tuple[int, int]] = {}
        self._silent: tuple[int, str, int] | None = None
        self._hb_by_id: dict[tuple[str, int], Gap] = {}
        # when a port last became able to receive (revived, or out of bus-off): the link layer
        # takes a frame's receivers at its start of frame, so a port that came back during a
        # frame is not one of them (the longest base frame: 160 bit times with stuffing)
        self._live_since_ns: dict[str, int] = {}
        self._frame_ns = round(160 * net.bit_ns)
        net.add_monitor(self._on_bus_event)
        for port in net.ports:
            port.add_receiver(lambda msg, name=port.name: self._on_rx(name, msg))
            port.add_tx_listener(lambda msg, port=port: self._on_confirmed(port, msg))

    # --- set-up once the machine is configured -----------------------------------------------
    def watch_heartbeats(self) -> None:
        """The consumer/producer pairs from the consumers' own 0x1016 (CiA 301, 7.2.8.3.2)."""
        from fieldbus.cia301.heartbeat import split_consumer_entry

        b, m = self.bench, self.bench.master
        names = {d.node_id: n for n, d in b.drives.items()} | {m.master_node_id: "master"}
        consumers: list[tuple[str, Any]] = [("master", m._od)]  # the master's own consumer OD
        consumers += [(n, d.od) for n, d in b.drives.items()]
        for consumer, od in consumers:
            entry = od.find(0x1016, 0)
            for sub in range(1, int(entry.get()) + 1):
                node_id, time_ms = split_consumer_entry(int(od.get(0x1016, sub)))
                if node_id == 0 or time_ms == 0 or node_id not in names:
                    continue
                gap = Gap(consumer, names[node_id], time_ms / 1e3)
                self.obs.gaps.append(gap)
                self._hb_by_id[(consumer, 0x700 + node_id)] = gap
        # each axis's TPDO1 (0x180 + node ID, one every SYNC) as the master receives it
        supervision_s = b.config.bus.missing_tpdo_cycles * b.config.cycle_s
        for name, ax in m.axes.items():
            gap = Gap("master", name, supervision_s, kind="tpdo")
            self.obs.gaps.append(gap)
            self._hb_by_id[("master", 0x180 + ax.node_id)] = gap

    def start(self) -> None:
        """Recording starts (the faults are installed now); the axes' frames and limits."""
        b, m = self.bench, self.bench.master
        now = b.clock.now()
        keep = self.obs.gaps
        for g in keep:
            g.longest_s, g.longest_from_s = 0.0, None
        self.obs = Observation(t0_s=now, gaps=keep)
        for name, ax in m.axes.items():
            drive = b.drives[name]
            lim = ax.config.limits
            self.obs.axes[name] = AxisWatch(
                name, offset_m=b.truth_m(name) - ax.position_m,
                min_m=lim.position_min_m, max_m=lim.position_max_m,
                quick_stop_m_s2=float(drive.od.get(0x6085)) / ax.cpm,
                window_m=lim.following_error_window_m,
                window_time_s=float(drive.od.get(0x6066)) * 1e-3)
        m.on_event.append(self._on_master_event)
        self.on = True

    # --- the bus -------------------------------------------------------------------------------
    def _on_rx(self, port: str, msg: Any) -> None:
        now_ns = self.bench.clock.now_ns()
        self._last_rx[port] = (now_ns, msg.arbitration_id)
        gap = self._hb_by_id.get((port, msg.arbitration_id))
        if gap is not None:
            gap.seen(now_ns / 1e9)

    def _on_confirmed(self, sender: Any, msg: Any) -> None:
        if not self.on:
            return
        now_ns = self.bench.clock.now_ns()
        key = (now_ns, msg.arbitration_id)
        injected = self._silent == (now_ns, sender.name, msg.arbitration_id)
        got = missed = 0
        since = now_ns - self._frame_ns
        for p in self.bench.net.ports:
            if p is sender or not p.receiving or self._live_since_ns.get(p.name, -1) > since:
                continue
            if self._last_rx.get(p.name) == key:
                got += 1
            else:
                missed += 1
        o = self.obs
        o.confirmed += 1
        if missed:
            o.missed += missed
            o.missed_injected += missed if injected else 0
            if not got:
                o.lost += 1
                o.lost_injected += 1 if injected else 0

    def _on_bus_event(self, ev: Any) -> None:
        from fieldbus.can.confinement import ErrorState
        from fieldbus.can.link import BusEventKind

        kind = ev.kind
        if kind is BusEventKind.FRAME:
            return
        if kind is BusEventKind.FAULT and ev.message is not None:
            # the only fault event that carries the received copy: a silent drop at delivery
            self._silent = (self.bench.clock.now_ns(), ev.port, ev.message.arbitration_id)
        elif (kind is BusEventKind.FAULT and ev.text.startswith("node revived")) or \
                (kind is BusEventKind.STATE and ev.text.startswith(ErrorState.BUS_OFF.value)):
            self._live_since_ns[ev.port] = self.bench.clock.now_ns()
        if not self.on:
            return
        o = self.obs
        if kind is BusEventKind.ERROR_FRAME:
            o.error_frames += 1
        elif kind is BusEventKind.FAULT:
            o.fault_events += 1
        elif kind is BusEventKind.STATE and self.bench.net.port(ev.port).state is ErrorState.BUS_OFF:
            o.bus_off[ev.port] = o.bus_off.get(ev.port, 0) + 1
            if o.bus_off_first_s is None:
                o.bus_off_first_s = ev.t_s - o.t0_s

    def _on_master_event(self, ev: Mapping[str, Any]) -> None:
        if ev.get("fault") and self.obs.latched_at_s is None:
            self.obs.latched_at_s = float(ev["t_s"]) - self.obs.t0_s
            self.obs.latch_reason = str(ev["text"]).removeprefix("FAULT: ")

    # --- the plant, once a cycle ----------------------------------------------------------------
    async def sample(self) -> None:
        """Once a cycle, at 0.9 of it (after the master's step), until cancelled."""
        from drives.cia402.state_machine import PdsState
        from master.commands import MachineState

        b, m = self.bench, self.bench.master
        clock = b.clock
        cycle_ns = round(m.cycle_s * 1e9)
        t_ns = clock.now_ns() - clock.now_ns() % cycle_ns + round(0.9 * cycle_ns)
        g = b.config.gantry
        pair = (g.axes[0], g.axes[1]) if g is not None else None
        # the master knows each carriage to one encoder count: a skew beyond the limit by less
        # than the two counts is quantisation it cannot see (as the software limits' one count,
        # campaign.judge.LIMIT_SLACK_M)
        max_skew = g.max_skew_m + sum(1.0 / m.axes[n].cpm for n in g.axes) if g is not None else math.inf
        # the set-point of the last cycle is the one in force at this cycle's SYNC, where the
        # drives sampled (as the master's own following error, master.axis.Axis.account)
        previous: dict[str, float | None] = {name: None for name in self.obs.axes}
        while True:
            await clock.sleep_until_ns(t_ns)
            t_ns += cycle_ns
            t_s = clock.now() - self.obs.t0_s
            moving = m.state is MachineState.MOVING
            pos: dict[str, float] = {}
            for name, w in self.obs.axes.items():
                truth = b.drives[name].sim.truth()
                p = truth.motor_position_m - w.offset_m
                v = truth.motor_velocity_m_s
                pos[name] = p
                w.last_position_m, w.last_velocity_m_s = p, v
                ax = m.axes[name]
                target = previous[name]
                if moving and target is not None:
                    err = abs(target - p)
                    w.peak_physical_error_m = max(w.peak_physical_error_m, err)
                    if err <= w.window_m:
                        w.over_window_since_s = None
                    elif w.over_window_since_s is None:
                        w.over_window_since_s = t_s
                    # beyond the window for longer than 0x6066: a following error, whose onset
                    # is when it left the window
                    if w.over_window_since_s is not None and w.error_over_window_at_s is None \
                            and t_s - w.over_window_since_s >= w.window_time_s:
                        w.error_over_window_at_s = w.over_window_since_s
                        self._note_master_at_onset()
                else:
                    w.over_window_since_s = None
                previous[name] = ax.target_m if moving else None
                w.beyond_limits_m = max(w.beyond_limits_m, w.min_m - p, p - w.max_m)
                state = b.drives[name].sm.state
                if w.stop_at_s is None and state is not PdsState.OPERATION_ENABLED:
                    w.stop_at_s, w.stop_state = t_s, state.name
                    w.stop_velocity_m_s, w.stop_position_m = v, p
                    act = getattr(b.drives[name], "actuals", None)
                    if act is not None:
                        w.stop_drive_error_m = abs(act.position_demand_m - act.position_m)
                elif w.stop_at_s is not None and w.rest_at_s is None:
                    w.stop_travel_m = max(w.stop_travel_m, abs(p - w.stop_position_m))
                    if abs(v) < AT_REST_M_S:
                        w.rest_at_s, w.rest_position_m = t_s, p
                elif w.rest_at_s is not None:
                    w.drift_after_rest_m = max(w.drift_after_rest_m, abs(p - w.rest_position_m))
                w.final_velocity_m_s, w.final_state = v, state.name
            if pair is not None:
                skew = abs(pos[pair[0]] - pos[pair[1]])
                self.obs.peak_skew_m = max(self.obs.peak_skew_m, skew)
                if skew > max_skew and self.obs.skew_over_limit_at_s is None:
                    self.obs.skew_over_limit_at_s = t_s
                    self._note_master_at_onset()

    def _note_master_at_onset(self) -> None:
        from fieldbus.can.confinement import ErrorState

        o = self.obs
        first = sum(w.error_over_window_at_s is not None for w in o.axes.values()) \
            + (o.skew_over_limit_at_s is not None)
        if first == 1:
            port = self.bench.net.port("master")
            o.master_cut_off_at_onset = port.killed or port.frozen or port.state is ErrorState.BUS_OFF

    def finish(self) -> Observation:
        now = self.bench.clock.now()
        for g in self.obs.gaps:
            g.close(now)
        self.on = False
        return self.obs


# ----------------------------------------------------------------------------------------------
# the homed machine, once per worker process
# ----------------------------------------------------------------------------------------------
def _fresh_event(is_set: bool) -> asyncio.Event:
    ev = asyncio.Event()
    if is_set:
        ev.set()
    return ev


def _view(base: np.ndarray, dtype: np.dtype, shape: tuple[int, ...], strides: tuple[int, ...],
          offset: int) -> np.ndarray:
    return np.ndarray(shape, dtype, buffer=base, offset=offset, strides=strides)


class _SnapshotPickler(cloudpickle.Pickler):
    """cloudpickle, plus what a bench holds that pickle would not restore as it was:

    * a numpy view is pickled as a view of its base (pickle copies each array on its own, and
      the gantry's members work on views into the machine's one state vector: copies would
      cut the beam in three);
    * a ``struct.Struct`` (the PDO codecs) is rebuilt from its format;
    * an ``asyncio.Event`` bound to the event loop of the run that made it becomes a fresh one
      (the next run has its own loop).
    """

    dispatch_table = ChainMap({
        struct.Struct: lambda s: (struct.Struct, (s.format,)),
        asyncio.Event: lambda e: (_fresh_event, (e.is_set(),)),
    }, cloudpickle.Pickler.dispatch_table)

    def reducer_override(self, obj: Any) -> Any:
        if type(obj) is np.ndarray and isinstance(obj.base, np.ndarray) \
                and obj.base.flags.c_contiguous and obj.dtype.hasobject is False:
            base = obj.base
            offset = obj.__array_interface__["data"][0] - base.__array_interface__["data"][0]
            return _view, (base, obj.dtype, obj.shape, obj.strides, offset)
        return super().reducer_override(obj)


def snapshot(obj: Any) -> bytes:
    buf = io.BytesIO()
    _SnapshotPickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


_HOMED: dict[str, bytes] = {}


def config_key(data: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def parse_machine(data: Mapping[str, Any], source: str = "") -> Any:
    from emulator.machine_file import parse_machine as parse

    return parse(dict(data), source)


def homed_bench(data: Mapping[str, Any], source: str = "", *,
                use_snapshot: bool = True) -> tuple[Any, Observer]:
    """The machine of ``data`` (a parsed machine file), booted, enabled, homed and squared, its
    figures reset, and the :class:`Observer` attached to it; from this process's snapshot when
    there is one."""
    key = config_key(data)
    if use_snapshot and key in _HOMED:
        return pickle.loads(_HOMED[key])
    from emulator.bench import make_bench

    bench = make_bench(parse_machine(data, source))
    observer = Observer(bench)
    m = bench.master

    async def home() -> None:
        await m.boot()
        observer.watch_heartbeats()  # configured by the boot: from the first heartbeat on
        await m.enable()
        await m.home()
        m.reset_figures()

    bench.run(home())
    if use_snapshot:
        _HOMED[key] = snapshot((bench, observer))
        return pickle.loads(_HOMED[key])
    return bench, observer


def warm_up(data: Mapping[str, Any], source: str = "") -> int:
    """Home the machine of ``data`` in this process (``Client.run`` on every worker, before a
    timed campaign): the emulator imported, its kernels compiled, the snapshot made."""
    homed_bench(data, source)
    return os.getpid()


# ----------------------------------------------------------------------------------------------
# one run
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """One run: the machine file (parsed TOML), its fault specs and their seed, the moves."""

    run: int
    machine: Mapping[str, Any]
    source: str = ""
    specs: tuple[str, ...] = ()
    fault_seed: int = 0
    moves: tuple[Mapping[str, float], ...] = ()
    hold_s: float | None = None  # None: the longest consumer time + HOLD_MARGIN_S
    use_snapshot: bool = True


def run_motion(spec: RunSpec) -> tuple[dict[str, Any], Observation]:
    """The run: the demo's figures (``fault`` when the machine stopped) and the observation."""
    from emulator.gantry_demo import DEMO_MOVES
    from fieldbus.can.link import SimCanNetwork
    from fieldbus.faults.link import install_on_link
    from fieldbus.faults.spec import parse_faults, resolve_names
    from master.commands import CommandError, MachineState
    from master.machine import MachineFault

    plan = parse_faults(spec.specs)
    bench, observer = homed_bench(spec.machine, spec.source, use_snapshot=spec.use_snapshot)
    m = bench.master
    moves = spec.moves or DEMO_MOVES
    if plan and not isinstance(bench.net, SimCanNetwork):
        raise ValueError("fault campaigns act on the CAN link layer; this machine's bus is "
                         f"{bench.config.bus.kind!r}")

    moves_end: list[float | None] = [None]

    async def session() -> None:
        clock = bench.clock
        observer.start()
        if plan:
            names = {d.node_id: n for n, d in bench.drives.items()} | {m.master_node_id: "master"}
            install_on_link(resolve_names(plan, (p.name for p in bench.net.ports), names),
                            bench.net, seed=spec.fault_seed)
        sampler = asyncio.ensure_future(observer.sample())
        supervision_s = max((g.consumer_time_s for g in observer.obs.gaps if g.kind == "heartbeat"),
                            default=0.2)
        try:
            for targets in moves:
                await m.move(dict(targets))
            moves_end[0] = clock.now()
            await clock.sleep(spec.hold_s if spec.hold_s is not None else supervision_s + HOLD_MARGIN_S)
        except (MachineFault, CommandError):
            pass  # stopped in FAULT (a move refused: the fault came between two moves)
        if m.state is MachineState.FAULT:
            latched = observer.obs.latched_at_s or 0.0
            rest = observer.obs.t0_s + latched + supervision_s + AFTER_STOP_MARGIN_S - clock.now()
            if rest > 0:
                await clock.sleep(rest)
        sampler.cancel()
        try:
            await sampler
        except asyncio.CancelledError:
            pass

    bench.run(session())
    obs = observer.finish()
    figures = m.figures()
    figures["motion_s"] = bench.clock.now() - obs.t0_s
    # the moves alone (None when a fault ended them): the window a campaign draws fault times in
    figures["moves_s"] = None if moves_end[0] is None else moves_end[0] - obs.t0_s
    figures["late_tpdos"] = m.stats.late_tpdos
    figures["bus_load"] = bench.net.bus_load()
    # frames the nodes' software sent into a full TX queue (emulator.bench.TX_QUEUE_FRAMES): a
    # frozen or bus-off node's backlog, refused as a real controller's driver refuses it
    figures["tx_queue_drops"] = sum(p.tx_overflows for p in bench.net.ports) \
        if isinstance(bench.net, SimCanNetwork) else 0
    if m.fault_reason:
        figures["fault"] = m.fault_reason
    return figures, obs


def execute(task: Mapping[str, Any]) -> dict[str, Any]:
    """A task on a worker: the run, judged, as one row of the table; a run that raises is a row
    too, with its error and traceback (the campaign goes on)."""
    from campaign.judge import Limits, judge

    t_wall = time.perf_counter()
    spec: RunSpec = task["spec"]
    row: dict[str, Any] = {"run": spec.run, **task.get("columns", {}),
                           "faults": " ".join(spec.specs), "fault_seed": spec.fault_seed}
    try:
        figures, obs = run_motion(spec)
        limits: Limits | None = task.get("limits")
        row.update(flat_figures(figures))
        row.update(judge(figures, obs, limits, float(spec.machine.get("cycle_s", 0.001))).row())
        row["error"], row["traceback"] = "", ""
    except Exception as exc:  # a run that raises is recorded, not lost
        row.update({"verdict": "error", "unsafe": False, "error": f"{type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc()})
    row["_wall_s"] = time.perf_counter() - t_wall  # host-dependent: kept out of the table
    return row


def flat_figures(figures: Mapping[str, Any]) -> dict[str, Any]:
    """The demo's figures as flat columns (``following_error_peak_m.X1``, ...)."""
    out: dict[str, Any] = {}
    for key, value in figures.items():
        if isinstance(value, Mapping):
            for k, v in value.items():
                out[f"{key}.{k}"] = v
        else:
            out[key] = value
    out.setdefault("fault", "")
    return out


def moves_from_text(texts: Sequence[str]) -> tuple[dict[str, float], ...]:
    """``--move X1=0.1,Y=0.05`` (metres) as the master's move targets, in order."""
    moves = []
    for text in texts:
        targets: dict[str, float] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            name, eq, value = part.partition("=")
            try:
                if not eq:
                    raise ValueError
                targets[name.strip()] = float(value)
            except ValueError:
                raise ValueError(f"--move {text!r}: {part!r} is not AXIS=METRES") from None
        if not targets:
            raise ValueError(f"--move {text!r}: no target")
        moves.append(targets)
    return tuple(moves)
