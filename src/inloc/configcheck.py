"""Validation of the typed configuration, driven by the dataclasses' type hints (``inloc.config``).

Every field is checked against its annotation, so a new field is validated by declaring it:

* ``Literal["a", "b"]``: one of the choices (a typo is rejected at load time with a "did you mean");
* ``int`` / ``float`` / ``bool`` / ``str`` / ``X | None`` / ``tuple[X, ...]`` / ``tuple[X, Y]``;
* ``Annotated[int, Range(1)]`` (aliases ``PosInt``, ``NonNegInt``, ``PosFloat``, ``NonNegFloat``,
  ``Fraction``): a numeric range;
* a nested config dataclass: a section, validated recursively.

``coerce`` checks a JSON-like value (what ``Config.from_dict`` and ``Config.replace`` get), ``parse_text``
parses a command-line string (``--set key=value``) to the field's type. Errors are ``InLocError``s that
name the dotted key and the allowed values.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import dataclass, fields, is_dataclass
from functools import lru_cache
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from .errors import InLocError


@dataclass(frozen=True)
class Range:
    """Allowed numeric interval of a field: ``lo <= v <= hi`` (``lo < v`` when ``lo_open``)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False

    def check(self, v: float, key: str) -> None:
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            raise InLocError(f"config {key}: must be {'>' if self.lo_open else '>='} {self.lo:g}, got {v!r}")
        if self.hi is not None and v > self.hi:
            raise InLocError(f"config {key}: must be <= {self.hi:g}, got {v!r}")


PosInt = Annotated[int, Range(1)]
NonNegInt = Annotated[int, Range(0)]
PosFloat = Annotated[float, Range(0, lo_open=True)]
NonNegFloat = Annotated[float, Range(0)]
Fraction = Annotated[float, Range(0, 1)]


@lru_cache(maxsize=None)
def field_hints(cls: type) -> dict[str, Any]:
    """Resolved annotations (with ``Annotated`` extras) of a config dataclass."""
    return typing.get_type_hints(cls, include_extras=True)


def did_you_mean(name: str, choices) -> str:
    close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _split(hint: Any) -> tuple[Any, list[Range]]:
    """(bare type, ranges) of a possibly ``Annotated`` hint."""
    if get_origin(hint) is Annotated:
        base, *meta = get_args(hint)
        return base, [m for m in meta if isinstance(m, Range)]
    return hint, []


def _is_union(t: Any) -> bool:
    return get_origin(t) in (Union, types.UnionType)


def describe(hint: Any) -> str:
    """A short human description of the allowed values."""
    t, ranges = _split(hint)
    if _is_union(t):
        return " or ".join(describe(a) for a in get_args(t))
    if t is type(None):
        return "none"
    if get_origin(t) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(t))
    if get_origin(t) is tuple:
        args = get_args(t)
        inner = describe(args[0]) if len(args) == 2 and args[1] is Ellipsis else ", ".join(describe(a) for a in args)
        return f"a list of ({inner})"
    name = "true or false" if t is bool else getattr(t, "__name__", str(t))
    for r in ranges:
        if r.lo is not None:
            name += f" {'>' if r.lo_open else '>='} {r.lo:g}"
        if r.hi is not None:
            name += f" <= {r.hi:g}"
    return name


