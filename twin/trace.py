"""A fieldbus trace as an experiment: candump ``.log``, SocketCAN ``.pcap`` or an EtherCAT line's
Ethernet ``.pcap``, + machine file.

What is read, per SYNC cycle, for the axis's node (CiA 301 pre-defined connection set):

* RPDO1 (0x200 + node): target position (0x607A) and, when mapped, torque offset (0x60B2);
* TPDO1 (0x180 + node): position actual (0x6064) and torque actual (0x6077), statusword;
* SDO downloads (0x600 + node): modes of operation (0x6060), the csp velocity feed-forward
  gain (0x2100).

The frames are read by the project's trace readers (:func:`fieldbus.trace.can_trace.read_trace`:
python-can's candump reader, our pcap reader; for a machine on the EtherCAT-like bus,
:class:`fieldbus.trace.ethercat_view.EthercatCanopenReader`, which reads the same CiA 301 frames
back out of the line's process image and CoE mailboxes, each PDO's length by the file's
mapping: the SYNC is the cycle's input frame, the cycle's timing that of the CAN case); the PDOs are unpacked by the machine file's
mapping as the master itself packs and unpacks them (:mod:`master.axis`); SDO frames are
decoded by :func:`fieldbus.trace.decode.decode`. Counts and per mille become metres and
newtons through the file's factor group.

The experiment is the longest run of cycles in the axis's cyclic mode (csp), operation
enabled, with both PDOs in every cycle. A homing run before it shifts 0x6064 by the home
offset in one cycle; that jump is measured and taken out, so that positions (and so cogging
phases, spring rest positions) are in the plant's own frame, the one the emulator's plant
uses. Without a homing run in the trace the trace's frame is the plant's.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from fieldbus.cia402.modes import ModesOfOperation
from fieldbus.cia402.pds import PdsState, state_from_statusword
from fieldbus.trace.can_trace import read_trace
from fieldbus.trace.decode import decode
from fieldbus.trace.ethercat_view import EthercatCanopenReader
from master.axis import RPDO_CODES, Axis, pdo_struct
from master.config import AxisConfig, ConfigError, MachineConfig
from twin.drive_replay import DriveExperiment, DriveLoop

COB_SYNC = 0x080
MODES_OF_OPERATION = 0x6060
CSP_VELOCITY_FEEDFORWARD = 0x2100  # drives.node: the csp velocity feed-forward gain, per mille
_MODE_CODES = {"csp": ModesOfOperation.CYCLIC_SYNC_POSITION}
#: cycles left out after the switch into the cyclic mode (the master's hold settles)
SETTLE_CYCLES = 3


class TraceError(ValueError):
    """A trace that cannot be an experiment; the message says what is missing."""


@dataclass
class _Cycles:
    t_s: np.ndarray
    target: np.ndarray  # counts, NaN where no RPDO1
    torque_offset: np.ndarray  # per mille
    position: np.ndarray  # counts, NaN where no TPDO1
    torque: np.ndarray  # per mille
    statusword: np.ndarray
    mode: np.ndarray  # 0x6060 in effect
    vff_gain: float | None  # 0x2100 as last written, 1


def find_axis(config: MachineConfig, name: str) -> AxisConfig:
    for axis in config.axes:
        if axis.name == name:
            return axis
    raise ConfigError("--axis", f"{name!r} is not an axis of the machine file (axes: "
                      f"{', '.join(a.name for a in config.axes)})", config.source)


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def trace_frames(path: Path, config: MachineConfig) -> Iterable[can.Message]:
    """The CiA 301 frames of a trace of ``config``'s bus, in bus order: a CAN trace's as they
    are; an EtherCAT capture's as the link carried them (each PDO's length by the file)."""
    if config.bus.kind == "ethercat":
        lengths = {a.node_id: ([p.length_bytes for p in a.pdo.rpdo], [p.length_bytes for p in a.pdo.tpdo])
                   for a in config.axes}
        return EthercatCanopenReader(path, lengths)
    return read_trace(path)  # [bus] kind = "can" (master.config.BUS_KINDS holds no other)


def read_cycles(path: Path, axis: AxisConfig, cycle_s: float,
                frames: Iterable[can.Message] | None = None) -> _Cycles:
    """Per SYNC cycle the axis's PDO contents and the mode in effect (``frames``: the trace's,
    :func:`trace_frames`; by default read as a CAN trace)."""
    key = f"axes.{axis.name}.pdo"
    if "target_position" not in axis.pdo.rpdo[0].objects:
        raise ConfigError(f"{key}.rpdo", "RPDO1 must map target_position (0x607A): the set-point")
    for name in ("position_actual_value", "torque_actual_value"):
        if name not in axis.pdo.tpdo[0].objects:
            raise ConfigError(f"{key}.tpdo", f"TPDO1 must map {name}: the measurement")
    node = axis.node_id
    view = Axis(axis, cycle_s)  # unpacks TPDO1 by the file's mapping, as the master does
    rpdo = pdo_struct(axis.pdo.rpdo[0], RPDO_CODES, "rpdo", axis.name)
    names = axis.pdo.rpdo[0].objects
    i_target = names.index("target_position")
    i_offset = names.index("torque_offset") if "torque_offset" in names else None
    t: list[float] = []
    rows: list[list[float]] = []
    mode = 0
    vff_gain: float | None = None
    nan = math.nan
    try:
        for msg in frames if frames is not None else read_trace(path):
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            cob = msg.arbitration_id
            if cob == COB_SYNC:
                t.append(float(msg.timestamp))
                rows.append([nan, 0.0, nan, nan, nan, float(mode)])
                continue
            if cob == 0x600 + node:
                d = decode(msg).fields
                if d.get("expedited") and d.get("command") == "initiate download":
                    if d.get("index") == MODES_OF_OPERATION:
                        mode = _signed(int(d["value"]) & 0xFF, 8)
                        if rows:
                            rows[-1][5] = float(mode)
                    elif d.get("index") == CSP_VELOCITY_FEEDFORWARD:
                        vff_gain = int(d["value"]) * 1e-3
                continue
            if not rows:
                continue
            if cob == 0x200 + node and len(msg.data) >= rpdo.size:
                values = rpdo.unpack_from(bytes(msg.data))
                rows[-1][0] = float(values[i_target])
                rows[-1][1] = float(values[i_offset]) if i_offset is not None else 0.0
            elif cob == 0x180 + node:
                view.on_tpdo(1, msg, len(rows))
                rows[-1][2] = float(view.position_counts)
                rows[-1][3] = float(view.torque_per_mille)
                rows[-1][4] = float(view.statusword)
    except (OSError, ValueError) as exc:
        raise TraceError(f"{path}: {exc}") from exc
    if not rows:
        raise TraceError(f"{path}: no SYNC (0x080) frames: the trace has no cycles")
    a = np.array(rows)
    return _Cycles(np.array(t), a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], vff_gain)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True))


def homing_offset_counts(c: _Cycles, axis: AxisConfig, cycle_s: float) -> float:
    """The shift homing put into 0x6064 (counts): the one-cycle jumps of the position in homing
    mode that no motion explains. The homing speeds bound the motion per cycle
    (``[axes.X.homing]``), and the jump is of the home offset's size, far above."""
    pos = c.position
    homing = c.mode == ModesOfOperation.HOMING
    cpm = axis.counts_per_m
    h = axis.homing
    bound = 4.0 * max(h.speed_switch_m_s, h.speed_zero_m_s) * cycle_s * cpm + 10.0
    total = 0.0
    for k in np.nonzero(homing)[0]:
        if k < 4 or k + 4 >= len(pos) or not np.isfinite(pos[k - 4: k + 5]).all():
            continue
        d = np.diff(pos[k - 4: k + 5])  # d[3] = pos[k] - pos[k-1]
        others = np.delete(d, 3)
        jump = d[3] - float(np.median(others))
        if abs(jump) > bound and abs(jump) > 10.0 * (float(np.ptp(others)) + 1.0):
            total += jump
    return total


