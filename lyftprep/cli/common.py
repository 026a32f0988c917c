"""Options several commands share.

``--catalog`` and ``--cache`` are accepted before the subcommand (``lyftprep --catalog X build``) or after it, at
any depth (``lyftprep catalog query EXPR --catalog X``). argparse copies every value a subparser holds over the
parent's, so every parser declares them with ``default=SUPPRESS`` (a parser that did not see the option leaves the
value another one parsed) and each command's own default is applied after parsing (:func:`apply_shared_defaults`).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

SHARED = ("catalog", "cache")
_DEFAULTS = "_shared_defaults"
HELP = {
    "catalog": "catalog file (default: ./catalog.yaml); before or after the subcommand",
    "cache": "cache root (local path or fsspec URL); overrides the catalog's; before or after the subcommand",
}


LOCAL_CACHE_HELP = (
    "where copies of an object-store cache's files are kept on this machine, size-bounded (default: "
    "$LYFTPREP_LOCAL_CACHE or ~/.cache/lyftprep; $LYFTPREP_LOCAL_CACHE_BYTES bounds it, default 32GiB)"
)


def _declare(p: argparse.ArgumentParser, name: str, help: str | None = None) -> None:
    p.add_argument(f"--{name}", default=argparse.SUPPRESS, metavar=name.upper(), help=help or HELP[name])
    if name == "cache":  # wherever a cache is named, so is where its remote files are kept locally
        p.add_argument("--local-cache", default=argparse.SUPPRESS, metavar="DIR", help=LOCAL_CACHE_HELP)


def apply_local_cache(args: argparse.Namespace) -> None:
    """``--local-cache DIR`` applies to every catalog the command (and its worker processes) opens: it becomes
    ``$LYFTPREP_LOCAL_CACHE``."""
    import os

    if getattr(args, "local_cache", None):
        os.environ["LYFTPREP_LOCAL_CACHE"] = os.path.abspath(os.path.expanduser(args.local_cache))


def add_shared_option(p: argparse.ArgumentParser, name: str, default: str | None, help: str | None = None) -> None:
    """Declare ``--NAME`` (one of :data:`SHARED`) on a command's parser, with the command's own default."""
    _declare(p, name, help)
    p.set_defaults(**{_DEFAULTS: {**(p.get_default(_DEFAULTS) or {}), name: default}})


def add_catalog_options(p: argparse.ArgumentParser, nested: bool = False) -> None:
    """``--catalog`` (default ./catalog.yaml) and ``--cache``; ``nested``: a subcommand's subcommand (its parent
    already set the defaults)."""
    if nested:
        add_top_level_options(p)
        return
    add_shared_option(p, "catalog", "catalog.yaml")
    add_shared_option(p, "cache", None)


def add_top_level_options(parser: argparse.ArgumentParser) -> None:
    for name in SHARED:
        _declare(parser, name)


def apply_shared_defaults(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Fill in the command's defaults for the shared options not given; refuse one the command does not take."""
    defaults = getattr(args, _DEFAULTS, {})
    for name in SHARED:
        if name in defaults:
            if not hasattr(args, name):
                setattr(args, name, defaults[name])
        elif hasattr(args, name):
            parser.error(f"--{name} does not apply to `lyftprep {args.command}`")


class _Once(argparse.Action):
    """An option a command takes once: a repetition is refused rather than silently keeping the last value."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        seen = getattr(namespace, "_given_once", frozenset())
        if self.dest in seen:
            parser.error(
                f"{option_string} given twice ({getattr(namespace, self.dest)} and {values}): "
                "this command takes one noise setting"
            )
        namespace._given_once = seen | {self.dest}
        setattr(namespace, self.dest, values)


def add_noise_option(p: argparse.ArgumentParser, many: bool, help: str, dest: str = "noise", default=None) -> None:
    """``--noise``: ``many`` accumulates (``--noise a b --noise c`` is a, b, c), else one setting, given once."""
    if many:
        p.add_argument("--noise", dest=dest, nargs="+", action="extend", metavar="NAME", default=default, help=help)
    else:
        p.add_argument("--noise", dest=dest, action=_Once, metavar="NAME", default=default, help=help)


def noise_list(names: Sequence[str] | None, default: Sequence[str] | None = None) -> list[str] | None:
    """The accumulated ``--noise`` names in order, each once (``--noise a --noise a`` is a)."""
    if not names:
        return list(default) if default is not None else None
    return list(dict.fromkeys(names))


def add_source_option(p: argparse.ArgumentParser, help: str, one_per_flag: bool = False) -> None:
    """``--source NAME``, repeatable and accumulating like ``--noise`` (``--source a b --source c`` is a, b, c).

    ``one_per_flag`` for a command with a positional argument (``catalog query EXPR``): a flag taking several
    names would swallow the positional (``--source a "speed_mps > 3"``), so there each flag takes one name.
    """
    if one_per_flag:
        p.add_argument("--source", dest="source", action="append", metavar="NAME", default=None, help=help)
    else:
        p.add_argument("--source", dest="source", nargs="+", action="extend", metavar="NAME", default=None, help=help)


def source_list(names: Sequence[str] | None) -> list[str] | None:
    """The accumulated ``--source`` names in order, each once; None when none was given."""
    return list(dict.fromkeys(names)) if names else None
