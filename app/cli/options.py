"""What every sub-command shares: the common options (``--debug`` after any sub-command)
and the argparse value types."""
from __future__ import annotations

import argparse
from typing import Any, Callable

__all__ = ["COMMON", "add_command", "whole_number"]


def whole_number(minimum: int = 0) -> Callable[[str], int]:
    """argparse type: a whole number >= ``minimum`` (``--multistart -5`` is refused)."""
    def parse(text: str) -> int:
        from core.validate import ValidationError, count

        try:
            return count(int(text), "", minimum)
        except ValueError as exc:
            reason = exc.reason if isinstance(exc, ValidationError) else \
                f"must be a whole number >= {minimum}, got {text!r}"
            raise argparse.ArgumentTypeError(reason) from None
    return parse


#: the options every sub-command takes (``softrig run p1 --debug``, ``softrig sweep … --debug``)
COMMON = argparse.ArgumentParser(add_help=False)
COMMON.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                    help="show the traceback of an error")


def add_command(group: Any, *args: Any, **kwargs: Any) -> argparse.ArgumentParser:
    """A sub-command parser on ``group`` that takes the :data:`COMMON` options."""
    return group.add_parser(*args, parents=[COMMON], **kwargs)
