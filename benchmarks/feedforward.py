"""Following error on the default gantry move, per feed-forward term added (master issue table).

Rows: feedback only (no torque offset 0x60B2 from the master and the drive's csp velocity
feed-forward 0x2100 off: the P position loop on the PI velocity loop alone), then +
velocity/acceleration (velocity feed-forward in the drive, acceleration as 0x60B2) (the book's u_FF = (M/K2) x_d'' + (K1/K2) x_d'), then +
friction (Coulomb, smooth sign), then + ripple (the position-periodic cogging model).
The plant has Coulomb and viscous friction and cogging on every axis (the default
machine file). All rows run on simulated time, in one process, side by side.
"""

from __future__ import annotations

from typing import Any

from emulator.bench import make_bench
from master.config import MachineConfig, default_config_path, parse_config, replace_in
from master.feedforward import FeedForwardTerms

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]

ROWS: tuple[tuple[str, FeedForwardTerms], ...] = (
    ("feedback only", FeedForwardTerms.none()),
    ("+ velocity/acceleration", FeedForwardTerms.only("velocity", "acceleration")),
    ("+ friction", FeedForwardTerms.only("velocity", "acceleration", "friction")),
    ("+ ripple (cogging)", FeedForwardTerms.only("velocity", "acceleration", "friction", "cogging")),
)
MOVES = ({"X1": 0.40, "Y": 0.30}, {"X1": 0.05, "Y": 0.02})


def quick_homing_config() -> MachineConfig:
    """The default machine, homed at the current position (method 37): the moves are what counts.

    The following-error window is opened to 20 mm: without feed-forward the error is v / kp,
    several millimetres, which the default 1 mm window would (rightly) turn into a fault.
    """
    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
        data = replace_in(data, f"axes.{axis}.limits.following_error_window_m", 0.02)
    return parse_config(data, "benchmark")


def run_row(terms: FeedForwardTerms, config: MachineConfig | None = None) -> dict[str, Any]:
    bench = make_bench(config or quick_homing_config())
    m = bench.master
    for ax in m.axes.values():
        ax.set_terms(terms)

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        m.reset_figures()
        for targets in MOVES:
            await m.move(targets)

    bench.run(session())
    return m.figures()


def table() -> list[tuple[str, dict[str, Any]]]:
    return [(name, run_row(terms)) for name, terms in ROWS]


def main() -> None:
    rows = table()
    base = rows[0][1]["following_error_rms_m"]
    print(f"{'feed-forward':26s}" + "".join(f"{a + ' RMS':>12s}{a + ' peak':>12s}" for a in base) + "   RMS vs feedback only")
    for name, fig in rows:
        rms, peak = fig["following_error_rms_m"], fig["following_error_peak_m"]
        ratio = max(rms[a] / base[a] for a in base)
        print(f"{name:26s}" + "".join(f"{rms[a] * 1e6:10.1f}um{peak[a] * 1e6:10.1f}um" for a in base)
              + f"   worst axis {ratio:.3f} (target <= 0.2 with all terms)")


if __name__ == "__main__":
    main()
