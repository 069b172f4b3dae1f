"""What every sub-command shares: the common options (``--debug`` after any sub-command)
and the one reader of option values.

Every value a user types after an option is read by one of the argparse types here, so the
same rules hold for every sub-command (README, "Option values"):

* a quantity (:func:`quantity`) is a number with its unit (``"2 s"``, ``"0.5 mN"``,
  ``"1 kHz"``) or a bare number in the option's documented SI unit (``--noise-time 2`` is
  2 s) — the same rule as ``--set`` and rig files;
* a whole number (:func:`whole_number`) follows :func:`core.validate.count`: ``3`` and
  ``3.0`` are 3, ``2.5`` is refused;
* NaN and infinity are refused everywhere; so is a value outside the option's documented
  range, with the range named.

A refused value ends the command before anything is built or connected, with exit code 2 and
the message ``argument --OPTION: REASON`` (argparse's own shape).
"""
from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.rig import Rig

__all__ = ["COMMON", "add_command", "whole_number", "quantity", "number", "step_list",
           "build_rig_with"]


def whole_number(minimum: int = 0, maximum: int | None = None) -> Callable[[str], int]:
    """argparse type: a whole number from ``minimum`` to ``maximum`` (``--multistart -5``,
    ``--seed 2.5`` and ``--jobs nan`` are refused; ``3.0`` and ``1e3`` are whole numbers)."""
    def parse(text: str) -> int:
        from core.validate import ValidationError, count

        value: Any
        try:
            value = int(text) if re.fullmatch(r"\s*[+-]?\d+\s*", text) else float(text)
            n = count(value, "", minimum)
        except ValidationError as exc:
            raise argparse.ArgumentTypeError(exc.reason) from None
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be a whole number >= {minimum}, got {text!r}") from None
        if maximum is not None and n > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {n}")
        return n
    return parse


def _bounds_text(value: float, unit: str, minimum: float | None, above: float | None,
                 maximum: float | None) -> str | None:
    """The reason ``value`` is outside the bounds, or None."""
    u = f" {unit}" if unit and unit != "1" else ""
    if above is not None and not value > above:
        return f"must be > {above:g}{u}, got {value:g}{u}"
    if minimum is not None and not value >= minimum:
        return f"must be >= {minimum:g}{u}, got {value:g}{u}"
    if maximum is not None and not value <= maximum:
        return f"must be <= {maximum:g}{u} (the documented maximum), got {value:g}{u}"
    return None


def quantity(dimension: str, *, minimum: float | None = None, above: float | None = None,
             maximum: float | None = None) -> Callable[[str], float]:
    """argparse type: a quantity of ``dimension`` (a key of :data:`core.units.UNITS`) with its
    unit, or a bare number in the SI unit; finite, ``>= minimum``, ``> above`` and
    ``<= maximum`` where given. Returns the SI value."""
    def parse(text: str) -> float:
        from core.units import DIMENSIONS, UnitError, parse_quantity

        try:
            value = parse_quantity(text, dimension, bare_si=True)
        except UnitError as exc:
            raise argparse.ArgumentTypeError(exc.reason) from None
        reason = _bounds_text(value, DIMENSIONS[dimension][0], minimum, above, maximum)
        if reason:
            raise argparse.ArgumentTypeError(reason)
        return value
    return parse


def number(*, minimum: float | None = None, above: float | None = None,
           maximum: float | None = None, below: float | None = None) -> Callable[[str], float]:
    """argparse type: a finite plain number (a percentage, a relative error) within the
    bounds (``below``: strictly less than)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        reason = _bounds_text(value, "", minimum, above, maximum)
        if reason is None and below is not None and not value < below:
            reason = f"must be < {below:g}, got {value:g}"
        if reason:
            raise argparse.ArgumentTypeError(reason)
        return value
    return parse


def step_list(text: str) -> tuple[int, ...]:
    """argparse type: protocol step indices ``"0,2,5"`` → (0, 2, 5) (whole numbers >= 0;
    whether the protocol has them is checked once it is loaded)."""
    one = whole_number(0)
    parts = [s for s in text.split(",") if s.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"expects step indices like 0,2,5, got {text!r}")
    try:
        return tuple(one(s) for s in parts)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"expects step indices like 0,2,5: {exc}") from None


def build_rig_with(spec: str, options: Mapping[str, Mapping[str, Any]] | None, *,
                   option: str, seed: int = 0) -> Rig:
    """``rigs.build_rig(spec, seed=seed, overrides=options)`` where ``options`` holds what
    the command-line option ``option`` (e.g. ``"--acquire-rate 1e+12"``) sets on the rig.
    When the rig refuses only because of them (the file alone builds), the fault is the
    option's: ValueError ``"--acquire-rate 1e+12: REASON"`` (exit 2), not the rig file's.
    Raises RigConfigError for a fault of the file itself."""
    from rigs import RigConfigError, build_rig, describe_rig

    if options:
        roles = describe_rig(spec).devices
        absent = [role for role in options if role not in roles]
        if absent:
            raise ValueError(f"{option}: the rig {spec} has no {' or '.join(absent)} device "
                             f"for it to apply to (devices: {', '.join(roles)})")
    try:
        return build_rig(spec, seed=seed, overrides=options)
    except RigConfigError as exc:
        if not options:
            raise
        build_rig(spec, seed=seed).close()      # a fault of the file itself is the file's
        reasons = [re.sub(r"^.*?\.toml(:\d+)?: (\[devices\.\w+\] )?(bad settings: )?", "", p)
                   for p in exc.problems]
        raise ValueError(f"{option}: the rig {spec} refuses it: {'; '.join(reasons)}") from exc


#: the options every sub-command takes (``softrig run p1 --debug``, ``softrig sweep … --debug``)
COMMON = argparse.ArgumentParser(add_help=False)
COMMON.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                    help="show the traceback of an error")


def add_command(group: Any, *args: Any, **kwargs: Any) -> argparse.ArgumentParser:
    """A sub-command parser on ``group`` that takes the :data:`COMMON` options."""
    return group.add_parser(*args, parents=[COMMON], **kwargs)
