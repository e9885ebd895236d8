"""The shell commands of a Markdown file, read from its fenced ```bash blocks, per section.

Used by ``tests/test_readme.py`` to run the README's commands as they are written::

    for block in bash_blocks(Path("README.md").read_text()):
        print(block.section, block.commands)

A block belongs to the last ``##`` heading above it. A command is one logical line: lines
ending in a backslash are joined with the next one (the newline kept, as a shell reads it);
blank lines and lines that are only a comment are dropped. Server commands (they do not
return: ``u2rle mlflow-server``, ``mlflow models serve``, ``u2rle serve``) are told apart by
:func:`is_server` and their port by :func:`port_of`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["BashBlock", "bash_blocks", "split_commands", "is_server", "port_of", "foreground"]

_FENCE = re.compile(r"^```(\w*)\s*$")
_SERVER = re.compile(r"(^|\s)(u2rle\s+mlflow-server|mlflow\s+models\s+serve|mlflow\s+server|u2rle\s+serve)(\s|$)")
_PORT = re.compile(r"--port[ =](\d+)")


@dataclass(frozen=True)
class BashBlock:
    section: str  # the text of the last "## " heading above the block ("" before any)
    line: int  # 1-based line of the opening fence
    commands: tuple[str, ...]


def split_commands(body: str) -> list[str]:
    """The commands of one block's text (see the module docstring)."""
    out: list[str] = []
    current: list[str] = []
    for raw in body.splitlines():
        line = raw.rstrip()
        if not current and (not line.strip() or line.lstrip().startswith("#")):
            continue
        current.append(line)
        if not line.endswith("\\"):
            out.append("\n".join(current))
            current = []
    if current:
        out.append("\n".join(current))
    return out


def bash_blocks(markdown: str) -> list[BashBlock]:
    """Every fenced block tagged ``bash`` (or ``sh``), in order, with its section."""
    blocks: list[BashBlock] = []
    section, lang, start, body = "", None, 0, []
    for i, line in enumerate(markdown.splitlines(), 1):
        fence = _FENCE.match(line)
        if lang is None:
            if fence:
                lang, start, body = fence.group(1) or "", i, []
            elif line.startswith("## "):
                section = line[3:].strip()
            continue
        if fence and not fence.group(1):  # the closing fence
            if lang in ("bash", "sh"):
                blocks.append(BashBlock(section, start, tuple(split_commands("\n".join(body)))))
            lang = None
        else:
            body.append(line)
    return blocks


def is_server(command: str) -> bool:
    """A command that starts a server and does not return (run it in the background)."""
    return bool(_SERVER.search(command.replace("\\\n", " ")))


def port_of(command: str) -> int | None:
    """The ``--port`` a command gives, if any."""
    m = _PORT.search(command)
    return int(m.group(1)) if m else None


def foreground(command: str) -> str:
    """``command`` without its trailing comment and a trailing ``&`` (to run it where one chooses)."""
    quote, cut = None, len(command)
    for i, ch in enumerate(command):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or command[i - 1].isspace()):
            cut = i
            break
    body = command[:cut].rstrip()
    if body.endswith("&") and not body.endswith("&&"):
        body = body[:-1].rstrip()
    return body
