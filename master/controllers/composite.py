"""The book's composite controller (section 2.2.5): model feed-forward, a feedback law on the
error, the friction feed-forward from the relay's model, and the disturbance observer (2.114).

    u = b x_d'' + a x_d' + fc sgn(x_d') + C(r, y) - d_hat            (b = J/K_i, a = B/K_i)

with ``C`` the PID (or the I-PD) placed from the identified model's poles, ``fc`` the Coulomb
level in command units (the relay's f1, seed-machines.md 1.2 item 7: "the model only initialises
a PID and friction feed-forward") and ``d_hat`` the observer's estimate
(:class:`master.controllers.disturbance_observer.DisturbanceObserver`, on the nominal model
``K_i / (s (J s + B))``). The feed-forward is the model's inverse (2.65, u_FF = (M/K2) x_d'' +
(K1/K2) x_d'); each term is optional.

The observer pairs each position with the command that was held over the period before it.
On the model alone (the reproduction) that is the last command; over the bus it is older: the
command computed after SYNC k acts from SYNC k+1 (master/controllers/config.py,
``BUS_DELAY_CYCLES``), so the position of SYNC k answers the command of cycle k - 2,
``observer_delay_cycles = 1`` commands further back than the last (on pmlm_cst.toml under a
4 N load step mid-move: 14.7 um peak error so paired, 145 um paired with the last command and
109 um with one further back). The observer's command is
what the law sent less the friction feed-forward: its nominal model has no dry friction, so
it estimates what the feed-forward leaves (else it would take the friction out twice).

One implementation for the reproduction (emulator/reproduce/pmlm.py, on its sampled model) and
the master's loop (master/controllers/loop.py, ``law = "composite"`` or an ``[observer]``).
"""

from __future__ import annotations

from collections import deque
from typing import Protocol

from master.controllers.disturbance_observer import DisturbanceObserver
from master.controllers.model import InertiaModel


class FeedbackLaw(Protocol):
    def reset(self, position: float) -> None: ...

    def step(self, reference: float, position: float) -> float: ...


class CompositeController:
    """``step`` gives the command (the feedback law's unit: A in the master, V in the book)."""

    def __init__(self, feedback: FeedbackLaw, limit: float, *,
                 feedforward: InertiaModel | None = None, coulomb: float = 0.0,
                 observer: DisturbanceObserver | None = None,
                 observer_delay_cycles: int = 0) -> None:
        if not limit > 0.0 or coulomb < 0.0 or observer_delay_cycles < 0:
            raise ValueError(f"limit ({limit}) must be positive, coulomb ({coulomb}) and "
                             f"observer_delay_cycles ({observer_delay_cycles}) not negative")
        self.feedback = feedback
        self.limit = limit
        self.feedforward = feedforward
        self.coulomb = coulomb
        self.observer = observer
        self.observer_delay_cycles = observer_delay_cycles
        self.estimate = 0.0  # the observer's last d_hat
        self._sent: deque[float] = deque([0.0] * (observer_delay_cycles + 1),
                                         maxlen=observer_delay_cycles + 1)

    def reset(self, position: float) -> None:
        """At rest at ``position``: no command, no disturbance estimated."""
        self.feedback.reset(position)
        if self.observer is not None:
            self.observer.reset(position)
        self.estimate = 0.0
        self._sent.extend([0.0] * len(self._sent))

    def feedforward_command(self, velocity: float, acceleration: float) -> float:
        """``b x_d'' + a x_d'`` on the model (0 without one)."""
        m = self.feedforward
        if m is None:
            return 0.0
        b, a = m.inertia / m.current_gain, m.damping / m.current_gain
        return b * acceleration + a * velocity

    def step(self, reference: float, position: float, velocity: float = 0.0,
             acceleration: float = 0.0, extra: float = 0.0) -> float:
        """The command for this sample: ``reference`` for the feedback, ``velocity`` and
        ``acceleration`` of the reference for the feed-forward (as far ahead as the caller's
        transport delay asks), ``extra`` a further feed-forward (a learned one)."""
        friction = self.coulomb * (1.0 if velocity > 0.0 else (-1.0 if velocity < 0.0 else 0.0))
        command = (self.feedforward_command(velocity, acceleration) + friction + extra
                   + self.feedback.step(reference, position))
        if self.observer is not None:
            self.estimate = self.observer.step(position, self._sent[0])
            command -= self.estimate
        command = max(-self.limit, min(self.limit, command))
        self._sent.append(command - friction)
        return command
