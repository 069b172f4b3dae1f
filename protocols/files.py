"""Protocol files: TOML with units (or bare SI numbers), and ``load_protocol(name_or_path)``.

Schema (every quantity a string with its unit, see :mod:`core.units`, or a bare number in
the SI unit: ``rate = 2e-3`` is 2e-3 /s, ``to = 0.03`` a strain of 3 %)::

    [protocol]
    name = "my-relaxation"       # optional, default: the file name without .toml
    title = "two-step relaxation"  # optional
    control = "strain"           # "strain" (stage + force) or "stress" (pressure + strain)
    height = "88.15 mm"          # strain control: packing height (optional)
    frame_rate = "10 Hz"         # stress control: camera frame rate (optional)

    [contact]                    # optional (strain control): how to find the contact point
    rate = "2e-3 /s"             # keys: rate threshold max_travel indent dwell cycles relax
    threshold = "50 mN"

    [[segment]]                  # one table per segment, in order
    type = "ramp"                # ramp | hold | cycle | pressure_step | pressure_hold | sine
    to = "3 %"                   #  | repeat
    rate = "3e-5 /s"

    [[segment]]
    type = "repeat"              # a repeat holds its own [[segment.segment]] tables
    n = 2
    wait = "8000 s"
      [[segment.segment]]
      type = "cycle"
      low = "3.5 %"
      high = "4 %"
      rate = "2e-3 /s"
      n = 4
      hold_high = "3000 s"

Segment keys (value = strain under strain control, pressure under stress control; rate =
1/s or Pa/s accordingly; optional keys in brackets)::

    ramp           to, rate, [name, history_only]
    hold           duration, [name, history_only]
    cycle          low, high, rate, n, [hold_high, hold_low, name, history_only]
    pressure_step  to (pressure), [name, history_only]
    pressure_hold  duration, [name, history_only]
    sine           amplitude (pressure), frequency, cycles, [offset, history_cycles, name]
    repeat         n, segment (nested tables), [wait, name]

A standard protocol with changed parameters::

    [protocol]
    base = "p2"                  # p1 … p8
    rate = "1e-3 /s"             # any parameter of the base protocol, with units
    height = "90 mm"

Errors name the file, the line and the key, then the reason, e.g.
``my.toml:14: segment[2].rate: must be > 0 (1/s or Pa/s), got -0.002 (written '-2e-3 /s')``.
Segments are counted from 0 as in Python (``segment[0]`` is the first ``[[segment]]``); a
repeat's children are ``segment[1].segment[0]`` and so on. Syntax errors use the TOML
parser's line.
"""
from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from core.tomllines import TomlFileError, key_lines, line_for, read_toml_file, syntax_error
from core.units import UNITS, quantity_text

from .plan import (
    CONTACT_FIELDS,
    SEGMENT_FIELDS,
    ContactSearch,
    Protocol,
    ProtocolError,
    protocol_from_dict,
    segment_from_dict,
    strain_protocol,
    stress_protocol,
)
from .quantities import parse_count, parse_quantity
from .standard import STANDARD_NAMES, Param, standard, standard_parameters

__all__ = ["load_protocol", "load_protocol_with", "protocol_from_source", "load_toml",
           "loads_toml", "dump_toml", "save_toml", "key_lines"]

_PROTOCOL_KEYS = ("name", "title", "control", "height", "frame_rate", "base")
_TOP_KEYS = ("protocol", "segment", "contact")


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------
def _dimension(kind: str, control: str) -> str:
    """The units dimension of a SEGMENT_FIELDS quantity kind under ``control``."""
    if kind == "value":
        return "strain" if control == "strain" else "pressure"
    if kind == "value_rate":
        return "rate" if control == "strain" else "pressure_rate"
    return kind


def _converter(control: str) -> Callable[[str, Any, str], Any]:
    """``convert(kind, raw, key)``: a segment field's raw TOML value in SI (``kind`` as in
    SEGMENT_FIELDS, its units dimension chosen by ``control``); ProtocolError naming ``key``."""
    def convert(kind: str, raw: Any, key: str) -> Any:
        param = key.rsplit(".", 1)[-1]
        if kind == "count":
            return parse_count(raw, key=key)
        if kind == "bool":
            if not isinstance(raw, bool):
                raise ProtocolError(f"must be true or false, got {raw!r}", key=key, param=param)
            return raw
        if kind == "str":
            if not isinstance(raw, str):
                raise ProtocolError(f"must be a string, got {raw!r}", key=key, param=param)
            return raw
        return parse_quantity(raw, _dimension(kind, control), key=key)

    return convert


