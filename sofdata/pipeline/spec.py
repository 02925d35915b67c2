"""Pipeline files: YAML validated against ``schemas/pipeline.schema.json``, with ``--set`` overrides."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import jsonschema
import yaml

from sofdata.errors import ConfigError
from sofdata.store.schemas import load_schema

STAGES = ("ingest", "flow", "train-tokenizer", "tokenize", "train-policy", "train-flow2action", "train-bc",
          "train-skill2action", "train-idm", "evaluate")  # skill2action, idm: the paper's ablations
BUILTIN_DIR = Path(__file__).resolve().parents[1] / "pipelines"  # sofdata/pipelines links to the top-level pipelines/


def _key_path(error: jsonschema.ValidationError) -> str:
    return ".".join(str(p) for p in error.absolute_path) or "(top level)"


def _allowed_keys(schema: dict[str, Any], root: dict[str, Any]) -> set[str]:
    """The keys a mapping's schema names, its own and those of the ``#/$defs/...`` it builds on."""
    keys = set(schema.get("properties", {}))
    ref = schema.get("$ref", "")
    if ref.startswith("#/$defs/"):
        keys |= _allowed_keys(root["$defs"][ref.removeprefix("#/$defs/")], root)
    return keys


def validate(doc: Any, origin: str) -> dict[str, Any]:
    """Raise ConfigError naming the key and what is allowed, for the first problem found."""
    schema = load_schema("pipeline")
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(doc), key=lambda e: (len(list(e.absolute_path)), str(e.absolute_path)))
    if errors:
        err = errors[0]
        allowed = ""
        if err.validator == "enum":
            allowed = f"; allowed: {', '.join(map(str, err.validator_value))}"
        elif err.validator in ("additionalProperties", "unevaluatedProperties"):
            props = sorted(_allowed_keys(err.schema, schema))
            allowed = f"; allowed keys: {', '.join(props)}"
        raise ConfigError(f"{origin}: invalid pipeline at {_key_path(err)}: {err.message}{allowed}")
    stages = doc.get("stages") or {}
    if (stages.get("train-bc") or {}).get("pseudo_label") and not (stages.get("train-flow2action") or {}).get(
            "pseudo_label"):
        raise ConfigError(f"{origin}: stages.train-bc.pseudo_label reads the labeler of train-flow2action; set "
                          "stages.train-flow2action.pseudo_label: true")
    return doc


def apply_override(doc: dict[str, Any], assignment: str) -> None:
    """``stages.flow.estimator=dis`` (values parsed as YAML scalars/lists; list items by index)."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected key.path=value")
    key, raw = assignment.split("=", 1)
    value = yaml.safe_load(raw) if raw else ""
    parts = key.strip().split(".")
    if parts[0] in STAGES and parts[0] != "ingest":
        parts = ["stages", *parts]  # `--set flow.estimator=dis` is short for stages.flow.estimator
    node: Any = doc
    for i, part in enumerate(parts):
        where = ".".join(parts[:i]) or "the pipeline"
        if isinstance(node, list):
            if not part.lstrip("-").isdigit() or not -len(node) <= int(part) < len(node):
                raise ConfigError(f"--set {assignment!r}: {where} is a list of {len(node)} item(s); "
                                  f"{part!r} is not an index of it")
            key: Any = int(part)
        elif isinstance(node, dict):
            key = part
        else:
            raise ConfigError(f"--set {assignment!r}: {where} is a value ({node!r}), not a mapping or list")
        if i == len(parts) - 1:
            node[key] = value
        elif isinstance(node, dict):
            node = node.setdefault(key, [] if parts[i + 1].isdigit() else {})
        else:
            node = node[key]


def resolve(path_or_name: str | Path) -> Path:
    """A pipeline file path, or the name of a shipped one (``metaworld-mt9``)."""
    p = Path(path_or_name)
    if p.is_file():
        return p
    builtin = BUILTIN_DIR / f"{path_or_name}.yaml"
    if builtin.is_file():
        return builtin
    shipped = ", ".join(sorted(q.stem for q in BUILTIN_DIR.glob("*.yaml"))) if BUILTIN_DIR.is_dir() else "none"
    raise ConfigError(f"no pipeline file {path_or_name!r} (shipped pipelines: {shipped})")


def load_pipeline(path_or_name: str | Path, overrides: list[str] | None = None) -> dict[str, Any]:
    path = resolve(path_or_name)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(err).split())})") from err
    except (UnicodeDecodeError, OSError) as err:
        raise ConfigError(f"{path}: cannot be read as a YAML text file ({err})") from err
    doc = copy.deepcopy(doc) if isinstance(doc, dict) else doc
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: a pipeline file must be a mapping")
    for assignment in overrides or []:
        apply_override(doc, assignment)
    validate(doc, str(path))
    doc.setdefault("runs", f"runs/{doc['name']}")
    doc["_path"] = str(path)
    if doc.get("ablations"):  # every variant is checked now, not after the base pipeline has run for an hour
        from sofdata.pipeline.ablations import variant_specs

        variant_specs(doc)
    return doc
