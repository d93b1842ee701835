"""The schema's machinery: typed fields with a doc and a range, their checks and one-line
errors, and the record of which keys a run read (for ``facejax run``'s unread-key report)."""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import difflib
import functools
import math
import numbers
import types
import typing
from typing import Any, ClassVar, Literal

from facejax.errors import FacejaxError

# ----------------------------------------------------------------------------- errors


class ConfigError(FacejaxError):
    """A bad config value: ``[SOURCE:]section.key: expected X, got Y`` (one line)."""

    def __init__(self, key: str, expected: str, got: str, source: str | None = None):
        self.key, self.expected, self.got, self.source = key, expected, got, source
        prefix = f"{source}:" if source else ""
        super().__init__(f"{prefix}{key}: expected {expected}, got {got}")

    def at(self, source: str) -> ConfigError:
        """The same error attributed to ``source`` (a file name, ``<overrides>``)."""
        return ConfigError(self.key, self.expected, self.got, source)


def _show(value: Any, limit: int = 60) -> str:
    """A short one-line rendering of any value for an error message."""
    if isinstance(value, bool):
        return repr(value)
    if isinstance(value, int) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    try:
        text = repr(value)
    except Exception:  # huge ints inside containers, recursion: name the type instead
        return f"a {type(value).__name__}"
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _name(key: Any) -> str:
    """A key as it appears in an error's ``section.key`` (quoted when it is not plain text)."""
    if isinstance(key, str) and key and key.isprintable() and len(key) <= 60:
        return key
    return _show(key)


def _suggest(key: Any, known) -> str:
    if not isinstance(key, str):
        return ""
    close = difflib.get_close_matches(key, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


# ----------------------------------------------------------------------------- field checks


@dataclasses.dataclass(frozen=True)
class Interval:
    """A range of numbers, e.g. ``Interval(0, None, False)`` for ``> 0``."""

    lo: float | None = None
    hi: float | None = None
    lo_closed: bool = True
    hi_closed: bool = True

    def __contains__(self, x) -> bool:
        if self.lo is not None and not (x >= self.lo if self.lo_closed else x > self.lo):
            return False
        return self.hi is None or (x <= self.hi if self.hi_closed else x < self.hi)

    def __str__(self) -> str:
        def num(v):
            return f"{v:g}" if isinstance(v, float) else str(v)

        if self.hi is None:
            return f"{'>=' if self.lo_closed else '>'} {num(self.lo)}"
        if self.lo is None:
            return f"{'<=' if self.hi_closed else '<'} {num(self.hi)}"
        return (f"in {'[' if self.lo_closed else '('}{num(self.lo)}, {num(self.hi)}"
                f"{']' if self.hi_closed else ')'}")


POSITIVE = Interval(0.0, None, False)
NONNEGATIVE = Interval(0.0, None)
FRACTION = Interval(0.0, 1.0, False, False)  # open (0, 1)
UNIT = Interval(0.0, 1.0)  # closed [0, 1]
SEED = Interval(0, 2**32 - 1)


def _f(default, doc: str, check: Interval | None = None, *, path: bool = False):
    """A config field: its default, a one-line doc with units, an optional range (element-wise
    for lists); ``path`` marks a file path (a non-empty string)."""
    return dataclasses.field(default=default, metadata={"doc": doc, "check": check,
                                                        "path": path})


class _Bad(Exception):
    """Internal: a value failed its type or range (the caller names the key)."""

    def __init__(self, expected: str | None = None):
        self.expected = expected


_NONE_TYPE = type(None)


def _unwrap_optional(tp):
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not _NONE_TYPE]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
        raise TypeError(f"unsupported config type {tp}")
    return tp, False


def describe(tp, check: Interval | None = None, path: bool = False) -> str:
    """What a value of config type ``tp`` must be, in words (the X of an error)."""
    tp, _ = _unwrap_optional(tp)
    origin = typing.get_origin(tp)
    rng = f" {check}" if check is not None else ""
    if origin is Literal:
        return "one of " + ", ".join(typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        elem = describe(args[0], check)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(elem)}"
        return f"a list of {len(args)} {_plural(elem)}"
    if tp is bool:
        return "true or false"
    if tp is int:
        return f"an integer{rng}"
    if tp is float:
        return f"a number{rng}"
    if tp is str:
        return "a file path (non-empty text)" if path else "a one-line string"
    raise TypeError(f"unsupported config type {tp}")


