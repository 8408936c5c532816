"""A scene dir inside another scene dir is not run with it (a scene dir's folders are its cameras): one
warning line names it and says how to run it, from the CLI and the API alike, for one scene dir and under
a root; the outer scene dir's frames run as before."""

from __future__ import annotations

import os
import warnings

from gaussianbev.runtime.errors import GbevWarning
from gaussianbev.runtime.scene.frames import find_scene_dirs_recursive, inner_scene_dirs, open_source


def _nested(tmp_path, write_scene):
    outer = tmp_path / "drive"
    write_scene(outer, 2, n_cams=2)
    write_scene(outer / "rerun", 1, n_cams=2)
    return outer


def _warning(inner, outer):
    return (f"{inner}: a scene dir inside scene dir {outer} is not run with it (a scene dir's folders are its "
            f"cameras and gt/); give it as a scene dir of its own, or move it out of {outer.name}/")


def _gbev_warnings(fn):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = fn()
    return value, [str(w.message) for w in caught if issubclass(w.category, GbevWarning)]


def test_the_api_names_the_inner_scene_dir(tmp_path, write_scene):
    outer = _nested(tmp_path, write_scene)
    src, lines = _gbev_warnings(lambda: open_source(outer))  # what Pipeline.stream(path) opens
    assert src.frame_ids == ["000000", "000001"] and lines == [_warning(outer / "rerun", outer)]
    found, lines = _gbev_warnings(lambda: find_scene_dirs_recursive(tmp_path))  # under a root
    assert found == [outer] and lines == [_warning(outer / "rerun", outer)]
    inner, lines = _gbev_warnings(lambda: open_source(outer / "rerun"))  # run on its own, as the line says
    assert inner.frame_ids == ["000000"] and lines == []


def test_hidden_folders_gt_and_links_to_itself_are_no_inner_scene_dirs(tmp_path, write_scene):
    outer = tmp_path / "drive"
    write_scene(outer, 1, n_cams=2)
    for name in (".old", "gt"):
        write_scene(outer / name, 1, n_cams=2)
    os.symlink(".", outer / "self")
    os.symlink("loop", outer / "loop")
    assert inner_scene_dirs(outer) == []
    _, lines = _gbev_warnings(lambda: open_source(outer))
    assert not any("scene dir inside" in ln for ln in lines)


def test_infer_warns_once_and_runs_the_outer_scene(tmp_path, write_scene, exported, run_cli):
    outer = _nested(tmp_path, write_scene)
    args = ["--model", exported.model_dir, "--splat", "numpy", "--threads", "1"]
    code, stdout, err = run_cli(["infer", "--scene-dir", outer, "--out", tmp_path / "o", *args])
    assert code == 0 and stdout.startswith("2 frames in "), err
    assert ([ln for ln in err.splitlines() if "inside scene dir" in ln]
            == [f"warning: {_warning(outer / 'rerun', outer)}"])
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["000000.png", "000001.png"]
    code, _, err = run_cli(["infer", "--scene-dir", tmp_path, "--out", tmp_path / "r", *args])  # a root holding it
    assert code == 0 and f"warning: {_warning(outer / 'rerun', outer)}" in err.splitlines(), err
