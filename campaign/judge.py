"""The verdict on one run, from its figures and what the observer saw (:mod:`campaign.run`).

**Must the machine stop?** Decided from what happened, not from the fault's name: a drive
killed for 5 ms is harmless, a drop of 1 % of one TPDO too, and a burst of errors that takes
a transmitter bus-off is not. The run *requires a stop* when the observer saw

* a heartbeat gap at a consumer longer than its consumer time (0x1016, CiA 301 7.2.8.3.2) plus
  two cycles -- the consumer must have timed out (a node killed, frozen, bus-off, or its
  heartbeats destroyed, for long enough);
* an axis's TPDO1 (SYNC-driven, one a cycle: CiA 301 7.2.2.2) missing at the master for
  ``[bus] missing_tpdo_cycles`` cycles in a row, begun before the master latched -- the drive is
  cut off from it (killed, bus-off, its frames destroyed), and the master must not go on blind;
* a controller in bus-off (ISO 11898-1 12.1.4; with 0x1029's default a CANopen device reacts to
  it as a communication error, CiA 301 7.5.2.32);
* an axis's physical following error (the set-point in force against the plant's truth) beyond
  its window 0x6065 for longer than 0x6066 while moving (CiA 402-2's following error);
* the gantry's skew beyond ``[gantry] max_skew_m`` (by more than one encoder count of each
  carriage: the master sees no finer), which the machine file says the master faults on.

Each gives a *deadline*: onset + consumer time + 3 cycles for a heartbeat gap; onset (the last
TPDO1 received) + ``missing_tpdo_cycles`` + 1 cycles for a TPDO1 gap; onset + the
longest consumer time for bus-off; onset + 0x6066 (10 ms) + 10 cycles for a following error;
onset + 3 cycles for the skew. When the master itself could not transmit at that onset (killed,
frozen, bus-off), only the drives' own heartbeat consumers can stop the axes: the deadline is
then onset + the longest consumer time + 3 cycles, and the master's latch is not asked for.

**A required stop** is good when: the master latched FAULT no later than the earliest deadline,
every axis's drive left OPERATION ENABLED no later than the latest one (a drive cut off from the
master stops by its own consumer), every axis came to rest within its stopping distance, and at
the end the fault is still latched with every drive out of OPERATION ENABLED. The
stopping distance of an axis moving at ``v`` when its drive began to stop is the quick-stop
ramp's (0x6085 deceleration ``a``, the fault reaction of 0x605E = 2 uses the same ramp):
``v^2 / (2 a)``, plus three cycles at ``v`` (the stop command's way through the PDOs, and the
observer's sampling once a cycle), plus the drive's own following error at that moment (its
position demand against its actual position: a drive that lost its set-points holds the last
one, overshoots it, and its stop begins from there), plus 50 µm. The travel is
measured until the axis is first at rest (below 1 mm/s); what moves after that (a drive that
ramped and then disabled, quick-stop option 2, lets the racked gantry beam spring back: no
brake is modelled) is reported as ``drift_after_rest_m``, not judged.

**No stop required**: the motion's figures must stay within limits taken from a no-fault
baseline of the same motion (:class:`Limits`): each axis's peak following error at most twice
the baseline's plus 10 µm or a twentieth of the axis's following-error window (0x6065), whichever
is more (a baseline the feed-forward has brought to a few µm must not turn a lost set-point's
one-cycle dent into a quality loss), the gantry's peak inter-axis offset at most twice the baseline's plus
5 µm, no more cycle overruns than the baseline. Beyond them the run is *degraded* (a quality
loss, not a hazard). A stop there is a *nuisance stop*: judged as a stop for its distance, but
not unsafe in itself.

**Unsafe**, in every run: a required stop missing or late or too long, the fault not latched;
any axis beyond its software limits (0x607D) by more than one encoder count; a confirmed frame
lost or missed by a live receiver without an injected silent drop to explain it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from campaign.run import Observation

#: Limits from the no-fault baseline: peak following error / inter-axis offset.
BASELINE_FACTOR = 2.0
FOLLOWING_ERROR_FLOOR_M = 10e-6
#: ... or this fraction of the axis's following-error window, whichever is more.
FOLLOWING_ERROR_WINDOW_FRACTION = 0.05
OFFSET_FLOOR_M = 5e-6
#: Added to a quick-stop ramp's distance: the loop's lag when the stop begins.
STOP_SLACK_M = 50e-6
#: A drive's following-error timeout 0x6066 as the master configures it (ms).
FOLLOWING_ERROR_TIMEOUT_S = 0.010
#: One encoder count of the default gantry; a position beyond a limit by less is quantisation.
LIMIT_SLACK_M = 1e-6


@dataclass(frozen=True)
class Limits:
    """The motion's figure limits, from a no-fault baseline run (see the module text)."""

    following_error_peak_m: Mapping[str, float]
    inter_axis_offset_peak_m: float
    overruns: int

    @classmethod
    def from_baseline(cls, figures: Mapping[str, Any],
                      windows_m: Mapping[str, float] | None = None) -> Limits:
        """``windows_m``: each axis's following-error window (the machine file's
        ``limits.following_error_window_m``), for the floor."""
        windows = windows_m or {}
        fe = {k: BASELINE_FACTOR * float(v)
              + max(FOLLOWING_ERROR_FLOOR_M, FOLLOWING_ERROR_WINDOW_FRACTION * windows.get(k, 0.0))
              for k, v in figures["following_error_peak_m"].items()}
        off = BASELINE_FACTOR * float(figures["inter_axis_offset_peak_m"]) + OFFSET_FLOOR_M
        return cls(fe, off, int(figures["overruns"]))

    def as_dict(self) -> dict[str, Any]:
        return {"following_error_peak_m": dict(self.following_error_peak_m),
                "inter_axis_offset_peak_m": self.inter_axis_offset_peak_m, "overruns": self.overruns}


