"""What the CLI prints for an error the user can act on, and its exit code.

Exit codes (documented in the README):
    0  success
    1  failure at run time: a device absent or failing, a run that ended aborted or failed,
       a disk that filled up, a missing optional package, an internal error
    2  bad input or usage: options, rig/protocol files, run folders, output locations
Every message is one or two lines naming the thing and what to do; ``--debug`` adds the
traceback.
"""
from __future__ import annotations

import errno

from drivers.errors import DeviceError

__all__ = ["EXIT_OK", "EXIT_FAILURE", "EXIT_USAGE", "describe_error"]

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def _os_message(exc: OSError) -> str:
    name = exc.filename if exc.filename is not None else ""
    what = exc.strerror or str(exc)
    where = f"{name}: " if name else ""
    if exc.errno == errno.ENOSPC:
        return f"{where}the disk is full; free some space (or write elsewhere) and run again"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{where}{what}; choose a location you can write to"
    return f"{where}{what}"


def describe_error(exc: BaseException, rig: str | None = None) -> tuple[int, str]:
    """(exit code, message) for ``exc``. ``rig``: the rig the command used, for hints."""
    if isinstance(exc, DeviceError):
        target = f"`softrig rig check {rig}`" if rig else "`softrig rig check RIG_FILE`"
        return EXIT_FAILURE, (f"device not available: {exc}\n  check that it is connected "
                              f"and powered ({target}); without the hardware use --rig sim-3d "
                              f"or --rig sim-2d")
    if isinstance(exc, (FileNotFoundError, NotADirectoryError, IsADirectoryError,
                        FileExistsError)):
        return EXIT_USAGE, _os_message(exc) if exc.filename else str(exc)
    if isinstance(exc, OSError) and exc.errno in (errno.ELOOP, errno.ENAMETOOLONG):
        return EXIT_USAGE, _os_message(exc)       # a path that cannot be: bad input
    if isinstance(exc, OSError):
        return EXIT_FAILURE, _os_message(exc)
    if isinstance(exc, KeyError):
        return EXIT_USAGE, str(exc.args[0]) if exc.args else "missing key"
    if isinstance(exc, ValueError):
        return EXIT_USAGE, str(exc)
    if isinstance(exc, ImportError):
        return EXIT_FAILURE, (f"{exc}; install the optional dependencies of this command "
                              f"(see the README)")
    return EXIT_FAILURE, (f"internal error: {type(exc).__name__}: {exc}\n  run again with "
                          f"--debug to see the traceback, and please report it")
