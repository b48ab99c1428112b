"""Readers for closed-loop position experiments in the EMPS layout (.mat and CSV)."""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import scipy.io

#: the public EMPS recordings shipped with the repository (see ``data/emps/README.md``)
EMPS_DIR = Path(__file__).resolve().parents[1] / "data" / "emps"

SIGNALS = ("t", "qg", "qm", "vir")
CONSTANTS = ("kp", "kv", "gtau")


@dataclass
class Experiment:
    """One recording: reference qg (m), measured qm (m), applied voltage vir (V), gains.

    ``known_v`` is a known disturbance in volts added to the controller output (EMPS
    ``pulses_N``); it is already contained in ``vir``.
    """

    t: np.ndarray
    qg: np.ndarray
    qm: np.ndarray
    vir: np.ndarray
    kp: float
    kv: float
    gtau: float
    known_v: np.ndarray | None = None
    name: str = ""
    #: per-sample weight of the voltage error in the fit and the selection (None: every sample
    #: counts alike); see twin.diagnose.dwell_weights
    weight: np.ndarray | None = None

    @property
    def ts(self) -> float:
        """Sample period, s (median of the time steps).

        Kept for the time array it was taken from: every replay and error asks for it (a
        thousand times in one EMPS identification, 0.8 ms each to recompute)."""
        cached = self.__dict__.get("_ts_of")
        if cached is not None and cached[0] is self.t:
            return float(cached[1])
        ts = float(np.median(np.diff(self.t)))
        self.__dict__["_ts_of"] = (self.t, ts)
        return ts

    @property
    def n(self) -> int:
        return len(self.t)

    def without_known_disturbance(self) -> Experiment:
        return replace(self, known_v=None)

    def slice(self, start: int, stop: int) -> Experiment:
        kv = None if self.known_v is None else self.known_v[start:stop]
        w = None if self.weight is None else self.weight[start:stop]
        return replace(
            self,
            t=self.t[start:stop] - self.t[start],
            qg=self.qg[start:stop],
            qm=self.qm[start:stop],
            vir=self.vir[start:stop],
            known_v=kv,
            weight=w,
        )


def _check_lengths(name: str, arrays: dict[str, np.ndarray]) -> None:
    n = len(arrays["t"])
    for k, v in arrays.items():
        if len(v) != n:
            raise ValueError(f"{name}: variable {k!r} has {len(v)} samples, 't' has {n}")


def load_mat(path: str | Path) -> Experiment:
    path = Path(path)
    d = scipy.io.loadmat(path)
    missing = [k for k in SIGNALS + CONSTANTS if k not in d]
    if missing:
        raise KeyError(f"{path.name}: missing variable(s) {', '.join(missing)}")
    sig = {k: np.ravel(d[k]).astype(float) for k in SIGNALS}
    known = np.ravel(d["pulses_N"]).astype(float) if "pulses_N" in d else None
    if known is not None:
        sig["pulses_N"] = known
    _check_lengths(path.name, sig)
    consts = {k: float(np.ravel(d[k])[0]) for k in CONSTANTS}
    return _experiment(sig, consts, known, path.stem)


def load_csv(path: str | Path) -> Experiment:
    path = Path(path)
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        missing = [k for k in SIGNALS + CONSTANTS if k not in cols]
        if missing:
            raise KeyError(f"{path.name}: missing column(s) {', '.join(missing)}")
        rows = list(reader)
    data: dict[str, list[float]] = {c: [] for c in cols}
    for i, row in enumerate(rows):
        for raw_key, v in row.items():
            c = raw_key.strip()
            if v is None or v.strip() == "":
                data[c].append(np.nan)
                continue
            try:
                data[c].append(float(v))
            except ValueError as exc:
                raise ValueError(f"{path.name}: row {i + 2}, column {c!r}: {v!r}") from exc
    sig = {k: np.asarray(data[k]) for k in SIGNALS}
    for k, v in sig.items():
        if np.isnan(v).any():
            raise ValueError(f"{path.name}: column {k!r} has empty cells")
    consts = {}
    for k in CONSTANTS:
        v = np.asarray(data[k])
        v = v[~np.isnan(v)]
        if v.size == 0:
            raise ValueError(f"{path.name}: column {k!r} is empty")
        consts[k] = float(v[0])
    known = np.nan_to_num(np.asarray(data["pulses_N"])) if "pulses_N" in data else None
    return _experiment(sig, consts, known, path.stem)


def _experiment(sig: dict[str, np.ndarray], consts: dict[str, float], known: np.ndarray | None,
                name: str) -> Experiment:
    """The recording from its signals (:data:`SIGNALS`) and constants (:data:`CONSTANTS`)."""
    return Experiment(t=sig["t"], qg=sig["qg"], qm=sig["qm"], vir=sig["vir"],
                      kp=consts["kp"], kv=consts["kv"], gtau=consts["gtau"], known_v=known, name=name)


def save_csv(exp: Experiment, path: str | Path) -> None:
    cols = list(SIGNALS + CONSTANTS) + (["pulses_N"] if exp.known_v is not None else [])
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(exp.n):
            row = [exp.t[i], exp.qg[i], exp.qm[i], exp.vir[i], exp.kp, exp.kv, exp.gtau]
            if exp.known_v is not None:
                row.append(exp.known_v[i])
            w.writerow([repr(float(x)) for x in row])


def load(path: str | Path) -> Experiment:
    """Load a .mat (EMPS layout) or .csv experiment; the suffix decides."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"experiment file not found: {path}")
    if path.suffix.lower() == ".mat":
        return load_mat(path)
    if path.suffix.lower() == ".csv":
        return load_csv(path)
    raise ValueError(f"{path.name}: unknown experiment format {path.suffix!r} (use .mat or .csv)")