def coerce(value: Any, hint: Any, key: str) -> Any:
    """``value`` checked against ``hint`` and converted (list -> tuple, int -> float); raises InLocError."""
    t, ranges = _split(hint)
    if _is_union(t):
        args = get_args(t)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(value, a, key)
            except InLocError:
                pass
        raise InLocError(f"config {key}: expected {describe(hint)}, got {value!r}")
    if get_origin(t) is Literal:
        choices = get_args(t)
        if isinstance(value, bool) or value not in choices:
            raise InLocError(
                f"config {key}: {value!r} is not allowed; choose {describe(t)}" + did_you_mean(value, choices)
            )
        return value
    if is_dataclass(t):
        if is_dataclass(value) and not isinstance(value, type):
            value = dataclasses.asdict(value)
        if not isinstance(value, dict):
            raise InLocError(f"config {key}: expected a section (mapping), got {value!r}")
        return from_dict(t, value, key)
    if get_origin(t) is tuple:
        if not isinstance(value, (list, tuple)):
            raise InLocError(f"config {key}: expected {describe(t)}, got {value!r}")
        args = get_args(t)
        if len(args) == 2 and args[1] is Ellipsis:
            out = tuple(coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        else:
            if len(value) != len(args):
                raise InLocError(f"config {key}: expected {len(args)} values, got {len(value)}")
            out = tuple(coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        return out
    if t is bool:
        if not isinstance(value, bool):
            raise InLocError(f"config {key}: expected true or false, got {value!r}")
        return value
    if t is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InLocError(f"config {key}: expected an integer, got {value!r}")
    elif t is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InLocError(f"config {key}: expected a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise InLocError(f"config {key}: NaN is not allowed")
    elif t is str:
        if not isinstance(value, str):
            raise InLocError(f"config {key}: expected a string, got {value!r}")
    for r in ranges:
        r.check(value, key)
    return value


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def parse_text(text: str, hint: Any, key: str) -> Any:
    """A command-line string parsed to the field's type (then checked by ``coerce``)."""
    s = text.strip()
    t, _ = _split(hint)
    if _is_union(t):
        args = get_args(t)
        if type(None) in args and s.lower() in ("none", "null", ""):
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(parse_text(s, a, key), hint, key)
            except InLocError:
                pass
        raise InLocError(f"config {key}: expected {describe(hint)}, got {text!r}")
    if get_origin(t) is Literal:
        return coerce(s, t, key)
    if get_origin(t) is tuple:
        inner = s[1:-1] if s[:1] in "([" and s[-1:] in ")]" else s
        parts = [p for p in (x.strip() for x in inner.split(",")) if p]
        args = get_args(t)
        elem = [args[0]] * len(parts) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(elem) != len(parts):
            raise InLocError(f"config {key}: expected {len(elem)} comma-separated values, got {text!r}")
        return coerce(tuple(parse_text(p, a, f"{key}[{i}]") for i, (p, a) in enumerate(zip(parts, elem))), hint, key)
    try:
        if t is bool:
            if s.lower() not in _TRUE + _FALSE:
                raise ValueError
            v: Any = s.lower() in _TRUE
        elif t is int:
            v = int(s)
        elif t is float:
            v = float(s)
        else:
            v = s
    except ValueError:
        raise InLocError(f"config {key}: expected {describe(hint)}, got {text!r}") from None
    return coerce(v, hint, key)


def from_dict(cls: type, d: dict[str, Any], prefix: str = "") -> Any:
    """An instance of config dataclass ``cls`` from a (possibly partial) dict; unknown keys rejected."""
    hints = field_hints(cls)
    names = [f.name for f in fields(cls) if f.init]
    kwargs = {}
    for name, value in d.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in names:
            close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
            hint = f" (did you mean {(prefix + '.' if prefix else '') + close[0]!r}?)" if close else ""
            raise InLocError(f"unknown config key {key!r}{hint}")
        kwargs[name] = coerce(value, hints[name], key)
    return cls(**kwargs)


def check(obj: Any, prefix: str = "") -> None:
    """Validate an already built config tree (e.g. a preset made by attribute assignment)."""
    hints = field_hints(type(obj))
    for f in fields(obj):
        key = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(obj, f.name)
        if is_dataclass(value):
            check(value, key)
        else:
            coerce(value, hints[f.name], key)


def all_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of a config dataclass (sections and leaves)."""
    out = []
    for name, hint in field_hints(cls).items():
        key = f"{prefix}.{name}" if prefix else name
        out.append(key)
        t, _ = _split(hint)
        if is_dataclass(t):
            out += all_keys(t, key)
    return out


def hint_of(cls: type, dotted: str) -> Any:
    """The type hint of a dotted key; unknown keys rejected with a "did you mean"."""
    t: Any = cls
    for part in dotted.split("."):
        hints = field_hints(t) if is_dataclass(t) else {}
        if part not in hints:
            raise InLocError(f"unknown config key {dotted!r}" + did_you_mean(dotted, all_keys(cls)))
        hint = hints[part]
        t, _ = _split(hint)
    return hint
