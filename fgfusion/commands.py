"""The command line's argparse helpers, one of each: a subcommand registered from the function
that runs it, and an option naming a file to write.

Every subcommand (``fgfusion bench``, ``record``, ``report``, ...) is made by :func:`add_command`:
its one-line ``summary`` goes into ``fgfusion --help``, and its ``--help`` text is the docstring
of the function that runs it, so the words describing a command live once, next to its code.
"""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

__all__ = ["add_command", "output_file"]


def add_command(subparsers, name: str, func, summary: str) -> argparse.ArgumentParser:
    """The subcommand ``name`` running ``func(args)``: ``summary`` in the command list, ``func``'s
    docstring as its description (``--help``). Returns its parser for the options."""
    p = subparsers.add_parser(name, help=summary, description=inspect.getdoc(func))
    p.set_defaults(func=func)
    return p


def output_file(path: str) -> str:
    """The ``type=`` of an option naming a file the command writes (``--json``, ``--out``): its
    folder is made when the command line is read, before any work, so a path that cannot be
    written fails at once with its reason instead of after a long run; a folder where a file is
    expected is refused."""
    p = Path(path)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: is a folder; expected a file name")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{path}: cannot make its folder {p.parent} ({exc.strerror or exc})") from None
    return path
