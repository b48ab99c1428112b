"""One axis as the master sees it: its process data, set-points and the figures of merit.

The master closes nothing here by itself in CSP (the drive closes the position
loop); it sends each SYNC a target position with the feed-forward force in the
spare bytes (0x60B2), and measures the following error from the actual
positions the drive returns. In CSV the master closes the position loop and
sends a target velocity (RPDO mapping with 0x60FF) instead.

In CST (``mode = "cst"``, an ``[axes.X.controller]`` table) the master closes the loop
itself: :class:`master.controllers.loop.AxisLoop` turns the positions of this cycle's TPDOs
into a current, sent as target torque (0x6071).

Process data. Each PDO is packed and unpacked by the objects the machine file maps in it
(``[axes.X.pdo]``), in order, little-endian (CiA 301, 7.4.6): the default RPDO1 is
controlword, target position, torque offset, and TPDO1 statusword, position actual value,
torque actual value, 8 bytes each way; a second encoder (0x60E4:1) or the current (0x6078)
come in whichever TPDO maps them.

Timing of the following error. A set-point sent in cycle k (after SYNC k) is the
position the axis should have at SYNC k+1, where the drive takes it over (a
synchronous RPDO); the position the drive samples at that SYNC comes back in
TPDO1 of cycle k+1. So the following error of cycle k+1 is
``target_k - actual_(k+1)``: where the axis should be now against where it is.
The master keeps the previous target to compare like with like.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from fieldbus.cia301.service import frame
from fieldbus.cia402.pds import PdsState, StatuswordBit, state_from_statusword
from master.config import AxisConfig, PdoMapping
from master.controllers.loop import AxisLoop
from master.feedforward import FeedForward, FeedForwardTerms
from master.shaping import CausalShaper, make_shaper

if TYPE_CHECKING:
    from master.learning import ForceTable

#: Cycles from sending a target to reading the position that answers it (see the module doc).
FOLLOWING_ERROR_DELAY_CYCLES = 1

#: Received objects: mapped name -> (struct code, the Axis attribute it lands in).
_TPDO_FIELDS: dict[str, tuple[str, str]] = {
    "statusword": ("H", "statusword"),
    "position_actual_value": ("i", "position_counts"),
    "torque_actual_value": ("h", "torque_per_mille"),
    "velocity_actual_value": ("i", "velocity_counts_s"),
    "following_error_actual_value": ("i", "following_error_counts"),
    "digital_inputs": ("I", "digital_inputs"),
    "error_code": ("H", "error_code"),
    "modes_of_operation_display": ("b", "mode_display"),
    "current_actual_value": ("h", "current_per_mille"),
    "additional_position_actual_value": ("i", "load_position_counts"),
}
#: Sent objects: mapped name -> struct code (the values come from Axis._rpdo_values).
RPDO_CODES = {"controlword": "H", "target_position": "i", "torque_offset": "h",
              "target_torque": "h", "target_velocity": "i", "velocity_offset": "i",
              "modes_of_operation": "b"}
_DEFAULT_RPDO1 = ("controlword", "target_position", "torque_offset")
#: the cst axes' RPDO1 (the master's own loop sends the current as the target torque)
_CST_RPDO1 = ("controlword", "target_torque")
_DEFAULT_TPDO1 = ("statusword", "position_counts", "torque_per_mille")  # as Axis attributes
_MODE_CODES = {"csp": 8, "csv": 9, "cst": 10}  # 0x6060 (CiA 402-2, 6.5.1)
_INT_RANGE = {"h": (-(2**15), 2**15 - 1), "i": (-(2**31), 2**31 - 1), "b": (-128, 127),
              "H": (0, 2**16 - 1), "I": (0, 2**32 - 1)}


def pdo_struct(mapping: PdoMapping, codes: dict[str, str], kind: str, axis: str) -> struct.Struct:
    """The little-endian layout of one mapped PDO (also what a trace reader unpacks with)."""
    fmt = ""
    for name in mapping.objects:
        if name not in codes:
            raise ValueError(f"axes.{axis}.pdo.{kind}: the master does not handle {name!r} there")
        fmt += codes[name]
    return struct.Struct("<" + fmt)


@dataclass
class Figures:
    """Following-error statistics of one axis over a recorded span."""

    samples: list[float] = field(default_factory=list)

    def add(self, error_m: float) -> None:
        self.samples.append(error_m)

    @property
    def rms_m(self) -> float:
        s = self.samples
        return math.sqrt(sum(e * e for e in s) / len(s)) if s else 0.0

    @property
    def peak_m(self) -> float:
        return max((abs(e) for e in self.samples), default=0.0)


class Axis:
    def __init__(self, config: AxisConfig, cycle_s: float = 0.001) -> None:
        self.config = config
        self.cycle_s = cycle_s
        self.name = config.name
        self.node_id = config.node_id
        self.scaling = config.scaling.factors()
        self.cpm = self.scaling.counts_per_m
        self.feedforward = FeedForward(config, scaling=self.scaling, cycle_s=cycle_s)
        self.shaper: CausalShaper | None = None
        #: The configured input shaper (ZV/ZVD against a load mode), active from the first hold.
        self.shaper_spec = (make_shaper(config.shaping.kind, config.shaping.frequency_hz,
                                        config.shaping.damping_ratio)
                            if config.shaping.kind != "none" else None)
        self.mode = config.mode
        # process data
        self.controlword = 0
        self.statusword = 0
        self.position_counts = 0
        self.torque_per_mille = 0
        self.velocity_counts_s = 0
        self.following_error_counts = 0
        self.digital_inputs = 0
        self.error_code = 0
        self.mode_display = 0
        self.current_per_mille = 0
        #: 0x60E4:1, the load encoder in the position unit of 0x6064 (None until one comes)
        self.load_position_counts: int | None = None
        self.tpdo_cycle = -1  # the cycle of the last TPDO1
        self.tpdo_count = 0
        #: master steps in a row with no TPDO1 received since the step before (the master's PDO
        #: supervision, MachineController._step), and tpdo_count at the last step
        self.missed_tpdo_cycles = 0
        self.tpdo_count_at_step = 0
        #: the cycle of the last TPDO of each number (1..4)
        self.tpdo_cycles = [-1] * len(config.pdo.tpdo)
        self._tpdo = [(pdo_struct(m, {k: v[0] for k, v in _TPDO_FIELDS.items()}, "tpdo", self.name),
                       tuple(_TPDO_FIELDS[o][1] for o in m.objects)) for m in config.pdo.tpdo]
        self._rpdo = [(pdo_struct(m, RPDO_CODES, "rpdo", self.name), m.objects)
                      for m in config.pdo.rpdo]
        #: whether an RPDO carries the torque offset (0x60B2): the feed-forward force is worked
        #: out only for one that does (a pure function of the set-point, :meth:`_setpoint`)
        self._sends_torque_offset = any("torque_offset" in m.objects for m in config.pdo.rpdo)
        # 0x6078 is per mille of the rated current 0x6075, the motor's continuous current
        self._maps_current = any("current_actual_value" in m.objects for m in config.pdo.tpdo)
        #: Target torque (0x6071) per mille of rated torque: the controller's current (cst).
        self.target_torque_per_mille = 0
        c = config.controller
        #: The master's own loop (cst), None for an axis the drive closes (csp, csv).
        self.loop: AxisLoop | None = None
        if c is not None:
            self.loop = AxisLoop(c, cycle_s, c.units_per_count(self.scaling.counts_per_motor_rev, self.cpm))
        # set-points, SI
        self.target_m: float | None = None  # None until the master takes over the axis
        self.velocity_m_s = 0.0
        self.acceleration_m_s2 = 0.0
        self.correction_force_n = 0.0  # from the gantry co-ordination
        self.correction_position_m = 0.0
        #: A learned feed-forward table played one force per cycle (master.learning): into
        #: 0x60B2 on an axis the drive closes; on a cst axis added to the current of the
        #: master's own loop in the same cycle (:meth:`loop_step`).
        self.force_table: ForceTable | None = None
        self._table_taken = False  # this cycle's entry went into the loop's current (cst)
        #: cst: the master's set-point (``target_m``, what :meth:`MachineController.move` plays)
        #: is the loop's reference every cycle. Off by default: the fin's experiments set the
        #: loop's reference themselves (:meth:`AxisLoop.set_reference`); learning turns it on.
        self.loop_follows_setpoint = False
        self.homed = False
        #: Whether the configured shaper is applied (on by default when one is configured).
        self.shaping = True
        self.recording = False
        self.figures = Figures()
        self._sent: deque[float] = deque(maxlen=FOLLOWING_ERROR_DELAY_CYCLES)
        self._shaped_this_cycle: float | None = None
        self.last_following_error_m = 0.0
        self.max_following_error_m = config.limits.following_error_window_m

    # --- process data --------------------------------------------------------------
    def on_tpdo(self, number: int, msg: can.Message, cycle: int) -> None:
        """TPDO ``number`` (1..4) of this cycle: its objects into the axis, by its mapping."""
        layout, names = self._tpdo[number - 1]
        if len(msg.data) < layout.size:
            return
        if names == _DEFAULT_TPDO1:  # the CiA 402 default, unpacked straight (every cycle)
            self.statusword, self.position_counts, self.torque_per_mille = layout.unpack_from(
                bytes(msg.data))
        else:
            for name, value in zip(names, layout.unpack_from(bytes(msg.data)), strict=True):
                setattr(self, name, value)
        self.tpdo_cycles[number - 1] = cycle
        if number == 1:
            self.tpdo_cycle = cycle
            self.tpdo_count += 1

    def on_tpdo1(self, msg: can.Message, cycle: int) -> None:
        self.on_tpdo(1, msg, cycle)

    def fresh(self, cycle: int) -> bool:
        """Every TPDO of the axis came in ``cycle``."""
        return all(c == cycle for c in self.tpdo_cycles)

    @property
    def state(self) -> PdsState | None:
        return state_from_statusword(self.statusword)

    @property
    def position_m(self) -> float:
        return self.position_counts / self.cpm

    @property
    def force_n(self) -> float:
        return self.torque_per_mille * self.scaling.newton_per_mille

    def status(self, flag: StatuswordBit) -> bool:
        """One bit of the last statusword (0x6041), named by its flag."""
        return bool(self.statusword & flag)

    def set_terms(self, terms: FeedForwardTerms) -> None:
        self.feedforward.terms = terms

    def enable_shaping(self, on: bool) -> None:
        """Switch the configured shaper on or off (e.g. to measure what it buys)."""
        self.shaping = on
        self._restart_shaper(self.target_m if self.target_m is not None else self.position_m)

    def _restart_shaper(self, at_m: float) -> None:
        """A fresh shaper at rest at ``at_m`` (its history must not carry an old position)."""
        spec = self.shaper_spec
        self.shaper = CausalShaper(spec, self.cycle_s, at_m) if self.shaping and spec is not None else None
        self._shaped_this_cycle = None

    # --- set-points ------------------------------------------------------------------
    def hold(self) -> None:
        """Take the axis where it is (after enabling, homing, a stop)."""
        self.target_m = self.position_m
        self.velocity_m_s = self.acceleration_m_s2 = 0.0
        self._sent.clear()
        self.feedforward.reset_lead()
        self._restart_shaper(self.target_m)
        if self.loop is not None:
            self.loop.hold(self.loop.position(self.loop_feedback_counts))
            self.target_torque_per_mille = 0

    @property
    def loop_feedback_counts(self) -> int:
        """The position the loop closes on (0x6064, or 0x60E4:1 with ``feedback = "load"``)."""
        c = self.config.controller
        if c is not None and c.feedback == "load" and self.load_position_counts is not None:
            return self.load_position_counts
        return self.position_counts

    @property
    def newton_per_a(self) -> float:
        """cst: the force at the axis one ampere of the loop's current makes, as the master
        sends it (0x6071 per mille of 0x6076: a linear motor's force constant, or the torque
        constant through the screw)."""
        c = self.config.controller
        assert c is not None
        if c.linear_motor:
            return c.motor_constant
        return c.motor_constant / (self.scaling.rated_torque_mnm * 1e-6) * self.scaling.newton_per_mille

    def loop_step(self, t_s: float, run: bool) -> None:
        """One cycle of the master's loop (cst): the current of this cycle's positions as target
        torque; with ``run`` false (not enabled, stopping) no torque and the loop holds."""
        loop = self.loop
        assert loop is not None
        if not run:
            self.hold()
            return
        c = loop.config
        if self.loop_follows_setpoint and self.target_m is not None and not loop.exciting:
            # the set-point through the shaper, as a csp drive gets it (and as the following
            # error is measured): the loop must follow what the master sends, not the move's raw
            # sample, which the shaper delays by up to half the mode's period
            loop.set_reference((self._shaped_target_m() + self.correction_position_m) * self.cpm
                               * loop.units_per_count)
        measured = self.current_per_mille * 1e-3 * c.rated_current_a if self._maps_current else None
        table = self.force_table
        entry_a = 0.0
        if table is not None:
            # The table's entry joins the law's current before the limit, not after it: the
            # sum is what the motor gets. An I-PD (the fin's) keeps its P and D on the measured
            # position, so following the set-point closer means a table that carries k1 times
            # the travel while the law's own share goes as far the other way; clamped apart,
            # the law's share would saturate and the table's act as nothing.
            self._table_taken = True
            entry_a = table.next_force_n(self.last_following_error_m) / self.newton_per_a
        current = loop.step(t_s, self.position_counts, self.load_position_counts, measured,
                            feedforward_a=entry_a)
        if c.linear_motor:
            per_mille = self.scaling.force_to_per_mille(current * c.motor_constant)
        else:
            per_mille = self.scaling.torque_to_per_mille(current * c.motor_constant)
        self.target_torque_per_mille = min(max(per_mille, -32768), 32767)

    def rpdos(self) -> list[can.Message]:
        """This cycle's RPDOs, by their mappings (RPDO n on COB-ID 0x200 + 0x100 (n - 1) + node)."""
        x, v, counts, torque = self._setpoint(self._sends_torque_offset)
        out = []
        for n, (layout, names) in enumerate(self._rpdo):
            cob = 0x200 + 0x100 * n + self.node_id
            if names == _DEFAULT_RPDO1:  # the CiA 402 default: packed straight (every cycle)
                out.append(frame(cob, layout.pack(self.controlword & 0xFFFF, counts, torque)))
                continue
            if names == _CST_RPDO1:  # cst's, likewise
                # (the target torque is clamped to INTEGER16 where loop_step sets it)
                out.append(frame(cob, layout.pack(self.controlword & 0xFFFF, self.target_torque_per_mille)))
                continue
            values = {"controlword": self.controlword & 0xFFFF, "target_position": counts,
                      "torque_offset": torque, "target_torque": self.target_torque_per_mille,
                      "target_velocity": round(v * self.cpm), "velocity_offset": 0,
                      "modes_of_operation": _MODE_CODES[self.mode]}
            out.append(frame(cob, layout.pack(*(_clamp(values[o], code) for o, code
                                                in zip(names, layout.format[1:], strict=True)))))
        return out

    def rpdo1(self) -> can.Message:
        """RPDO1 (by default controlword, target position (counts), torque offset (per mille))."""
        return self.rpdos()[0]

    def _shaped_target_m(self) -> float:
        """This cycle's set-point through the shaper, stepped once per cycle whoever asks first
        (the master's loop on a cst axis, then :meth:`_setpoint`, which ends the cycle's)."""
        x = self._shaped_this_cycle
        if x is None:
            x = self.target_m if self.target_m is not None else self.position_m
            if self.shaper is not None:
                x = self.shaper.step_scalar(float(x))
            self._shaped_this_cycle = x
        return x

    def _setpoint(self, with_torque: bool = True) -> tuple[float, float, int, int]:
        """This cycle's set-point (shaped, corrected), its velocity, counts and feed-forward
        torque (per mille, clamped; 0 unless ``with_torque``: no RPDO sends it); the target is
        remembered for the following error."""
        x, v, a = self._shaped_target_m(), self.velocity_m_s, self.acceleration_m_s2
        self._shaped_this_cycle = None
        x += self.correction_position_m
        force = float(self.feedforward.force_n(x, v, a)) + self.correction_force_n if with_torque else 0.0
        if self.force_table is not None:  # in step with the set-point: one entry per cycle
            if self.loop is None:
                force += self.force_table.next_force_n(self.last_following_error_m)
            elif not self._table_taken:  # cst, the loop held this cycle: the entry passes with it
                self.force_table.next_force_n(self.last_following_error_m)
        self._table_taken = False
        torque = min(max(self.scaling.force_to_per_mille(force), -32768), 32767) if with_torque else 0
        # the csp target leads the trajectory by what the drive's loop needs (feedforward
        # "timing"); the following error stays measured against the trajectory
        lead = self.feedforward.position_lead_m(a) if self.mode == "csp" else 0.0
        counts = min(max(round((x + lead) * self.cpm), -(2**31)), 2**31 - 1)
        self._sent.append(round(x * self.cpm) / self.cpm)
        return x, v, counts, torque

    def account(self) -> None:
        """Following error of this cycle: the target sent last cycle against the position now."""
        if len(self._sent) == FOLLOWING_ERROR_DELAY_CYCLES:
            error = self._sent[0] - self.position_m
            self.last_following_error_m = error
            if self.recording:
                self.figures.add(error)


def _clamp(value: int, code: str) -> int:
    lo, hi = _INT_RANGE[code]
    return lo if value < lo else hi if value > hi else value
