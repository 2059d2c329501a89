"""Settings dataclasses: one docstring per field, validated once, unknown keys rejected.

Usage::

    @dataclass(frozen=True)
    class MPCSettings:
        horizon: int = setting(20, "prediction horizon H [steps]", check=positive)

    s = from_mapping(MPCSettings, {"horizon": 30}, where="[mpc] in race.toml")

:func:`from_mapping` rejects a key that is not a field (with a "did you mean" suggestion, or why it
was removed when the class lists it in a ``removed_keys`` mapping of key -> reason), checks
types (``int`` is accepted where ``float`` is expected, ``bool`` never counts as a number), recurses
into nested settings dataclasses, and runs each field's ``check``. Every failure raises
:class:`~llampc.errors.ConfigError` with a one-line message that names the key and where it came from.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import types
import typing
from dataclasses import field
from typing import Any, Callable, Collection, Mapping

from .errors import ConfigError, LlampcInputError


def setting(default, doc: str, check: Callable[[Any], str | None] | None = None, **kw):
    """A dataclass field with a docstring and an optional validator.

    ``check(value)`` returns ``None`` when the value is fine, or a short phrase saying what it
    must be (``"must be > 0"``).
    """
    meta = {"doc": doc, "check": check}
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta, **kw)
    return field(default=default, metadata=meta, **kw)


# -- common checks ---------------------------------------------------------------------------
def positive(v):
    return None if v > 0 else "must be > 0"


def non_negative(v):
    return None if v >= 0 else "must be >= 0"


def in_range(lo, hi, lo_open=False, hi_open=False):
    def check(v):
        ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        if ok:
            return None
        return f"must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    return check


def integer(lo=None, hi=None):
    """Check: an integer (``int`` or a numpy integer, never a ``bool``) in ``[lo, hi]``; a bound of
    ``None`` is open. Use it for settings fields and, through :func:`check_value`, for arguments."""
    if lo is not None and hi is not None:
        want = f"must be an integer in [{lo}, {hi}]"
    elif lo is not None:
        want = f"must be an integer >= {lo}"
    elif hi is not None:
        want = f"must be an integer <= {hi}"
    else:
        want = "must be an integer"

    def check(v):
        ok = (isinstance(v, numbers.Integral) and not isinstance(v, bool)
              and (lo is None or v >= lo) and (hi is None or v <= hi))
        return None if ok else want
    return check


def check_value(what: str, value, check: Callable[[Any], str | None]) -> None:
    """Raise :class:`~llampc.errors.LlampcInputError` ``"{what} = {value!r}: {phrase}"`` when
    ``check(value)`` objects (a function argument checked like a settings field)."""
    msg = check(value)
    if msg:
        raise LlampcInputError(f"{what} = {value!r}: {msg}")


def one_of(*choices):
    def check(v):
        return None if v in choices else f"must be one of {', '.join(map(repr, choices))}"
    return check


def suggest(name: str, known) -> str:
    """`` (did you mean 'x'?)`` for the closest known name, or an empty string."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def validate(obj) -> None:
    """Run the field checks of a settings dataclass instance (call from ``__post_init__``)."""
    where = type(obj).__name__
    for f in dataclasses.fields(obj):
        check = f.metadata.get("check")
        v = getattr(obj, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{where}.{f.name} = {v!r}: must be finite")
        if v is None and f.init:  # None only where the annotation allows it (a direct call, no from_mapping)
            tp = typing.get_type_hints(type(obj))[f.name]
            if not _type_ok(None, tp)[0]:
                raise ConfigError(f"{where}.{f.name} = None: expected {_type_name(tp)}")
        if check is not None and v is not None:
            try:
                msg = check(v)
            except (TypeError, ValueError):  # e.g. a str compared with a number: a direct call, no from_mapping
                msg = f"has the wrong type ({type(v).__name__})"
            if msg:
                raise ConfigError(f"{where}.{f.name} = {v!r}: {msg}")


def _type_ok(value, tp) -> tuple[bool, Any]:
    """Whether ``value`` fits the annotation ``tp``; returns the (possibly coerced) value."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return True, value
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            ok, v = _type_ok(value, arg)
            if ok:
                return True, v
        return False, value
    if tp is type(None):
        return value is None, value
    if tp is bool:
        return isinstance(value, bool), value
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return True, float(value)
        return False, value
    if tp is str:
        return isinstance(value, str), value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False, value
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                return False, value
            out = [_type_ok(v, a) for v, a in zip(value, args, strict=True)]
        else:
            a = args[0] if args else Any
            out = [_type_ok(v, a) for v in value]
        if all(ok for ok, _ in out):
            return True, origin(v for _, v in out)
        return False, value
    if origin is dict or tp is dict:
        return isinstance(value, Mapping), dict(value) if isinstance(value, Mapping) else value
    if isinstance(tp, type):
        return isinstance(value, tp), value
    return True, value


def from_mapping(cls, mapping: Mapping[str, Any] | None, where: str = "", exclude: Collection[str] = ()):
    """Build settings ``cls`` from a mapping (e.g. a TOML table), strictly.

    Unknown keys, wrong types and out-of-range values raise :class:`ConfigError`. The fields named in
    ``exclude`` count as unknown keys here (they are set elsewhere, e.g. at the top level of a race).
    """
    mapping = {} if mapping is None else mapping
    label = where or cls.__name__
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{label}: expected a table of settings, got {type(mapping).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name not in exclude}
    kwargs = {}
    removed = getattr(cls, "removed_keys", {})
    for key, value in mapping.items():
        if key in removed and key not in fields:
            raise ConfigError(f"{label}: {key!r} was removed: {removed[key]}; delete it from the table")
        if key not in fields:
            raise ConfigError(f"{label}: unknown key {key!r}{suggest(key, fields)}; "
                              f"known keys: {', '.join(fields)}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = from_mapping(tp, value, f"{label}.{key}")
            continue
        ok, coerced = _type_ok(value, tp)
        if not ok:
            raise ConfigError(f"{label}.{key} = {value!r}: expected {_type_name(tp)}, "
                              f"got {type(value).__name__}")
        kwargs[key] = coerced
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}" if where else str(e)) from None


def _type_name(tp) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def describe(cls) -> list[tuple[str, Any, str]]:
    """``(name, default, doc)`` for every field of a settings dataclass (for docs and ``--help``)."""
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        out.append((f.name, default, f.metadata.get("doc", "")))
    return out


def to_dict(obj) -> dict:
    """Settings dataclass (nested) to a plain dict, e.g. for ``summary.json``."""
    return dataclasses.asdict(obj)
