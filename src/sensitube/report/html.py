"""A self-contained HTML report: figures embedded, interactive 3D views with bundled plotly.

The page needs no network: PNGs are embedded as data URIs and plotly.js (from the
``plotly`` package) is inlined. When everything has rendered the page sets
``<body data-ready="1" data-figures="N" data-plots="M">``, and any script error is
collected in ``data-errors``, which the end-to-end browser test reads.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from pathlib import Path

from .output import to_jsonable

__all__ = ["Section", "write_report"]


@dataclass
class Section:
    """One part of the report.

    ``paragraphs`` are plain text (escaped); ``table`` is a header row followed by rows;
    ``images`` are PNG paths, embedded; ``plot`` is a plotly figure as a dict
    (``{"data": [...], "layout": {...}}``).
    """

    title: str
    paragraphs: list[str] = field(default_factory=list)
    table: list[list] | None = None
    images: list[Path] = field(default_factory=list)
    plot: dict | None = None


_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 1200px;
       color: #222; line-height: 1.45; padding: 0 1rem; }
h1 { margin-bottom: 0.2rem; } .meta { color: #666; font-size: 0.9rem; }
section { margin: 2.5rem 0; } img { max-width: 100%; border: 1px solid #ddd; margin: 0.5rem 0; }
table { border-collapse: collapse; margin: 0.8rem 0; font-size: 0.92rem; }
th, td { border: 1px solid #ccc; padding: 0.3rem 0.6rem; text-align: left; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.plot { width: 100%; height: 640px; border: 1px solid #ddd; }
nav a { margin-right: 1rem; }
"""

_BOOT = """
window.__errors = [];
window.addEventListener("error", function (e) { window.__errors.push(String(e.message)); });
(function (original) {
  console.error = function () {
    window.__errors.push(Array.prototype.join.call(arguments, " "));
    return original.apply(console, arguments);
  };
})(console.error);
"""

_READY = """
(function () {
  var plots = document.querySelectorAll(".plot"), done = 0;
  function finish() {
    var images = Array.prototype.slice.call(document.images);
    Promise.all(images.map(function (img) {
      return img.complete ? Promise.resolve() : new Promise(function (ok) { img.onload = ok; img.onerror = ok; });
    })).then(function () {
      var shown = images.filter(function (img) { return img.naturalWidth > 0; }).length;
      document.body.dataset.figures = String(shown);
      document.body.dataset.plots = String(done);
      document.body.dataset.errors = window.__errors.join(" | ");
      document.body.dataset.ready = "1";
    });
  }
  if (!plots.length) { finish(); return; }
  plots.forEach(function (div) {
    var figure = JSON.parse(document.getElementById(div.id + "-data").textContent);
    Plotly.newPlot(div, figure.data, figure.layout, {responsive: true}).then(function () {
      done += 1; if (done === plots.length) finish();
    }, function (error) { window.__errors.push(String(error)); done += 1; if (done === plots.length) finish(); });
  });
})();
"""


def _image(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<img alt="{html.escape(Path(path).stem)}" src="data:image/png;base64,{data}">'


def _cell(value) -> str:
    text = str(value)
    try:
        float(text.split("/")[0])
        numeric = ' class="num"'
    except ValueError:
        numeric = ""
    return f"<td{numeric}>{html.escape(text)}</td>"


def _table(rows: list[list]) -> str:
    header, *body = rows
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    lines = "".join("<tr>" + "".join(_cell(c) for c in row) + "</tr>" for row in body)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{lines}</tbody></table>"


def write_report(path: str | Path, title: str, sections: list[Section], meta: str = "") -> None:
    """Write the self-contained page to ``path``."""
    from plotly.offline import get_plotlyjs

    needs_plotly = any(s.plot for s in sections)
    parts = []
    for index, section in enumerate(sections):
        anchor = f"s{index}"
        body = [f'<section id="{anchor}"><h2>{html.escape(section.title)}</h2>']
        body += [f"<p>{html.escape(p)}</p>" for p in section.paragraphs]
        if section.table:
            body.append(_table(section.table))
        if section.plot:
            payload = json.dumps(to_jsonable(section.plot)).replace("</", "<\\/")
            body.append(f'<div class="plot" id="plot{index}"></div>'
                        f'<script type="application/json" id="plot{index}-data">{payload}</script>')
        body += [_image(p) for p in section.images]
        body.append("</section>")
        parts.append("\n".join(body))
    navigation = " ".join(f'<a href="#s{i}">{html.escape(s.title)}</a>' for i, s in enumerate(sections))
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="icon" href="data:,">
<style>{_STYLE}</style><script>{_BOOT}</script>
{'<script>' + get_plotlyjs() + '</script>' if needs_plotly else ''}
</head><body>
<h1>{html.escape(title)}</h1><p class="meta">{html.escape(meta)}</p>
<nav>{navigation}</nav>
{''.join(parts)}
<script>{_READY}</script>
</body></html>
"""
    Path(path).write_text(page, encoding="utf-8")