def _parse_standard_param(spec: Param, raw: Any, key: str) -> Any:
    param = key.rsplit(".", 1)[-1]
    if spec.dim == "count":
        return parse_count(raw, key=key, minimum=int(spec.minimum or 0))
    if spec.dim == "rate_list":
        if not isinstance(raw, list):
            raw = [raw]
        return [parse_quantity(r, "rate", key=key) for r in raw]
    if spec.dim not in UNITS:  # pragma: no cover - every spec has a known dimension
        raise ProtocolError(f"cannot read {raw!r}", key=key, param=param)
    return parse_quantity(raw, spec.dim, key=key)


def _contact(table: Any) -> ContactSearch:
    if not isinstance(table, dict):
        raise ProtocolError("must be a table", key="contact")
    values: dict[str, Any] = {}        # a count or an SI quantity, by the field's dimension
    for k, raw in table.items():
        if k not in CONTACT_FIELDS:
            raise ProtocolError(f"unknown key {k!r} (valid: {', '.join(CONTACT_FIELDS)})",
                                key=f"contact.{k}", param=k)
        dim = CONTACT_FIELDS[k]
        values[k] = (parse_count(raw, key=f"contact.{k}", minimum=1) if dim == "count"
                     else parse_quantity(raw, dim, key=f"contact.{k}"))
    return ContactSearch(**values)


def _build(data: dict, source: str, default_name: str, overrides: dict | None) -> Protocol:
    for k in data:
        if k not in _TOP_KEYS:
            raise ProtocolError(f"unknown table or key {k!r} (valid: "
                                f"{', '.join('[' + t + ']' for t in _TOP_KEYS)})", key=k,
                                param=k)
    proto = data.get("protocol")
    if proto is None:
        raise ProtocolError("missing [protocol] table (it needs at least control = 'strain' "
                            "or 'stress', or base = 'p1' … 'p8')")
    if not isinstance(proto, dict):
        raise ProtocolError("must be a table ([protocol])", key="protocol")
    for k in ("name", "title", "control", "base"):
        if k in proto and not isinstance(proto[k], str):
            raise ProtocolError(f"must be a string, got {proto[k]!r}", key=f"protocol.{k}",
                                param=k)
    contact = _contact(data["contact"]) if "contact" in data else None
    name = proto.get("name", default_name)
    if "base" in proto:
        return _build_based(data, proto, source, name, contact, overrides)

    for k in proto:
        if k not in _PROTOCOL_KEYS:
            raise ProtocolError(f"unknown key {k!r} (valid: {', '.join(_PROTOCOL_KEYS)}; "
                                f"parameters of a standard protocol need base = 'pN')",
                                key=f"protocol.{k}", param=k)
    control = proto.get("control")
    if control is None:
        raise ProtocolError("missing key 'control' ('strain' or 'stress')", key="protocol",
                            param="control")
    if control not in ("strain", "stress"):
        raise ProtocolError(f"must be 'strain' or 'stress', got {control!r}",
                            key="protocol.control", param="control")
    if overrides:
        raise ProtocolError(f"parameters {sorted(overrides)} cannot be set on a protocol "
                            f"defined by segments; edit the file (or use base = 'pN')")
    height = (parse_quantity(proto["height"], "length", key="protocol.height")
              if "height" in proto else None)
    frame_rate = (parse_quantity(proto["frame_rate"], "frequency", key="protocol.frame_rate")
                  if "frame_rate" in proto else None)
    if control == "stress" and contact is not None:
        raise ProtocolError("contact finding is for strain-controlled protocols",
                            key="contact")
    raw_segments = data.get("segment")
    if raw_segments is None:
        raise ProtocolError("no [[segment]] tables: a protocol needs at least one segment")
    if not isinstance(raw_segments, list):
        raise ProtocolError("must be an array of tables ([[segment]])", key="segment")
    convert = _converter(control)
    segments = [segment_from_dict(s, f"segment[{i}]", convert)
                for i, s in enumerate(raw_segments)]
    title = proto.get("title")
    if control == "strain":
        if frame_rate is not None:
            raise ProtocolError("frame_rate is for stress-controlled protocols",
                                key="protocol.frame_rate", param="frame_rate")
        return strain_protocol(name, segments, height, title=title, contact=contact,
                               origin=source)
    if height is not None:
        raise ProtocolError("a stress-controlled protocol has no packing height",
                            key="protocol.height", param="height")
    return stress_protocol(name, segments, title=title, frame_rate=frame_rate, origin=source)