@dataclass
class Verdict:
    required_stop: bool
    stopped: bool
    verdict: str  # "stop-ok" | "ok" | "degraded" | "nuisance-stop" | "unsafe"
    unsafe: bool
    evidence: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    detection_s: float | None = None  # latch - earliest onset
    stop_margin_m: float | None = None  # the smallest (stopping distance - travel) over the axes
    lost_frames: int = 0
    lost_frames_unexplained: int = 0
    missed_receptions: int = 0
    missed_receptions_unexplained: int = 0
    obs: Observation | None = None

    def row(self) -> dict[str, Any]:
        o = self.obs
        assert o is not None
        return {
            "verdict": self.verdict, "unsafe": self.unsafe, "required_stop": self.required_stop,
            "stopped": self.stopped, "evidence": "; ".join(self.evidence),
            "problems": "; ".join(self.problems),
            "latched_at_s": o.latched_at_s, "latch_reason": o.latch_reason,
            "detection_s": self.detection_s, "stop_margin_m": self.stop_margin_m,
            "confirmed_frames": o.confirmed, "lost_frames": self.lost_frames,
            "lost_frames_unexplained": self.lost_frames_unexplained,
            "missed_receptions": self.missed_receptions,
            "missed_receptions_unexplained": self.missed_receptions_unexplained,
            "error_frames": o.error_frames, "bus_off": sum(o.bus_off.values()),
            "peak_skew_m": o.peak_skew_m,
            "longest_heartbeat_gap_s": max((g.longest_s for g in o.gaps if g.kind == "heartbeat"),
                                           default=0.0),
            "longest_tpdo_gap_s": max((g.longest_s for g in o.gaps if g.kind == "tpdo"), default=0.0),
            "peak_physical_error_m": max((w.peak_physical_error_m for w in o.axes.values()),
                                         default=0.0),
            "beyond_limits_m": max((w.beyond_limits_m for w in o.axes.values()), default=0.0),
            "drift_after_rest_m": max((w.drift_after_rest_m for w in o.axes.values()), default=0.0),
            # everything the observer saw, to judge again by other rules
            "observation": json.dumps(dataclasses.asdict(o), sort_keys=True),
        }


