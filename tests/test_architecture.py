"""The package's layers and import direction (import-linter), and no import cycles.

The layers, top to bottom: cli > studies > report > planning | observers > robots >
core > _engine (pyproject.toml, [tool.importlinter]). A module may import only from
layers below its own; planning and observers are independent of each other.
"""

import pytest

grimp = pytest.importorskip("grimp")


def test_import_linter_contracts_are_kept():
    from importlinter.application.use_cases import lint_imports

    assert lint_imports() == 0  # 0: every contract kept (the report is printed on failure)


def test_no_import_cycles_between_modules():
    graph = grimp.build_graph("sensitube")
    cycles = []
    for module in sorted(graph.modules):
        for imported in graph.find_modules_directly_imported_by(module):
            if imported != module and graph.chain_exists(importer=imported, imported=module):
                cycles.append(" -> ".join(graph.find_shortest_chain(importer=imported, imported=module))
                              + f" -> {imported}")
    assert not cycles, "import cycles:\n" + "\n".join(sorted(set(cycles)))
