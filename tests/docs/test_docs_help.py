"""`--help` reads as prose: paragraphs rewrap to the terminal, brackets survive, every command has a
summary, a paragraph and an example."""

from __future__ import annotations

import re

import pytest


def _leaves():
    from typer.main import get_command

    from sofdata.cli.app import app

    out = []

    def walk(cmd, path):
        if getattr(cmd, "commands", None):
            for name, sub in cmd.commands.items():
                walk(sub, [*path, name])
        else:
            out.append((path, cmd))

    walk(get_command(app), [])
    return out


@pytest.mark.parametrize("width", [60, 200])
def test_paragraphs_rewrap_and_brackets_survive(runner, width):
    from sofdata.cli.app import app

    r = runner.invoke(app, ["ingest", "libero-sim", "--help"], env={"COLUMNS": str(width), "TERM": "dumb"})
    assert r.exit_code == 0, r.output
    text = r.output
    assert "sofdata[libero]" in re.sub(r"\s+", "", text)  # not eaten as Rich markup
    # The source breaks its lines after "... from the recorded states. The": at any width the paragraph
    # is rewrapped, so no line of it ends short of the width before its last line.
    lines = [ln.strip() for ln in text.splitlines()]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("Successful episodes only"))
    para = lines[start:lines.index("", start)]
    assert len(para) >= 2 and all(len(ln) > width - 15 for ln in para[:-1]), para
    if width == 200:
        assert "from the recorded states. The files go through the same reader" in text


def test_every_command_has_summary_paragraph_and_example():
    from sofdata.cli.help_text import plain

    leaves = _leaves()
    assert len(leaves) >= 30
    for path, cmd in leaves:
        paras = plain(cmd.help).split("\n\n")
        name = " ".join(path)
        assert len(paras) >= 3, (name, paras)
        assert "\n" not in paras[0] and paras[0].endswith("."), (name, paras[0])
        assert len(paras[1]) > 40, name
        examples = [p for p in paras if p.startswith("Example")]
        assert examples, name
        lines = [ln.strip() for ln in examples[0].splitlines()[1:]] or [examples[0].split(":", 1)[1].strip()]
        assert all(ln.startswith(f"sofdata {path[0]}") for ln in lines if ln), (name, lines)


def test_examples_name_real_options():
    """Every option an example uses is an option of that command."""
    import shlex

    from sofdata.cli.help_text import plain

    for path, cmd in _leaves():
        known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
        for para in plain(cmd.help).split("\n\n"):
            if not para.startswith("Example"):
                continue
            for line in para.splitlines()[1:]:
                words = shlex.split(line.strip())
                assert words[: 1 + len(path)] == ["sofdata", *path], (path, line)
                for w in words:
                    if w.startswith("--"):
                        assert w.split("=")[0] in known, (" ".join(path), w)
