"""Meta-tests: the public API is documented and its contract names exist."""

import importlib
import inspect
import pkgutil

import pytest

import sensitube

CONTRACT = ["ClosedLoopSystem", "Uncertainty", "tube_radius", "legacy_tube_radius",
            "sample_ellipsoid", "Trajectory", "output_sensitivity", "linear_worst_case"]


def public_modules():
    for info in pkgutil.walk_packages(sensitube.__path__, "sensitube."):
        if not info.name.endswith(".__main__"):  # running it is the CLI, not an import
            yield importlib.import_module(info.name)


@pytest.mark.parametrize("name", CONTRACT)
def test_contract_names_are_exported(name):
    assert name in sensitube.__all__ and hasattr(sensitube, name)


def test_every_public_callable_has_a_docstring():
    missing = []
    for module in public_modules():
        for name in getattr(module, "__all__", []):
            obj = getattr(module, name)
            if (inspect.isfunction(obj) or inspect.isclass(obj)) and not inspect.getdoc(obj):
                missing.append(f"{module.__name__}.{name}")
    assert not missing, missing


def test_core_docstrings_cite_the_paper_equations():
    for obj, equation in [(sensitube.tube_radius, "eq. 17"), (sensitube.ClosedLoopSystem.propagate, "eqs. 5"),
                          (sensitube.output_sensitivity, "eq. 6")]:
        assert equation in inspect.getdoc(obj), obj


def test_api_reference_builds_without_warnings_and_renders_every_export(tmp_path):
    """Sphinx (autodoc + napoleon + MathJax) with -W: a broken docstring fails the suite."""
    sphinx = pytest.importorskip("sphinx.cmd.build")
    from pathlib import Path

    source = Path(__file__).resolve().parents[1] / "docs" / "api"
    status = sphinx.build_main(["-q", "-W", "--keep-going", "-b", "html", str(source), str(tmp_path)])
    assert status == 0
    pages = "".join(page.read_text(encoding="utf-8") for page in tmp_path.glob("*.html"))
    assert pages.count('class="math') > 20  # the equations are MathJax nodes, not raw :math: text
    assert ":math:" not in pages
    undocumented = []
    for name in sensitube.__all__:
        obj = getattr(sensitube, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            if f'id="sensitube.{name}"' not in pages:
                undocumented.append(name)
    assert not undocumented, f"exported but not in docs/api: {undocumented}"
