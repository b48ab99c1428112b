"""Following error on the default gantry move, per feed-forward term added (master issue table).

Rows: feedback only (no torque offset 0x60B2 from the master and the drive's csp velocity
feed-forward 0x2100 off: the P position loop on the PI velocity loop alone), then +
velocity/acceleration (velocity feed-forward in the drive, acceleration as 0x60B2) (the book's u_FF = (M/K2) x_d'' + (K1/K2) x_d'), then +
friction (Coulomb, smooth sign), then + ripple (the position-periodic cogging model), then the
set-point timing (``timing``, :class:`master.feedforward.SetpointLead`): first with the
drive's one-cycle-late velocity feed-forward alone in its model, then with the velocity
estimate's lag too (the model as shipped), then the model without friction and ripple terms.
The plant has Coulomb and viscous friction and cogging on every axis (the default
machine file). All rows run on simulated time, in one process, side by side.

What the rows show (issue 17, item 5): up to "+ ripple" the error is 5.2e-6 s^2 x a (26 um at
the moves' 5 m/s^2): the drive's csp velocity feed-forward, the target's backward difference
(0x2100), is one cycle late, and the force terms cannot help (the velocity loop's integrator
takes out any force that does not fix the velocity). The lead removes that term (the
regression's acceleration coefficient falls to 4e-8 s^2). What is left is isolated spikes,
v x 62.5 us: a drive heartbeat in transmission delays the SYNC by ~40 us, and the emulated
drive re-locking its cycle to the late SYNC drops that time from the plant (drives/node.py,
``_on_sync``): one plant step of motion missing from a cycle, 31 um at 0.5 m/s. The rows with
the heartbeats at 1 s show it (and that without the lead the error stays); with the drive
keeping its grid on a late SYNC the error is at the encoder's 1 um count (0.5 um RMS).
"""

from __future__ import annotations

import tomllib
from typing import Any

from emulator.bench import make_bench
from master.config import MachineConfig, default_config_path, parse_config, replace_in
from master.feedforward import DriveLoopTiming, FeedForwardTerms, SetpointLead

#: The set-point lead's model: as shipped, or with the velocity feed-forward's lag alone.
LEAD_MODEL, LEAD_FF_LAG_ONLY = "model", "ff lag only"
ALL = FeedForwardTerms.only("velocity", "acceleration", "friction", "cogging", "timing")
#: The drives' heartbeat period the master sets (0x1017), ms: the bench's 50 ms, and 1 s, which
#: keeps the heartbeats (almost) off the moves: the diagnosis of the SYNC-jitter spikes, no fix.
HEARTBEAT_MS, QUIET_HEARTBEAT_MS = 50, 1000
#: (name, terms, the lead's model, heartbeat ms)
ROWS: tuple[tuple[str, FeedForwardTerms, str, int], ...] = (
    ("feedback only", FeedForwardTerms.none(), LEAD_MODEL, HEARTBEAT_MS),
    ("+ velocity/acceleration", FeedForwardTerms.only("velocity", "acceleration"), LEAD_MODEL,
     HEARTBEAT_MS),
    ("+ friction", FeedForwardTerms.only("velocity", "acceleration", "friction"), LEAD_MODEL,
     HEARTBEAT_MS),
    ("+ ripple (cogging)", FeedForwardTerms.only("velocity", "acceleration", "friction", "cogging"),
     LEAD_MODEL, HEARTBEAT_MS),
    ("+ timing, 0x2100 lag only", ALL, LEAD_FF_LAG_ONLY, HEARTBEAT_MS),
    ("+ timing, + v estimate lag", ALL, LEAD_MODEL, HEARTBEAT_MS),
    ("  timing, - friction/ripple", FeedForwardTerms.only("velocity", "acceleration", "timing"),
     LEAD_MODEL, HEARTBEAT_MS),
    ("  all, heartbeat 1 s", ALL, LEAD_MODEL, QUIET_HEARTBEAT_MS),
    ("  no timing, heartbeat 1 s", FeedForwardTerms.only("velocity", "acceleration", "friction",
                                                          "cogging"), LEAD_MODEL, QUIET_HEARTBEAT_MS),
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


def run_row(terms: FeedForwardTerms, config: MachineConfig | None = None,
            lead: str = LEAD_MODEL, heartbeat_ms: int = HEARTBEAT_MS) -> dict[str, Any]:
    bench = make_bench(config or quick_homing_config(), master_heartbeat_ms=heartbeat_ms)
    m = bench.master
    for ax in m.axes.values():
        ax.set_terms(terms)
        ff = ax.feedforward
        if lead == LEAD_FF_LAG_ONLY and ff.lead is not None:
            t = ff.lead.timing
            ff.lead = SetpointLead(DriveLoopTiming(t.position_kp_1_s, t.feedforward_lag_s, 0.0),
                                   ax.cycle_s, ax.config.feedforward.velocity_gain)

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
    return [(name, run_row(terms, lead=lead, heartbeat_ms=hb)) for name, terms, lead, hb in ROWS]


def main() -> None:
    rows = table()
    base = rows[0][1]["following_error_rms_m"]
    print(f"{'feed-forward':26s}" + "".join(f"{a + ' RMS':>12s}{a + ' peak':>12s}" for a in base) + "   RMS vs feedback only")
    for name, fig in rows:
        rms, peak = fig["following_error_rms_m"], fig["following_error_peak_m"]
        ratio = max(rms[a] / base[a] for a in base)
        print(f"{name:26s}" + "".join(f"{rms[a] * 1e6:10.1f}um{peak[a] * 1e6:10.1f}um" for a in base)
              + f"   worst axis {ratio:.4f}")
    print("target (issue 17): RMS below 5 um on X1, X2, Y")


if __name__ == "__main__":
    main()
