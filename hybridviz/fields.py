"""Typed reading of a parsed TOML table, for validating files at the boundary.

Each getter names the full field path (``robots[0].links[2].length``) in the error it raises, so a
loader can turn one :class:`FieldError` into a one-line message naming the file, the field and what
was expected.
"""

from __future__ import annotations

import math
from typing import Any


class FieldError(Exception):
    """A field of the table is missing or has the wrong type or value."""

    def __init__(self, field_name: str, message: str):
        super().__init__(message)
        self.field = field_name
        self.message = message


class Fields:
    """A TOML table read with typed getters that name the full field path on error."""

    def __init__(self, raw: Any, path: str):
        if not isinstance(raw, dict):
            raise FieldError(path or "(top level)", "expected a table")
        self.raw = raw
        self.path = path
        self.used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def _get(self, key: str, default: Any) -> Any:
        self.used.add(key)
        if key not in self.raw:
            if default is REQUIRED:
                raise FieldError(self._name(key), "missing (this field is required)")
            return default
        return self.raw[key]

    def string(self, key: str, default: Any = None, choices: tuple[str, ...] | None = None,
               max_length: int | None = None) -> str:
        value = self._get(key, REQUIRED if default is None else default)
        if not isinstance(value, str) or not value:
            raise FieldError(self._name(key), f"expected a non-empty string, got {_short(value)}")
        if max_length is not None and len(value) > max_length:
            raise FieldError(self._name(key), f"expected at most {max_length} characters, got {len(value)}")
        if choices is not None and value not in choices:
            raise FieldError(self._name(key), f"expected one of {', '.join(choices)}, got {_short(value)}")
        return value

    def number(self, key: str, default: Any = None, minimum: float | None = None,
               positive: bool = False, maximum: float | None = None, unit: str = "",
               integer: bool = False, below: float | None = None) -> float:
        """Read a finite number; `positive` (> 0), `minimum`, `maximum` (inclusive), `below` (strict)."""
        value = self._get(key, REQUIRED if default is None else default)
        number = _finite(value)
        if number is None or (integer and not isinstance(value, int)):
            kind = "an integer" if integer else "a finite number"
            raise FieldError(self._name(key), f"expected {kind}, got {_short(value)}")
        units = f" {unit}" if unit else ""
        if positive and number <= 0:
            raise FieldError(self._name(key), f"expected a number > 0{units}, got {_short(value)}")
        if minimum is not None and number < minimum:
            raise FieldError(self._name(key), f"expected a number >= {minimum:g}{units}, got {_short(value)}")
        if maximum is not None and number > maximum:
            raise FieldError(self._name(key), f"expected a number <= {maximum:g}{units}, got {_short(value)}")
        if below is not None and number >= below:
            raise FieldError(self._name(key), f"expected a number < {below:g}{units}, got {_short(value)}")
        return number

    def boolean(self, key: str, default: bool) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise FieldError(self._name(key), f"expected true or false, got {_short(value)}")
        return value

    def vector(self, key: str, length: int, default: Any = None, unit: bool = False,
               bound: float | None = None, units: str = "") -> tuple:
        """Read `length` finite numbers, each within +-`bound` if given (normalised if `unit`)."""
        value = self._get(key, REQUIRED if default is None else default)
        return _as_vector(value, self._name(key), length, unit, bound, units)

    def vectors(self, key: str, length: int, what: str, bound: float | None = None, units: str = "",
                max_count: int = 1000) -> tuple[tuple[float, ...], ...]:
        """Read a non-empty list of at most `max_count` vectors of `length` numbers each."""
        value = self._get(key, REQUIRED)
        if not isinstance(value, list) or not value:
            raise FieldError(self._name(key), f"expected a non-empty list of {what}")
        if len(value) > max_count:
            raise FieldError(self._name(key), f"expected at most {max_count} {what}, got {len(value)}")
        return tuple(_as_vector(v, f"{self._name(key)}[{i}]", length, False, bound, units)
                     for i, v in enumerate(value))

    def strings(self, key: str, default: Any = None) -> tuple[str, ...]:
        value = self._get(key, REQUIRED if default is None else default)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise FieldError(self._name(key), f"expected a list of strings, got {_short(value)}")
        return tuple(value)

    def table(self, key: str, required: bool = True) -> "Fields | None":
        value = self._get(key, REQUIRED if required else None)
        if value is None:
            return None
        return Fields(value, self._name(key))

    def tables(self, key: str, required: bool = True, max_count: int | None = None) -> list["Fields"]:
        value = self._get(key, REQUIRED if required else [])
        if not isinstance(value, list) or (required and not value):
            raise FieldError(self._name(key), "expected a non-empty array of tables ([[...]])")
        if max_count is not None and len(value) > max_count:
            raise FieldError(self._name(key), f"expected at most {max_count} entries, got {len(value)}")
        return [Fields(v, f"{self._name(key)}[{i}]") for i, v in enumerate(value)]

    def finish(self) -> None:
        unknown = sorted(set(self.raw) - self.used)
        if unknown:
            where = self.path or "the top level"
            raise FieldError(self._name(unknown[0]),
                              f"unknown field in {where} (known: {', '.join(sorted(self.used))})")


REQUIRED = object()


def _finite(value: Any) -> float | None:
    """Return `value` as a finite float, or None (not a number, a bool, infinite, NaN, too large)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:  # an integer literal of hundreds of digits
        return None
    return number if math.isfinite(number) else None


def _short(value: Any) -> str:
    """Return repr(value), cut to 60 characters so a message stays one readable line."""
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # an integer too long to print, a deeply nested list
        text = f"a {type(value).__name__} that is too large to show"
    text = " ".join(text.split())
    return text if len(text) <= 60 else text[:57] + "..."


def _as_vector(value: Any, name: str, length: int, unit: bool = False, bound: float | None = None,
               units: str = "") -> tuple[float, ...]:
    """Return `value` as `length` finite floats (normalised if `unit`), or raise FieldError for `name`."""
    numbers = ([_finite(v) for v in value] if isinstance(value, (list, tuple)) and len(value) == length
               else None)
    if numbers is None or any(v is None for v in numbers):
        raise FieldError(name, f"expected a list of {length} finite numbers, got {_short(value)}")
    if bound is not None and any(abs(v) > bound for v in numbers):
        suffix = f" {units}" if units else ""
        raise FieldError(name, f"expected numbers between -{bound:g} and {bound:g}{suffix}, got {_short(value)}")
    vec = tuple(numbers)
    if unit:
        norm = math.hypot(*vec)
        if norm < 1e-9:
            raise FieldError(name, "expected a non-zero direction")
        vec = tuple(v / norm for v in vec)
    return vec
