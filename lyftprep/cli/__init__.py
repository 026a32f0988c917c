"""The ``lyftprep`` command line: one module per command, each with ``add_parser`` and ``run``.

Errors: a :class:`~lyftprep.errors.BadInputError` prints one line naming the file/array/scene/frame and exits
with code 2; other lyftprep errors exit with 1. Set ``LYFTPREP_TRACEBACK=1`` for the full traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from lyftprep import __version__
from lyftprep.cli.common import add_top_level_options, apply_local_cache, apply_shared_defaults
from lyftprep.errors import LyftprepError

# (command, module) in the order `--help` lists them.
COMMANDS: tuple[tuple[str, str], ...] = (
    ("synth", "lyftprep.cli.synth"),
    ("inspect", "lyftprep.cli.inspect"),
    ("init", "lyftprep.cli.init"),
    ("build", "lyftprep.cli.build"),
    ("catalog", "lyftprep.cli.catalog"),
    ("verify", "lyftprep.cli.verify"),
    ("gc", "lyftprep.cli.gc"),
    ("render", "lyftprep.cli.render"),
    ("train", "lyftprep.cli.train"),
    ("evaluate", "lyftprep.cli.evaluate"),
    ("report", "lyftprep.cli.report"),
    ("chop", "lyftprep.cli.chop"),
    ("score", "lyftprep.cli.score"),
    ("predict", "lyftprep.cli.predict"),
)


class _Parser(argparse.ArgumentParser):
    """argparse exits with 2 on bad arguments already; keep its message on one line."""


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="lyftprep", description="Convert Lyft-style zarr scenes into compact, queryable shards.")
    parser.add_argument("--version", action="version", version=f"lyftprep {__version__}")
    add_top_level_options(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for _name, module_name in COMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # command not built in this checkout
            raise
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line as a command sees it: shared options given before or after it, its defaults filled in."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        raise SystemExit(2)
    apply_shared_defaults(parser, args)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    apply_local_cache(args)
    try:
        return int(args._run(args) or 0)
    except LyftprepError as exc:
        if os.environ.get("LYFTPREP_TRACEBACK"):
            raise
        print(f"lyftprep {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("lyftprep: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
