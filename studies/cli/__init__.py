"""The ``hjbtk`` command line (`studies.cli.main`): flags from configs, commands, demo, doctor."""
