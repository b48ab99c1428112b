"""A replay fit whose perturbed replay diverges goes on (twin.fit.sim_fit).

An impact model stepped past what its fixed step can integrate replays to NaN. In the
finite-difference Jacobian that NaN reached ``scipy.optimize.least_squares``, which raised
(ValueError: array must not contain infs or NaNs) and took the whole identification with it
(tests seed backlash#3000088: a backlash restart at a load share of 0.3). The difference is now
taken on the other side, or, if that diverges too, the parameter holds for that step.
"""

from __future__ import annotations

import numpy as np
import pytest

from drives.plant.effects import P_FV, CoulombFriction, ViscousFriction
from twin import fit as F
from twin.replay import bang_bang_reference, synthesize


@pytest.mark.parametrize("both_sides", [False, True])
def test_a_diverged_perturbed_replay_does_not_end_the_fit(both_sides: bool,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    t, qg = bang_bang_reference(2.0, 3)
    exp = synthesize(t, qg, 95.0, [ViscousFriction(200.0), CoulombFriction(20.0)], 5,
                     voltage_noise_v=0.0)
    start = F.Model(95.0, {"viscous_friction": ViscousFriction(170.0),
                           "coulomb_friction": CoulombFriction(15.0)}, 10.0)
    real = F.simulate_batch_u
    state: dict[str, float] = {"base_fv": np.nan, "poisoned": 0}

    def diverging(exp_, ps, nsub=F.DEFAULT_NSUB, use_known=True):
        """The replays of a Jacobian whose viscous coefficient is perturbed diverge (and, with
        both_sides, the other side's replay the fit then asks for alone)."""
        u = np.array(real(exp_, ps, nsub, use_known), copy=True)
        if len(ps) > 1:  # a Jacobian's batch: its first row is the point itself
            state["base_fv"] = float(ps[0, P_FV])
            rows = range(1, len(ps))
        else:
            rows = range(1 if both_sides else 0)
        for k in rows:
            if ps[k, P_FV] != state["base_fv"]:
                u[k] = np.nan
                state["poisoned"] += 1
        return u

    monkeypatch.setattr(F, "simulate_batch_u", diverging)
    out = F.sim_fit(start, exp, None, max_nfev=8)
    assert state["poisoned"] > 0  # the premise: a perturbed replay did diverge
    fv = out.effects["viscous_friction"].fv_n_s_m  # type: ignore[attr-defined]
    assert np.isfinite(fv) and np.isfinite(out.mass_kg)
    assert F.errors(out, exp)["u"] < 0.5 * F.errors(start, exp)["u"]
    if both_sides:
        assert fv == 170.0  # no slope, so the viscous coefficient held
    else:
        assert abs(fv - 200.0) < abs(170.0 - 200.0)  # its slope from the other side
