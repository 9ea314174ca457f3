"""The JAX core imports no host library and no higher layer (docs/ARCHITECTURE.md)."""

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "fowljax" / "core"
ALLOWED = {"jax", "jaxtyping", "numpy", "equinox", "optimistix", "lineax", "typing",
           "__future__", "functools", "enum", "math", "dataclasses"}


@pytest.mark.parametrize("path", sorted(CORE.glob("*.py")), ids=lambda p: p.name)
def test_core_imports_only_array_libraries(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 1:  # from .x import y: inside the core
                continue
            assert node.level == 0, f"{path.name} imports from a higher layer"
            names = [node.module]
        else:
            continue
        for name in names:
            assert name.split(".")[0] in ALLOWED, f"{path.name} imports {name}"
