"""The report page: one self-contained HTML file (figures embedded as base64 PNG, no external
resources), so that it opens the same from disk, from an MLflow artifact view, or as an e-mail attachment.

The page checks itself: after ``load`` its script counts the figures that decoded (``complete`` and
``naturalWidth > 0``) and writes the count into ``#image-check`` (text and ``data-*`` attributes), for a
reader and for the headless-browser test alike.
"""

from __future__ import annotations

import base64
import datetime as dt
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from html import escape
from typing import Any

from dashboards.figures import Rendered


@dataclass(frozen=True)
class TableData:
    """A table of the page: a title, column names and rows of already formatted cells."""

    title: str
    columns: Sequence[str]
    rows: Sequence[Sequence[str]]


@dataclass(frozen=True)
class Item:
    """One figure slot: the figure, or why it is missing; its numbers; notes on runs left out."""

    title: str
    figure: Rendered | None = None
    missing: str | None = None
    table: TableData | None = None
    notes: Sequence[str] = field(default_factory=tuple)


_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; padding: 0 1em; }
h1 { margin-bottom: 0.2em; } .meta { color: #555; font-size: 0.9em; }
.warning, .missing { background: #fff4e5; border-left: 4px solid #f0a020; padding: 0.6em 1em; margin: 1em 0; }
figure { margin: 1.5em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption, .notes { font-size: 0.85em; color: #444; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
#image-check { font-size: 0.8em; color: #666; }
"""

# Written by the page itself once everything has loaded: how many figures decoded, and which did not.
_CHECK = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.querySelectorAll('img'));
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; });
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  var out = document.getElementById('image-check');
  out.dataset.total = String(imgs.length);
  out.dataset.loaded = String(ok.length);
  out.dataset.failed = JSON.stringify(bad.map(function (i) { return i.alt; }));
  out.dataset.titles = JSON.stringify(ok.map(function (i) { return i.alt; }));
  out.textContent = ok.length + ' of ' + imgs.length + ' figures loaded' +
    (bad.length ? ' (not loaded: ' + bad.map(function (i) { return i.alt; }).join(', ') + ')' : '');
});
"""


def table_html(table: TableData) -> str:
    head = "".join(f"<th>{escape(c)}</th>" for c in table.columns)
    body = "".join("<tr>" + "".join(f"<td>{escape(str(v))}</td>" for v in row) + "</tr>" for row in table.rows)
    return f"<h4>{escape(table.title)}</h4><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _item_html(item: Item) -> str:
    parts = [f'<section class="item"><h3>{escape(item.title)}</h3>']
    if item.figure is not None:
        data = base64.b64encode(item.figure.png).decode("ascii")
        parts.append(
            f'<figure><img alt="{escape(item.title, quote=True)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(item.figure.caption)}</figcaption></figure>"
        )
    else:
        parts.append(f'<div class="missing">Not drawn: {escape(item.missing or "no data")}</div>')
    if item.notes:
        parts.append('<ul class="notes">' + "".join(f"<li>{escape(n)}</li>" for n in item.notes) + "</ul>")
    if item.table is not None and item.table.rows:
        parts.append(table_html(item.table))
    parts.append("</section>")
    return "".join(parts)


def page(
    *,
    sweep: str,
    meta: Mapping[str, Any],
    warnings: Sequence[str],
    items: Sequence[Item],
    tables: Sequence[TableData],
    generated: dt.datetime | None = None,
) -> str:
    """The whole page as a string."""
    when = (generated or dt.datetime.now(dt.UTC)).strftime("%Y-%m-%d %H:%M UTC")
    meta_html = " &middot; ".join(f"{escape(k)}: <code>{escape(str(v))}</code>" for k, v in meta.items())
    warn_html = "".join(f'<div class="warning">{escape(w)}</div>' for w in warnings)
    items_html = "".join(_item_html(i) for i in items)
    tables_html = "".join(table_html(t) for t in tables) or "<p>No trials.</p>"
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(sweep)}: ablations report</title><style>{_STYLE}</style></head><body>"
        f'<h1>Sweep <code>{escape(sweep)}</code></h1><p class="meta">{meta_html} &middot; generated {when}</p>'
        f"{warn_html}<h2>Figures</h2>{items_html}<h2>Trials</h2>{tables_html}"
        f'<p id="image-check" data-total="" data-loaded="">figures not checked yet</p>'
        f"<script>{_CHECK}</script></body></html>\n"
    )
