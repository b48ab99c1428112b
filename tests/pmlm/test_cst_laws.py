"""The book's laws as options of ``[axes.X.controller]``, run by the master over the bus (issue 17).

master/machines/pmlm_cst.toml is the book's linear-motor stage (pmlm.toml) in cyclic torque:
the master closes the loop at 1 kHz over the emulated CAN bus on simulated time. Checked here
(seed-machines.md 1.2 items 2, 4, 5; 1.4 "DOB: error < 7 um, load rejected; without DOB the
load step shows in the error"):

- the composite controller with the disturbance observer (2.114-2.115) rejects a load step
  better than the same controller without it, and its estimate moves by the load;
- the adaptive robust law (2.125-2.137) learns the stage's Coulomb friction and ripple while it
  moves, and its error falls as it does;
- bad keys of the new tables are refused naming the key.

The runs are deterministic (simulated time); each is about a second of host time.
"""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drives.plant.effects import ForceOffset
from emulator.bench import make_bench
from emulator.machine_file import parse_machine, plant_effects
from master.config import ConfigError, parse_config
from master.controllers.composite import CompositeController
from master.controllers.config import design
from master.controllers.sliding import SlidingController

PMLM_CST = Path(str(resources.files("master.machines").joinpath("pmlm_cst.toml")))
START_M = 0.1
LOAD_N = 4.0  # the reproduction's load step (emulator/reproduce/pmlm.py, LOAD_STEP_N)
COULOMB_A = 32.85 / 20.0  # the plant's Coulomb level over the force constant
RIPPLE_AT_REST_A = 4.0 / 20.0
RIPPLE_HALF_SPEED_M_S = 0.05
RIPPLE_PHASE_RAD = 0.5


def _file() -> dict[str, Any]:
    with PMLM_CST.open("rb") as fh:
        return tomllib.load(fh)


def _variant(law: str | None = None, *, observer: bool = True, **sliding: Any) -> dict[str, Any]:
    data = copy.deepcopy(_file())
    c = data["axes"]["X"]["controller"]
    if law is not None:
        c["law"] = law
    if not observer:
        del c["observer"]
    if law == "sliding":
        del c["coulomb_feedforward_a"]
    c["sliding"].update(sliding)
    return data


def _minimum_jerk(t: np.ndarray, distance: float, duration: float) -> tuple[np.ndarray, ...]:
    s = np.clip(t / duration, 0.0, 1.0)
    inside = t <= duration
    x = distance * (10 * s**3 - 15 * s**4 + 6 * s**5)
    v = np.where(inside, distance / duration * (30 * s**2 - 60 * s**3 + 30 * s**4), 0.0)
    a = np.where(inside, distance / duration**2 * (60 * s - 180 * s**2 + 120 * s**3), 0.0)
    return x, v, a


def _cosine(t: np.ndarray, distance: float, period: float) -> tuple[np.ndarray, ...]:
    w = 2.0 * math.pi / period
    h = 0.5 * distance
    return h * (1.0 - np.cos(w * t)), h * w * np.sin(w * t), h * w * w * np.cos(w * t)


def _run(data: dict[str, Any], trajectory: tuple[np.ndarray, ...], record_s: float, *,
         load_n: float = 0.0, load_at_s: float = math.inf, sample_at_s: float | None = None
         ) -> tuple[np.ndarray, Any, float]:
    """Boot, enable, play ``trajectory`` from the axis's rest position over the bus; the error
    (um) per cycle, the law at the end and its estimate at ``sample_at_s``. With ``load_n`` a
    constant load force (N) is switched on in the plant ``load_at_s`` into the move."""
    config = parse_machine(data)
    bench = make_bench(config, start_positions_m={"X": START_M})
    m = bench.master
    loop = m.axes["X"].loop
    assert loop is not None
    sim = bench.drives["X"].sim
    axis = config.axis("X")
    sampled = [math.nan]

    async def session() -> None:
        await m.boot()
        await m.enable()
        await bench.clock.sleep(0.1)
        x, v, a = trajectory
        loop.record.clear()
        loop.recording = True
        loop.track(loop.target + x, v, a)
        events: list[tuple[float, str]] = [(load_at_s, "load")]
        if sample_at_s is not None:
            events.append((sample_at_s, "sample"))
        events = sorted(e for e in events if e[0] < record_s)
        now = 0.0
        for at, what in events:
            await bench.clock.sleep(at - now)
            now = at
            if what == "load":
                sim.set_effects([*plant_effects(axis), ForceOffset(offset_n=load_n)])
            else:
                sampled[0] = loop.law.estimate  # type: ignore[union-attr]
        await bench.clock.sleep(record_s - now)
        loop.recording = False

    bench.run(session())
    error_um = np.array([(s.reference - s.motor) * 1e6 for s in loop.record])
    return error_um, loop.law, sampled[0]


