"""The machine as the MQTT bridge sees it: a TelemetrySource over a MachineController.

``master.commands`` validates a command against :attr:`ControllerView.axes` (the
configured software limits and velocity/acceleration limits); :meth:`execute` then
maps it to the controller and returns once the machine has accepted it. A move or a
homing run is started as a task and keeps running after the reply; enable, disable
and reset are short and awaited. What only the running machine knows (not homed, in
fault, busy) is refused with :class:`master.commands.CommandError`.

``stop``: :meth:`MachineController.stop`. A move is braked by the master along its path
(a jerk-limited ramp to rest, the drives staying enabled); a homing run by the CiA 402 quick
stop and the fault reset. The reply comes once every axis stands still; the machine ends
operational, still homed, holding where it stopped. The ``events`` topic shows
``machine stopped``.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Coroutine, Mapping
from typing import Any

from fieldbus.cia402.pds import PdsState
from master.commands import (
    AxisLimits,
    Command,
    CommandError,
    Disable,
    Enable,
    Home,
    MachineState,
    Move,
    Reset,
    Stop,
)
from master.machine import MachineController, MachineFault, MotionStopped
from servonetd.mqtt import AxisSnapshot, MachineSnapshot

log = logging.getLogger("servonet.commands")


def pds_name(state: PdsState | None) -> str:
    """A CiA 402 state as the telemetry writes it: ``operation enabled``."""
    return "unknown" if state is None else str(state.value)


def axis_limits(controller: MachineController) -> dict[str, AxisLimits]:
    out: dict[str, AxisLimits] = {}
    for name, ax in controller.axes.items():
        lim = ax.config.limits
        out[name] = AxisLimits(lim.position_min_m, lim.position_max_m, lim.velocity_m_s,
                               lim.acceleration_m_s2)
    return out


class ControllerView:
    """:class:`servonetd.mqtt.TelemetrySource` over a controller on the same asyncio loop."""

    def __init__(self, controller: MachineController) -> None:
        self.controller = controller
        self._axes = axis_limits(controller)
        self._tasks: set[asyncio.Task[None]] = set()
        #: Commands accepted, by name (for the daemon's status).
        self.accepted: dict[str, int] = {}

    # --- MachineView ------------------------------------------------------------------------
    @property
    def axes(self) -> Mapping[str, AxisLimits]:
        return self._axes

    @property
    def homed(self) -> bool:
        return self.controller.homed

    @property
    def state(self) -> MachineState:
        return self.controller.state

    def snapshot(self) -> MachineSnapshot:
        c = self.controller
        axes: dict[str, AxisSnapshot] = {}
        for name, ax in c.axes.items():
            axes[name] = {
                "position_m": ax.position_m,
                # the set-point velocity of the trajectory (TPDO1 carries no actual velocity)
                "velocity_m_s": ax.velocity_m_s,
                "following_error_m": ax.last_following_error_m,
                "state": pds_name(ax.state),
                "homed": ax.homed,
            }
        return {"state": str(c.state), "homed": c.homed, "t_s": c.clock.now(), "axes": axes}

    async def execute(self, command: Command) -> None:
        c = self.controller
        if isinstance(command, Reset):
            if c.state is not MachineState.FAULT:
                raise CommandError(f"machine is {c.state.value}, not in fault: nothing to reset",
                                   command.id)
            await c.reset()
        elif isinstance(command, Stop):
            if c.state is MachineState.FAULT:
                raise CommandError(f"machine in fault ({c.fault_reason}): already stopped",
                                   command.id)
            await c.stop()
        else:
            self._refuse_in_fault(command)
            if isinstance(command, Enable):
                await c.enable()
            elif isinstance(command, Disable):
                self._refuse_busy(command)
                await c.disable()
            elif isinstance(command, Home):
                self._refuse_busy(command)
                self._start(command.name, c.home(command.axes))
                await asyncio.sleep(0)
            elif isinstance(command, Move):
                if not c.homed:
                    raise CommandError("machine not homed: send home first", command.id)
                self._refuse_busy(command)
                task = self._start(command.name, c.move(dict(command.targets_m),
                                                        v_max=command.v_max_m_s,
                                                        a_max=command.a_max_m_s2))
                await asyncio.sleep(0)  # the move's checks run, and it is under way
                if task.done() and task.exception() is not None:
                    exc = task.exception()
                    raise CommandError(str(exc), command.id) from exc
        self.accepted[command.name] = self.accepted.get(command.name, 0) + 1

    # --- helpers ------------------------------------------------------------------------------
    def _refuse_in_fault(self, command: Command) -> None:
        c = self.controller
        if c.state is MachineState.FAULT:
            raise CommandError(f"machine in fault ({c.fault_reason}): reset first", command.id)

    def _refuse_busy(self, command: Command) -> None:
        state = self.controller.state
        if state in (MachineState.MOVING, MachineState.HOMING, MachineState.STOPPING):
            raise CommandError(f"machine is {state.value}: {command.name} refused until it is done",
                               command.id)

    def _start(self, what: str, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        task = asyncio.get_running_loop().create_task(coro, name=f"command-{what}")
        self._tasks.add(task)
        task.add_done_callback(lambda t: self._finished(what, t))
        return task

    def _finished(self, what: str, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if isinstance(exc, MotionStopped):
            log.info("%s stopped", what)
        elif isinstance(exc, (MachineFault, CommandError, TimeoutError)):
            log.warning("%s ended early: %s", what, exc)
        elif exc is not None:
            log.error("%s failed", what, exc_info=exc)

    @property
    def busy(self) -> bool:
        return bool(self._tasks)

    async def cancel(self) -> None:
        """Cancel the moves and homing runs still going (the daemon is stopping)."""
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
