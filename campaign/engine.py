"""Dask as the campaign's engine, and the table it fills.

:class:`Engine` is a ``distributed.Client``: on a :class:`distributed.LocalCluster` of
``workers`` processes (one thread each: a run is pure-Python simulation and holds the GIL), or
on an existing scheduler (``tcp://HOST:8786``, started by ``dask scheduler`` / ``dask worker``,
dask-jobqueue, dask-kubernetes...; its workers need servonet installed). Runs are submitted at
once and gathered with ``as_completed``, as they finish, behind a progress bar. A run that
raises inside :func:`campaign.run.execute` is already a row with its traceback; a run that
takes its worker down (Dask gives up on it: ``KilledWorker``) becomes such a row here. The
rows are sorted by run index, so the table depends on the runs alone, not on which worker
took which.

The table is written with pyarrow: parquet, or CSV for a ``.csv`` suffix. Host-dependent
columns (a run's wall time) are kept out of it, so the same seed gives the same file on one
worker and on four.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

#: Columns that depend on the host, not on the run (dropped from the table).
HOST_COLUMNS = ("_wall_s",)


class Engine:
    """A Dask client for a campaign (a context manager: the LocalCluster is closed after)."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None) -> None:
        from distributed import Client, LocalCluster

        if workers is not None and workers < 1:
            raise ValueError(f"--workers {workers}: at least one worker")
        self.cluster = None
        if scheduler:
            self.client = Client(scheduler)
        else:
            self.cluster = LocalCluster(
                n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                dashboard_address=":0", silence_logs=logging.ERROR)
            self.client = Client(self.cluster)

    @property
    def workers(self) -> int:
        return len(self.addresses)

    @property
    def addresses(self) -> list[str]:
        """The workers' addresses, sorted."""
        return sorted(self.client.scheduler_info()["workers"])

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def on_every_worker(self, fn: Callable[..., Any], *args: Any) -> list[Any]:
        """``fn(*args)`` once on each worker, as a task (``Client.run`` would call it inside the
        worker's event loop, where a run on simulated time cannot start its own)."""
        futures = [self.client.submit(fn, *args, workers=[addr], allow_other_workers=False, pure=False)
                   for addr in self.addresses]
        return list(self.client.gather(futures))

    def map(self, fn: Callable[[Mapping[str, Any]], dict[str, Any]], tasks: Sequence[Mapping[str, Any]],
            *, progress: bool = False, label: str = "runs",
            on_row: Callable[[dict[str, Any]], None] | None = None,
            workers: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """``fn`` over ``tasks`` on the cluster (only on ``workers``, addresses, if given); the
        rows, sorted by ``run``. ``on_row`` sees each row as it comes in (in the order the runs
        finish)."""
        from distributed import as_completed

        batch = uuid.uuid4().hex[:8]
        futures = self.client.map(fn, list(tasks), key=[f"{label}-{batch}-{t['spec'].run}" for t in tasks],
                                  pure=False, workers=list(workers) if workers else None,
                                  allow_other_workers=False)
        index = {f.key: t for f, t in zip(futures, tasks, strict=True)}
        rows: list[dict[str, Any]] = []
        bar = _Bar(len(futures), label) if progress else None
        try:
            for fut in as_completed(futures):
                if fut.status == "finished":
                    row = fut.result()
                else:  # the run took its worker down, or could not be sent: recorded, not lost
                    exc = fut.exception()
                    spec = index[fut.key]["spec"]
                    row = {"run": spec.run, **index[fut.key].get("columns", {}),
                           "faults": " ".join(spec.specs), "fault_seed": spec.fault_seed,
                           "verdict": "error", "unsafe": False,
                           "error": f"{type(exc).__name__}: {exc}",
                           "traceback": "".join(traceback.format_exception(exc))}
                fut.release()
                rows.append(row)
                if on_row is not None:
                    on_row(row)
                if bar is not None:
                    bar.advance(row)
        finally:
            if bar is not None:
                bar.close()
        rows.sort(key=lambda r: r["run"])
        return rows


class _Bar:
    """A rich progress bar on stderr, with the count of unsafe runs and errors so far."""

    def __init__(self, total: int, label: str) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[note]}"),
                                 console=Console(stderr=True))
        self.task = self.progress.add_task(label, total=total, note="")
        self.unsafe = self.errors = 0
        self.progress.start()

    def advance(self, row: Mapping[str, Any]) -> None:
        self.unsafe += bool(row.get("unsafe"))
        self.errors += row.get("verdict") == "error"
        self.progress.update(self.task, advance=1, note=f"unsafe {self.unsafe}  errors {self.errors}")

    def close(self) -> None:
        self.progress.stop()


def table_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows without the host-dependent columns, every row with every column (None where a
    row has none: an error row has no figures)."""
    columns: dict[str, None] = {}
    for r in rows:
        for k in r:
            if k not in HOST_COLUMNS:
                columns.setdefault(k, None)
    return [{k: r.get(k) for k in columns} for r in rows]


def write_table(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """The runs as a table: parquet (pyarrow), or CSV when ``path`` ends in ``.csv``."""
    import pyarrow as pa

    table = pa.Table.from_pylist(table_rows(rows))
    if path.suffix.lower() == ".csv":
        import pyarrow.csv as pacsv

        pacsv.write_csv(table, str(path))
    else:
        import pyarrow.parquet as pq

        pq.write_table(table, str(path))


def read_table(path: Path) -> list[dict[str, Any]]:
    """A table written by :func:`write_table`, as rows."""
    if path.suffix.lower() == ".csv":
        import pyarrow.csv as pacsv

        return pacsv.read_csv(str(path)).to_pylist()
    import pyarrow.parquet as pq

    return pq.read_table(str(path)).to_pylist()


def timings(rows: Sequence[Mapping[str, Any]], wall_s: float) -> dict[str, float]:
    """Host-dependent figures of a campaign: the slowest and mean run, the whole campaign."""
    walls = [float(r["_wall_s"]) for r in rows if "_wall_s" in r]
    return {"slowest_run_s": max(walls, default=0.0),
            "mean_run_s": sum(walls) / len(walls) if walls else 0.0, "wall_s": wall_s}


class Stopwatch:
    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0
