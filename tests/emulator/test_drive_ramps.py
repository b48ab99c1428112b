"""The emulated drives' ramps in SI, whatever the encoder (CiA 402-2: 0x6081 profile velocity,
0x6083/0x6084 profile acceleration and deceleration, 0x6085 quick-stop deceleration, all in
position units: counts here).

The drive's defaults are counts meant for 1e6 counts/m (the default gantry's 1 um). In counts
they made the ultra-precision axis's 1 nm encoder stop 1000x too gently: its quick stop, the fault
reaction 0x605E = 2, ramped at 0.05 m/s^2, 69 mm and 1.7 s from 83 mm/s. The machine file's
``[axes.*.limits] quick_stop_deceleration_m_s2`` sets 0x6085; else 50 m/s^2, within the
UNSIGNED32 of 0x6085.
"""

from __future__ import annotations

import asyncio
import tomllib

import pytest

from emulator.bench import make_bench
from emulator.build import drive_config
from emulator.machine_file import load_machine, parse_machine
from fieldbus.cia402.pds import PdsState
from master.config import ConfigError, shipped_machine_path
from master.machine import MachineFault

U32_MAX = 2**32 - 1


def _defaults(name: str) -> dict[str, tuple[float, dict[str, int]]]:
    config = load_machine(shipped_machine_path(name))
    return {a.name: (a.counts_per_m, drive_config(a, config.cycle_s).axis_defaults) for a in config.axes}


@pytest.mark.parametrize("name", ["default_gantry.toml", "fin_actuator.toml", "scara.toml"])
def test_the_ramps_are_the_same_in_si_on_every_encoder(name: str) -> None:
    for cpm, d in _defaults(name).values():
        assert d["quick_stop_deceleration"] == pytest.approx(50.0 * cpm, abs=0.5)
        assert d["profile_deceleration"] == pytest.approx(10.0 * cpm, abs=0.5)
        assert d["profile_acceleration"] == pytest.approx(10.0 * cpm, abs=0.5)
        assert d["profile_velocity"] == pytest.approx(1.0 * cpm, abs=0.5)
    if name == "default_gantry.toml":  # (1e6 counts/m: the drive's own defaults, unchanged)
        assert {d["quick_stop_deceleration"] for _, d in _defaults(name).values()} == {50_000_000}


def test_a_1_nm_encoder_takes_the_most_0x6085_can_hold() -> None:
    for cpm, d in _defaults("up_axis.toml").values():
        assert cpm == 1e9
        assert d["quick_stop_deceleration"] == U32_MAX  # 4.29 m/s^2 (50 m/s^2 is 5e10 counts/s^2)
        assert d["profile_deceleration"] == U32_MAX


def _up_axis_with(**limits: float) -> dict:
    data = tomllib.loads(shipped_machine_path("up_axis.toml").read_text())
    data["axes"]["Z"]["limits"].update(limits)
    return data


def test_the_machine_file_sets_the_quick_stop_and_a_value_0x6085_cannot_hold_is_refused() -> None:
    config = parse_machine(_up_axis_with(quick_stop_deceleration_m_s2=2.5), "test")
    z = next(a for a in config.axes if a.name == "Z")
    assert drive_config(z, config.cycle_s).axis_defaults["quick_stop_deceleration"] == 2_500_000_000
    with pytest.raises(ConfigError, match=r"axes\.Z\.limits\.quick_stop_deceleration_m_s2: 50 m/s\^2 is "
                                          r"50000000000 counts/s\^2, beyond the UNSIGNED32 of 0x6085"):
        parse_machine(_up_axis_with(quick_stop_deceleration_m_s2=50.0), "test")
    with pytest.raises(ConfigError, match=r"axes\.Z\.limits\.quick_stop_deceleration_m_s2: .*positive"):
        parse_machine(_up_axis_with(quick_stop_deceleration_m_s2=-1.0), "test")


def test_the_up_axis_stops_on_its_quick_stop_ramp_when_the_guide_drops_off_the_line() -> None:
    """The guide's slave loses power mid-move (EtherCAT: its TxPDO stops): the master's fault
    reaction quick-stops Z (CiA 402 0x605A = 2), which must stop within v^2 / (2 a_qs) of
    0x6085 and what the loops need to start braking, not coast on 0.05 m/s^2."""
    bench = make_bench(load_machine(shipped_machine_path("up_axis.toml")))
    m = bench.master
    z = bench.drives["Z"]
    speeds: list[float] = []
    positions: list[float] = []

    async def session() -> None:
        m.follow_setpoints()
        move = asyncio.ensure_future(m.move({"Z": 0.02}, v_max=0.05))
        await bench.clock.sleep(0.2)  # (at its 50 mm/s: the ramp and the shaper's delay past)
        assert bench.line is not None
        bench.line.slaves["GZ"].power_off()
        for _ in range(200):
            await bench.clock.sleep(0.001)
            truth = z.sim.truth()
            speeds.append(truth.motor_velocity_m_s)
            positions.append(truth.motor_position_m)
        with pytest.raises(MachineFault, match="GZ"):
            await move

    bench.bring_up()
    bench.run(session())
    assert max(speeds[:5]) > 0.04  # it was moving at speed when the fault came
    a_qs = z.od.get(0x6085) / z.cpm
    assert a_qs > 4.0
    stopped = next(k for k, v in enumerate(speeds) if abs(v) < 1e-4)
    v0 = max(speeds[:5])
    assert positions[stopped] - positions[0] < v0 * v0 / (2 * a_qs) + v0 * 0.01 + 1e-4
    assert stopped < 40  # ms (it took 1.7 s from 83 mm/s on 0.05 m/s^2)
    assert z.state is not PdsState.OPERATION_ENABLED
