"""Results where robotics users look: `gbev infer ... --out results.mcap` (Foxglove Grid, picture,
TF) read back with the mcap reader, `--rerun out.rrd` read back with the Rerun SDK, and what a failed or
refused run leaves. The shipped default model on 96x54 images (no torch needed)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("mcap", reason="results bags need the ros extra (mcap)")
pytest.importorskip("mcap_ros2", reason="results bags need the ros extra (mcap-ros2-support)")

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from gaussianbev.runtime.geometry.bev_grid import CLASSES
from gaussianbev.runtime.geometry.transforms import quat_to_matrix
from gaussianbev.runtime.outputs.mcap_results import CELL_BYTES, GRID_FRAME, GRID_TOPIC, IMAGE_TOPIC
from gaussianbev.runtime.scene.bag_write import DEFAULT_PERIOD_NS, DEFAULT_START_NS

N_FRAMES = 3  # conftest's bag_scene
COMMON = ["--splat", "numpy", "--threads", "1"]


@pytest.fixture(scope="module")
def scene(bag_scene):
    return bag_scene.scene


@pytest.fixture(scope="module")
def bag(bag_scene):
    return bag_scene.bag


@pytest.fixture(scope="module")
def reference(bag, tmp_path_factory):
    """The npz outputs of the same run (probabilities per frame id)."""
    from gaussianbev.runtime import run_batch
    from gaussianbev.runtime.scene.bag import BagFrames

    out = tmp_path_factory.mktemp("out-ref")
    run_batch(BagFrames(bag), out, splat="numpy", threads=1, save_npz=True, mosaic=False)
    probs = {}
    for p in sorted(out.glob("*.npz")):
        with np.load(p) as z:
            probs[p.stem] = (z["probs"], z["grid"])
    return probs


def _messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        msgs = [(ch.topic, m.log_time, m.publish_time, d) for _, ch, m, d in reader.iter_decoded_messages()]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    return schemas, msgs, meta


def _grid_probs(msg) -> np.ndarray:
    """The (4, H, W) probabilities of a foxglove Grid on our grid layout (row 0 forward)."""
    h = len(msg.data) // msg.row_stride
    cells = np.frombuffer(bytes(msg.data), np.uint8).reshape(h, msg.column_count, msg.cell_stride)
    probs = cells[..., :16].copy().view("<f4").reshape(h, msg.column_count, 4).transpose(2, 0, 1)
    return probs[:, ::-1]


def test_results_mcap_has_the_expected_schemas_timestamps_and_probabilities(bag, reference, tmp_path, run_cli):
    """Done-when 2: `--out results.mcap` read back by the mcap reader with the expected schemas and timestamps."""
    out = tmp_path / "results.mcap"
    code, stdout, err = run_cli(["infer", "--bag", bag, "--out", out] + COMMON)
    assert code == 0, err
    assert stdout.startswith(f"{N_FRAMES} frames in ")
    schemas, msgs, meta = _messages(out)
    assert schemas == {"/tf_static": "tf2_msgs/msg/TFMessage", GRID_TOPIC: "foxglove_msgs/msg/Grid",
                       IMAGE_TOPIC: "sensor_msgs/msg/CompressedImage"}
    stamps = [DEFAULT_START_NS + k * DEFAULT_PERIOD_NS for k in range(N_FRAMES)]
    grids = [m for m in msgs if m[0] == GRID_TOPIC]
    images = [m for m in msgs if m[0] == IMAGE_TOPIC]
    assert [m[1] for m in grids] == stamps and [m[2] for m in grids] == stamps  # log and publish time = input's
    assert [m[1] for m in images] == stamps
    for (_, t, _, g), (_, _, _, img) in zip(grids, images):
        assert g.timestamp.sec * 10**9 + g.timestamp.nanosec == t
        assert img.header.stamp.sec * 10**9 + img.header.stamp.nanosec == t and img.format == "png"
        assert g.frame_id == GRID_FRAME and img.header.frame_id == GRID_FRAME
        assert [f.name for f in g.fields] == list(CLASSES) + ["red", "green", "blue", "alpha"]
        assert g.cell_stride == CELL_BYTES and g.row_stride == g.column_count * CELL_BYTES
        probs, grid = reference[f"{t // 10**9}.{t % 10**9:09d}"]
        np.testing.assert_array_equal(_grid_probs(g), probs)
        assert g.cell_size.x == g.cell_size.y == grid[4]
        picture = cv2.imdecode(np.frombuffer(bytes(img.data), np.uint8), cv2.IMREAD_COLOR)
        assert picture is not None and picture.shape[1] > picture.shape[0]  # the BeV with the camera mosaic
    tf = [m for m in msgs if m[0] == "/tf_static"]
    assert len(tf) == 1 and tf[0][1] == stamps[0]
    (t,) = tf[0][3].transforms
    assert (t.header.frame_id, t.child_frame_id) == ("base_link", GRID_FRAME)
    # the grid lands where the BeV says: the centre of grid cell (row j, column i) maps to the ego point of
    # our cell (row H-1-j, column i)
    q = np.array([t.transform.rotation.w, t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z])
    origin = np.array([t.transform.translation.x, t.transform.translation.y, t.transform.translation.z])
    x_min, x_max, y_min, y_max, res = grid
    h = round((x_max - x_min) / res)
    j, i = 3, 7
    ego = origin + quat_to_matrix(q) @ np.array([(i + 0.5) * res, (j + 0.5) * res, 0.0])
    row, col = h - 1 - j, i
    np.testing.assert_allclose(ego[:2], [x_max - (row + 0.5) * res, y_max - (col + 0.5) * res], atol=1e-9)
    assert json.loads(meta["gaussianbev-run"]["record"])["splat"] == "numpy"


def test_a_scene_dir_also_writes_a_results_bag_at_10_hz(scene, tmp_path, run_cli):
    out = tmp_path / "results.mcap"
    code, _, err = run_cli(["infer", "--scene-dir", scene, "--out", out, "--no-mosaic"] + COMMON)
    assert code == 0, err
    _, msgs, _ = _messages(out)
    assert [m[1] for m in msgs if m[0] == GRID_TOPIC] == [DEFAULT_START_NS + k * DEFAULT_PERIOD_NS
                                                          for k in range(N_FRAMES)]


def test_an_existing_results_bag_is_refused_and_a_failed_run_leaves_none(bag, tmp_path, run_cli):
    out = tmp_path / "results.mcap"
    out.write_bytes(b"old")
    code, _, err = run_cli(["infer", "--bag", bag, "--out", out] + COMMON)
    assert code == 2 and f"{out}: exists (a results bag is written whole by each run); pass --overwrite" in err
    assert out.read_bytes() == b"old"
    code, _, err = run_cli(["infer", "--bag", bag, "--out", out, "--save-npz"] + COMMON)
    assert code == 2 and "--save-npz writes .npz files beside PNGs" in err
    # a run stopped by an interrupt (here: the consumer stops early) leaves the old file and no temp file
    from gaussianbev.runtime import BatchRun
    from gaussianbev.runtime.scene.bag import BagFrames

    with BatchRun(BagFrames(bag), out, splat="numpy", threads=1, overwrite=True) as run:
        for _ in run:
            break
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.mcap"]




def _rerun_store(path):
    rr_chunk = pytest.importorskip("rerun.chunk", reason="reading recordings back needs rerun-sdk >= 0.47")
    return rr_chunk.RrdReader(path).store()


def test_rerun_recording_has_the_documented_entities(bag, tmp_path, run_cli):
    """Done-when 3: `--rerun` writes a recording that the Rerun SDK reads back, with the entity paths the docs list."""
    pytest.importorskip("rerun", reason="--rerun needs the rerun extra (rerun-sdk)")
    rec = tmp_path / "out.rrd"
    code, _, err = run_cli(["infer", "--bag", bag, "--out", tmp_path / "png", "--rerun", rec] + COMMON)
    assert code == 0, err
    schema = _rerun_store(rec).schema()
    entities = {c.entity_path for c in schema.component_columns()}
    cams = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"]
    expected = {"/ego", "/ego/gaussians", "/bev/map"} | {f"/ego/cameras/{c}" for c in cams} | \
               {f"/timings/{s}" for s in ("decode", "preprocess", "generator", "splat", "head", "postprocess")}
    assert expected <= entities, expected - entities
    assert not {e for e in entities if e.startswith("/timings/graph")}
    components = {(c.entity_path, c.archetype) for c in schema.component_columns()}
    for entity, archetype in [("/ego/gaussians", "rerun.archetypes.Points3D"), ("/bev/map", "rerun.archetypes.Image"),
                              ("/ego/cameras/CAM_FRONT", "rerun.archetypes.Pinhole"),
                              ("/ego/cameras/CAM_FRONT", "rerun.archetypes.Transform3D"),
                              ("/ego/cameras/CAM_FRONT", "rerun.archetypes.EncodedImage"),
                              ("/timings/generator", "rerun.archetypes.Scalars")]:
        assert (entity, archetype) in components
    assert {c.name for c in schema.index_columns()} >= {"frame", "stamp"}
    # the docs list the same paths
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "robotics.md").read_text()
    for path in ("ego/cameras/<CAM>", "ego/gaussians", "bev/map", "timings/<stage>"):
        assert f"`{path}`" in doc


def test_rerun_gaussians_are_coloured_by_the_class_of_their_cell():
    from gaussianbev.runtime.engine.visualize import CLASS_COLORS
    from gaussianbev.runtime.geometry.bev_grid import BevGrid
    from gaussianbev.runtime.outputs.rerun_out import NO_CLASS_RGB, gaussian_points

    grid = BevGrid(-10.0, 10.0, -10.0, 10.0, 1.0)
    probs = np.zeros((4,) + grid.shape, np.float32)
    probs[0, 5, 12] = 0.9  # vehicle at x = 10 - 5.5 = 4.5, y = 10 - 12.5 = -2.5
    g = {"positions": np.array([[4.5, -2.5, 0.7], [0.0, 0.0, 0.0], [50.0, 0.0, 0.0]], np.float32),
         "scales": np.full((3, 3), 0.2, np.float32), "opacities": np.array([[1.0], [0.5], [0.0]], np.float32)}
    pos, radii, colors = gaussian_points(g, probs, grid, 0.5)
    assert tuple(colors[0, :3]) == CLASS_COLORS["vehicle"][::-1] and colors[0, 3] == 255
    assert tuple(colors[1, :3]) == NO_CLASS_RGB and colors[1, 3] == 127
    assert tuple(colors[2, :3]) == NO_CLASS_RGB  # outside the grid
    np.testing.assert_allclose(radii, 0.2, rtol=1e-5)


def test_rerun_refusals_and_install_hint(bag, tmp_path, run_cli, monkeypatch):
    out = tmp_path / "o"
    code, _, err = run_cli(["infer", "--bag", bag, "--out", tmp_path / "x.rrd"] + COMMON)
    assert code == 2 and "is a Rerun recording's name: give it to --rerun" in err
    import builtins

    real_import = builtins.__import__

    def no_rerun(name, *args, **kwargs):
        if name.split(".")[0] == "rerun":
            raise ImportError("No module named 'rerun'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    from gaussianbev.runtime.errors import install_hint

    code, _, err = run_cli(["infer", "--bag", bag, "--out", out, "--rerun", tmp_path / "r.rrd"] + COMMON)
    assert code == 2 and err.strip() == "error: --rerun needs the rerun-sdk package: " + install_hint("rerun")
    assert not out.exists() and not (tmp_path / "r.rrd").exists()
