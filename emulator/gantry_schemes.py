"""The three gantry synchronisation schemes of the book (Tan/Lee/Huang, ch. 4) on the default gantry.

One X move of the beam with the slider parked off-centre (0.45 m on a 0.6 m beam whose centre
is at 0.25 m: the carriages carry (l/2 +/- d)/l = 83 % / 17 % of the slider) and unequal
friction: X2's carriage has worn to 30 N Coulomb friction while the master's feed-forward still
holds the machine file's identification (13.5 N). So each carriage meets a load the
feed-forward does not know (the slider's share of the beam, the extra friction): that is what
the schemes differ on. Measured on the coupled gantry mechanics, from the positions the drives
report (what the master sees).

- master/slave: X2 follows X1's actual position;
- set-point co-ordinated: one trajectory to both;
- fully co-ordinated: one trajectory, and the offset fed back to both as force (0x60B2).

``benchmarks/gantry_schemes.py`` prints the table; ``servonet reproduce pmlm`` reports the
peaks as ``gantry.offset_peak_um.*``.
"""

from __future__ import annotations

import tomllib
from typing import Any

from emulator.bench import make_bench
from master.config import MachineConfig, default_config_path, parse_config, replace_in

#: The machine's own names of the schemes (``[gantry] sync``), in the book's order.
SCHEMES = ("master_slave", "setpoint", "coordinated")
#: The reproduction's row names (``gantry.offset_peak_um.<name>``) for each scheme.
ROW_NAMES = {"master_slave": "master_slave", "setpoint": "setpoint", "coordinated": "fully_coordinated"}
SLIDER_AT_M = 0.45
MOVE = {"X1": 0.45}
#: X2's worn carriage: the plant's Coulomb friction (N); the feed-forward keeps the file's value.
X2_COULOMB_N = 30.0


def gantry_config(x2_coulomb_n: float = X2_COULOMB_N) -> MachineConfig:
    """The default gantry, homed where it stands, X2's plant friction at ``x2_coulomb_n`` and
    the feed-forward's model as the machine file identified it."""
    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
        # the feed-forward as identified on the machine before the wear: the file's effects
        data = replace_in(data, f"axes.{axis}.feedforward.effects", dict(data["axes"][axis]["plant"]["effects"]))
    data = replace_in(data, "axes.X2.plant.effects.coulomb_friction.fc_n", x2_coulomb_n)
    # master/slave racks this beam to about 0.5 mm, the default gantry's max_skew_m, where the
    # master faults: the comparison of the schemes needs the whole move of each
    data = replace_in(data, "gantry.max_skew_m", 0.005)
    return parse_config(data, "gantry schemes")


def run_scheme(scheme: str, config: MachineConfig | None = None) -> dict[str, Any]:
    """One move under ``scheme``: peak and RMS of x1 - x2 (m), the following-error peaks."""
    if scheme not in SCHEMES:
        raise ValueError(f"unknown gantry scheme {scheme!r} (one of {', '.join(SCHEMES)})")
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
    return {"scheme": scheme, "peak_m": fig["inter_axis_offset_peak_m"],
            "rms_m": fig["inter_axis_offset_rms_m"], "fe_peak_m": fig["following_error_peak_m"]}


def offset_peaks_m(config: MachineConfig | None = None) -> dict[str, float]:
    """Peak inter-axis offset (m) of each scheme, by its row name, on the same machine."""
    config = config or gantry_config()
    return {ROW_NAMES[s]: float(run_scheme(s, config)["peak_m"]) for s in SCHEMES}
