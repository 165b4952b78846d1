"""Scenario files: read (TOML, then `--set` overrides on the raw tables, then `parse`), and
written back (`dumps`, for a scenario handed to another host or a test's variant)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from protocol.keys import NAME
from protocol.scenario.fields import ScenarioError
from protocol.scenario.model import Scenario
from protocol.scenario.parse import parse


def parse_override(text: str) -> tuple[list[str], Any]:
    """'section.key=value' -> (['section', 'key'], value); value is TOML (a bare word is a string)."""
    path, sep, value_text = text.partition("=")
    if not sep or not path.strip():
        raise ScenarioError(text, "an override reads section.key=value")
    try:
        value = tomllib.loads(f"v = {value_text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = value_text.strip()
    return [p for p in path.strip().split(".")], value


def apply_override(raw: dict, path: list[str], value: Any) -> None:
    field = ".".join(path)
    node: Any = raw
    parts = list(path)
    while len(parts) > 1:
        part = parts.pop(0)
        if node is raw and part == "robots":
            rid = parts.pop(0)
            matches = [r for r in raw.get("robots", []) if isinstance(r, dict) and r.get("id") == rid]
            if not matches:
                raise ScenarioError(field, f"no robot with id {rid!r}")
            node = matches[0]
            continue
        if not isinstance(node, dict):
            raise ScenarioError(field, "does not name a table")
        node = node.setdefault(part, {})
    if not isinstance(node, dict) or not parts:
        raise ScenarioError(field, "does not name a table key")
    node[parts[0]] = value


def dumps(raw: dict) -> str:
    """Raw scenario tables back to TOML (numbers, strings, lists and tables of them)."""
    def key(k):
        return k if NAME.match(str(k)) else json.dumps(str(k))

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{key(k)} = {value(x)}" for k, x in v.items()) + "}"
        return repr(v)

    lines = []
    sections = ("scenario", "defaults", "faults", "supervision", "placement", "plant")
    for section in sections:
        table = raw.get(section)
        if not isinstance(table, dict):
            continue
        plain = {k: v for k, v in table.items() if not isinstance(v, dict)}
        lines += [f"[{section}]", *(f"{key(k)} = {value(v)}" for k, v in plain.items()), ""]
        for name, sub in table.items():
            if isinstance(sub, dict):
                lines += [f"[{section}.{key(name)}]", *(f"{key(k)} = {value(v)}" for k, v in sub.items()), ""]
    for table_name in ("robots", "obstacles"):
        items = raw.get(table_name, [])
        for item in items if isinstance(items, list) else []:
            if isinstance(item, dict):
                lines += [f"[[{table_name}]]", *(f"{key(k)} = {value(v)}" for k, v in item.items()), ""]
    for name, v in raw.items():  # anything else (invalid, but kept so validation can name it)
        if name not in (*sections, "robots", "obstacles") or not isinstance(v, (dict, list)):
            lines.insert(0, f"{key(name)} = {value(v)}")
    return "\n".join(lines) + "\n"



def load(path: str | Path, overrides: list[str] = ()) -> Scenario:
    """Read, override and validate a scenario file; raises ScenarioError."""
    return parse(load_raw(path, overrides))


def load_raw(path: str | Path, overrides: list[str] = ()) -> dict:
    """A scenario file's tables with the overrides applied, not yet validated; raises ScenarioError."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(str(path), "no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ScenarioError(str(path), f"not valid TOML: {error}") from None
    for text in overrides:
        apply_override(raw, *parse_override(text))
    return raw

