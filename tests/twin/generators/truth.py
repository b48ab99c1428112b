"""The twin's view of a generated case: its true model, replayed or fitted by the twin (oracle).

This is the only module of the package that imports the twin: the oracle is what the twin's
own replay achieves with the true structure and parameters, so that a fitted model is judged
against the best the vocabulary can do on the same data, not against zero.
"""

from __future__ import annotations

from dataclasses import replace

from drives.plant.effects import effect_from_dict
from tests.twin.generators.cases import Case, record
from twin import diagnose as D
from twin.datasets import Experiment
from twin.fit import Model, errors, sim_fit


def true_model(case: Case) -> Model:
    effects = {name: effect_from_dict(name, params) for name, params in case.plant.effects.items()}
    return Model(case.plant.mass_kg, effects, case.loop.umax_v)


def oracle_u(case: Case, est: Experiment, val: Experiment, polish_nfev: int = 8) -> float:
    """Validation u error (%) of the true model: the better of its replay with the true values
    and of the twin's replay fit of the true structure on the estimation run, started there."""
    true = true_model(case)
    best = errors(true, val)["u"]
    if polish_nfev > 0:
        fitted = sim_fit(true, est, None, max_nfev=polish_nfev)
        best = min(best, errors(fitted, val)["u"])
    return best


def rigid_start(case: Case) -> tuple[Model, Experiment, Experiment]:
    """The rigid model with its dry friction and offset from IDIM-LS (the twin's
    ``with_companions`` of its baseline), on the estimation run as the selection sees it (the
    known disturbance calibrated, the dwells weighed), and the two runs."""
    est, val = record(case)
    est, _ = D.calibrate_known(est, case.loop.umax_v)
    w = D.dwell_weights(est)
    if w is not None:
        est = replace(est, weight=w)
    comp = D.with_companions(D.baseline_model(est, case.loop.umax_v, True), est)
    assert comp is not None
    return comp[0], est, val


def fitted_rigid_residuals(case: Case) -> tuple[Model, D.Residuals, Experiment]:
    """:func:`rigid_start`'s model fitted on the estimation run (a short replay fit), its residuals
    there, and the run: what the twin's detectors are handed at the first selection step."""
    rigid, est, _val = rigid_start(case)
    model = sim_fit(rigid, est, None, max_nfev=20)
    return model, D.residuals(model, est, True), est


def identified_against_oracle(case: Case) -> tuple[D.Identification, float]:
    """The twin's identification of the case's two runs, and the true model's validation u (%)
    it is judged against (:func:`oracle_u`)."""
    est, val = record(case)
    return D.identify(est, val, umax_v=case.loop.umax_v), oracle_u(case, est, val)
