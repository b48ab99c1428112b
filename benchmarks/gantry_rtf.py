"""Real-time factor of the 3-drive gantry (X1, X2, Y on one coupled mechanics), one call per cycle.

Run: ``.venv/bin/python benchmarks/gantry_rtf.py [--seconds 10]``

The machine is ``master/machines/default_gantry.toml``: its three axes (motors, effects,
loops at the default 16 / 4 / 1 kHz) and its ``[gantry]`` (beam, masses, yaw compliance). All
three drives run cyclic synchronous position on jerk-limited back-and-forth moves
(precomputed with ruckig, so the master's trajectory cost is not counted), and
:meth:`drives.machine_sim.GantrySim.advance` advances all of them and the beam by one 1 ms
cycle in one compiled call (commands in, three ``Actuals`` out). Printed:

- the gantry's real-time factor and wall time per cycle;
- for comparison, the same three drives as independent :class:`ServoAxisSim` (each on its own
  rigid mechanics, three calls per cycle);
- the bare compiled call per cycle (no command/Actuals objects);
- the first-call time from the numba cache (compile once: ``cache=True``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CYCLE_S = 1e-3

_FIRST_CALL = """
import sys, time
sys.path.insert(0, {root!r})
t0 = time.perf_counter()
from benchmarks.gantry_rtf import build_gantry
from drives.axis_sim import AxisCommand
g = build_gantry()
t1 = time.perf_counter()
g.advance(1e-3, [AxisCommand.position(0.08), AxisCommand.position(0.08), AxisCommand.position(0.25)])
t2 = time.perf_counter()
print(f"{{t1 - t0:.3f}} {{t2 - t1:.3f}}")
"""


def member_configs():  # type: ignore[no-untyped-def]
    """drives.axis_sim.ServoAxisConfig of X1, X2, Y from the default machine file."""
    from drives.axis_sim import ServoAxisConfig
    from emulator.machine_file import default_machine, drive_loops, drive_motor, plant_effects

    mc = default_machine()
    g = mc.gantry
    assert g is not None
    out = []
    for name in (*g.axes, g.slider_axis):
        a = mc.axis(name)
        out.append(ServoAxisConfig(motor=drive_motor(a), load_mass_kg=a.plant.mass_kg,
                                   effects=plant_effects(a), loops=drive_loops(a, mc.cycle_s)))
    return mc, out


def build_gantry():  # type: ignore[no-untyped-def]
    from drives.machine_sim import GantryParams, GantrySim

    mc, (x1, x2, y) = member_configs()
    params = GantryParams.from_machine_config(mc)
    return GantrySim(x1, x2, y, params, positions_m=(0.08, 0.08, 0.25))


def moves(seconds: float) -> np.ndarray:
    """Per cycle (x, y, vx, vy): X 0.08 <-> 0.5 m, Y 0.05 <-> 0.45 m, jerk-limited, repeated."""
    from ruckig import InputParameter, OutputParameter, Result, Ruckig

    otg = Ruckig(2, CYCLE_S)
    inp, out = InputParameter(2), OutputParameter(2)
    inp.current_position = [0.08, 0.25]
    inp.current_velocity = [0.0, 0.0]
    inp.current_acceleration = [0.0, 0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [0.3, 0.4], [3.0, 5.0], [100.0, 200.0]
    ends = ([0.5, 0.45], [0.08, 0.05])
    k_end = 0
    inp.target_position = ends[0]
    n = round(seconds / CYCLE_S)
    rows = np.zeros((n, 4))
    for k in range(n):
        if otg.update(inp, out) != Result.Working:
            k_end ^= 1
            inp.target_position = ends[k_end]
        rows[k] = (*out.new_position, *out.new_velocity)
        out.pass_to_input(inp)
    return rows


def gantry_rtf(traj: np.ndarray, repeats: int = 3) -> tuple[float, float, float]:
    """(best real-time factor, wall us per cycle, max |following error| m)."""
    from drives.axis_sim import AxisCommand

    best = float("inf")
    fe_max = 0.0
    for _ in range(repeats):
        g = build_gantry()
        cx, cy = AxisCommand.position(0.08), AxisCommand.position(0.25)
        cmds = [cx, cx, cy]
        g.advance(CYCLE_S, cmds)
        rows = traj.tolist()
        fe = 0.0
        t0 = time.perf_counter()
        for qx, qy, vx, vy in rows:
            cx.position_m, cx.velocity_m_s = qx, vx
            cy.position_m, cy.velocity_m_s = qy, vy
            acts = g.advance(CYCLE_S, cmds)
            fe = max(fe, abs(acts[0].following_error_m), abs(acts[2].following_error_m))
        best = min(best, time.perf_counter() - t0)
        fe_max = fe
    return len(traj) * CYCLE_S / best, best / len(traj) * 1e6, fe_max


def independent_rtf(traj: np.ndarray, repeats: int = 3) -> tuple[float, float]:
    """The same three drives, each on its own rigid mechanics, three calls per cycle."""
    from drives.axis_sim import AxisCommand, ServoAxisSim

    _, configs = member_configs()
    best = float("inf")
    for _ in range(repeats):
        sims = [ServoAxisSim(c, position_m=q) for c, q in zip(configs, (0.08, 0.08, 0.25),
                                                              strict=True)]
        cx, cy = AxisCommand.position(0.08), AxisCommand.position(0.25)
        for s, c in zip(sims, (cx, cx, cy), strict=True):
            s.advance(CYCLE_S, c)
        rows = traj.tolist()
        t0 = time.perf_counter()
        for qx, qy, vx, vy in rows:
            cx.position_m, cx.velocity_m_s = qx, vx
            cy.position_m, cy.velocity_m_s = qy, vy
            sims[0].advance(CYCLE_S, cx)
            sims[1].advance(CYCLE_S, cx)
            sims[2].advance(CYCLE_S, cy)
        best = min(best, time.perf_counter() - t0)
    return len(traj) * CYCLE_S / best, best / len(traj) * 1e6


def kernel_only_us(traj: np.ndarray) -> float:
    """Wall time of the bare compiled gantry call per cycle."""
    from drives.axis_sim import AxisCommand
    from drives.plant import kernel as K
    from drives.plant import machine as MK

    g = build_gantry()
    g.advance(CYCLE_S, [AxisCommand.position(0.08), AxisCommand.position(0.08),
                        AxisCommand.position(0.25)])
    x, rng, pp, pd, cmd, out = g._x, g._rng, g._pp, g._pd, g._cmd, g._out
    xm, pm, tr = g._xm, g._pm, g._no_trace
    n = g.steps_per_cycle(CYCLE_S)
    oy = 2 * K.N_CMD
    rows = traj.tolist()
    t0 = time.perf_counter()
    for qx, qy, vx, vy in rows:
        cmd[K.C_POSITION] = cmd[K.N_CMD + K.C_POSITION] = qx
        cmd[K.C_VELOCITY] = cmd[K.N_CMD + K.C_VELOCITY] = vx
        cmd[oy + K.C_POSITION] = qy
        cmd[oy + K.C_VELOCITY] = vy
        MK.advance_gantry(n, x, rng, pp, pd, cmd, out, xm, pm, tr)
    return (time.perf_counter() - t0) / len(rows) * 1e6


def first_call_s() -> tuple[float, float]:
    """(import + build s, first advance s) in a fresh interpreter, from the numba cache."""
    out = subprocess.run([sys.executable, "-c", _FIRST_CALL.format(root=str(ROOT))], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]), float(out[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    args = ap.parse_args()

    first_call_s()  # fills the cache if it was empty
    imp, first = first_call_s()
    print(f"warm start (cache=True): import + build {imp:.2f} s, first advance {first:.2f} s")
    traj = moves(args.seconds)
    f, us, fe = gantry_rtf(traj)
    print(f"gantry, 3 drives + beam, one call per 1 ms cycle: RTF {f:7.1f} x   "
          f"({us:.1f} us per cycle; max following error {fe * 1e6:.0f} um)")
    fi, usi = independent_rtf(traj)
    print(f"same 3 drives, independent, 3 calls per cycle:   RTF {fi:7.1f} x   "
          f"({usi:.1f} us per cycle)")
    print(f"bare compiled gantry call per cycle: {kernel_only_us(traj):.1f} us")


if __name__ == "__main__":
    main()
