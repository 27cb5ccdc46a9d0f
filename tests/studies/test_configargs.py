"""studies.configargs: dataclass fields become flags with their docstrings as help."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from studies.cli.configargs import add_config_arguments, config_overrides, field_docs


@dataclass(frozen=True)
class Example:
    rate: float = 0.5
    """Step size η > 0 (50% of it is a lot)."""
    widths: tuple[int, ...] = (4, 4)
    """Hidden widths."""
    flag: bool = True
    """Switch it."""
    beta: float | None = None
    name: str = "x"
    """A name."""


def _parser(**kw) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t")
    add_config_arguments(p, Example, **kw)
    return p


def test_field_docs_read_the_string_under_each_field():
    docs = field_docs(Example)
    assert docs == {"rate": "Step size η > 0 (50% of it is a lot).", "widths": "Hidden widths.",
                    "flag": "Switch it.", "beta": "", "name": "A name."}


def test_flags_parse_each_kind_and_default_to_not_given():
    p = _parser(aliases={"rate": ("--lr",)}, note=lambda f: "0.1" if f == "rate" else None)
    assert config_overrides(p.parse_args([]), Example) == {}
    args = p.parse_args(["--lr", "0.25", "--widths", "8", "2", "--no-flag", "--beta", "0.3", "--name", "y"])
    assert config_overrides(args, Example) == {"rate": 0.25, "widths": (8, 2), "flag": False, "beta": 0.3,
                                               "name": "y"}
    assert config_overrides(args, Example, skip=("name",)).keys() == {"rate", "widths", "flag", "beta"}
    text = " ".join(p.format_help().split())
    assert "--rate RATE, --lr RATE Step size η > 0 (50% of it is a lot). [paper preset: 0.1]" in text
    assert "--flag, --no-flag" in text


def test_skip_and_unsupported_types():
    p = _parser(skip=("name",))
    assert "--name" not in p.format_help()

    @dataclass
    class Bad:
        table: dict = None

    with pytest.raises(TypeError, match="no flag for a field of type"):
        add_config_arguments(argparse.ArgumentParser(), Bad)


def test_generated_help_shows_each_fields_default():
    import argparse
    from dataclasses import dataclass, field

    from studies.cli.configargs import add_config_arguments

    @dataclass(frozen=True)
    class Demo:
        seeds: int = 5
        """seeds per run"""
        sizes: tuple[int, ...] = field(default_factory=lambda: (10, 100))
        """numbers of transitions"""

    parser = argparse.ArgumentParser(prog="x")
    add_config_arguments(parser, Demo)
    text = " ".join(parser.format_help().split())
    assert "seeds per run (default: 5)" in text and "numbers of transitions (default: 10 100)" in text
