"""MkDocs hook: the generated reference pages, from the code and schemas only (never by hand).

A page holds a marker on a line of its own and this hook replaces it while the site builds:

- ``<!-- generated: cli -->``: every command of the Typer app, walked through the click tree Typer
  builds (the same objects ``--help`` prints): prose help, example, usage and an options table;
- ``<!-- generated: pipeline -->``: every key of ``schemas/pipeline.schema.json``;
- ``<!-- generated: schemas -->``: the other JSON Schemas in ``schemas/`` (store, episode, lineage ...).

It also adds any ``docs/tutorials/*.md`` missing from the nav to the Tutorials section, so a
tutorial another change adds is never left out. ``tests/docs`` import the same functions to check
that every command, option and pipeline key is in the output. Run it alone to print a page:
``python docs/hooks/reference.py cli``.

Why not mkdocs-typer2 (evaluated): it runs ``typer <module> utils docs`` in a subprocess for each
block, so every build imports sofdata (torch) once more per page and depends on the ``typer`` CLI's
Markdown, with no control over the options table and nothing the tests could import; walking the
click tree in-process is a hundred lines and renders exactly what ``--help`` prints.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
SCHEMAS = ROOT / "schemas"
MARKER = re.compile(r"^<!-- generated: (\w+) -->$", re.MULTILINE)


def _text(text: Any) -> str:
    """Markdown-safe prose: ``<`` and ``>`` outside backticks escaped (``<camera>`` is no HTML tag)."""
    parts = str(text).split("`")
    for i in range(0, len(parts), 2):
        parts[i] = parts[i].replace("<", "&lt;").replace(">", "&gt;")
    return "`".join(parts)


def _cell(text: Any) -> str:
    return _text(text).replace("|", "\\|").replace("\n", " ").strip()


# ---------------------------------------------------------------------------------------------- CLI


def cli_tree() -> list[tuple[str, Any]]:
    """(full command name, click command) for every leaf command, in the app's order."""
    from typer.main import get_command

    from sofdata.cli.app import app

    root = get_command(app)
    out: list[tuple[str, Any]] = []

    def walk(cmd: Any, path: list[str]) -> None:
        subs = getattr(cmd, "commands", None)
        if subs:
            for name, sub in subs.items():
                walk(sub, [*path, name])
        else:
            out.append((" ".join(path), cmd))

    walk(root, ["sofdata"])
    return out


def _help_blocks(text: str) -> str:
    """Prose paragraphs as Markdown; ``Example:`` paragraphs and indented lines as bash blocks."""
    from sofdata.cli.help_text import plain

    blocks = []
    for para in plain(text).split("\n\n"):
        lines = para.splitlines()
        if lines and re.match(r"^Examples?:", lines[0].strip()):
            body = [ln.strip() for ln in lines[1:] if ln.strip()]
            blocks.append("Example:\n\n```sh\n" + "\n".join(body) + "\n```")
        elif lines and all(ln.startswith((" ", "\t")) for ln in lines):
            blocks.append("```sh\n" + "\n".join(ln.strip() for ln in lines) + "\n```")
        else:
            blocks.append(_text(para))
    return "\n\n".join(blocks)


def _param_type(param: Any) -> str:
    import enum
    import typing

    if getattr(param, "is_flag", False):
        return "flag"
    ann = getattr(getattr(param, "type_descriptor", None), "annotation", None)
    args = [a for a in typing.get_args(ann) if a is not type(None)]
    if typing.get_origin(ann) in (list, tuple) or (args and typing.get_origin(args[0]) in (list, tuple)):
        inner = typing.get_args(args[0] if args and typing.get_origin(args[0]) else ann)
        ann, suffix = (inner[0] if inner else str), ", repeatable"
    else:
        ann, suffix = (args[0] if args else ann), ""
    if isinstance(ann, type) and issubclass(ann, enum.Enum):
        return " | ".join(f"`{m.value}`" for m in ann) + suffix
    name = {str: "text", int: "integer", float: "number", bool: "bool"}.get(ann, getattr(ann, "__name__", "text"))
    name = "path" if name in ("Path", "PosixPath") else name
    lo, hi = getattr(param, "min", None), getattr(param, "max", None)
    rng = f" ({'' if lo is None else lo}..{'' if hi is None else hi})" if lo is not None or hi is not None else ""
    return f"{name}{rng}{suffix}"


