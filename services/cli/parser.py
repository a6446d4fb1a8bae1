"""The one way the ``helixlab`` commands build their parsers: refusals on one line, defaults in
``--help``, a command's ``run`` beside its options, and the value types they share.

Light on purpose: ``helixlab --help`` imports this and nothing of the science.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any, NoReturn

#: bad input to any command: one line on stderr naming the problem
EXIT_BAD_INPUT = 2
#: the track was written but failed the quality gates (reprojection error, lost frames):
#: ``helixlab track``, and ``helixlab submit --wait`` of a job whose track did
EXIT_QUALITY_FAILED = 3


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in ``--help``, except the ones that mean "not given"."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        unset = action.default is None or action.default is False or action.default == ""
        if unset or action.required:
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """A parser that shows defaults and refuses on one line with :data:`EXIT_BAD_INPUT`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        # one line, like every other refusal of this command
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def add_command(
    commands: Any,
    name: str,
    run: Callable[[argparse.Namespace], int | None] | None,
    help: str,
    description: str | None = None,
) -> argparse.ArgumentParser:
    """The subcommand ``name`` of ``commands`` (a parser's subparsers), which runs
    ``run(args)``; ``help`` is its line in the parent's ``--help``. A command with commands
    of its own has no ``run``."""
    parser = commands.add_parser(name, help=help, description=description)
    if run is not None:
        parser.set_defaults(run=run)
    return parser


def subcommands(parser: argparse.ArgumentParser, dest: str) -> Any:
    """``parser``'s required subcommands, each a :class:`Parser`, named in ``args.<dest>``."""
    return parser.add_subparsers(dest=dest, required=True, parser_class=Parser)


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"not finite: {text!r}")
    return value
