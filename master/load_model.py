"""The master's model of the load forces its feed-forward compensates (a controller's model).

The feed-forward (:mod:`master.feedforward`) inverts a rigid-body model of each axis: the mass,
and the load forces of the rigid state listed here. They are the controller's *belief* about
the machine, identified on it (by the twin, or by hand), not the machine itself: the emulated
plant (``drives/plant/effects.py``) is the drive side's, and the master never imports it. The
two vocabularies share their names and parameter names (``coulomb_friction = { fc_n = 12.0 }``
means the same in ``[axes.X.plant.effects]`` and ``[axes.X.feedforward.effects]``), so what the
twin identifies in the plant's words drops straight into the master's model, and with equal
parameters the model's forces equal the plant's (``tests/master/test_load_model.py`` holds
them side by side).

Sign convention (the plant's too): a model's ``force(q, dq, t)`` is a *load* the drive has to
overcome, so the feed-forward *adds* it to the command.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

Array = np.ndarray


def _as_float(v: Any) -> Any:
    """A float as it is, anything else as a float array. The feed-forward asks for one instant
    every cycle of every axis: a float there costs no array (the values are numpy's, bit for
    bit: the arithmetic is IEEE either way, and the transcendental functions stay numpy's)."""
    return v if type(v) is float else np.asarray(v, dtype=float)


def _sign(v: Any) -> Any:
    if type(v) is float:  # np.sign's rule: +-1, 0.0 for either zero, NaN kept
        return 1.0 if v > 0.0 else -1.0 if v < 0.0 else 0.0 if v == 0.0 else v
    return np.sign(np.asarray(v, dtype=float))


@dataclass(frozen=True)
class LoadForceModel:
    """One load-force term of the master's model; field names carry the unit."""

    name: ClassVar[str] = ""
    #: Parameters that must not be negative, and those that must be positive.
    nonnegative: ClassVar[tuple[str, ...]] = ()
    positive: ClassVar[tuple[str, ...]] = ()

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        """Load force in N at position ``q`` (m), velocity ``dq`` (m/s), time ``t`` (s)."""
        raise NotImplementedError

    def params(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    def problems(self) -> list[tuple[str, str]]:
        """(parameter, what is wrong) for each value with a sign it cannot have."""
        out = []
        for p in self.nonnegative:
            if getattr(self, p) < 0.0:
                out.append((p, f"{getattr(self, p):g} must not be negative"))
        for p in self.positive:
            if not getattr(self, p) > 0.0:
                out.append((p, f"{getattr(self, p):g} must be positive"))
        return out


@dataclass(frozen=True)
class CoulombFriction(LoadForceModel):
    """``Fc sign(v)``."""

    fc_n: float = 0.0
    name: ClassVar[str] = "coulomb_friction"
    nonnegative: ClassVar[tuple[str, ...]] = ("fc_n",)

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        return self.fc_n * _sign(dq)


@dataclass(frozen=True)
class ViscousFriction(LoadForceModel):
    """``Fv v``: linear in the velocity, so the feed-forward's velocity term (the book's K1)."""

    fv_n_s_m: float = 0.0
    name: ClassVar[str] = "viscous_friction"
    nonnegative: ClassVar[tuple[str, ...]] = ("fv_n_s_m",)

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        return self.fv_n_s_m * _as_float(dq)


@dataclass(frozen=True)
class StribeckFriction(LoadForceModel):
    """The excess of static over Coulomb friction, decaying with speed:
    ``dFs exp(-(|v| / vs)^delta) sign(v)``."""

    dfs_n: float = 0.0
    vs_m_s: float = 0.01
    delta: float = 2.0
    name: ClassVar[str] = "stribeck_friction"
    nonnegative: ClassVar[tuple[str, ...]] = ("dfs_n",)
    positive: ClassVar[tuple[str, ...]] = ("vs_m_s", "delta")

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        dq = np.asarray(dq, dtype=float)
        return self.dfs_n * (np.exp(-((np.abs(dq) / self.vs_m_s) ** self.delta)) * _sign(dq))


@dataclass(frozen=True)
class AsymmetricFriction(LoadForceModel):
    """Direction-dependent friction: ``dFc |sign(v)| + dFv |v|`` on top of the symmetric terms."""

    dfc_n: float = 0.0
    dfv_n_s_m: float = 0.0
    name: ClassVar[str] = "asymmetric_friction"

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        dq = np.asarray(dq, dtype=float)
        return self.dfc_n * np.abs(_sign(dq)) + self.dfv_n_s_m * np.abs(dq)


@dataclass(frozen=True)
class Cogging(LoadForceModel):
    """One harmonic of the force ripple: ``A(v) sin(2 pi q / p + phi)``, ``A(v) = A /
    (1 + |v| / v_half)`` when ``half_amplitude_speed_m_s`` is set (a linear motor's ripple
    falls with speed), else ``A``."""

    amplitude_n: float = 0.0
    period_m: float = 0.01
    phase_rad: float = 0.0
    half_amplitude_speed_m_s: float = 0.0
    name: ClassVar[str] = "cogging"
    nonnegative: ClassVar[tuple[str, ...]] = ("half_amplitude_speed_m_s",)
    positive: ClassVar[tuple[str, ...]] = ("period_m",)

    def params(self) -> dict[str, float]:
        # as the plant's effect reports it: without a fall, the fixed ripple's three parameters
        out = super().params()
        if out["half_amplitude_speed_m_s"] == 0.0:
            del out["half_amplitude_speed_m_s"]
        return out

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        dq = _as_float(dq)
        scale = (1.0 / (1.0 + np.abs(dq) / self.half_amplitude_speed_m_s)
                 if self.half_amplitude_speed_m_s > 0.0 else 1.0 if type(dq) is float
                 else np.ones_like(dq))
        return self.amplitude_n * scale * np.sin(2 * np.pi * _as_float(q) / self.period_m
                                                 + self.phase_rad)


@dataclass(frozen=True)
class PositionSpring(LoadForceModel):
    """``k (q - q0)``: a cable chain, a counter-spring."""

    k_n_m: float = 0.0
    q0_m: float = 0.0
    name: ClassVar[str] = "position_spring"

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        return self.k_n_m * (np.asarray(q, float) - self.q0_m)


@dataclass(frozen=True)
class ForceOffset(LoadForceModel):
    """A constant load force (gravity on an inclined axis, a pneumatic counterbalance)."""

    offset_n: float = 0.0
    name: ClassVar[str] = "force_offset"

    def force(self, q: Any, dq: Any, t: Any) -> Any:
        return np.full_like(np.asarray(q, float), self.offset_n)


#: The model's vocabulary, by name (the keys of ``[axes.X.feedforward.effects]``).
LOAD_FORCE_MODELS: dict[str, type[LoadForceModel]] = {
    cls.name: cls
    for cls in (CoulombFriction, ViscousFriction, StribeckFriction, AsymmetricFriction, Cogging,
                PositionSpring, ForceOffset)
}


def parameter_names(name: str) -> tuple[str, ...]:
    """The parameters of the model term ``name`` (a key of :data:`LOAD_FORCE_MODELS`)."""
    return tuple(f.name for f in fields(LOAD_FORCE_MODELS[name]))


def load_force_model(name: str, params: dict[str, float]) -> LoadForceModel:
    """The model term ``name`` with ``params`` (the others at their defaults); ``KeyError`` for
    an unknown name or parameter. The values are not checked here: see :meth:`LoadForceModel.problems`."""
    cls = LOAD_FORCE_MODELS[name]
    unknown = set(params) - set(parameter_names(name))
    if unknown:
        raise KeyError(f"{name} has no parameter(s) {sorted(unknown)}")
    return cls(**{k: float(v) for k, v in params.items()})