def _default(param: Any) -> str:
    if param.required:
        return "required"
    d = param.default
    if d is None or d == [] or d == ():
        return ""
    if getattr(param, "is_flag", False) and d is False:
        return ""
    if hasattr(d, "value"):
        d = d.value
    return f"`{d}`"


def command_markdown(name: str, cmd: Any) -> str:
    from sofdata.cli.help_text import plain

    params = [p for p in cmd.params if p.name != "help"]
    args = [p for p in params if p.param_type_name == "argument"]
    opts = [p for p in params if p.param_type_name == "option"]
    usage = " ".join([name] + [p.name.upper() + ("..." if p.nargs == -1 else "") for p in args]
                     + (["[OPTIONS]"] if opts else []))
    md = [f"## {name}", "", _help_blocks(cmd.help or ""), "", "```sh", usage, "```", ""]
    if args or opts:
        md += ["| option | type | default | meaning |", "|---|---|---|---|"]
        for p in args:
            md.append(f"| `{p.name.upper()}` (argument) | {_cell(_param_type(p))} | {_default(p)} "
                      f"| {_cell(plain(getattr(p, 'help', '') or ''))} |")
        for p in opts:
            names = ", ".join(f"`{o}`" for o in [*p.opts, *p.secondary_opts])
            md.append(f"| {names} | {_cell(_param_type(p))} | {_cell(_default(p))} | {_cell(plain(p.help or ''))} |")
        md.append("")
    return "\n".join(md)


def cli_markdown() -> str:
    from typer.main import get_command

    from sofdata.cli.app import app
    from sofdata.cli.help_text import plain

    root = get_command(app)
    tree = cli_tree()
    index = ["| command | what it does |", "|---|---|"]
    for name, cmd in tree:
        first = plain(cmd.help or "").split("\n\n")[0]
        anchor = re.sub(r"[^a-z0-9-]", "", name.replace(" ", "-").lower())
        index.append(f"| [`{name}`](#{anchor}) | {_cell(first)} |")
    glob = [p for p in root.params if p.name not in ("help", "install_completion", "show_completion")]
    head = [_help_blocks(root.help or ""), "",
            "Global options, before the command: " + "; ".join(
                f"`{p.opts[0]}`: {plain(p.help or '')}" for p in glob), "", *index, ""]
    return "\n".join(head + [command_markdown(n, c) for n, c in tree])


# ---------------------------------------------------------------------------------------- schemas


