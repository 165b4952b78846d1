"""Typed access to a scenario's raw TOML tables: each helper checks one value and raises
`ScenarioError` naming the field (its dotted path, e.g. robots.3.mpc.H) when it is wrong."""

from __future__ import annotations

import math
from typing import Any


class ScenarioError(ValueError):
    """A bad scenario; str(error) is one line that starts with the field's name."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field



MISSING = object()


def describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


def require(table: dict, key: str, field: str) -> Any:
    if key not in table:
        raise ScenarioError(field, "missing")
    return table[key]


def as_number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(field, f"must be a number, got {describe(value)}")
    if not math.isfinite(value):
        raise ScenarioError(field, f"must be finite, got {value}")
    return float(value)


def as_integer(value: Any, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(field, f"must be an integer, got {describe(value)}")
    return value


def as_string(value: Any, field: str) -> str:
    if not isinstance(value, str) or not value:
        raise ScenarioError(field, f"must be a non-empty string, got {describe(value)}")
    return value


def as_vector(value: Any, field: str, length: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != length:
        raise ScenarioError(field, f"must be a list of {length} numbers, got {describe(value)}")
    return tuple(as_number(x, f"{field}[{i}]") for i, x in enumerate(value))


def as_table(value: Any, field: str) -> dict:
    if not isinstance(value, dict):
        raise ScenarioError(field, f"must be a table, got {describe(value)}")
    return value


def check_keys(table: dict, allowed: tuple[str, ...], where: str) -> None:
    for key in table:
        if key not in allowed:
            prefix = f"{where}." if where else ""
            raise ScenarioError(f"{prefix}{key}", f"unknown key (expected one of: {', '.join(allowed)})")


def positive(x: float, field: str) -> float:
    if not x > 0:
        raise ScenarioError(field, f"must be > 0, got {x}")
    return x


def as_interval(value: Any, field: str) -> tuple[float, float]:
    lo, hi = as_vector(value, field, 2)
    if lo > hi:
        raise ScenarioError(field, f"lower bound {lo} exceeds upper bound {hi}")
    return lo, hi

