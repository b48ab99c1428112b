"""The Stribeck curve's exponent (``StribeckFriction.delta``) is chosen on the estimation run
(``twin.diagnose._stribeck_shape``, in the final polish).

The detector proposes the Gaussian shape, delta = 2, and the replay fit holds it. With a wrong
exponent the Stribeck speed and the Coulomb level make up for it on the estimation run and not
on another: on generated plants (delta drawn in 1-2 by the independent generators) the final
validation u came out at 4.8 and 11.5x the oracle's with the Stribeck term named (tests block;
2.2x on the tuning seed pair#1000003). Here the true structure of a generated plant is fitted
with delta held at 2, and the polish must move it to the exponent the plant has, with both runs'
errors falling, and leave it where the plant's own exponent is 2.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from drives.plant.effects import StribeckFriction
from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import true_model
from twin import diagnose as D
from twin.fit import errors, sim_fit


def _fitted_at_two(seed: int):  # type: ignore[no-untyped-def]
    case = draw("stribeck_friction", SEED_BLOCKS["tests"] + seed)
    est, val = record(case)
    model = true_model(case)
    eff = model.effects["stribeck_friction"]
    assert isinstance(eff, StribeckFriction)
    model.effects["stribeck_friction"] = replace(eff, delta=2.0)
    return case, est, val, sim_fit(model, est, None, max_nfev=D.REFIT_NFEV)


@pytest.mark.parametrize("seed", [9, 10])  # the plant's delta: 1.01, 1.15
def test_a_linear_stribeck_decay_is_found(seed: int) -> None:
    case, est, val, at_two = _fitted_at_two(seed)
    assert case.plant.effects["stribeck_friction"]["delta"] < 1.2
    chosen = D._stribeck_shape(at_two, est, True)
    eff = chosen.effects["stribeck_friction"]
    assert isinstance(eff, StribeckFriction)
    assert eff.delta == 1.0
    assert errors(chosen, est)["u"] < errors(at_two, est)["u"]
    assert errors(chosen, val)["u"] < errors(at_two, val)["u"]


def test_a_gaussian_decay_keeps_its_exponent() -> None:
    case, est, _val, at_two = _fitted_at_two(12)  # the plant's delta: 1.99
    assert case.plant.effects["stribeck_friction"]["delta"] > 1.9
    chosen = D._stribeck_shape(at_two, est, True)
    eff = chosen.effects["stribeck_friction"]
    assert isinstance(eff, StribeckFriction)
    assert eff.delta == 2.0