def _build_based(data: dict, proto: dict, source: str, name: str,
                 contact: ContactSearch | None, overrides: dict | None) -> Protocol:
    base = proto["base"].strip().lower()
    if base not in STANDARD_NAMES:
        raise ProtocolError(f"unknown standard protocol {proto['base']!r} (valid: "
                            f"{', '.join(STANDARD_NAMES)})", key="protocol.base", param="base")
    if "segment" in data:
        raise ProtocolError(f"a protocol with base = {base!r} takes parameters, not "
                            f"[[segment]] tables; remove base to define segments",
                            key="segment[0]")
    specs = standard_parameters(base)
    values: dict[str, Any] = {}
    for k, raw in proto.items():
        if k in ("name", "title", "base", "control"):
            continue
        if k not in specs:
            raise ProtocolError(f"unknown parameter {k!r} for {base} (valid: "
                                f"{', '.join(specs)})", key=f"protocol.{k}", param=k)
        values[k] = _parse_standard_param(specs[k], raw, f"protocol.{k}")
    values.update(overrides or {})
    try:
        protocol = standard(base, **values)
    except ProtocolError as exc:
        if exc.param and exc.param in proto:
            raise exc.located(key=f"protocol.{exc.param}") from None
        raise
    if "control" in proto and proto["control"] != protocol.control:
        raise ProtocolError(f"{base} is {protocol.control}-controlled, not "
                            f"{proto['control']!r}", key="protocol.control", param="control")
    if contact is not None and protocol.control != "strain":
        raise ProtocolError("contact finding is for strain-controlled protocols",
                            key="contact")
    return replace(protocol, name=name, title=proto.get("title", protocol.title),
                   origin=source, contact=contact)


