"""The HTML report is self-contained and renders in a headless browser without errors."""

import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from browser import render  # noqa: E402
from sensitube.report.html import Section, write_report  # noqa: E402


def make_page(tmp_path):
    figure, axis = plt.subplots()
    axis.plot([0, 1], [0, 1])
    figure.savefig(tmp_path / "line.png")
    plt.close(figure)
    scatter = {"data": [{"type": "scatter3d", "x": [0, 1], "y": [0, 1], "z": [0, 1], "mode": "lines"}],
               "layout": {"title": {"text": "path"}}}
    sections = [Section("A", ["text <b>escaped</b>"], [["k", "v"], ["a", 1]], [tmp_path / "line.png"], scatter),
                Section("B", images=[tmp_path / "line.png"])]
    page = tmp_path / "index.html"
    write_report(page, "Test report", sections, "meta")
    return page


def test_report_needs_no_network(tmp_path):
    text = make_page(tmp_path).read_text()
    markup = re.sub(r"<script[^>]*>.*?</script>", "", text, flags=re.S)  # plotly's own strings
    assert "<script src=" not in text
    assert 'src="http' not in markup and 'href="http' not in markup
    assert "&lt;b&gt;escaped&lt;/b&gt;" in text


def test_report_renders_its_figures_and_plot_without_errors(tmp_path):
    state = render(make_page(tmp_path), screenshot=tmp_path / "shot.png")
    assert state.get("ready") == "1"
    assert state["errors"] == ""
    assert state["figures"] == "2" and state["plots"] == "1"


def test_a_script_error_is_reported(tmp_path):
    page = make_page(tmp_path)
    page.write_text(page.read_text().replace("<nav>", "<script>undefinedFunction();</script><nav>"))
    assert "undefinedFunction" in render(page)["errors"]


def test_report_shows_exactly_the_sections_it_was_given(tmp_path):
    """Read the page back (no browser): titles, escaped text, the table's cells with
    numbers right-aligned, the PNG bytes and the plot's data are what went in."""
    from report_page import read_page

    page = make_page(tmp_path)
    png = (tmp_path / "line.png").read_bytes()
    first, second = read_page(page)
    assert first.title == "A" and second.title == "B"
    assert first.paragraphs == ["text <b>escaped</b>"] and second.paragraphs == []
    assert first.header == ["k", "v"]
    assert first.rows == [["a", "1"]] and first.numeric == [[False, True]]
    assert second.rows == []
    assert first.images == [png] and second.images == [png]
    assert first.plot["data"][0]["z"] == [0, 1]
    assert first.plot["layout"]["title"]["text"] == "path"
    assert second.plot is None
