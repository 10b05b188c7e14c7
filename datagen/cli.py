"""`datagen`: one console script, one subcommand per capability.

Each capability lives in its own module exposing ``register(subparsers)``; the module
adds its parser(s) and sets ``func`` to a callable ``(args) -> int`` (the exit status).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Modules that contribute subcommands, in --help order.
COMMAND_MODULES = (
    "hdri.cli",
    "renderers.scan_cli",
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
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, ValueError) as exc:
        logging.getLogger("datagen").error("%s", exc)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
