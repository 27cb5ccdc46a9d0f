"""The command-line reference, generated from the parser (``studies.cli.main.build_parser``).

One reST page per command (``docs/cli/<command>.rst``; ``hjbtk study <name>`` is ``study-<name>.rst``)
holding its description, its usage line and every argument with the help text ``--help`` prints
(``%(default)s`` expanded by argparse's own formatter). The pages are plain reST (no Sphinx
directive), written when the build starts: the reference is the parser by construction, and
tests/test_docs_cli.py renders each page with docutils and checks it against ``--help``.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

_SPECIAL = re.compile(r"([\\*`_|])")
_LITERAL = re.compile(r"(``.+?``)")
_OPTION = re.compile(r"(?<![\w`-])(--?[A-Za-z][\w-]*)")


def escape(text: str) -> str:
    """``text`` as reST inline text on one line: its ````literals```` kept, option names (``--out``)
    made literals, and every other inline-markup character backslash-escaped."""
    parts = _LITERAL.split(" ".join(text.split()))
    out = []
    for i, part in enumerate(parts):
        if i % 2:
            out.append(part)
            continue
        pieces = _OPTION.split(part)
        out.append("".join(f"``{p}``" if j % 2 else _SPECIAL.sub(r"\\\1", p) for j, p in enumerate(pieces)))
    return "".join(out)


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def commands(parser: argparse.ArgumentParser | None = None) -> dict[str, argparse.ArgumentParser]:
    """``{"train": parser, "study control": parser, ...}``: every command and study of ``hjbtk``."""
    if parser is None:
        from studies.cli.main import build_parser

        parser = build_parser()
    out = {}
    for name, sub in _subparsers(parser).items():
        out[name] = sub
        for study, subsub in _subparsers(sub).items():
            out[f"{name} {study}"] = subsub
    return out


def slug(command: str) -> str:
    """The page name of a command: ``study control`` → ``study-control``."""
    return command.replace(" ", "-")


def _term(action: argparse.Action, formatter: argparse.HelpFormatter) -> str:
    if not action.option_strings:
        return formatter._metavar_formatter(action, action.dest)(1)[0]
    if action.nargs == 0:
        return ", ".join(action.option_strings)
    metavar = formatter._format_args(action, formatter._get_default_metavar_for_optional(action))
    return ", ".join(f"{o} {metavar}" for o in action.option_strings)


def _help(action: argparse.Action, formatter: argparse.HelpFormatter) -> str:
    if not action.help:
        return ""
    return formatter._expand_help(action)


def page(command: str, parser: argparse.ArgumentParser) -> str:
    """The reST source of one command's page."""
    formatter = parser._get_formatter()
    title = f"hjbtk {command}"
    lines = [title, "=" * len(title), ""]
    if parser.description:
        lines += [escape(parser.description), ""]
    usage = parser.format_usage().rstrip().splitlines()
    if usage and usage[0].startswith("usage: "):  # argparse indents the rest under "usage: <prog> "
        usage = [usage[0][len("usage: "):], *(u[len("usage: "):] if u.startswith(" " * 7) else u for u in usage[1:])]
    lines += ["Usage:", "", ".. code:: text", "", *("    " + u for u in usage), ""]
    subs = _subparsers(parser)
    if subs:
        lines += ["Sub-commands:", ""]
        lines += [f"- `hjbtk {command} {name} <{slug(command)}-{name}.html>`_" for name in subs] + [""]
    for group in parser._action_groups:
        actions = [a for a in group._group_actions
                   if a.help is not argparse.SUPPRESS and not isinstance(a, argparse._SubParsersAction)]
        if not actions:
            continue
        heading = (group.title or "arguments").strip()
        heading = heading[0].upper() + heading[1:]
        lines += [escape(heading), "-" * len(escape(heading)), ""]
        if group.description:
            lines += [escape(group.description), ""]
        for action in actions:
            lines += [f"``{_term(action, formatter)}``", f"    {escape(_help(action, formatter)) or '(no description)'}", ""]
    if parser.epilog:
        lines += [escape(parser.epilog), ""]
    return "\n".join(lines)


def index(names: list[str]) -> str:
    """The reST source of the reference's index page."""
    lines = ["Command-line reference", "======================", "",
             "Generated from the parser of ``hjbtk`` (``studies.cli.main.build_parser``) at every build: each page "
             "lists what ``hjbtk <command> --help`` prints. Run ``hjbtk <command> --help`` for the same text in a terminal.",
             "", ".. toctree::", "   :maxdepth: 1", ""]
    lines += [f"   {slug(n)}" for n in names]
    return "\n".join(lines) + "\n"


def write_pages(app) -> None:
    folder = Path(app.srcdir) / "cli"
    folder.mkdir(exist_ok=True)
    found = commands()
    pages = {f"{slug(n)}.rst": page(n, p) for n, p in found.items()}
    pages["index.rst"] = index(list(found))
    for stale in folder.glob("*.rst"):
        if stale.name not in pages:
            stale.unlink()
    for name, text in pages.items():
        path = folder / name
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)


def setup(app):
    app.connect("builder-inited", write_pages)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