def _plural(what: str) -> str:
    for a, b in (("an integer", "integers"), ("a number", "numbers"),
                 ("a one-line string", "one-line strings"), ("true or false", "booleans")):
        if what.startswith(a):
            return b + what[len(a):]
    return f"values ({what})" if what.startswith("one of") else what


def _convert(value, tp, check: Interval | None, path: bool):
    """``value`` as config type ``tp`` (ints → floats, lists → tuples), or raise ``_Bad``."""
    tp, optional = _unwrap_optional(tp)
    if value is None:
        if optional:
            return None
        raise _Bad()
    origin = typing.get_origin(tp)
    if origin is Literal:
        if isinstance(value, str) and value in typing.get_args(tp):
            return value
        raise _Bad()
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise _Bad()
        args = typing.get_args(tp)
        if not (len(args) == 2 and args[1] is Ellipsis) and len(value) != len(args):
            raise _Bad()
        try:
            return tuple(_convert(v, args[0], check, path) for v in value)
        except _Bad:
            raise _Bad() from None  # the list's description, not an element's
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _Bad()
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _Bad()
        value = int(value)
        if check is not None and value not in check:
            raise _Bad()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _Bad()
        try:
            value = float(value)
        except (OverflowError, ValueError, TypeError):
            raise _Bad(f"a finite {describe(tp, check)[2:]}") from None
        if not math.isfinite(value):
            raise _Bad(f"a finite {describe(tp, check)[2:]}")
        if check is not None and value not in check:
            raise _Bad()
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _Bad()
        if any(ord(c) < 32 or 127 <= ord(c) < 160 or 0xD800 <= ord(c) < 0xE000 for c in value):
            raise _Bad()
        if path and not value.strip():
            raise _Bad()
        return value
    raise TypeError(f"unsupported config type {tp}")


@functools.cache
def _fields(cls) -> tuple[tuple[dataclasses.Field, Any], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f, hints[f.name]) for f in dataclasses.fields(cls))


# ----------------------------------------------------------------------------- sections


# The keys read while a kind runs (facejax run reports the set keys it never read).
_READS: contextvars.ContextVar[set[str] | None] = contextvars.ContextVar(
    "facejax_config_reads", default=None)


@functools.cache
def _field_names(cls) -> frozenset[str]:
    return frozenset(f.name for f in dataclasses.fields(cls))


@contextlib.contextmanager
def recording_reads():
    """Within the block, every read of a section's key is recorded: yields the set of dotted
    keys (``"fit.solver"``) read so far."""
    reads: set[str] = set()
    token = _READS.set(reads)
    try:
        yield reads
    finally:
        _READS.reset(token)


@contextlib.contextmanager
def _unrecorded():
    token = _READS.set(None)
    try:
        yield
    finally:
        _READS.reset(token)


def _without_recording(fn):
    """``fn`` reads the whole config (validation, dumps): not the reads of a kind."""
    @functools.wraps(fn)
    def call(*args, **kwargs):
        with _unrecorded():
            return fn(*args, **kwargs)

    return call



@dataclasses.dataclass(frozen=True)
class Section:
    """Base of the config sections: converts and checks every field on construction."""

    SECTION: ClassVar[str] = ""

    def __getattribute__(self, name: str):
        reads = _READS.get()
        if reads is not None and name in _field_names(type(self)):
            reads.add(f"{type(self).SECTION}.{name}")
        return object.__getattribute__(self, name)

    @_without_recording
    def __post_init__(self):
        for f, tp in _fields(type(self)):
            value = getattr(self, f.name)
            try:
                converted = _convert(value, tp, f.metadata["check"], f.metadata["path"])
            except _Bad as bad:
                expected = bad.expected or describe(tp, f.metadata["check"], f.metadata["path"])
                raise ConfigError(f"{self.SECTION}.{f.name}", expected, _show(value)) from None
            if converted is not value:
                object.__setattr__(self, f.name, converted)
        self._check()

    def _check(self) -> None:
        """Checks across fields; raise with :meth:`_bad`."""

    def _bad(self, key: str, expected: str):
        raise ConfigError(f"{self.SECTION}.{key}", expected, _show(getattr(self, key)))

    @classmethod
    def doc(cls) -> str:
        return (cls.__doc__ or "").strip().splitlines()[0]



def _plain(value):
    """A config value as plain data (tuples become lists)."""
    return [_plain(v) for v in value] if isinstance(value, tuple) else value
