"""The `imloc` command line. Each subcommand lives in its own module with
`register(subparsers) -> None`, which adds its parser and sets `func(args) -> int | None`."""

from __future__ import annotations

import argparse
import sys

from imloc.core.errors import ImlocError
from imloc.tools import (
    cmd_bench,
    cmd_demo,
    cmd_describe,
    cmd_eval,
    cmd_export,
    cmd_info,
    cmd_localize,
    cmd_pack,
    cmd_plot,
    cmd_tile,
)

# Subcommand modules, in the order `imloc --help` lists them.
COMMANDS = [cmd_export, cmd_pack, cmd_info, cmd_describe, cmd_localize, cmd_eval, cmd_bench, cmd_demo, cmd_plot,
            cmd_tile]


class OneLineParser(argparse.ArgumentParser):
    """Bad arguments end with one line (`imloc eval: error: ...`) and status 2, like every other bad input,
    not argparse's usage block. Subcommand parsers inherit the class (add_subparsers uses type(parser))."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="imloc", description="imloc-edge: visual localization against small image+depth maps."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except ImlocError as e:
        print(f"imloc {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"imloc {args.command}: error: no such file: {e.filename or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"imloc {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
