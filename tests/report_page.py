"""Read back what a sensitube HTML report shows, without a browser (stdlib html.parser).

The report (``sensitube.report.html.write_report``) writes one ``<section>`` per part:
an ``<h2>`` title, ``<p>`` paragraphs, at most one table, embedded PNGs and at most one
plotly figure as JSON. :func:`read_page` returns them as plain Python values, so a test
can compare what the page quotes with the numbers it was made from.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path

#: A number as the report prints it (``%g`` or fixed point), for regular expressions.
NUMBER = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"


@dataclass
class PageSection:
    title: str = ""
    paragraphs: list[str] = field(default_factory=list)
    header: list[str] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)
    numeric: list[list[bool]] = field(default_factory=list)  # td class="num"
    images: list[bytes] = field(default_factory=list)  # decoded PNG data
    plot: dict | None = None


class _Reader(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.sections: list[PageSection] = []
        self._text: list[str] | None = None
        self._target = None
        self._json = False
        self._in_body = False

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "section":
            self.sections.append(PageSection())
        if not self.sections:
            return
        section = self.sections[-1]
        if tag in ("h2", "p", "th", "td"):
            self._text, self._target = [], tag
            if tag == "td":
                section.numeric[-1].append(attrs.get("class") == "num")
        elif tag == "tr" and self._in_body:
            section.rows.append([])
            section.numeric.append([])
        elif tag == "tbody":
            self._in_body = True
        elif tag == "img":
            prefix = "data:image/png;base64,"
            assert attrs["src"].startswith(prefix), attrs["src"][:40]
            section.images.append(base64.b64decode(attrs["src"][len(prefix):]))
        elif tag == "script" and attrs.get("type") == "application/json":
            self._text, self._json = [], True

    def handle_data(self, data):
        if self._text is not None:
            self._text.append(data)

    def handle_endtag(self, tag):
        if not self.sections:
            return
        section = self.sections[-1]
        if tag == "script" and self._json:
            section.plot = json.loads("".join(self._text))
            self._text, self._json = None, False
        elif tag == self._target and self._text is not None:
            text = "".join(self._text)
            if tag == "h2":
                section.title = text
            elif tag == "p":
                section.paragraphs.append(text)
            elif tag == "th":
                section.header.append(text)
            else:
                section.rows[-1].append(text)
            self._text, self._target = None, None
        elif tag == "tbody":
            self._in_body = False


def read_page(path: str | Path) -> list[PageSection]:
    reader = _Reader()
    reader.feed(Path(path).read_text(encoding="utf-8"))
    reader.close()
    return reader.sections


def assert_shows(text: str, value: float, digits: int = 3) -> None:
    """``text`` is ``value`` rounded to ``digits`` significant digits (half a unit of
    the last shown digit at most)."""
    shown = float(text)
    if value == 0:
        assert shown == 0, (text, value)
        return
    unit = 10.0 ** (math.floor(math.log10(abs(value))) - digits + 1)
    assert abs(shown - value) <= 0.5 * unit * (1 + 1e-9), (
        f"the page shows {text!r} for {value!r} ({digits} significant digits)")
