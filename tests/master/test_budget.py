"""The bus budget: SYNC + PDO frames per cycle against the cycle period (CiA 301 synchronous PDOs)."""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from typing import Any

import pytest

from fieldbus.can.bits import frame_bits, worst_case_bits
from master.budget import bus_budget, check_budget
from master.config import ConfigError, default_config, default_config_path, parse_config


def _machine(n_axes: int, bitrate: int, kind: str = "can", cycle_s: float = 0.001) -> dict[str, Any]:
    with default_config_path().open("rb") as fh:
        data = tomllib.load(fh)
    template = data["axes"]["X1"]
    data["axes"] = {f"A{i + 1}": {**copy.deepcopy(template), "node_id": i + 1} for i in range(n_axes)}
    del data["gantry"]
    data["bus"] = {"kind": kind} if kind == "ethercat" else {**data["bus"], "bitrate": bitrate}
    data["cycle_s"] = cycle_s
    return data


def test_default_machine_fits_1_mbit_at_1_khz() -> None:
    budget = check_budget(default_config())
    assert budget.fits
    assert budget.cycle_s == 0.001 and budget.bitrate == 1_000_000
    # SYNC + 3 x (RPDO1 + TPDO1), 8 data bytes each
    assert [f.name for f in budget.frames] == ["SYNC", "X1 RPDO1", "X1 TPDO1", "X2 RPDO1",
                                               "X2 TPDO1", "Y RPDO1", "Y TPDO1"]
    assert [f.cob_id for f in budget.frames] == [0x080, 0x201, 0x181, 0x202, 0x182, 0x203, 0x183]
    assert budget.load < 1.0
    assert budget.min_cycle_s <= budget.cycle_s
    assert budget.warning == ""


def test_frame_lengths_sync_exact_and_pdos_worst_case_stuffing() -> None:
    """SYNC has no data, so its length is exact; a PDO's stuffing is bounded for any data."""
    budget = bus_budget(default_config())
    sync, *pdos = budget.frames
    assert sync.bits == frame_bits(0x080, b"").total_bits
    assert all(f.bits == worst_case_bits(8, intermission=True) == 135 for f in pdos)
    assert budget.bits_per_cycle == sync.bits + 6 * 135
    assert budget.time_per_cycle_s == pytest.approx(budget.bits_per_cycle / 1e6)
    assert budget.load == pytest.approx(budget.bits_per_cycle / 1000.0)
    # the bound really is an upper bound on the frames the cycle can carry
    for data in (bytes(8), b"\xff" * 8, bytes([0x0F] * 8), bytes(range(8))):
        assert frame_bits(0x201, data).total_bits <= pdos[0].bits


def test_16_axes_at_1_khz_on_500_kbit_is_refused_naming_the_key_and_ethercat() -> None:
    cfg = parse_config(_machine(16, 500_000), "big.toml")
    with pytest.raises(ConfigError) as info:
        check_budget(cfg)
    err = info.value
    assert err.key == "cycle_s"
    assert str(err).startswith("cycle_s: ")
    assert "bus.bitrate" in str(err)
    assert 'bus.kind = "ethercat"' in str(err)


def test_lengthen_returns_the_shortest_fitting_cycle_with_a_warning() -> None:
    cfg = parse_config(_machine(16, 500_000))
    budget = check_budget(cfg, lengthen=True)
    assert budget.fits
    assert budget.cycle_s >= budget.min_cycle_s
    assert budget.cycle_s - 1e-4 < budget.min_cycle_s  # the shortest on the 100 us grid
    assert "cycle_s lengthened from 1 ms" in budget.warning and "ethercat" in budget.warning
    assert check_budget(dataclasses.replace(cfg, cycle_s=budget.cycle_s)).fits


def test_a_faster_bitrate_is_suggested_when_one_fits() -> None:
    cfg = parse_config(_machine(3, 500_000))
    with pytest.raises(ConfigError, match="raise bus.bitrate to 1000000"):
        check_budget(cfg)


def test_max_load_leaves_headroom() -> None:
    cfg = default_config()
    assert check_budget(cfg).fits
    with pytest.raises(ConfigError, match="max 50%"):
        check_budget(cfg, max_load=0.5)


def test_ethercat_like_bus_carries_16_axes_at_1_khz() -> None:
    budget = check_budget(parse_config(_machine(16, 0, kind="ethercat")))
    assert budget.kind == "ethercat" and budget.fits
    assert len(budget.frames) == 1  # one frame through all slaves
    assert budget.load < 0.1
