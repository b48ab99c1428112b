"""The drive's cyclic fast path: a SYNC, an RPDO and a csp cycle in the steady regime.

Once a network runs (NMT operational, PDOs mapped, the drive enabled in cyclic synchronous
position), every cycle of a drive is the same sequence: an RPDO received and buffered, then a
SYNC that ends the drive's cycle (the loops and the plant advanced to it, the actual values
published into the OD), locks the cycle grid to it, applies the buffered RPDO and packs the
TPDOs. The full path (:meth:`drives.node.DriveNode.on_frame`, the CiA 301 device's dispatch,
its event lists, the services' hooks) spends most of its time finding out, for every frame,
that this is the case. Here it is found out once per frame by a few comparisons against what
was true when the path was set up (the routing sets of the device are kept as new objects when
they change, never changed in place, so their identity says they are the same), and the work
is done without the generic layers in between: the SYNC without its event object, the csp
cycle with the kernel called on the command array directly and the actual values published
from the kernel's outputs, without an ``Actuals`` record unless something asks for it.

The steady SYNC itself is one compiled call (:class:`CompiledSync`, ``drives.cyclic_kernel``): the
cycle, the lock to the SYNC, the RPDOs applied and the TPDOs packed, on the drive's process image
(``fieldbus.cia301.image``: the objects the cycle and the PDOs touch, held in one int64 array
that the compiled code reads and writes), so that what is left in Python per SYNC is the checks
that the case is still the steady one and the TPDO frames themselves. Behind an EtherCAT ESC
(:class:`EscCompiledSync`) the same call takes the ESC's cycle: the outputs of its SM2 buffer
applied as the RPDO payload, the inputs packed for its SM3 buffer. In cyclic synchronous torque
(the up-axis's drives, which run only their current loop) the cycle's plant stays in Python, the
torque command loaded and the sim's own advance run (the kernel's cycle, or the up-axis's coupled
mechanics stepped with it), and the call does the rest: the actual values, the statusword, the
lock, the RPDOs and the TPDOs.

Anything that is not the steady case (an SDO, NMT, a heartbeat, an event left in a service, a
fault found, a remap, a stop ramp, another mode, a SYNC out of its length, a cycle that is not
whole) is handed to the full path, which stays the reference: the fast path is an
optimisation, not a second model, and ``tests/drives/test_cyclic_fast_path.py`` holds the
frames on the bus, their data and instants, the plant state and the figures bit-identical to
the full path's (``DriveNode.cyclic_fast_path = False``), on both buses, with a fault and with
a PDO remapped in mid-run.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import can
import numpy as np

from drives import cyclic_kernel as CK
from drives.axis_sim import LoopMode, ServoAxisSim
from drives.machine_sim import CoupledDrives
from drives.plant import kernel as K
from fieldbus.cia301.abort import SdoAbortError
from fieldbus.cia301.device import _EMCY_FIRST, _EMCY_LAST, _HEARTBEAT_FIRST, _HEARTBEAT_LAST
from fieldbus.cia301.image import RebuiltOnUnpickle
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.pdo import TransmissionType
from fieldbus.cia301.sync import SyncReceived
from fieldbus.cia402.modes import ModesOfOperation
from fieldbus.cia402.pds import PdsState

if TYPE_CHECKING:
    from drives.node import DriveNode
    from fieldbus.cia301.emcy import EmcyCode, ErrorRegister
    from fieldbus.cia301.pdo_map import PdoMap
    from fieldbus.ethercat.slave import CycleOffer

_OPERATIONAL = NmtState.OPERATIONAL
_ENABLED = PdsState.OPERATION_ENABLED
#: 0x6065 following error window: this value switches the check off (CiA 402-2).
_FE_OFF = 0xFFFFFFFF
_NS_PER_S = 1_000_000_000
_POSITION_MODE = float(K.MODE_POSITION)


class CyclicPath:
    """The fast path of one drive, set up from what the device routes by (see the module doc).

    Built lazily by the node and rebuilt whenever one of the routing objects it was built
    from is replaced (:meth:`current`): the PDO dispatch (a remap, NMT entering operational),
    the acceptance filter (0x1005, 0x1200, consume_emcy), the SYNC objects 0x1005 and 0x1019.
    """

    def __init__(self, node: DriveNode) -> None:
        device = node.device
        self.node = node
        pdo = device.pdo
        sync = device.sync
        objects = sync._objects
        objects.cob_id()  # (resolves the variables the consumer reads lazily)
        objects.overflow()
        if device._acceptance is None:
            # The routing's identity is what says the path is current; a transport that hands
            # the device only its own frames (the EtherCAT node host) never asks the filter,
            # so the set is built here, as the first accepts() would.
            try:
                device._build_acceptance()
            except SdoAbortError:
                pass  # no set: the path is never current, every frame takes the full path
        self.rpdo_ids = pdo.rpdo_ids
        self.acceptance = device._acceptance
        self.cob_var, self.overflow_var = objects._cob, objects._overflow
        self.cob_value = self.cob_var.value if self.cob_var is not None else None
        self.overflow_value = self.overflow_var.value if self.overflow_var is not None else None
        ok = self.cob_var is not None and self.cob_var.read_hook is None \
            and (self.overflow_var is None or self.overflow_var.read_hook is None)
        sync_id = sync.can_id if ok else -1
        cob = int(self.cob_value) if ok and self.cob_value is not None else 0
        # A SYNC on an extended ID, or one the device would route elsewhere first (NMT, an RPDO,
        # the SDO server, a heartbeat, or an EMCY the device consumes), takes the full path.
        if (cob & (1 << 29)) or sync_id == 0 or sync_id in self.rpdo_ids or sync_id == device._sdo_rx_cob \
                or _HEARTBEAT_FIRST <= sync_id <= _HEARTBEAT_LAST \
                or (device._consume_emcy and _EMCY_FIRST <= sync_id <= _EMCY_LAST):
            sync_id = -1
        #: The SYNC's CAN-ID, or -1: every SYNC takes the full path.
        self.sync_id = sync_id
        self.sync_length = 1 if ok and self.overflow_value is not None and int(self.overflow_value) >= 2 else 0
        self.rpdos = dict(pdo._rpdo_by_id)
        self.sync_hooks = device._sync_hooks
        self.image_generation = node.image.generation
        #: The mode of operation the path was built in: the SYNC is compiled for csp alone, and
        #: the objects a compiled SYNC binds to the image cost the Python path of another mode
        #: (the up-axis's cst drives behind their ESCs) more than they save it.
        self.mode = node.mode
        #: The SYNC compiled (drives.cyclic_kernel.csp_sync), or None: not in csp or cst, or
        #: this mapping is not one it packs (every SYNC takes the Python steps below).
        self.compiled = CompiledSync.build(self) if sync_id >= 0 and node.mode in _COMPILED_MODES else None

    def invalidate(self) -> None:
        """Built from what is no longer so (an ESC's maps): the next frame builds the path again."""
        self.image_generation = -1

    def current(self) -> bool:
        """Still built from the device's routing as it is now (which has an acceptance set)."""
        device = self.node.device
        return (self.acceptance is not None and device.pdo.rpdo_ids is self.rpdo_ids and device._acceptance is self.acceptance
                and (self.cob_var is None or self.cob_var.value == self.cob_value)
                and (self.overflow_var is None or self.overflow_var.value == self.overflow_value)
                and self.node.image.generation == self.image_generation and self.node.mode == self.mode)

    # --- frames (the node asked current() first) ------------------------------------------------
    def on_sync(self, msg: can.Message, now_ns: int) -> list[can.Message] | None:
        """:meth:`DriveNode.on_frame` for a SYNC in the steady regime; None: take the full path."""
        node = self.node
        device = node.device
        nmt = device.nmt
        if (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or not node._booted
                or not device._booted or nmt.state is not _OPERATIONAL or len(msg.data) != self.sync_length
                or device._events_pending() or device.app_events or node._outbox):
            return None
        node._event_ns = now_ns
        compiled = self.compiled
        done = compiled.sync(msg, now_ns, self.sync_length) if compiled is not None else None
        if done is not None and done is not _CYCLE_DONE:
            return done
        if done is _CYCLE_DONE or now_ns - node.t_ns >= node.cycle_ns:
            if done is None:
                node.advance_to(now_ns)
            # (done: the compiled cycle ended out of its plain case, its end ran in Python)
            out = node._take_outbox()
            if device._events_pending() or nmt.state is not _OPERATIONAL:
                # the cycle left work for the device: its own dispatch from here, as the full path
                out += device.on_frame(msg, now_ns)
                return _tail(node, out)
        else:
            out = []
        return self._sync_steps(msg, now_ns, out)

    def _sync_steps(self, msg: can.Message, now_ns: int, out: list[can.Message], *,
                    hooks: bool = True) -> list[can.Message]:
        """The SYNC after the cycle it ended: the consumer, the hooks (unless run already), the PDOs."""
        node = self.node
        device = node.device
        sync = device.sync
        # SyncConsumer.on_frame and the device's handling of its event, without the event
        sync._last_sync_ns = now_ns
        sync._lost = False
        counter = msg.data[0] if self.sync_length else None
        if hooks:
            for hook in self.sync_hooks:
                hook(counter, now_ns)
        # (PDOs are allowed in operational; a hook does not change the NMT state)
        out += device.pdo.on_sync(counter, now_ns)
        if device._events_pending():
            out += device._handle_events(now_ns)
        # (the full path's SyncReceived would be in app_events here: _react passes it by)
        return _tail(node, out)

    def on_rpdo(self, msg: can.Message, now_ns: int) -> list[can.Message] | None:
        """:meth:`DriveNode.on_frame` for an RPDO within the drive's cycle; None: the full path."""
        node = self.node
        device = node.device
        rpdo = self.rpdos.get(msg.arbitration_id)
        if (rpdo is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame
                or not node._booted or not device._booted or device.nmt.state is not _OPERATIONAL
                or now_ns - node.t_ns >= node.cycle_ns):
            return None
        node._event_ns = now_ns
        rpdo.receive(msg.data, now_ns)
        out = device._handle_events(now_ns) if device._events_pending() else []
        return _tail(node, out)


#: CompiledSync.sync: the cycle ran, ended in Python; the SYNC's own steps are left
_CYCLE_DONE: list[can.Message] = []


class CompiledSync(RebuiltOnUnpickle):
    """A SYNC of the steady regime in one compiled call (:func:`drives.cyclic_kernel.csp_sync`).

    The cycle the SYNC ends, the lock to it, the synchronous RPDOs applied and the synchronous
    TPDOs packed: what :meth:`CyclicPath.on_sync` does in Python, on the drive's process image
    (the ``S_*`` objects and every object the PDOs map, bound to ``node.image``). Built with the
    path, for a mapping it can pack: byte-aligned integer objects, RPDO objects whose only hooks
    are the drive's controlword and csp target hooks, TPDOs sent by the SYNC or on request.
    Each call checks what the build assumed and may have changed since (the maps, the hook
    lists, the regime); anything else is handed back (None) before anything is done. Built for
    the mode of operation the path is (csp or cst: a cst cycle's plant runs in Python first,
    :meth:`_plant`, and the call takes it as a coupled member's, ``CYCLE_PLANT_DONE``).
    """

    _rebuilt = ("tx_payloads",)

    def __init__(self, path: CyclicPath, rpdos: list, tpdos: list, rx_rows: list[list[int]],
                 tx_rows: list[list[int]], hook_lists: list[tuple[list, int]],
                 controlword: tuple[int, int, int] | None, *, tx_bytes: int = 0) -> None:
        self.path = path
        node = self.node = path.node
        #: the mode of operation it is built for (csp or cst: CyclicPath.mode)
        self.mode = path.mode
        self.cst = path.mode == _CST_MODE
        self.rpdos = rpdos
        self.tpdos = tpdos
        self.rx_map = np.array(rx_rows, dtype=np.int64).reshape(len(rx_rows), CK.N_MAP)
        self.tx_map = np.array(tx_rows, dtype=np.int64).reshape(len(tx_rows), CK.N_MAP)
        self.tx = np.zeros(max(8 * max(1, len(tpdos)), tx_bytes), dtype=np.uint8)
        self._rebuild()
        self.rx_lengths = [p.map.byte_length for p in rpdos]
        self.rx_blank = [bytes(n) for n in self.rx_lengths]
        self.hook_lists = [hooks for hooks, _ in hook_lists]
        self.hook_counts = [n for _, n in hook_lists]
        #: the mapped controlword: its RPDO's bit in the payload's presence mask, its byte
        #: offset in the payloads joined and its length
        self.controlword = controlword
        #: the node's state the compiled call leaves (drives.cyclic_kernel I_*, F_* slots)
        self.ints = CK.new_ints()
        self.floats = CK.new_floats()
        sim = self.sim = node.sim
        # the arguments fixed for the drive (the scales: DriveNode reads its factor group once,
        # as floats, the compiled call's types), bound once
        self.call = functools.partial(
            CK.csp_sync, node.image.values, self.ints, self.floats, sim._x, sim._rng,
            sim._pp, sim._pd, sim._cmd, sim._out, sim._no_trace, self.rx_map, self.tx, self.tx_map,
            float(node.cpm), float(node._n_per_mille), float(node._rated_current_a),
            sim._cpm_load, sim._i2t_budget)

    def _rebuild(self) -> None:
        #: each synchronous TPDO with its payload's bytes in ``tx`` (views: made again when the
        #: object is unpickled, as a pickled memoryview would come back a copy)
        self.tx_payloads = [(p, self.tx.data[8 * j:8 * j + p.map.byte_length]) for j, p in enumerate(self.tpdos)]


    @classmethod
    def build(cls, path: CyclicPath) -> CompiledSync | None:
        node = path.node
        if not isinstance(node.sim, ServoAxisSim):
            return None
        offer = node.esc_offer
        if offer is None and not node.device.pdo.sync_tpdo_frames:
            return None  # (no TPDO frames, and no ESC to take the inputs packed)
        image = node.image
        if [image.bind(v) for v in node._cycle_objects()] != list(range(CK.N_CYCLE_SLOTS)):
            return None
        device = node.device
        hooks = device._sync_hooks
        if len(hooks) != 1 or hooks[0] != node._on_sync:
            return None
        hook_lists: list[tuple[list, int]] = [(hooks, 1)]
        if offer is not None:
            return EscCompiledSync.build_behind(path, offer, hook_lists)
        pdo = device.pdo
        rpdos, tpdos = list(pdo._sync_rpdos), list(pdo._sync_tpdos)
        for rpdo in rpdos:
            if rpdo.callbacks:
                return None
            hook_lists.append((rpdo.callbacks, 0))
        rx = _rx_rows(node, [(k, rpdo.map) for k, rpdo in enumerate(rpdos)], hook_lists)
        if rx is None:
            return None
        for tpdo in tpdos:
            tt = tpdo.transmission_type
            if not (tt <= 240 or tt == TransmissionType.RTR_SYNC):
                return None
        tx_rows = _tx_rows(node, [(j, tpdo.map, 0) for j, tpdo in enumerate(tpdos)])
        if tx_rows is None:
            return None
        # (binding may have taken objects in: the path is current with this generation)
        return cls(path, rpdos, tpdos, rx[0], tx_rows, hook_lists, rx[1])

    def _rx(self) -> tuple[bytes, int] | None:
        """The synchronous RPDOs' payloads joined (a blank for one not received) and the mask of
        those received; None: nothing to be done compiled."""
        rpdos = self.rpdos
        present = 0
        if len(rpdos) == 1:
            rx = rpdos[0].buffered
            if rx is None:
                return self.rx_blank[0], 0
            return rx, 1
        parts = []
        for k, rpdo in enumerate(rpdos):
            buffered = rpdo.buffered
            if buffered is None:
                parts.append(self.rx_blank[k])
            else:
                parts.append(buffered[:self.rx_lengths[k]])
                present |= 1 << k
        return b"".join(parts), present

    def _delivered(self, msg: can.Message, now_ns: int, sync_length: int) -> list[can.Message]:
        """After the compiled SYNC: the RPDOs taken, the synchronous TPDOs' frames."""
        for rpdo in self.rpdos:
            rpdo.buffered = None
        out: list[can.Message] = []
        if self.tpdos and self.node.device.pdo.sync_tpdo_frames:
            counter = msg.data[0] if sync_length else None
            for tpdo, payload in self.tx_payloads:
                tpdo.on_sync(counter, now_ns, out, bytes(payload))
        return out

    def sync(self, msg: can.Message, now_ns: int, sync_length: int) -> list[can.Message] | None:
        """The SYNC's frames; None: nothing done (the caller's steps); _CYCLE_DONE: the cycle
        ran and ended in Python, the SYNC's own steps are the caller's."""
        node = self.node
        t_ns, cycle_ns = node.t_ns, node.cycle_ns
        elapsed_ns = now_ns - t_ns
        if not 0 <= elapsed_ns < 2 * cycle_ns:
            return None
        sm = node.sm
        sim = node.sim
        if sm.stop_action is not None or node.mode != self.mode or sm.state is not _ENABLED \
                or not node.cyclic_fast_path or sim is not self.sim:
            return None
        member = node.machine is not None
        if member and self.cst:
            return None  # (a coupled mechanism's member in cst: its machine's Python cycle)
        step_ns = node.step_ns
        due, last_sync = node._sync_due_ns, node._last_sync_ns
        # The cycle the SYNC ends, as CyclicPath.on_sync and DriveNode._on_sync run it: a whole
        # one that is due, or else the whole plant steps up to the SYNC (none if the drive's
        # cycle ended at its deadline before it, or if the SYNC is late by less than a step).
        if elapsed_ns >= cycle_ns:
            dt_ns = cycle_ns
            t_end = t_ns + cycle_ns
            late = last_sync is not None and t_end == due and 0 <= now_ns - due < step_ns
            if not late and now_ns - t_end >= step_ns:
                return None  # a part cycle after the whole one
        else:
            late = last_sync is not None and t_ns == due and 0 <= now_ns - due < step_ns
            dt_ns = 0 if late else elapsed_ns // step_ns * step_ns
        if dt_ns and not member and not self.cst and not _plain_standalone(node):
            return None
        payload = self._rx()
        if payload is None:
            return None
        rx, present = payload
        controlword = self.controlword
        if controlword is not None:
            cw = node._v_controlword.value
            if not (cw == node._prev_cw and sm.state is node._state_after_cw):
                return None  # the controlword hook would act
            k, at, n = controlword
            if (present >> k) & 1 and int.from_bytes(rx[at:at + n], "little") != cw:
                return None  # a new controlword: its hook acts
        # (hooks added since the build; a PDO remapped or retyped rebuilds the device's dispatch,
        # and with it the path: Rpdo/Tpdo._on_record_changed, PdoService.reset)
        if list(map(len, self.hook_lists)) != self.hook_counts:
            return None
        # (every check made: from here a member's cycle is done, compiled or not)
        plant = self._plant(dt_ns) if dt_ns else (CK.CYCLE_NONE, [], 0.0)
        if plant is None:
            return None
        kind, ints, floats = self._run(rx, present, now_ns, dt_ns, late, True, *plant)
        if kind == CK.EXCEPTIONAL:
            if dt_ns == cycle_ns:
                return _CYCLE_DONE
            # the part cycle DriveNode._on_sync runs before it locks: its lock, then the SYNC's
            # steps after the hook
            node.t_ns = now_ns
            sim.lock_loops_to_now()
            node._sync_due_ns = -1 if last_sync is None else 2 * now_ns - last_sync
            node._last_sync_ns = now_ns
            return self.path._sync_steps(msg, now_ns, [], hooks=False)
        (_, _, t_after, prev_target, prev_target_ns, sync_due, sync_last, wrote_target) = ints
        rate = floats[CK.F_RATE]
        node.t_ns = t_after
        node._sync_due_ns = sync_due
        node._last_sync_ns = None if sync_last < 0 else sync_last
        if wrote_target:
            node._csp_prev_target = prev_target
            node._csp_prev_target_ns = prev_target_ns
            node._csp_rate_m_s = rate
        device = node.device
        sync = device.sync
        sync._last_sync_ns = now_ns
        sync._lost = False
        out = self._delivered(msg, now_ns, sync_length)
        # (no service was handed a frame, and no RPDO value was refused: no event is pending)
        if device.app_events or node._outbox:
            return _tail(node, out)
        return out


    def cycle(self, dt_ns: int) -> bool:
        """A steady csp cycle that ends at its deadline, before any SYNC (``DriveNode.process``):
        csp_cycle's or member_csp_cycle's, compiled. False: nothing done (theirs in Python)."""
        node = self.node
        sim = node.sim
        if self.cst or sim is not self.sim or node.image.generation != self.path.image_generation:
            return False  # (cst: its deadline cycles are the full path's)
        if node.machine is None and (dt_ns / _NS_PER_S != sim._cycle_s or not _plain_standalone(node)):
            return False  # (another length: csp_cycle leaves it to ServoAxisSim.advance)
        plant = self._plant(dt_ns)
        if plant is None:
            return False
        kind, _, _ = self._run(b"", 0, node.t_ns, dt_ns, False, False, *plant)
        if kind == CK.PLAIN:
            node.t_ns += dt_ns
        return True

    def _plant(self, dt_ns: int) -> tuple[int, list[float], float] | None:
        """The plant's part of a cycle of ``dt_ns``: (mode, outputs, the outputs' cycle length).
        A member's mechanism advances here (outputs recorded); a standalone drive's kernel runs
        in the compiled call (outputs read after it). None: nothing done (a member's cycle the
        full path covers)."""
        node = self.node
        dt = dt_ns / _NS_PER_S
        if self.cst:
            # the command in Python (the kernel's command is csp's) and the sim's own advance of
            # it, the up-axis's coupled mechanics included; the rest of the cycle compiled
            sim = node.sim
            _load_cst_command(node)
            cycle_s = sim.advance_loaded(dt)
            return CK.CYCLE_PLANT_DONE, sim._out.tolist(), cycle_s
        if node.machine is not None:
            entry = _member_entry(node, dt_ns)
            return None if entry is None else (CK.CYCLE_PLANT_DONE, entry[0], entry[1])
        sim = node.sim
        if dt != sim._cycle_s:  # (ServoAxisSim.advance: a cycle of another length)
            sim._n = sim.steps_per_cycle(dt)
            sim._cycle_s = dt
        return CK.CYCLE_KERNEL, [], dt

    def _run(self, rx: bytes, present: int, now_ns: int, dt_ns: int, late: bool, at_sync: bool,
             mode: int, outputs: list[float], actuals_cycle_s: float) -> tuple[int, list[int], list[float]]:
        """The compiled call with the node's state, and the cycle's end: the command's side
        effects kept, then either the plain end (the lazy actuals, the following-error monitor)
        or, EXCEPTIONAL, the end in Python (_finish_csp_cycle). The kind, and the state left."""
        node = self.node
        sim = node.sim
        fe = node._fe
        window = float(node._v_fe_window.value)
        cst = self.cst
        # (cst: no following-error monitor, and no statusword bit 13: DriveNode._check_faults and
        # _publish_status watch it in csp alone)
        fe_on = window != _FE_OFF and not cst
        disabled = fe.disabled_value
        last_target_ns, last_sync = node._csp_prev_target_ns, node._last_sync_ns
        dt = dt_ns / _NS_PER_S
        kind = self.call(
            sim._n, rx, present, now_ns, node.t_ns, dt_ns, node.step_ns, node.sm.statusword(), fe_on,
            float(node.position_offset_counts), node._interp_period_s, dt,
            math.nan if disabled is None else float(disabled),
            node._csp_prev_target, -1 if last_target_ns is None else last_target_ns,
            node._sync_due_ns, -1 if last_sync is None else last_sync, fe.following_error and not cst,
            float(node._csp_velocity_ff_m_s), float(fe._outside_s), mode, node._limited, late, at_sync)
        if mode == CK.CYCLE_KERNEL:
            outputs = sim._out.tolist()
        ints = self.ints.tolist()
        floats = self.floats.tolist()
        node._limited = ints[CK.I_LIMITED] != 0
        node._csp_velocity_ff_m_s = floats[CK.F_VELOCITY_FF]
        if kind == CK.EXCEPTIONAL:
            (_finish_cycle if cst else _finish_csp_cycle)(node, outputs, dt_ns, actuals_cycle_s)
        elif mode != CK.CYCLE_NONE:
            node._lazy_actuals = (outputs, actuals_cycle_s)  # (set_lazy_actuals)
            node._standstill_cycles = 0
            node._standstill_counts = None
            if fe_on:
                fe.window = window
                fe.timeout_s = float(node._v_fe_timeout.value) * 1e-3
                fe._outside_s = floats[CK.F_FE_OUTSIDE_S]
                fe.following_error = ints[CK.I_FE_FLAG] != 0
        return kind, ints, floats


def _plain_standalone(node: DriveNode) -> bool:
    """A standalone drive's cycle is the kernel's alone, its set-point not missed (else the
    loss supervision extrapolates or faults: the Python cycle)."""
    last_ns = node._csp_prev_target_ns
    cls = type(node.sim)  # (the kernel's cycle alone: no coupled mechanics stepped beside it)
    return cls.advance is _PLAIN_ADVANCE and cls.advance_loaded is _PLAIN_ADVANCE_LOADED and not (
        node.config.setpoint_loss_cycles is not None and last_ns is not None
        and (node.t_ns - last_ns) // node.cycle_ns > 0)


class EscCompiledSync(CompiledSync):
    """The compiled SYNC of a drive behind an EtherCAT ESC (``fieldbus.ethercat.node_host``).

    The ESC's cycle is the SYNC's order already: the drive's cycle (its SYNC0 hook), the
    outputs of the SM2 buffer applied to the mapped objects, the mapped inputs packed into the
    SM3 buffer (``EthercatSlave._cycle``). Here the ESC offers the outputs' bytes
    (:class:`fieldbus.ethercat.slave.CycleOffer`) as the one RPDO payload of the compiled call,
    its maps (0x1C12, 0x1C13 and the 0x16xx, 0x1Axx they assign) as the rows, and takes the
    inputs' bytes it packs; what the call does not take (a cycle ended in Python, a controlword
    that changes, maps changed since the build) the ESC applies and packs itself, as before.
    """

    offer: CycleOffer
    rx_maps: list[PdoMap]
    tx_maps: list[PdoMap]
    input_bytes: int
    rx_blank_all: bytes

    @classmethod
    def build_behind(cls, path: CyclicPath, offer: CycleOffer,
                     hook_lists: list[tuple[list, int]]) -> EscCompiledSync | None:
        node = path.node
        rx_maps, tx_maps = offer.rx_maps, offer.tx_maps
        vff_gain = node._v_vff_gain
        if any(vff_gain in m.variables for m in rx_maps):
            # the csp target hook reads the gain: the ESC writes and hooks object by object,
            # the compiled call stores all before the hook
            return None
        rx = _rx_rows(node, [(0, m) for m in rx_maps], hook_lists)
        if rx is None:
            return None
        tx: list[tuple[int, PdoMap, int]] = []
        at = 0
        for m in tx_maps:
            tx.append((0, m, at))
            at += m.byte_length
        tx_rows = _tx_rows(node, tx)
        if tx_rows is None:
            return None
        built = cls(path, [], [], rx[0], tx_rows, hook_lists, rx[1], tx_bytes=at)
        built.offer, built.rx_maps, built.tx_maps, built.input_bytes = offer, rx_maps, tx_maps, at
        built.rx_blank_all = bytes(sum(m.byte_length for m in rx_maps))
        return built

    def _rx(self) -> tuple[bytes, int] | None:
        offer = self.offer
        if offer.rx_maps is not self.rx_maps or offer.tx_maps is not self.tx_maps:
            # the ESC's image compiled again: built again at the next SYNC (a remap in PRE-OP
            # also rebuilds the path through the NMT state the AL state brings about; this holds
            # without it: tests/ethercat/test_esc_compiled_cycle.py compiles the image in OP)
            self.path.invalidate()
            return None
        rx = offer.rx
        return (self.rx_blank_all, 0) if rx is None else (rx, 1)

    def _delivered(self, msg: can.Message, now_ns: int, sync_length: int) -> list[can.Message]:
        offer = self.offer
        offer.tx = self.tx[:self.input_bytes].tobytes()
        offer.taken = True
        return []


def _rx_rows(node: DriveNode, pdos: list[tuple[int, PdoMap]],
             hook_lists: list[tuple[list, int]]) -> tuple[list[list[int]], tuple[int, int, int] | None] | None:
    """The compiled call's RPDO rows for ``pdos`` (each map with its bit in the presence mask),
    their payloads joined in that order, and the mapped controlword; the objects' hook lists
    added to ``hook_lists``. None: a map the call cannot apply."""
    image = node.image
    rows: list[list[int]] = []
    joined = 0
    controlword: tuple[int, int, int] | None = None
    for k, pdo_map in pdos:
        if not pdo_map.byte_aligned:
            return None
        for o in pdo_map.objects:
            var = o.variable
            if var is None:
                continue  # a dummy: its bytes are skipped
            slot = image.bind(var)
            if slot is None or var.write_hooks or var.high_limit is not None or var.low_limit is not None:
                return None
            change = var.change_hooks
            if not change:
                kind = CK.K_PLAIN
            elif var is node._v_controlword and change == [node._on_controlword] and controlword is None:
                kind = CK.K_CONTROLWORD
                controlword = (k, joined + o.bit_offset // 8, o.bit_length // 8)
            elif var is node._v_target_pos and change == [node._on_target_position]:
                # (the hook acts in csp; in cst it does nothing: the value is stored)
                kind = CK.K_PLAIN if node.mode == _CST_MODE else CK.K_TARGET
            else:
                return None
            hook_lists += [(var.write_hooks, 0), (change, len(change))]
            rows.append([k, slot, joined + o.bit_offset // 8, o.bit_length // 8, int(_signed(var)), kind])
        joined += pdo_map.byte_length
    return rows, controlword


def _tx_rows(node: DriveNode, pdos: list[tuple[int, PdoMap, int]]) -> list[list[int]] | None:
    """The compiled call's TPDO rows: each map packed at ``8 j + offset`` of the call's buffer
    (``j`` the TPDO's place, ``offset`` where its payload starts there). None: one it cannot pack."""
    image = node.image
    rows: list[list[int]] = []
    for j, pdo_map, offset in pdos:
        if not pdo_map.byte_aligned:
            return None
        for o in pdo_map.objects:
            var = o.variable
            slot = image.bind(var) if var is not None else None
            if slot is None:
                return None
            rows.append([j, slot, offset + o.bit_offset // 8, o.bit_length // 8, 0, 0])
    return rows


def _compiled(node: DriveNode) -> CompiledSync | None:
    path = node._cyclic
    return path.compiled if path is not None else None


def _signed(var) -> bool:  # type: ignore[no-untyped-def]
    lo_hi = var.data_type.range
    return lo_hi is not None and lo_hi[0] < 0


def _tail(node: DriveNode, out: list[can.Message]) -> list[can.Message]:
    """The end of DriveNode.on_frame: the application's events, then what the node queued."""
    app_events = node.device.app_events
    if app_events:
        if len(app_events) == 1 and type(app_events[0]) is SyncReceived:
            node.device.app_events = []
        else:
            node._react()
    if node._outbox:
        out += node._take_outbox()
    return out


def csp_cycle(node: DriveNode, dt_ns: int) -> bool:
    """One whole csp cycle of a standalone drive, enabled, no stop ramp: :meth:`DriveNode._cycle`
    with the kernel called on the command array and the actuals published from its outputs.
    False (nothing done): not that case, the caller runs the full cycle."""
    compiled = _compiled(node)
    if compiled is not None and compiled.cycle(dt_ns):
        return True
    sim = node.sim
    cls = type(sim)
    if cls.advance is not _PLAIN_ADVANCE or cls.advance_loaded is not _PLAIN_ADVANCE_LOADED:
        # a sim that adds to the kernel's step (the up-axis's coupled mechanics): its own
        # advance, which the kernel call here would bypass
        return False
    dt = dt_ns / _NS_PER_S
    if dt != sim._cycle_s or _setpoint_lost(node):
        return False
    _load_csp_command(node)
    K.advance_cycle(sim._n, sim._x, sim._rng, sim._pp, sim._pd, sim._cmd, sim._out, sim._no_trace)
    _finish_csp_cycle(node, sim._out.tolist(), dt_ns, dt)
    return True


def member_csp_cycle(node: DriveNode, dt_ns: int) -> bool:
    """One csp cycle of a drive whose plant is one member of a coupled mechanism
    (:class:`drives.node.MachineLink`, the gantry's or the arm's), enabled, no stop ramp: what
    ``MachineLink.advance_member`` and the rest of :meth:`DriveNode._cycle` do, with every
    member's csp command written into its command array, the mechanism's kernel called once,
    and each member's actual values published from its outputs (the ``Actuals`` records built
    only when asked for: ``MachineLink`` builds them for a member that takes the full path).
    When the cycle advances the mechanism, every member must be in that regime and have seen
    the last advance (else an index or home-edge event would have to be carried: the full
    path does it). False (nothing done): the caller runs the full cycle."""
    compiled = _compiled(node)
    if compiled is not None and compiled.cycle(dt_ns):
        return True
    entry = _member_entry(node, dt_ns)  # (None, doing nothing, where the compiled cycle found None)
    if entry is None:
        return False
    _finish_csp_cycle(node, entry[0], dt_ns, entry[1])
    return True


def _member_entry(node: DriveNode, dt_ns: int) -> tuple[list[float], float, tuple[float, float, float, float]] | None:
    """member_csp_cycle up to the member's end of the cycle: the mechanism advanced if the cycle
    needs it, and the member's record of the advance that covers its cycle (the kernel's
    outputs, the advance's length, the command), seen; None: nothing done (the full path)."""
    link = node.machine
    assert link is not None
    mech = link.sim
    if link.t_ns is None or not isinstance(mech, CoupledDrives) or type(mech).advance is not _COUPLED_ADVANCE:
        return None
    key = id(node)
    step_ns = node.step_ns
    steps = (node.t_ns + dt_ns - link.t_ns + step_ns // 2) // step_ns
    if steps > 0:
        members = link.members
        if link._unseen:
            return None
        for m in members:
            if not (m.cyclic_fast_path and m.sm.stop_action is None and m.mode == _CSP_MODE
                    and m.sm.state is _ENABLED) or _setpoint_lost(m):
                return None
        span_ns = steps * step_ns
        commands = [_load_csp_command(m) for m in members]  # machine_command, in member order
        cycle_s = span_ns / _NS_PER_S
        # CoupledDrives.advance, with the commands already in the members' arrays
        if cycle_s != mech._cycle_s:
            mech._steps = mech.steps_per_cycle(cycle_s)
            mech._cycle_s = cycle_s
        mech._kernel(mech._steps, mech._no_trace)
        link.t_ns += span_ns
        fast = link._fast
        for m, command in zip(members, commands, strict=True):
            k = id(m)
            fast[k] = (m.sim._out.tolist(), cycle_s, command)
            link._unseen.add(k)
    entry = link._fast.get(key)
    if entry is None:
        return None  # covered by an advance of the full path: its record is in _latest
    link._unseen.discard(key)
    return entry


def _setpoint_lost(node: DriveNode) -> bool:
    """The csp set-point loss of DriveNode._command is due (the full path raises the fault)."""
    loss = node.config.setpoint_loss_cycles
    last_ns = node._csp_prev_target_ns
    return loss is not None and last_ns is not None and (node.t_ns - last_ns) // node.cycle_ns >= loss


def _load_csp_command(node: DriveNode) -> tuple[float, float, float, float]:
    """DriveNode._command's csp branch (no set-point loss due), written into the sim's command
    array as ServoAxisSim._load_command would: (position, velocity, velocity offset, force
    offset), the AxisCommand's values."""
    t_ns = node.t_ns
    target_counts = int(node._v_target_pos.value)
    last_ns = node._csp_prev_target_ns
    cycle_ns = node.cycle_ns
    if node.config.setpoint_loss_cycles is not None and last_ns is not None:
        missing = (t_ns - last_ns) // cycle_ns
        if missing > 0:
            target_counts += round(node._csp_rate_m_s * missing * cycle_ns / _NS_PER_S * node.cpm)
    cpm = node.cpm
    target_m = (node._clamped_target(target_counts) - node.position_offset_counts) / cpm
    if node._csp_velocity_ff_m_s and last_ns is not None \
            and t_ns - last_ns > 8 * node._interp_period_s * _NS_PER_S:  # CSP_MAX_GAP_PERIODS
        node._csp_velocity_ff_m_s = 0.0
    velocity = node._csp_velocity_ff_m_s
    vel_offset = node._v_vel_offset.value / cpm
    force_offset = node._v_torque_offset.value * node._n_per_mille
    cmd = node.sim._cmd
    cmd[K.C_MODE] = _POSITION_MODE
    cmd[K.C_POSITION] = target_m
    cmd[K.C_VELOCITY] = velocity
    cmd[K.C_FORCE] = 0.0
    cmd[K.C_VEL_OFFSET] = vel_offset
    cmd[K.C_FORCE_OFFSET] = force_offset
    cmd[K.C_DECEL] = 0.0
    return target_m, velocity, vel_offset, force_offset


def _load_cst_command(node: DriveNode) -> None:
    """DriveNode._command's cst branch, written into the sim's command array as
    ServoAxisSim._load_command writes its AxisCommand (the target torque 0x6071 and the torque
    offset 0x60B2 as forces: ScalingFactors.per_mille_to_force, the node's cached factor)."""
    n_per_mille = node._n_per_mille
    cmd = node.sim._cmd
    cmd[K.C_MODE] = _TORQUE_MODE
    cmd[K.C_POSITION] = 0.0
    cmd[K.C_VELOCITY] = 0.0
    cmd[K.C_FORCE] = node._v_target_torque.value * n_per_mille
    cmd[K.C_VEL_OFFSET] = 0.0
    cmd[K.C_FORCE_OFFSET] = node._v_torque_offset.value * n_per_mille
    cmd[K.C_DECEL] = 0.0


def _finish_cycle(node: DriveNode, o: list[float], dt_ns: int, actuals_cycle_s: float) -> None:
    """The rest of DriveNode._cycle after the plant's cycle (enabled, no stop ramp), as the full
    path runs it: the record, the drive's time, its fault checks and the published values."""
    node.set_lazy_actuals(o, actuals_cycle_s)
    node.t_ns += dt_ns
    node._standstill_cycles = 0
    node._standstill_counts = None
    act = node.actuals
    assert act is not None
    node._check_faults(dt_ns / _NS_PER_S, act)
    node._publish(act)


def _finish_csp_cycle(node: DriveNode, o: list[float], dt_ns: int, actuals_cycle_s: float) -> None:
    """The rest of DriveNode._cycle after the plant's cycle, enabled in csp with no stop ramp:
    the kernel's outputs ``o`` (over ``actuals_cycle_s``) as the lazy actuals, the drive's time,
    its fault checks and the published actual values."""
    sim = node.sim
    dt = dt_ns / _NS_PER_S
    node.set_lazy_actuals(o, actuals_cycle_s)
    node.t_ns += dt_ns
    node._standstill_cycles = 0
    node._standstill_counts = None
    switches = int(o[K.O_SWITCHES])
    if switches & _LIMIT_SWITCHES or o[K.O_I2T] / sim._i2t_budget >= 1.0:
        # a limit switch or the I2t: the full path's checks (a fault, most likely)
        act = node.actuals
        assert act is not None
        node._check_faults(dt, act)
        node._publish(act)
        return
    counts = int(o[K.O_QM_COUNTS])
    cpm = node.cpm
    # DriveNode._check_faults, enabled, no limit switch, csp
    window = float(node._v_fe_window.get())
    if window != _FE_OFF:
        fe = node._fe
        fe.window, fe.timeout_s = window, float(node._v_fe_timeout.get()) * 1e-3
        if fe.step(dt, o[K.O_FE] * cpm):
            node.fault(_EMCY_FOLLOWING_ERROR, _REGISTER_DEVICE_PROFILE)
    node._publish_values(counts, o[K.O_Q_DEMAND], o[K.O_V_EST], o[K.O_V_DEMAND], o[K.O_FORCE],
                         o[K.O_CURRENT], o[K.O_FE],
                         int(o[K.O_QL_COUNTS]) / sim._cpm_load if sim._cpm_load > 0.0 else None,
                         switches)
    # DriveNode._publish_status, csp (a fault above published its own, and this one after it)
    sm = node.sm
    enabled = sm.state is _ENABLED
    node._v_statusword.value = sm.statusword(
        target_reached=o[K.O_RAMP_DONE] > 0.0,
        internal_limit=o[K.O_LIMIT_ACTIVE] > 0.0 or node._limited,
        bit12=enabled, bit13=node._fe.following_error)


def _emcy_constants() -> tuple[EmcyCode, ErrorRegister, int]:
    from drives.axis_sim import SWITCH_NEGATIVE_LIMIT, SWITCH_POSITIVE_LIMIT
    from fieldbus.cia301.emcy import EmcyCode, ErrorRegister

    # (the enums, as DriveNode._check_faults raises them: 0x603F holds the code it is given)
    return (EmcyCode.FOLLOWING_ERROR, ErrorRegister.DEVICE_PROFILE,
            int(SWITCH_NEGATIVE_LIMIT | SWITCH_POSITIVE_LIMIT))


_EMCY_FOLLOWING_ERROR, _REGISTER_DEVICE_PROFILE, _LIMIT_SWITCHES = _emcy_constants()

#: the kernel's own cycle: csp_cycle stands in for this advance and no other
_PLAIN_ADVANCE = ServoAxisSim.advance
_PLAIN_ADVANCE_LOADED = ServoAxisSim.advance_loaded
#: the coupled mechanisms' own advance: member_csp_cycle stands in for this one and no other
_COUPLED_ADVANCE = CoupledDrives.advance
_CSP_MODE = int(ModesOfOperation.CYCLIC_SYNC_POSITION)
_CST_MODE = int(ModesOfOperation.CYCLIC_SYNC_TORQUE)
#: the modes whose SYNC is compiled (csp's cycle in the kernel; cst's plant in Python, the rest
#: of its SYNC in the kernel)
_COMPILED_MODES = (_CSP_MODE, _CST_MODE)
_TORQUE_MODE = float(LoopMode.TORQUE)  # (as ServoAxisSim._load_command stores the mode)

