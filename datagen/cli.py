"""`datagen`: one console script, one subcommand per capability.

Each capability lives in its own module exposing ``register(subparsers)``; the module
adds its parser(s) and sets ``func`` to a callable ``(args) -> int`` (the exit status).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from datagen.errors import EXIT_STATUSES, CliParser, configure_logging, run_cli

# Modules that contribute subcommands, in --help order.
COMMAND_MODULES = (
    "hdri.cli",
    "renderers.scan_cli",
    "datagen.scan_import_cli",
    "datagen.scan_landmarks_cli",
    "renderers.cli",
    "datagen.consistency_cli",
    "datagen.olat.cli",
    "datagen.align_cli",
    "datagen.pairs.cli",
    "datagen.eval_cli",
    "datagen.demo",
)

EPILOG = """\
Start with `datagen demo --out demo_out`: the whole engine on embedded data in a few minutes.
Conventions (coordinates, equirect mapping, cameras, colour): docs/conventions.md.

""" + EXIT_STATUSES


def build_parser() -> argparse.ArgumentParser:
    parser = CliParser(
        prog="datagen",
        description="opendelight-datagen: HDRI libraries, OLAT relighting, scan rendering and training pairs.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The console script: every failure ends in one ``ERROR`` line and an exit status (datagen.errors)."""
    return run_cli("datagen", build_parser, argv, configure_logging)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
