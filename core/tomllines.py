"""Where each table and key of a TOML text sits (``tomllib`` reports no line numbers).

Used for the messages of the protocol-file, rig-file and queue-file readers:
``FILE:LINE: KEY: REASON``; :func:`read_toml_file` is their one way to read such a file.
Stdlib only.
"""
from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

__all__ = ["key_lines", "line_for", "syntax_error", "read_toml_file", "TomlFileError"]

_HEADER = re.compile(r"^\s*(\[\[|\[)\s*(?P<name>[^\]\[]+?)\s*(\]\]|\])\s*(#.*)?$")
_KEY = re.compile(r"^\s*(?P<key>[A-Za-z0-9_\-]+(?:\s*\.\s*[A-Za-z0-9_\-]+)*|\"[^\"]*\"|'[^']*')"
                  r"\s*=(?P<rest>.*)$")


def _split_dotted(name: str) -> list[str]:
    return [part.strip().strip("\"'") for part in name.split(".")]


def _path_key(path: tuple) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def _bracket_depth(text: str, depth: int) -> tuple[int, bool]:
    """Bracket depth after ``text`` (strings skipped); also whether a ''' / \"\"\" string
    stays open."""
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c == "#":
            break
        if text.startswith('"""', i) or text.startswith("'''", i):
            quote = text[i:i + 3]
            end = text.find(quote, i + 3)
            if end < 0:
                return depth, True
            i = end + 3
            continue
        if c in "\"'":
            end = i + 1
            while end < n and text[end] != c:
                end += 2 if (c == '"' and text[end] == "\\") else 1
            i = end + 1
            continue
        if c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        i += 1
    return depth, False


def key_lines(text: str) -> dict[str, int]:
    """Map every table and key of a TOML text to its 1-based line, with keys written as in
    error messages: ``"protocol.height"``, ``"segment[2]"``, ``"segment[1].segment[0].to"``.
    Best effort for well-formed files; keys inside inline tables map to their parent."""
    lines: dict[str, int] = {}
    latest: dict[tuple, int] = {}
    current: tuple = ()
    depth = 0
    in_string = False

    def resolve(names: list[str]) -> tuple:
        path: tuple = ()
        for nm in names:
            path = path + (nm,)
            if path in latest:
                path = path + (latest[path],)
        return path

    for number, line in enumerate(text.splitlines(), start=1):
        if in_string:
            if '"""' in line or "'''" in line:
                in_string = False
            continue
        if depth > 0:
            depth, in_string = _bracket_depth(line, depth)
            continue
        m = _HEADER.match(line)
        if m:
            names = _split_dotted(m["name"])
            if m.group(1) == "[[":
                parent = resolve(names[:-1])
                array = parent + (names[-1],)
                latest[array] = latest.get(array, -1) + 1
                current = array + (latest[array],)
            else:
                current = resolve(names)
            lines.setdefault(_path_key(current), number)
            continue
        m = _KEY.match(line)
        if m:
            path = current + tuple(_split_dotted(m["key"]))
            lines.setdefault(_path_key(path), number)
            depth, in_string = _bracket_depth(m["rest"], 0)
    return lines


def line_for(lines: dict[str, int], key: str | None) -> int | None:
    """The line of ``key`` (``"devices.force.rate"``), else of its nearest parent; None when
    none is known."""
    while key:
        if key in lines:
            return lines[key]
        cut = max(key.rfind("."), key.rfind("["))
        key = key[:cut] if cut > 0 else ""
    return None


def syntax_error(exc: ValueError, text: str) -> tuple[int | None, str]:
    """(1-based line or None, reason) of a ``tomllib.TOMLDecodeError`` raised on ``text``:
    ``"TOML syntax error: Expected '=' after a key in a key/value pair (column 5)"``."""
    msg = str(exc)
    m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
    line = int(m.group(1)) if m else None
    if m is None and "end of document" in msg:
        line = max(1, len(text.splitlines()))
    reason = re.sub(r"\s*\(at (line \d+, column \d+|end of document)\)", "", msg)
    col = f" (column {m.group(2)})" if m else ""
    return line, f"TOML syntax error: {reason}{col}"


class TomlFileError(ValueError):
    """A TOML file that cannot be read or parsed. ``path``; ``line`` (1-based, or None when
    the problem is the whole file); ``reason``; ``missing`` when the file does not exist;
    ``str()`` is ``PATH[:LINE]: REASON``."""

    def __init__(self, path: Path, reason: str, line: int | None = None,
                 missing: bool = False) -> None:
        self.path, self.reason, self.line, self.missing = path, reason, line, missing
        super().__init__(f"{path}:{line}: {reason}" if line else f"{path}: {reason}")


def read_toml_file(path: str | Path, what: str) -> tuple[dict[str, Any], str]:
    """(the parsed tables, the text) of the TOML file ``path``; ``what`` names the kind of
    file in messages (``"rig .toml file"``). Raises TomlFileError: not found, a folder, not
    readable, not UTF-8 (naming the byte), a TOML syntax error (with its line and column)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise TomlFileError(path, "file not found", missing=True) from None
    except IsADirectoryError:
        raise TomlFileError(path, f"is a folder, not a {what}") from None
    except OSError as exc:
        raise TomlFileError(path, f"cannot be read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TomlFileError(path, f"not a text (UTF-8) file: byte {exc.start} is "
                                  f"0x{data[exc.start]:02x}") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        line, reason = syntax_error(exc, text)
        raise TomlFileError(path, reason, line) from None

