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

Anything that is not the steady case (an SDO, NMT, a heartbeat, an event left in a service, a
fault found, a remap, a stop ramp, another mode, a SYNC out of its length, a cycle that is not
whole) is handed to the full path, which stays the reference: the fast path is an
optimisation, not a second model, and ``tests/drives/test_cyclic_fast_path.py`` holds the
frames on the bus, their data and instants, the plant state and the figures bit-identical to
the full path's (``DriveNode.cyclic_fast_path = False``), on both buses, with a fault and with
a PDO remapped in mid-run.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import can

from drives.axis_sim import ServoAxisSim
from drives.plant import kernel as K
from fieldbus.cia301.abort import SdoAbortError
from fieldbus.cia301.device import _EMCY_FIRST, _EMCY_LAST, _HEARTBEAT_FIRST, _HEARTBEAT_LAST
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.sync import SyncReceived
from fieldbus.cia402.pds import PdsState

if TYPE_CHECKING:
    from drives.node import DriveNode
    from fieldbus.cia301.device import CanopenDevice

_OPERATIONAL = NmtState.OPERATIONAL
_ENABLED = PdsState.OPERATION_ENABLED
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1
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

    def current(self) -> bool:
        """Still built from the device's routing as it is now (which has an acceptance set)."""
        device = self.node.device
        return (self.acceptance is not None and device.pdo.rpdo_ids is self.rpdo_ids and device._acceptance is self.acceptance
                and (self.cob_var is None or self.cob_var.value == self.cob_value)
                and (self.overflow_var is None or self.overflow_var.value == self.overflow_value))

    # --- frames (the node asked current() first) ------------------------------------------------
    def on_sync(self, msg: can.Message, now_ns: int) -> list[can.Message] | None:
        """:meth:`DriveNode.on_frame` for a SYNC in the steady regime; None: take the full path."""
        node = self.node
        device = node.device
        nmt = device.nmt
        sync = device.sync
        if (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or not node._booted
                or not device._booted or nmt.state is not _OPERATIONAL or len(msg.data) != self.sync_length
                or _events_pending(device) or device.app_events or node._outbox):
            return None
        node._event_ns = now_ns
        if now_ns - node.t_ns >= node.cycle_ns:
            node.advance_to(now_ns)
            out = node._take_outbox()
            if _events_pending(device) or nmt.state is not _OPERATIONAL:
                # the cycle left work for the device: its own dispatch from here, as the full path
                out += device.on_frame(msg, now_ns)
                return _tail(node, out)
        else:
            out = []
        # SyncConsumer.on_frame and the device's handling of its event, without the event
        sync._last_sync_ns = now_ns
        sync._lost = False
        counter = msg.data[0] if self.sync_length else None
        for hook in self.sync_hooks:
            hook(counter, now_ns)
        # (PDOs are allowed in operational; a hook does not change the NMT state)
        out += device.pdo.on_sync(counter, now_ns)
        if _events_pending(device):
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
        out = device._handle_events(now_ns) if _events_pending(device) else []
        return _tail(node, out)