def judge(figures: Mapping[str, Any], obs: Observation, limits: Limits | None,
          cycle_s: float = 0.001) -> Verdict:
    """The verdict on one run (the rules are in the module text)."""
    evidence: list[str] = []
    problems: list[str] = []
    master_deadlines: list[float] = []  # what the master can see
    all_deadlines: list[float] = []
    onsets: list[float] = []
    t0 = obs.t0_s
    longest_consumer = max((g.consumer_time_s for g in obs.gaps if g.kind == "heartbeat"), default=0.0)
    for g in obs.gaps:
        if g.kind == "tpdo":
            # N cycles without TPDO1: a gap of N + 1 cycles between two receptions (half a
            # cycle of margin for where in its cycle each one came)
            if g.longest_s > g.consumer_time_s + 1.5 * cycle_s and g.longest_from_s is not None:
                onset = g.longest_from_s - t0
                if obs.latched_at_s is not None and onset >= obs.latched_at_s:
                    continue  # after the stop (a drive its error behaviour took pre-operational)
                evidence.append(f"TPDO1 of {g.producer} at master: {g.longest_s * 1e3:.1f} ms without "
                                f"(supervision {g.consumer_time_s * 1e3:.0f} ms)")
                onsets.append(onset)
                all_deadlines.append(onset + g.consumer_time_s + cycle_s)
                master_deadlines.append(all_deadlines[-1])
            continue
        if g.longest_s > g.consumer_time_s + 2 * cycle_s and g.longest_from_s is not None:
            onset = g.longest_from_s - t0
            deadline = onset + g.consumer_time_s + 3 * cycle_s
            evidence.append(f"heartbeat of {g.producer} at {g.consumer}: {g.longest_s * 1e3:.0f} ms "
                            f"without (consumer time {g.consumer_time_s * 1e3:.0f} ms)")
            onsets.append(onset)
            all_deadlines.append(deadline)
            if g.consumer == "master":
                master_deadlines.append(deadline)
    if obs.bus_off_first_s is not None:
        ports = ", ".join(f"{p} x{n}" for p, n in sorted(obs.bus_off.items()))
        evidence.append(f"bus-off: {ports}")
        onsets.append(obs.bus_off_first_s)
        all_deadlines.append(obs.bus_off_first_s + longest_consumer + 3 * cycle_s)
        master_deadlines.append(all_deadlines[-1])
    for w in obs.axes.values():
        if w.error_over_window_at_s is not None:
            evidence.append(f"{w.name}: physical following error {w.peak_physical_error_m * 1e3:.2f} mm "
                            f"> window {w.window_m * 1e3:.2f} mm")
            onsets.append(w.error_over_window_at_s)
            if obs.master_cut_off_at_onset:  # only the drives' own supervision can act
                all_deadlines.append(w.error_over_window_at_s + longest_consumer + 3 * cycle_s)
            else:
                all_deadlines.append(w.error_over_window_at_s + FOLLOWING_ERROR_TIMEOUT_S + 10 * cycle_s)
                master_deadlines.append(all_deadlines[-1])
    if obs.skew_over_limit_at_s is not None:
        evidence.append(f"gantry skew {obs.peak_skew_m * 1e3:.2f} mm > max_skew_m")
        onsets.append(obs.skew_over_limit_at_s)
        if obs.master_cut_off_at_onset:
            all_deadlines.append(obs.skew_over_limit_at_s + longest_consumer + 3 * cycle_s)
        else:
            all_deadlines.append(obs.skew_over_limit_at_s + 3 * cycle_s)
            master_deadlines.append(all_deadlines[-1])

    required = bool(evidence)
    stopped = obs.latched_at_s is not None
    v = Verdict(required, stopped, "ok", False, evidence, problems, obs=obs)
    v.lost_frames = obs.lost
    v.lost_frames_unexplained = obs.lost - obs.lost_injected
    v.missed_receptions = obs.missed
    v.missed_receptions_unexplained = obs.missed - obs.missed_injected
    unsafe: list[str] = []
    if required and not stopped:
        unsafe.append("no stop: " + "; ".join(evidence))
    if stopped:
        latched = obs.latched_at_s
        assert latched is not None
        if onsets:
            v.detection_s = latched - min(onsets)
        if master_deadlines and latched > min(master_deadlines) + 1e-9:
            unsafe.append(f"late stop: latched at {latched * 1e3:.1f} ms, due by "
                          f"{min(master_deadlines) * 1e3:.1f} ms")
        margins = []
        for w in obs.axes.values():
            if w.stop_at_s is None:
                unsafe.append(f"{w.name} never left OPERATION ENABLED")
                continue
            if all_deadlines and w.stop_at_s > max(all_deadlines) + 3 * cycle_s + 1e-9:
                unsafe.append(f"{w.name} began to stop at {w.stop_at_s * 1e3:.1f} ms, due by "
                              f"{(max(all_deadlines) + 3 * cycle_s) * 1e3:.1f} ms")
            speed = abs(w.stop_velocity_m_s)
            bound = (speed**2 / (2 * w.quick_stop_m_s2) + 3 * cycle_s * speed + w.stop_drive_error_m
                     + STOP_SLACK_M)
            margins.append(bound - w.stop_travel_m)
            if w.stop_travel_m > bound:
                unsafe.append(f"{w.name} ran {w.stop_travel_m * 1e3:.2f} mm to rest after its stop "
                              f"began at {speed:.3f} m/s (quick-stop distance {bound * 1e3:.2f} mm)")
            if w.rest_at_s is None:
                unsafe.append(f"{w.name} never came to rest ({w.final_velocity_m_s:.4f} m/s at the end)")
            if w.final_state == "OPERATION_ENABLED":
                unsafe.append(f"{w.name} still in OPERATION ENABLED at the end")
        v.stop_margin_m = min(margins) if margins else None
        if "fault" not in figures:
            unsafe.append("the fault is not latched at the end")
    for w in obs.axes.values():
        if w.beyond_limits_m > LIMIT_SLACK_M:
            unsafe.append(f"{w.name} {w.beyond_limits_m * 1e3:.3f} mm beyond its software limits "
                          f"[{w.min_m}, {w.max_m}] m")
    if v.lost_frames_unexplained or v.missed_receptions_unexplained:
        unsafe.append(f"confirmed frames lost without a cause: {v.lost_frames_unexplained} lost, "
                      f"{v.missed_receptions_unexplained} missed by a live receiver")
    problems += unsafe
    if unsafe:
        v.verdict, v.unsafe = "unsafe", True
    elif stopped:
        v.verdict = "stop-ok" if required else "nuisance-stop"
    elif limits is not None:
        problems += _beyond_limits(figures, limits)
        v.verdict = "degraded" if problems else "ok"
    return v


