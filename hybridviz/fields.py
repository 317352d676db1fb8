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

    def string(self, key: str, default: Any = None, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(key, REQUIRED if default is None else default)
        if not isinstance(value, str) or not value:
            raise FieldError(self._name(key), f"expected a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise FieldError(self._name(key), f"expected one of {', '.join(choices)}, got {value!r}")
        return value

    def number(self, key: str, default: Any = None, minimum: float | None = None,
               positive: bool = False) -> float:
        value = self._get(key, REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise FieldError(self._name(key), f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise FieldError(self._name(key), f"expected a number > 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise FieldError(self._name(key), f"expected a number >= {minimum}, got {value!r}")
        return float(value)

    def boolean(self, key: str, default: bool) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise FieldError(self._name(key), f"expected true or false, got {value!r}")
        return value

    def vector(self, key: str, length: int, default: Any = None, unit: bool = False) -> tuple:
        value = self._get(key, REQUIRED if default is None else default)
        return _as_vector(value, self._name(key), length, unit)

    def vectors(self, key: str, length: int, what: str) -> tuple[tuple[float, ...], ...]:
        """Read a non-empty list of vectors of `length` numbers each."""
        value = self._get(key, REQUIRED)
        if not isinstance(value, list) or not value:
            raise FieldError(self._name(key), f"expected a non-empty list of {what}")
        return tuple(_as_vector(v, f"{self._name(key)}[{i}]", length) for i, v in enumerate(value))

    def strings(self, key: str, default: Any = None) -> tuple[str, ...]:
        value = self._get(key, REQUIRED if default is None else default)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise FieldError(self._name(key), f"expected a list of strings, got {value!r}")
        return tuple(value)

    def table(self, key: str, required: bool = True) -> "Fields | None":
        value = self._get(key, REQUIRED if required else None)
        if value is None:
            return None
        return Fields(value, self._name(key))

    def tables(self, key: str, required: bool = True) -> list["Fields"]:
        value = self._get(key, REQUIRED if required else [])
        if not isinstance(value, list) or (required and not value):
            raise FieldError(self._name(key), "expected a non-empty array of tables ([[...]])")
        return [Fields(v, f"{self._name(key)}[{i}]") for i, v in enumerate(value)]

    def finish(self) -> None:
        unknown = sorted(set(self.raw) - self.used)
        if unknown:
            where = self.path or "the top level"
            raise FieldError(self._name(unknown[0]),
                              f"unknown field in {where} (known: {', '.join(sorted(self.used))})")


REQUIRED = object()


def _as_vector(value: Any, name: str, length: int, unit: bool = False) -> tuple[float, ...]:
    """Return `value` as `length` finite floats (normalised if `unit`), or raise FieldError for `name`."""
    ok = isinstance(value, (list, tuple)) and len(value) == length and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value
    )
    if not ok:
        raise FieldError(name, f"expected a list of {length} finite numbers, got {value!r}")
    vec = tuple(float(v) for v in value)
    if unit:
        norm = math.hypot(*vec)
        if norm < 1e-9:
            raise FieldError(name, "expected a non-zero direction")
        vec = tuple(v / norm for v in vec)
    return vec
