"""The machine configuration: a TOML file read into frozen dataclasses, checked key by key.

Every value a user can get wrong is refused with a :class:`ConfigError` whose message starts
with the key path, e.g. ``axes.X1.node_id: 0 is outside 1..127`` or
``axes.X1.nod_id: unknown key (did you mean node_id?)``. Unknown keys are errors, not
ignored, because a misspelt limit that silently falls back to its default is the dangerous
kind of typo on a machine.

Layout (see ``master/machines/default_gantry.toml`` for a complete file)::

    name, cycle_s               top level
    [bus]                       kind = "can" | "ethercat", interface, channel, bitrate,
                                missing_tpdo_cycles (the master's PDO supervision)
    [axes.<name>]               node_id, mode = "csp" | "csv"
      .scaling                  the CiA 402 factor group (0x608F, 0x6091, 0x6092) and 0x6076
      .limits                   software position limits (0x607D), velocity, acceleration, jerk
      .loops                    drive loop rates, bandwidths, optional gains (the drive's)
      .motor                    rotary (on the screw of .scaling) or linear motor (the drive's)
      .feedforward              term switches and gains, the model (mass, effects: master/load_model.py)
      .plant                    the emulated mechanics: mass and effects (the drive's)
      .homing                   0x6098 method, 0x6099 speeds, 0x609A, 0x607C, emulated switches
      .pdo                      the cyclic PDO mappings, by CiA 402 object name
      .shaping                  an optional ZV/ZVD input shaper
      .controller               the master's own loop in cst (master/controllers/config.py)
      .learning                 servonet learn's Q, learning factor, other load masses (master/learning.py)
    [gantry]                    the axis pair, beam, masses, yaw stiffness, sync scheme
    [mqtt]                      telemetry broker, mosquitto's option names for TLS
    [trace]                     candump/pcap recording

Units are SI and in the key names; counts appear only in the factor group, because those
are the drive's own integers.

The hardware tables (``loops``, ``motor``, ``plant``) describe the drive and the mechanics
behind it, which the master never touches: here they are kept as data, checked for their
shape (tables of numbers, named keys); what their names and values mean is the drive's, and
``emulator/machine_file.py`` checks them against the drive's own vocabulary when it assembles
the emulated machine (``emulator.machine_file.load_machine``, which the CLI, the demo and the
daemon use), with errors that name the key just as these do. It also gives the feed-forward
its model where the file leaves it out (the emulated plant's values: perfect identification),
which the master, not knowing the plant, cannot.
"""

from __future__ import annotations

import copy
import difflib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import can

from fieldbus.cia301.cobid import NODE_ID_MAX, NODE_ID_MIN
from fieldbus.cia402 import objects as cia402
from fieldbus.cia402.homing import METHOD_SPECS, Switch, is_supported
from fieldbus.cia402.scaling import ScalingFactors
from master.controllers.config import ControllerConfig, parse_controller
from master.load_model import LOAD_FORCE_MODELS, LoadForceModel, load_force_model, parameter_names

DEFAULT_MACHINE = "default_gantry.toml"

#: Classical CAN bit rates (CiA 301 / CiA 102 table of bit timings).
CAN_BITRATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
ETHERCAT_BITRATE = 100_000_000
BUS_KINDS = ("can", "ethercat")
CONTROL_MODES = ("csp", "csv", "cst")  # cst: the master closes the loop ([axes.X.controller])
SYNC_SCHEMES = ("master_slave", "setpoint", "coordinated")
SHAPER_KINDS = ("none", "zv", "zvd")
MOTOR_KINDS = ("rotary", "linear")
TRACE_FORMATS = ("candump", "asc", "blf", "pcap")
MAX_PDOS = 4  # RPDO1..4 / TPDO1..4 of the pre-defined connection set
MAX_PDO_BITS = 64  # a classical CAN frame

#: CiA 402 process-data objects that may be mapped: name -> (index, bit length).
PDO_OBJECTS: dict[str, tuple[int, int]] = {
    "error_code": (cia402.ERROR_CODE, 16),
    "controlword": (cia402.CONTROLWORD, 16),
    "statusword": (cia402.STATUSWORD, 16),
    "modes_of_operation": (cia402.MODES_OF_OPERATION, 8),
    "modes_of_operation_display": (cia402.MODES_OF_OPERATION_DISPLAY, 8),
    "position_actual_value": (cia402.POSITION_ACTUAL_VALUE, 32),
    "velocity_actual_value": (cia402.VELOCITY_ACTUAL_VALUE, 32),
    "target_torque": (cia402.TARGET_TORQUE, 16),
    "torque_actual_value": (cia402.TORQUE_ACTUAL_VALUE, 16),
    "target_position": (cia402.TARGET_POSITION, 32),
    "velocity_offset": (cia402.VELOCITY_OFFSET, 32),
    "torque_offset": (cia402.TORQUE_OFFSET, 16),
    "following_error_actual_value": (cia402.FOLLOWING_ERROR_ACTUAL_VALUE, 32),
    "digital_inputs": (cia402.DIGITAL_INPUTS, 32),
    "target_velocity": (cia402.TARGET_VELOCITY, 32),
    "current_actual_value": (cia402.CURRENT_ACTUAL_VALUE, 16),
    "additional_position_actual_value": (cia402.ADDITIONAL_POSITION_ACTUAL_VALUE, 32),  # sub-index 1: the load encoder
}
#: Sub-index of the mapped entry where it is not 0 (an ARRAY object's first element).
PDO_SUBINDEX = {"additional_position_actual_value": 1}
#: What each cyclic mode needs in its RPDOs (CiA 402-2: 0x607A in csp, 0x60FF in csv, 0x6071 in cst).
MODE_TARGET = {"csp": "target_position", "csv": "target_velocity", "cst": "target_torque"}

#: Effects the feed-forward can invert: the ones that are a load force of the rigid state.
FEEDFORWARD_EFFECTS = tuple(LOAD_FORCE_MODELS)


