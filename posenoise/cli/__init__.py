"""The ``posenoise`` command line: parses arguments and calls library functions, nothing else.

One module per command group (:data:`posenoise.cli.commands.COMMANDS`), each with ``add_parser(sub)``
(its sub-commands and options), ``run(args) -> int`` and, where a library parameter's flag is not
``--param-name``, ``FLAGS``. A group module imports the library it drives at module level, torch
included, so :func:`main` imports only the group of the command being run (``posenoise --help``
imports none). User errors (a bad file, an impossible option) print one line
``posenoise: error: ...`` on stderr and exit with status 2; argparse's own usage errors exit 2 as well.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import re
import sys
from types import ModuleType
from typing import Mapping, Sequence

from posenoise import __version__
from posenoise.allocator import keep_freed_memory
from posenoise.cli.commands import COMMANDS
from posenoise.errors import PosenoiseError

__all__ = ["main", "build_parser", "command_module"]


def command_module(name: str) -> ModuleType:
    """The module of command group ``name`` (``posenoise.cli.<name>``), imported on first use."""
    return importlib.import_module(f"posenoise.cli.{name.replace('-', '_')}")


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser with the full options of ``commands`` (default: every group); the other groups are
    listed with their help only."""
    parser = argparse.ArgumentParser(
        prog="posenoise",
        description="Visual odometry and pose-noise robustness of embodied scene memory (EMQA, CVPR 2022).",
    )
    parser.add_argument("--version", action="version", version=f"posenoise {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    full = COMMANDS if commands is None else commands
    for name, text in COMMANDS.items():
        if name in full:
            command_module(name).add_parser(sub)
        else:
            sub.add_parser(name, help=text)
    return parser


# library parameter -> flag, where the flag is not --param-name (a group's FLAGS take precedence)
FLAGS: dict[str, str] = {"tours_dir": "--tours", "scenes_dir": "--scenes", "data_dir": "--data", "tour_path": "--tour",
                         "episodes_dir": "--episodes", "models_dir": "--models", "overrides": "--set", "kind": "--model",
                         "stage": "--action", "count": "--count", "refine_hw": "--refine-size",
                         "open3d_sizes": "--open3d-size", "mapper_path": "--mapper"}


def error_line(exc: PosenoiseError, flags: Mapping[str, str]) -> str:
    """The one line the CLI prints for ``exc``: the library names parameters (``param`` and, in the
    message, in backquotes: ```force```); the CLI names their flags (``flags``, then :data:`FLAGS`,
    else ``--param-name``)."""
    def flag(name: str) -> str:
        return flags.get(name) or FLAGS.get(name) or "--" + name.replace("_", "-")

    msg = re.sub(r"`([a-z][a-z0-9_]*)`", lambda m: flag(m.group(1)), str(exc))
    return msg if exc.param is None or msg.startswith(flag(exc.param)) else f"{flag(exc.param)} {msg}"


def _command_of(argv: Sequence[str]) -> list[str]:
    """The command group named in ``argv`` (the first token that is one), as a list; none: []."""
    return [a for a in argv if a in COMMANDS][:1]


DATA_PARALLEL = {("vo", "train"), ("ego", "train"), ("semmap", "train"), ("qa", "train")}
"""The commands that train over torchrun's processes (posenoise.distributed); any other command
started N times by torchrun would write the same files N times, so it is refused there."""


def _check_processes(args: argparse.Namespace) -> None:
    world = os.environ.get("WORLD_SIZE", "1")
    if world.strip() in ("", "1"):
        return
    action = next((getattr(args, k) for k in vars(args) if k.endswith("_command") and getattr(args, k)), None)
    if (args.command, action) not in DATA_PARALLEL:
        names = ", ".join(" ".join(c) for c in sorted(DATA_PARALLEL))
        raise PosenoiseError(f"'{args.command}{' ' + action if action else ''}' runs in one process, not over "
                             f"torchrun's {world} (WORLD_SIZE); data-parallel: {names}")


def console() -> int:
    """The ``posenoise`` console script and ``python -m posenoise``: the process's malloc thresholds
    (:func:`posenoise.allocator.keep_freed_memory`: fewer page faults between render batches), then
    :func:`main` on the command line. Tests call :func:`main` and leave their process's allocator alone."""
    keep_freed_memory()
    return main()


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default: the command line), run the command; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    module = command_module(args.command)
    try:
        _check_processes(args)
        return module.run(args)
    except PosenoiseError as e:
        print(f"posenoise: error: {error_line(e, getattr(module, 'FLAGS', {}))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("posenoise: interrupted", file=sys.stderr)
        return 130
