"""The command line's user error (docs/DESIGN.md §1: studies/cli/)."""


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


__all__ = ["CLIError"]