class ConfigError(ValueError):
    """A bad configuration value; ``key`` is its dotted path (``axes.X1.node_id``)."""

    def __init__(self, key: str, message: str, source: str = "") -> None:
        self.key = key
        self.detail = message
        self.source = source
        where = f" (in {source})" if source else ""
        super().__init__(f"{key}: {message}{where}" if key else f"{message}{where}")


# ----------------------------------------------------------------------------------------------
# The configuration, as frozen dataclasses
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BusConfig:
    kind: str = "can"
    interface: str = "virtual"  # a python-can interface name
    channel: str = "servonet"
    bitrate: int = 1_000_000  # bit/s
    #: The master faults the machine after this many cycles in a row without an axis's TPDO1
    #: while it moves or the axis is enabled: a drive cut off the bus is otherwise only
    #: noticed by the heartbeat consumer (0x1016), and the machine moves blind for that long.
    missing_tpdo_cycles: int = 3


@dataclass(frozen=True)
class ScalingConfig:
    """The factor group of CiA 402 (SI at the load <-> encoder counts), and the rated torque."""

    encoder_increments: int = 10_000  # 0x608F:1, per ``motor_revolutions``
    motor_revolutions: int = 1  # 0x608F:2
    gear_motor_revolutions: int = 1  # 0x6091:1
    gear_shaft_revolutions: int = 1  # 0x6091:2
    feed_um: int = 10_000  # 0x6092:1, travel per ``feed_shaft_revolutions`` (the screw lead)
    feed_shaft_revolutions: int = 1  # 0x6092:2
    rated_torque_mnm: int = 1_000  # 0x6076

    def factors(self) -> ScalingFactors:
        return ScalingFactors(
            encoder_increments=self.encoder_increments, motor_revolutions=self.motor_revolutions,
            gear_motor_revolutions=self.gear_motor_revolutions,
            gear_shaft_revolutions=self.gear_shaft_revolutions, feed_um=self.feed_um,
            feed_shaft_revolutions=self.feed_shaft_revolutions,
            rated_torque_mnm=self.rated_torque_mnm)

    @property
    def counts_per_m(self) -> float:
        return self.factors().counts_per_m


@dataclass(frozen=True)
class LimitsConfig:
    position_min_m: float = -math.inf  # 0x607D:1
    position_max_m: float = math.inf  # 0x607D:2
    velocity_m_s: float = 0.5
    acceleration_m_s2: float = 5.0
    jerk_m_s3: float = 200.0
    following_error_window_m: float = 0.001  # 0x6065
    #: 0x6085, the quick-stop ramp (a quick stop, and the fault reaction 0x605E = 2). The drive's
    #: own default, 50e6 counts/s^2, is 50 m/s^2 only at 1e6 counts/m; a finer encoder made it a
    #: crawl (the up-axis's 1 nm counts: 0.05 m/s^2, 1.7 s and 69 mm to stop from 83 mm/s).
    #: None: 50 m/s^2, or the most 0x6085's UNSIGNED32 counts can hold.
    quick_stop_deceleration_m_s2: float | None = None


@dataclass(frozen=True)
class FeedForwardConfig:
    """Switches and gains of each feed-forward term, and the model it inverts.

    ``mass_kg`` and ``effects`` are the master's model (identified, e.g. by the twin). None is
    "not in the file": the emulator's assembly gives the plant's values there (the moving mass,
    motor included, and the plant's load-force effects: the perfectly identified case), see
    ``emulator.machine_file``; a master without an emulated plant needs them in the file.
    """

    velocity: bool = True
    acceleration: bool = True
    friction: bool = True
    cogging: bool = True
    load: bool = True  # position-dependent and constant load forces (spring, offset)
    timing: bool = True  # the csp set-point lead (master.feedforward.SetpointLead)
    velocity_gain: float = 1.0
    acceleration_gain: float = 1.0
    friction_gain: float = 1.0
    cogging_gain: float = 1.0
    load_gain: float = 1.0
    friction_v_eps_m_s: float = 0.001  # velocity scale of the smooth sign tanh(v / v_eps)
    mass_kg: float | None = None
    effects: tuple[LoadForceModel, ...] | None = None


@dataclass(frozen=True)
class EffectData:
    """One entry of ``[axes.X.plant.effects]`` as the file gives it: a name and its numbers.

    ``index`` is the position in a list of harmonics (``cogging = [{...}, {...}]``), None for a
    single table. What the name and the parameters mean is the drive's plant vocabulary.
    """

    name: str
    params: Mapping[str, float]
    index: int | None = None


@dataclass(frozen=True)
class MotorConfig:
    """``[axes.X.motor]``: the motor's kind and its data-sheet values as the file gives them
    (the drive's motor model names them; lead and gear come from the scaling)."""

    kind: str = "rotary"
    params: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class PlantConfig:
    """The emulated mechanics of one axis: the load mass and its effects.

    ``mass_kg`` is what the axis carries (carriage, payload, its share of a beam), without the
    motor: the drive adds the rotor's reflected inertia or the forcer (``AxisConfig.motor``).
    The effects are data (:class:`EffectData`); the emulator builds the drive's effects of them.
    """

    mass_kg: float = 10.0
    effects: tuple[EffectData, ...] = ()
    #: A load-side encoder (published as 0x60E4:1), counts per metre of the load coordinate
    #: (a joint behind a ``linkage``: per metre of ``arm x angle``); 0: none.
    load_encoder_counts_per_m: float = 0.0

    def effect(self, name: str) -> EffectData | None:
        return next((e for e in self.effects if e.name == name), None)


