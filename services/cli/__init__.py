"""The ``helixlab`` command line (the README's command line).

Bad input to any command is one line on stderr naming the problem, exit status 2, and nothing
half-written in the output folder. ``track`` (and ``submit --wait``) exit 3 when the track
failed the quality gates, with every output still written.

Each module here holds some of the commands and adds them with ``add_parsers(commands)``
(``services.cli.parser`` builds every parser); the settings are read here, at the edge, and
handed down.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from services.cli import client, local
from services.cli.local import MODELS
from services.cli.parser import EXIT_BAD_INPUT, EXIT_QUALITY_FAILED, Parser, subcommands

__all__ = ["EXIT_BAD_INPUT", "EXIT_QUALITY_FAILED", "MODELS", "build_parser", "main"]

#: the commands other modules define, and the one line ``helixlab --help`` shows for each (a
#: test holds them to the modules' own). A module is imported only when one of its commands
#: runs or shows its own help: the science and the database stay unimported for the rest, so
#: ``helixlab --help`` answers at once.
LAZY_COMMANDS = {
    "services.cli.synth": {"synth": "render a synthetic dual-camera experiment"},
    "services.cli.service": {
        "serve": "the service: API and a worker",
        "worker": "a worker alone, for scale-out",
        "token": "API tokens",
        "migrate": "bring the database schema up to date",
        "demo": "submit the paper's diameters at two voltages",
    },
}


class _VersionAction(argparse.Action):
    """``--version``: what ``services.version`` says, read only when asked (it runs git)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_args: object) -> None:
        from services.version import version_line

        print(version_line())
        parser.exit(0)


#: ``build_parser``'s ``command`` for a parser with every command's options
EVERY_COMMAND = "*"


def build_parser(command: str | None = EVERY_COMMAND) -> argparse.ArgumentParser:
    """The ``helixlab`` parser; of the other modules' commands, only ``command``'s module is
    imported to add its options (every module's with ``EVERY_COMMAND``, none with None)."""
    parser = Parser(
        prog="helixlab",
        description="Kinematic models of helix-forming actuators from two-camera videos.",
    )
    parser.add_argument(
        "--version",
        action=_VersionAction,
        help="the package version and the git commit it was built from",
    )
    commands = subcommands(parser, "command")
    local.add_parsers(commands)
    for module, helps in LAZY_COMMANDS.items():
        if command == EVERY_COMMAND or command in helps:
            importlib.import_module(module).add_parsers(commands)
        else:
            for name, line in helps.items():
                commands.add_parser(name, help=line)
    client.add_parsers(commands)
    return parser


def _command(argv: Sequence[str]) -> str | None:
    """The command ``argv`` names: its first word that is no option (``helixlab``'s own
    options, --help and --version, take no value)."""
    return next((word for word in argv if not word.startswith("-")), None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command(argv)
    if command in LAZY_COMMANDS["services.cli.service"]:
        # before the command's module is imported: it loads NumPy, and OpenBLAS reads its
        # thread count only then
        from services.blas import one_thread_each

        one_thread_each()
    parser = build_parser(command)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already printed on one line
        return int(e.code or 0)
    from services.media.files import InputError

    try:
        status = args.run(args)
    except (InputError, ValueError) as e:
        message = " ".join(str(e).split())  # one line, whatever the message held
        print(f"helixlab {args.command}: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return status or 0
