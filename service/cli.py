"""`kneecast serve`: the service (its measurements are `kneecast loadtest` and `kneecast bench`).

Every Settings field is also a flag (`--max-batch 16` = `KNEECAST_MAX_BATCH=16`); a flag wins over
the environment, and both win over a model manifest's `serving` block. Heavy imports stay inside the handlers.
"""

from __future__ import annotations

import argparse
import sys


def add_settings_flags(parser: argparse.ArgumentParser) -> None:
    from .settings import SERVING_FIELDS, Settings

    for name, field in Settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_text = f"{field.description + '; ' if field.description else ''}env KNEECAST_{name.upper()}, default {field.default}"
        if name in SERVING_FIELDS:
            help_text += " (or the model manifest's `serving` block; a flag given wins over both)"
        if field.annotation is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_text)
        elif isinstance(field.default, list):  # repeatable: --model a --model b:2
            parser.add_argument(flag, dest=name, action="append", default=argparse.SUPPRESS, metavar="NAME[:VERSION]", help=help_text)
        else:
            parser.add_argument(flag, dest=name, default=argparse.SUPPRESS, metavar=name.split("_")[-1].upper(), help=help_text)


def register(subparsers) -> None:
    serve = subparsers.add_parser("serve", help="serve the repository's models over WebSocket, /predict and KServe v2 (docs/PROTOCOL.md)")
    add_settings_flags(serve)
    serve.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    serve.set_defaults(handler=serve_command)


def settings_from_args(args: argparse.Namespace):
    """Settings from KNEECAST_* environment variables, overridden by the flags given on the command line."""
    from .settings import Settings

    return Settings(**{k: v for k, v in vars(args).items() if k in Settings.model_fields})


def serve_command(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .repository import ModelArtifactError
    from .uvicorn_server import build_server

    try:
        settings = settings_from_args(args)
        server = build_server(settings, args.log_level)
    except ValidationError as error:
        print(f"kneecast serve: bad settings:\n{error}", file=sys.stderr)
        return 2
    except ModelArtifactError as error:
        print(f"kneecast serve: refusing to start, the model cannot be served: {error}", file=sys.stderr)
        return 2
    server.run()
    return 0 if server.started else 1

