"""The import layers of docs/architecture.md: no module imports a layer above its own.

Every module under ``src/chamelion_cli`` is parsed with :mod:`ast`; every ``import`` of the package
counts, at module level, under ``if TYPE_CHECKING:`` and inside functions alike. A module may import
its own layer and the layers below it. The exceptions that exist are listed in :data:`KNOWN`, each
with its reason, so the suite passes today and any new upward import fails.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = "chamelion_cli"
DOC = ROOT / "docs" / "architecture.md"

# The layer order, lowest first: a module may import its own layer and those before it. Keys are the
# package's top-level modules and sub-packages ("__init__" is the package root).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "types", "testhooks"),
    ("geometry",),
    ("io", "distributed"),
    ("mapping", "sim", "augment", "align"),
    ("model",),
    ("detect",),
    ("track",),
    ("batch",),
    ("score",),
    ("commands",),
    ("cli", "__init__"),
)

# Modules that sit below their package's layer. score.metrics defines the data contract's metrics
# with no import of the package at all; training's validation counts with it too.
MODULE_LAYER: dict[str, str] = {
    "chamelion_cli.score.metrics": "errors",
}

# Upward imports that exist, (importer, imported module): why each is allowed.
KNOWN: dict[tuple[str, str], str] = {
    (
        "chamelion_cli.types",
        "chamelion_cli.geometry.transforms",
    ): "Scan.points_in_map applies the pose with geometry's transform, imported inside the method",
}


@dataclass(frozen=True)
class Import:
    """One import of the package: who imports what, where."""

    importer: str
    imported: str
    line: int
    kind: str  # "module", "type-checking" or "function"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _kind(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> str:
    kind = "module"
    while node in parents:
        node = parents[node]
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            return "function"
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            kind = "type-checking"
    return kind


def _is_module(name: str) -> bool:
    base = SRC.joinpath(*name.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _targets(node: ast.Import | ast.ImportFrom, importer: str, is_package: bool) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        base = importer.split(".") if is_package else importer.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        module = ".".join(base + ([node.module] if node.module else []))
    else:
        module = node.module or ""
    out = []
    for alias in node.names:
        sub = f"{module}.{alias.name}"
        out.append(sub if _is_module(sub) else module)
    return out


def package_imports() -> list[Import]:
    """Every import of the package by a module of the package."""
    found = []
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        importer = _module_name(path)
        tree = ast.parse(path.read_text(), filename=str(path))
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for target in _targets(node, importer, path.name == "__init__.py"):
                if target == PACKAGE or target.startswith(PACKAGE + "."):
                    found.append(Import(importer, target, node.lineno, _kind(node, parents)))
    return found


def _key(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def layer_of(module: str) -> int:
    """The index in :data:`LAYERS` of a module of the package."""
    for name, key in MODULE_LAYER.items():
        if module == name or module.startswith(name + "."):
            return _index(key, module)
    return _index(_key(module), module)


def _index(key: str, module: str) -> int:
    for i, layer in enumerate(LAYERS):
        if key in layer:
            return i
    raise AssertionError(
        f"{module}: '{key}' is in no layer; add it to LAYERS here and to the layer order in {DOC.name}"
    )


def _version_only(imp: Import) -> bool:
    # The package root defines __version__ and imports nothing when loaded (its API names resolve
    # lazily), so reading the version from it is allowed everywhere.
    return imp.imported == PACKAGE and _imports_version(imp)


def _imports_version(imp: Import) -> bool:
    path = SRC.joinpath(*imp.importer.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.lineno == imp.line and node.module == PACKAGE:
            return all(alias.name == "__version__" for alias in node.names)
    return False


def upward_imports() -> list[Import]:
    """The imports of a layer above the importer's."""
    return [
        imp
        for imp in package_imports()
        if layer_of(imp.imported) > layer_of(imp.importer) and not _version_only(imp)
    ]


def layer_order_text() -> str:
    """The layer order as docs/architecture.md states it."""
    return " → ".join(", ".join(f"`{k}`" for k in layer) for layer in LAYERS)


def test_every_module_has_a_layer() -> None:
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        layer_of(_module_name(path))


def test_no_module_imports_a_layer_above_its_own() -> None:
    new = [imp for imp in upward_imports() if (imp.importer, imp.imported) not in KNOWN]
    lines = [
        f"{imp.importer}:{imp.line} imports {imp.imported} ({imp.kind} level): layer "
        f"{layer_of(imp.importer)} -> {layer_of(imp.imported)}"
        for imp in new
    ]
    assert not lines, "imports of a higher layer (see docs/architecture.md):\n" + "\n".join(lines)


def test_known_exceptions_still_exist() -> None:
    seen = {(imp.importer, imp.imported) for imp in upward_imports()}
    gone = [pair for pair in KNOWN if pair not in seen]
    assert not gone, f"no longer imported upward, remove from KNOWN and docs/architecture.md: {gone}"


@pytest.mark.parametrize("pair", sorted(KNOWN))
def test_known_exceptions_are_documented(pair: tuple[str, str]) -> None:
    text = DOC.read_text()
    assert pair[0] in text and pair[1] in text, f"{pair} is not described in {DOC.name}"


def test_the_doc_states_the_same_order() -> None:
    assert layer_order_text() in DOC.read_text(), f"{DOC.name} must state: {layer_order_text()}"


def test_the_rule_catches_an_upward_import() -> None:
    # The parser must see imports in functions and TYPE_CHECKING blocks, not only at module level.
    source = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from chamelion_cli.detect.config import DetectConfig\n"
        "def f():\n    from chamelion_cli.score import compare\n"
    )
    tree = ast.parse(source)
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    kinds = [_kind(n, parents) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert sorted(kinds) == ["function", "module", "type-checking"]
    assert layer_of("chamelion_cli.score.compare") > layer_of("chamelion_cli.model.trainer")
    assert layer_of("chamelion_cli.score.metrics") < layer_of("chamelion_cli.geometry.voxels")
