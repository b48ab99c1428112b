"""A Stribeck excess hidden under the smear of the reversals, and sticking that is not one.

Issue 14 asks that each hidden effect be named with the validation ``u`` within 2x of the
oracle's. On a light, fast axis (a tuning-seed machine: 20 kg, 0.5 m/s) the inverse dynamics
see the friction at low speed as a *deficit* of about the size of the true excess: the filtered
velocity passes zero at the reversals more slowly than the axis does, and the friction's sign
change, smeared, outweighs the excess of static friction under it. The detector's deficit band
starts at 5 % of the top speed, so nothing was tried, and the Stribeck term was never named
(validation u 2.7x the oracle's). :func:`twin.diagnose.detect_stribeck` now proposes, for the
strongest deficit between 4x the resting speed and that band, an excess of the same size, judged
by the replay alone (``Candidate.idim_blind``: IDIM-LS would flip its sign back).

The guard: down at the speed the velocity estimate rests at, the deficit is sticking (the
friction law at rest), which no Stribeck term is; a fit that takes its Stribeck speed there is
implausible (:func:`twin.diagnose.implausible`). The null machines here took a -26 and a -44 N
"Stribeck" term at 30-40 um/s before that guard.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from drives.plant.effects import StribeckFriction
from tests.twin.generators.cases import SEED_BLOCKS, Case, draw, record
from tests.twin.generators.truth import oracle_u
from twin import diagnose as D
from twin.fit import Model

LIGHT_FAST = SEED_BLOCKS["tuning"] + 64  # the machine the miss was found on


def with_stribeck(case: Case, dfs_per_fc: float, vs_m_s: float, delta: float) -> Case:
    eff = dict(case.plant.effects)
    fc = eff["coulomb_friction"]["fc_n"]
    eff["stribeck_friction"] = {"dfs_n": dfs_per_fc * fc, "vs_m_s": vs_m_s, "delta": delta}
    return replace(case, plant=replace(case.plant, effects=eff))


@pytest.mark.parametrize(("dfs_per_fc", "vs_m_s", "delta"), [(0.6, 0.006, 1.3), (0.5, 0.008, 1.6)])
def test_an_excess_under_the_smear_is_named_with_its_size(dfs_per_fc: float, vs_m_s: float,
                                                          delta: float) -> None:
    # other sizes, speeds and shapes than the tuning seed's own (0.75 Fc at 4.7 mm/s, 1.59)
    case = with_stribeck(draw("stribeck_friction", LIGHT_FAST), dfs_per_fc, vs_m_s, delta)
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    st = ident.final.effects.get("stribeck_friction")
    assert isinstance(st, StribeckFriction)
    true_dfs = case.plant.effects["stribeck_friction"]["dfs_n"]
    assert st.dfs_n > 0.0  # an excess, not the deficit the inverse dynamics show
    assert abs(st.dfs_n - true_dfs) < 0.25 * true_dfs
    assert abs(st.vs_m_s - vs_m_s) < 0.25 * vs_m_s
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 1.2 * oracle_u(case, est, val)


@pytest.mark.parametrize("seed", [SEED_BLOCKS["tuning"] + 65, SEED_BLOCKS["tuning"] + 79,
                                  SEED_BLOCKS["tests"] + 0, SEED_BLOCKS["tests"] + 1])
def test_sticking_is_no_stribeck_term(seed: int) -> None:
    case = draw("null", seed)
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "stribeck_friction" not in ident.final.effects


def test_a_stribeck_speed_below_the_resting_speed_is_implausible() -> None:
    m = Model(20.0, {"stribeck_friction": StribeckFriction(-26.0, 3e-5, 1.0)})
    assert "below the speed the record rests at" in D.implausible("stribeck_friction", m, 1e-4)
    assert D.implausible("stribeck_friction", m, 1e-5) == ""
