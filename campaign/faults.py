"""``servonet campaign faults``: N runs of the machine's motion, each with a random fault
scenario (:mod:`campaign.scenarios`), each judged (:mod:`campaign.judge`).

First a no-fault baseline of the same motion: it gives the limits of the motion's figures
(:class:`campaign.judge.Limits`) and the window in which fault times are drawn (the motion's
duration). A baseline that does not run clean is an error: there is nothing to judge against.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from campaign.engine import Engine, Stopwatch, timings
from campaign.judge import Limits
from campaign.run import RunSpec, execute
from campaign.scenarios import ACTIONS, Nodes, draw_scenario

BASELINE_RUN = -1


class BaselineError(RuntimeError):
    """The no-fault baseline did not run clean."""


def nodes_of(machine: Mapping[str, Any]) -> Nodes:
    from master.machine import MASTER_NODE_ID

    axes = {name: int(a["node_id"]) for name, a in machine["axes"].items()}
    return Nodes(axes, MASTER_NODE_ID)


def fault_tasks(machine: Mapping[str, Any], source: str, runs: int, seed: int, window_s: float,
                limits: Limits, *, moves: Sequence[Mapping[str, float]] = (),
                actions: Sequence[str] = ACTIONS, fixed: Sequence[str] = (),
                first_run: int = 0) -> list[dict[str, Any]]:
    """One task per run: its drawn scenario (plus the ``fixed`` specs) on the machine."""
    nodes = nodes_of(machine)
    tasks = []
    for k in range(first_run, first_run + runs):
        sc = draw_scenario(seed, k, nodes, window_s, actions)
        spec = RunSpec(k, machine, source, (*sc.specs, *fixed), sc.fault_seed, tuple(moves))
        tasks.append({"spec": spec, "limits": limits})
    return tasks


def baseline(engine: Engine, machine: Mapping[str, Any], source: str,
             moves: Sequence[Mapping[str, float]], workers: Sequence[str] | None = None) -> dict[str, Any]:
    row = engine.map(execute, [{"spec": RunSpec(BASELINE_RUN, machine, source, moves=tuple(moves))}],
                     label="baseline", workers=workers)[0]
    if row["verdict"] == "error":
        raise BaselineError(f"the no-fault baseline raised: {row['error']}\n{row['traceback']}")
    if row.get("fault"):
        raise BaselineError(f"the no-fault baseline stopped in FAULT: {row['fault']}")
    return row


def limits_of(base: Mapping[str, Any], machine: Mapping[str, Any] | None = None) -> Limits:
    """The limits from the baseline's row; with the ``machine`` file's data, each axis's floor
    from its following-error window too."""
    fe = {k.split(".", 1)[1]: v for k, v in base.items() if k.startswith("following_error_peak_m.")}
    axes = (machine or {}).get("axes", {})
    windows = {name: float(axis["limits"]["following_error_window_m"]) for name, axis in axes.items()
               if "following_error_window_m" in axis.get("limits", {})}
    return Limits.from_baseline({"following_error_peak_m": fe,
                                 "inter_axis_offset_peak_m": base["inter_axis_offset_peak_m"],
                                 "overruns": base["overruns"]}, windows)


def actions_of(faults: str) -> list[str]:
    return sorted({spec.split(":", 1)[0] for spec in faults.split()})


def summary(rows: Sequence[Mapping[str, Any]], *, workers: int, wall_s: float, seed: int,
            base: Mapping[str, Any], limits: Limits, source: str) -> dict[str, Any]:
    """The campaign's JSON: counts, by action (a run counts under each action it holds), the
    unsafe and failed runs with their reasons."""
    by_action: dict[str, dict[str, Any]] = {}
    for r in rows:
        for action in actions_of(str(r.get("faults") or "")):
            a = by_action.setdefault(action, {"runs": 0, "required_stop": 0, "stopped": 0,
                                              "unsafe": 0, "lost_frames": 0, "verdicts": Counter()})
            a["runs"] += 1
            a["required_stop"] += bool(r.get("required_stop"))
            a["stopped"] += bool(r.get("stopped"))
            a["unsafe"] += bool(r.get("unsafe"))
            a["lost_frames"] += int(r.get("lost_frames") or 0)
            a["verdicts"][r["verdict"]] += 1
    for a in by_action.values():
        a["verdicts"] = dict(sorted(a["verdicts"].items()))
    detections = [float(r["detection_s"]) for r in rows
                  if r.get("required_stop") and r.get("stopped") and r.get("detection_s") is not None]
    margins = [float(r["stop_margin_m"]) for r in rows if r.get("stop_margin_m") is not None]
    return {
        "engine": "dask",
        "workers": workers,
        "runs": len(rows),
        "unsafe": sum(bool(r.get("unsafe")) for r in rows),
        "lost_frames": sum(int(r.get("lost_frames") or 0) for r in rows),
        "lost_frames_unexplained": sum(int(r.get("lost_frames_unexplained") or 0) for r in rows),
        "errors": sum(r["verdict"] == "error" for r in rows),
        "tx_queue_drops": sum(int(r.get("tx_queue_drops") or 0) for r in rows),
        "by_verdict": dict(sorted(Counter(r["verdict"] for r in rows).items())),
        "by_action": dict(sorted(by_action.items())),
        "required_stops": sum(bool(r.get("required_stop")) for r in rows),
        "stops": sum(bool(r.get("stopped")) for r in rows),
        "detection_s_max": max(detections, default=None),
        "stop_margin_m_min": min(margins, default=None),
        **timings(rows, wall_s),
        "seed": seed,
        "config": source,
        "baseline": {k: v for k, v in base.items() if not k.startswith("_") and k not in ("traceback",)},
        "limits": limits.as_dict(),
        "unsafe_runs": [{"run": r["run"], "faults": r["faults"], "fault_seed": r["fault_seed"],
                         "problems": r.get("problems", ""), "evidence": r.get("evidence", "")}
                        for r in rows if r.get("unsafe")],
        "failed_runs": [{"run": r["run"], "faults": r["faults"], "error": r["error"]}
                        for r in rows if r["verdict"] == "error"],
    }


def run_fault_campaign(engine: Engine, machine: Mapping[str, Any], source: str, runs: int, seed: int,
                       *, moves: Sequence[Mapping[str, float]] = (), actions: Sequence[str] = ACTIONS,
                       fixed: Sequence[str] = (), progress: bool = False,
                       on_row: Any = None, workers: Sequence[str] | None = None,
                       ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The campaign on ``engine`` (only on the ``workers`` addresses, if given): the baseline,
    then the runs; (rows, summary)."""
    clock = Stopwatch()
    base = baseline(engine, machine, source, moves, workers)
    limits = limits_of(base, machine)
    window_s = float(base["moves_s"])
    tasks = fault_tasks(machine, source, runs, seed, window_s, limits, moves=moves, actions=actions,
                        fixed=fixed)
    rows = engine.map(execute, tasks, progress=progress, label="faults", on_row=on_row, workers=workers)
    return rows, summary(rows, workers=len(workers) if workers else engine.workers, wall_s=clock(),
                         seed=seed, base=base, limits=limits, source=source)


