"""``servonet campaign sweep``: the machine's motion over a grid (or random draws) of machine-file
keys, each point's demo figures in the table, the figure of merit over the grid.

A parameter is ``KEY=LO:HI:N`` (N points from LO to HI, ends included) or ``KEY=V1,V2,...``;
``KEY`` is a dotted machine-file key (``axes.X1.loops.position_bandwidth_hz``). Each point is
applied to the parsed TOML mapping *before* validation (:func:`emulator.machine_file.parse_machine`), so a
misspelt key or a value out of range is refused with the configuration's own message, which
names the key -- for every point, before anything runs. ``--samples N`` draws N points instead,
uniformly in each LO..HI (or among the listed values), seeded by ``--seed``.

The figure of merit (``--merit``) is any numeric column of the table; the default,
``following_error_peak_max_m``, is the largest peak following error over the axes.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from campaign.engine import Engine, Stopwatch, timings
from campaign.run import RunSpec, execute

DEFAULT_MERIT = "following_error_peak_max_m"


class ParamError(ValueError):
    """A ``--param`` or ``--set`` that cannot be understood; the message names it."""


@dataclass(frozen=True)
class Param:
    key: str
    values: tuple[float, ...]  # the grid's values (a range: its N points)
    low: float
    high: float
    listed: bool  # given as a list (samples pick among them) rather than a range


def parse_param(text: str) -> Param:
    key, eq, spec = text.partition("=")
    key = key.strip()
    if not eq or not key or not spec.strip():
        raise ParamError(f"--param {text!r}: expected KEY=LO:HI:N or KEY=V1,V2,...")
    try:
        if ":" in spec:
            parts = spec.split(":")
            if len(parts) != 3:
                raise ParamError(f"--param {text!r}: a range is LO:HI:N")
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n < 1:
                raise ParamError(f"--param {text!r}: N must be at least 1")
            values = tuple(float(v) for v in np.linspace(lo, hi, n))
            return Param(key, values, lo, hi, False)
        values = tuple(float(v) for v in spec.split(","))
    except ValueError as exc:
        if isinstance(exc, ParamError):
            raise
        raise ParamError(f"--param {text!r}: {spec!r} is not numbers (LO:HI:N or V1,V2,...)") from None
    return Param(key, values, min(values), max(values), True)


def toml_value(text: str) -> Any:
    """A ``--set`` value as TOML reads it (``20.0``, ``true``, ``"csp"``, ``[1, 2]``); a bare
    word is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def with_value(data: Mapping[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """``data`` with ``dotted`` set; a number keeps the type of the value it replaces (an
    integer key stays an integer, so ``homing.method=37`` is not 37.0)."""
    from master.config import replace_in

    node: Any = data
    for k in dotted.split("."):
        node = node.get(k) if isinstance(node, Mapping) else None
    if isinstance(node, int) and not isinstance(node, bool) and isinstance(value, float) \
            and value.is_integer():
        value = int(value)
    return replace_in(dict(data), dotted, value)


def load_machine(path: Path | None, sets: Sequence[str] = ()) -> tuple[dict[str, Any], str]:
    """The machine file as a TOML mapping, with the ``--set KEY=VALUE`` overrides, checked by
    :func:`emulator.machine_file.parse_machine` (a :class:`master.config.ConfigError` names the key)."""
    from emulator.machine_file import parse_machine
    from master.config import ConfigError, default_config_path

    p = path or default_config_path()
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("", f"machine file {str(p)!r} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"not valid TOML: {exc}", str(p)) from None
    for text in sets:
        key, eq, value = text.partition("=")
        if not eq or not key.strip():
            raise ParamError(f"--set {text!r}: expected KEY=VALUE")
        data = with_value(data, key.strip(), toml_value(value.strip()))
    parse_machine(data, str(p))
    return data, str(p)


def points(params: Sequence[Param], samples: int | None, seed: int) -> list[dict[str, float]]:
    """The grid (every combination), or ``samples`` random draws."""
    if not params:
        raise ParamError("--param: at least one parameter to sweep")
    keys = [p.key for p in params]
    if len(set(keys)) != len(keys):
        raise ParamError("--param: a key is given twice")
    if samples is None:
        return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(p.values for p in params))]
    out = []
    for k in range(samples):
        rng = np.random.default_rng(np.random.SeedSequence([seed, k]))
        out.append({p.key: (p.values[int(rng.integers(len(p.values)))] if p.listed
                            else float(rng.uniform(p.low, p.high))) for p in params})
    return out


def sweep_tasks(machine: Mapping[str, Any], source: str, grid: Sequence[Mapping[str, float]],
                moves: Sequence[Mapping[str, float]] = ()) -> list[dict[str, Any]]:
    """One task per point, every point's machine checked here first (ConfigError names the key)."""
    from emulator.machine_file import parse_machine

    tasks = []
    for k, point in enumerate(grid):
        data: dict[str, Any] = dict(machine)
        for key, value in point.items():
            data = with_value(data, key, value)
        parse_machine(data, source)
        tasks.append({"spec": RunSpec(k, data, source, moves=tuple(moves)), "columns": dict(point)})
    return tasks


def add_merit(row: dict[str, Any]) -> dict[str, Any]:
    peaks = [v for k, v in row.items() if k.startswith("following_error_peak_m.") and v is not None]
    row["following_error_peak_max_m"] = max(peaks) if peaks else None
    return row


def run_sweep(engine: Engine, machine: Mapping[str, Any], source: str, params: Sequence[Param],
              *, samples: int | None = None, seed: int = 0, moves: Sequence[Mapping[str, float]] = (),
              merit: str = DEFAULT_MERIT, progress: bool = False) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    clock = Stopwatch()
    grid = points(params, samples, seed)
    tasks = sweep_tasks(machine, source, grid, moves)
    rows = [add_merit(r) for r in engine.map(execute, tasks, progress=progress, label="sweep")]
    for r in rows:  # no faults in a sweep
        r.pop("faults", None)
        r.pop("fault_seed", None)
    if rows and merit not in rows[0] and not any(merit in r for r in rows):
        raise ParamError(f"--merit {merit!r}: not a column of the table "
                         f"(e.g. {DEFAULT_MERIT}, inter_axis_offset_peak_m, following_error_rms_m.X1)")
    figure_keys = [k for k in rows[0] if _is_figure(k)] if rows else []
    per_point = [{**{p.key: r[p.key] for p in params},
                  **{k: r.get(k) for k in figure_keys}, "error": r.get("error", "")} for r in rows]
    ok = [r for r in rows if not r.get("error") and isinstance(r.get(merit), int | float)]
    best = min(ok, key=lambda r: r[merit]) if ok else None
    out = {
        "engine": "dask",
        "workers": engine.workers,
        "points": len(rows),
        "mode": "grid" if samples is None else "samples",
        "params": {p.key: (list(p.values) if samples is None or p.listed else [p.low, p.high]) for p in params},
        "merit": merit,
        "grid": per_point,
        "best": None if best is None else {**{p.key: best[p.key] for p in params}, merit: best[merit]},
        "errors": sum(bool(r.get("error")) for r in rows),
        "failed_points": [{"run": r["run"], **{p.key: r[p.key] for p in params}, "error": r["error"]}
                          for r in rows if r.get("error")],
        **timings(rows, clock()),
        "seed": seed,
        "config": source,
    }
    return rows, out


def _is_figure(key: str) -> bool:
    return key.split(".", 1)[0] in ("following_error_rms_m", "following_error_peak_m", "following_error_peak_max_m",
                                    "inter_axis_offset_peak_m", "inter_axis_offset_rms_m", "overruns",
                                    "cycles", "late_tpdos", "bus_load", "fault", "motion_s", "homed")


def plot(rows: Sequence[Mapping[str, Any]], params: Sequence[Param], merit: str, path: Path,
         *, is_grid: bool = True) -> None:
    """The figure of merit over the grid: a curve for one parameter, a map for two, a scatter per
    parameter beyond (or for random draws)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def value(r: Mapping[str, Any]) -> float:
        v = r.get(merit)
        return float(v) if isinstance(v, int | float) and not r.get("error") else math.nan

    keys = [p.key for p in params]
    if len(params) == 2 and is_grid and len(rows) == len(params[0].values) * len(params[1].values):
        a, b = params
        z = np.array([value(r) for r in rows]).reshape(len(a.values), len(b.values))
        fig, ax = plt.subplots(figsize=(6.5, 5))
        mesh = ax.pcolormesh(b.values, a.values, z * 1e6 if merit.endswith("_m") else z,
                             shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=merit + (" (um)" if merit.endswith("_m") else ""))
        ax.set_xlabel(b.key)
        ax.set_ylabel(a.key)
    else:
        fig, axes = plt.subplots(1, len(keys), figsize=(5.5 * len(keys), 4), squeeze=False)
        for ax, key in zip(axes[0], keys, strict=True):
            pts = sorted((float(r[key]), value(r)) for r in rows)
            xs, ys = [p[0] for p in pts], [p[1] * (1e6 if merit.endswith("_m") else 1) for p in pts]
            ax.plot(xs, ys, "o-" if len(keys) == 1 else "o", ms=4)
            ax.set_xlabel(key)
            ax.set_ylabel(merit + (" (um)" if merit.endswith("_m") else ""))
            ax.grid(True, alpha=0.3)
    fig.suptitle(f"{merit} over the sweep")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
