"""Device jobs outside runs, executed where the rig's devices live (the rig process, see
:mod:`app.gui.rig_process`): connect, close, reference, tare, the live readings, the safe
state and manual control. No Qt here: results go to the ``report`` callback.

A manual move or jog is a run without a protocol: it goes through the run engine's
:func:`protocols.engine.manual.manual_move` — the travel window, the force limit, the
sensors' ranges and the controller's health, watched until the stage is still.

Every job takes the rig lock (a run holds it for its whole duration); a ``poll`` skips when
the lock is taken (during a run the readings come from its data). A stop stops the moves
queued before it as soon as it is queued (:meth:`DeviceJobs.queued`), not after them.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable

import numpy as np

from drivers.errors import DeviceError
from drivers.interfaces import (
    Device,
    ForceSensor,
    PressureController,
    SampleBlock,
    Stage,
    StrainSensor,
    device_report,
)
from drivers.rig import Rig
from protocols.engine.limits import travel_window
from protocols.engine.manual import manual_move

from .manual_checks import check_move, check_pressure, check_velocity

__all__ = ["DeviceJobs", "ACTIONS", "MoveStopped"]

#: every job a :class:`DeviceJobs` knows (see its docstring)
ACTIONS = ("connect", "close", "reference", "tare", "poll", "safe", "move", "stop",
           "pressure", "vent", "rest")


class MoveStopped(Exception):
    """The safety monitor stopped a manual move (its message says where and why)."""


class DeviceJobs:
    """Runs device jobs on one rig, one at a time, and reports each device's state.

    Jobs (``run(action, role, value)``; ``role=None`` = every device of the rig):
        "connect", "close", "reference" (stage), "tare" (force), "poll" (live readings),
        "safe" (stage stop, pressure vented, acquisition stopped); manual control:
        "move" (stage, value = (position m, velocity m/s): checked against the maximum
        velocity the stage reports, then moved under the safety monitor; a trip is reported
        as a failed move with its reason), "stop" (stage), "pressure" (value Pa, checked
        against the controller's range and limits), "vent"; a queue's "rest" (value = s of
        rig time waited with nothing moving or recorded: the rig clock runs, so a simulated
        packing relaxes; a "stop" or "safe" queued after it ends it), reported as
        ("rested", s left: 0 when it was waited in full).

    ``report(kind, *args)`` receives ("status", role, dict) after every job touching
    ``role`` — ``connected`` (bool), ``identity`` (DeviceInfo or None), ``reading`` (SI float
    or None), ``referenced`` and ``moving`` (stage), ``offset`` (force tare, V),
    ``setpoint`` (Pa), ``limits`` (what the device reported: travel_limits, max_velocity,
    pressure_range, ...), ``error`` (text or None), ``job`` (the action reported on) — and
    ("failed", role, action, message)
    when a job raised; during a manual move also ("status", "stage", dict) with the position
    on the way, at most every ``report_interval`` wall s.
    """

    def __init__(self, rig: Rig, lock: threading.Lock, report: Callable[..., None], *,
                 report_interval: float = 0.1):
        self.rig = rig
        #: wall s between the position reports of a manual move on its way
        self.report_interval = report_interval
        self.lock = lock
        self.report = report
        self._moves_queued = 0      # manual moves queued so far
        self._moves_started = 0     # ... and started
        self._stopped_upto = 0      # every move queued up to this one is to stop
        self.state: dict[str, dict] = {role: {"connected": False, "identity": None,
                                              "reading": None, "error": None, "limits": {}}
                                       for role in rig.devices}

    def run(self, action: str, role: str | None = None, value: Any = None) -> None:
        """Execute one job (the caller's thread); failures are reported, never raised."""
        if action not in ACTIONS:
            self.report("failed", role or "", action, f"unknown device action {action!r}")
            return
        roles = [role] if role is not None else list(self.rig.devices)
        if action == "rest":
            with self.lock:
                self.report("rested", self._rest(float(value)))
        elif action == "poll":
            if not self.lock.acquire(blocking=False):
                return  # a run owns the devices; readings come from its data
            try:
                for r in roles:
                    self._do(action, r, value)
            finally:
                self.lock.release()
        else:
            with self.lock:
                for r in roles:
                    self._do(action, r, value)

    def queued(self, action: str) -> None:
        """Tell of a job as it is queued (the thread that queues, before its turn comes): a
        "stop" stops every move queued before it — the one going on at its next reading,
        within the engine's check interval, and those still waiting before they start; so
        does a "safe" (the emergency stop outside a run)."""
        if action in ("move", "rest"):        # a rest ends on a stop as a move does
            self._moves_queued += 1
        elif action in ("stop", "safe"):        # "safe": the emergency stop outside a run
            self._stopped_upto = self._moves_queued

    def _move(self, role: str, value: Any) -> None:
        """A manual move of the stage under the safety monitor. ValueError for a role that
        is not the stage or a velocity beyond the stage's; LimitTripped for a target
        outside the travel window (nothing moved); the trip's reason for
        a move the monitor stopped (MoveStopped)."""
        if role != "stage":
            raise ValueError(f"{role} is not a stage")
        position, velocity = (float(v) for v in value)
        report = self._limits_of("stage")
        why = check_move(position, report) or check_velocity(velocity, report)
        if why:
            raise ValueError(f"not moved: {why}")
        self._moves_started += 1
        number = self._moves_started
        st = self.state[role]
        shown = [-math.inf]

        def show(t: float, x: float) -> None:   # the position on the way
            if time.monotonic() - shown[0] >= self.report_interval:
                shown[0] = time.monotonic()
                st.update(reading=x, moving=True)
                self.report("status", role, dict(st))

        done = manual_move(self.rig, position, velocity,
                           should_stop=lambda: self._stopped_upto >= number, on_position=show)
        if done.trip is not None:
            raise MoveStopped(done.message)

    def _rest(self, seconds: float) -> float:
        """Wait ``seconds`` of rig time in steps of at most 1 s; returns the s left when a
        stop queued after the rest ended it (0: waited in full)."""
        self._moves_started += 1
        number = self._moves_started
        clock = self.rig.clock
        until = clock.now() + seconds
        while (left := until - clock.now()) > 0:
            if self._stopped_upto >= number:
                return left
            clock.sleep(min(left, 1.0))
        return 0.0

    def _limits_of(self, role: str) -> dict[str, Any]:
        """What the device reports, and for the stage the travel window a move may reach
        (its travel narrowed by the rig file's limits), m."""
        dev = self.rig.devices[role]
        report = device_report(dev)
        if role == "stage":
            report["travel_window"] = travel_window(self.rig, self.rig.limits)
        return report

    def _do(self, action: str, role: str, value: Any = None) -> None:
        st = self.state.get(role)
        if st is None:
            self.report("failed", role, action, f"rig {self.rig.name!r} has no {role} device")
            return
        dev = self.rig.devices[role]
        try:
            if action == "connect":
                if not dev.connected:
                    st["identity"] = dev.connect()
                st["limits"] = self._limits_of(role)
                _read(dev, st)
            elif action == "close":
                dev.close()
            elif action == "reference":
                if role != "stage":
                    raise ValueError(f"{role} has no reference move")
                _require(dev, role)
                self.rig.stage.reference()
                _read(dev, st)
            elif action == "tare":
                if role != "force":
                    raise ValueError(f"{role} cannot be tared")
                _require(dev, role)
                st["offset"] = self.rig.force.tare()
                _read(dev, st)
            elif action == "poll":
                if dev.connected:
                    _read(dev, st)
            elif action == "safe":
                _safe(dev)
                if dev.connected and role in ("stage", "pressure"):  # read back, reported
                    _read(dev, st)
            elif action == "move":
                _require(dev, role)
                try:
                    self._move(role, value)
                finally:               # where the plate is, also after a stop or a trip
                    try:
                        _read(dev, st)
                    except DeviceError:
                        pass
            else:  # manual control: stop, pressure, vent
                _require(dev, role)
                _manual(action, role, dev, value)
                _read(dev, st)
            if action not in ("poll", "close", "connect") and dev.connected:
                st["limits"] = self._limits_of(role)  # e.g. referenced after a reference move
            st["error"] = None
        except Exception as exc:  # noqa: BLE001 - every failure is reported in the row
            message = f"{type(exc).__name__}: {exc}"
            st["error"] = message
            self.report("failed", role, action, message)
        st["connected"] = bool(dev.connected)
        self.report("status", role, {**st, "job": action})


def _require(dev: Device, role: str) -> None:
    """Raise DeviceError naming ``role`` unless its device is connected."""
    if not dev.connected:
        raise DeviceError("not connected (press Connect first)", device=role)


def _read(dev: Device, st: dict[str, Any]) -> None:
    """One live reading (SI) into ``st``: position (m), mean force (N), pressure (Pa) or the
    last strain."""
    if isinstance(dev, Stage):
        st["reading"] = float(dev.position())
        st["referenced"] = bool(dev.referenced)
        st["moving"] = bool(dev.is_moving())
    elif isinstance(dev, ForceSensor):
        st["reading"] = float(np.mean(_one_block(dev).values))
        st["offset"] = float(dev.offset)
    elif isinstance(dev, PressureController):
        st["reading"] = float(dev.pressure()[1])
        st["setpoint"] = float(dev.setpoint)
    elif isinstance(dev, StrainSensor):
        st["reading"] = float(_one_block(dev).values[-1])


def _manual(action: str, role: str, dev: Device, value: Any) -> None:
    """One manual-control command ("stop" a stage, set a "pressure" in Pa, "vent"; :meth:`run`
    refuses any other), checked again against what the device reports now; raises ValueError
    with the reason for a value outside its limits or a command the device does not take."""
    if action == "stop":
        if not isinstance(dev, Stage):
            raise ValueError(f"{role} is not a stage")
        dev.stop()
    else:
        if not isinstance(dev, PressureController):
            raise ValueError(f"{role} is not a pressure controller")
        if action == "vent":
            dev.vent()
            return
        why = check_pressure(float(value), device_report(dev))
        if why:
            raise ValueError(f"not set: {why}")
        dev.set_pressure(float(value))


def _one_block(dev: ForceSensor | StrainSensor) -> SampleBlock:
    """One block of an acquisition device started and stopped around it."""
    dev.start()
    try:
        return dev.read()
    finally:
        dev.stop()


def _safe(dev: Device) -> None:
    """The safe state of one device, outside a run: stage stopped, pressure vented,
    acquisition stopped. Never raises for a device that is not connected."""
    if not dev.connected:
        return
    if isinstance(dev, PressureController):
        dev.vent()
    elif isinstance(dev, (Stage, ForceSensor, StrainSensor)):
        dev.stop()
