"""The ``featloc`` command: one module per subcommand; :func:`main` is the entry point.  Imported by nothing
else in featloc."""

from featloc.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