# ----------------------------------------------------------------------------------------------
# The composite controller and the disturbance observer under a load step
# ----------------------------------------------------------------------------------------------
MOVE_M = 0.05
MOVE_S = 1.0
LOAD_AT_S = 0.5  # mid-move, at full speed
RECORD_S = 1.5


def _load_run(observer: bool, load_n: float = LOAD_N) -> tuple[np.ndarray, Any, float]:
    t = np.arange(round(RECORD_S / 1e-3)) * 1e-3
    return _run(_variant(observer=observer), _minimum_jerk(t, MOVE_M, MOVE_S), RECORD_S,
                load_n=load_n, load_at_s=LOAD_AT_S, sample_at_s=0.9 if observer else None)


@pytest.fixture(scope="module")
def load_runs() -> dict[str, tuple[np.ndarray, Any, float]]:
    return {"dob": _load_run(True), "no_dob": _load_run(False), "dob_no_load": _load_run(True, 0.0),
            "no_dob_no_load": _load_run(False, 0.0)}


def _window(e: np.ndarray, a_s: float, b_s: float) -> np.ndarray:
    return e[round(a_s / 1e-3):round(b_s / 1e-3)]


def test_composite_with_observer_is_the_configured_law(load_runs: dict) -> None:
    _, law, _ = load_runs["dob"]
    assert isinstance(law, CompositeController) and law.observer is not None
    assert law.coulomb == 1.64 and law.feedforward is not None
    assert law.feedback.gains.ki == 0.0  # type: ignore[attr-defined]  # observer in its place
    assert law.observer.q.frequency_hz == 150.0
    assert law.observer_delay_cycles == 1  # the bus's transport delay
    _, plain, _ = load_runs["no_dob"]
    assert isinstance(plain, CompositeController) and plain.observer is None
    assert plain.feedback.gains.ki > 0.0  # type: ignore[attr-defined]


def test_observer_reduces_the_error_under_a_load_step(load_runs: dict) -> None:
    """The 4 N step mid-move: the observer's peak error after it is below 3/4 of the plain
    composite controller's (measured 14.7 against 24.2 um) and its integrated error below half
    (0.20 against 0.52 um s); without the observer the step shows (24 um against 2.7 um with
    no step)."""
    win = {k: _window(v[0], LOAD_AT_S, LOAD_AT_S + 0.2) for k, v in load_runs.items()}
    peak = {k: float(np.max(np.abs(w))) for k, w in win.items()}
    iae = {k: float(np.sum(np.abs(w))) * 1e-3 for k, w in win.items()}
    assert peak["dob"] < 0.75 * peak["no_dob"]
    assert iae["dob"] < 0.5 * iae["no_dob"]
    assert peak["no_dob"] > 4.0 * peak["no_dob_no_load"]
    assert max(peak["dob"], peak["no_dob"]) < 50.0  # both track: a 50 mm move at 94 mm/s


def test_observer_estimate_moves_by_the_load(load_runs: dict) -> None:
    """0.4 s after the step the observer's estimate, against the same instant without the step,
    is the load as a current at the plant's input: a 4 N load resisting the drive is -4 N /
    20 N/A = -0.2 A added to the command (d_hat = Q (Pn^-1 y - u), 2.114), which the law
    subtracts (measured -0.214 A)."""
    with_load = load_runs["dob"][2]
    without = load_runs["dob_no_load"][2]
    assert with_load - without == pytest.approx(-LOAD_N / 20.0, rel=0.1)


