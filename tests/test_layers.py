"""The JAX core imports no host library and no higher layer; outside it, no module imports a
private core name (docs/ARCHITECTURE.md)."""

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


HOST = sorted(p for p in CORE.parent.rglob("*.py") if CORE not in p.parents)


def _core_imports(path):
    """(module, names) of every import of the core in ``path`` (absolute or relative)."""
    package = path.relative_to(CORE.parent.parent).with_suffix("").parts[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = list(package[:len(package) - node.level + 1]) if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            yield module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


@pytest.mark.parametrize("path", HOST, ids=lambda p: str(p.relative_to(CORE.parent)))
def test_no_module_outside_the_core_imports_a_private_core_name(path):
    for module, names in _core_imports(path):
        if not module.startswith("fowljax.core"):
            continue
        private = [part for part in module.split(".") if part.startswith("_")]
        private += [n for n in names if n.startswith("_")]
        assert not private, f"{path.name} imports {module}: {private}"
