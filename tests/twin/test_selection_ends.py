"""The forward selection ends: an effect whose detector proposes nothing is settled like a
rejected one, so neither selection loop asks it again on the same model.

Before, only a proposed-and-rejected effect was settled; one whose detector returned no
candidate stayed open, and once its prerequisite (``PREREQUISITES``: Stribeck waits for
Coulomb) was rejected, the loop's test "has a rejection unlocked something?" stayed true for
ever. The inverse-dynamics selection (a record the replay cannot follow) then ran without end
on a generated pair case (backlash and a 1.8-sample delay, limit-cycling); the replay
selection, bounded by its step count, refitted the model once more for every idle round.

Here the Stribeck detector is replaced by one that counts its calls and never proposes: it
may be asked once per model the selection reaches (once per accepted step, plus the start).
With Coulomb forced to a rejection, the old loops asked it without end (inverse dynamics) and
16 times on a model with 2 steps (replay selection).
"""

from __future__ import annotations

import pytest

from drives.plant.effects import CoulombFriction, ForceOffset, ViscousFriction
from twin import diagnose as D
from twin.replay import bang_bang_reference, synthesize


@pytest.fixture
def counting_stribeck(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []

    def never(model, r, exp):  # type: ignore[no-untyped-def]
        calls.append(1)
        if len(calls) > 50:  # what the old loop did: fail instead of hanging
            raise AssertionError("the Stribeck detector asked again and again")
        return None

    monkeypatch.setitem(D.DETECTORS, "stribeck_friction", never)
    return calls


def _record(seed: int, offset_n: float):  # type: ignore[no-untyped-def]
    t, qg = bang_bang_reference(2.0, seed)
    return synthesize(t, qg, 95.0, [ViscousFriction(200.0), CoulombFriction(20.0),
                                    ForceOffset(offset_n)], seed + 100)


def test_inverse_selection_asks_a_silent_detector_once_per_model(counting_stribeck: list[int]) -> None:
    est = _record(11, -3.0)
    ident = D._identify_inverse(est, None, 10.0, True, 8, lambda s: None)
    assert "coulomb_friction" in ident.final.effects  # its prerequisite settled: Stribeck asked
    assert 1 <= len(counting_stribeck) <= len(ident.steps) + 1


def _forced_coulomb(monkeypatch: pytest.MonkeyPatch) -> None:
    """Coulomb proposed with its level held at zero: its trial explains nothing, it is rejected,
    and Stribeck (which waits for it) is unlocked."""
    monkeypatch.setitem(D.DETECTORS, "coulomb_friction",
                        lambda m, r, e: D.Candidate(CoulombFriction(0.0), "forced", 1.0,
                                                    fixed={"coulomb_friction.fc_n"}))


def test_inverse_selection_ends_when_the_prerequisite_is_rejected(
        counting_stribeck: list[int], monkeypatch: pytest.MonkeyPatch) -> None:
    # the loop that did not end before
    est = _record(12, -3.0)
    _forced_coulomb(monkeypatch)
    ident = D._identify_inverse(est, None, 10.0, True, 8, lambda s: None)
    assert "coulomb_friction" not in ident.final.effects
    assert any(name == "coulomb_friction" for name, *_ in ident.rejected)
    assert 1 <= len(counting_stribeck) <= len(ident.steps) + 1


def test_replay_selection_asks_a_silent_detector_once_per_model(counting_stribeck: list[int]) -> None:
    est, val = _record(11, -3.0), _record(12, -3.0)
    ident = D.identify(est, val)
    assert "coulomb_friction" in ident.final.effects
    assert 1 <= len(counting_stribeck) <= len(ident.steps) + 1


def test_replay_selection_with_the_prerequisite_rejected_asks_once_per_model(
        counting_stribeck: list[int], monkeypatch: pytest.MonkeyPatch) -> None:
    # before: one more round (a refit of the model) per silent answer, up to the step bound
    est, val = _record(11, -3.0), _record(12, -3.0)
    _forced_coulomb(monkeypatch)
    ident = D.identify(est, val)
    assert "coulomb_friction" not in ident.final.effects
    assert 1 <= len(counting_stribeck) <= len(ident.steps) + 1
