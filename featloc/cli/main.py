"""Command line: ``featloc simulate | localize | detect | demo | report | view | batch | native | watch``.

Every command reads the scenario TOML; outputs are written atomically, inputs are never modified.  Errors in
the inputs are reported in one line naming the file and key, with exit status 2; a localization that does
not converge exits with status 1 after writing its JSON.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from featloc.cli.common import unavailable

# One module per command, each adding its subcommand with ``register_cli(subparsers)`` (which sets ``func`` to
# a ``f(args) -> int``); a command whose optional dependencies are missing says so when it is asked for.
COMMAND_MODULES: tuple[str, ...] = tuple(f"featloc.cli.{name}" for name in (
    "simulate", "localize", "demo", "report", "view", "detect", "batch", "native", "watch"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="featloc", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    for module in COMMAND_MODULES:
        try:
            importlib.import_module(module).register_cli(sub)
        except ImportError as exc:  # keep the other commands usable; say why this one is missing when asked
            name = module.rsplit(".", 1)[-1]
            stub = sub.add_parser(name, help=f"(unavailable: {exc})")
            stub.set_defaults(func=lambda args, _exc=exc, _m=module: unavailable(_m, _exc))
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from featloc.backend.native import NativeUnavailableError

    try:
        return args.func(args)
    # every input error of featloc is a ValueError subclass; NativeUnavailableError: FEATLOC_NATIVE=require and
    # the kernels would not build or load
    except (ValueError, FileNotFoundError, NativeUnavailableError) as exc:
        print(f"featloc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
