"""The import graph, read from the source: the runtime imports nothing of ours outside itself and its
folders' arrows point one way (docs/architecture.md, "The runtime's parts"); the torch wing's folders
(`gaussianbev/nn`, `data`, `training`) point one way too and never at export/ or the CLI
(docs/architecture.md, "The torch wing's parts")."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
RUNTIME = REPO / "runtime"
WING = REPO / "gaussianbev"
PKG = "gaussianbev.runtime"
# import name -> source folder (pyproject's package-dir)
ROOTS = {"gaussianbev.runtime": RUNTIME, "gaussianbev.export": REPO / "export", "gaussianbev.cli": REPO / "cli",
         "gaussianbev": WING}
# any part may import these
BASE = {"errors", "text", "version", "fileio", "staging", "user_cache", "cpu_features", "__init__"}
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
# The torch wing: part of gaussianbev/ -> the parts of ours it may import besides itself ("runtime" is
# gaussianbev.runtime, "top" is gaussianbev/__init__.py)
WING_MAY_IMPORT = {
    "top": {"runtime"},
    "config": {"runtime"},
    "nn": {"config", "runtime"},
    "data": {"runtime"},
    "training": {"config", "nn", "data", "runtime"},
    "synth": {"data"},  # the old public path of the synthetic world, re-exporting data.synth
}
FOLDERS = ("nn", "data", "training")


def _root_of(name: str) -> tuple[str, Path]:
    for pkg in sorted(ROOTS, key=len, reverse=True):
        if name == pkg or name.startswith(pkg + "."):
            return pkg, ROOTS[pkg]
    raise KeyError(name)


def _module(path: Path) -> str:
    pkg, root = max(((p, r) for p, r in ROOTS.items() if path.is_relative_to(r)), key=lambda pr: len(pr[0]))
    parts = path.relative_to(root).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join((pkg,) + parts)


def _is_module(name: str) -> bool:
    if name.split(".")[0] != "gaussianbev":
        return False
    pkg, root = _root_of(name)
    rel = Path(*name[len(pkg) + 1:].split(".")) if name != pkg else Path()
    return (root / rel).with_suffix(".py").is_file() or (root / rel / "__init__.py").is_file()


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


def _wing_part(module: str) -> str:
    """The torch-wing part of a name of ours: "runtime", "export", "cli", "top" or gaussianbev/'s entry."""
    rest = module.split(".")[1:]
    return rest[0] if rest else "top"


SOURCES = sorted(RUNTIME.rglob("*.py"))
WING_SOURCES = sorted(WING.rglob("*.py"))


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


def test_the_torch_wing_has_no_loose_parts():
    """Every module of gaussianbev/ belongs to a part whose arrows are listed (a new top-level module or
    folder is placed on purpose, and at most 8 modules sit at the top beside __init__)."""
    parts = {_wing_part(_module(p)) for p in WING_SOURCES}
    assert parts <= set(WING_MAY_IMPORT), parts - set(WING_MAY_IMPORT)
    top = [p.name for p in WING.glob("*.py") if p.name != "__init__.py"]
    assert len(top) <= 8, top


@pytest.mark.parametrize("part", sorted(WING_MAY_IMPORT))
def test_torch_wing_arrows_point_one_way(part):
    assert len(WING_SOURCES) > 40  # the walk sees the wing
    bad = []
    for p in WING_SOURCES:
        if _wing_part(_module(p)) != part:
            continue
        for m in _imports(p):
            if m.split(".")[0] == "gaussianbev" and _wing_part(m) not in WING_MAY_IMPORT[part] | {part}:
                bad.append((str(p.relative_to(WING)), m))
    assert not bad, bad


def test_the_torch_wing_imports_neither_export_nor_the_cli():
    bad = [(str(p.relative_to(WING)), m) for p in WING_SOURCES for m in _imports(p)
           if _wing_part(m) in ("export", "cli") and m.split(".")[0] == "gaussianbev"]
    assert not bad, bad


def test_every_torch_wing_folder_says_what_it_owns_and_may_import():
    for folder in FOLDERS:
        doc = ast.get_docstring(ast.parse((WING / folder / "__init__.py").read_text()))
        assert doc and "may import" in doc.lower(), folder


def test_the_synthetic_worlds_documented_path_still_imports():
    """`from gaussianbev.synth import generate_scene_dir` (docs/api.md before the wing had folders) is the
    world in gaussianbev.data.synth, not a copy."""
    import gaussianbev.data.synth as world
    import gaussianbev.synth as old

    assert set(old.__all__) == set(world.__all__)
    assert all(getattr(old, name) is getattr(world, name) for name in world.__all__)
