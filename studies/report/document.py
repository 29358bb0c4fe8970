"""The report as data: sections of blocks, which :mod:`studies.report.render` writes as HTML
and as Markdown, so that the two files say the same thing.

A block is one of :class:`Text`, :class:`Facts`, :class:`Table`, :class:`Figure` and
:class:`Findings`; a :class:`Section` is a titled list of blocks with an anchor, and a
:class:`Document` the title, the header facts and the sections in order.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Text:
    """A paragraph of plain text (escaped by the renderers; ``code`` spans in backquotes)."""

    text: str


@dataclass(frozen=True)
class Facts:
    """Label -> value lines (conditions, command, commit, seeds)."""

    items: tuple  # of (label, value)


@dataclass(frozen=True)
class Table:
    """A table: header, rows of cell texts, and per cell an optional CSS class (agreement).

    ``classes`` has the shape of ``rows`` (or is empty); a class names the agreement of that
    cell (:data:`studies.report.build.AGREEMENT_CLASSES`) and is shown as a colour in HTML and
    as a mark in Markdown.
    """

    caption: str
    header: tuple
    rows: tuple
    classes: tuple = ()
    note: str = ""
    anchor: str = ""


@dataclass(frozen=True)
class Figure:
    """A PNG: its file (inlined as a data: URI in HTML, linked from Markdown) and caption."""

    path: object
    caption: str
    #: Path of the copy next to report.md, relative to the report folder.
    link: str = ""


@dataclass(frozen=True)
class Findings:
    """A study's findings: (claim, holds, evidence, where) per statement."""

    items: tuple


@dataclass
class Section:
    """A titled part of the report; ``anchor`` is its id in index.html."""

    title: str
    anchor: str
    blocks: list = field(default_factory=list)
    level: int = 2


@dataclass
class Document:
    title: str
    intro: list = field(default_factory=list)
    sections: list = field(default_factory=list)


def anchor(text: str) -> str:
    """An HTML id from ``text``: lower case, runs of other characters as one ``-``."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "section"
