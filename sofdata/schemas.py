"""JSON Schemas of what sofdata writes (they live in the repository's ``schemas/`` folder)."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "schemas"


@cache
def load_schema(name: str) -> dict[str, Any]:
    path = SCHEMA_DIR / f"{name}.schema.json"
    if not path.exists():
        raise ConfigError(f"schema {name!r} not found at {path}")
    return json.loads(path.read_text())