# ----------------------------------------------------------------------------------------------
# The adaptive robust (sliding) law
# ----------------------------------------------------------------------------------------------
COSINE_M = 0.02
COSINE_S = 1.0
TRIALS = 3


def _sliding_run(**sliding: Any) -> tuple[np.ndarray, Any, float]:
    t = np.arange(round(TRIALS * COSINE_S / 1e-3)) * 1e-3
    return _run(_variant("sliding", observer=False, **sliding), _cosine(t, COSINE_M, COSINE_S),
                TRIALS * COSINE_S)


@pytest.fixture(scope="module")
def sliding_runs() -> dict[str, tuple[np.ndarray, Any, float]]:
    return {"adaptive": _sliding_run(), "fixed": _sliding_run(rates={})}


def _per_trial_max(e: np.ndarray) -> list[float]:
    n = round(COSINE_S / 1e-3)
    return [float(np.max(np.abs(e[i * n:(i + 1) * n]))) for i in range(TRIALS)]


def test_sliding_law_learns_the_friction_over_the_bus(sliding_runs: dict) -> None:
    """A 20 mm out-and-back cosine, three times, the estimates from zero: the Coulomb estimate
    reaches the plant's 32.85 N / 20 N/A = 1.64 A (measured 1.636) and the maximum error falls
    from the first pass to the third (measured 124 -> 10.7 um); without adaptation it stays
    (229 um each pass)."""
    e, law, _ = sliding_runs["adaptive"]
    assert isinstance(law, SlidingController)
    assert law.estimates["fc"] == pytest.approx(COULOMB_A, rel=0.05)
    adaptive = _per_trial_max(e)
    fixed = _per_trial_max(sliding_runs["fixed"][0])
    assert adaptive[-1] < 0.2 * adaptive[0]
    assert adaptive[-1] < 0.2 * fixed[-1]
    assert fixed[-1] == pytest.approx(fixed[0], rel=0.1)


def test_sliding_ripple_estimate_is_the_plants_ripple(sliding_runs: dict) -> None:
    """ar1 cos(w x) + ar2 sin(w x) = A sin(w x + phi): the estimate's phase is the plant's
    0.5 rad and its amplitude lies between the ripple at the cosine's top speed (62.8 mm/s:
    0.2 A / (1 + 1.26) = 0.089 A) and at rest (0.2 A): the ripple falls with speed."""
    _, law, _ = sliding_runs["adaptive"]
    ar1, ar2 = law.estimates["ar1"], law.estimates["ar2"]
    top_speed = math.pi * COSINE_M / COSINE_S
    low = RIPPLE_AT_REST_A / (1.0 + top_speed / RIPPLE_HALF_SPEED_M_S)
    assert low < math.hypot(ar1, ar2) < RIPPLE_AT_REST_A
    assert math.atan2(ar1, ar2) == pytest.approx(RIPPLE_PHASE_RAD, abs=0.2)


# ----------------------------------------------------------------------------------------------
# The tables' keys
# ----------------------------------------------------------------------------------------------
C = "axes.X.controller"


