"""How a config dataclass is recorded in a checkpoint and read back, and how its values are
checked: the bounds and choices declared on a field's type (``Annotated[int, Between(1)]``,
``Annotated[str, OneOf(...)]``), the docstring under each field (its help text).

`config_to_dict` gives JSON-ready values; `config_from_dict` rebuilds a config and refuses
unknown, missing or mistyped keys and values out of bounds instead of guessing.
"""

import ast
import dataclasses
import functools
import inspect
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Annotated, Any

from m3d.errors import CheckpointError, InputError

MAX_COUNT = 1_000_000  # the most any count of iterations or steps takes (the paper runs 5000)


@dataclass(frozen=True)
class Between:
    """Bounds of a number field (inclusive; None: unbounded)."""

    low: int | float | None = None
    high: int | float | None = None

    def check(self, value: int | float) -> str | None:
        if self.low is not None and value < self.low:
            return f"at least {self.low:g}"
        if self.high is not None and value > self.high:
            return f"at most {self.high:g}"
        return None


@dataclass(frozen=True)
class EachBetween:
    """Bounds of each number of a tuple field (inclusive; None: unbounded)."""

    low: int | float | None = None
    high: int | float | None = None

    def check(self, value: tuple) -> str | None:
        bounds = Between(self.low, self.high)
        problem = next((bounds.check(v) for v in value if bounds.check(v)), None)
        return None if problem is None else f"numbers each {problem}"


@dataclass(frozen=True)
class Ordered:
    """A (low, high) pair with low <= high, both within [lowest, highest]."""

    lowest: int | float
    highest: int | float

    def check(self, value: tuple) -> str | None:
        low, high = value
        if low > high or low < self.lowest or high > self.highest:
            return f"an ordered pair within [{self.lowest:g}, {self.highest:g}]"
        return None


@dataclass(frozen=True)
class OneOf:
    """The values a string field takes."""

    choices: tuple[str, ...]

    def check(self, value: str) -> str | None:
        return None if value in self.choices else f"one of {', '.join(self.choices)}"


@dataclass(frozen=True)
class AutoOrNumber:
    """'auto', or a finite number written as a string."""

    def check(self, value: str) -> str | None:
        try:
            ok = value == "auto" or math.isfinite(float(value))
        except ValueError:
            ok = False
        return None if ok else "'auto' or a number, e.g. 1.5"


class AutoOrCount:
    """'auto', or a whole number of at least 0 written as a string."""

    def check(self, value: str) -> str | None:
        ok = value == "auto" or (value.isdigit() and value.isascii())
        return None if ok else "'auto' or a whole number, e.g. 20000"


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready values (tuples become lists), as recorded in a checkpoint's lineage."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}


def config_from_dict(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """Rebuild a config recorded by `config_to_dict`; refuse unknown, missing or mistyped keys
    and values out of bounds. The keys a config gained later may be missing: its class's
    `ADDED` holds a dict for each version that added keys (key -> what a record written before
    them ran with; None: the field's default, which it did not use), and each dict's keys are
    missing or present together (a record that has some of them is refused for the others)."""
    defaults = {f.name: f.default for f in fields(cls)}
    for keys in getattr(cls, "ADDED", ()):
        if keys and not set(keys) & set(data):
            data = {**{k: defaults[k] if v is None else v for k, v in keys.items()}, **data}
    hints = _hints(cls)
    names = {f.name for f in fields(cls)}
    unknown, missing = sorted(set(data) - names), sorted(names - set(data))
    if unknown or missing:
        problem = f"unknown key '{unknown[0]}'" if unknown else f"no key '{missing[0]}'"
        raise CheckpointError(
            f"{where}: {cls.__name__} has {problem}; was it written by another m3d?"
        )
    try:
        return cls(**{name: coerce(data[name], hints[name], name) for name in sorted(names)})
    except InputError as error:
        raise CheckpointError(f"{where}: {error}") from None


def override(cfg: Any, values: Mapping[str, Any]) -> Any:
    """`cfg` with the given fields replaced (None means "not given"), each checked for its type
    and bounds."""
    hints = _hints(type(cfg))
    given = {k: coerce(v, hints[k], k) for k, v in values.items() if v is not None}
    return replace(cfg, **given)


def check(cfg: Any) -> Any:
    """`cfg` itself, once every field is checked for its type and bounds (InputError if not)."""
    hints = _hints(type(cfg))
    for f in fields(cfg):
        coerce(getattr(cfg, f.name), hints[f.name], f.name)
    return cfg


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def coerce(value: Any, hint: Any, name: str) -> Any:
    """Check `value` against a config field type; ints pass as floats, lists as tuples."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Annotated:
        value = coerce(value, args[0], name)
        for rule in hint.__metadata__:
            problem = rule.check(value)
            if problem:
                raise InputError(f"'{name}' must be {problem}, got {value!r}")
        return value
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        return coerce(value, next(a for a in args if a is not type(None)), name)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:  # any length
        if not isinstance(value, list | tuple):
            raise InputError(f"'{name}' must be a list of numbers, got {value!r}")
        return tuple(coerce(v, args[0], name) for v in value)
    if origin is tuple:
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise InputError(f"'{name}' must be a list of {len(args)} numbers, got {value!r}")
        return tuple(coerce(v, a, name) for v, a in zip(value, args, strict=True))
    ok = isinstance(value, hint) and not (isinstance(value, bool) and hint is not bool)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok or (hint is float and not math.isfinite(value)):
        raise InputError(f"'{name}' must be {_TYPE_WORDS.get(hint, hint)}, got {value!r}")
    return value


def field_type(hint: Any) -> tuple[Any, tuple]:
    """The base type of a config field (Optional and Annotated removed) and its rules (bounds,
    choices)."""
    rules: tuple = ()
    while True:
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin is Annotated:
            rules += tuple(hint.__metadata__)
            hint = args[0]
        elif origin in (types.UnionType, typing.Union) and type(None) in args:
            hint = next(a for a in args if a is not type(None))
        else:
            return hint, rules


_TYPE_WORDS = {int: "an integer", float: "a finite number", str: "a string", bool: "true or false"}


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass, read from its source."""
    docs = {}
    for base in reversed([c for c in cls.__mro__ if dataclasses.is_dataclass(c)]):
        docs.update(_own_field_docs(base))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for node, following in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = inspect.cleandoc(following.value.value)
    return docs
