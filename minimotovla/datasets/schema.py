"""Field schemas: the type and range of every field a file of the project holds, checked at load.

A schema is a dict ``{field: rule}``; a rule is a function of the value that returns None when the
value fits, else what was expected (``"an integer in 0..9"``). :func:`check_fields` applies one to a
record read from a file (episode or point-cloud metadata, a manifest row, a summary, a notebook cell,
a checkpoint's fields) and raises the loader's own error naming the file and the field::

    episode file ds/ep_00000.npz: field 'instruction' must be a non-empty string, got 5

JSON types only: a rule never accepts ``True`` where it wants a number, nor ``1`` where it wants
``true``. The rules check what the readers rely on; they do not replace a format's ``validate`` (shapes
against each other, NaN in arrays).
"""
from __future__ import annotations

import math
import reprlib
import sys
from collections.abc import Callable

Rule = Callable[[object], "str | None"]

TEXT_MAX = 10_000  # characters of one string field (an instruction is a few words)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def text(choices=None, nonempty: bool = False) -> Rule:
    """A string (one of ``choices``; not empty)."""
    want = f"one of {', '.join(map(repr, choices))}" if choices else \
        "a non-empty string" if nonempty else "a string"

    def rule(v):
        ok = isinstance(v, str) and len(v) <= TEXT_MAX and (not nonempty or v) and (not choices or v in choices)
        return None if ok and _encodable(v) else want
    return rule


def _encodable(v: str) -> bool:
    """``v`` has a UTF-8 form (JSON's ``\\ud800`` escape gives a lone surrogate, which a file name cannot hold)."""
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def integer(lo: int, hi: int) -> Rule:
    """An integer in ``lo..hi``."""
    def rule(v):
        return None if _is_int(v) and lo <= v <= hi else f"an integer in {lo:,}..{hi:,}"
    return rule


def number(lo: float = -math.inf, hi: float = math.inf, low_open: bool = False, allow_nan: bool = False,
           allow_inf: bool = False) -> Rule:
    """A finite number in ``[lo, hi]`` (``(lo, hi]`` if ``low_open``); NaN or +-inf too if allowed."""
    want = f"a finite number in {'(' if low_open else '['}{lo:g}, {hi:g}]" + (" or NaN" if allow_nan else "") + \
        (" or inf" if allow_inf else "")

    def rule(v):
        if not _is_number(v):
            return want
        if _is_int(v):  # compared exactly, never converted: 10**400 from a file is no finite number (float overflows)
            return None if abs(v) <= sys.float_info.max and (lo < v if low_open else lo <= v) and v <= hi else want
        if math.isnan(v) or math.isinf(v):
            return None if (allow_nan if math.isnan(v) else allow_inf) else want
        return None if (lo < v if low_open else lo <= v) and v <= hi else want
    return rule


def flag(v) -> str | None:
    """true or false."""
    return None if isinstance(v, bool) else "true or false"


def obj(v) -> str | None:
    """A JSON object (any keys)."""
    return None if isinstance(v, dict) else "a JSON object"


def list_of(item: Rule, lo: int = 0, hi: int = 100_000) -> Rule:
    """A list of ``lo..hi`` items, each fitting ``item``."""
    def rule(v):
        if isinstance(v, (list, tuple)) and lo <= len(v) <= hi and all(item(x) is None for x in v):
            return None
        return f"a list of {lo}..{hi:,} items, each {item(object()) or 'valid'}"
    return rule


def optional(inner: Rule) -> Rule:
    """None (null) or ``inner``."""
    def rule(v):
        return None if v is None else (None if inner(v) is None else f"null or {inner(v)}")
    return rule


def show(value, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters, for an error line (a value nested too deeply for
    ``repr``, e.g. 100,000 lists from a file, is shown a few levels deep)."""
    try:
        text_ = repr(value)
    except RecursionError:
        text_ = reprlib.repr(value)
    return text_ if len(text_) <= limit else text_[:limit - 3] + "..."


def check_fields(record: dict, schema: dict, error: type[Exception], where: str, required=()) -> dict:
    """``record`` unchanged if every field of ``schema`` it holds fits its rule and it holds every
    field of ``required``; else ``error`` naming ``where`` and the first field that does not."""
    if not isinstance(record, dict):
        raise error(f"{where} must be a JSON object, got {show(record)}")
    missing = [k for k in required if k not in record]
    if missing:
        raise error(f"{where} lacks the field{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}")
    for name, rule in schema.items():
        if name in record:
            problem = rule(record[name])
            if problem is not None:
                raise error(f"{where}: field {name!r} must be {problem}, got {show(record[name])}")
    return record
