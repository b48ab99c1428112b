"""The master's load-force model against the plant's effect library, side by side.

The feed-forward's model (``master/load_model.py``) is the controller's own, written apart
from the plant (``drives/plant/effects.py``), which the master does not import. Both speak one
vocabulary: the same names, the same parameters with the same defaults, and with equal
parameters the same force, to the last bit, so that an identified plant dropped into the
model (or the emulator's "perfect identification" default) is compensated exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drives.plant.effects import EFFECTS
from master.load_model import LOAD_FORCE_MODELS, load_force_model, parameter_names

NAMES = sorted(LOAD_FORCE_MODELS)


@pytest.mark.parametrize("name", NAMES)
def test_each_model_term_is_a_plant_effect_with_the_same_parameters_and_defaults(name: str) -> None:
    assert name in EFFECTS
    plant = EFFECTS[name]()
    model = LOAD_FORCE_MODELS[name]()
    assert parameter_names(name) == tuple(f.name for f in dataclasses.fields(EFFECTS[name]))
    assert model.params() == plant.params()
    assert not type(plant).structural  # a load force of the rigid state, which the model can invert


def _params(name: str, draw: st.DrawFn) -> dict[str, float]:
    out = {}
    for p in parameter_names(name):
        if p in ("vs_m_s", "period_m"):
            out[p] = draw(st.floats(1e-4, 0.1))
        elif p == "delta":
            out[p] = draw(st.floats(0.5, 3.0))
        else:
            out[p] = draw(st.floats(-100.0, 100.0))
    return out


@st.composite
def _case(draw: st.DrawFn) -> tuple[str, dict[str, float], np.ndarray, np.ndarray]:
    name = draw(st.sampled_from(NAMES))
    params = _params(name, draw)
    q = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=8)))
    dq = np.array(draw(st.lists(st.floats(-2.0, 2.0), min_size=len(q), max_size=len(q))))
    return name, params, q, dq


@settings(max_examples=300, deadline=None)
@given(_case())
def test_with_equal_parameters_the_model_makes_the_plants_force_exactly(
        case: tuple[str, dict[str, float], np.ndarray, np.ndarray]) -> None:
    name, params, q, dq = case
    model = load_force_model(name, params)
    plant = EFFECTS[name](**params)
    t = np.zeros_like(q)
    np.testing.assert_array_equal(model.force(q, dq, t), plant.force(q, dq, t))
    for k in range(q.size):  # and on scalars, as the cyclic feed-forward calls it
        assert float(model.force(q[k], dq[k], 0.0)) == float(plant.force(q[k], dq[k], 0.0))


def test_unknown_parameter_and_wrong_sign_are_named() -> None:
    with pytest.raises(KeyError, match=r"coulomb_friction has no parameter\(s\) \['fc'\]"):
        load_force_model("coulomb_friction", {"fc": 1.0})
    assert load_force_model("coulomb_friction", {"fc_n": -1.0}).problems() == [
        ("fc_n", "-1 must not be negative")]
    assert load_force_model("cogging", {"period_m": 0.0}).problems() == [
        ("period_m", "0 must be positive")]
