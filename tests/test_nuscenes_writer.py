"""docs/nuscenes.md's synthetic-writer demo: one command, one line when it cannot run, and no
partial dataset left behind (it left 16 entries and a traceback without the nuscenes extra)."""

from __future__ import annotations

import sys

import pytest

from gaussianbev.data.nuscenes import map_writer, writer


def _left(folder):
    return sorted(p.name for p in folder.iterdir())


def test_without_shapely_one_line_and_nothing_written(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "shapely", None)  # `import shapely` raises ImportError, as without the extra
    rendered = []
    monkeypatch.setattr("gaussianbev.data.synth.make_frame", lambda *a: rendered.append(a))
    assert writer.main([str(tmp_path / "nusc")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("error: writing a nuScenes map expansion needs "
                                                                  "shapely; install the nuscenes extra: ")
    assert _left(tmp_path) == [] and rendered == []  # refused before a frame was rendered


def test_a_failure_while_writing_leaves_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(writer, "require_shapely", lambda: None)
    monkeypatch.setattr(map_writer, "require_shapely", lambda: None)

    def half(out, *a):
        (out / "v1.0-mini").mkdir()
        (out / "v1.0-mini" / "scene.json").write_text("[]")
        raise writer.UserError(f"{out}: something went wrong half way")

    monkeypatch.setattr(writer, "_write_dataset", half)
    assert writer.main([str(tmp_path / "nusc"), "--frames", "1"]) == 2
    assert "half way" in capsys.readouterr().err
    assert _left(tmp_path) == []  # neither the target nor a hidden staging dir
    (tmp_path / "nusc").mkdir()
    (tmp_path / "nusc" / "mine.txt").write_text("x")
    assert writer.main([str(tmp_path / "nusc")]) == 2
    assert capsys.readouterr().err == (f"error: {tmp_path / 'nusc'}: directory exists and is not empty (pass "
                                       "--overwrite to replace it)\n")
    with pytest.raises(writer.ParameterError, match="pass overwrite=True to replace it"):
        writer.write_synthetic_nuscenes(tmp_path / "nusc", frames=1)
