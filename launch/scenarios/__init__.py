"""The shipped scenarios (this folder's *.toml): `fleet list`, and a name in place of a path."""

from __future__ import annotations

import tomllib
from pathlib import Path

from protocol.scenario import ScenarioError

SHIPPED = Path(__file__).resolve().parent


def resolve(name_or_path: str | Path) -> Path:
    """A scenario file: the path itself if it exists, else the shipped scenario of that name
    (`fleet run paper-c-chain5`); raises ScenarioError."""
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = SHIPPED / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    raise ScenarioError(str(name_or_path), "no such file, nor a shipped scenario of that name (see `fleet list`)")


def shipped() -> list[tuple[str, str]]:
    """(name, description) of every shipped scenario."""
    out = []
    for path in sorted(SHIPPED.glob("*.toml")):
        head = tomllib.loads(path.read_text()).get("scenario", {})
        out.append((path.stem, head.get("description", "")))
    return out

