"""Caches live in the user cache dir, never in the installed package or a model dir.

ONNX Runtime's optimized graphs (`*.ort-opt.onnx` / `.json`) once landed beside the ONNX files, i.e.
in `site-packages/gaussianbev/runtime/default_model*/`: a wheel built from a used checkout carried
them, `pip install -e` over a used install left the folder behind as a namespace package, and a
read-only install could not cache at all.
"""

from __future__ import annotations

import os
import shutil
import stat
from fnmatch import fnmatch
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _tree(d: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(d)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(d.rglob("*"))}


def _chmod_tree(d: Path, writable: bool) -> None:
    for p in [d, *d.rglob("*")]:
        mode = p.stat().st_mode
        mode = mode | stat.S_IWUSR if writable else mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
        os.chmod(p, mode)


def test_read_only_model_dir_runs_twice_reusing_the_user_cache(tmp_path, monkeypatch, exported, write_scene,
                                                                run_cli):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    pkg = tmp_path / "site-packages" / "gaussianbev" / "runtime" / "default_model"
    shutil.copytree(exported.model_dir, pkg, ignore=shutil.ignore_patterns("*.ort-opt.*"))
    scene = tmp_path / "scene"
    write_scene(scene, 2)
    _chmod_tree(pkg.parent.parent, writable=False)
    try:
        before = _tree(pkg.parent.parent)
        code, out, err = run_cli(["infer", "--scene-dir", scene, "--out", tmp_path / "o1", "--model", pkg,
                                  "--splat", "numpy"])
        assert code == 0, err
        cache = tmp_path / "cache" / "gaussianbev" / "ort-optimized"
        saved = {p: p.stat().st_mtime_ns for p in cache.rglob("*.ort-opt.*")}
        assert {p.name for p in saved} == {"generator.ort-opt.onnx", "generator.ort-opt.json",
                                          "head.ort-opt.onnx", "head.ort-opt.json"}
        code, out, err = run_cli(["infer", "--scene-dir", scene, "--out", tmp_path / "o2", "--model", pkg,
                                  "--splat", "numpy"])
        assert code == 0, err
        assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.ort-opt.*")} == saved  # reused, not rewritten
        assert _tree(pkg.parent.parent) == before  # nothing new under the "package"
    finally:
        _chmod_tree(pkg.parent.parent, writable=True)


def test_package_data_names_the_model_files_and_no_cache():
    """The wheel's package data lists the shipped model files by name: no glob picks up a stray cache."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    conf = tomllib.loads((REPO / "pyproject.toml").read_text())
    patterns = conf["tool"]["setuptools"]["package-data"]["gaussianbev.runtime"]
    for d in ("default_model", "default_model_int8"):
        shipped = sorted(p.name for p in (REPO / "runtime" / d).iterdir()
                         if p.is_file() and "ort-opt" not in p.name and not p.name.startswith("."))
        if not shipped:
            pytest.skip(f"runtime/{d} is not in this checkout")
        for name in shipped:
            assert any(fnmatch(f"{d}/{name}", pat) for pat in patterns), f"{d}/{name} would not be packaged"
        for stray in ("generator.ort-opt.onnx", "head.ort-opt.json", "notes.txt"):
            assert not any(fnmatch(f"{d}/{stray}", pat) for pat in patterns), f"{d}/{stray} would be packaged"


@pytest.mark.parametrize("where", ["graph", "temp_file", "key_file"])
def test_a_cache_write_without_room_warns_once_and_runs_without_the_cache(where, tmp_path, monkeypatch, write_scene,
                                                                          run_cli):
    """On a full cache disk ORT's failed write of the optimized graph came back as
    `generator.onnx: ONNX Runtime cannot load this model (... INVALID_PROTOBUF ...)`, exit 2. The disk is full
    here through /dev/full (ORT's own write fails as on a full disk) or an ENOSPC from the temp file calls."""
    import errno
    import tempfile

    from gaussianbev.runtime.engine import ort_session
    from gaussianbev.runtime.engine.options import default_model_dir

    if default_model_dir() is None:
        pytest.skip("runs the shipped default model")
    if where == "graph" and not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(ort_session, "_cache_unwritable", False)
    monkeypatch.setattr(ort_session, "_warned", set())
    real = tempfile.mkstemp

    def full_disk(*args, prefix="", **kwargs):
        if not str(kwargs.get("dir", "")).startswith(str(tmp_path / "cache")):
            return real(*args, prefix=prefix, **kwargs)  # only the cache disk is full
        graph = prefix.endswith(".ort-opt.onnx.")
        if (where == "temp_file" and graph) or (where == "key_file" and not graph):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        fd, path = real(*args, prefix=prefix, **kwargs)
        if where == "graph" and graph:  # what ORT writes goes to a device that is always full
            os.close(fd)
            os.unlink(path)
            os.symlink("/dev/full", path)
            fd = os.open(path, os.O_WRONLY)
        return fd, path

    monkeypatch.setattr(ort_session.tempfile, "mkstemp", full_disk)
    write_scene(tmp_path / "scene", 1)
    code, out, err = run_cli(["infer", "--scene-dir", tmp_path / "scene", "--out", tmp_path / "bev", "--splat",
                              "numpy", "--threads", "1"])
    assert code == 0, err
    assert (tmp_path / "bev" / "000000.png").is_file()
    # the fixture's 96x54 images also get the rig warning (enlarged 2.50x, docs/rigs.md): not this test's line
    lines = [ln for ln in err.strip().splitlines() if "was not trained for this rig" not in ln]
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "cannot load" not in err, err
    assert lines[0].endswith("cannot save optimized graphs in the user cache (No space left on device); running "
                             "without the cache (set XDG_CACHE_HOME to a writable place with room to use one)"), err
    left = [p.name for p in (tmp_path / "cache").rglob("*") if p.is_file() or p.is_symlink()]
    assert left == [], left  # no temp file, no graph without its key file
    assert ort_session._cache_unwritable
