"""The ``adpdock`` subcommands, each a function of its parsed arguments returning the exit code; ``deploy/cli.py``
parses and dispatches to them."""
