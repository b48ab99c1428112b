"""The master's RPDOs (master/axis.py ``Axis.rpdos``): the mappings packed straight, the CiA 402
default (controlword 0x6040, target position 0x607A, torque offset 0x60B2) and cst's (0x6040,
target torque 0x6071), carry the bytes the generic packing by mapping would; and the
feed-forward force, which only the torque offset carries, is worked out only for a mapping
that has it (CiA 402-2 6.2: a cst drive takes its torque from 0x6071 alone).
"""

from __future__ import annotations

import math

import pytest

import master.axis as axis_module
from emulator.machine_file import emulated
from emulator.reproduce.up_axis import default_up_axis_config
from master.axis import Axis
from master.config import default_config
from master.feedforward import FeedForward


def _frames(ax: Axis, cycles: int) -> list[tuple[int, bytes]]:
    out = []
    for k in range(cycles):
        # a small sine the axis follows a little behind (its loop's current within the limit)
        ax.target_m = 5e-6 * math.sin(0.05 * k)
        ax.velocity_m_s, ax.acceleration_m_s2 = 0.02 * math.cos(0.05 * k), -0.1 * math.sin(0.05 * k)
        ax.position_counts = round(5e-6 * math.sin(0.05 * k - 0.02) * ax.cpm)
        if ax.loop is not None:
            ax.loop_step(k * 62.5e-6, True)
        out += [(m.arbitration_id, bytes(m.data)) for m in ax.rpdos()]
    return out


@pytest.mark.parametrize("machine,name", [("up_axis", "Z"), ("gantry", "X1")])
def test_the_straight_packing_is_the_generic_one(machine: str, name: str,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    config = default_up_axis_config() if machine == "up_axis" else default_config()

    def run() -> list[tuple[int, bytes]]:
        return _frames(Axis(emulated(config).axis(name), config.cycle_s), 200)

    fast = run()
    monkeypatch.setattr(axis_module, "_DEFAULT_RPDO1", ())
    monkeypatch.setattr(axis_module, "_CST_RPDO1", ())
    generic = run()
    assert fast == generic
    assert len({data for _, data in fast}) > 20  # the values moved (torque or target)


def test_the_feed_forward_is_worked_out_only_where_it_is_sent(monkeypatch: pytest.MonkeyPatch) -> None:
    asked = {"n": 0}
    force_n = FeedForward.force_n

    def counting(self, *args, **kw):  # type: ignore[no-untyped-def]
        asked["n"] += 1
        return force_n(self, *args, **kw)

    monkeypatch.setattr(FeedForward, "force_n", counting)
    up = default_up_axis_config()
    cst = Axis(emulated(up).axis("Z"), up.cycle_s)
    assert cst.config.pdo.rpdo[0].objects == ("controlword", "target_torque")
    _frames(cst, 20)
    assert asked["n"] == 0
    csp = Axis(emulated(default_config()).axis("X1"))
    _frames(csp, 20)
    assert asked["n"] == 20
