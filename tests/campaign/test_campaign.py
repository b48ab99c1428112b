"""Campaigns on Dask (issue 20): a fault campaign and a sweep on a 2-worker LocalCluster, the
same table on 1 worker, a crashing run kept with its traceback, and the judge on scenarios whose
answer is known: a killed node must stop the machine (CiA 301 7.2.8.3.2, heartbeat consumer),
1 % corrupted frames must not (ISO 11898-1 10.11: each is an error frame and a retransmission).

The runs are short: the default gantry with homing on the current position (0x6098 = 37,
CiA 402-2 table 36), one 50 mm move, so that a run is a second of simulated time.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from campaign.engine import Engine, read_table, table_rows, write_table
from campaign.faults import fault_tasks, limits_of, run_fault_campaign
from campaign.judge import Limits, rejudge
from campaign.run import RunSpec, execute, homed_bench, run_motion
from campaign.scenarios import ACTIONS, Nodes, draw_scenario
from campaign.sweep import load_machine, parse_param, run_sweep
from cli.app import app

SETS = [f"axes.{a}.homing.method=37" for a in ("X1", "X2", "Y")]
# a Dask cluster's start and a run's simulation share the host: the timeout is for a host far
# busier than CI's (nothing here is timed)
pytestmark = pytest.mark.timeout(900)
MOVES = ({"X1": 0.05, "Y": 0.05},)


@pytest.fixture(scope="module")
def machine() -> tuple[dict[str, Any], str]:
    return load_machine(None, SETS)


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    with Engine(workers=2) as e:
        yield e


@pytest.fixture(scope="module")
def campaign20(engine: Engine, machine: tuple[dict[str, Any], str]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    data, source = machine
    return run_fault_campaign(engine, data, source, 20, seed=7, moves=MOVES)


@pytest.fixture(scope="module")
def baseline_row(machine: tuple[dict[str, Any], str]) -> dict[str, Any]:
    data, source = machine
    row = execute({"spec": RunSpec(-1, data, source, moves=MOVES)})
    assert row["verdict"] == "ok" and not row["fault"], row
    return row


@pytest.fixture(scope="module")
def baseline_limits(baseline_row: dict[str, Any], machine: tuple[dict[str, Any], str]) -> Limits:
    return limits_of(baseline_row, machine[0])


def _run(machine: tuple[dict[str, Any], str], limits: Limits, *specs: str, seed: int = 1) -> dict[str, Any]:
    data, source = machine
    row = execute({"spec": RunSpec(0, data, source, specs, seed, MOVES), "limits": limits})
    assert not row["error"], row["traceback"]
    return row


def test_a_fault_campaign_on_two_workers_judges_every_run(campaign20: tuple[list[dict[str, Any]], dict[str, Any]],
                                                          tmp_path: Path) -> None:
    rows, summary = campaign20
    assert summary["engine"] == "dask" and summary["workers"] == 2 and summary["runs"] == 20
    assert [r["run"] for r in rows] == list(range(20))
    for key in ("unsafe", "lost_frames", "by_action", "slowest_run_s", "wall_s"):
        assert key in summary
    assert summary["errors"] == 0, summary["failed_runs"]
    assert set(summary["by_action"]) <= set(ACTIONS)
    assert sum(a["runs"] for a in summary["by_action"].values()) >= 20  # a run may hold several
    assert {r["verdict"] for r in rows} <= {"ok", "stop-ok", "degraded", "nuisance-stop", "unsafe"}
    # a required stop the machine made, and a run it came through, are both in 20 random draws
    assert any(r["required_stop"] and r["stopped"] for r in rows)
    assert any(not r["stopped"] for r in rows)
    # the link layer never loses a confirmed frame on its own (ISO 11898-1: a frame is valid for
    # the transmitter and the receivers alike); only an injected RX overflow does
    assert summary["lost_frames_unexplained"] == 0
    assert all(r["missed_receptions_unexplained"] == 0 for r in rows)
    out = tmp_path / "runs.parquet"
    write_table(rows, out)
    assert read_table(out) == table_rows(rows)


def test_the_same_seed_gives_the_same_table_on_one_worker(
        campaign20: tuple[list[dict[str, Any]], dict[str, Any]], machine: tuple[dict[str, Any], str],
        engine: Engine) -> None:
    """Run k's scenario depends on the seed and k alone: runs 0..5 on one worker, alone and in
    order, give exactly the rows they gave among 20 on two workers, in whatever order. (One
    worker of the same cluster: a second cluster would cost its start and its homing again.)"""
    rows20, summary20 = campaign20
    data, source = machine
    one = engine.addresses[-1:]
    rows, summary = run_fault_campaign(engine, data, source, 6, seed=7, moves=MOVES, workers=one)
    assert summary["workers"] == 1
    assert table_rows(rows) == table_rows(rows20[:6])
    assert summary["baseline"] == summary20["baseline"]


def test_a_run_that_raises_is_recorded_with_its_traceback_and_the_campaign_completes(
        engine: Engine, machine: tuple[dict[str, Any], str], baseline_limits: Limits) -> None:
    data, source = machine
    tasks = fault_tasks(data, source, 3, seed=3, window_s=0.2, limits=baseline_limits, moves=MOVES)
    bad = tasks[1]["spec"]
    tasks[1] = {"spec": RunSpec(bad.run, data, source, ("kill:node=X9,at=10ms",), 0, MOVES),
                "limits": baseline_limits}
    rows = engine.map(execute, tasks)
    assert [r["run"] for r in rows] == [0, 1, 2]
    assert rows[1]["verdict"] == "error" and "no node 'X9'" in rows[1]["error"]
    assert "FaultSpecError" in rows[1]["traceback"] and "resolve_names" in rows[1]["traceback"]
    assert rows[0]["error"] == rows[2]["error"] == "" and rows[0]["verdict"] != "error"


def test_a_node_killed_at_rest_is_judged_a_required_stop_cia301_7_2_8(
        machine: tuple[dict[str, Any], str], baseline_limits: Limits, baseline_row: dict[str, Any]) -> None:
    """X2 off 50 ms after the move: its SYNC-driven TPDO1 (CiA 301 7.2.2.2) stops coming, and the
    master faults the machine after ``[bus] missing_tpdo_cycles`` (3) cycles without it, long
    before its heartbeat consumer (150 ms) would; latched, every axis at rest."""
    at_ms = round((baseline_row["moves_s"] + 0.05) * 1e3)
    row = _run(machine, baseline_limits, f"kill:node=X2,at={at_ms}ms")
    assert row["required_stop"] and row["stopped"], row["problems"]
    assert "TPDO1 of X2 at master" in row["evidence"] and "heartbeat of X2 at master" in row["evidence"]
    assert row["latch_reason"] == "no TPDO1 from X2 for 3 cycles"
    assert row["verdict"] == "stop-ok", row["problems"]
    # the table keeps what the observer saw: the run judged again from its row is the same
    assert rejudge(row, baseline_limits) == row
    # from the kill to the latch: three cycles without TPDO1, the kill somewhere in a cycle
    assert 0.002 < row["latched_at_s"] - at_ms * 1e-3 <= 0.0045


def test_a_kill_revived_within_the_tpdo_supervision_requires_no_stop(
        machine: tuple[dict[str, Any], str], baseline_limits: Limits, baseline_row: dict[str, Any]) -> None:
    """The same node off for 1.5 ms only: at most two TPDO1s missing, no consumer times out, so
    no stop is required, and none is made."""
    at_ms = round((baseline_row["moves_s"] + 0.05) * 1e3)
    row = _run(machine, baseline_limits, f"kill:node=X2,at={at_ms}ms,for=1.5ms")
    assert not row["required_stop"] and not row["stopped"], row["evidence"]


def test_a_kill_revived_within_a_heartbeat_is_a_stop_by_the_tpdo_supervision(
        machine: tuple[dict[str, Any], str], baseline_limits: Limits, baseline_row: dict[str, Any]) -> None:
    """Off for 5 ms: no heartbeat consumer times out, but five TPDO1s are missing; the enabled
    axis is cut off from the master, which must stop (and is judged to have had to)."""
    at_ms = round((baseline_row["moves_s"] + 0.05) * 1e3)
    row = _run(machine, baseline_limits, f"kill:node=X2,at={at_ms}ms,for=5ms")
    assert row["required_stop"] and row["stopped"], row["evidence"]
    assert "heartbeat" not in row["evidence"]
    assert row["verdict"] == "stop-ok", row["problems"]


def test_one_percent_corrupted_frames_are_judged_harmless_iso11898_1(
        machine: tuple[dict[str, Any], str], baseline_limits: Limits) -> None:
    row = _run(machine, baseline_limits, "corrupt:p=0.01", seed=5)
    assert row["error_frames"] > 5  # the faults happened ...
    assert not row["required_stop"] and not row["stopped"]
    assert row["verdict"] == "ok", row["problems"]  # ... and the figures stayed in their limits
    assert row["lost_frames"] == 0


def test_a_silent_drop_is_a_confirmed_frame_lost_and_counted_as_injected(
        machine: tuple[dict[str, Any], str], baseline_limits: Limits) -> None:
    """An RX overflow at every receiver: the frame was acknowledged on the wire, so the sender
    counts it as sent, and nobody has it -- the observer sees it lost, explained by the fault."""
    row = _run(machine, baseline_limits, "silent-drop:id=0x183,p=0.2", seed=2)
    assert row["lost_frames"] > 10
    assert row["lost_frames_unexplained"] == 0 and row["missed_receptions_unexplained"] == 0


def test_a_run_from_the_homed_snapshot_is_the_run_homed_afresh(machine: tuple[dict[str, Any], str]) -> None:
    data, source = machine
    spec = RunSpec(0, data, source, ("corrupt:id=0x180/0x780,p=0.05",), 11, MOVES)
    homed_bench(data, source)  # the snapshot exists
    from_snapshot, _ = run_motion(spec)
    afresh, _ = run_motion(dataclasses.replace(spec, use_snapshot=False))
    assert from_snapshot == afresh


def test_scenarios_are_drawn_from_the_seed_and_the_run_index_alone() -> None:
    nodes = Nodes({"X1": 1, "X2": 2, "Y": 3}, 0x7F)
    a = [draw_scenario(7, k, nodes, 1.0) for k in range(50)]
    assert [draw_scenario(7, k, nodes, 1.0) for k in reversed(range(50))][::-1] == a
    assert a != [draw_scenario(8, k, nodes, 1.0) for k in range(50)]
    from fieldbus.faults.spec import parse_faults

    drawn = {s.split(":")[0] for sc in a for s in sc.specs}
    assert drawn == set(ACTIONS)
    for sc in a:
        parse_faults(sc.specs)  # every draw is valid in the fault language


def test_a_sweep_on_two_workers_has_each_points_figures(
        engine: Engine, machine: tuple[dict[str, Any], str], tmp_path: Path) -> None:
    data, source = machine
    params = [parse_param("axes.Y.loops.position_bandwidth_hz=10:40:3")]
    rows, summary = run_sweep(engine, data, source, params, moves=MOVES)
    assert summary["workers"] == 2 and summary["points"] == 3
    assert [p["axes.Y.loops.position_bandwidth_hz"] for p in summary["grid"]] == [10.0, 25.0, 40.0]
    for p in summary["grid"]:
        assert p["error"] == "" and p["following_error_peak_max_m"] > 0
        assert p["overruns"] == 0 and "inter_axis_offset_peak_m" in p
    y_peaks = [p["following_error_peak_m.Y"] for p in summary["grid"]]
    assert y_peaks[0] > y_peaks[2]  # a stiffer position loop follows closer
    assert summary["best"]["axes.Y.loops.position_bandwidth_hz"] != 10.0


def test_the_cli_runs_a_campaign_on_an_existing_scheduler(engine: Engine, tmp_path: Path) -> None:
    out, table = tmp_path / "f.json", tmp_path / "f.csv"
    args = ["campaign", "faults", "--runs", "2", "--seed", "1", "--scheduler", engine.cluster.scheduler_address,
            "--json", str(out), "--out", str(table), "--quiet", "--move", "X1=0.05,Y=0.05"]
    for s in SETS:
        args += ["--set", s]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(out.read_text())
    assert summary["runs"] == 2 and summary["workers"] == 2
    assert [r["run"] for r in read_table(table)] == [0, 1]


def test_a_sweep_over_a_misspelt_key_is_refused_naming_it() -> None:
    result = CliRunner().invoke(app, ["campaign", "sweep", "--json", "x.json",
                                      "--param", "axes.X1.loops.position_bandwith_hz=10:40:3"],
                                env={"COLUMNS": "300"})
    assert result.exit_code == 2
    assert "axes.X1.loops.position_bandwith_hz" in result.output, result.output
