"""Strain from a particle-tracking CSV file written live by an external tracker (2D rig).

File format (wide CSV, one row per camera frame, UTF-8, ``,``-separated)::

    # softrig tracking v1          <- optional comment lines start with '#', anywhere
    frame,time,x_0,x_1,x_2
    0,1718000000.000,812.4,640.1,455.0
    1,1718000000.100,812.1,639.8,454.9
    ...

* ``frame``: integer frame number, strictly increasing.
* ``time``: the frame's capture time in s, strictly increasing; ``time_base`` says what it is:
  ``"unix"`` (default): Unix epoch seconds (``time.time()`` on this computer); ``"relative"``:
  seconds on the tracker's own clock (only differences are used). Optional: without a ``time``
  column, frame times are ``frame / frame_rate``, treated as ``"relative"``.
* ``x_0 … x_{N-1}``: position of particle i along the compression axis, any length unit (pixels
  or m: only ratios enter ε_g), one column per particle, numbered from 0 without gaps. The
  distance from the membrane is ``d_i = direction · (x_i − origin)`` and must be > 0. A particle
  that is lost in a frame has an empty cell (or ``nan``); ε_g of that frame is then the mean over
  the particles present in both that frame and the reference frame (at least ``min_particles``).
  Other columns (e.g. ``y_0``) are ignored.

Strain: ε_g(t) = (1/N) Σ_i −ln(d_i(t) / d_i(0)) (:func:`drivers.interfaces.global_strain`),
positive in compression, with the reference d_i(0) = the first data row of the file (or the
row whose frame is ``reference_frame``).

Live tailing: the file is read incrementally from where the last read stopped; only complete
lines (ending in a newline) are used, a half-written last line waits for the next read. The file
may not exist yet at ``start()`` (the tracker starts later). By default ``read()`` delivers the
frames appended after ``start()`` (``replay = true`` delivers the whole file from its first
frame — for re-analysing a finished file). A file that vanishes, shrinks or is replaced while
being read is ConnectionLost; a malformed row is a ReplyError naming the line (the good frames
before it are delivered first; the error then repeats on every read until ``start()``).

Times on the rig clock: ``"unix"`` frame times are mapped with the offset rig clock − Unix time
measured at ``start()`` (exact to the Unix clock's accuracy when the tracker runs on this
computer). ``"relative"`` times are anchored so that the first frame read after ``start()``
gets the rig time at which it was read (so they lag the true capture time by the tracker's and
the file's latency, typically one frame).

Waiting (``read``) polls the file on the rig clock every ``poll`` s.
"""
from __future__ import annotations

import math
import os
import re
import time
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from core import settings as kinds
from core.settings import Setting

from .clock import Clock
from .errors import ConnectionLost, DeviceNotAvailable, DeviceTimeout, NotReady, ReplyError
from .interfaces import DeviceInfo, SampleBlock, StrainSensor, global_strain
from .rig import RigContext

_XCOL = re.compile(r"^x_(\d+)$")


