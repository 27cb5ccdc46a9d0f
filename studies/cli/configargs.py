"""Command-line flags generated from a frozen config dataclass: one flag per field, its docstring as help.

    add_config_arguments(parser, PPOConfig, aliases={"num_seeds": ("--seeds",)}, note=paper_values)
    overrides = config_overrides(args, PPOConfig)      # {field: value} of the flags given

- a field ``num_envs`` becomes ``--num-envs`` (``dest="num_envs"``); ``aliases`` add other
  spellings of the same flag;
- the help is the string literal written under the field in the class body (the CleanRL/tyro
  convention), plus ``[paper preset: note(field)]`` where ``note`` returns text, or else the
  field's default, ``(default: ...)``;
- ``bool`` fields get ``--flag/--no-flag``; ``tuple[T, ...]`` fields take one or more values
  (``--hidden-sizes 64 64``); ``T | None`` fields take a T; int, float and str fields their type;
- every flag defaults to None, "not given": the caller's defaults (a preset file, the
  dataclass's own defaults) apply unless a flag overrides them.

No dependency beyond argparse, ast and typing (and `studies.runtime.contract` for ``check_names``).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from typing import Callable, Mapping, Sequence

from studies.runtime.contract import check_names  # noqa: F401  (kept importable from here)


def field_docs(cls: type) -> dict[str, str]:
    """Field name → the string literal that follows the field in ``cls``'s body ("" if none)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs: dict[str, str] = {}
    for node, following in zip(body, body[1:] + [None]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            text = ""
            if (isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                    and isinstance(following.value.value, str)):
                text = " ".join(following.value.value.split())
            docs[node.target.id] = text
    return docs


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _argument(hint) -> dict:
    """argparse keywords for a field's type hint."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            raise TypeError(f"only Optional[T] unions become flags, got {hint!r}")
        return _argument(inner[0])
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is tuple:
        if len(args) != 2 or args[1] is not Ellipsis:
            raise TypeError(f"only tuple[T, ...] becomes a flag, got {hint!r}")
        return {"nargs": "+", "type": args[0], "metavar": args[0].__name__.upper()}
    if hint in (int, float, str):
        return {"type": hint}
    raise TypeError(f"no flag for a field of type {hint!r}")


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, *, skip: Sequence[str] = (),
                         aliases: Mapping[str, Sequence[str]] | None = None,
                         note: Callable[[str], str | None] | None = None) -> list[str]:
    """Add one flag per field of the dataclass ``cls`` (except ``skip``) to ``parser``.

    Returns the names of the fields that got a flag, in declaration order.
    """
    aliases = aliases or {}
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    added = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        text = docs.get(f.name, "")
        extra = note(f.name) if note is not None else None
        if extra:
            text = f"{text} [paper preset: {extra}]" if text else f"[paper preset: {extra}]"
        elif note is None and "default" not in text:
            text = f"{text} (default: {_default_text(f)})".lstrip()
        parser.add_argument(_flag(f.name), *aliases.get(f.name, ()), dest=f.name, default=None,
                            help=text.replace("%", "%%"), **_argument(hints[f.name]))
        added.append(f.name)
    return added


def _default_text(f: dataclasses.Field) -> str:
    """A field's default as a user types it: tuples space-separated, None as 'none'."""
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "required"
    if isinstance(value, (tuple, list)):
        return " ".join(str(v) for v in value) or "none"
    return "none" if value is None else str(value)


def config_overrides(args: argparse.Namespace, cls: type, *, skip: Sequence[str] = ()) -> dict:
    """{field: value} for every field of ``cls`` whose flag was given (tuples as tuples)."""
    out = {}
    for f in dataclasses.fields(cls):
        value = getattr(args, f.name, None)
        if f.name in skip or value is None:
            continue
        out[f.name] = tuple(value) if isinstance(value, list) else value
    return out


PROBLEM_HELP = ("a registered problem name (see `hjbtk problems`), or your own factory as "
                "package.module:function or path/to/file.py:function (docs/your-own-sde.md)")
"""Help of the ``problem`` positional argument of every command that takes one."""


def add_problem_argument(parser: argparse.ArgumentParser) -> None:
    """The ``problem`` positional argument (a registered name or a user factory, resolved by
    :func:`hjb_toolkit.problems.get`/``spec``) of ``hjbtk rates/solve/evaluate/expected``."""
    parser.add_argument("problem", help=PROBLEM_HELP)


def add_problem_command(subparsers, name: str, **kwargs) -> argparse.ArgumentParser:
    """``subparsers.add_parser(name, **kwargs)`` with the ``problem`` positional argument first."""
    parser = subparsers.add_parser(name, **kwargs)
    add_problem_argument(parser)
    return parser


def split_words(values: str | Sequence[str]) -> tuple[str, ...]:
    """Words of a list flag, commas read as spaces: ``["td,beta-dtd", "x"]`` → ("td", "beta-dtd", "x")."""
    text = values if isinstance(values, str) else " ".join(values)
    return tuple(text.replace(",", " ").split())



def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--executor local|ray`` and ``--ray-address``: where a study's cells run (`studies.runtime.executor`)."""
    parser.add_argument("--executor", default="local", help="local (default) or ray")
    parser.add_argument("--ray-address", help="Ray head address host:port (default: start a local Ray instance)")


__all__ = ["PROBLEM_HELP", "add_config_arguments", "add_executor_arguments", "add_problem_argument", "add_problem_command",
           "check_names", "config_overrides", "field_docs"]
