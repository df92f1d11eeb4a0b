"""JSON read from files m3d is handed (checkpoint headers and manifests, glTF, pipeline and ONNX
folders), parsed with a bound on how deeply it nests, and with finite numbers only.

Python's parser recurses once per level, so `[[[[...]]]]` 100,000 levels deep is a
RecursionError, and a value just under its limit makes every later walk over it (printing it,
copying it) one. m3d's own files nest a few levels; `loads` refuses more than `MAX_DEPTH` with
`TooDeep`, a `json.JSONDecodeError`, which the callers already turn into their one-line
messages.
"""

import json
import math
from typing import Any

MAX_DEPTH = 64


class TooDeep(json.JSONDecodeError):
    """JSON whose lists and objects nest deeper than MAX_DEPTH."""

    def __init__(self, text: str | bytes) -> None:
        document = text if isinstance(text, str) else text[:80].decode("utf-8", "replace")
        super().__init__(f"nested deeper than {MAX_DEPTH} levels", document, 0)


def loads(text: str | bytes, **options) -> Any:
    """`json.loads(text, **options)`, refusing values nested deeper than MAX_DEPTH and numbers
    that are not finite (NaN and Infinity are not JSON; 1e400 would be read as infinity)."""
    options.setdefault("parse_float", _finite)
    options.setdefault("parse_constant", _no_constant)
    try:
        value = json.loads(text, **options)
    except RecursionError:
        raise TooDeep(text) from None
    if _depth_over(value, MAX_DEPTH):
        raise TooDeep(text)
    return value


def _depth_over(value: Any, limit: int) -> bool:
    """Whether lists and objects in `value` nest more than `limit` levels (walked without
    recursion)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            children = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        if depth > limit:
            return True
        stack.extend((child, depth + 1) for child in children)
    return False


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise json.JSONDecodeError(f"{text} is too large a number", text, 0)
    return value


def _no_constant(name: str) -> None:
    raise json.JSONDecodeError(f"{name} is not JSON", name, 0)