@dataclass(frozen=True)
class HomingConfig:
    """Homing mode: the drive's objects in SI, and where the emulated plant has its switches."""

    method: int = 37  # 0x6098
    speed_switch_m_s: float = 0.02  # 0x6099:1
    speed_zero_m_s: float = 0.002  # 0x6099:2
    acceleration_m_s2: float = 0.5  # 0x609A
    home_offset_m: float = 0.0  # 0x607C
    timeout_s: float = 60.0
    home_switch_m: float | None = None  # edge of a one-edge home switch (methods 3..6, 19..22)
    home_cam_m: tuple[float, float] | None = None  # edges of a cam (methods 7..14, 23..30)
    negative_limit_m: float | None = None  # the limit switches (active beyond these positions)
    positive_limit_m: float | None = None
    index_pulse: bool = True
    index_period_m: float | None = None  # None: one index mark per motor revolution
    index_offset_m: float = 0.0  # position of the first index mark

    def home_switch_window_m(self) -> tuple[float, float] | None:
        """Where the emulated home switch is active (low, high), from the method's switch kind.

        A one-edge switch is active on one side of ``home_switch_m`` up to the limit switch on
        that side (or without bound); a cam between its edges. None when the method uses no
        home switch.
        """
        spec = METHOD_SPECS.get(self.method)
        if spec is None:
            return None
        if spec.switch is Switch.POSITIVE_HOME and self.home_switch_m is not None:
            high = self.positive_limit_m if self.positive_limit_m is not None else math.inf
            return (self.home_switch_m, high)
        if spec.switch is Switch.NEGATIVE_HOME and self.home_switch_m is not None:
            low = self.negative_limit_m if self.negative_limit_m is not None else -math.inf
            return (low, self.home_switch_m)
        if spec.switch is Switch.HOME_CAM:
            return self.home_cam_m
        return None


@dataclass(frozen=True)
class PdoMapping:
    """One PDO: the CiA 402 objects mapped in it, in order."""

    objects: tuple[str, ...]

    @property
    def entries(self) -> tuple[tuple[int, int, int], ...]:
        """(index, subindex, bit length) of each mapped object, as 0x1600/0x1A00 hold them."""
        return tuple((PDO_OBJECTS[o][0], PDO_SUBINDEX.get(o, 0), PDO_OBJECTS[o][1])
                     for o in self.objects)

    @property
    def length_bits(self) -> int:
        return sum(PDO_OBJECTS[o][1] for o in self.objects)

    @property
    def length_bytes(self) -> int:
        return (self.length_bits + 7) // 8


@dataclass(frozen=True)
class PdoConfig:
    """The cyclic PDOs of one axis, all synchronous (transmission type 1: every SYNC)."""

    rpdo: tuple[PdoMapping, ...] = (
        PdoMapping(("controlword", "target_position", "torque_offset")),)
    tpdo: tuple[PdoMapping, ...] = (
        PdoMapping(("statusword", "position_actual_value", "torque_actual_value")),)


@dataclass(frozen=True)
class ShapingConfig:
    kind: str = "none"
    frequency_hz: float = 10.0
    damping_ratio: float = 0.0


@dataclass(frozen=True)
class LearningConfig:
    """``[axes.X.learning]``: the axis's settings for ``servonet learn`` (master.learning). A
    key left out takes the command's option, else the learning's default; an option given on
    the command line wins over the file."""

    q_cutoff_hz: float | None = None
    q_order: int | None = None
    learning_factor: float | None = None
    #: Other load masses the motion meets (a joint: its load inertia at other poses, in the
    #: axis's units), besides the file's ``plant.mass_kg``: the convergence norm must hold on
    #: each, since the learning's L is built on the file's one.
    check_load_mass_kg: tuple[float, ...] = ()


