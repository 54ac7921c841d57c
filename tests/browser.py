"""Open a page in headless Chromium (Debian's ``chromium``) and read what it rendered."""

import re
import shutil
import subprocess

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def require_chromium():
    if CHROMIUM is None:
        pytest.skip("headless Chromium is not installed (apt-get install chromium; .ci/run does)")


def render(page, screenshot=None) -> dict:
    """The ``data-*`` attributes the report sets on <body> once everything has rendered."""
    require_chromium()
    flags = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader",
             "--enable-unsafe-swiftshader", "--virtual-time-budget=20000",
             "--window-size=1280,2000"]
    url = page.resolve().as_uri()
    result = subprocess.run(flags + ["--dump-dom", url], capture_output=True, text=True, timeout=180)
    if screenshot is not None:
        subprocess.run(flags + [f"--screenshot={screenshot}", url], capture_output=True, timeout=180)
    body = re.search(r"<body([^>]*)>", result.stdout)
    assert body, f"chromium rendered no <body>: {result.stderr[-2000:]}"
    return dict(re.findall(r'data-([a-z]+)="([^"]*)"', body.group(1)))
