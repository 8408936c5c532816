"""Pipeline's API edges: each bad value is a ParameterError naming the parameter, never a
pybind TypeError, an AttributeError, a silently truncated index or an empty stream."""

from __future__ import annotations

import numpy as np
import pytest

from gaussianbev.runtime.engine.options import default_model_dir
from gaussianbev.runtime.errors import ParameterError
from gaussianbev.runtime.scene.frames import open_source, select_frames

pytestmark = pytest.mark.skipif(default_model_dir() is None, reason="the edges are met on the shipped default model")


@pytest.fixture(scope="module")
def pipe():
    from gaussianbev.runtime import Pipeline

    return Pipeline.open(splat="numpy", threads=1)


@pytest.fixture
def scene(tmp_path, write_scene):
    write_scene(tmp_path / "scene", 2, ext=".jpg")
    return tmp_path / "scene"


@pytest.mark.parametrize("threads", [1.5, "2", True])
def test_threads_that_is_no_whole_number(threads):
    from gaussianbev.runtime import Pipeline

    with pytest.raises(ParameterError, match=r"^threads must be a whole number >= 1, got ") as e:
        Pipeline.open(threads=threads)
    assert e.value.param == "threads"


@pytest.mark.parametrize("frames", [[0.7], [np.float32(1.0)], [0, "1"]])
def test_frames_that_are_no_indices(pipe, scene, frames):
    with pytest.raises(ParameterError, match=r"^frames: frame index .* is not a whole number$") as e:
        next(pipe.stream(scene, frames=frames))
    assert e.value.param == "frames"
    with pytest.raises(ParameterError, match=r"^frames: frame index 5 is out of range for 2 frames$"):
        select_frames([0, 5], 2)
    assert select_frames([np.int64(1), 0], 2) == [1, 0]


def test_with_gt_on_a_scene_without_ground_truth(pipe, scene, tmp_path, write_scene):
    with pytest.raises(ParameterError, match=rf"^with_gt=True: no frame of {scene} has ground truth") as e:
        next(pipe.stream(scene, with_gt=True))
    assert e.value.param == "with_gt"
    write_scene(tmp_path / "root" / "a", 1)
    write_scene(tmp_path / "root" / "b", 1)
    with pytest.raises(ParameterError, match=r"any of the 2 scene dirs of .*root"):
        open_source(tmp_path / "root", require_gt=True)
    assert len(open_source(scene)) == 2  # without with_gt: every frame


def test_run_without_a_calibration(pipe, scene):
    from gaussianbev.runtime import SceneDir

    s = SceneDir(scene)
    with pytest.raises(ParameterError, match="^calib"):
        pipe.run(s.load_images(s.frame_ids[0]), None)


def test_decode_workers_is_named_as_such(scene, tmp_path):
    from gaussianbev.runtime import BatchRun

    with pytest.raises(ParameterError, match="^decode_workers must be >= 0, got -1"):
        with BatchRun(scene, tmp_path / "out", splat="numpy", threads=1, decode_workers=-1) as run:
            list(run)
