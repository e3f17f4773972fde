"""The `imloc` command line. Each subcommand lives in its own module with
`register(subparsers) -> None`, which adds its parser and sets `func(args) -> int | None`.

Only the module of the command being run is imported (`imloc localize` does not load the benchmarks, the
baselines or the exporter: a third fewer modules, docs/RESULTS.md "Footprint and int8 models"); `--help` and bad
commands load all."""

from __future__ import annotations

import argparse
import importlib
import sys
from types import ModuleType

from imloc.core.errors import ImlocError
from imloc.core.extras import missing_extra

# Subcommand name -> module, in the order `imloc --help` lists them.
COMMAND_MODULES = {
    "export": "cmd_export", "pack": "cmd_pack", "info": "cmd_info", "describe": "cmd_describe",
    "localize": "cmd_localize", "eval": "cmd_eval", "bench": "cmd_bench", "demo": "cmd_demo", "plot": "cmd_plot",
    "tile": "cmd_tile",
}


def command_modules(names: list[str] | None = None) -> list[ModuleType]:
    """The subcommand modules for `names` (default: all), imported now."""
    return [importlib.import_module(f"imloc.tools.{COMMAND_MODULES[n]}") for n in (names or COMMAND_MODULES)]


def __getattr__(name: str):
    if name == "COMMANDS":  # the module list, for code that walks every subcommand
        return command_modules()
    raise AttributeError(name)


class OneLineParser(argparse.ArgumentParser):
    """Bad arguments end with one line (`imloc eval: error: ...`) and status 2, like every other bad input,
    not argparse's usage block. Subcommand parsers inherit the class (add_subparsers uses type(parser))."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or with only the subcommand `only` (what `main` runs)."""
    parser = OneLineParser(
        prog="imloc", description="imloc-edge: visual localization against small image+depth maps."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in command_modules([only] if only in COMMAND_MODULES else None):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv else None  # the command comes first: `imloc COMMAND ...`
    try:
        parser = build_parser(command)
    except ModuleNotFoundError as e:  # a command module that needs an extra this install lacks
        if (err := missing_extra(e)) is None:
            raise
        print(f"imloc {command}: error: {err}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except ImlocError as e:
        print(f"imloc {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        if (err := missing_extra(e)) is None:
            raise
        print(f"imloc {args.command}: error: {err}", file=sys.stderr)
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
