"""Real-time factor of the drive's inner world (loops + plant), one bus cycle per Python call.

Run: ``.venv/bin/python benchmarks/drive_rtf.py [--seconds 10] [--no-compile]``

Prints simulated seconds per wall second, including the Python call per 1 ms cycle
(command in, Actuals out), for:

- one drive: position 1 kHz -> velocity 4 kHz -> current 16 kHz, rigid plant with Coulomb and
  viscous friction, cyclic synchronous position following a jerk-limited back-and-forth move
  (precomputed with ruckig, so the master's trajectory cost is not counted);
- three such drives advanced in sequence every 1 ms cycle (bus not included);
- one drive with the richer plant (two-mass + backlash + cogging + measurement noise);

and the first-call time: a cold compile (empty numba cache, in a subprocess) and a warm start
from the on-disk cache (``cache=True``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CYCLE_S = 1e-3

_FIRST_CALL = """
import time
t0 = time.perf_counter()
from drives.axis_sim import AxisCommand, ServoAxisSim
t1 = time.perf_counter()
sim = ServoAxisSim()
sim.advance(1e-3, AxisCommand.position(0.0))
t2 = time.perf_counter()
print(f"{t1 - t0:.3f} {t2 - t1:.3f}")
"""


def first_call_s(cold: bool) -> tuple[float, float]:
    """(import s, first advance s) in a fresh interpreter."""
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as tmp:
        if cold:
            env["NUMBA_CACHE_DIR"] = tmp
        out = subprocess.run([sys.executable, "-c", _FIRST_CALL], cwd=ROOT, env=env,
                             capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]), float(out[1])


def back_and_forth(seconds: float) -> np.ndarray:
    """(position, velocity) per cycle: repeated 0 -> 0.2 m -> 0 jerk-limited moves."""
    from ruckig import InputParameter, OutputParameter, Result, Ruckig

    otg = Ruckig(1, CYCLE_S)
    inp, out = InputParameter(1), OutputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [0.3], [3.0], [100.0]
    n = round(seconds / CYCLE_S)
    rows = np.zeros((n, 2))
    target = 0.2
    inp.target_position = [target]
    for k in range(n):
        if otg.update(inp, out) != Result.Working:
            target = 0.2 - target
            inp.target_position = [target]
        rows[k] = out.new_position[0], out.new_velocity[0]
        out.pass_to_input(inp)
    return rows


def rigid_config():  # type: ignore[no-untyped-def]
    from drives.axis_sim import ServoAxisConfig
    from drives.plant.effects import CoulombFriction, ViscousFriction

    return ServoAxisConfig(effects=(CoulombFriction(fc_n=20.0), ViscousFriction(fv_n_s_m=100.0)))


def rich_config():  # type: ignore[no-untyped-def]
    from drives.axis_sim import ServoAxisConfig
    from drives.plant.effects import Cogging, CoulombFriction, StribeckFriction, ViscousFriction
    from drives.plant.motor import RotaryMotor, two_mass_resonance
    from drives.plant.sensors import SensorConfig

    motor = RotaryMotor()
    res = two_mass_resonance(motor.reflected_mass_kg, 15.0, 2e7, 0.05)
    return ServoAxisConfig(
        motor=motor,
        effects=(res, CoulombFriction(fc_n=20.0), ViscousFriction(fv_n_s_m=100.0),
                 StribeckFriction(dfs_n=5.0), Cogging(amplitude_n=5.0, period_m=0.002)),
        sensors=SensorConfig(load_encoder_counts_per_m=5e6, position_noise_m=0.1e-6,
                             current_noise_a=0.005, seed=3),
    )


def rtf(configs: list, traj: np.ndarray, repeats: int = 3) -> tuple[float, float]:  # type: ignore[type-arg]
    """(best real-time factor, wall us per cycle for all drives) advancing drives in sequence."""
    from drives.axis_sim import AxisCommand, ServoAxisSim

    best = float("inf")
    for _ in range(repeats):
        sims = [ServoAxisSim(c) for c in configs]
        cmds = [AxisCommand.position(0.0) for _ in sims]
        for s, c in zip(sims, cmds, strict=True):
            s.advance(CYCLE_S, c)  # compiled / loaded before timing
        rows = traj.tolist()
        t0 = time.perf_counter()
        for q, v in rows:
            for s, c in zip(sims, cmds, strict=True):
                c.position_m = q
                c.velocity_m_s = v
                s.advance(CYCLE_S, c)
        best = min(best, time.perf_counter() - t0)
    sim_s = len(traj) * CYCLE_S
    return sim_s / best, best / len(traj) * 1e6


def kernel_only_us(traj: np.ndarray) -> float:
    """Wall time of the bare compiled call per cycle (no command/Actuals objects)."""
    from drives.axis_sim import AxisCommand, ServoAxisSim
    from drives.plant import kernel as K

    sim = ServoAxisSim(rigid_config())
    sim.advance(CYCLE_S, AxisCommand.position(0.0))
    x, rng, pp, pd, cmd, out = sim._x, sim._rng, sim._pp, sim._pd, sim._cmd, sim._out
    tr = sim._no_trace
    n = sim.steps_per_cycle(CYCLE_S)
    rows = traj.tolist()
    t0 = time.perf_counter()
    for q, v in rows:
        cmd[K.C_POSITION] = q
        cmd[K.C_VELOCITY] = v
        K.advance_cycle(n, x, rng, pp, pd, cmd, out, tr)
    return (time.perf_counter() - t0) / len(rows) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--no-compile", action="store_true", help="skip the cold-compile timing")
    args = ap.parse_args()

    if not args.no_compile:
        imp, first = first_call_s(cold=True)
        print(f"cold compile (empty numba cache): import {imp:.2f} s, first advance {first:.2f} s")
    imp, first = first_call_s(cold=False)
    print(f"warm start (cache=True):          import {imp:.2f} s, first advance {first:.2f} s")

    traj = back_and_forth(args.seconds)
    f1, us1 = rtf([rigid_config()], traj)
    print(f"1 drive, rigid + Coulomb/viscous, CSP:  RTF {f1:7.1f} x   ({us1:.1f} us per 1 ms cycle)")
    f3, us3 = rtf([rigid_config() for _ in range(3)], traj)
    print(f"3 drives in sequence per cycle:         RTF {f3:7.1f} x   ({us3:.1f} us per 1 ms cycle)")
    fr, usr = rtf([rich_config()], traj)
    print(f"1 drive, two-mass+Stribeck+cogging+noise: RTF {fr:5.1f} x   ({usr:.1f} us per 1 ms cycle)")
    print(f"bare compiled call per cycle (1 drive): {kernel_only_us(traj):.1f} us")
    print("target: >= 50 x for one drive")


if __name__ == "__main__":
    main()
