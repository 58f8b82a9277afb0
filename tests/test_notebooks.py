"""The numbered notebooks check their own claims: asserts in code, no printed booleans.

A printed ``True`` is not a check (re-executing the notebook would store a ``False`` as the new
expected output without a sound); nbval runs with ``--nbval-lax``, so only exceptions and the
cells marked ``# NBVAL_CHECK_OUTPUT`` can fail. These tests keep the claims as asserts.
"""

import ast
import json
import re
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def code_cells(path):
    cells = json.loads(path.read_text())["cells"]
    return [c for c in cells if c["cell_type"] == "code"]


def test_there_are_numbered_notebooks():
    assert [p.name[:2] for p in NOTEBOOKS][:4] == ["00", "01", "02", "03"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_numbered_notebook_asserts_its_claims(path):
    asserts = 0
    for cell in code_cells(path):
        source = "".join(cell["source"])
        lines = [line for line in source.splitlines() if not line.lstrip().startswith("%")]  # IPython magics
        tree = ast.parse("\n".join(lines))
        asserts += sum(isinstance(node, ast.Assert) for node in ast.walk(tree))
    assert asserts >= 10, f"{path.name} holds only {asserts} asserts"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_no_notebook_prints_a_boolean_as_a_check(path):
    printed = re.compile(r"(:|=|\bis)\s*(True|False)\s*$")
    for index, cell in enumerate(code_cells(path)):
        for output in cell.get("outputs", []):
            text = "".join(output.get("text", ""))
            bad = [line for line in text.splitlines() if printed.search(line)]
            assert not bad, f"{path.name}, code cell {index} prints a boolean: {bad[0]!r}; assert it instead"
