"""The `imloc` command line. Each subcommand lives in its own module with
`register(subparsers) -> None`, which adds its parser and sets `func(args) -> int | None`.

Only the module of the command being run is imported (`imloc localize` does not load the benchmarks, the
baselines or the exporter: a third fewer modules, docs/RESULTS.md "Footprint and int8 models"); `--help` and bad
commands load all."""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

from imloc.core.errors import ImlocError
from imloc.core.extras import missing_extra
from imloc.core.signals import Terminated, exit_handlers, received_stop_signal
from imloc.core.version import package_version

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


class _VersionAction(argparse.Action):
    """`imloc --version`, looked up only when asked for."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"imloc {package_version()}")
        parser.exit(0)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or with only the subcommand `only` (what `main` runs)."""
    parser = OneLineParser(
        prog="imloc", description="imloc-edge: visual localization against small image+depth maps."
    )
    parser.add_argument("--version", action=_VersionAction, help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # `imloc --version` loads no command; `imloc --help` and a bad command load them all
    for module in [] if only == "--version" else command_modules([only] if only in COMMAND_MODULES else None):
        module.register(sub)
    return parser


EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for `cat` or `head` killed by a closed pipe


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv else None
    try:
        with exit_handlers(f"imloc {command}"), _one_line_warnings(f"imloc {command}"):
            try:
                parser = build_parser(command)  # the command comes first: `imloc COMMAND ...`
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
            except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (Terminated); cleanup has run on the way here
                term = isinstance(e, Terminated) or received_stop_signal() == signal.SIGTERM
                how = "terminated (SIGTERM)" if term else "interrupted"
                print(f"imloc {args.command}: {how}" + (f"; {e}" if str(e) else ""), file=sys.stderr)
                return 143 if term else 130
            sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit flush
            return int(rc or 0)
    except BrokenPipeError:  # `imloc info MAP | head -1`: the reader left, which is not an error
        _discard_stdout()
        return EXIT_BROKEN_PIPE


@contextmanager
def _one_line_warnings(prog: str) -> Iterator[None]:
    """Warnings as `imloc pack: warning: ...`, one line (not Python's two, file and source line included)."""
    saved = warnings.formatwarning
    warnings.formatwarning = lambda message, category, filename, lineno, line=None: f"{prog}: warning: {message}\n"
    try:
        yield
    finally:
        warnings.formatwarning = saved


def _discard_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's last flush does not fail again (Python's documented recipe)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a file descriptor (captured by a test)
        pass


if __name__ == "__main__":
    sys.exit(main())
