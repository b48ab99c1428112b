"""Inter-axis offset x1 - x2 of the gantry for the three synchronisation schemes (book ch. 4).

One X move of the beam with the slider parked off-centre (0.45 m on a 0.6 m beam whose centre
is at 0.25 m: the carriages carry (l/2 +/- d)/l = 83 % / 17 % of the slider) and unequal
friction (X1 Coulomb 12 N, X2 30 N). Measured on the coupled gantry mechanics, from the
positions the drives report (what the master sees), all three runs side by side.

- master/slave: X2 follows X1's actual position;
- set-point co-ordinated: one trajectory to both;
- fully co-ordinated: one trajectory, and the offset fed back to both as force (0x60B2).
"""

from __future__ import annotations

from typing import Any

from emulator.bench import make_bench
from master.config import MachineConfig, default_config_path, parse_config, replace_in

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]

SCHEMES = ("master_slave", "setpoint", "coordinated")
SLIDER_AT_M = 0.45
MOVE = {"X1": 0.45}


def gantry_config() -> MachineConfig:
    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
    data = replace_in(data, "axes.X2.plant.effects.coulomb_friction.fc_n", 30.0)
    return parse_config(data, "gantry benchmark")


def run_scheme(scheme: str, config: MachineConfig | None = None) -> dict[str, Any]:
    bench = make_bench(config or gantry_config())
    m = bench.master

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        await m.move({"Y": SLIDER_AT_M})
        m.sync_scheme = scheme
        m.reset_figures()
        await m.move(MOVE)

    bench.run(session())
    fig = m.figures()
    return {"scheme": scheme, "peak_m": fig["inter_axis_offset_peak_m"], "rms_m": fig["inter_axis_offset_rms_m"],
            "fe_peak_m": fig["following_error_peak_m"]}


def table() -> list[dict[str, Any]]:
    return [run_scheme(s) for s in SCHEMES]


def main() -> None:
    rows = table()
    print(f"slider at {SLIDER_AT_M} m (off-centre), X1/X2 Coulomb 12/30 N, move X1 to {MOVE['X1']} m")
    print(f"{'scheme':14s}{'peak x1-x2':>14s}{'RMS x1-x2':>14s}")
    for r in rows:
        print(f"{r['scheme']:14s}{r['peak_m'] * 1e6:12.2f}um{r['rms_m'] * 1e6:12.2f}um")
    ms, co = rows[0]["peak_m"], rows[-1]["peak_m"]
    print(f"master/slave peak / fully co-ordinated peak = {ms / co:.1f} (target >= 3; book: 5 um co-ordinated)")


if __name__ == "__main__":
    main()
