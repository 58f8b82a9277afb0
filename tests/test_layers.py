"""The package's layers (dsm_lite/__init__.py's module map), read from the source of every module."""

import ast
import re
from pathlib import Path

import pytest

import dsm_lite
from dsm_lite import HELPERS, LAYERS

ROOT = Path(dsm_lite.__file__).parent
LAYER_OF = {name: i for i, layer in enumerate(LAYERS.values()) for name in layer}


def _modules():
    """{top-level module name: [source files]}, ``nn``'s files under ``nn``."""
    found = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts != ("__init__",):
            found.setdefault(parts[0], []).append(path)
    return found


def _imports(path):
    """(line, imported module, names) of every import in a file, function-level imports included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module, [a.name for a in node.names]))
    return out


def _package_module(name, imported):
    """The top-level dsm_lite module an import refers to (``from dsm_lite import distributed`` too)."""
    parts = name.split(".")
    if parts[0] != "dsm_lite":
        return []
    if len(parts) > 1:
        return [parts[1]]
    return [n for n in imported if n in LAYER_OF or n in HELPERS]


MODULES = _modules()


def test_every_module_is_on_the_map_and_the_map_is_in_the_docstring():
    on_map = set(LAYER_OF) | set(HELPERS)
    assert set(MODULES) == on_map, f"not on the map: {set(MODULES) - on_map}; gone: {on_map - set(MODULES)}"
    for name in LAYER_OF:
        assert f"``{name}``" in dsm_lite.__doc__, name


@pytest.mark.parametrize("module", sorted(LAYER_OF))
def test_a_module_imports_only_its_own_layer_and_those_below(module):
    for path in MODULES[module]:
        for line, name, names in _imports(path):
            for other in _package_module(name, names):
                if other in HELPERS or other == module:
                    continue
                assert LAYER_OF[other] <= LAYER_OF[module], (
                    f"{path.name}:{line}: {module} ({list(LAYERS)[LAYER_OF[module]]}) imports {other} "
                    f"({list(LAYERS)[LAYER_OF[other]]}), a higher layer")


@pytest.mark.parametrize("module", LAYERS["geometry"] + HELPERS)
def test_geometry_never_imports_torch_plotting_or_widgets(module):
    for path in MODULES[module]:
        for line, name, _ in _imports(path):
            assert name.split(".")[0] not in ("torch", "matplotlib", "ipywidgets", "pythreejs"), f"{path.name}:{line}: {name}"


@pytest.mark.parametrize("module", sorted(set(MODULES) - {"viewer"}))
def test_only_the_viewer_imports_widgets(module):
    for path in MODULES[module]:
        for line, name, _ in _imports(path):
            assert name.split(".")[0] not in ("ipywidgets", "pythreejs"), f"{path.name}:{line}: {name}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_imports_another_module_s_private_name(module):
    for path in MODULES[module]:
        for line, name, names in _imports(path):
            if name.startswith("dsm_lite") and not name.startswith(f"dsm_lite.{module}"):
                private = [n for n in names if n.startswith("_")]
                assert not private, f"{path.name}:{line}: imports {private} from {name}"
        # nor reaches into one through an attribute: ``train._batches``
        text = path.read_text()
        for match in re.finditer(r"\b(" + "|".join(LAYER_OF) + r")\._[a-z]\w*", text):
            assert match.group(1) == module, f"{path.name}: {match.group(0)}"


def test_the_checks_catch_a_violation(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import torch\nfrom dsm_lite.train import _batches\n\ndef f():\n    from dsm_lite.viewer import x\n")
    found = _imports(bad)
    assert [(n, names) for _, n, names in found] == [("torch", []), ("dsm_lite.train", ["_batches"]),
                                                      ("dsm_lite.viewer", ["x"])]
    assert _package_module("dsm_lite", ["distributed", "numpy"]) == ["distributed"]
