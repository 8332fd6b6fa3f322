"""The one `kneecast` command. Each subcommand lives with the package that owns it.

Every package exposes `register(subparsers)` in its `cli.py`; those modules import only argparse at
top level and load their heavy dependencies (torch, onnxruntime, ...) inside the handler, so that
`kneecast serve` never imports torch and `kneecast --help` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Packages that contribute subcommands, in the order `--help` lists them.
COMMAND_PACKAGES = ("gait", "training", "export", "service", "clients", "loadtest")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kneecast", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for package in COMMAND_PACKAGES:
        try:
            module = importlib.import_module(f"kneecast.{package}.cli")
        except ModuleNotFoundError as error:
            if error.name != f"kneecast.{package}.cli":
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
