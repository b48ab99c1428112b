"""Issue 14: a cogging whose period is a sizeable part of the travel (the long-period branch of
:func:`twin.diagnose.detect_cogging`), on recordings of the independent generators of
``tests/twin/generators``, seeds from the ``tests`` block (never looked at while tuning).

Over less than three periods the periodic-in-position scan does not see the ripple, and a
position spring took it (a false cause that then failed on the validation run); a true spring
over a short travel must not be taken for such a ripple in turn."""

from __future__ import annotations

from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u
from twin.diagnose import identify

SEED = SEED_BLOCKS["tests"]


def test_long_period_cogging_is_named_cogging_not_a_spring() -> None:
    """Period 20.9 mm on a PRBS estimation run of 25 mm of travel (1.2 periods; LSODA
    generator): named cogging at the true period, no spring, validation u within 2x of the
    oracle's."""
    case = draw("cogging", SEED)
    est, val = record(case)
    true_period = case.plant.effects["cogging"]["period_m"]
    travel = float(est.qm.max() - est.qm.min())
    assert true_period > travel / 3  # out of reach of the periodic-in-position scan
    ident = identify(est, val, umax_v=case.loop.umax_v)
    names = set(ident.final.names)
    assert "cogging" in names and "position_spring" not in names, ident.final.names
    period = ident.final.params()["cogging.period_m"]
    assert abs(period / true_period - 1) < 0.1, period
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] <= 2.0 * oracle_u(case, est, val)


def test_spring_over_a_short_travel_is_not_named_cogging() -> None:
    """A position spring on a PRBS estimation run of 44 mm of travel (the validation run
    travels 19 mm; Euler generator): named a spring, not a long-period ripple."""
    case = draw("position_spring", SEED + 2)
    est, val = record(case)
    ident = identify(est, val, umax_v=case.loop.umax_v)
    names = set(ident.final.names)
    assert "position_spring" in names and "cogging" not in names, ident.final.names
