"""Issue 14 item 4: a traced axis that shares its mechanics with others is said to (the report's
``meta.trace.coupled_with`` and a note), as the twin fits one axis: the gantry's pair and its
slider (``[gantry]``, master/machines/default_gantry.toml), the joints of a planar arm
(``arm_link``, master/machines/scara.toml); an axis of its own has none."""

from __future__ import annotations

from emulator.machine_file import load_machine
from master.config import shipped_machine_path
from twin.trace import coupled_axes


def test_the_gantry_axes_and_the_slider_are_coupled() -> None:
    m = load_machine(shipped_machine_path("default_gantry.toml"))
    assert coupled_axes(m, "X1") == ("X2", "Y")
    assert coupled_axes(m, "Y") == ("X1", "X2")


def test_the_arm_joints_are_coupled_and_a_lone_axis_is_not() -> None:
    arm = load_machine(shipped_machine_path("scara.toml"))
    assert coupled_axes(arm, "J1") == ("J2", "J3")
    assert coupled_axes(arm, "J3") == ("J1", "J2")
    assert coupled_axes(load_machine(shipped_machine_path("pmlm.toml")), "X") == ()
