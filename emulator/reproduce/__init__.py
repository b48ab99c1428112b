"""Reproductions of the seed machines' published results on the emulated machines.

Each module runs a source document's experiments on its machine file (drives, bus and master on
simulated time) and returns :class:`emulator.reproduce.rows.Row` s, the published figure beside
the emulated one; ``servonet reproduce <machine>`` prints and writes them.
"""