@dataclass(frozen=True)
class AxisConfig:
    name: str
    node_id: int
    mode: str = "csp"
    scaling: ScalingConfig = field(default_factory=ScalingConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    #: The drive's loop parameters as the file gives them (the drive's LoopConfig names them).
    loops: Mapping[str, float] = field(default_factory=dict)
    feedforward: FeedForwardConfig = field(default_factory=FeedForwardConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    homing: HomingConfig = field(default_factory=HomingConfig)
    pdo: PdoConfig = field(default_factory=PdoConfig)
    shaping: ShapingConfig = field(default_factory=ShapingConfig)
    motor: MotorConfig = field(default_factory=MotorConfig)
    controller: ControllerConfig | None = None
    learning: LearningConfig = field(default_factory=LearningConfig)

    @property
    def counts_per_m(self) -> float:
        return self.scaling.counts_per_m

    @property
    def index_period_m(self) -> float:
        """Spacing of the index marks (one per motor revolution unless the file says otherwise)."""
        if self.homing.index_period_m is not None:
            return self.homing.index_period_m
        return self.scaling.factors().counts_per_motor_rev / self.counts_per_m


@dataclass(frozen=True)
class GantryConfig:
    """Two parallel axes driving one beam, a slider axis on the beam."""

    axes: tuple[str, str]
    slider_axis: str
    beam_length_m: float = 0.6
    m1_kg: float = 15.0  # carriage of the first gantry axis
    m2_kg: float = 15.0  # carriage of the second
    beam_mass_kg: float = 10.0
    slider_mass_kg: float = 5.0
    yaw_stiffness_n_m_rad: float = 1.0e4
    yaw_damping_n_m_s_rad: float = 5.0
    max_skew_m: float = 0.0005  # |x1 - x2| beyond which the master faults the gantry
    sync: str = "coordinated"
    #: Where the second axis's home reference sits relative to the first's, measured once at
    #: commissioning (with a square or a laser); squaring after homing corrects it, m.
    home_skew_m: float = 0.0

    @property
    def yaw_inertia_kg_m2(self) -> float:
        """Beam (uniform rod) and both carriages at its ends, slider at the centre."""
        half = self.beam_length_m / 2.0
        return self.beam_mass_kg * self.beam_length_m**2 / 12.0 + (self.m1_kg + self.m2_kg) * half**2


@dataclass(frozen=True)
class MqttConfig:
    """Telemetry to an MQTT broker (``servonetd/mqtt.py``); the TLS options carry mosquitto's names
    (``--cafile``, ``--cert``/``certfile``, ``--key``/``keyfile``, ``--insecure``), as
    ``servonetd.mqtt.TlsOptions`` does. Empty strings mean "not set". Topics are
    ``servonet/<machine name>/...``."""

    enabled: bool = False
    host: str = "localhost"
    port: int = 1883
    username: str = ""
    password: str = ""
    client_id: str = "servonet"
    keepalive_s: int = 10
    cafile: str = ""
    certfile: str = ""
    keyfile: str = ""
    insecure: bool = False  # no host-name check of the broker's certificate
    rate_hz: float = 50.0

    @property
    def tls(self) -> bool:
        return bool(self.cafile)


@dataclass(frozen=True)
class TraceConfig:
    enabled: bool = False
    directory: str = "traces"
    formats: tuple[str, ...] = ("candump",)


@dataclass(frozen=True)
class MachineConfig:
    name: str
    cycle_s: float
    bus: BusConfig
    axes: tuple[AxisConfig, ...]
    gantry: GantryConfig | None = None
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    trace: TraceConfig = field(default_factory=TraceConfig)
    source: str = ""

    def axis(self, name: str) -> AxisConfig:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(f"no axis {name!r}; axes are {', '.join(a.name for a in self.axes)}")

    def axis_by_node(self, node_id: int) -> AxisConfig:
        for a in self.axes:
            if a.node_id == node_id:
                return a
        raise KeyError(f"no axis with node ID {node_id}")

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)


# ----------------------------------------------------------------------------------------------
# Reading: a table that knows its path and refuses what it does not consume
# ----------------------------------------------------------------------------------------------
def _type_name(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


class _Table:
    def __init__(self, data: Mapping[str, Any], path: str, source: str) -> None:
        self.data = data
        self.path = path
        self.source = source
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ConfigError:
        return ConfigError(self.key(name) if name else self.path, message, self.source)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = None) -> Any:
        self.used.add(name)
        return self.data.get(name, default)

    def missing(self, name: str, what: str) -> ConfigError:
        """A required key is absent: blame a misspelt key nearby if there is one."""
        spare = [k for k in self.data if k not in self.used]
        near = difflib.get_close_matches(name, spare, n=1, cutoff=0.6)
        if near:
            return self.error(near[0], f"unknown key (did you mean {name}?)")
        return self.error(name, f"missing ({what} is required)")

    def table(self, name: str, *, required: bool = False) -> _Table:
        self.used.add(name)
        value = self.data.get(name)
        if value is None:
            if required:
                raise self.error(name, "missing (a table is required here)")
            value = {}
        if not isinstance(value, dict):
            raise self.error(name, f"expected a table, got {_type_name(value)}")
        return _Table(value, self.key(name), self.source)

    def boolean(self, name: str, default: bool) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {_type_name(value)} {value!r}")
        return value

    def string(self, name: str, default: str | None, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(name, default)
        if value is None:
            raise self.missing(name, "a string")
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {_type_name(value)} {value!r}")
        if choices is not None and value not in choices:
            hint = difflib.get_close_matches(value, choices, n=1)
            did = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise self.error(name, f"{value!r} is not one of {', '.join(map(repr, choices))}{did}")
        return value

    def integer(self, name: str, default: int | None, lo: int | None = None,
                hi: int | None = None) -> int:
        value = self.raw(name, default)
        if value is None:
            raise self.missing(name, "an integer")
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {_type_name(value)} {value!r}")
        _check_range(self, name, value, lo, hi)
        return value

    def number(self, name: str, default: float | None, lo: float | None = None,
               hi: float | None = None, *, positive: bool = False) -> float:
        value = self.raw(name, default)
        if value is None:
            raise self.missing(name, "a number")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(name, f"expected a number, got {_type_name(value)} {value!r}")
        value = float(value)
        if math.isnan(value):
            raise self.error(name, "nan is not a value")
        if positive and not value > 0.0:
            raise self.error(name, f"{_fmt(value)} must be positive")
        _check_range(self, name, value, lo, hi)
        return value

    def numbers(self) -> dict[str, float]:
        """Every key not read yet as a number (a table of named values checked elsewhere)."""
        return {name: self.number(name, None) for name in list(self.data) if name not in self.used}

    def optional_number(self, name: str, *, positive: bool = False) -> float | None:
        if self.has(name):
            return self.number(name, None, positive=positive)
        self._touch(name)
        return None

    def _touch(self, name: str) -> None:
        self.used.add(name)

    def finish(self) -> None:
        """Refuse every key not consumed, suggesting the nearest known one."""
        known = sorted(self.used)
        for name in self.data:
            if name not in self.used:
                hint = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
                did = f" (did you mean {hint[0]}?)" if hint else ""
                raise self.error(name, f"unknown key{did}")


def _fmt(value: float | int) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _check_range(t: _Table, name: str, value: float, lo: float | None, hi: float | None) -> None:
    if lo is not None and hi is not None and not lo <= value <= hi:
        raise t.error(name, f"{_fmt(value)} is outside {_fmt(lo)}..{_fmt(hi)}")
    if lo is not None and value < lo:
        raise t.error(name, f"{_fmt(value)} is below the minimum {_fmt(lo)}")
    if hi is not None and value > hi:
        raise t.error(name, f"{_fmt(value)} is above the maximum {_fmt(hi)}")


# ----------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------
def _parse_bus(t: _Table) -> BusConfig:
    kind = t.string("kind", "can", BUS_KINDS)
    interface = t.string("interface", "virtual")
    if kind == "can" and interface not in can.VALID_INTERFACES:
        hint = difflib.get_close_matches(interface, sorted(can.VALID_INTERFACES), n=1)
        did = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise t.error("interface", f"{interface!r} is not a python-can interface{did}")
    channel_raw = t.raw("channel", "servonet")
    if isinstance(channel_raw, bool) or not isinstance(channel_raw, str | int):
        raise t.error("channel", f"expected a string or an integer, got {_type_name(channel_raw)}")
    if kind == "can":
        bitrate = t.integer("bitrate", 1_000_000)
        if bitrate not in CAN_BITRATES:
            raise t.error("bitrate", f"{bitrate} bit/s is not a CAN bit rate (one of "
                          f"{', '.join(map(str, CAN_BITRATES))})")
    else:
        bitrate = t.integer("bitrate", ETHERCAT_BITRATE)
        if bitrate != ETHERCAT_BITRATE:
            raise t.error("bitrate", f"{bitrate} bit/s: the EtherCAT-like bus runs at 100 Mbit/s "
                          f"({ETHERCAT_BITRATE})")
    missing = t.integer("missing_tpdo_cycles", BusConfig.missing_tpdo_cycles, 1, 1000)
    t.finish()
    return BusConfig(kind, interface, str(channel_raw), bitrate, missing)


def _parse_scaling(t: _Table) -> ScalingConfig:
    d = ScalingConfig()
    kw = {name: t.integer(name, getattr(d, name), 1, 2**32 - 1)
          for name in ("encoder_increments", "motor_revolutions", "gear_motor_revolutions",
                       "gear_shaft_revolutions", "feed_um", "feed_shaft_revolutions")}
    kw["rated_torque_mnm"] = t.integer("rated_torque_mnm", d.rated_torque_mnm, 1, 2**32 - 1)
    t.finish()
    return ScalingConfig(**kw)


def _parse_limits(t: _Table, counts_per_m: float) -> LimitsConfig:
    d = LimitsConfig()
    lo = t.number("position_min_m", d.position_min_m)
    hi = t.number("position_max_m", d.position_max_m)
    if not lo < hi:
        raise t.error("position_max_m", f"{_fmt(hi)} must be above position_min_m = {_fmt(lo)}")
    # 0x607D holds INTEGER32 counts: a finite limit must fit
    for name, value in (("position_min_m", lo), ("position_max_m", hi)):
        if math.isfinite(value) and abs(value * counts_per_m) > 2**31 - 1:
            raise t.error(name, f"{_fmt(value)} m is {value * counts_per_m:.0f} counts, beyond "
                          "the INTEGER32 of 0x607D")
    limits = LimitsConfig(
        position_min_m=lo, position_max_m=hi,
        velocity_m_s=t.number("velocity_m_s", d.velocity_m_s, positive=True),
        acceleration_m_s2=t.number("acceleration_m_s2", d.acceleration_m_s2, positive=True),
        jerk_m_s3=t.number("jerk_m_s3", d.jerk_m_s3, positive=True),
        following_error_window_m=t.number("following_error_window_m", d.following_error_window_m,
                                          positive=True),
        quick_stop_deceleration_m_s2=t.optional_number("quick_stop_deceleration_m_s2", positive=True),
    )
    qs = limits.quick_stop_deceleration_m_s2
    if qs is not None and round(qs * counts_per_m) > 2**32 - 1:
        raise t.error("quick_stop_deceleration_m_s2", f"{_fmt(qs)} m/s^2 is {qs * counts_per_m:.0f} counts/s^2, "
                      "beyond the UNSIGNED32 of 0x6085")
    t.finish()
    return limits


def _parse_loops(t: _Table) -> dict[str, float]:
    """The drive's loop parameters: numbers by name (the emulator checks names and rules)."""
    return t.numbers()


def _parse_motor(t: _Table) -> MotorConfig:
    kind = t.string("kind", "rotary", MOTOR_KINDS)
    for name in ("lead_m", "gear_ratio"):
        if t.has(name):
            raise t.error(name, "set by the scaling (axes.<axis>.scaling.feed_um and the gear), "
                          "not here")
    return MotorConfig(kind, t.numbers())


def _effect_items(t: _Table, name: str) -> list[tuple[str, int | None, dict[str, Any]]]:
    """(path, list index, parameter table) of each entry under effect ``name``."""
    value = t.raw(name)
    items: list[tuple[str, int | None, Any]]
    if isinstance(value, list):
        items = [(f"{name}[{i}]", i, v) for i, v in enumerate(value)]
    else:
        items = [(name, None, value)]
    for path, _i, params in items:
        if not isinstance(params, dict):
            raise t.error(path, f"expected a table of parameters, got {_type_name(params)}")
    return items


def _parse_plant(t: _Table) -> PlantConfig:
    mass = t.number("mass_kg", PlantConfig.mass_kg, positive=True)
    et = t.table("effects")
    effects = [EffectData(name, _Table(params, et.key(path), t.source).numbers(), index)
               for name in list(et.data) for path, index, params in _effect_items(et, name)]
    load_encoder = t.number("load_encoder_counts_per_m", 0.0, 0.0)
    t.finish()
    return PlantConfig(mass, tuple(effects), load_encoder)


def _parse_model_effects(t: _Table) -> tuple[LoadForceModel, ...]:
    """``[axes.X.feedforward.effects]``: the master's load-force model (master/load_model.py)."""
    models: list[LoadForceModel] = []
    for name in list(t.data):
        if name not in LOAD_FORCE_MODELS:
            hint = difflib.get_close_matches(name, sorted(LOAD_FORCE_MODELS), n=1)
            did = f" (did you mean {hint[0]}?)" if hint else ""
            raise t.error(name, f"{name} is not a load force the feed-forward can model (one of "
                          f"{', '.join(LOAD_FORCE_MODELS)}){did}")
        if isinstance(t.data[name], list) and name != "cogging":
            raise t.error(name, "only cogging may list several harmonics")
        for path, _index, params in _effect_items(t, name):
            p = _Table(params, t.key(path), t.source)
            values: dict[str, float] = {}
            for param in parameter_names(name):
                if p.has(param):
                    values[param] = p.number(param, None)
                p.used.add(param)  # every parameter is optional (the model has defaults)
            p.finish()
            model = load_force_model(name, values)
            for param, problem in model.problems():
                raise p.error(param, problem)
            models.append(model)
    t.used.update(t.data)
    return tuple(models)


def _parse_feedforward(t: _Table) -> FeedForwardConfig:
    d = FeedForwardConfig()
    switches: dict[str, Any] = {name: t.boolean(name, getattr(d, name))
                                for name in ("velocity", "acceleration", "friction", "cogging", "load",
                                             "timing")}
    gains: dict[str, Any] = {name: t.number(name, getattr(d, name), 0.0, 2.0)
                             for name in ("velocity_gain", "acceleration_gain", "friction_gain", "cogging_gain",
                          "load_gain")}
    v_eps = t.number("friction_v_eps_m_s", d.friction_v_eps_m_s, positive=True)
    # left out: None, "not in the file" (the emulator gives the plant's values there)
    mass: float | None = None
    effects: tuple[LoadForceModel, ...] | None = None
    if t.has("mass_kg"):
        mass = t.number("mass_kg", None, positive=True)
    if t.has("effects"):
        effects = _parse_model_effects(t.table("effects"))
    t.used.update(("mass_kg", "effects"))
    t.finish()
    return FeedForwardConfig(**switches, **gains, friction_v_eps_m_s=v_eps, mass_kg=mass,
                             effects=effects)


def _parse_homing(t: _Table, limits: LimitsConfig) -> HomingConfig:
    d = HomingConfig()
    method = t.integer("method", d.method)
    if not is_supported(method):
        raise t.error("method", f"{method} is not a supported 0x6098 homing method (1..14, 17..30, "
                      "33, 34, 35, 37)")
    speed_switch = t.number("speed_switch_m_s", d.speed_switch_m_s, positive=True)
    speed_zero = t.number("speed_zero_m_s", d.speed_zero_m_s, positive=True)
    if speed_zero > speed_switch:
        raise t.error("speed_zero_m_s", f"{_fmt(speed_zero)} m/s is above speed_switch_m_s = "
                      f"{_fmt(speed_switch)} m/s (0x6099:2 is the slow final approach)")
    for name, value in (("speed_switch_m_s", speed_switch), ("speed_zero_m_s", speed_zero)):
        if value > limits.velocity_m_s:
            raise t.error(name, f"{_fmt(value)} m/s is above limits.velocity_m_s")
    accel = t.number("acceleration_m_s2", d.acceleration_m_s2, positive=True)
    offset = t.number("home_offset_m", d.home_offset_m)
    timeout = t.number("timeout_s", d.timeout_s, positive=True)
    home = t.optional_number("home_switch_m")
    cam_raw = t.raw("home_cam_m")
    cam: tuple[float, float] | None = None
    if cam_raw is not None:
        if (not isinstance(cam_raw, list) or len(cam_raw) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in cam_raw)):
            raise t.error("home_cam_m", "expected [left_edge_m, right_edge_m]")
        cam = (float(cam_raw[0]), float(cam_raw[1]))
        if not cam[0] < cam[1]:
            raise t.error("home_cam_m", f"left edge {cam[0]} must be below the right edge {cam[1]}")
    neg = t.optional_number("negative_limit_m")
    pos = t.optional_number("positive_limit_m")
    if neg is not None and pos is not None and not neg < pos:
        raise t.error("positive_limit_m", f"{_fmt(pos)} must be above negative_limit_m = {_fmt(neg)}")
    index = t.boolean("index_pulse", d.index_pulse)
    period = t.optional_number("index_period_m")
    if period is not None and period <= 0:
        raise t.error("index_period_m", f"{_fmt(period)} must be positive")
    index_offset = t.number("index_offset_m", d.index_offset_m)
    spec = METHOD_SPECS.get(method)
    if spec is not None:
        need = {Switch.NEGATIVE_LIMIT: ("negative_limit_m", neg),
                Switch.POSITIVE_LIMIT: ("positive_limit_m", pos),
                Switch.POSITIVE_HOME: ("home_switch_m", home),
                Switch.NEGATIVE_HOME: ("home_switch_m", home),
                Switch.HOME_CAM: ("home_cam_m", cam)}.get(spec.switch)
        if need is not None and need[1] is None:
            raise t.error(need[0], f"missing: homing method {method} uses the "
                          f"{spec.switch.value}")
        if spec.reversal_limit:
            lim = ("positive_limit_m", pos) if spec.reversal_limit > 0 else ("negative_limit_m", neg)
            if lim[1] is None:
                raise t.error(lim[0], f"missing: homing method {method} reverses on this limit switch")
        if spec.index and not index:
            raise t.error("index_pulse", f"false, but homing method {method} homes on the index pulse")
    for name, at_m in (("home_switch_m", home), ("negative_limit_m", neg), ("positive_limit_m", pos)):
        if at_m is not None and neg is not None and name != "negative_limit_m" and at_m <= neg:
            raise t.error(name, f"{_fmt(at_m)} lies beyond the negative limit switch at {_fmt(neg)}")
        if at_m is not None and pos is not None and name != "positive_limit_m" and at_m >= pos:
            raise t.error(name, f"{_fmt(at_m)} lies beyond the positive limit switch at {_fmt(pos)}")
    t.finish()
    return HomingConfig(method, speed_switch, speed_zero, accel, offset, timeout, home, cam, neg,
                        pos, index, period, index_offset)


def _parse_pdo_list(t: _Table, name: str, default: tuple[PdoMapping, ...]) -> tuple[PdoMapping, ...]:
    raw = t.raw(name)
    if raw is None:
        return default
    if not isinstance(raw, list) or not all(isinstance(p, list) for p in raw):
        raise t.error(name, 'expected an array of PDOs, each an array of object names, e.g. '
                      '[["controlword", "target_position"]]')
    if len(raw) > MAX_PDOS:
        raise t.error(name, f"{len(raw)} PDOs; the pre-defined connection set has {MAX_PDOS}")
    out = []
    for i, objs in enumerate(raw):
        for j, o in enumerate(objs):
            if not isinstance(o, str) or o not in PDO_OBJECTS:
                hint = difflib.get_close_matches(str(o), sorted(PDO_OBJECTS), n=1)
                did = f" (did you mean {hint[0]}?)" if hint else ""
                raise t.error(f"{name}[{i}][{j}]", f"{o!r} is not a mappable CiA 402 object{did}")
        mapping = PdoMapping(tuple(objs))
        if mapping.length_bits > MAX_PDO_BITS:
            raise t.error(f"{name}[{i}]", f"maps {mapping.length_bits} bits; a CAN PDO carries at "
                          f"most {MAX_PDO_BITS}")
        out.append(mapping)
    return tuple(out)


def _parse_pdo(t: _Table, mode: str) -> PdoConfig:
    d = PdoConfig()
    rpdo = _parse_pdo_list(t, "rpdo", d.rpdo)
    tpdo = _parse_pdo_list(t, "tpdo", d.tpdo)
    t.finish()
    target = MODE_TARGET[mode]
    if not any(target in p.objects for p in rpdo):
        raise t.error("rpdo", f"mode {mode} needs {target} (0x{PDO_OBJECTS[target][0]:04X}) "
                      "mapped in an RPDO")
    if not any("controlword" in p.objects for p in rpdo):
        raise t.error("rpdo", "the controlword (0x6040) must be mapped in an RPDO")
    if not any("statusword" in p.objects for p in tpdo):
        raise t.error("tpdo", "the statusword (0x6041) must be mapped in a TPDO")
    return PdoConfig(rpdo, tpdo)


def _parse_shaping(t: _Table, cycle_s: float) -> ShapingConfig:
    d = ShapingConfig()
    kind = t.string("kind", d.kind, SHAPER_KINDS)
    freq = t.number("frequency_hz", d.frequency_hz, positive=True)
    zeta = t.number("damping_ratio", d.damping_ratio, 0.0, 0.99)
    if kind != "none" and not freq < 0.5 / cycle_s:
        raise t.error("frequency_hz", f"{_fmt(freq)} Hz is not below half the cycle rate")
    t.finish()
    return ShapingConfig(kind, freq, zeta)


def _parse_learning(t: _Table, cycle_s: float) -> LearningConfig:
    q_hz = t.optional_number("q_cutoff_hz")
    if q_hz is not None and not 0.0 < q_hz < 0.5 / cycle_s:
        raise t.error("q_cutoff_hz", f"{_fmt(q_hz)} Hz must lie between 0 and the Nyquist "
                      f"frequency {_fmt(0.5 / cycle_s)} Hz")
    order = t.integer("q_order", None, 1, 12) if t.has("q_order") else None
    factor = t.optional_number("learning_factor")
    if factor is not None and not factor > 0.0:
        raise t.error("learning_factor", f"{_fmt(factor)} must be positive")
    masses = t.raw("check_load_mass_kg", [])
    if not isinstance(masses, list):
        raise t.error("check_load_mass_kg", f"expected a list of masses, got {_type_name(masses)}")
    for i, m in enumerate(masses):
        if isinstance(m, bool) or not isinstance(m, int | float) or not m > 0.0:
            raise t.error(f"check_load_mass_kg[{i}]", f"{m!r} is not a positive mass")
    t.finish()
    return LearningConfig(q_hz, order, factor, tuple(float(m) for m in masses))


def _parse_axis(name: str, t: _Table, cycle_s: float) -> AxisConfig:
    node_id = t.integer("node_id", None, NODE_ID_MIN, NODE_ID_MAX)
    mode = t.string("mode", "csp", CONTROL_MODES)
    scaling = _parse_scaling(t.table("scaling"))
    limits = _parse_limits(t.table("limits"), scaling.counts_per_m)
    loops = _parse_loops(t.table("loops"))
    motor = _parse_motor(t.table("motor"))
    plant = _parse_plant(t.table("plant"))
    feedforward = _parse_feedforward(t.table("feedforward"))
    homing = _parse_homing(t.table("homing"), limits)
    pdo = _parse_pdo(t.table("pdo"), mode)
    shaping = _parse_shaping(t.table("shaping"), cycle_s)
    controller = parse_controller(t, mode, pdo, cycle_s)
    learning = _parse_learning(t.table("learning"), cycle_s)
    t.finish()
    return AxisConfig(name, node_id, mode, scaling, limits, loops, feedforward, plant, homing,
                      pdo, shaping, motor, controller, learning)


def _parse_gantry(t: _Table, axes: dict[str, AxisConfig]) -> GantryConfig:
    d_axes = t.raw("axes")
    if (not isinstance(d_axes, list) or len(d_axes) != 2
            or not all(isinstance(a, str) for a in d_axes)):
        raise t.error("axes", "expected the two gantry axes, e.g. [\"X1\", \"X2\"]")
    for i, a in enumerate(d_axes):
        if a not in axes:
            raise t.error(f"axes[{i}]", f"{a!r} is not an axis (axes are {', '.join(axes)})")
    if d_axes[0] == d_axes[1]:
        raise t.error("axes", f"the two gantry axes must differ, got {d_axes[0]!r} twice")
    slider = t.string("slider_axis", None)
    if slider not in axes:
        raise t.error("slider_axis", f"{slider!r} is not an axis (axes are {', '.join(axes)})")
    if slider in d_axes:
        raise t.error("slider_axis", f"{slider!r} is one of the gantry axes; the slider moves "
                      "along the beam")
    d = GantryConfig(("", ""), "")
    g = GantryConfig(
        axes=(d_axes[0], d_axes[1]), slider_axis=slider,
        beam_length_m=t.number("beam_length_m", d.beam_length_m, positive=True),
        m1_kg=t.number("m1_kg", d.m1_kg, positive=True),
        m2_kg=t.number("m2_kg", d.m2_kg, positive=True),
        beam_mass_kg=t.number("beam_mass_kg", d.beam_mass_kg, positive=True),
        slider_mass_kg=t.number("slider_mass_kg", d.slider_mass_kg, positive=True),
        yaw_stiffness_n_m_rad=t.number("yaw_stiffness_n_m_rad", d.yaw_stiffness_n_m_rad, positive=True),
        yaw_damping_n_m_s_rad=t.number("yaw_damping_n_m_s_rad", d.yaw_damping_n_m_s_rad, 0.0),
        max_skew_m=t.number("max_skew_m", d.max_skew_m, positive=True),
        sync=t.string("sync", d.sync, SYNC_SCHEMES),
        home_skew_m=t.number("home_skew_m", d.home_skew_m),
    )
    travel = axes[slider].limits
    if travel.position_max_m - travel.position_min_m > g.beam_length_m:
        raise t.error("beam_length_m", f"{_fmt(g.beam_length_m)} m is shorter than the travel of "
                      f"{slider} (axes.{slider}.limits: {_fmt(travel.position_min_m)}.."
                      f"{_fmt(travel.position_max_m)} m)")
    a1, a2 = axes[g.axes[0]], axes[g.axes[1]]
    if a1.mode != a2.mode:
        raise t.error("axes", f"{a1.name} runs {a1.mode} and {a2.name} {a2.mode}; the gantry pair "
                      "needs one mode")
    t.finish()
    return g


def _parse_mqtt(t: _Table) -> MqttConfig:
    d = MqttConfig()
    m = MqttConfig(
        enabled=t.boolean("enabled", d.enabled),
        host=t.string("host", d.host),
        port=t.integer("port", d.port, 1, 65535),
        username=t.string("username", d.username),
        password=t.string("password", d.password),
        client_id=t.string("client_id", d.client_id),
        keepalive_s=t.integer("keepalive_s", d.keepalive_s, 1, 65535),
        cafile=t.string("cafile", d.cafile),
        certfile=t.string("certfile", d.certfile),
        keyfile=t.string("keyfile", d.keyfile),
        insecure=t.boolean("insecure", d.insecure),
        rate_hz=t.number("rate_hz", d.rate_hz, positive=True),
    )
    if not m.host:
        raise t.error("host", "must not be empty")
    if m.password and not m.username:
        raise t.error("password", "given without a username")
    if bool(m.certfile) != bool(m.keyfile):
        missing = "keyfile" if m.certfile else "certfile"
        raise t.error(missing, "missing: a client certificate needs both certfile and keyfile")
    if m.certfile and not m.cafile:
        raise t.error("cafile", "missing: a client certificate is only used over TLS (set cafile)")
    if m.insecure and not m.cafile:
        raise t.error("insecure", "true without TLS (no cafile): there is no certificate to check")
    t.finish()
    return m


def _parse_trace(t: _Table) -> TraceConfig:
    d = TraceConfig()
    enabled = t.boolean("enabled", d.enabled)
    directory = t.string("directory", d.directory)
    formats_raw = t.raw("formats", list(d.formats))
    if not isinstance(formats_raw, list):
        raise t.error("formats", f"expected an array of formats, got {_type_name(formats_raw)}")
    for i, f in enumerate(formats_raw):
        if f not in TRACE_FORMATS:
            raise t.error(f"formats[{i}]", f"{f!r} is not one of {', '.join(TRACE_FORMATS)}")
    t.finish()
    return TraceConfig(enabled, directory, tuple(formats_raw))


def parse_config(data: Mapping[str, Any], source: str = "") -> MachineConfig:
    """Build a :class:`MachineConfig` from the parsed TOML mapping; ``source`` names the file."""
    root = _Table(data, "", source)
    name = root.string("name", "machine")
    # the name is a topic level of the telemetry (servonet/<name>/...) and a file-name stem
    if not name or any(c in name for c in "/#+") or name != name.strip():
        raise root.error("name", f"{name!r} must be a non-empty word without /, # or + (it is an "
                         "MQTT topic level)")
    bus = _parse_bus(root.table("bus"))
    # EtherCAT's distributed clocks take the cycle in ns (SYNC0 cycle time, 0x1C32:02) and run
    # down to 62.5 us (16 kHz, seed-machines.md 4.1); CANopen's 0x1006 holds whole microseconds
    ethercat = bus.kind == "ethercat"
    cycle_s = root.number("cycle_s", 0.001, 62.5e-6 if ethercat else 1e-4, 1.0)
    unit_s, unit = (1e-9, "nanoseconds (0x1C32:02 holds ns)") if ethercat else (
        1e-6, "microseconds (0x1006 holds µs)")
    if abs(cycle_s / unit_s - round(cycle_s / unit_s)) > 1e-6:
        raise root.error("cycle_s", f"{cycle_s!r} s is not a whole number of {unit}")
    if not root.has("axes"):
        raise root.error("axes", "missing (a machine needs at least one axis)")
    axes_t = root.table("axes")
    if not axes_t.data:
        raise root.error("axes", "empty (a machine needs at least one axis)")
    axes: dict[str, AxisConfig] = {}
    by_node: dict[int, str] = {}
    for axis_name in axes_t.data:
        axis = _parse_axis(axis_name, axes_t.table(axis_name), cycle_s)
        if axis.node_id in by_node:
            raise ConfigError(f"axes.{axis_name}.node_id", f"{axis.node_id} is already used by "
                              f"axes.{by_node[axis.node_id]}", source)
        by_node[axis.node_id] = axis_name
        axes[axis_name] = axis
    gantry = _parse_gantry(root.table("gantry"), axes) if root.has("gantry") else None
    root.used.add("gantry")
    mqtt = _parse_mqtt(root.table("mqtt"))
    trace = _parse_trace(root.table("trace"))
    root.finish()
    return MachineConfig(name, cycle_s, bus, tuple(axes.values()), gantry, mqtt, trace, source)


def load_config(path: str | Path) -> MachineConfig:
    """Read and check a machine file; TOML syntax errors become :class:`ConfigError` too."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("", f"machine file {str(p)!r} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"not valid TOML: {exc}", str(p)) from None
    return parse_config(data, str(p))


def shipped_machine_path(file_name: str) -> Path:
    """A machine file shipped in ``master/machines`` (``"fin_actuator.toml"``)."""
    return Path(str(resources.files("master.machines").joinpath(file_name)))


def default_config_path() -> Path:
    return shipped_machine_path(DEFAULT_MACHINE)


def default_config() -> MachineConfig:
    """The shipped gantry XY stage (``master/machines/default_gantry.toml``)."""
    return load_config(default_config_path())


def replace_in(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """A deep copy of ``data`` with the value at ``dotted`` (``axes.X1.node_id``) replaced.

    A helper for tests and tools that vary one key of a machine file.
    """
    out = copy.deepcopy(data)
    node = out
    *parents, last = dotted.split(".")
    for k in parents:
        node = node.setdefault(k, {})
    node[last] = value
    return out

