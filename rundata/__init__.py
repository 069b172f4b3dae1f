"""Run data: what a run leaves on disk and everything that reads or writes it.

- :mod:`rundata.runfile` — the one checked, chunked reader of run folders (``open_run``) and
  the data file's format (header, records, statuses);
- :mod:`rundata.recorder` — the crash-safe writer (``Recorder``: ``metadata.json`` and
  ``data.bin`` appended block by block);
- :mod:`rundata.oversample` — block-mean recording of the force (strain control) or the
  pressure (stress control) acquired at a higher rate;
- :mod:`rundata.export` — CSV and HDF5/NeXus copies of a run.

Depends on ``core`` and numpy only (h5py lazily, for HDF5): the run engine (``protocols``)
writes through it and every reader (``app``) reads through it. The format is documented in
docs/run-format.md.
"""
