"""The run-folder format and its one reader: checks what it reads, reads in bounded memory.

A run folder holds ``metadata.json`` (strict JSON) and ``data.bin`` (a 1024-byte ASCII header
then little-endian float64 records); ``docs/run-format.md`` documents both. Every command
that reads run folders (``fit``, ``analyze``, ``export``, ``rerun``, the run figure and the
GUI's history) goes through :func:`open_run`, which checks:

* metadata.json is valid JSON (non-standard ``NaN``/``Infinity`` of older files are read as
  NaN, with a warning), an object with the expected keys;
* data.bin's header: magic line, JSON with consistent ``columns``/``units``, dtype ``<f8``,
  header size, format version not newer than this reader;
* the number of whole records against the ``rows`` metadata records (a truncated file is
  reported with both counts) and a partial trailing record (dropped, reported);
* NaN/±inf counted per column, during whichever full pass the command makes anyway;
* the status: anything but ``completed`` gives a warning naming the status and the reason.

Damage that leaves nothing to read is a :class:`RunFileError` naming the file; the rest ends
up in :attr:`RunFile.warnings`, which the commands print and write into their outputs.

Data are read in chunks of whole records into two reused buffers (:meth:`RunFile.scan`; the
next chunk is read by a helper thread while the caller works on this one), so the working set
is bounded whatever the run's length; :meth:`RunFile.reduce` gives block means,
minima and maxima of every column in one pass (fits, analyses, figures, the GUI's history).
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HEADER_SIZE = 1024
MAGIC = "SOFTRIG-F64"
#: Version of data.bin's layout written by this softrig (header key ``format_version``).
#: Files without the key are version 0 (the same layout, written before versions existed).
FORMAT_VERSION = 1
FINAL_STATUSES = ("completed", "aborted", "failed")
#: Keys every run's metadata.json holds from the moment the run starts.
REQUIRED_METADATA = ("protocol", "rig", "status")
#: Rows per chunk of a pass over data.bin (8 MB with 9 columns).
CHUNK_BYTES = 8 << 20


class RunFileError(ValueError):
    """A run folder that cannot be read; the message names the file and what is wrong."""


def encode_header(columns: Sequence[str], units: Sequence[str], extra: dict | None = None
                  ) -> bytes:
    """The 1024-byte header of a data.bin with these columns (names, SI units).

    ``extra``: further JSON-able keys (e.g. the acquisition rates). Raises ValueError when the
    header would not fit in 1024 bytes."""
    body = {"format_version": FORMAT_VERSION, "columns": list(columns), "units": list(units),
            "dtype": "<f8", "layout": "row-major records", "header_bytes": HEADER_SIZE,
            **(extra or {})}
    text = f"{MAGIC}\n{json.dumps(body, allow_nan=False)}\n"
    if len(text.encode("ascii")) > HEADER_SIZE - 1:
        raise ValueError(f"data header of {len(text)} bytes exceeds {HEADER_SIZE - 1}: too "
                         "many columns")
    return (text.ljust(HEADER_SIZE - 1) + "\n").encode("ascii")


def decode_header(path: Path, head: bytes) -> dict:
    """Parse and check the header bytes of ``path``; raises RunFileError naming the file."""
    if len(head) < HEADER_SIZE:
        raise RunFileError(f"{path}: {len(head)} bytes, shorter than the {HEADER_SIZE}-byte "
                           "header: not a complete softrig data file")
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError as exc:
        raise RunFileError(f"{path}: header is not ASCII (byte {exc.start}): not a softrig "
                           "data file or a damaged one") from None
    magic, _, rest = text.partition("\n")
    if magic != MAGIC:
        raise RunFileError(f"{path}: not a softrig data file (first line {magic[:20]!r}, "
                           f"expected {MAGIC!r})")
    try:
        header = json.loads(rest.strip())
    except ValueError as exc:
        raise RunFileError(f"{path}: damaged header: its JSON does not parse ({exc})") from None
    if not isinstance(header, dict):
        raise RunFileError(f"{path}: damaged header: JSON is not an object")
    version = header.get("format_version", 0)
    if not isinstance(version, int) or isinstance(version, bool) or version < 0:
        raise RunFileError(f"{path}: damaged header: format_version {version!r}")
    if version > FORMAT_VERSION:
        raise RunFileError(f"{path}: format version {version} is newer than this softrig "
                           f"reads ({FORMAT_VERSION}): update softrig")
    names, units = header.get("columns"), header.get("units")
    if not (isinstance(names, list) and names and all(isinstance(n, str) and n for n in names)):
        raise RunFileError(f"{path}: damaged header: 'columns' must be a non-empty list of "
                           "names")
    if len(set(names)) != len(names):
        raise RunFileError(f"{path}: damaged header: repeated column names")
    if not (isinstance(units, list) and len(units) == len(names)
            and all(isinstance(u, str) for u in units)):
        raise RunFileError(f"{path}: damaged header: 'units' must list one unit per column "
                           f"({len(names)})")
    if header.get("dtype", "<f8") != "<f8":
        raise RunFileError(f"{path}: dtype {header.get('dtype')!r} is not '<f8'")
    if header.get("header_bytes", HEADER_SIZE) != HEADER_SIZE:
        raise RunFileError(f"{path}: header_bytes {header.get('header_bytes')!r} is not "
                           f"{HEADER_SIZE}")
    return header


def _reject_constant(name: str) -> float:
    raise _NonStandard(name)


class _NonStandard(Exception):
    """metadata.json holds NaN/Infinity (older softrig wrote them)."""


def load_metadata(path: Path) -> tuple[dict, list[str]]:
    """metadata.json of a run: (dict, warnings). Raises RunFileError naming the file."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise RunFileError(f"{path.parent} is not a run folder (no metadata.json)") from None
    except OSError as exc:
        raise RunFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    warnings: list[str] = []
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RunFileError(f"{path}: not UTF-8 text (byte {exc.start}): damaged "
                           "metadata") from None
    try:
        try:
            meta = json.loads(text, parse_constant=_reject_constant)
        except _NonStandard:
            meta = json.loads(text)
            warnings.append(f"{path.name} holds NaN/Infinity, which is not JSON (written by "
                            "an older softrig): read as NaN")
    except (ValueError, RecursionError) as exc:
        raise RunFileError(f"{path}: damaged metadata: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise RunFileError(f"{path}: damaged metadata: a JSON {type(meta).__name__}, not an "
                           "object")
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        raise RunFileError(f"{path}: not a softrig run's metadata: missing "
                           f"{', '.join(repr(k) for k in missing)}")
    for key in ("protocol", "rig"):
        if not isinstance(meta[key], dict):
            raise RunFileError(f"{path}: damaged metadata: {key!r} is not an object")
    if not isinstance(meta["status"], str):
        raise RunFileError(f"{path}: damaged metadata: status {meta['status']!r}")
    return meta, warnings


