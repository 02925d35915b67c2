"""`--help` as prose: the one place docstrings and option help become the text Typer prints.

Docstrings are wrapped at the source's line length; Typer's Rich help keeps every single line break
of a command's second and later paragraphs, so at another terminal width they break mid-sentence,
and it reads ``[...]`` as Rich markup (``sofdata[libero]`` lost its ``[libero]``). ``ProseGroup``
(the root group of the ``sofdata`` app) rewrites the help of every command and option of the tree
once, when Typer builds it: the lines of a paragraph are joined so Rich rewraps them to the terminal,
paragraphs that start with ``Example:`` or ``Examples:`` (and lines starting ``$``, ``-`` or an
indent) keep their own lines, and brackets are escaped. The generated CLI reference of the docs
(``docs/hooks/reference.py``) reads the same text through :func:`plain`.
"""

from __future__ import annotations

import inspect
import re
from typing import Any

from rich.markup import escape

from sofdata.cli.common import ErrorMappingGroup

_KEEP_LINE = re.compile(r"^(\s+|\$ |- |\* |\d+\. )")
_EXAMPLE = re.compile(r"^Examples?:\s*$|^Example:")


def prose(text: str | None) -> str:
    """A docstring or option help as prose: paragraph lines joined, example lines kept."""
    if not text:
        return ""
    text = inspect.cleandoc(text).partition("\f")[0]
    paragraphs = []
    for para in re.split(r"\n\s*\n", text.strip()):
        lines = para.splitlines()
        if _EXAMPLE.match(lines[0].strip()):
            paragraphs.append("\n".join(line.rstrip() for line in lines))
            continue
        out: list[str] = []
        for line in lines:
            if out and not _KEEP_LINE.match(line):
                out[-1] = f"{out[-1]} {line.strip()}"
            else:
                out.append(line.rstrip())
        paragraphs.append("\n".join(out))
    return "\n\n".join(paragraphs)


def plain(text: str | None) -> str:
    """Help text as ProseGroup left it, with the Rich escapes taken out again (for Markdown)."""
    return re.sub(r"\\(\[)", r"\1", text or "")


def _rewrite(cmd: Any) -> None:
    if getattr(cmd, "_sofdata_prose", False):
        return
    cmd._sofdata_prose = True
    if cmd.help:
        cmd.help = escape(prose(cmd.help))
    for param in getattr(cmd, "params", []):
        if getattr(param, "help", None):
            param.help = escape(prose(param.help))
    for sub in getattr(cmd, "commands", {}).values():
        _rewrite(sub)


class ProseGroup(ErrorMappingGroup):
    """The root group: error mapping (``ErrorMappingGroup``) plus prose help for the whole tree."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _rewrite(self)
