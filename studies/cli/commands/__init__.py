"""One module per ``hjbtk`` subcommand; each defines ``register(subparsers)`` (see studies.cli)."""