def _set(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(data)
    *parents, last = dotted.split(".")
    node = out
    for k in parents:
        node = node[k]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return out


_DELETE = object()
BAD = [
    ("axes.X.controller.law", "slidnig", r"^axes\.X\.controller\.law: 'slidnig' is not one of .* "
     r"\(did you mean 'sliding'\?\)"),
    ("axes.X.controller.observer.frequency_hz", _DELETE,
     r"^axes\.X\.controller\.observer\.frequency_hz: missing"),
    ("axes.X.controller.observer.frequency_hz", -150.0,
     r"^axes\.X\.controller\.observer\.frequency_hz: -150 must be positive"),
    ("axes.X.controller.observer.frequncy_hz", 150.0,
     r"^axes\.X\.controller\.observer\.frequncy_hz: unknown key \(did you mean frequency_hz\?\)"),
    ("axes.X.controller.observer.integral", "no",
     r"^axes\.X\.controller\.observer\.integral: expected true or false"),
    ("axes.X.controller.observer.model", {"gain_per_s_a": 3.3},
     r"^axes\.X\.controller\.observer\.model\.time_constant_s: missing"),
    ("axes.X.controller.sliding.rates", {"fk": 1.0},
     r"^axes\.X\.controller\.sliding\.rates\.fk: unknown key"),
    ("axes.X.controller.sliding.rates", {"ar": 1.0},
     r"^axes\.X\.controller\.sliding\.rates\.ar: unknown key \(did you mean ar[12]\?\)"),
    ("axes.X.controller.sliding.rates", {"fc": -1.0},
     r"^axes\.X\.controller\.sliding\.rates\.fc: -1 is below the minimum 0"),
    ("axes.X.controller.sliding.initial", {"ar3": 0.1},
     r"^axes\.X\.controller\.sliding\.initial\.ar3: unknown key"),
    ("axes.X.controller.sliding.boundary_layer_unit_s", 0.0,
     r"^axes\.X\.controller\.sliding\.boundary_layer_unit_s: 0 must be positive"),
    ("axes.X.controller.sliding.ripple_period_unit", _DELETE,
     r"^axes\.X\.controller\.sliding\.ripple_period_unit: missing"),
    ("axes.X.controller.sliding.lambda1", 1.0,
     r"^axes\.X\.controller\.sliding\.lambda1: unknown key \(did you mean"),
    ("axes.X.controller.coulomb_feedforward_a", -1.0,
     r"^axes\.X\.controller\.coulomb_feedforward_a: -1 is below the minimum 0"),
]


@pytest.mark.parametrize(("key", "value", "message"), BAD, ids=[b[0].split(".", 3)[-1] for b in BAD])
def test_bad_keys_are_refused_naming_the_key(key: str, value: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(_set(_file(), key, value))


def test_observer_with_the_sliding_law_is_refused() -> None:
    data = _set(_file(), f"{C}.law", "sliding")
    with pytest.raises(ConfigError, match=r"^axes\.X\.controller\.observer: the disturbance "
                       "observer goes with law"):
        parse_config(data)


def test_sliding_law_needs_its_table() -> None:
    data = _set(_set(_set(_file(), f"{C}.law", "sliding"), f"{C}.observer", _DELETE),
                f"{C}.sliding", _DELETE)
    data = _set(data, f"{C}.coulomb_feedforward_a", _DELETE)
    with pytest.raises(ConfigError, match=r"^axes\.X\.controller\.sliding: missing"):
        parse_config(data)


def test_friction_feedforward_belongs_to_the_composite_law() -> None:
    data = _set(_file(), f"{C}.law", "pid")
    with pytest.raises(ConfigError, match=r"^axes\.X\.controller\.coulomb_feedforward_a: the "
                       "friction feed-forward is the composite law's"):
        parse_config(data)


def test_sliding_gains_placed_from_the_poles_are_those_poles() -> None:
    """``s`` decays at -Kv/b and the surface's error at the roots of p^2 + lambda2 p + lambda1:
    the file's 30 Hz poles come back (master/controllers/sliding.py, sliding_poles)."""
    c = parse_config(_variant("sliding", observer=False)).axis("X").controller
    assert c is not None
    g = design(c, 1e-3).sliding
    assert g is not None
    b = c.model.inertia / c.model.current_gain
    pair = np.sort_complex(np.roots([1.0, g.lambda2, g.lambda1]))
    expected = np.sort_complex(np.array([p for p in c.poles_1_s if p.imag != 0.0]))
    assert np.allclose(pair, expected)
    assert -g.kv / b == pytest.approx(next(p.real for p in c.poles_1_s if p.imag == 0.0))
    assert g.rates == {"fc": 300.0, "ar1": 100.0, "ar2": 100.0}


def test_poles_the_bus_cannot_reach_are_refused_naming_the_key() -> None:
    """40 Hz (the reproduction's poles, without a bus) over the bus's cycle of delay: no
    derivative filter keeps the sampled loop within its design radius (pmlm_cst.toml's header)."""
    w = 2.0 * math.pi * 40.0
    poles = [[-w, 0.0], [-0.7071 * w, 0.7071 * w], [-0.7071 * w, -0.7071 * w]]
    with pytest.raises(ConfigError, match=r"^axes\.X\.controller\.poles_1_s: no derivative filter"):
        parse_config(_set(_file(), f"{C}.poles_1_s", poles))