class TrackingFileStrainSensor(StrainSensor):
    """``StrainSensor`` reading a live particle-tracking CSV (format: module docstring).

    Args:
        name: device name (rig role).
        clock: the rig clock.
        path: the CSV file (may not exist yet; its directory must).
        frame_rate: nominal camera frame rate in Hz (``rate``; frame times when there is no
            ``time`` column). Default 10.
        time_base: ``"unix"`` (default) or ``"relative"`` (see the module docstring).
        origin: membrane position in the file's length unit (default 0).
        direction: +1 (default) if positions grow away from the membrane, −1 otherwise.
        reference_frame: frame number of the reference positions (default: the first row).
        replay: deliver the frames already in the file at ``start()`` too (default False).
        min_particles: fewest particles a frame must have to give a strain (default 1).
        poll: polling interval on the rig clock while waiting, s (default 0.02).
    """

    def __init__(self, name: str, *, clock: Clock, path: str, frame_rate: float = 10.0,
                 time_base: str = "unix", origin: float = 0.0, direction: int = 1,
                 reference_frame: int | None = None, replay: bool = False,
                 min_particles: int = 1, poll: float = 0.02,
                 measurable_range: tuple[float, float] = (-0.1, 0.5)):
        self.name = name
        lo, hi = (float(v) for v in measurable_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"{name}: measurable_range must be [low, high] with low < high, "
                             f"got {measurable_range!r}")
        self._field = (lo, hi)
        self._clock = clock
        self._path = Path(path).expanduser()
        self._frame_rate = float(frame_rate)
        if not (math.isfinite(self._frame_rate) and self._frame_rate > 0):
            raise ValueError(f"{name}: frame_rate must be > 0 Hz, got {frame_rate!r}")
        if time_base not in ("unix", "relative"):
            raise ValueError(f"{name}: time_base must be 'unix' or 'relative', got {time_base!r}")
        self._time_base = time_base
        self._origin = float(origin)
        if direction not in (1, -1):
            raise ValueError(f"{name}: direction must be 1 or -1, got {direction!r}")
        self._direction = int(direction)
        self._reference_frame = None if reference_frame is None else int(reference_frame)
        self._replay = bool(replay)
        if int(min_particles) < 1:
            raise ValueError(f"{name}: min_particles must be >= 1")
        self._min_particles = int(min_particles)
        self._poll = float(poll)
        if not self._poll > 0:
            raise ValueError(f"{name}: poll must be > 0 s")
        self._connected = False
        self._running = False
        self._reset_file_state()

    def _reset_file_state(self) -> None:
        self._fh: BinaryIO | None = None
        self._pos = 0               # bytes consumed (complete lines only)
        self._line_no = 0
        self._columns: list[str] | None = None
        self._i_frame = 0                        # column indices, set with _columns
        self._i_time: int | None = None
        self._i_x: list[int] = []
        self._x0: np.ndarray | None = None
        self._last_frame: int | None = None
        self._last_time = -math.inf
        self._deliver_from: int | None = None    # first frame number to deliver
        self._anchor: float | None = None        # rig − file time offset
        self._last_t = -math.inf
        self._failure: ReplyError | None = None

    # ------------------------------------------------------------------ life cycle
    @property
    def rate(self) -> float:
        return self._frame_rate

    @property
    def measurable_range(self) -> tuple[float, float]:
        """The global strains the tracking can follow (setting ``measurable_range``)."""
        return self._field

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def path(self) -> Path:
        return self._path

    @property
    def n_particles(self) -> int | None:
        """Particles per frame (from the header), None before the header was read."""
        return len(self._i_x) if self._columns is not None else None

    def connect(self) -> DeviceInfo:
        """Check the file's directory exists; read the header if the file is there. Returns
        DeviceInfo: model "particle-tracking file", serial = path, extra = path, exists,
        particles (N or None), frames_in_file, frame_rate_Hz, time_base. Raises
        DeviceNotAvailable when the directory does not exist, ReplyError for a malformed
        header."""
        if not self._path.parent.is_dir():
            raise DeviceNotAvailable(f"directory of the tracking file {self._path} does not "
                                     f"exist", device=self.name)
        self._reset_file_state()
        frames = None
        if self._path.exists():
            frames = 0
            with open(self._path, "rb") as fh:
                for raw in fh:
                    line = raw.decode("utf-8", "replace").strip()
                    if not line or line.startswith("#"):
                        continue
                    if self._columns is None:
                        self._parse_header(line, 1)
                    else:
                        frames += 1
        self._connected = True
        return DeviceInfo(name=self.name, model="particle-tracking file", serial=str(self._path),
                          extra={"path": str(self._path), "exists": self._path.exists(),
                                 "particles": self.n_particles, "frames_in_file": frames,
                                 "frame_rate_Hz": self._frame_rate,
                                 "time_base": self._time_base})

    def close(self) -> None:
        self.stop()
        self._connected = False

    def start(self) -> None:
        """Start tailing. Frames already in the file are skipped unless ``replay``; the
        reference positions are still taken from the file's first row (or reference_frame)."""
        if not self._connected:
            raise NotReady("start() before connect()", device=self.name)
        if self._running:
            raise NotReady("already running", device=self.name)
        self._reset_file_state()
        self._running = True
        self._unix_offset = self._clock.now() - time.time()
        self._skip_existing = not self._replay
        self._open_if_there()
        if self._skip_existing:
            # consume what is already there: header, reference row, old frames
            self._collect()
            self._skip_existing = False

    def stop(self) -> None:
        self._running = False
        if self._fh is not None:
            try:
                self._fh.close()
            finally:
                self._fh = None

    # ------------------------------------------------------------------ reading
    def read(self, timeout: float = 10.0) -> SampleBlock:
        """All complete frames appended since the last read (at least one), waiting up to
        ``timeout`` s on the rig clock. ``values`` (= ``raw``) is ε_g, ``t`` the frames' rig
        times. Raises NotReady (not started), DeviceTimeout (no new frame), ReplyError
        (malformed file), ConnectionLost (file vanished or shrank)."""
        if not self._running:
            raise NotReady("read() while not started", device=self.name)
        deadline = self._clock.now() + timeout
        while True:
            t, eps = self._collect()
            if t.size:
                return SampleBlock(t=t, values=eps, raw=eps.copy())
            if self._clock.now() >= deadline:
                state = ("does not exist yet" if self._fh is None
                         else "got no new complete frame")
                raise DeviceTimeout(f"tracking file {self._path} {state} within {timeout} s",
                                    device=self.name)
            self._clock.sleep(self._poll)

    def _open_if_there(self) -> BinaryIO | None:
        """The open tracking file, opened now if it appeared; None while it does not exist."""
        if self._fh is None:
            try:
                self._fh = open(self._path, "rb")
            except FileNotFoundError:
                return None
            except OSError as exc:
                raise ConnectionLost(f"cannot open {self._path}: {exc}",
                                     device=self.name) from exc
        return self._fh

    def _collect(self) -> tuple[np.ndarray, np.ndarray]:
        """Parse the new complete lines → (t, ε_g) of the deliverable frames."""
        if self._failure is not None:
            raise self._failure
        fh = self._open_if_there()
        if fh is None:
            return np.empty(0), np.empty(0)
        try:
            size = os.fstat(fh.fileno()).st_size
            on_disk = os.stat(self._path)
        except FileNotFoundError:
            raise ConnectionLost(f"tracking file {self._path} vanished", device=self.name) \
                from None
        if size < self._pos or \
                on_disk.st_ino != os.fstat(fh.fileno()).st_ino:
            raise ConnectionLost(f"tracking file {self._path} was truncated or replaced while "
                                 f"being read", device=self.name)
        fh.seek(self._pos)
        data = fh.read()
        cut = data.rfind(b"\n") + 1      # an incomplete last line is read again next time
        complete = data[:cut]
        self._pos += cut
        times, rows = [], []
        read_time = self._clock.now()
        try:
            for raw in complete.split(b"\n")[:-1]:
                self._line_no += 1
                line = raw.decode("utf-8", "replace").strip()
                if not line or line.startswith("#"):
                    continue
                if self._columns is None:
                    self._parse_header(line, self._line_no)
                    continue
                frame, ftime, x = self._parse_row(line, self._line_no)
                if self._x0 is None and (self._reference_frame is None
                                         or frame == self._reference_frame):
                    self._set_reference(x, self._line_no)
                if self._skip_existing:
                    continue
                if self._x0 is None:
                    raise ReplyError(f"{self._path}:{self._line_no}: reference frame "
                                        f"{self._reference_frame} not found before frame "
                                        f"{frame}", device=self.name)
                eps = self._strain(self._direction * (x[None, :] - self._origin), self._x0,
                                   [frame])
                times.append(ftime)
                rows.append(eps[0])
        except ReplyError as exc:
            self._failure = exc              # sticky; deliver the good frames first
            if not rows:
                raise
        if not rows:
            return np.empty(0), np.empty(0)
        t = self._rig_times(np.array(times), read_time)
        return t, np.array(rows)

    def _parse_header(self, line: str, line_no: int) -> None:
        cols = [c.strip() for c in line.split(",")]
        if "frame" not in cols:
            raise ReplyError(f"{self._path}:{line_no}: header must contain a 'frame' column, "
                                f"got {line!r}", device=self.name)
        xs = {int(m.group(1)): i for i, c in enumerate(cols) if (m := _XCOL.match(c))}
        if not xs or sorted(xs) != list(range(len(xs))):
            raise ReplyError(f"{self._path}:{line_no}: header needs particle columns x_0 … "
                                f"x_(N-1) without gaps, got {line!r}", device=self.name)
        self._columns = cols
        self._i_frame = cols.index("frame")
        self._i_time = cols.index("time") if "time" in cols else None
        self._i_x = [xs[i] for i in range(len(xs))]

    def _parse_row(self, line: str, line_no: int) -> tuple[int, float, np.ndarray]:
        columns = self._columns
        assert columns is not None, "rows are parsed after the header"
        cells = line.split(",")
        if len(cells) != len(columns):
            raise ReplyError(f"{self._path}:{line_no}: {len(cells)} fields, header has "
                                f"{len(columns)}", device=self.name)
        try:
            frame = int(cells[self._i_frame])
            if self._i_time is not None:
                ftime = float(cells[self._i_time])
            else:
                ftime = frame / self._frame_rate
            x = np.array([float(cells[i]) if cells[i].strip() else math.nan
                          for i in self._i_x])
        except ValueError as exc:
            raise ReplyError(f"{self._path}:{line_no}: malformed row ({exc})",
                                device=self.name) from None
        if self._last_frame is not None and frame <= self._last_frame:
            raise ReplyError(f"{self._path}:{line_no}: frame {frame} not after frame "
                                f"{self._last_frame}", device=self.name)
        if not math.isfinite(ftime) or ftime <= self._last_time:
            raise ReplyError(f"{self._path}:{line_no}: frame time {ftime} not after "
                                f"{self._last_time}", device=self.name)
        self._last_frame, self._last_time = frame, ftime
        return frame, ftime, x

    def _set_reference(self, x: np.ndarray, line_no: int) -> None:
        d0 = self._direction * (x - self._origin)
        ok = np.isfinite(d0)
        if np.any(d0[ok] <= 0):
            raise ReplyError(f"{self._path}:{line_no}: reference positions must lie on the "
                                f"positive side of the membrane (origin {self._origin}, direction "
                                f"{self._direction})", device=self.name)
        if np.count_nonzero(ok) < self._min_particles:
            raise ReplyError(f"{self._path}:{line_no}: reference frame has fewer than "
                                f"{self._min_particles} particles", device=self.name)
        self._x0 = d0

    def _strain(self, d: np.ndarray, d0: np.ndarray, frames: list[int]) -> np.ndarray:
        """ε_g of each row of distances ``d`` (frames × particles, m) against the reference
        distances ``d0`` (particles,); frames with too few tracked particles raise."""
        present = np.isfinite(d) & np.isfinite(d0)[None, :]
        eps = np.empty(d.shape[0])
        try:
            full = np.all(present, axis=1)
            if np.any(full):
                eps[full] = global_strain(d[full], d0)
            for i in np.flatnonzero(~full):
                m = present[i]
                if np.count_nonzero(m) < self._min_particles:
                    raise ReplyError(f"{self._path}: frame {frames[i]} has "
                                        f"{np.count_nonzero(m)} tracked particles, fewer than "
                                        f"{self._min_particles}", device=self.name)
                eps[i] = global_strain(d[i, m], d0[m])
        except ValueError as exc:      # non-positive distance from the membrane
            raise ReplyError(f"{self._path}: {exc}", device=self.name) from None
        return eps

    def _rig_times(self, ftimes: np.ndarray, read_time: float) -> np.ndarray:
        if self._time_base == "unix" and self._i_time is not None:
            t = ftimes + self._unix_offset
        else:
            if self._anchor is None:
                self._anchor = read_time - ftimes[0]
            t = ftimes + self._anchor
        if t[0] <= self._last_t:          # keep blocks strictly increasing across reads
            raise ReplyError(f"{self._path}: frame times go backwards", device=self.name)
        self._last_t = float(t[-1])
        return t


