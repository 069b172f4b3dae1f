"""The one source of truth for the state of a run in the GUI.

:class:`RunModel` takes the user's requests (start, pause, resume, abort, emergency stop) and
the runner's events, in order, and keeps everything the widgets show: the state, the progress
of the protocol (paused time excluded), the segment, the ETA, the banner and readable log
lines. Every widget renders from it (:meth:`app.gui.run_panel.RunPanel.show_state`), so no
display can lag another or keep a previous run's values. No Qt here: the model is tested on
its own, with the rig times of the events and explicit wall times.

States (:data:`STATES`)::

    idle ─start─► set-up ─segment─► running ─pause─► pausing ─paused─► paused ─resume─► running
                     │                 │                                   │
                     └──── abort / emergency stop (any of them) ──► aborting
                                        limit / error ──► safe state
    any ─finished─► finished (status: completed, aborted, failed)
"""
from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from protocols.engine.events import (
    ContactFound,
    Event,
    Failure,
    Finished,
    LimitTrip,
    Notice,
    Paused,
    Progress,
    Resumed,
    SafeStateStarted,
    SegmentStarted,
    SetupPhase,
    Started,
)

from .formatting import fmt_duration, fmt_reading, fmt_value

__all__ = ["STATES", "ACTIVE", "RunModel", "EtaEstimator", "SAFE_ACTIONS", "safe_state_text",
           "event_text", "stop_outcome_text"]

STATES = ("idle", "set-up", "running", "pausing", "paused", "aborting", "safe state",
          "finished")
#: states in which a run owns the rig (its thread has not ended)
ACTIVE = ("set-up", "running", "pausing", "paused", "aborting", "safe state")

#: what the safe state does, per device role the rig has
SAFE_ACTIONS = {"stage": "stage stopped and retracted", "pressure": "pressure vented",
                "force": "force acquisition stopped", "strain": "strain camera stopped"}


def safe_state_text(roles: Iterable[str]) -> str:
    """What the safe state does on a rig with these device roles, e.g. "stage stopped and
    retracted, force acquisition stopped" (only the devices the rig has)."""
    roles = frozenset(roles)
    parts = [SAFE_ACTIONS[r] for r in SAFE_ACTIONS if r in roles]
    return ", ".join(parts) if parts else "no device to bring to a safe state"


def stop_outcome_text(role: str, status: dict) -> str:
    """What the emergency stop outside a run did to one device, from the rig process's read
    back after its "safe" job (``status``: DeviceJobs' status of ``role``): the stage is
    stopped where it is, not retracted (no run, no start position to go back to)."""
    if status.get("error"):
        return f"{role}: NOT confirmed ({status['error']})"
    if not status.get("connected"):
        return f"{role}: not connected (nothing to stop)"
    reading = status.get("reading")
    if role == "stage":
        where = "" if reading is None else f" at {fmt_value(float(reading), 'mm', 6)}"
        if status.get("moving"):
            return f"stage told to stop, still reported moving{where}"
        return f"stage stopped{where} (read back: not moving; not retracted)"
    if role == "pressure":
        shown = "" if reading is None else f" ({fmt_reading(role, float(reading))})"
        return f"pressure vented{shown}"
    return SAFE_ACTIONS.get(role, f"{role} stopped")


class EtaEstimator:
    """Remaining wall time of a run from its progress.

    With a paced clock (real hardware, or a virtual clock at a finite speed) the rig time
    left divided by the speed; at "as fast as possible" the progress rate over the last
    ``window`` s of wall time.
    """

    def __init__(self, duration: float, window: float = 5.0):
        self.duration = float(duration)
        self.window = window
        self._samples: deque[tuple[float, float]] = deque()

    def reset(self) -> None:
        """Forget the rate history (after a pause or a speed change)."""
        self._samples.clear()

    def update(self, fraction: float, speed: float, wall: float | None = None) -> float | None:
        """Seconds of wall time left, or None while unknown."""
        wall = time.monotonic() if wall is None else wall
        self._samples.append((wall, fraction))
        while len(self._samples) > 2 and wall - self._samples[0][0] > self.window:
            self._samples.popleft()
        left = max(0.0, 1.0 - fraction) * self.duration
        if math.isfinite(speed):
            return left / speed
        (w0, f0), (w1, f1) = self._samples[0], self._samples[-1]
        if w1 - w0 <= 0 or f1 <= f0:
            return None
        return max(0.0, 1.0 - fraction) * (w1 - w0) / (f1 - f0)


