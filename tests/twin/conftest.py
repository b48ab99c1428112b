"""Recordings shared by the twin's fieldbus tests (each costs seconds of emulation)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.twin.trace_session import NOMINAL_EFFECTS, VALIDATION_MOVES, record, write_machine


@pytest.fixture(scope="session")
def nominal_machine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The machine file the user has: the default gantry's X1 as it left the factory."""
    return write_machine(tmp_path_factory.mktemp("nominal") / "x1.toml", NOMINAL_EFFECTS)


@pytest.fixture(scope="session")
def nominal_validation_trace(nominal_machine: Path) -> Path:
    """The validation session (:data:`VALIDATION_MOVES`) on the nominal machine."""
    return record(nominal_machine, nominal_machine.with_name("x1_validation.log"), VALIDATION_MOVES)
