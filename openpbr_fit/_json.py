"""Strict JSON reading for the project's formats (capture.json, material JSON).

:func:`read_json` refuses what the standard library would let through or report without a place: bytes
that are not UTF-8, the ``NaN`` / ``Infinity`` literals (not JSON), duplicate keys, nesting deeper than
:data:`MAX_DEPTH`, and files over :data:`MAX_BYTES`.  Its errors (:class:`JSONProblem`) say where (line and
column) but not which file: each reader names the file in its own error.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

__all__ = ["JSONProblem", "read_json", "MAX_BYTES", "MAX_DEPTH"]

MAX_BYTES = 64 << 20
"""Largest JSON file read (a capture.json of 10⁵ images is a few MB)."""
MAX_DEPTH = 64
"""Deepest nesting of arrays and objects accepted (the formats need 5)."""


class JSONProblem(ValueError):
    """A JSON text that is not accepted; the message gives the place but not the file."""


_CONSTANT = re.compile(r'"(?:[^"\\]|\\.)*"|(-?Infinity|NaN)')
_NESTING = re.compile(r'"(?:[^"\\]|\\.)*"|([\[{])|([\]}])')


def _place(text: str, pos: int) -> str:
    line = text.count("\n", 0, pos) + 1
    col = pos - (text.rfind("\n", 0, pos) + 1) + 1
    return f"line {line}, column {col}"


def _too_deep(text: str) -> int:
    """The position where the nesting first exceeds :data:`MAX_DEPTH`, or -1 (strings are skipped)."""
    depth = 0
    for m in _NESTING.finditer(text):
        if m.group(1):
            depth += 1
            if depth > MAX_DEPTH:
                return m.start(1)
        elif m.group(2):
            depth -= 1
    return -1


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise JSONProblem(f"duplicate key {k!r}")
        out[k] = v
    return out


class _Constant(Exception):
    pass


def _reject_constant(name):
    raise _Constant(name)


def read_json(path: Path) -> Any:
    """The decoded JSON document at ``path``; :class:`JSONProblem` for a text that is not accepted (see the
    module), OSError where the file cannot be read."""
    with open(path, "rb") as f:
        data = f.read(MAX_BYTES + 1)
    if len(data) > MAX_BYTES:
        raise JSONProblem(f"larger than {MAX_BYTES >> 20} MB; expected a small JSON document")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise JSONProblem(f"not UTF-8 text (byte {e.start}: {data[e.start:e.start + 1]!r}); "
                          "expected a UTF-8 JSON file") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    deep = _too_deep(text)
    if deep >= 0:
        raise JSONProblem(f"nested more than {MAX_DEPTH} levels deep at {_place(text, deep)}; "
                          "expected the format's few levels of objects and arrays")
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_reject_constant)
    except _Constant as e:
        m = next((m for m in _CONSTANT.finditer(text) if m.group(1)), None)
        where = f" at {_place(text, m.start(1))}" if m else ""
        raise JSONProblem(f"{e.args[0]}{where} is not valid JSON; expected a finite number") from None
    except json.JSONDecodeError as e:
        raise JSONProblem(f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:  # (cannot happen below MAX_DEPTH; kept as the last guard)
        raise JSONProblem("nested too deeply") from None
