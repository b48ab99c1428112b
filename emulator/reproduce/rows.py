"""The rows of a reproduction: a published figure beside the emulated one, as JSON and as a table.

The JSON (``--json``) of every reproduction::

    {"machine": "fin_actuator",
     "rows": [{"key": "pid.overshoot_pct", "published": 8.3, "emulated": 7.4, "unit": "%"}, ...]}

``published`` is null where the source gives no number for the experiment as run (a bound such
as "< 1 %" is null, with the bound in the row's optional ``note``; any experiment run off the
source's conditions, e.g. another step size, has null throughout). ``emulated`` comes from the
model and the method, never from the published value.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table


@dataclass(frozen=True)
class Row:
    key: str
    published: float | None
    emulated: float
    unit: str
    note: str = ""

    def departure(self) -> float | None:
        """emulated - published (None without a published figure)."""
        return None if self.published is None else self.emulated - self.published

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"key": self.key, "published": self.published,
                             "emulated": _finite(self.emulated), "unit": self.unit}
        if self.note:
            d["note"] = self.note
        return d


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def unpublished(rows: Iterable[Row]) -> list[Row]:
    """The same rows with no published figure (an experiment run off the source's conditions)."""
    return [Row(r.key, None, r.emulated, r.unit, r.note) for r in rows]


#: A figure by trial or iteration: (key, values, unit), written as a row whose ``emulated`` is
#: the list (``published`` null).
Series = tuple[str, Sequence[float], str]


def rows_json(machine: str, rows: Sequence[Row], series: Sequence[Series] = (),
              facts: Mapping[str, str] | None = None) -> dict[str, Any]:
    """``{"machine", **facts, "rows"}``: ``facts`` are what a row cannot hold (a row is a
    number), such as the bus a reproduction ran on."""
    out = [r.to_dict() for r in rows]
    out += [{"key": key, "published": None, "emulated": [float(v) for v in values], "unit": unit}
            for key, values, unit in series]
    return {"machine": machine, **(facts or {}), "rows": out}


def write_json(path: Path, machine: str, rows: Sequence[Row], series: Sequence[Series] = (),
               facts: Mapping[str, str] | None = None) -> None:
    path.write_text(json.dumps(rows_json(machine, rows, series, facts), indent=2) + "\n")


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    a = abs(x)
    if a < 1.0 or a >= 1e5:
        return f"{x:.4g}"  # four significant digits (0.02092, 7.038e-05)
    return f"{x:.4f}".rstrip("0").rstrip(".") if a < 100 else f"{x:.2f}"


def print_table(console: Console, machine: str, rows: Sequence[Row], title: str = "") -> None:
    """The rows as a table: key, published, emulated, departure (emulated - published), unit;
    the notes in a column on a wide console, below the table on a narrow one."""
    wide = console.width >= 140
    table = Table(title=title or f"{machine}: published vs emulated")
    columns = [("key", "left"), ("published", "right"), ("emulated", "right"),
               ("departure", "right"), ("unit", "left")] + ([("note", "left")] if wide else [])
    for name, justify in columns:
        table.add_column(name, justify=justify, no_wrap=name != "note")  # type: ignore[arg-type]
    for r in rows:
        cells = [r.key, _fmt(r.published), _fmt(r.emulated), _fmt(r.departure()), r.unit]
        table.add_row(*cells, *([r.note] if wide else []))
    console.print(table)
    if not wide:
        for r in rows:
            if r.note:
                console.print(f"  {r.key}: {r.note}", soft_wrap=True)
