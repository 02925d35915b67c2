"""JSON Schemas of what sofdata writes.

They live in the repository's top-level ``schemas/`` folder; ``sofdata/schemas`` links to it, so the
same files are package data of the installed wheel (``pyproject.toml``) and of an editable checkout.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "schemas"  # sofdata/schemas


@cache
def load_schema(name: str) -> dict[str, Any]:
    path = SCHEMA_DIR / f"{name}.schema.json"
    if not path.exists():
        raise ConfigError(f"schema {name!r} not found at {path}")
    return json.loads(path.read_text())