def coupled_axes(config: MachineConfig, axis_name: str) -> tuple[str, ...]:
    """The other axes whose mechanics the traced one shares in the machine file: the gantry's
    pair and its slider, or the joints of a planar arm; empty for an axis of its own.

    The twin fits one axis: a coupled one's force also moves the others' masses (the beam, the
    slider's share, the links), which the fit takes as mass, friction and whatever else fits
    the residual best. What it names is then the axis as its drive feels it, not its plant."""
    from emulator.machine_file import machine_arm

    groups: list[tuple[str, ...]] = []
    g = config.gantry
    if g is not None:
        groups.append((g.axes[0], g.axes[1], g.slider_axis))
    arm = machine_arm(config)
    if arm is not None:
        groups.append(arm[0])
    for group in groups:
        if axis_name in group:
            return tuple(n for n in group if n != axis_name)
    return ()


def load_trace(path: str | Path, config: MachineConfig, axis_name: str) -> DriveExperiment:
    """The axis's csp run of the trace as an experiment for the twin (see the module doc)."""
    from emulator.build import drive_axis_config

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"trace not found: {path}")
    axis = find_axis(config, axis_name)
    if axis.mode not in _MODE_CODES:
        raise ConfigError(f"axes.{axis.name}.mode", f"{axis.mode!r}: the twin replays the "
                          "drive's csp cascade (mode = \"csp\")", config.source)
    cycle_s = config.cycle_s
    c = read_cycles(path, axis, cycle_s, trace_frames(path, config))
    states = [state_from_statusword(int(s)) if np.isfinite(s) else None for s in c.statusword]
    ok = (c.mode == _MODE_CODES[axis.mode]) & np.isfinite(c.target) & np.isfinite(c.position) \
        & np.array([s is PdsState.OPERATION_ENABLED for s in states])
    # cycle k runs on the RPDO of cycle k-1 (and k-2 for the feed-forward's difference) and
    # ends with the TPDO of cycle k+1: all must be there
    good = ok.copy()
    good[:2] = False
    good[2:] &= ok[1:-1] & ok[:-2]
    good[:-1] &= ok[1:]
    good[-1] = False
    runs = [(a, b) for a, b in _runs(good) if b - a > SETTLE_CYCLES + 50]
    if not runs:
        raise TraceError(f"{path}: no run of {axis.name} (node {axis.node_id}) in {axis.mode} "
                         "with operation enabled, RPDO1 and TPDO1 every cycle: nothing to fit")
    k0, k1 = max(runs, key=lambda r: r[1] - r[0])
    k0 += SETTLE_CYCLES
    ks = np.arange(k0, k1)
    cpm = axis.counts_per_m
    off = homing_offset_counts(c, axis, cycle_s)
    scaling = axis.scaling.factors()
    n_per_mille = scaling.newton_per_mille
    target_m = (c.target[ks - 1] - off) / cpm
    # the drive divides by its interpolation period 0x60C2, the bus cycle, not by the SYNC
    # interval it saw (drives.node: csp velocity feed-forward)
    period = cycle_s
    gain = c.vff_gain
    if gain is None:  # the master writes 0x2100 at boot; a trace that starts later has the file's
        gain = axis.feedforward.velocity_gain if axis.feedforward.velocity else 0.0
    vff = gain * (c.target[ks - 1] - c.target[ks - 2]) / cpm / period
    drive_axis = drive_axis_config(axis, cycle_s)
    loop = DriveLoop.from_axis(drive_axis, cycle_s)
    t = c.t_s[ks + 1] - c.t_s[k0 + 1]
    return DriveExperiment(
        t=t, qg=target_m, qm=(c.position[ks + 1] - off) / cpm, vir=c.torque[ks + 1] * n_per_mille,
        kp=loop.gains.position_kp_1_s, kv=loop.gains.velocity_kp_n_s_m, gtau=1.0, known_v=None,
        name=f"{path.stem}:{axis.name}", force_offset_n=c.torque_offset[ks - 1] * n_per_mille,
        vff_m_s=vff, loop=loop, frame_offset_m=off / cpm, force_step_n=n_per_mille)