def _resolve(node: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    """A schema node with its $ref / allOf merged in (properties of both)."""
    node = dict(node)
    parts = []
    if "$ref" in node:
        ref = node.pop("$ref")
        target: Any = schema
        for key in ref.lstrip("#/").split("/"):
            target = target[key]
        parts.append(_resolve(target, schema))
    for sub in node.pop("allOf", []):
        parts.append(_resolve(sub, schema))
    for part in parts:
        props = {**part.get("properties", {}), **node.get("properties", {})}
        node = {**part, **node}
        if props:
            node["properties"] = props
    return node


def _type(node: dict[str, Any]) -> str:
    if "enum" in node:
        return " | ".join(f"`{json.dumps(v)}`" for v in node["enum"])
    if "const" in node:
        return f"`{json.dumps(node['const'])}`"
    if "oneOf" in node or "anyOf" in node:
        return " or ".join(_type(n) for n in node.get("oneOf", node.get("anyOf", [])))
    t = node.get("type", "")
    t = " or ".join(t) if isinstance(t, list) else t
    if t == "array" and isinstance(node.get("items"), dict):
        t = f"array of {_type(node['items']) or 'items'}"
    bits = [t] if t else []
    for key, sign in (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="), ("minItems", "items >=")):
        if key in node:
            bits.append(f"{sign} {node[key]}")
    if "pattern" in node:
        bits.append(f"pattern `{node['pattern']}`")
    return ", ".join(bits)


def schema_rows(schema: dict[str, Any], node: dict[str, Any] | None = None, prefix: str = "",
                out: list[tuple[str, str, str, str]] | None = None) -> list[tuple[str, str, str, str]]:
    """(key path, type, default, description) for every property, depth first."""
    out = [] if out is None else out
    node = _resolve(schema if node is None else node, schema)
    required = set(node.get("required", []))
    for key, sub in node.get("properties", {}).items():
        sub = _resolve(sub, schema)
        path = f"{prefix}{key}"
        desc = sub.get("description", "") + (" (required)" if key in required else "")
        default = f"`{json.dumps(sub['default'])}`" if "default" in sub else ""
        out.append((path, _type(sub), default, desc))
        if "properties" in sub:
            schema_rows(schema, sub, f"{path}.", out)
        items = sub.get("items")
        if isinstance(items, dict):
            items = _resolve(items, schema)
            if "properties" in items:
                schema_rows(schema, items, f"{path}[].", out)
        for alt in sub.get("oneOf", []) + sub.get("anyOf", []):
            alt = _resolve(alt, schema)
            if alt.get("type") == "array" and isinstance(alt.get("items"), dict):
                alt_items = _resolve(alt["items"], schema)
                if "properties" in alt_items:
                    schema_rows(schema, alt_items, f"{path}[].", out)
    return out


def _rows_table(rows: list[tuple[str, str, str, str]]) -> str:
    md = ["| key | type | default | meaning |", "|---|---|---|---|"]
    md += [f"| `{k}` | {_cell(t)} | {_cell(d)} | {_cell(desc)} |" for k, t, d, desc in rows]
    return "\n".join(md)


def pipeline_markdown() -> str:
    schema = json.loads((SCHEMAS / "pipeline.schema.json").read_text())
    rows = schema_rows(schema)
    top = [r for r in rows if not r[0].startswith("stages.")]
    md = [schema.get("description", ""), "", "## Top level and sources", "", _rows_table(top), ""]
    stages = _resolve(schema["properties"]["stages"], schema).get("properties", {})
    for stage in stages:
        srows = [r for r in rows if r[0] == f"stages.{stage}" or r[0].startswith(f"stages.{stage}.")]
        desc = _resolve(stages[stage], schema).get("description", "")
        md += [f"## stages.{stage}", "", desc, "", _rows_table(srows), ""]
    ab = schema.get("$defs", {}).get("ablation")
    if ab:
        md += ["## An ablation variant", "", "Each entry of `ablations` (or `ablations: paper`).", "",
               _rows_table(schema_rows(schema, ab, "ablations[].")), ""]
    return "\n".join(md)


def schemas_markdown() -> str:
    md = []
    for path in sorted(SCHEMAS.glob("*.schema.json")):
        if path.name == "pipeline.schema.json":
            continue
        schema = json.loads(path.read_text())
        title = schema.get("title", path.stem)
        md += [f"## {path.name}", "", f"**{_cell(title)}**", "", schema.get("description", ""), "",
               _rows_table(schema_rows(schema)), ""]
    return "\n".join(md)


GENERATORS = {"cli": cli_markdown, "pipeline": pipeline_markdown, "schemas": schemas_markdown}


# ---------------------------------------------------------------------------------------- hooks


def on_config(config: Any) -> Any:
    """Any tutorial page not in the nav joins the Tutorials section."""
    nav = config.get("nav") or []
    listed: set[str] = set()

    def collect(items: Any) -> None:
        for item in items:
            if isinstance(item, str):
                listed.add(item)
            elif isinstance(item, dict):
                for v in item.values():
                    collect(v) if isinstance(v, list) else listed.add(v)

    collect(nav)
    docs = Path(config["docs_dir"])
    for item in nav:
        if isinstance(item, dict) and "Tutorials" in item:
            for page in sorted((docs / "tutorials").glob("*.md")):
                rel = f"tutorials/{page.name}"
                if rel not in listed:
                    first = page.read_text().lstrip().splitlines()[0] if page.read_text().strip() else page.stem
                    item["Tutorials"].append({first.lstrip("# ").strip() or page.stem: rel})
    return config


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    return MARKER.sub(lambda m: GENERATORS[m.group(1)](), markdown)


if __name__ == "__main__":
    print(GENERATORS[sys.argv[1]]())
