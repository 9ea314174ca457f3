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


# The layers outside the core, lowest first (docs/ARCHITECTURE.md); a module may import its
# own layer and those below. Of the stages only the SAI comparison reaches sideways, for the
# clustering and the trees of the cross-section analysis.
LAYERS = [{"errors", "config", "units", "precision", "versions", "_lazy"}, {"core"},
          {"data", "io", "plot", "executables"}, {"scan", "section", "sai"}, {"run"},
          {"api"}, {"cli", "__main__", "__init__"}]
SIDEWAYS = {("sai", "section")}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _layer(part: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if part in layer)


@pytest.mark.parametrize("path", HOST, ids=lambda p: str(p.relative_to(CORE.parent)))
def test_imports_point_down_the_layers(path):
    here = _part(".".join(path.relative_to(CORE.parent.parent).with_suffix("").parts))
    for module, names in _core_imports(path):
        if not module.startswith("fowljax"):
            continue
        targets = [module] if module != "fowljax" else [f"fowljax.{n}" for n in names]
        for target in targets:
            there = _part(target)
            if there in ("__version__",) or there == here:
                continue
            sideways = _layer(there) == _layer(here) and (here, there) not in SIDEWAYS
            assert _layer(there) <= _layer(here) and not (
                sideways and _layer(here) == 3), f"{path.name} ({here}) imports {target}"


@pytest.mark.parametrize("path", sorted(CORE.parent.rglob("*.py")),
                         ids=lambda p: str(p.relative_to(CORE.parent)))
def test_no_function_takes_more_than_ten_parameters(path):
    # Settings travel as one object (a settings dataclass or a NamedTuple of options).
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            count = (len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
                     + (a.vararg is not None) + (a.kwarg is not None))
            assert count <= 10, f"{path.name}:{node.lineno} {node.name} takes {count}"