#: rig-file settings of the ``tracking_file`` back-end
SETTINGS: dict[str, Setting] = {
    "path": Setting(kinds.text, "tracking CSV written by the particle tracker", required=True),
    "frame_rate": Setting(kinds.positive("frequency"), "camera frame rate, Hz"),
    "time_base": Setting(kinds.choice("unix", "relative"), "'unix' or 'relative' time column"),
    "origin": Setting(kinds.quantity("number"), "membrane position, file length unit"),
    "direction": Setting(kinds.choice(1, -1), "+1: positions grow away from the membrane"),
    "reference_frame": Setting(kinds.whole(0), "frame whose positions define zero strain"),
    "replay": Setting(kinds.boolean, "replay a finished file at its frame rate"),
    "min_particles": Setting(kinds.whole(1), "fewest particles per frame"),
    "poll": Setting(kinds.positive("time"), "file poll interval, s"),
    "measurable_range": Setting(kinds.window("strain"), "strains the tracking can follow "
                                                  "[low, high] (the camera's field)"),
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> TrackingFileStrainSensor:
    """Rig builder: ``[devices.strain] backend = "tracking_file"`` with the constructor's keyword
    settings (``path`` required; ``~`` is expanded, a relative path is relative to the working
    directory)."""
    if "path" not in settings:
        raise TypeError("missing required setting 'path' (the tracking CSV file)")
    return TrackingFileStrainSensor(name, clock=ctx.clock, **settings)
