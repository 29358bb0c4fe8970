"""Write a :class:`~studies.report.document.Document` as one self-contained HTML page and as
Markdown.

HTML: a table of contents linking every section's id, the style sheet in the page, every
figure inlined as a ``data:image/png;base64`` URI (the page opens anywhere, alone).  Markdown:
the same sections and tables, the figures linked as the copies next to ``report.md``
(:attr:`Figure.link`).  Agreement cells carry a class in HTML (a colour) and a mark in
Markdown (:data:`MARKS`), so that the two read the same without colour.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

from .document import Document, Facts, Figure, Findings, Table, Text

#: The text mark of an agreement class in Markdown (and its legend).
MARKS = {"agree-ci": "✔", "agree-factor": "≈", "disagree": "✘", "diverged": "∞", "nodata": "–",
         "claim": "✔", "claim-diverged": "∞"}

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 80em; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.3em; border-bottom: 1px solid #ccc; margin-top: 2em; }
h3 { font-size: 1.1em; margin-top: 1.5em; }
table { border-collapse: collapse; margin: 0.6em 0 1em 0; font-size: 0.85em; }
caption { text-align: left; font-weight: bold; padding: 0.3em 0; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: right; }
th { background: #eee; } td.text { text-align: left; }
td.agree-ci, td.claim { background: #c8efc8; } td.agree-factor { background: #fff0b3; }
td.disagree { background: #f7c6c6; } td.diverged, td.claim-diverged { background: #e0c8f0; }
td.nodata { background: #eee; color: #777; }
dl.facts { display: grid; grid-template-columns: max-content auto; gap: 0.15em 1em; font-size: 0.9em; }
dl.facts dt { font-weight: bold; } dl.facts dd { margin: 0; }
figure { margin: 1em 0; } figure img { max-width: 100%; max-height: 40em; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
ul.findings li.holds::marker { content: "✔  "; color: #2a7d2a; }
ul.findings li.fails::marker { content: "✘  "; color: #b22; }
div.wide { overflow-x: auto; } nav.toc { font-size: 0.9em; } nav.toc li.l3 { margin-left: 1.2em; } nav.toc li.l4 { margin-left: 2.6em; } p.note { font-size: 0.85em; color: #555; }
code { background: #f4f4f4; padding: 0 0.2em; }
"""


def _inline_html(text: str) -> str:
    """Escape ``text``; backquoted spans become <code>."""
    parts = re.split(r"`([^`]*)`", str(text))
    return "".join(f"<code>{html.escape(p)}</code>" if i % 2 else html.escape(p) for i, p in enumerate(parts))


