"""The C-863's data recorder as a state machine without I/O, written from PI's manual MS249E
(data recorder commands ``DRC``, ``DRT``, ``RTR``, ``DRL?``, ``DRR?``, ``HDR?``: pp. 145-157
and 185; settings in volatile memory only: p. 75) and ``HARDWARE.md``: 4 record tables of
1024 points each, one point every ``RTR`` servo cycles of 50 µs, by default table 1 the
commanded position, 2 the current position, 3 the position error, 4 the control value of
axis 1.

The recorder only keeps time and values; the model (:mod:`sim_hardware.c863_model`) checks
the command arguments, tells it when a trigger event happens and gives it the values to
record (:meth:`DataRecorder.sample_until`). Choices the documents leave open are marked
*unconfirmed*: one recording for all tables, started by the trigger set last (``DRT 0`` or
``DRT <table>``); a new trigger event starts a new recording; a recording stops when the
tables are full; ``DRC``/``RTR`` end the recording in progress.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

SERVO_CYCLE = 50e-6     # s (HARDWARE.md: servo cycle 50 µs)
TABLES = 4
POINTS = 1024           # per table (PIPython's table for the C-863.11/.12 says the same)
DEFAULT_RATE = 10       # servo cycles per point

#: record options (``DRC`` / ``HDR?``) the emulator can record: id → HDR? text. MS249E's
#: wording of the HDR? lines is *unconfirmed*.
RECORD_OPTIONS: dict[int, str] = {
    0: "Nothing is recorded",
    1: "Commanded Position of Axis",
    2: "Real Position of Axis",
    3: "Position Error of Axis",
    70: "Commanded Velocity of Axis",
    71: "Commanded Acceleration of Axis",
    72: "Real Velocity of Axis",
    73: "Control Value of Axis",
}
DEFAULT_OPTIONS = (1, 2, 3, 73)

#: trigger sources (``DRT`` / ``HDR?``): id → HDR? text
TRIGGER_DEFAULT, TRIGGER_POSITION_COMMAND, TRIGGER_NEXT_COMMAND = 0, 1, 2
TRIGGER_OPTIONS: dict[int, str] = {
    TRIGGER_DEFAULT: "Default setting: data recording is triggered with STE",
    TRIGGER_POSITION_COMMAND: "Any command changing position (MOV, MVR, STE)",
    TRIGGER_NEXT_COMMAND: "Next command, resets trigger after execution",
}


@dataclass
class DataRecorder:
    """Record tables 1..:data:`TABLES`, each (source axis, option), and the recording."""

    config: list[tuple[str, int]] = field(
        default_factory=lambda: [("1", o) for o in DEFAULT_OPTIONS])
    rate: int = DEFAULT_RATE
    trigger: tuple[int, str] = (TRIGGER_DEFAULT, "0")
    #: clock time of point 1 of the last recording, None before the first trigger
    t0: float | None = None
    #: True while points are being recorded (from a trigger until full or stopped)
    recording: bool = False
    #: recorded points: one tuple per point, one value per table (None = not recorded)
    points: list[tuple[float | None, ...]] = field(default_factory=list)

    @property
    def sample_time(self) -> float:
        """s between two points."""
        return self.rate * SERVO_CYCLE

    def start(self, t: float) -> None:
        """A trigger event at clock time t: a new recording starts (point 1 at t)."""
        self.t0 = t
        self.points = []
        self.recording = True

    def stop(self) -> None:
        """End the recording in progress (its points stay readable)."""
        self.recording = False

    def sample_until(self, t: float, values_at: Callable[[float], dict[int, float]]) -> None:
        """Record every point due by clock time t (values from ``values_at(time)``: record
        option → value), until the tables are full."""
        if not self.recording or self.t0 is None:
            return
        dt = self.sample_time
        while len(self.points) < POINTS:
            tk = self.t0 + len(self.points) * dt
            if tk > t:
                break
            values = values_at(tk)
            self.points.append(tuple(values[opt] if opt else None for _, opt in self.config))
        if len(self.points) >= POINTS:
            self.recording = False