def plot(rows: Sequence[Mapping[str, Any]], path: Path, title: str = "") -> None:
    """Verdicts by fault action (stacked bars), and the stop margins of the stops."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = ["ok", "stop-ok", "degraded", "nuisance-stop", "unsafe", "error"]
    colours = {"ok": "#4c9f70", "stop-ok": "#3b75af", "degraded": "#e0a030", "nuisance-stop": "#b07cc6",
               "unsafe": "#c0392b", "error": "#555555"}
    counts: dict[str, Counter[str]] = {}
    for r in rows:
        for action in actions_of(str(r.get("faults") or "")):
            counts.setdefault(action, Counter())[r["verdict"]] += 1
    actions = sorted(counts)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    bottom = [0] * len(actions)
    for verdict in order:
        heights = [counts[a][verdict] for a in actions]
        if any(heights):
            ax1.bar(actions, heights, bottom=bottom, label=verdict, color=colours[verdict])
            bottom = [b + h for b, h in zip(bottom, heights, strict=True)]
    ax1.set_ylabel("runs holding the action")
    ax1.set_title(title or "verdicts by fault action")
    ax1.tick_params(axis="x", rotation=30)
    ax1.legend(fontsize=8)
    stops = [r for r in rows if r.get("stopped") and r.get("detection_s") is not None
             and r.get("stop_margin_m") is not None]
    ax2.scatter([1e3 * float(r["detection_s"]) for r in stops],
                [1e3 * float(r["stop_margin_m"]) for r in stops],
                s=12, c=[colours[r["verdict"]] for r in stops])
    ax2.set_xlabel("detection: latch - first evidence, ms")
    ax2.set_ylabel("smallest stop margin over the axes, mm")
    ax2.set_title("required stops")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
