"""The rooms and their arrows (docs: architecture, "Layers and folders"; issue 11).

An arrow only points down: ``fieldbus`` (the protocol stack) imports nothing above it; the
drive (``drives``) knows no master, twin, emulator, daemon or CLI; the master (``master``, the
PLC task) never imports the drive, and nothing above it (the emulator's assembly, the daemon,
the CLI, the twin). Every import statement counts, wherever it stands: at the top, inside a
function (a lazy import), under ``TYPE_CHECKING``, and ``importlib.import_module("...")`` with
a literal name. The imports are read with :mod:`ast`, not by running the modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: room -> the top-level packages it must not import
FORBIDDEN: dict[str, frozenset[str]] = {
    "fieldbus": frozenset({"drives", "master", "twin", "emulator", "servonetd", "cli"}),
    "drives": frozenset({"master", "twin", "emulator", "servonetd", "cli"}),
    "master": frozenset({"drives", "emulator", "servonetd", "cli", "twin"}),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(source: str, module: str, *, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``, the module ``module``."""
    tree = ast.parse(source)
    package = module if is_package else module.rpartition(".")[0]
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the package, up level - 1
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            out.append((node.lineno, name))
        elif isinstance(node, ast.Call):
            f = node.func
            called = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if called in ("import_module", "__import__") and node.args \
                    and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                out.append((node.lineno, node.args[0].value))
    return out


def violations(room: str) -> list[str]:
    forbidden = FORBIDDEN[room]
    found = []
    for path in sorted((ROOT / room).rglob("*.py")):
        module = _module_name(path)
        for line, name in imported_modules(path.read_text(encoding="utf-8"), module,
                                           is_package=path.name == "__init__.py"):
            if name.split(".")[0] in forbidden:
                found.append(f"{path.relative_to(ROOT)}:{line}: imports {name}")
    return found


@pytest.mark.parametrize("room", sorted(FORBIDDEN))
def test_no_room_imports_a_room_above_it(room: str) -> None:
    assert (ROOT / room).is_dir()
    assert violations(room) == []


def test_the_reader_sees_every_kind_of_import() -> None:
    """The check can fail: each form of import in a module of master/ is found."""
    source = '''
from __future__ import annotations
from typing import TYPE_CHECKING
import drives.node
from drives.plant import effects
if TYPE_CHECKING:
    from emulator.build import build_drives
def lazy():
    import servonetd.daemon as d
    from ..cli import app
    importlib.import_module("twin.fit")
'''
    names = [n for _line, n in imported_modules(source, "master.sub.mod")]
    assert {"drives.node", "drives.plant", "emulator.build", "servonetd.daemon", "master.cli",
            "twin.fit"} <= set(names)
    assert [n for n in names if n.split(".")[0] in FORBIDDEN["master"]] == [
        "drives.node", "drives.plant", "emulator.build", "servonetd.daemon", "twin.fit"]
