"""The judge's rule for a drive cut off from the master: its TPDO1 missing at the master.

SYNC-driven TPDO1s (transmission type 1, CiA 301 7.2.2.2) come once a cycle; the master faults
after ``[bus] missing_tpdo_cycles`` steps without one. The judge requires that stop when the
observer saw a gap of more than that many cycles plus 1.5 between two TPDO1s at the master,
begun before the latch, due by the gap's start + the supervision + one cycle. Judged on
hand-made observations: no emulation needed, and nothing but the rule decides.
"""

from __future__ import annotations

from campaign.judge import judge
from campaign.run import AxisWatch, Gap, Observation

CYCLE_S = 0.001
FIGURES = {"following_error_peak_m": {"X2": 1e-5}, "inter_axis_offset_peak_m": 1e-6, "overruns": 0}


def _observation(gap_ms: float, latched_at_s: float | None, gap_from_s: float = 0.100) -> Observation:
    stopped = latched_at_s is not None
    w = AxisWatch("X2", quick_stop_m_s2=50.0, window_m=1e-3, window_time_s=0.01,
                  stop_at_s=latched_at_s + 0.002 if stopped else None, rest_at_s=0.2 if stopped else None,
                  final_state="FAULT" if stopped else "OPERATION_ENABLED")
    gap = Gap("master", "X2", 3 * CYCLE_S, last_s=gap_from_s + gap_ms * 1e-3, longest_s=gap_ms * 1e-3,
              longest_from_s=gap_from_s, kind="tpdo")
    return Observation(latched_at_s=latched_at_s, axes={"X2": w}, gaps=[gap])


def test_a_tpdo_gap_of_more_than_the_supervision_requires_a_stop_in_time() -> None:
    fig = {**FIGURES, "fault": "no TPDO1 from X2 for 3 cycles"}
    ok = judge(fig, _observation(6.0, 0.1035), None, CYCLE_S)
    assert ok.required_stop and ok.verdict == "stop-ok", ok.problems
    assert "TPDO1 of X2 at master" in ok.evidence[0]
    late = judge(fig, _observation(6.0, 0.1300), None, CYCLE_S)  # as a heartbeat consumer would
    assert late.unsafe and late.problems[0].startswith("late stop"), late.problems


def test_a_tpdo_gap_within_the_supervision_requires_nothing() -> None:
    v = judge(FIGURES, _observation(4.0, None), None, CYCLE_S)  # three TPDO1s late or lost
    assert not v.required_stop and v.verdict == "ok", v.evidence


def test_a_tpdo_gap_that_begins_after_the_latch_is_no_evidence() -> None:
    """After the stop a drive its error behaviour took pre-operational (0x1029) sends no PDO."""
    fig = {**FIGURES, "fault": "E-stop"}
    v = judge(fig, _observation(300.0, 0.050, gap_from_s=0.060), None, CYCLE_S)
    assert not v.required_stop and v.verdict == "nuisance-stop", v.evidence