def loads_toml(text: str, source: str = "<string>", overrides: dict | None = None,
               default_name: str | None = None) -> Protocol:
    """Build a protocol from TOML text; ``source`` names it in error messages.

    Args:
        overrides: parameter → value (SI or string with unit) for ``base =`` files.
    Raises: ProtocolError ``FILE:LINE: KEY: REASON``.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        line, reason = syntax_error(exc, text)
        raise ProtocolError(reason, file=source, line=line) from None
    lines = key_lines(text)
    name = default_name or (Path(source).stem if source != "<string>" else "protocol")
    try:
        return _build(data, source, name, overrides)
    except ProtocolError as exc:
        reason = exc.reason
        raw = _written(data, exc.key)
        if raw is not None and "written" not in reason and repr(raw) not in reason:
            reason = f"{reason} (written {raw!r})"
        raise exc.located(file=source, line=line_for(lines, exc.key) or
                          (1 if exc.key is None else None), reason=reason) from None


def _written(data: Any, key: str | None) -> Any:
    """The raw string a key was written as, if it is a quantity string."""
    if not key:
        return None
    node = data
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", key):
        if part.startswith("["):
            idx = int(part[1:-1])
            if not isinstance(node, list) or idx >= len(node):
                return None
            node = node[idx]
        else:
            if not isinstance(node, dict) or part not in node:
                return None
            node = node[part]
    return node if isinstance(node, str) and any(ch.isdigit() for ch in node) else None


def load_toml(path: str | Path, overrides: dict | None = None) -> Protocol:
    """Read a protocol file (see the module docstring for the schema)."""
    path = Path(path)
    try:
        _, text = read_toml_file(path, "protocol .toml file")
    except TomlFileError as exc:
        raise ProtocolError(exc.reason, file=str(path), line=exc.line) from None
    return loads_toml(text, source=str(path), overrides=overrides, default_name=path.stem)


def load_protocol(source: str | Path | Protocol, overrides: dict | None = None,
                  **more: Any) -> Protocol:
    """A protocol from ``"p1"`` … ``"p8"`` (also ``1`` … ``8``), a ``.toml`` file or a ``.py``
    file defining ``protocol()``.

    Args:
        overrides, more: parameter → value, as a dict and/or keyword arguments (SI number, or
            string with a unit such as ``"2e-3 /s"`` for standard and ``base =`` protocols; a
            script's ``protocol()`` receives them as keyword arguments as given).
    Raises: ProtocolError naming the file, line, key and reason.
    """
    overrides = {**(overrides or {}), **more}
    if isinstance(source, Protocol):
        if overrides:
            raise ProtocolError("overrides need a protocol name or file, not a Protocol")
        return source
    text = str(source).strip()
    if re.fullmatch(r"[pP]?[1-8]", text):
        return standard(text, **overrides)
    path = Path(text)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return load_toml(path, overrides)
    if suffix == ".py":
        from .script import load_script
        return load_script(path, overrides)
    raise ProtocolError(f"unknown protocol {text!r}: expected p1 … p8, a .toml protocol file "
                        f"or a .py file defining protocol()")


def load_protocol_with(source: str | Path, overrides: Mapping[str, Any], *,
                       option: str) -> Protocol:
    """:func:`load_protocol` with ``overrides`` that came from the command-line option
    ``option`` (``--set``, ``--vary``): a refused override is named as the option's
    (``"--set rate: must be > 0 (/s), got -1"``), not as the protocol's parameter.
    Raises ProtocolError."""
    try:
        return load_protocol(source, dict(overrides))
    except ProtocolError as exc:
        if exc.param is None or exc.param not in overrides:
            raise
        raise ProtocolError(exc.reason, key=f"{option} {exc.param}", param=exc.param) \
            from exc


def protocol_from_source(source: Any, overrides: dict | None = None, **more: Any) -> Protocol:
    """Rebuild a protocol from what a run recorded: a ``Protocol.to_dict()`` dict (exact, needs
    no file), or a name/path as for :func:`load_protocol` (with the same overrides)."""
    if isinstance(source, dict):
        if overrides or more:
            raise ProtocolError("overrides cannot be applied to a recorded protocol dict")
        return protocol_from_dict(source)
    if source is None:
        raise ProtocolError("the run recorded no protocol source")
    return load_protocol(source, overrides, **more)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def _toml_value(kind: str, value: Any, control: str) -> str:
    if kind == "count":
        return str(int(value))
    if kind == "bool":
        return "true" if value else "false"
    if kind == "str":
        return json.dumps(value)
    return json.dumps(quantity_text(float(value), _dimension(kind, control)))


def _write_segment(d: dict, header: str, control: str, out: list[str]) -> None:
    out.append("")
    out.append(f"[[{header}]]")
    out.append(f"type = {json.dumps(d['type'])}")
    fields = SEGMENT_FIELDS[d["type"]]
    for k, v in d.items():
        if k in ("type", "segment"):
            continue
        out.append(f"{k} = {_toml_value(fields[k][0], v, control)}")
    for child in d.get("segment", []):
        _write_segment(child, f"{header}.segment", control, out)


def dump_toml(protocol: Protocol) -> str:
    """The protocol as a protocol file that :func:`loads_toml` reads back into the same plan
    (same steps, height, frame rate and contact settings). Parameters go in as comments."""
    out = ["# softrig protocol file; units are spelled out and read back exactly.",
           f"# {protocol.title} — duration {protocol.duration:.6g} s, "
           f"{len(protocol.steps)} steps"]
    if protocol.params:
        out.append("# parameters (SI): " + ", ".join(
            f"{k} = {v!r}" for k, v in protocol.params.items()))
    out += ["", "[protocol]", f"name = {json.dumps(protocol.name)}",
            f"title = {json.dumps(protocol.title)}", f"control = {json.dumps(protocol.control)}"]
    if protocol.height is not None:
        out.append(f"height = {json.dumps(quantity_text(protocol.height, 'length'))}")
    if protocol.frame_rate is not None:
        out.append(f"frame_rate = {json.dumps(quantity_text(protocol.frame_rate, 'frequency'))}")
    if protocol.contact is not None:
        out += ["", "[contact]"]
        for k, v in protocol.contact.to_dict().items():
            dim = CONTACT_FIELDS[k]
            out.append(f"{k} = " + (str(v) if dim == "count"
                                    else json.dumps(quantity_text(v, dim))))
    for seg in protocol.segments:
        _write_segment(seg.to_dict(), "segment", protocol.control, out)
    return "\n".join(out) + "\n"


def save_toml(protocol: Protocol, path: str | Path) -> Path:
    """Write :func:`dump_toml` to ``path``; returns the path."""
    path = Path(path)
    path.write_text(dump_toml(protocol), encoding="utf-8")
    return path