@dataclass
class Reduced:
    """Block statistics of columns: ``mean[name]``, ``first[name]``, ``last[name]`` (the
    first and last value of each block: the time column's span), shape (blocks,); for the
    ``extremes`` columns also ``min[name]``, ``max[name]`` and ``min_first`` (the block's
    minimum came before its maximum);
    ``count``: rows per block (the last block may be shorter); ``block``: rows per block
    (1: nothing was reduced)."""

    block: int
    count: np.ndarray
    mean: dict[str, np.ndarray]
    min: dict[str, np.ndarray]
    max: dict[str, np.ndarray]
    first: dict[str, np.ndarray]
    last: dict[str, np.ndarray]
    min_first: dict[str, np.ndarray]

    def envelope(self, time: str = "time") -> dict[str, np.ndarray]:
        """Min/max decimation for plots: two points per block, at the block's first and last
        time; for every other column the block's extreme that came first, then the other
        (so a line through the points reaches every peak and every dip of the full data).
        Shape (2·blocks,) per column."""
        out = {time: np.column_stack([self.first[time], self.last[time]]).ravel()}
        for name in self.mean:
            if name == time:
                continue
            lo, hi, lo_first = self.min[name], self.max[name], self.min_first[name]
            a, b = np.where(lo_first, lo, hi), np.where(lo_first, hi, lo)
            out[name] = np.column_stack([a, b]).ravel()
        return out


