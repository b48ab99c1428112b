"""A traced session on the emulator for the twin's fieldbus tests (issue 14, items 4 and 5).

The machine is the default gantry's X1 on its own (``master/machines/default_gantry.toml``:
the same drive, motor, scaling, loops, feed-forward and PDO mapping, no beam), homed on its
current position (method 37), so that a session is a few seconds of simulated time. The
session is what ``servonet demo`` does (:mod:`emulator.gantry_demo`: boot, enable, home, moves
with feed-forward, shut down) on the same bench (:func:`emulator.bench.make_bench`), with the
moves of the test, and the trace is the bench's candump (:class:`CandumpTrace`).
"""

from __future__ import annotations

from pathlib import Path

from emulator.bench import make_bench
from emulator.machine_file import load_machine
from fieldbus.trace.can_trace import CandumpTrace, Trace
from fieldbus.trace.pcap import EthercatPcapTrace

#: (target m in the homed frame, velocity limit m/s or None for the axis's 0.5 m/s)
ESTIMATION_MOVES: tuple[tuple[float, float | None], ...] = (
    (0.30, None), (0.05, 0.2), (0.20, 0.12), (0.02, None))
#: another recording: other strokes and speeds, for validation
VALIDATION_MOVES: tuple[tuple[float, float | None], ...] = ((0.20, 0.3), (0.40, None), (0.15, 0.2))

#: the plant of the machine file the user has (default gantry X1)
NOMINAL_EFFECTS = {
    "coulomb_friction": {"fc_n": 12.0},
    "viscous_friction": {"fv_n_s_m": 30.0},
    "cogging": {"amplitude_n": 1.5, "period_m": 0.0025, "phase_rad": 0.0},
}

_MACHINE = """\
# X1 of the default gantry on its own (tests/twin/trace_session.py)
name = "x1_alone"
cycle_s = 0.001

[bus]
{bus}

[axes.X1]
node_id = 1
mode = "csp"

[axes.X1.scaling]
encoder_increments = 10_000
feed_um = 10_000
rated_torque_mnm = 1_800

[axes.X1.limits]
position_min_m = 0.0
position_max_m = 0.8
velocity_m_s = 0.5
acceleration_m_s2 = 5.0
jerk_m_s3 = 200.0
following_error_window_m = 0.001

[axes.X1.loops]
current_rate_hz = 16_000.0
velocity_rate_hz = 4_000.0
position_rate_hz = 1_000.0
current_bandwidth_hz = 800.0
velocity_bandwidth_hz = 100.0
velocity_integral_ratio = 4.0
velocity_filter_hz = 1_000.0
position_bandwidth_hz = 20.0

[axes.X1.motor]
kind = "rotary"
torque_constant_nm_a = 0.6
back_emf_v_s_rad = 0.6
resistance_ohm = 1.5
inductance_h = 4e-3
rotor_inertia_kg_m2 = 0.25e-4
max_current_a = 9.0
continuous_current_a = 3.0
bus_voltage_v = 560.0

[axes.X1.plant]
mass_kg = {mass_kg!r}
[axes.X1.plant.effects]
{effects}

[axes.X1.feedforward]
velocity = true
acceleration = true
friction = true
cogging = true
friction_v_eps_m_s = 0.001

[axes.X1.homing]
method = 37
home_offset_m = 0.0

[axes.X1.pdo]
rpdo = [["controlword", "target_position", "torque_offset"]]
tpdo = [[{tpdo}]]
"""
DEFAULT_TPDO1 = ("statusword", "position_actual_value", "torque_actual_value")


_BUS = {"can": 'kind = "can"\ninterface = "virtual"\nchannel = "servonet"\nbitrate = 1_000_000',
        "ethercat": 'kind = "ethercat"\nbitrate = 100_000_000'}


def machine_text(effects: dict[str, dict[str, float]], mass_kg: float = 22.5,
                 tpdo1: tuple[str, ...] = DEFAULT_TPDO1, bus: str = "can") -> str:
    lines = "\n".join(f"{name} = {{ {', '.join(f'{k} = {v!r}' for k, v in p.items())} }}"
                      for name, p in effects.items())
    return _MACHINE.format(mass_kg=float(mass_kg), effects=lines,
                           tpdo=", ".join(f'"{o}"' for o in tpdo1), bus=_BUS[bus])


def write_machine(path: Path, effects: dict[str, dict[str, float]], mass_kg: float = 22.5,
                  tpdo1: tuple[str, ...] = DEFAULT_TPDO1, bus: str = "can") -> Path:
    path.write_text(machine_text(effects, mass_kg, tpdo1, bus))
    return path


def record(machine: Path, trace: Path,
           moves: tuple[tuple[float, float | None], ...] = ESTIMATION_MOVES) -> Path:
    """Boot, enable, home, the moves (each followed by a 150 ms dwell), shut down; traced (a
    candump on CAN, the line's Ethernet pcap on EtherCAT)."""
    config = load_machine(machine)
    candump: Trace = (EthercatPcapTrace(trace) if config.bus.kind == "ethercat"
                      else CandumpTrace(trace, channel="can0"))
    bench = make_bench(config, traces=[candump])
    m = bench.master

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        await m.wait_for_cycles(100)
        for target_m, v_max in moves:
            await m.move({"X1": target_m}, v_max=v_max)
            await m.wait_for_cycles(150)
        await m.shutdown()

    try:
        bench.run(session())
    finally:
        candump.close()
    return trace
