"""What a generated machine is: plant, loop and sensors, described in the twin's vocabulary.

The plant's effects are named and parametrised as in the effect library (``cogging`` with
``amplitude_n``, ``period_m``, ``phase_rad``, ...), so that a true model can be written down
for the twin and its replay compared with the twin's fit (the oracle). The *laws* behind the
names are implemented again, independently, by each generator (``ivp_plant``,
``euler_plant``); nothing in this package imports the twin's fitting or replay code or the
drive's plant kernels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class Loop:
    """The sampled EMPS cascade: u = kp*kv*(qg - qm) - kv*dq_f, clipped to +/- umax_v."""

    kp_1_s: float
    kv_v_s_m: float
    gtau_n_v: float
    umax_v: float = 10.0
    ts_s: float = 1e-3


@dataclass
class Sensors:
    counts_per_m: float  # encoder resolution on the motor side (0: ideal)
    voltage_noise_v: float  # white noise on the recorded voltage (not in the loop)


@dataclass
class Plant:
    mass_kg: float
    #: effect name -> parameters, in the effect library's names and units
    effects: dict[str, dict[str, float]] = field(default_factory=dict)
    #: damping ratio of the backlash contact (the twin's vocabulary fixes it; real ones vary)
    contact_damping_ratio: float = 0.5

    def get(self, effect: str, key: str, default: float = 0.0) -> float:
        return float(self.effects.get(effect, {}).get(key, default))

    def two_mass(self) -> tuple[float, float, float, float, float]:
        """(load mass fraction, coupling angular frequency rad/s, damping ratio, gap m, 1/0).

        The last item is 1 when the mechanics are two masses (resonance or backlash)."""
        if "resonance" in self.effects:
            r = self.get("resonance", "load_mass_fraction", 0.5)
            w = 2 * math.pi * self.get("resonance", "frequency_hz")
            z = self.get("resonance", "damping_ratio")
            gap = self.get("backlash", "gap_m")
            return r, w, z, gap, 1.0
        if "backlash" in self.effects:
            r = self.get("backlash", "load_mass_fraction", 0.5)
            w = 2 * math.pi * self.get("backlash", "contact_frequency_hz", 150.0)
            return r, w, self.contact_damping_ratio, self.get("backlash", "gap_m"), 1.0
        return 0.0, 0.0, 0.0, 0.0, 0.0
