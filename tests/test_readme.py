"""The README's Python example runs, and its tubes are not vacuous.

Coverage itself is tested on small systems in test_tubes_on_systems.py; here the
first-order tube with 10 % bounds is only checked grossly (most runs inside, and some
run reaching past half the radius), since the second-order remainder can poke out by a
few per cent where the tube narrows.
"""

import re
from pathlib import Path

import numpy as np


def test_readme_python_example_runs():
    text = (Path(__file__).parent.parent / "README.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", text, re.S)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["state_tubes"].shape == (301, 2)
    deviation = np.abs(namespace["runs"].q - namespace["nominal"].q)
    inside = np.all(deviation <= namespace["state_tubes"] * (1 + 1e-9) + 1e-12, axis=(1, 2))
    assert inside.mean() >= 0.9
    # not vacuous: some run comes close to the boundary (a tube that is much too wide,
    # or infinite, fails). Where the radius is 0 (the velocity at t = 0, known
    # exactly), so is the deviation.
    radius = np.broadcast_to(namespace["state_tubes"], deviation.shape)
    wide = radius > 1e-12
    assert np.all(deviation[~wide] <= 1e-12)
    worst = (deviation[wide] / radius[wide]).max()
    assert worst > 0.5, f"largest deviation/radius is {worst:.3g}"
