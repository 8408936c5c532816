"""Scene discovery under a root: a symlink loop or an unreadable entry skips that entry
alone, with one warning naming it; the other scene dirs of its folder are found."""

from __future__ import annotations

import os
import warnings

from gaussianbev.runtime.errors import GbevWarning
from gaussianbev.runtime.scene.frames import find_scene_dirs_recursive, open_source


def _root_with_loops(tmp_path, write_scene):
    root = tmp_path / "root"
    write_scene(root / "a", 1, n_cams=2)
    write_scene(root / "b" / "scene", 1, n_cams=2)
    os.symlink("l2", root / "b" / "l1")
    os.symlink("l1", root / "b" / "l2")
    os.symlink("top2", root / "top1")  # a loop at the top of the root
    os.symlink("top1", root / "top2")
    return root


def test_symlink_loops_skip_themselves_with_a_warning(tmp_path, write_scene):
    root = _root_with_loops(tmp_path, write_scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        found = find_scene_dirs_recursive(root)
    assert [p.relative_to(root).as_posix() for p in found] == ["a", "b/scene"]
    lines = sorted(str(w.message) for w in caught if issubclass(w.category, GbevWarning))
    assert len(lines) == 4 and all("skipped while looking for scene dirs" in ln for ln in lines)
    assert any(ln.startswith(f"{root / 'b' / 'l1'}:") for ln in lines)
    assert any(ln.startswith(f"{root / 'top1'}:") for ln in lines)


def test_stream_and_infer_find_the_scene_beside_a_loop(tmp_path, write_scene, run_cli, exported):
    root = _root_with_loops(tmp_path, write_scene)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert len(open_source(root)) == 2  # both scene dirs' frames
    code, _, err = run_cli(["infer", "--scene-dir", root, "--model", exported.model_dir, "--out", tmp_path / "o",
                            "--splat", "numpy", "--threads", "1"])
    assert code == 0, err
    assert (tmp_path / "o" / "a").is_dir() and (tmp_path / "o" / "b" / "scene").is_dir()
    assert "skipped while looking for scene dirs" in err