def _data_uri(path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def _is_number(text: str) -> bool:
    return bool(re.fullmatch(r"[-+]?[\d.]+(e[-+]?\d+)?( ± [\d.e+-]+)?|inf|-|–|", str(text).strip()))


def _table_html(t: Table) -> str:
    out = ['<div class="wide">', f'<table id="{html.escape(t.anchor)}">' if t.anchor else "<table>"]
    if t.caption:
        out.append(f"<caption>{_inline_html(t.caption)}</caption>")
    out.append("<thead><tr>" + "".join(f"<th>{_inline_html(h)}</th>" for h in t.header) + "</tr></thead><tbody>")
    for i, row in enumerate(t.rows):
        cells = []
        for j, cell in enumerate(row):
            cls = t.classes[i][j] if t.classes else ""
            cls = " ".join(c for c in (cls, "" if _is_number(cell) else "text") if c)
            cells.append(f'<td class="{cls}">{_inline_html(cell)}</td>' if cls else f"<td>{_inline_html(cell)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table></div>")
    if t.note:
        out.append(f'<p class="note">{_inline_html(t.note)}</p>')
    return "\n".join(out)


def _block_html(block) -> str:
    if isinstance(block, Text):
        return f"<p>{_inline_html(block.text)}</p>"
    if isinstance(block, Facts):
        return ('<dl class="facts">' + "".join(f"<dt>{_inline_html(k)}</dt><dd>{_inline_html(v)}</dd>"
                                               for k, v in block.items) + "</dl>")
    if isinstance(block, Table):
        return _table_html(block)
    if isinstance(block, Figure):
        alt = html.escape(block.caption, quote=True)
        return (f'<figure><img src="{_data_uri(block.path)}" alt="{alt}">'
                f"<figcaption>{_inline_html(block.caption)}</figcaption></figure>")
    if isinstance(block, Findings):
        if not block.items:
            return '<p class="note">No findings are defined for this study.</p>'
        items = []
        for claim, holds, evidence, where in block.items:
            state = "holds" if holds else "does not hold"
            place = f" ({_inline_html(where)})" if where else ""
            items.append(f'<li class="{"holds" if holds else "fails"}"><strong>{_inline_html(claim)}</strong>'
                         f"{place}: {state}. {_inline_html(evidence)}</li>")
        return '<ul class="findings">' + "".join(items) + "</ul>"
    raise TypeError(f"unknown block {type(block).__name__}")


def to_html(doc: Document) -> str:
    """The document as one self-contained HTML page."""
    toc = []
    for s in doc.sections:
        toc.append(f'<li class="l{s.level}"><a href="#{html.escape(s.anchor)}">{_inline_html(s.title)}</a></li>')
    body = [f"<h1>{_inline_html(doc.title)}</h1>"] + [_block_html(b) for b in doc.intro]
    body.append('<nav class="toc"><h2 id="contents">Contents</h2><ul>' + "".join(toc) + "</ul></nav>")
    for s in doc.sections:
        level = min(max(s.level, 2), 4)
        body.append(f'<section><h{level} id="{html.escape(s.anchor)}">{_inline_html(s.title)}</h{level}>')
        body += [_block_html(b) for b in s.blocks]
        body.append("</section>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(doc.title)}</title><style>{STYLE}</style></head>\n<body>\n"
            + "\n".join(body) + "\n</body></html>\n")


# ---------------------------------------------------------------------------- Markdown
def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _table_md(t: Table) -> str:
    lines = []
    if t.caption:
        lines += [f"**{t.caption}**", ""]
    lines.append("| " + " | ".join(_md_cell(h) for h in t.header) + " |")
    lines.append("|" + "|".join("---" for _ in t.header) + "|")
    for i, row in enumerate(t.rows):
        cells = []
        for j, cell in enumerate(row):
            cls = t.classes[i][j] if t.classes else ""
            mark = MARKS.get(cls, "")
            cells.append(_md_cell(f"{mark} {cell}" if mark else cell))
        lines.append("| " + " | ".join(cells) + " |")
    if t.note:
        lines += ["", t.note]
    return "\n".join(lines)


def _block_md(block, figures: bool) -> str:
    if isinstance(block, Text):
        return block.text
    if isinstance(block, Facts):
        return "\n".join(f"- **{k}**: {v}" for k, v in block.items)
    if isinstance(block, Table):
        return _table_md(block)
    if isinstance(block, Figure):
        if not figures:
            return f"Figure (in the report folder, `{block.link}`): {block.caption}"
        return f"![{block.caption}]({block.link})\n\n*{block.caption}*"
    if isinstance(block, Findings):
        if not block.items:
            return "No findings are defined for this study."
        out = []
        for claim, holds, evidence, where in block.items:
            place = f" ({where})" if where else ""
            out.append(f"- {'✔' if holds else '✘'} **{claim}**{place}: {'holds' if holds else 'does not hold'}. "
                       f"{evidence}")
        return "\n".join(out)
    raise TypeError(f"unknown block {type(block).__name__}")


def to_markdown(doc: Document, header: str = "", figures: bool = True) -> str:
    """The document as Markdown; ``header`` goes first (the generated-file notice);
    ``figures=False`` names each figure's file instead of linking it (docs/findings.md)."""
    out = [header] if header else []
    out += [f"# {doc.title}", ""]
    for b in doc.intro:
        out += [_block_md(b, figures), ""]
    out += ["## Contents", ""]
    for s in doc.sections:
        out.append("  " * (s.level - 2) + f"- [{s.title}](#{s.anchor})")
    out.append("")
    for s in doc.sections:
        # an explicit anchor, so that the contents' links do not depend on a renderer's slugs
        out += [f'<a id="{s.anchor}"></a>', "", "#" * min(max(s.level, 2), 4) + " " + s.title, ""]
        for b in s.blocks:
            out += [_block_md(b, figures), ""]
    return "\n".join(out).rstrip() + "\n"