@dataclass
class RunFile:
    """An opened run folder: checked metadata and header, no data loaded.

    Attributes:
        folder: the run folder; ``data_path``: its data.bin.
        metadata: metadata.json as a dict.
        header: data.bin's header (dict).
        columns: column names in record order; ``units``: name → SI unit.
        rows: whole records in data.bin (what every read returns).
        recorded_rows: rows metadata.json records (None while running/interrupted).
        nonfinite: name → count of NaN/±inf values, known after a full :meth:`scan`.
    """

    folder: Path
    metadata: dict
    header: dict
    columns: list[str]
    units: dict[str, str]
    rows: int
    recorded_rows: int | None
    data_path: Path
    _notes: list[str] = field(default_factory=list)
    nonfinite: dict[str, int] | None = None

    @property
    def status(self) -> str:
        """The final status, or "running" when the run never wrote one (cut off by
        ``kill -9``, a crash or a power loss: :class:`protocols.engine.RunStatus`)."""
        status = self.metadata.get("status", "running")
        return status if status in FINAL_STATUSES else "running"

    @property
    def warnings(self) -> list[str]:
        """Everything suspicious found so far (status, counts, non-finite values)."""
        out = list(self._notes)
        if self.nonfinite:
            bad = ", ".join(f"{n} {c}" for n, c in self.nonfinite.items() if c)
            if bad:
                out.append(f"{self.data_path}: NaN/inf values per column: {bad} (of "
                           f"{self.rows} rows)")
        return out

    @property
    def row_bytes(self) -> int:
        return 8 * len(self.columns)

    # ------------------------------------------------------------------ passes over data.bin
    def scan(self, chunk_rows: int | None = None, start: int = 0, stop: int | None = None,
             *, count_nonfinite: bool = True) -> Iterator[tuple[int, np.ndarray]]:
        """(first row index, records) chunks of rows [start, stop), shape (n, ncols), read
        into two reused buffers in turn, the next chunk read by a helper thread while the
        caller works on this one: a chunk is valid until the next one is asked for (copy what
        you keep). A pass over all rows also counts NaN/inf per column (:attr:`nonfinite`)
        unless ``count_nonfinite`` is False (the caller counts them itself).

        ``chunk_rows`` defaults to about 8 MB of records (memory: two chunks). Raises
        RunFileError when data.bin shrank or vanished meanwhile."""
        stop = self.rows if stop is None else min(int(stop), self.rows)
        start = max(0, int(start))
        ncols = len(self.columns)
        chunk = int(chunk_rows or max(1, CHUNK_BYTES // self.row_bytes))
        size = min(chunk, max(stop - start, 1))
        bufs = [np.empty((size, ncols), dtype="<f8") for _ in range(2 if stop - start > size
                                                                    else 1)]
        full = start == 0 and stop == self.rows and count_nonfinite
        counts = np.zeros(ncols, dtype=np.int64)
        try:
            with open(self.data_path, "rb", buffering=0) as fh, \
                    ThreadPoolExecutor(1, thread_name_prefix="runfile-read") as pool:
                fh.seek(HEADER_SIZE + start * self.row_bytes)

                def fill(view: np.ndarray) -> int | None:
                    return fh.readinto(memoryview(view).cast("B"))  # type: ignore[arg-type]

                row, i = start, 0
                n = min(size, stop - row)
                pending = pool.submit(fill, bufs[0][:n]) if row < stop else None
                while pending is not None:
                    view = bufs[i % len(bufs)][:n]
                    got = pending.result()
                    if got is None or got < n * self.row_bytes:
                        raise RunFileError(f"{self.data_path}: ended at row "
                                           f"{row + (got or 0) // self.row_bytes} while reading"
                                           f" {self.rows} rows (file changed while read)")
                    after = min(size, stop - row - n)
                    pending = (pool.submit(fill, bufs[(i + 1) % len(bufs)][:after]) if after
                               else None)
                    if full:
                        with np.errstate(invalid="ignore", over="ignore"):
                            sums = view.sum(axis=0)
                        counts += _nonfinite_counts(view, sums)
                    yield row, view
                    row, n, i = row + n, after, i + 1
        except OSError as exc:
            raise RunFileError(f"{self.data_path}: cannot be read ({exc.strerror or exc})"
                               ) from None
        if full:
            self.nonfinite = dict(zip(self.columns, (int(c) for c in counts)))

    def read(self, columns: Sequence[str] | None = None, start: int = 0,
             stop: int | None = None) -> dict[str, np.ndarray]:
        """Columns (default all) of rows [start, stop) as contiguous arrays. Memory: 8 bytes
        per value returned; use :meth:`reduce` or :meth:`scan` for runs larger than memory."""
        names = self._check_columns(columns)
        stop = self.rows if stop is None else min(int(stop), self.rows)
        n = max(0, stop - max(0, start))
        idx = [self.columns.index(c) for c in names]
        out = {c: np.empty(n) for c in names}
        for row, block in self.scan(start=start, stop=stop):
            i = row - max(0, start)
            for c, j in zip(names, idx):
                out[c][i:i + block.shape[0]] = block[:, j]
        return out

    def reduce(self, max_blocks: int, *, columns: Sequence[str] | None = None,
               extremes: Sequence[str] | None = None) -> Reduced:
        """Block statistics in one pass: blocks of ``k = ceil(rows / max_blocks)`` consecutive
        rows (k = 1 when the run is short: the data themselves). ``columns`` (default all) get
        the block mean, first and last value; ``extremes`` (default: the same columns) also
        min and max. A reduce counts NaN/inf per column (:attr:`nonfinite`); a block holding
        NaN has a NaN mean (min/max: NaN too). Memory: up to 6 arrays of ``max_blocks``
        values per column plus one chunk."""
        if max_blocks < 1:
            raise ValueError(f"max_blocks must be >= 1, got {max_blocks}")
        names = self._check_columns(columns)
        ext = names if extremes is None else self._check_columns(extremes)
        k = max(1, math.ceil(self.rows / max_blocks))
        nblocks = math.ceil(self.rows / k) if self.rows else 0
        mean, first, last = ({c: np.empty(nblocks) for c in names} for _ in range(3))
        stats = {s: {c: np.empty(nblocks) for c in ext} for s in ("min", "max")}
        min_first = {c: np.empty(nblocks, dtype=bool) for c in ext}
        count = np.full(nblocks, k, dtype=np.int64)
        if nblocks:
            count[-1] = self.rows - k * (nblocks - 1)
        chunk = max(k, (CHUNK_BYTES // self.row_bytes) // k * k)
        idx = [self.columns.index(c) for c in names]
        ext_idx = {c: self.columns.index(c) for c in ext}
        counts = np.zeros(len(self.columns), dtype=np.int64)
        for row, block in self.scan(chunk_rows=chunk, count_nonfinite=False):
            b0, n = row // k, block.shape[0]
            sl = slice(b0, b0 + math.ceil(n / k))
            starts = np.arange(0, n, k)
            ends = np.minimum(starts + k, n) - 1
            with np.errstate(invalid="ignore", over="ignore"):
                sums = _block_sums(block, k)                      # (blocks, ncols)
                counts += _nonfinite_counts(block, sums.sum(axis=0))
            means = sums[:, idx] / (ends - starts + 1)[:, None]
            for jj, (c, j) in enumerate(zip(names, idx)):
                mean[c][sl], first[c][sl], last[c][sl] = means[:, jj], block[starts, j], \
                    block[ends, j]
            for c, j in ext_idx.items():
                lo, hi, lo_first = _extremes(block[:, j], k)
                stats["min"][c][sl], stats["max"][c][sl], min_first[c][sl] = lo, hi, lo_first
        self.nonfinite = dict(zip(self.columns, (int(c) for c in counts)))
        return Reduced(block=k, count=count, mean=mean, first=first, last=last,
                       min_first=min_first, **stats)

    def _check_columns(self, columns: Sequence[str] | None) -> list[str]:
        names = list(self.columns if columns is None else columns)
        unknown = [c for c in names if c not in self.columns]
        if unknown:
            raise RunFileError(f"{self.data_path}: no column {', '.join(unknown)} (columns: "
                               f"{', '.join(self.columns)})")
        return names


def _block_sums(block: np.ndarray, k: int) -> np.ndarray:
    """Column sums of every ``k`` consecutive rows of ``block`` (n, ncols), the last block
    possibly shorter: shape (ceil(n / k), ncols). Whole blocks go through one batched
    matrix-vector product (BLAS; some 30 times faster than ``np.add.reduceat`` along the
    rows of a row-major table); NaN and ±inf propagate as in a sum."""
    n, ncols = block.shape
    whole = n // k
    out = np.empty((whole + (n % k > 0), ncols))
    if whole:
        out[:whole] = np.ones(k) @ block[:whole * k].reshape(whole, k, ncols)
    if n % k:
        out[whole] = block[whole * k:].sum(axis=0)
    return out


def _nonfinite_counts(block: np.ndarray, column_sums: np.ndarray) -> np.ndarray:
    """NaN/±inf per column of ``block`` (n, ncols), given its column sums: only columns whose
    sum is not finite are counted element by element."""
    out = np.zeros(block.shape[1], dtype=np.int64)
    for j in np.nonzero(~np.isfinite(column_sums))[0]:
        out[j] = block.shape[0] - np.count_nonzero(np.isfinite(block[:, j]))
    return out


def _extremes(col: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per block of ``k`` consecutive values of ``col`` (the last block may be shorter): min,
    max and whether the (first) minimum comes no later than the (first) maximum."""
    whole = col.shape[0] // k
    parts = [col[:whole * k].reshape(whole, k)] if whole else []
    if col.shape[0] % k:
        parts.append(col[whole * k:][None])
    out = []
    for arr in parts:
        rows = np.arange(arr.shape[0])
        i_lo, i_hi = arr.argmin(axis=1), arr.argmax(axis=1)
        out.append((arr[rows, i_lo], arr[rows, i_hi], i_lo <= i_hi))
    return tuple(np.concatenate(x) for x in zip(*out))  # type: ignore[return-value]


def open_run(folder: str | Path) -> RunFile:
    """Open and check a run folder (also an interrupted one); reads no data.

    Raises RunFileError (a ValueError) naming the file for a folder that is not a run or is
    damaged beyond reading, and naming both lists when metadata.json's columns disagree with
    data.bin's header; everything else is a warning in :attr:`RunFile.warnings`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RunFileError(f"run folder {folder} does not exist" if not folder.exists()
                           else f"{folder} is not a folder")
    metadata, notes = load_metadata(folder / "metadata.json")
    data_path = folder / "data.bin"
    try:
        header, rows = _open_data_file(data_path, metadata.get("rows"), notes)
    except FileNotFoundError:
        raise RunFileError(f"{folder}: no data.bin (the run recorded no data file)") from None
    names, units = header["columns"], header["units"]
    recorded = metadata.get("rows")
    if recorded is not None and not (isinstance(recorded, int) and recorded >= 0):
        recorded = None
    meta_cols = metadata.get("columns")
    if isinstance(meta_cols, list):
        meta_names = [c.get("name") if isinstance(c, dict) else c for c in meta_cols]
        if meta_names != names:     # which one lies is unknown: rows would be misread
            raise RunFileError(f"{folder}: metadata.json lists the columns {meta_names} but "
                               f"data.bin's header {names}: the folder contradicts itself and "
                               f"its rows cannot be read safely (restore the original files)")
    status = metadata["status"]
    if status != "completed":
        reason = metadata.get("reason") or ""
        what = ("it never recorded an end: cut off by kill -9, a crash or a power loss; "
                "the data up to the last block are kept" if status not in FINAL_STATUSES
                else "not completed")
        notes.append(f"{folder.name}: status {status!r} ({what})"
                     + (f", reason: {reason}" if reason else ""))
    return RunFile(folder=folder, metadata=metadata, header=header, columns=list(names),
                   units=dict(zip(names, units)), rows=int(rows), recorded_rows=recorded,
                   data_path=data_path, _notes=notes)


def _open_data_file(data_path: Path, recorded: object, notes: list[str], key: str = "rows"
                    ) -> tuple[dict, int]:
    """(checked header, whole records) of one data file; appends to ``notes`` what is wrong
    but readable (a partial trailing record, a record count other than ``recorded``, the
    value of metadata's ``key``: any JSON value, None when absent).
    Raises FileNotFoundError, RunFileError naming the file."""
    try:
        with open(data_path, "rb") as fh:
            head = fh.read(HEADER_SIZE)
            size = os.fstat(fh.fileno()).st_size
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise RunFileError(f"{data_path}: cannot be read ({exc.strerror or exc})") from None
    header = decode_header(data_path, head)
    row_bytes = 8 * len(header["columns"])
    rows, partial = divmod(size - HEADER_SIZE, row_bytes)
    if partial:
        notes.append(f"{data_path}: partial trailing record of {partial} bytes dropped "
                     f"({rows} whole rows kept)")
    if recorded is not None and not (isinstance(recorded, int) and recorded >= 0):
        notes.append(f"{data_path.parent / 'metadata.json'}: {key!r} {recorded!r} is not a "
                     "count: ignored")
    elif isinstance(recorded, int) and recorded != rows:
        what = "truncated" if rows < recorded else "longer than recorded"
        notes.append(f"{data_path} holds {rows} rows but metadata.json records {recorded}: "
                     f"the file is {what}")
    return header, int(rows)


#: The optional file of full-rate records (see :mod:`rundata.oversample`).
FULLRATE = "fullrate.bin"


def open_extra(run: RunFile, name: str = FULLRATE) -> RunFile | None:
    """A further data file of ``run``'s folder (``fullrate.bin``) opened and checked like
    data.bin, as a RunFile sharing the run's metadata (its ``rows`` are the file's, checked
    against metadata's ``extra_files`` count); None when the folder has no such file.
    Raises RunFileError naming the file when its header is damaged or it cannot be read."""
    path = run.folder / name
    notes: list[str] = []
    extra = run.metadata.get("extra_files")
    recorded = extra.get(name) if isinstance(extra, dict) else None
    try:
        header, rows = _open_data_file(path, recorded, notes, f"extra_files.{name}")
    except FileNotFoundError:
        return None
    names = list(header["columns"])
    return RunFile(folder=run.folder, metadata=run.metadata, header=header, columns=names,
                   units=dict(zip(names, header["units"])), rows=rows,
                   recorded_rows=recorded if isinstance(recorded, int) else None,
                   data_path=path, _notes=notes)


def print_warnings(run: RunFile, emit: Callable[[str], object] = print) -> list[str]:
    """Send each warning of ``run`` to ``emit`` as ``warning: …``; returns them."""
    out = run.warnings
    for w in out:
        emit(f"warning: {w}")
    return out
