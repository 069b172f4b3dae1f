"""Protocol scripts: a Python file defining ``protocol()`` that returns a Protocol.

Example (see ``protocols/examples/``)::

    from protocols import strain_protocol, ramp, hold

    def protocol(rate=2e-3):
        return strain_protocol("mine", [ramp(0.03, rate), hold(600.0), ramp(0.0, rate)],
                               height=0.088)

The file is executed with :func:`runpy.run_path` (``__name__`` is not ``"__main__"``), then
``protocol(**overrides)`` is called. Overrides are passed exactly as given (a CLI passes
strings such as ``"2e-3 /s"``; :func:`protocols.as_si` turns either form into SI).
Every failure — file missing, syntax error, exception while running, no or bad
``protocol()``, a result that is not a Protocol — raises ProtocolError naming the file and,
where known, the line in it.
"""
from __future__ import annotations

import inspect
import runpy
from dataclasses import replace
from pathlib import Path
from types import TracebackType

from .plan import Protocol, ProtocolError

__all__ = ["load_script"]


def _script_line(tb: TracebackType | None, path: Path) -> int | None:
    """Line of the innermost traceback frame that runs in ``path``."""
    target = str(path.resolve())
    line = None
    while tb is not None:
        try:
            if str(Path(tb.tb_frame.f_code.co_filename).resolve()) == target:
                line = tb.tb_lineno
        except OSError:  # pragma: no cover - unresolvable pseudo file names
            pass
        tb = tb.tb_next
    return line


def _wrap(exc: BaseException, path: Path, what: str) -> ProtocolError:
    line = _script_line(exc.__traceback__, path)
    if isinstance(exc, ProtocolError):
        return exc.located(file=str(path), line=line)
    return ProtocolError(f"{type(exc).__name__} {what}: {exc}", file=str(path), line=line)


def load_script(path: str | Path, overrides: dict | None = None) -> Protocol:
    """Run the script at ``path`` and return ``protocol(**overrides)``.

    Raises: ProtocolError ``FILE:LINE: reason``.
    """
    path = Path(path)
    if not path.is_file():
        raise ProtocolError("file not found", file=str(path))
    try:
        namespace = runpy.run_path(str(path), run_name="__softrig_protocol__")
    except SyntaxError as exc:
        same = exc.filename and Path(exc.filename).resolve() == path.resolve()
        raise ProtocolError(f"Python syntax error: {exc.msg}", file=str(path) if same else
                            exc.filename, line=exc.lineno) from None
    except Exception as exc:  # noqa: BLE001 - any failure of user code becomes a ProtocolError
        raise _wrap(exc, path, "while running the script") from exc
    fn = namespace.get("protocol")
    if fn is None:
        raise ProtocolError("defines no protocol() function (it must return a Protocol built "
                            "with strain_protocol() or stress_protocol())", file=str(path))
    if not callable(fn):
        raise ProtocolError(f"'protocol' must be a function, got {type(fn).__name__}",
                            file=str(path))
    kwargs = dict(overrides or {})
    first_line = getattr(getattr(fn, "__code__", None), "co_firstlineno", None)
    try:
        inspect.signature(fn).bind(**kwargs)
    except TypeError as exc:
        raise ProtocolError(f"protocol() does not take the parameters {sorted(kwargs)}: {exc}",
                            file=str(path), line=first_line) from None
    except ValueError:  # pragma: no cover - builtins without a signature
        pass
    try:
        result = fn(**kwargs)
    except Exception as exc:  # noqa: BLE001
        raise _wrap(exc, path, "in protocol()") from exc
    if not isinstance(result, Protocol):
        raise ProtocolError(f"protocol() returned {type(result).__name__}, not a Protocol "
                            f"(build it with strain_protocol() or stress_protocol())",
                            file=str(path), line=first_line)
    if result.origin is None:
        result = replace(result, origin=str(path))
    return result
