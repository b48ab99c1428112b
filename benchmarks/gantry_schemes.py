"""Inter-axis offset x1 - x2 of the gantry for the three synchronisation schemes (book ch. 4).

The scenario and the runs are :mod:`emulator.gantry_schemes` (``servonet reproduce pmlm``
reports the same peaks as ``gantry.offset_peak_um.*``); this prints them side by side.
"""

from __future__ import annotations

from typing import Any

from emulator.gantry_schemes import (
    MOVE,
    SCHEMES,
    SLIDER_AT_M,
    X2_COULOMB_N,
    gantry_config,
    run_scheme,
)

__all__ = ["MOVE", "SCHEMES", "SLIDER_AT_M", "gantry_config", "main", "run_scheme", "table"]


def table() -> list[dict[str, Any]]:
    config = gantry_config()
    return [run_scheme(s, config) for s in SCHEMES]


def main() -> None:
    rows = table()
    print(f"slider at {SLIDER_AT_M} m (off-centre), X2 Coulomb {X2_COULOMB_N:g} N (feed-forward: the "
          f"file's 13.5 N), move X1 to {MOVE['X1']} m")
    print(f"{'scheme':14s}{'peak x1-x2':>14s}{'RMS x1-x2':>14s}")
    for r in rows:
        print(f"{r['scheme']:14s}{r['peak_m'] * 1e6:12.2f}um{r['rms_m'] * 1e6:12.2f}um")
    ms, co = rows[0]["peak_m"], rows[-1]["peak_m"]
    print(f"master/slave peak / fully co-ordinated peak = {ms / co:.1f} (target >= 3; book: 5 um co-ordinated)")


if __name__ == "__main__":
    main()