def event_text(event: Event) -> str:
    """A runner event as a sentence for the log (never a Python dict)."""
    match event:
        case Started():
            return f"started {event.protocol} ({fmt_duration(event.duration)} of protocol)"
        case SetupPhase():
            return f"set-up: {event.phase}"
        case Notice():
            return f"NOTE: {event.message}"
        case SegmentStarted():
            return f"segment {event.index}: {event.name}"
        case Paused():
            return f"paused before segment {event.segment}"
        case Resumed():
            return f"resumed with segment {event.segment}"
        case ContactFound():
            return f"contact found at {1e3 * event.position:.4f} mm (cycle {event.cycle})"
        case LimitTrip():
            return f"LIMIT TRIPPED: {event.message}"
        case Failure():
            return f"ERROR: {event.message}"
        case SafeStateStarted():
            return "going to the safe state"
        case Finished():
            return f"finished: {event.status}" + (f" — {event.reason}" if event.reason else "")
        case Progress():
            return (f"{event.segment}: {100 * event.fraction:.1f} % "
                    f"({fmt_duration(event.elapsed)} of protocol)")
    return event.kind


@dataclass
class RunModel:
    """State of the current (or last) run; see the module docstring.

    Attributes:
        name: one of :data:`STATES`.
        status, reason: how the run ended (``finished``), else None / "".
        protocol, duration: protocol name and its planned rig time (s).
        roles: device roles of the rig (the safe-state text names only these).
        speed: simulation speed (``math.inf``: as fast as possible; 1.0 for hardware).
        elapsed: rig time of protocol run so far (s), paused time excluded.
        segment: name of the current segment ("" before the first).
        setup_phase: the set-up step in progress (referencing, tare, contact search...).
        banner: the red message (limit, error, emergency stop) or "".
        eta: wall s left (None while unknown or when not running).
        t_origin: rig time of the protocol's first segment (the log's and plots' zero).
        pauses: each pause as (rig time paused, rig time resumed or None while paused).
        version: incremented on every change (widgets render when it moved).
    """

    name: str = "idle"
    status: str | None = None
    reason: str = ""
    protocol: str = ""
    duration: float = 0.0
    roles: tuple[str, ...] = ()
    speed: float = 1.0
    elapsed: float = 0.0
    segment: str = ""
    setup_phase: str = ""
    banner: str = ""
    eta: float | None = None
    t_origin: float | None = None
    emergency: bool = False
    version: int = 0
    paused_total: float = 0.0
    pauses: tuple[tuple[float, float | None], ...] = ()
    _paused_at: float | None = field(default=None, repr=False)
    _eta: EtaEstimator | None = field(default=None, repr=False)

    # ------------------------------------------------------------------ derived
    @property
    def active(self) -> bool:
        """True while a run owns the rig."""
        return self.name in ACTIVE

    @property
    def fraction(self) -> float:
        """Progress of the protocol, 0..1 (frozen while paused)."""
        if self.name == "finished" and self.status == "completed":
            return 1.0
        if self.duration <= 0:
            return 0.0
        return min(max(self.elapsed / self.duration, 0.0), 1.0)

    @property
    def rig_time_left(self) -> float:
        """Rig time of protocol still to run (s)."""
        return max(0.0, self.duration - self.elapsed) if self.duration else 0.0

    def state_text(self) -> str:
        """The state as the run panel shows it."""
        if self.name == "idle":
            return "idle"
        if self.name == "set-up":
            return "set-up" + (f": {self.setup_phase}" if self.setup_phase else "")
        if self.name == "pausing":
            return "pausing at the end of the segment…"
        if self.name == "aborting":
            return "aborting: going to the safe state…"
        if self.name == "safe state":
            return "stopping: going to the safe state…"
        if self.name == "finished":
            return f"finished: {self.status}" + (f" ({self.reason})" if self.reason else "")
        return self.name

    def segment_text(self) -> str:
        """The segment line: the current segment, or what a pause waits before."""
        if self.name == "paused":
            return f"paused before segment {self.segment}"
        return f"segment: {self.segment}" if self.segment else "—"

    def eta_text(self) -> str:
        """The ETA line; "—" whenever no run is going (no stale ETA after a run)."""
        if self.name not in ("running", "pausing", "paused", "set-up") or not self.duration:
            return "—"
        when = "paused" if self.name == "paused" else f"ETA {fmt_duration(self.eta)}"
        return f"{when}  (rig time left {fmt_duration(self.rig_time_left)})"

    # ------------------------------------------------------------------ requests (GUI)
    def begin(self, protocol: str, duration: float, roles: Iterable[str], speed: float) -> None:
        """A new run was started: everything of the previous one is forgotten."""
        fresh = RunModel(name="set-up", protocol=protocol, duration=float(duration),
                         roles=tuple(roles), speed=float(speed), version=self.version + 1)
        vars(self).update(vars(fresh))
        self._eta = EtaEstimator(self.duration)

    def reset(self) -> None:
        """Back to idle with nothing of the last run (another rig is shown)."""
        vars(self).update(vars(RunModel(version=self.version + 1)))

    def request_pause(self) -> None:
        """Pause pressed: the runner pauses at the next segment boundary."""
        if self.name in ("running", "set-up"):
            self._set("pausing")

    def request_resume(self) -> None:
        """Resume pressed (also cancels a pause not reached yet)."""
        if self.name in ("pausing", "paused"):
            self._set("running")

    def request_abort(self, emergency: bool = False) -> None:
        """Abort (or EMERGENCY STOP) pressed during a run."""
        if not self.active:
            return
        self.emergency = self.emergency or emergency
        if emergency:
            self.banner = (f"EMERGENCY STOP: going to the safe state "
                           f"({safe_state_text(self.roles)})")
        self._set("aborting")

    def set_speed(self, speed: float) -> None:
        """The simulation speed changed: the ETA's rate history restarts."""
        self.speed = float(speed)
        if self._eta is not None:
            self._eta.reset()
        self.version += 1

    def thread_ended(self, error: BaseException | None = None) -> None:
        """The run ended (after its last event); ``error`` kept it from starting."""
        if error is not None:
            self.status, self.reason = "failed", f"{type(error).__name__}: {error}"
            self.banner = f"the run could not start: {self.reason}"
        if self.name != "finished":
            self.name = "finished"
            self.status = self.status or "interrupted"
        self.eta = None
        self.version += 1

    def engine_lost(self, message: str) -> None:
        """The process running the engine died during the run: the run failed and nothing
        about its safe state is known (the banner says to check the rig)."""
        self.status, self.reason = "failed", message
        self.banner = f"RIG PROCESS LOST: {message}"
        self.name = "finished"
        self.eta = None
        self.version += 1

    # ------------------------------------------------------------------ runner events
    def on_event(self, event: Event, wall: float | None = None) -> str:
        """Fold one runner event in (in order); returns its log line."""
        t = float(event.t)
        match event:
            case SetupPhase():
                self.setup_phase = event.phase
            case SegmentStarted():
                if self.t_origin is None:
                    self.t_origin = t
                self.segment = event.name
                if self.name in ("set-up", "paused"):
                    self._set("running")
            case Progress():
                self._progress(event, wall)
            case Paused():
                self._paused_at = t
                self.pauses = (*self.pauses, (t, None))
                self.segment = event.segment or self.segment
                if self.name in ("pausing", "running"):
                    self._set("paused")
                self.eta = None
            case Resumed():
                if self._paused_at is not None:
                    self.paused_total += t - self._paused_at
                    self._paused_at = None
                if self.pauses and self.pauses[-1][1] is None:
                    self.pauses = (*self.pauses[:-1], (self.pauses[-1][0], t))
                if self._eta is not None:
                    self._eta.reset()
                if self.name in ("paused", "pausing"):
                    self._set("running")
            case LimitTrip() | Failure():
                what = "LIMIT TRIPPED" if isinstance(event, LimitTrip) else "RUN STOPPED"
                self.banner = (f"{what}: {event.message} — going to the safe state "
                               f"({safe_state_text(self.roles)}); the data are kept")
                self._set("safe state")
            case Finished():
                self.status = str(event.status)
                self.reason = event.reason
                self.eta = None
                if self.emergency:
                    self.banner = (f"EMERGENCY STOP: the rig is in the safe state "
                                   f"({safe_state_text(self.roles)}); the data are kept")
                elif self.name == "safe state" and self.banner:
                    self.banner = self.banner.replace("going to the safe state",
                                                      "the rig is in the safe state")
                self._set("finished")
        self.version += 1
        return self.log_line(event)

    def log_line(self, event: Event) -> str:
        """``HH:MM:SS  +rig s  sentence``: wall clock, rig time since the protocol started
        (blank before it), then :func:`event_text`."""
        clock = time.strftime("%H:%M:%S")
        since = (f"+{float(event.t) - self.t_origin:9.1f} s" if self.t_origin is not None
                 else " " * 12)
        return f"{clock}  {since}  {event_text(event)}"

    def _progress(self, event: Progress, wall: float | None) -> None:
        if self.name == "paused" or self._paused_at is not None:
            return  # frozen: the rig keeps time while paused, the protocol does not
        self.elapsed = float(event.elapsed) - self.paused_total
        if self._eta is not None and self.name in ("running", "pausing"):
            self.eta = self._eta.update(self.fraction, self.speed, wall)

    def _set(self, name: str) -> None:
        if name not in STATES:
            raise ValueError(f"unknown run state {name!r}")
        self.name = name
        self.version += 1
