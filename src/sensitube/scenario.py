"""Strict reading of scenario files (TOML).

A scenario is a TOML table checked against a schema: a mapping from key to
:class:`Field` (or to a nested schema for a sub-table, or :class:`TableList` for an
array of tables such as ``[[case]]``). Unknown keys, wrong types, non-finite numbers,
values below their minimum, vectors of the wrong length, empty table lists, broken TOML
and missing files all raise :class:`ScenarioError`, whose message names the file and
the key. The CLI prints it as one line and exits with code 2.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ScenarioError", "Field", "TableList", "load_scenario", "resolve"]


class ScenarioError(ValueError):
    """A scenario file or value is not acceptable; the message names file and key."""


@dataclass(frozen=True)
class Field:
    """One scenario value.

    ``kind`` is ``"float"``, ``"int"``, ``"bool"``, ``"str"`` or ``"vector"`` (a list
    of floats of ``length`` entries, any length when ``None``). ``minimum`` bounds
    numbers and vector entries from below; ``exclusive`` makes the bound strict.
    """

    kind: str
    default: Any = None
    minimum: float | None = None
    exclusive: bool = False
    length: int | None = None
    choices: tuple[str, ...] | None = None
    help: str = ""


@dataclass(frozen=True)
class TableList:
    """An array of tables (``[[name]]``), each checked against ``schema``; never empty."""

    schema: dict
    default: tuple = ()


def _number(value, where: str, field: Field) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    if field.kind == "int" and not isinstance(value, int):
        raise ScenarioError(f"{where}: expected an integer, got {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(f"{where}: expected a finite number, got {value!r}")
    if field.minimum is not None:
        too_small = value <= field.minimum if field.exclusive else value < field.minimum
        if too_small:
            relation = ">" if field.exclusive else ">="
            raise ScenarioError(f"{where}: must be {relation} {field.minimum:g}, got {value!r}")
    return int(value) if field.kind == "int" else float(value)


def _where(source: str, key: str) -> str:
    return f"{source}: key '{key}'"


def _value(value, source: str, key: str, field: Field):
    where = _where(source, key)
    if field.kind in ("float", "int"):
        return _number(value, where, field)
    if field.kind == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: expected true or false, got {value!r}")
        return value
    if field.kind == "str":
        if not isinstance(value, str):
            raise ScenarioError(f"{where}: expected a string, got {value!r}")
        if field.choices and value not in field.choices:
            raise ScenarioError(f"{where}: expected one of {', '.join(field.choices)}, got {value!r}")
        return value
    if field.kind == "vector":
        if not isinstance(value, list):
            raise ScenarioError(f"{where}: expected a list of numbers, got {type(value).__name__}")
        if field.length is not None and len(value) != field.length:
            raise ScenarioError(f"{where}: expected {field.length} numbers, got {len(value)}")
        entry = Field("float", minimum=field.minimum, exclusive=field.exclusive)
        return [_number(v, _where(source, f"{key}[{i}]"), entry) for i, v in enumerate(value)]
    raise AssertionError(f"unknown field kind {field.kind!r}")


def resolve(data: dict, schema: dict, source: str, prefix: str = "") -> dict:
    """Check ``data`` against ``schema`` and fill in defaults; returns a new dict."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: key '{prefix.rstrip('.')}': expected a table")
    unknown = sorted(set(data) - set(schema))
    if unknown:
        raise ScenarioError(
            f"{source}: unknown key '{prefix}{unknown[0]}' (allowed: {', '.join(sorted(schema))})"
        )
    resolved = {}
    for key, spec in schema.items():
        where = _where(source, prefix + key)
        if isinstance(spec, dict):
            resolved[key] = resolve(data.get(key, {}), spec, source, f"{prefix}{key}.")
        elif isinstance(spec, TableList):
            tables = data.get(key, None)
            if tables is None:
                tables = [dict(t) for t in spec.default]
            if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
                raise ScenarioError(f"{where}: expected an array of tables ([[{key}]])")
            if not tables:
                raise ScenarioError(f"{where}: the list is empty; give at least one [[{key}]]")
            resolved[key] = [resolve(t, spec.schema, source, f"{prefix}{key}[{i}].")
                             for i, t in enumerate(tables)]
        elif key in data:
            resolved[key] = _value(data[key], source, prefix + key, spec)
        else:
            resolved[key] = spec.default
    return resolved


def load_scenario(path: str | Path | None, schema: dict, overrides: dict | None = None) -> dict:
    """Read ``path`` (or nothing, for the defaults), apply ``overrides`` (CLI flags that
    are not ``None``), and check everything against ``schema``."""
    data: dict = {}
    source = "<defaults>"
    if path is not None:
        source = str(path)
        file = Path(path)
        if not file.is_file():
            raise ScenarioError(f"{source}: scenario file not found")
        try:
            data = tomllib.loads(file.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
            raise ScenarioError(f"{source}: not valid TOML: {error}") from None
    for key, value in (overrides or {}).items():
        if value is not None:
            data[key] = value
    return resolve(data, schema, source)
