"""The documentation's quoted figures, checked against what the program computes now
(tests/test_doc_figures.py, tests/test_lab_rigs.py)."""
from __future__ import annotations

import re
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs"


def _flat(text: str) -> str:
    return re.sub(r"\s+", " ", text)


def assert_quoted(doc: str, text: str) -> None:
    """``text`` — the figures formatted as the doc prints them, from what the program gives
    now — stands in docs/``doc`` (whitespace and line breaks aside)."""
    assert _flat(text) in _flat((DOCS / doc).read_text(encoding="utf-8")), \
        f"docs/{doc} should quote {text!r} (what the program gives now): update the doc"
