"""The data recorder of a PI GCS 2.0 controller (C-863, MS249E pp. 145-157 and 185): what the
driver asks it to record and how its ``DRR?`` reply (a GCS array: ``# key = value`` header
lines up to ``# END_HEADER``, then one line of space-separated numbers per point) is read.

Pure functions and data, no I/O; :class:`drivers.pi_c863.C863Stage` sends the commands.
Every malformed reply raises :class:`~drivers.errors.ReplyError`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ReplyError

#: s: the C-863's servo cycle; the record rate (``RTR``) counts in these (MS249E)
SERVO_CYCLE = 50e-6
#: points one record table holds (MS249E; the ``HDR?`` additional information says so too)
TABLE_POINTS = 1024
#: record options (``DRC``): commanded position, current position, position error (all of
#: axis 1, mm), commanded velocity (mm/s), control value (controller units)
COMMANDED_POSITION, CURRENT_POSITION, POSITION_ERROR = 1, 2, 3
COMMANDED_VELOCITY, CONTROL_VALUE = 70, 73
#: options whose values are lengths (mm) or velocities (mm/s): converted to m, m/s
LENGTH_OPTIONS = frozenset({COMMANDED_POSITION, CURRENT_POSITION, POSITION_ERROR,
                            COMMANDED_VELOCITY, 71, 72})
#: ``DRT`` trigger source: any command that changes the target position (MOV, MVR, ...)
TRIGGER_ON_MOVE = 1


def record_rate(duration: float, points: int = TABLE_POINTS,
                cycle: float = SERVO_CYCLE) -> int:
    """The smallest record rate (``RTR``, servo cycles per point) at which ``points`` points
    cover ``duration`` s. Raises ValueError for a duration that is not finite and > 0."""
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"recording duration must be > 0 s, got {duration!r}")
    return max(1, math.ceil(duration / (points * cycle)))


@dataclass(frozen=True)
class Recording:
    """One recording read back: ``sample_time`` s between points; ``values`` record option
    → array of the points (positions in m and velocities in m/s in the interface's sign
    convention, other options as the controller gives them); ``times`` s from the trigger."""

    sample_time: float
    values: dict[int, np.ndarray]

    @property
    def points(self) -> int:
        return len(next(iter(self.values.values()))) if self.values else 0

    @property
    def times(self) -> np.ndarray:
        return self.sample_time * np.arange(self.points)


def parse_drr(lines: list[str], columns: int) -> tuple[dict[str, str], np.ndarray]:
    """The header (key → text) and the data (shape (points, columns)) of a ``DRR?`` reply's
    lines. Raises ReplyError: no ``# END_HEADER``, a data line that is not ``columns``
    numbers, or a header ``NDATA``/``DIM`` that disagrees with the data."""
    try:
        end = next(i for i, line in enumerate(lines)
                   if line.strip().upper() == "# END_HEADER")
    except StopIteration:
        raise ReplyError(f"DRR? reply without '# END_HEADER' ({len(lines)} lines)") from None
    header = {}
    for line in lines[:end]:
        key, sep, value = line.lstrip("#").partition("=")
        if sep:
            header[key.strip().upper()] = value.strip()
    rows = []
    for line in lines[end + 1:]:
        fields = line.split()
        if len(fields) != columns:
            raise ReplyError(f"DRR? data line {line[:80]!r} has {len(fields)} values, "
                                f"expected {columns}")
        try:
            rows.append([float(x) for x in fields])
        except ValueError:
            raise ReplyError(f"DRR? data line {line[:80]!r} is not numbers") from None
    data = np.array(rows, dtype=float).reshape(len(rows), columns)
    if not np.all(np.isfinite(data)):
        raise ReplyError("DRR? data holds a non-finite value")
    for key, want in (("NDATA", len(rows)), ("DIM", columns)):
        if key in header and header[key] != str(want):
            raise ReplyError(f"DRR? header says {key} = {header[key]}, the reply holds "
                                f"{want}")
    return header, data


def sample_time_of(header: dict[str, str]) -> float:
    """``SAMPLE_TIME`` (s) of a ``DRR?`` header; ReplyError when absent or not > 0."""
    try:
        dt = float(header["SAMPLE_TIME"])
    except (KeyError, ValueError):
        raise ReplyError(f"DRR? header without a valid SAMPLE_TIME: {header}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise ReplyError(f"DRR? header SAMPLE_TIME {dt} is not > 0")
    return dt


@dataclass(frozen=True)
class MoveResponse:
    """How a recorded move went (SI): the largest following error while the profile moved
    (m), when the profile ended (s from the trigger), and how long after that the stage
    stayed within ``window`` (m) of the profile's end for good (None: not within the
    recording)."""

    following_error_max: float
    profile_end: float
    settling_time: float | None
    window: float


def move_response(rec: Recording, window: float) -> MoveResponse:
    """Following error and settling of a move recorded with options 1, 2 and 3 (commanded
    position, current position, position error). Raises ValueError when one is missing or
    the recording is empty."""
    missing = {COMMANDED_POSITION, CURRENT_POSITION, POSITION_ERROR} - set(rec.values)
    if missing or rec.points == 0:
        raise ValueError(f"a move response needs recorded options 1, 2, 3 (missing "
                         f"{sorted(missing)}, {rec.points} points)")
    cmd = rec.values[COMMANDED_POSITION]
    real = rec.values[CURRENT_POSITION]
    err = rec.values[POSITION_ERROR]
    final = cmd[-1]
    still = np.abs(cmd - final) <= 1e-12 + 1e-9 * abs(final)
    moving = np.flatnonzero(~still)
    i_end = int(moving[-1]) + 1 if moving.size else 0      # first point of the final rest
    following = float(np.max(np.abs(err[:i_end + 1])))
    outside = np.flatnonzero(np.abs(real - final) > window)
    settled_from = int(outside[-1]) + 1 if outside.size else 0
    settling = None if settled_from >= rec.points else max(
        0.0, (settled_from - i_end) * rec.sample_time)
    return MoveResponse(following, i_end * rec.sample_time, settling, window)
