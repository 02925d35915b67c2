"""The documentation site: it builds with warnings as errors, and its generated reference covers every
CLI command and option and every pipeline key (docs/hooks/reference.py is the generator)."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]


def _hook():
    spec = importlib.util.spec_from_file_location("docs_reference_hook", ROOT / "docs" / "hooks" / "reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _sections(md: str) -> dict[str, str]:
    parts = re.split(r"^## (.+)$", md, flags=re.MULTILINE)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts), 2)}


def test_site_builds_strict(tmp_path):
    """`mkdocs build --strict`: a broken link, anchor, nav entry or docstring is an error."""
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]'; scripts/setup.sh does)")
    pytest.importorskip("material", reason="mkdocs-material is not installed (pip install -e '.[docs]')")
    pytest.importorskip("mkdocstrings", reason="mkdocstrings is not installed (pip install -e '.[docs]')")
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                       check=False, cwd=ROOT, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    cli = (site / "reference" / "cli" / "index.html").read_text()
    for name, _cmd in _hook().cli_tree():
        assert re.search(rf'id="{name.replace(" ", "-")}"', cli), name
    assert "stages.train-flow2action.inputs" in (site / "reference" / "pipeline" / "index.html").read_text()
    assert "open_store" in (site / "reference" / "python" / "index.html").read_text()
    assert (site / "assets" / "viewer.png").stat().st_size > 10_000
    for page in ("tutorials/ros-to-lerobot", "results/metaworld", "concepts/store"):
        assert (site / page / "index.html").exists(), page


def test_cli_reference_has_every_command_and_option():
    hook = _hook()
    sections = _sections(hook.cli_markdown())
    tree = hook.cli_tree()
    assert len(tree) >= 30
    for name, cmd in tree:
        assert name in sections, name
        body = sections[name]
        for p in cmd.params:
            if p.name == "help":
                continue
            label = f"`{p.name.upper()}` (argument)" if p.param_type_name == "argument" else f"`{p.opts[0]}`"
            assert label in body, (name, label)
        assert "Example:" in body and "```sh\nsofdata " in body, name


def _schema_keys(node, schema, prefix=""):
    """Every property path of the schema, resolved independently of the generator ($ref, allOf)."""
    def resolve(n):
        n = dict(n)
        props = {}
        if "$ref" in n:
            target = schema
            for k in n.pop("$ref").lstrip("#/").split("/"):
                target = target[k]
            props.update(resolve(target).get("properties", {}))
        for sub in n.get("allOf", []):
            props.update(resolve(sub).get("properties", {}))
        props.update(n.get("properties", {}))
        n["properties"] = props
        return n

    out = []
    node = resolve(node)
    for key, sub in node["properties"].items():
        out.append(prefix + key)
        sub = resolve(sub)
        out += _schema_keys(sub, schema, f"{prefix}{key}.") if sub["properties"] else []
        items = sub.get("items")
        for alt in [items] + sub.get("oneOf", []) + [a.get("items") for a in sub.get("oneOf", []) if isinstance(a, dict)]:
            if isinstance(alt, dict) and resolve(alt)["properties"]:
                out += _schema_keys(alt, schema, f"{prefix}{key}[].")
    return out


def test_pipeline_reference_has_every_key():
    schema = json.loads((ROOT / "schemas" / "pipeline.schema.json").read_text())
    md = _hook().pipeline_markdown()
    keys = set(_schema_keys(schema, schema))
    assert "stages.train-flow2action.inputs" in keys and "sources[].kind" in keys
    missing = sorted(k for k in keys if f"`{k}`" not in md)
    assert not missing, missing
    # ... and so every key the shipped pipeline files use
    for path in sorted((ROOT / "pipelines").glob("*.yaml")):
        doc = yaml.safe_load(path.read_text())
        used = [k for k in doc if k != "stages"]
        used += [f"sources[].{k}" for s in doc["sources"] for k in s]
        used += [f"stages.{st}.{k}" for st, opts in doc["stages"].items() for k in (opts or {})]
        assert not [k for k in used if f"`{k}`" not in md], path.name


def test_store_schemas_reference_has_every_schema():
    md = _hook().schemas_markdown()
    for path in (ROOT / "schemas").glob("*.schema.json"):
        if path.name != "pipeline.schema.json":
            assert f"## {path.name}" in md
            schema = json.loads(path.read_text())
            for key in schema.get("properties", {}):
                assert f"`{key}`" in md, (path.name, key)


def test_pipeline_headers_link_to_existing_pages():
    """Pipeline files keep a short header (what they run, the command) that names its docs page."""
    for path in sorted((ROOT / "pipelines").glob("*.yaml")):
        lines = path.read_text().splitlines()
        header = []
        for line in lines:
            if not line.startswith("#"):
                break
            header.append(line)
        assert 2 <= len(header) <= 8, (path.name, len(header))
        pages = re.findall(r"docs/[\w/.-]+\.md", "\n".join(header))
        assert pages, path.name
        for page in pages:
            assert (ROOT / page).exists(), (path.name, page)
