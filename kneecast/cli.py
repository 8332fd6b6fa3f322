"""The one `kneecast` command. Each subcommand lives with the package that owns it.

Every package exposes `register(subparsers)` in its `cli.py`; those modules import only argparse at
top level and load their heavy dependencies (torch, onnxruntime, ...) inside the handler, so that
`kneecast serve` never imports torch and `kneecast --help` is instant.

`--help` lists only the commands that work in this install: a package absent from it (the serving
image has no training/) contributes none, and a command whose pyproject extra is not installed
(its `cli.py` names it in `EXTRAS`) is left out; calling it says which extra to install.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from importlib import metadata

from kneecast import provenance

# Packages that contribute subcommands, in the order `--help` lists them.
COMMAND_PACKAGES = ("gait", "training", "export", "service", "clients", "loadtest", "lsl", "ros2")
REQUIREMENT_NAME = re.compile(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[([^\]]*)\])?")
EXTRA_MARKER = re.compile(r"""extra\s*==\s*["']([^"']+)["']""")


def missing_distributions(extra: str) -> list[str]:
    """The distributions pyproject's `extra` lists (nested `kneecast[...]` extras included) that are
    not installed; none when kneecast itself runs uninstalled and its metadata cannot be read.
    An extra pyproject does not define is an error, so that a misspelt `EXTRAS` never hides nothing."""
    try:
        requirements = metadata.requires("kneecast") or []
    except metadata.PackageNotFoundError:
        return []
    by_extra: dict[str, list[tuple[str, str]]] = {}
    for requirement in requirements:
        marker = EXTRA_MARKER.search(requirement)
        name, nested = REQUIREMENT_NAME.match(requirement).groups()
        if marker:
            by_extra.setdefault(marker.group(1), []).append((name, nested or ""))
    if extra not in by_extra:
        raise ValueError(f"{extra!r} is not an extra of kneecast; pyproject defines {', '.join(sorted(by_extra))}")
    missing, pending, seen = [], [extra], set()
    while pending:
        current = pending.pop()
        seen.add(current)
        for name, nested in by_extra.get(current, []):
            if name == "kneecast":
                pending += [e.strip() for e in nested.split(",") if e.strip() not in seen]
                continue
            try:
                metadata.distribution(name)
            except metadata.PackageNotFoundError:
                missing.append(name)
    return missing


class InstalledCommands:
    """What a package's `register` sees as `subparsers`: a command listed in `unavailable` gets a
    detached parser, so it is neither listed nor parsed (main() explains it instead)."""

    def __init__(self, subparsers, unavailable: dict[str, str]):
        self.subparsers = subparsers
        self.unavailable = unavailable

    def add_parser(self, name: str, **kwargs) -> argparse.ArgumentParser:
        if name in self.unavailable:
            return argparse.ArgumentParser(prog=f"kneecast {name}", add_help=False)
        return self.subparsers.add_parser(name, **kwargs)


def build_parser(unavailable: dict[str, str] | None = None) -> argparse.ArgumentParser:
    """The parser of every command this install can run; `unavailable` collects, for each command
    left out for a missing extra, the message that says what to install."""
    unavailable = {} if unavailable is None else unavailable
    parser = argparse.ArgumentParser(prog="kneecast", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for package in COMMAND_PACKAGES:
        try:
            module = importlib.import_module(f"kneecast.{package}.cli")
        except ModuleNotFoundError as error:
            if error.name not in (f"kneecast.{package}", f"kneecast.{package}.cli"):
                raise  # a package that is here but broken must say so
            continue  # not in this install
        for command, extra in getattr(module, "EXTRAS", {}).items():
            missing = missing_distributions(extra)
            if missing:
                unavailable[command] = (f"kneecast {command} needs the '{extra}' extra ({', '.join(missing)} "
                                        f"not installed): pip install 'kneecast[{extra}]'")
        module.register(InstalledCommands(subparsers, unavailable))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    unavailable: dict[str, str] = {}
    parser = build_parser(unavailable)
    if argv and argv[0] in unavailable:
        print(unavailable[argv[0]], file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    provenance.record_command(argv)  # the command line every report's provenance names
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
