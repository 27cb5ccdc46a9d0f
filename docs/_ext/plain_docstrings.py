"""Read the toolkit's docstrings as what they are: plain text with Google-style sections.

The docstrings write mathematics in Unicode (``|1 − ηλ|``, ``K*s``, ``‖x‖``), which reST would
read as substitutions and emphasis. Before napoleon parses the sections, every ``|`` and ``*``
outside an inline literal (````...````), a role (``:func:`...```) or a literal block (after ``::``)
is backslash-escaped, so the text renders as written. Nothing else is changed; the docstrings themselves stay as they are.
"""

from __future__ import annotations

import re

# inline literals and roles are kept; any other | or * is escaped
_KEEP = re.compile(r"(``.+?``|:[a-z:]+:`[^`]+`|`[^`]+`_?)")
_SPECIAL = re.compile(r"(?<!\\)([|*])")


_BULLET = re.compile(r"^(\s*)\* ")
_FIELDS = re.compile(r"^(\s*)Fields \((.*)\):\s*$")


def escape_line(line: str) -> str:
    """``line`` with each ``|`` and ``*`` outside literals and roles backslash-escaped (a bullet's ``* `` kept)."""
    bullet = _BULLET.match(line)
    head, rest = (bullet.group(0), line[bullet.end():]) if bullet else ("", line)
    parts = _KEEP.split(rest)
    return head + "".join(p if i % 2 else _SPECIAL.sub(r"\\\1", p) for i, p in enumerate(parts))


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def process(app, what, name, obj, options, lines) -> None:
    out = []
    literal_at = None  # the indentation of the line that opened a literal block ("...::"), inside one
    for line in lines:
        if literal_at is not None:
            if not line.strip() or _indent(line) > literal_at:
                out.append(line)  # a literal block is shown as written
                continue
            literal_at = None
        if line.rstrip().endswith("::"):
            literal_at = _indent(line)
        fields = _FIELDS.match(line)
        if fields:  # "Fields (note):" -> the note as a sentence, then napoleon's "Fields:" section
            out += [f"{fields.group(1)}({fields.group(2)})", "", f"{fields.group(1)}Fields:"]
        else:
            out.append(escape_line(line))
    lines[:] = out


def setup(app):
    app.connect("autodoc-process-docstring", process, priority=100)  # before napoleon (500)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
