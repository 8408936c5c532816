"""The runtime's import graph, read from the source (issue 30): the runtime imports nothing of ours
outside itself, and its folders' arrows point one way (docs/architecture.md, "The runtime's parts")."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

RUNTIME = Path(__file__).resolve().parent.parent / "runtime"
PKG = "gaussianbev.runtime"
BASE = {"errors", "text", "version", "fileio", "user_cache", "cpu_features", "__init__"}  # any part may import these
# folder -> the other folders it may import (besides itself and the base modules)
MAY_IMPORT = {
    "base": set(),
    "geometry": set(),
    "scene": {"geometry"},
    "splat": {"geometry"},
    "engine": {"geometry", "scene", "splat"},
    "outputs": {"geometry", "scene", "splat", "engine"},
    "evaluation": {"geometry", "scene", "splat", "engine"},
}


def _module(path: Path) -> str:
    parts = path.relative_to(RUNTIME).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join((PKG,) + parts)


def _is_module(name: str) -> bool:
    rel = Path(*name.split(".")[2:]) if name.count(".") >= 2 else Path()
    return (RUNTIME / rel).with_suffix(".py").is_file() or (RUNTIME / rel / "__init__.py").is_file()


def _imports(path: Path) -> list[str]:
    """Absolute names of the modules `path` imports (an imported name that is a module counts as one)."""
    package = _module(path) if path.name == "__init__.py" else _module(path).rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append(mod)
            out += [f"{mod}.{a.name}" for a in node.names if _is_module(f"{mod}.{a.name}")]
    return out


def _part(module: str) -> str:
    rest = module.split(".")[2:]
    return "base" if not rest or rest[0] in BASE else rest[0]


SOURCES = sorted(RUNTIME.rglob("*.py"))


def test_the_runtime_imports_nothing_of_ours_outside_itself():
    bad = [(str(p.relative_to(RUNTIME)), m) for p in SOURCES for m in _imports(p)
           if m.split(".")[0] == "gaussianbev" and not (m == PKG or m.startswith(PKG + "."))]
    assert not bad, bad


@pytest.mark.parametrize("folder", sorted(MAY_IMPORT))
def test_folder_arrows_point_one_way(folder):
    assert len(SOURCES) > 30  # the walk sees the tree
    bad = []
    for p in SOURCES:
        here = _module(p)
        if _part(here) != folder or here == PKG:  # runtime/__init__.py is the lazy public face of every part
            continue
        for m in _imports(p):
            if m.startswith(PKG + ".") and _part(m) not in MAY_IMPORT[folder] | {folder, "base"}:
                bad.append((str(p.relative_to(RUNTIME)), m))
    assert not bad, bad


def test_every_folder_says_what_lives_there_and_what_it_may_import():
    for folder in sorted(set(MAY_IMPORT) - {"base"}):
        doc = ast.get_docstring(ast.parse((RUNTIME / folder / "__init__.py").read_text()))
        assert doc and "may import" in doc.lower(), folder
