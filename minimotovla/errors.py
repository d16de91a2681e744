"""The error a command refuses bad input with, and the text of its one line (``__main__.py`` prints it)."""
from __future__ import annotations


class BadInput(ValueError):
    """A setting or file the user gave that a command refuses: ``python -m minimotovla`` prints
    its message as one ``error:`` line and exits 2, before any output is written."""


def cut(value, limit: int = 200) -> str:
    """``value`` as text for an error line, its middle cut out when longer than ``limit`` characters."""
    text = str(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit // 2]}...[{len(text) - limit:,} characters cut]...{text[-limit // 2:]}"