def _events_pending(device: CanopenDevice) -> bool:
    """CanopenDevice._events_pending, inline."""
    return bool(device.nmt.events or device.sync.events or device.pdo.events
                or device.heartbeat_consumer.events or device.emcy_consumer.events or device.sdo.events)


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
    sim = node.sim
    if type(sim).advance is not _PLAIN_ADVANCE:
        # a sim that adds to the kernel's step (the up-axis's coupled mechanics): its own
        # advance, which the kernel call here would bypass
        return False
    dt = dt_ns / _NS_PER_S
    if dt != sim._cycle_s:
        return False
    t_ns = node.t_ns
    # DriveNode._command, the csp branch
    target_counts = int(node._v_target_pos.value)
    last_ns = node._csp_prev_target_ns
    loss = node.config.setpoint_loss_cycles
    cycle_ns = node.cycle_ns
    if loss is not None and last_ns is not None:
        missing = (t_ns - last_ns) // cycle_ns
        if missing >= loss:
            return False  # the set-point loss fault: the full path raises it
        if missing > 0:
            target_counts += round(node._csp_rate_m_s * missing * cycle_ns / _NS_PER_S * node.cpm)
    cpm = node.cpm
    off = node.position_offset_counts
    target_m = (node._clamped_target(target_counts) - off) / cpm
    if node._csp_velocity_ff_m_s and last_ns is not None \
            and t_ns - last_ns > 8 * node._interp_period_s * _NS_PER_S:  # CSP_MAX_GAP_PERIODS
        node._csp_velocity_ff_m_s = 0.0
    # ServoAxisSim.advance with its _load_command
    cmd = sim._cmd
    cmd[K.C_MODE] = _POSITION_MODE
    cmd[K.C_POSITION] = target_m
    cmd[K.C_VELOCITY] = node._csp_velocity_ff_m_s
    cmd[K.C_FORCE] = 0.0
    cmd[K.C_VEL_OFFSET] = node._v_vel_offset.value / cpm
    cmd[K.C_FORCE_OFFSET] = node._v_torque_offset.value * node._n_per_mille
    cmd[K.C_DECEL] = 0.0
    K.advance_cycle(sim._n, sim._x, sim._rng, sim._pp, sim._pd, cmd, sim._out, sim._no_trace)
    o = sim._out.tolist()
    node.set_lazy_actuals(o, dt)
    node.t_ns = t_ns + dt_ns
    node._standstill_cycles = 0
    node._standstill_counts = None
    switches = int(o[K.O_SWITCHES])
    if switches & _LIMIT_SWITCHES or o[K.O_I2T] / sim._i2t_budget >= 1.0:
        # a limit switch or the I2t: the full path's checks (a fault, most likely)
        act = node.actuals
        assert act is not None
        node._check_faults(dt, act)
        node._publish(act)
        return True
    counts = int(o[K.O_QM_COUNTS])
    # DriveNode._check_faults, enabled, no limit switch, csp
    window = float(node._v_fe_window.get())
    if window != _FE_OFF:
        fe = node._fe
        fe.window, fe.timeout_s = window, float(node._v_fe_timeout.get()) * 1e-3
        if fe.step(dt, o[K.O_Q_DEMAND] * cpm, counts / sim._cpm * cpm):
            node.fault(_EMCY_FOLLOWING_ERROR, _REGISTER_DEVICE_PROFILE)
    # DriveNode._publish
    v = counts
    node._v_pos_internal.value = _I32_MIN if v < _I32_MIN else _I32_MAX if v > _I32_MAX else v
    v = round(counts + off)
    node._v_pos.value = _I32_MIN if v < _I32_MIN else _I32_MAX if v > _I32_MAX else v
    v = round(o[K.O_Q_DEMAND] * cpm + off)
    node._v_pos_demand.value = _I32_MIN if v < _I32_MIN else _I32_MAX if v > _I32_MAX else v
    v = round(o[K.O_V_EST] * cpm)
    node._v_vel.value = _I32_MIN if v < _I32_MIN else _I32_MAX if v > _I32_MAX else v
    v = round(o[K.O_V_DEMAND] * cpm)
    node._v_vel_demand.value = _I32_MIN if v < _I32_MIN else _I32_MAX if v > _I32_MAX else v
    v = round(o[K.O_FORCE] / node._n_per_mille)
    node._v_torque.value = _I16_MIN if v < _I16_MIN else _I16_MAX if v > _I16_MAX else v
    v = round(1000.0 * o[K.O_CURRENT] / node._rated_current_a)
    node._v_current.value = _I16_MIN if v < _I16_MIN else _I16_MAX if v > _I16_MAX else v
    v = round(o[K.O_FE] * cpm)
    node._v_fe.value = _I32_MIN if v < _I32_MIN else _I32_MAX if v > _I32_MAX else v
    if sim._cpm_load > 0.0:
        v = round(int(o[K.O_QL_COUNTS]) / sim._cpm_load * cpm + off)
        node._v_pos_additional.value = _I32_MIN if v < _I32_MIN else _I32_MAX if v > _I32_MAX else v
    node._v_inputs.value = switches
    # DriveNode._publish_status, csp (a fault above published its own, and this one after it)
    sm = node.sm
    enabled = sm.state is _ENABLED
    node._v_statusword.value = sm.statusword(
        target_reached=o[K.O_RAMP_DONE] > 0.0,
        internal_limit=o[K.O_LIMIT_ACTIVE] > 0.0 or node._limited,
        bit12=enabled, bit13=node._fe.following_error)
    return True


def _emcy_constants() -> tuple[int, int, int]:
    from drives.axis_sim import SWITCH_NEGATIVE_LIMIT, SWITCH_POSITIVE_LIMIT
    from fieldbus.cia301.emcy import EmcyCode, ErrorRegister

    return (int(EmcyCode.FOLLOWING_ERROR), int(ErrorRegister.DEVICE_PROFILE),
            int(SWITCH_NEGATIVE_LIMIT | SWITCH_POSITIVE_LIMIT))


_EMCY_FOLLOWING_ERROR, _REGISTER_DEVICE_PROFILE, _LIMIT_SWITCHES = _emcy_constants()

#: the kernel's own cycle: csp_cycle stands in for this advance and no other
_PLAIN_ADVANCE = ServoAxisSim.advance
