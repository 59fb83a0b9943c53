"""Help texts for argparse: docstrings without their reStructuredText markup.

argparse prints a description verbatim, so a module docstring used as
``description=`` would show ````x````, ```name```, ``:class:`X``` and ``::``
to the user. `plain` removes that markup; every CLI module passes its help
texts through it.
"""

from __future__ import annotations

import argparse
import sys

import re

__all__ = ["plain", "renamed_option"]

_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`~?([^`<]+?)(?:\s*<[^>]+>)?`")  # :class:`X`, :func:`~a.b`, :ref:`t <x>`
_LITERAL = re.compile(r"``([^`]+)``")
_INTERPRETED = re.compile(r"(?<![\w`])`([^`]+)`(?![\w`])")
_LINK = re.compile(r"`([^`<]+?)\s*<([^>]+)>`_+")


def plain(text: str | None) -> str | None:
    """``text`` with its rST inline markup removed, for ``--help``.

    Literals (````x````), interpreted text (```x```), roles (``:func:`x```),
    links (```text <url>`_``: the text and the address) and literal-block
    markers (a paragraph ending in ``::`` keeps one colon, a line holding only
    ``::`` is dropped) become plain text; everything else, including the line
    layout, is kept.

    Parameters
    ----------
    text : str or None
        A docstring or help text (None passes through, as argparse allows).

    Returns
    -------
    str or None
    """
    if text is None:
        return None
    text = _LINK.sub(lambda m: f"{m.group(1)} ({m.group(2)})", text)
    text = _ROLE.sub(lambda m: m.group(1).split(".")[-1] if m.group(0).find("~") >= 0 else m.group(1), text)
    text = _LITERAL.sub(r"\1", text)
    text = _INTERPRETED.sub(r"\1", text)
    lines = []
    for line in text.splitlines():
        if line.strip() == "::":
            continue
        if line.rstrip().endswith("::"):
            line = line.rstrip()[:-1]
        lines.append(line)
    return "\n".join(lines)


def renamed_option(*old: str) -> type[argparse.Action]:
    """An argparse action storing a value whose option was renamed; the old spellings say so on stderr.

    Use ``p.add_argument("--new", "--old", action=renamed_option("--old"), ...)``:
    both spellings set the same destination, and the old one prints one line
    naming the new spelling (the command-line form of a DeprecationWarning).

    Parameters
    ----------
    *old : str
        The deprecated option strings.

    Returns
    -------
    type
        An `argparse.Action` subclass (stores like the default action).
    """

    class Renamed(argparse._StoreAction):
        def __call__(self, parser, namespace, values, option_string=None):
            if option_string in old:
                print(f"{parser.prog}: {option_string} is deprecated; use {self.option_strings[0]}", file=sys.stderr)
            super().__call__(parser, namespace, values, option_string)

    return Renamed
