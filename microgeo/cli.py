"""The one console command, ``microgeo`` (SPEC section 7).

Each area registers its subcommands from a module in ``microgeo.commands``; a module that
fails to import (a missing optional dependency) does not take the others down: its commands
answer with the import error instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules in microgeo.commands, each with ``register(subparsers)``.
COMMAND_MODULES = ("core", "simulate", "measure", "integrate", "synthesize", "exemplar", "render", "agent", "bench",
                   "demo", "remote", "gc", "scan")


class CliError(Exception):
    """A bad input on the command line: printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="microgeo",
        description="Measured skin microgeometry for facial scans (Graham et al. 2013).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"microgeo.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"microgeo.commands.{name}":
                continue  # area not built yet
            raise
        mod.register(sub)
    return parser


def _configure_device() -> None:
    """The process's OpenCL device from the settings (``MICROGEO_OPENCL_DEVICE``); a command's
    own ``--device`` overrides it."""
    from services import opencl
    from services.settings import get_settings

    opencl.configure(get_settings().opencl_device)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        _configure_device()
        rc = args.func(args)
    except KeyboardInterrupt:
        print("microgeo: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, FileNotFoundError, LookupError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"microgeo {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
