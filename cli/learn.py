"""``servonet learn``: iterative learning control over repetitions of a machine's motion.

``servonet learn --config FILE --trials N`` homes the emulated machine of FILE (drives, bus and
master on simulated time), checks the convergence norm ``max_w |Q (1 - lambda L PS)|`` of every
axis (:mod:`master.learning`: L the ZPETC inverse of the axis's process sensitivity from the
machine file, Q a zero-phase Butterworth low-pass), then runs the motion N times, learning a
feed-forward force table per axis between trials, one entry per cycle, in step with the
set-point: on an axis the drive closes (csp, csv) in the torque offset 0x60B2 of the RPDO; on
an axis whose loop the master closes itself (cst, ``[axes.X.controller]``) added to the current
of the master's loop in the cycle, before its current limit, and sent in the target torque
0x6071 (its L then from the master's loop: the controller's law and gains on the identified
model of its table, with the bus's delay, :meth:`master.learning.ProcessSensitivity.from_loop`),
the loop following the master's set-point. Before the first trial the drive's factor group is
read back by SDO and a file that disagrees with it is refused (a table would act scaled), and
the motion is run once unrecorded (every trial then starts from the motion's own end).

The machine files name no motion, so the command uses the master's default motion
(:func:`master.learning.default_motion`: every independently moved axis out by 40 % of its
travel and back, at half the lowest velocity limit, slower where a cst loop lags) and says so. An axis whose RPDO does not map
the torque offset gets it appended to RPDO1 when the PDO has room (8 bytes), and the command
says so (a cst axis needs none).

Only the options live here; the emulator, the master and scipy are imported when it runs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

#: Bytes of each object the master maps in an RPDO (master/axis.py's codes).
_RPDO_BYTES = {"controlword": 2, "target_position": 4, "torque_offset": 2, "target_torque": 2,
               "target_velocity": 4, "velocity_offset": 4, "modes_of_operation": 1}


def prepared_data(data: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """The machine file's data with the torque offset mapped on every drive-closed axis (the
    notes say where it was added; a cst axis plays its table in its target torque); ValueError
    naming the key where it cannot be."""
    import copy

    out = copy.deepcopy(data)
    notes = []
    for name, a in out.get("axes", {}).items():
        if a.get("mode", "csp") == "cst":
            continue
        pdo = a.setdefault("pdo", {})
        rpdo = pdo.get("rpdo", [["controlword", "target_position", "torque_offset"]])
        if any("torque_offset" in m for m in rpdo):
            continue
        first = list(rpdo[0])
        size = sum(_RPDO_BYTES.get(o, 8) for o in first)
        if size + 2 > 8:
            raise ValueError(f"axes.{name}.pdo.rpdo: no torque_offset mapped and no room for it in "
                             f"RPDO1 ({size} of 8 bytes used): map it to learn")
        pdo["rpdo"] = [[*first, "torque_offset"], *rpdo[1:]]
        notes.append(f"axes.{name}.pdo.rpdo: torque_offset (0x60B2) appended to RPDO1 to play the table")
    return out, notes


def learn(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="The machine file (TOML); "
                                                "default: the shipped default_gantry.toml.")] = None,
    trials: Annotated[int, typer.Option("--trials", "-n", help="Repetitions of the motion.")] = 6,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the errors by trial and "
                                                   "the norms here (JSON).")] = None,
    plot_path: Annotated[Path | None, typer.Option("--plot", help="Write a PNG: the error of the "
                                                   "first and last trial per axis, the peak by trial.")] = None,
    q_hz: Annotated[float | None, typer.Option("--q-hz", help="Cut-off of the zero-phase Butterworth "
                                               "Q, Hz, every axis (default: the file's "
                                               "[axes.X.learning], else 400).")] = None,
    q_order: Annotated[int | None, typer.Option("--q-order", help="Order of the Butterworth Q "
                                                "(default: the file's, else 2).")] = None,
    learning_factor: Annotated[float | None, typer.Option("--learning-factor", help="The learning "
                                                          "factor lambda of F + lambda L E "
                                                          "(default: the file's, else 1).")] = None,
    save_table: Annotated[Path | None, typer.Option("--save-table", help="Save the learned tables "
                                                    "(JSON) for a later run.")] = None,
    load_table: Annotated[Path | None, typer.Option("--load-table", help="Start from tables a "
                                                    "previous run saved.")] = None,
) -> None:
    """N repetitions of the machine file's motion with iterative learning control: the error of
    each trial per axis, the convergence norm per axis."""
    from rich.console import Console

    console = Console()
    try:
        result, machine_name, notes = run_learning(config, trials, q_hz, q_order, learning_factor,
                                                   load_table)
    except ValueError as exc:  # ConfigError, ConvergenceError are ValueErrors
        console.print(f"[bold red]error:[/bold red] {exc}")
        sys.exit(2)
    for n in notes + result.stopped:
        console.print(f"note: {n}", soft_wrap=True)
    doc = result_json(result, machine_name, notes)
    _print(console, doc)
    if json_path is not None:
        json_path.write_text(json.dumps(doc, indent=2) + "\n")
    if plot_path is not None:
        plot_learning(result, plot_path, machine_name)
    if save_table is not None:
        from master.learning import save_tables

        save_tables(save_table, result.tables, machine=machine_name, cycle_s=doc["cycle_s"],
                    trials=trials)


def run_learning(config: Path | None, trials: int, q_hz: float | None, q_order: int | None,
                 learning_factor: float | None,
                 load_table: Path | None = None) -> tuple[Any, str, list[str]]:
    """Home the machine of ``config`` on the bench and learn; (LearningResult, machine, notes)."""
    import tomllib  # Python >= 3.11 (pyproject's requires-python)

    from emulator.bench import make_bench
    from emulator.machine_file import parse_machine
    from master.config import ConfigError, default_config_path
    from master.learning import (
        check_table_scaling,
        default_motion,
        learn,
        learners_for,
        load_tables,
        settings_for,
    )

    if trials < 1:
        raise ValueError(f"--trials ({trials}) must be at least 1")
    path = config or default_config_path()
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError("", f"machine file {str(path)!r} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"not valid TOML: {exc}", str(path)) from None
    data, notes = prepared_data(data)
    machine_config = parse_machine(data, str(path))
    # an option given applies to every axis; else each axis's [axes.X.learning], else defaults
    settings = {a.name: settings_for(a, q_hz, q_order, learning_factor) for a in machine_config.axes}
    bench = make_bench(machine_config)
    m = bench.master
    learners = learners_for(m, settings)
    for lr in learners.values():
        lr.check()  # refuse before the machine is even homed
    tables = (load_tables(load_table, machine=machine_config.name, cycle_s=machine_config.cycle_s)
              if load_table is not None else None)

    for name in m.follow_setpoints():  # cst: the master's loop plays the motion's set-points
        law = m.axes[name].loop.config.law  # type: ignore[union-attr]
        notes.append(f"axes.{name}: the master closes the loop ({law}); "
                     "its table joins the loop's current (sent in 0x6071), L from that loop")

    async def session() -> Any:
        await m.boot()
        await check_table_scaling(m)
        await m.enable()
        await m.home()
        motion = default_motion(m)
        notes.append(f"the machine file names no motion; learning on the default one: {motion.description}")
        notes.append("the motion ran once before trial 1, unrecorded: every trial starts from its end")
        return await learn(m, motion, trials, learners, initial_tables=tables)

    result = bench.run(session())
    return result, machine_config.name, notes


def result_json(result: Any, machine: str, notes: list[str]) -> dict[str, Any]:
    peak = result.peak_by_trial_m()
    rms = result.rms_by_trial_m()
    first = next(iter(result.trials[0].errors_m.values()))
    return {
        "machine": machine,
        "cycle_s": result.cycle_s,
        "motion": result.motion.description,
        "trials": len(result.trials),
        "samples_per_trial": len(first),
        "convergence_norm": result.norms,
        "convergence_norm_at_hz": result.norm_at_hz,
        "following_error_peak_um_by_trial": {a: [v * 1e6 for v in vs] for a, vs in peak.items()},
        "following_error_rms_um_by_trial": {a: [v * 1e6 for v in vs] for a, vs in rms.items()},
        "response_gain_by_trial": {a: [None if v != v else v for v in vs]
                                   for a, vs in result.response_gain_by_trial.items()},
        "stopped": result.stopped,
        "notes": notes,
    }


def _print(console: Any, doc: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title=f"{doc['machine']}: iterative learning, peak following error by trial (um)")
    table.add_column("axis")
    table.add_column("norm", justify="right")
    for k in range(doc["trials"]):
        table.add_column(str(k + 1), justify="right")
    for a, vs in doc["following_error_peak_um_by_trial"].items():
        table.add_row(a, f"{doc['convergence_norm'][a]:.3f}", *(f"{v:.1f}" for v in vs))
    console.print(table)


def plot_learning(result: Any, path: Path, machine: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    axes = list(result.trials[0].errors_m)
    fig, ax = plt.subplots(len(axes) + 1, 1, figsize=(9, 2.4 * (len(axes) + 1)))
    for i, a in enumerate(axes):
        e0 = result.trials[0].errors_m[a] * 1e6
        e1 = result.trials[-1].errors_m[a] * 1e6
        t = np.arange(len(e0)) * result.cycle_s
        ax[i].plot(t, e0, label="trial 1")
        ax[i].plot(t, e1, label=f"trial {len(result.trials)}")
        ax[i].set_ylabel(f"{a} error (um)")
        ax[i].legend(loc="upper right")
    for a, vs in result.peak_by_trial_m().items():
        ax[-1].semilogy(range(1, len(vs) + 1), [max(v * 1e6, 1e-3) for v in vs], "o-", label=a)
    ax[-1].set_xlabel("trial")
    ax[-1].set_ylabel("peak error (um)")
    ax[-1].legend()
    ax[0].set_title(f"{machine}: iterative learning control")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