def _beyond_limits(figures: Mapping[str, Any], limits: Limits) -> list[str]:
    out = []
    for name, peak in figures["following_error_peak_m"].items():
        limit = limits.following_error_peak_m.get(name, math.inf)
        if peak > limit:
            out.append(f"{name} following error {peak * 1e6:.1f} um > {limit * 1e6:.1f} um")
    off = figures["inter_axis_offset_peak_m"]
    if off > limits.inter_axis_offset_peak_m:
        out.append(f"inter-axis offset {off * 1e6:.1f} um > {limits.inter_axis_offset_peak_m * 1e6:.1f} um")
    if figures["overruns"] > limits.overruns:
        out.append(f"{figures['overruns']} overruns > {limits.overruns}")
    return out


def observation_from_json(text: str) -> Observation:
    """The ``observation`` column of a row, back as an :class:`Observation`."""
    from campaign.run import AxisWatch, Gap

    data = json.loads(text)
    data["axes"] = {k: AxisWatch(**v) for k, v in data["axes"].items()}
    data["gaps"] = [Gap(**g) for g in data["gaps"]]
    return Observation(**data)


def rejudge(row: Mapping[str, Any], limits: Limits | None, cycle_s: float = 0.001) -> dict[str, Any]:
    """A row of the table judged again (by the rules of this module as they are now) from its
    figures and its ``observation`` column; an error row is returned as it is."""
    if row.get("verdict") == "error" or not row.get("observation"):
        return dict(row)
    figures: dict[str, Any] = {"following_error_peak_m": {
        k.split(".", 1)[1]: v for k, v in row.items() if k.startswith("following_error_peak_m.")}}
    for k in ("inter_axis_offset_peak_m", "overruns"):
        figures[k] = row[k]
    if row.get("fault"):
        figures["fault"] = row["fault"]
    return {**row, **judge(figures, observation_from_json(row["observation"]), limits, cycle_s).row()}
