"""Manual control is a run without a protocol: a move (or a jog) of the stage by hand goes
through the same safety monitor and the same limits as a run — the travel window (a target
outside it is refused before anything moves, with the window's numbers), the controller's
health, the following error, and, on a rig with a force sensor, the force read in chunks
while the stage moves (the force limit, the sensor's measurable range, bad readings).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from drivers.errors import DeviceError
from drivers.limits import SafetyLimits
from drivers.rig import Rig

from .limits import manual_monitor
from .result import Coverage, Trip
from .safety import LimitTripped
from .stage_watch import StageWatch

__all__ = ["ManualMove", "manual_move", "ManualStop"]


class ManualStop(Exception):
    """The user stopped the manual move (the stage was stopped)."""


@dataclass(frozen=True)
class ManualMove:
    """How a manual move ended.

    Attributes:
        trip: the safety trip that stopped it (None: it arrived, or was stopped by hand).
        stopped: the user stopped it.
        position: the stage's position afterwards, m (None when unreadable).
        coverage: the watched quantities' coverage during the move.
    """

    trip: Trip | None
    stopped: bool
    position: float | None
    coverage: dict[str, Coverage]

    @property
    def message(self) -> str:
        """One line for the user."""
        where = "" if self.position is None else f" at {self.position * 1e3:.4f} mm"
        if self.trip is not None:
            return f"move stopped{where}: {self.trip.message}"
        if self.stopped:
            return f"move stopped by hand{where}"
        return f"arrived{where}"


def manual_move(rig: Rig, target: float, velocity: float, *,
                limits: SafetyLimits | None = None,
                should_stop: Callable[[], bool] = lambda: False,
                on_position: Callable[[float, float], None] = lambda t, x: None
                ) -> ManualMove:
    """Move ``rig``'s stage to ``target`` (m) at ``velocity`` (m/s) under the safety monitor
    and wait until it is still (see the module docstring). ``limits`` replace the rig
    file's where set; ``should_stop()`` is asked between readings (True stops the stage);
    ``on_position(t s, x m)`` gets every position polled on the way.

    Raises: LimitTripped before anything moves for a target outside the travel window;
    DeviceError when a device fails (the stage is told to stop first)."""
    limits = rig.limits.merged(limits)
    monitor = manual_monitor(rig, limits)

    def check_stop() -> None:
        if should_stop():
            raise ManualStop()

    def polled(final: bool) -> None:
        watch.pending.clear()           # nothing is recorded: the chunks were checked
        if watch.polls:
            on_position(*watch.polls[-1])

    watch = StageWatch(rig, monitor, limits, check_abort=check_stop, on_poll=polled)
    watch.check_target(target)
    trip, stopped = None, False
    watch.start()
    try:
        watch.move_and_wait(target, velocity)
    except LimitTripped as exc:
        trip = exc.trip
    except ManualStop:
        stopped = True
        watch.stop_stage()
    except DeviceError:
        watch.stop_stage()
        raise
    finally:
        watch.finish()
        if watch.force is not None:
            _quietly(watch.force.stop)
        _quietly(watch.restore_block_size)
    try:
        position: float | None = rig.stage.position()
    except DeviceError:
        position = None
    return ManualMove(trip, stopped, position, monitor.coverage())


def _quietly(action: Callable[[], object]) -> None:
    try:
        action()
    except DeviceError:
        pass
