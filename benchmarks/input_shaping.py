"""Residual vibration of the gantry's 9.2 Hz, zeta = 0.02 mode after a move: unshaped, ZV, ZVD.

Run: ``python -m benchmarks.input_shaping``. The move is a ruckig rest-to-rest move of
0.1 m (0.5 m/s, 5 m/s^2, 500 m/s^3) sampled at 1 ms; the shapers are designed for 9.2 Hz and
the mode is simulated exactly (first-order hold) at the nominal frequency and 10 % above it.
The residual is the envelope of the free vibration, read at the same instant for every case.
"""

from __future__ import annotations

from master.shaping import MODE_DAMPING_RATIO, MODE_FREQUENCY_HZ, residual_vibration_table


def main() -> None:
    rows = residual_vibration_table()
    print(f"mode {MODE_FREQUENCY_HZ} Hz, zeta {MODE_DAMPING_RATIO}; shapers designed for "
          f"{MODE_FREQUENCY_HZ} Hz; cycle 1 ms")
    print(f"{'shaper':<10}{'mode Hz':>9}{'error':>8}{'residual um':>14}{'% unshaped':>12}"
          f"{'added ms':>10}")
    for r in rows:
        print(f"{r['shaper']:<10}{r['mode_hz']:>9.2f}{100 * float(r['frequency_error']):>7.0f}%"
              f"{1e6 * float(r['residual_m']):>14.3f}{float(r['percent_of_unshaped']):>12.2f}"
              f"{1e3 * float(r['added_time_s']):>10.1f}")


if __name__ == "__main__":
    main()
