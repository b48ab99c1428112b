"""Experiment readers: EMPS .mat layout and CSV with the same names; errors name the variable."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from twin.datasets import load, save_csv
from twin.replay import bang_bang_reference, synthesize


def _exp():
    from drives.plant.effects import CoulombFriction, ViscousFriction

    t, qg = bang_bang_reference(1.0, 3)
    return synthesize(t, qg, 95.0, [ViscousFriction(200.0), CoulombFriction(20.0)], 4)


def test_csv_round_trip(tmp_path: Path) -> None:
    exp = _exp()
    exp.known_v = np.where(exp.t > 0.5, 5.0, 0.0)
    save_csv(exp, tmp_path / "e.csv")
    back = load(tmp_path / "e.csv")
    np.testing.assert_array_equal(back.qm, exp.qm)
    np.testing.assert_array_equal(back.vir, exp.vir)
    assert back.kp == exp.kp and back.gtau == exp.gtau
    assert back.known_v is not None and back.known_v.max() == 5.0


def test_mat_layout(tmp_path: Path) -> None:
    exp = _exp()
    scipy.io.savemat(tmp_path / "e.mat", {"t": exp.t[:, None], "qg": exp.qg[:, None],
                                          "qm": exp.qm[:, None], "vir": exp.vir[:, None],
                                          "kp": exp.kp, "kv": exp.kv, "gtau": exp.gtau})
    back = load(tmp_path / "e.mat")
    np.testing.assert_array_equal(back.qm, exp.qm)
    assert back.known_v is None and back.kv == exp.kv


def test_mat_missing_variable_is_named(tmp_path: Path) -> None:
    exp = _exp()
    scipy.io.savemat(tmp_path / "e.mat", {"t": exp.t, "qg": exp.qg, "qm": exp.qm,
                                          "kp": exp.kp, "kv": exp.kv, "gtau": exp.gtau})
    with pytest.raises(KeyError, match="vir"):
        load(tmp_path / "e.mat")


def test_csv_missing_column_is_named(tmp_path: Path) -> None:
    (tmp_path / "e.csv").write_text("t,qg,qm,vir,kp,kv\n0,0,0,0,1,1\n")
    with pytest.raises(KeyError, match="gtau"):
        load(tmp_path / "e.csv")


def test_unknown_suffix_is_refused(tmp_path: Path) -> None:
    (tmp_path / "e.txt").write_text("")
    with pytest.raises(ValueError, match=r"\.txt"):
        load(tmp_path / "e.txt")
