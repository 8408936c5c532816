"""ROS 2 bags (MCAP) in: `gbev scene-to-bag`, `gbev infer --bag`, the round trip scene dir -> bag ->
infer, camera sets and their sync, and each bad bag's one-line error. The shipped default model on 96x54
images (no torch needed)."""

from __future__ import annotations

import os
import random
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap", reason="ROS 2 bags need the ros extra (mcap)")
pytest.importorskip("mcap_ros2", reason="ROS 2 bags need the ros extra (mcap-ros2-support)")

from mcap_ros2.writer import Writer

from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.scene import ros2
from gaussianbev.runtime.scene.bag import BagError, BagFrames
from gaussianbev.runtime.scene.bag_write import (
    DEFAULT_PERIOD_NS,
    DEFAULT_START_NS,
    _header,
    image_topic,
    info_topic,
    optical_frame,
    rig_messages,
    write_messages,
)
from gaussianbev.runtime.scene.scene_format import SceneDir

N_FRAMES = 3  # conftest's bag_scene


@pytest.fixture(scope="module")
def scene(bag_scene):
    return bag_scene.scene


@pytest.fixture(scope="module")
def bag(bag_scene):
    return bag_scene.bag


def write_bag(path: Path, scene: Path, *, drop_topics=(), drop_tf=(), shuffle=False, corrupt=None, missing=None,
              distortion=False, jitter_ns=None, compression="zstd", **mcap_options) -> Path:
    """A bag of `scene` as scene_to_bag writes it (its `rig_messages`), with one thing wrong: topics left out,
    cameras without TF, messages in random order, a corrupt image (frame, camera), a camera image left out
    (frame, camera), distortion in every CameraInfo, per-camera stamp offsets; `mcap_options` go to the MCAP
    writer."""
    from mcap.writer import CompressionType

    sd = SceneDir(scene)
    names = [c.name for c in sd.calib.cameras]
    no_tf = {optical_frame(c) for c in drop_tf}
    msgs = []
    for m in rig_messages(sd, sd.frame_ids):
        if m.topic == "/tf_static":
            kept = [t for t in m.msg["transforms"] if t["child_frame_id"] not in no_tf]
            m = replace(m, msg={"transforms": kept})
        elif jitter_ns:
            t = m.log_time + jitter_ns[names.index(m.camera)]
            m = replace(m, log_time=t, msg={**m.msg, "header": _header(t, m.msg["header"]["frame_id"])})
        image = m.topic == image_topic(str(m.camera))
        if image and missing == (m.frame, m.camera):
            continue
        if image and corrupt == (m.frame, m.camera):
            m = replace(m, msg={**m.msg, "data": b"\xff\xd8 not a jpeg"})
        if distortion and m.topic == info_topic(str(m.camera)):
            m = replace(m, msg={**m.msg, "d": [0.1, -0.05, 0.0, 0.0, 0.0]})
        if m.topic not in drop_topics:
            msgs.append(m)
    if shuffle:
        random.Random(0).shuffle(msgs)
    kinds = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
    with open(path, "wb") as f:
        w = Writer(f, compression=kinds[compression], chunk_size=4096)
        if mcap_options:  # the mcap_ros2 writer's own MCAP writer, restarted with these options
            from mcap.writer import Writer as McapWriter

            w._writer = McapWriter(f, compression=kinds[compression], **mcap_options)
            f.seek(0)
            f.truncate()
            w._writer.start(profile="ros2", library="test")
        write_messages(w, msgs)
        w.finish()
    return path


def _probs(folder: Path) -> list[np.ndarray]:
    out = []
    for p in sorted(folder.glob("*.npz")):
        with np.load(p) as z:
            out.append(z["probs"])
    return out


@pytest.mark.parametrize("raw", [False, True], ids=["compressed", "raw"])
def test_scene_to_bag_then_infer_gives_the_scene_dirs_probabilities_byte_for_byte(scene, tmp_path, run_cli, raw):
    """Done-when 1: a 6-camera bag from `gbev scene-to-bag`, `gbev infer --bag`, the same outputs as the
    scene dir. Byte for byte: the bag carries the scene dir's JPEG bytes (or their decoded pixels), K and
    poses as float64, and the +-0.5 px shift between ROS's and our pixel convention is exact in binary."""
    bag = tmp_path / "drive.mcap"
    code, out, err = run_cli(["scene-to-bag", scene, bag] + (["--raw"] if raw else []))
    assert code == 0, err
    assert out.strip().startswith(f"{bag}: {N_FRAMES} frames x 6 cameras")
    common = ["--save-npz", "--splat", "numpy", "--threads", "1", "--no-mosaic"]
    code, out, err = run_cli(["infer", "--bag", bag, "--out", tmp_path / "from_bag"] + common)
    assert code == 0, err
    code, _, err = run_cli(["infer", "--scene-dir", scene, "--out", tmp_path / "from_scene"] + common)
    assert code == 0, err
    from_bag, from_scene = _probs(tmp_path / "from_bag"), _probs(tmp_path / "from_scene")
    assert len(from_bag) == len(from_scene) == N_FRAMES
    for a, b in zip(from_bag, from_scene):
        assert a.tobytes() == b.tobytes()
    names = sorted(p.name for p in (tmp_path / "from_bag").iterdir())
    assert names[0] == "1700000000.000000000.npz" and len(names) == 2 * N_FRAMES
    # the record names the bag, each camera's topic and stamp
    with np.load(tmp_path / "from_bag" / "1700000000.100000000.npz") as z:
        import json

        rec = json.loads(str(z["run"]))["input"]
    assert rec["scene"] == str(bag.resolve()) and rec["frame"] == "1700000000.100000000"
    assert rec["topics"][0] == ("/CAM_FRONT/image_raw" if raw else "/CAM_FRONT/image_raw/compressed")
    assert rec["stamps"] == [DEFAULT_START_NS + DEFAULT_PERIOD_NS] * 6
    # skip-done works unchanged: a rerun skips every frame
    code, out, err = run_cli(["infer", "--bag", bag, "--out", tmp_path / "from_bag"] + common)
    assert code == 0 and out.startswith("0 frames in ") and f"{N_FRAMES} skipped" in out, out + err


def test_bag_cameras_k_and_poses_come_back_exactly(scene, bag):
    src, sd = BagFrames(bag), SceneDir(scene)
    assert [c.name for c in src.calib(0).cameras] == sd.calib.names
    for a, b in zip(src.calib(0).cameras, sd.calib.cameras):
        assert np.array_equal(a.K, b.K) and np.array_equal(a.translation, b.translation)
        assert np.array_equal(a.rotation, b.rotation) and (a.width, a.height) == (b.width, b.height)
    for i, fid in enumerate(sd.frame_ids):
        assert all(np.array_equal(x, y) for x, y in zip(src.load_images(i), sd.load_images(fid)))
    assert src.stamp_ns(2) == DEFAULT_START_NS + 2 * DEFAULT_PERIOD_NS and src.notes == []


def test_messages_out_of_order_give_the_same_frames(scene, bag, tmp_path):
    shuffled = BagFrames(write_bag(tmp_path / "shuffled.mcap", scene, shuffle=True))
    ordered = BagFrames(bag)
    assert shuffled.frame_ids == ordered.frame_ids
    names = [c.name for c in ordered.calib(0).cameras]  # cameras come in the order their topics first appear
    order = [names.index(c.name) for c in shuffled.calib(0).cameras]
    assert sorted(order) == list(range(6))
    for i in range(len(ordered)):
        ref = ordered.load_images(i)
        assert all(np.array_equal(x, ref[j]) for x, j in zip(shuffled.load_images(i), order))


def test_uncompressed_indexed_chunks_are_read_in_place(scene, bag, tmp_path):
    """An uncompressed bag is indexed from its message indexes (12 bytes read per image) and gives the same frames."""
    plain = BagFrames(write_bag(tmp_path / "plain.mcap", scene, compression="none"))
    ref = BagFrames(bag)
    assert plain._chunks[0].compression == "" and plain._chunks[0].message_index_offsets
    assert plain.frame_ids == ref.frame_ids
    assert all(np.array_equal(x, y) for x, y in zip(plain.load_images(1), ref.load_images(1)))


def test_sets_missing_a_camera_are_skipped_and_counted(scene, tmp_path, run_cli):
    path = write_bag(tmp_path / "gap.mcap", scene, missing=(1, "CAM_BACK"))
    src = BagFrames(path)
    assert len(src) == N_FRAMES - 1 and "1700000000.100000000" not in src.frame_ids
    assert src.notes == ["1 camera set skipped (missing a camera within 50 ms: 1 without CAM_BACK)"]
    code, out, err = run_cli(["infer", "--bag", path, "--out", tmp_path / "o", "--splat", "numpy", "--no-mosaic"])
    assert code == 0, err
    assert f"{N_FRAMES - 1} frames in " in out and "1 camera set skipped (missing a camera within 50 ms" in out


def test_sync_tolerance_groups_cameras_that_fire_apart(scene, tmp_path):
    jitter = [0, 5, 10, 15, 20, 30]  # ms after the front camera, as a rolling trigger would
    path = write_bag(tmp_path / "jitter.mcap", scene, jitter_ns=[j * 1_000_000 for j in jitter])
    src = BagFrames(path)
    assert len(src) == N_FRAMES and src.notes == []
    assert src.input_of(0)["stamps"] == [DEFAULT_START_NS + j * 1_000_000 for j in jitter]
    assert src.frame_ids[0] == "1700000000.000000000"  # a frame's time is its first camera's stamp


def test_a_tolerance_tighter_than_the_rigs_spread_is_one_error(scene, tmp_path):
    path = write_bag(tmp_path / "jitter.mcap", scene, jitter_ns=[j * 1_000_000 for j in (0, 5, 10, 15, 20, 30)])
    with pytest.raises(BagError, match=r"no complete camera set of .* within 12 ms \(.* camera sets skipped"):
        BagFrames(path, sync_tolerance=12)


def test_cameras_by_topic_list_and_glob(bag):
    two = BagFrames(bag, cameras="/CAM_FRONT/image_raw/compressed,/CAM_BACK/image_raw/compressed")
    assert [c.name for c in two.calib(0).cameras] == ["CAM_FRONT", "CAM_BACK"]
    backs = BagFrames(bag, cameras="/CAM_BACK*/image_raw/compressed")
    assert [c.name for c in backs.calib(0).cameras] == ["CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def _one_line_error(run_cli, args) -> str:
    code, _, err = run_cli(args)
    assert code == 2, err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    return err.strip()


def test_bad_bags_give_one_line_errors_naming_the_file_and_topic(scene, bag, tmp_path, run_cli):
    def infer(path, *more):
        return _one_line_error(run_cli, ["infer", "--bag", path, "--out", tmp_path / "o", *more])

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    assert f"{cut}: truncated (no MCAP footer at its end: a recording that was cut off)" in infer(cut)

    unindexed = write_bag(tmp_path / "unindexed.mcap", scene, use_chunking=False)
    assert f"{unindexed}: unindexed (no summary with chunk indexes" in infer(unindexed)

    no_info = write_bag(tmp_path / "noinfo.mcap", scene, drop_topics=[info_topic(c) for c in
                                                                      SceneDir(scene).calib.names])
    err = infer(no_info)
    assert f"{no_info}: no sensor_msgs/msg/CameraInfo topic" in err and "/CAM_FRONT/image_raw/compressed" in err

    no_tf = write_bag(tmp_path / "notf.mcap", scene, drop_topics=["/tf_static"])
    assert f"{no_tf}: no /tf_static or /tf topic: the camera poses come from TF" in infer(no_tf)

    one_without_tf = write_bag(tmp_path / "onetf.mcap", scene, drop_tf=["CAM_BACK"])
    err = infer(one_without_tf)
    assert f"{one_without_tf}: /CAM_BACK/image_raw/compressed: no TF from base_link to its frame " \
           "'cam_back_optical_frame'" in err
    err = infer(bag, "--ego-frame", "chassis")
    assert "no TF from chassis to its frame 'cam_front_optical_frame'" in err and "--ego-frame" in err

    distorted = write_bag(tmp_path / "distorted.mcap", scene, distortion=True)
    assert f"{distorted}: /CAM_FRONT/camera_info: distortion_model plumb_bob with non-zero coefficients" in \
           infer(distorted)

    err = infer(bag, "--cameras", "/nope/image")
    assert f"--cameras '/nope/image': {bag} has no such image topic" in err

    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    assert f"{text}: not an MCAP file" in infer(text)
    db3 = tmp_path / "old.db3"
    db3.write_bytes(ros2.SQLITE_MAGIC + b"\0" * 100)
    assert "a rosbag2 SQLite bag; convert it to MCAP first" in infer(db3)
    assert f"{tmp_path / 'missing.mcap'}: bag not found" in infer(tmp_path / "missing.mcap")
    assert "give --scene-dir (a scene dir or a root of them) or --bag" in _one_line_error(
        run_cli, ["infer", "--bag", bag, "--scene-dir", scene, "--out", tmp_path / "o"])
    assert "--cameras needs --bag" in _one_line_error(
        run_cli, ["infer", "--scene-dir", scene, "--cameras", "/a", "--out", tmp_path / "o"])
    assert not (tmp_path / "o").exists()


def test_distortion_can_be_ignored(scene, tmp_path):
    src = BagFrames(write_bag(tmp_path / "distorted.mcap", scene, distortion=True), ignore_distortion=True)
    assert len(src) == N_FRAMES


def test_a_corrupt_compressed_image_fails_its_frame_and_the_run_goes_on(scene, tmp_path, run_cli):
    path = write_bag(tmp_path / "corrupt.mcap", scene, corrupt=(1, "CAM_BACK_LEFT"))
    out = tmp_path / "o"
    code, stdout, err = run_cli(["infer", "--bag", path, "--out", out, "--splat", "numpy", "--no-mosaic"])
    assert code == 1
    assert (f"frame 1700000000.100000000: {path}: /CAM_BACK_LEFT/image_raw/compressed at 1700000000.100000000: "
            "compressed image (jpeg) does not decode") in err.replace("\n", "")
    assert sorted(p.name for p in out.glob("*.png")) == ["1700000000.000000000.png", "1700000000.200000000.png"]
    assert "1 failed: 1700000000.100000000" in stdout


def test_scene_to_bag_refuses_to_replace_and_leaves_no_temp_file(scene, bag, tmp_path, run_cli):
    target = tmp_path / "b.mcap"
    target.write_bytes(b"old")
    assert f"{target}: exists; --overwrite replaces it" in _one_line_error(run_cli, ["scene-to-bag", scene, target])
    assert f"{tmp_path / 'b.bag'}: give a .mcap path" in _one_line_error(run_cli, ["scene-to-bag", scene,
                                                                                  tmp_path / "b.bag"])
    code, _, err = run_cli(["scene-to-bag", scene, target, "--overwrite"])
    assert code == 0, err
    assert target.read_bytes() == bag.read_bytes()  # deterministic: the same bytes as the fixture's bag
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.mcap"]


def test_the_bag_api_feeds_batch_run(bag, tmp_path):
    from gaussianbev.runtime import BatchRun

    with BatchRun(BagFrames(bag), tmp_path / "o", splat="numpy", threads=1, mosaic=False, frame_range="1:") as run:
        assert len(run.todo) == N_FRAMES - 1
        done = [fr.frame_id for fr in run if fr.ok]
    assert done == ["1700000000.100000000", "1700000000.200000000"]


def test_reading_a_bag_keeps_memory_flat(tmp_path, write_scene):
    """200 tiny frames read one by one: resident memory does not grow with the frame count (the figure for a
    2,000-frame bag through the whole pipeline is scripts/bag_rss.py's, in docs/robotics.md)."""
    scene = tmp_path / "s"
    write_scene(scene, 4, ext=".jpg")
    path = tmp_path / "long.mcap"
    sd = SceneDir(scene)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 << 10)
        write_messages(w, rig_messages(sd, [sd.frame_ids[k % 4] for k in range(200)]))  # 4 frames cycled
        w.finish()

    def rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    src = BagFrames(path)
    assert len(src) == 200
    marks = []
    for i in range(len(src)):
        src.load_images(i)
        if i in (49, 199):
            marks.append(rss())
    assert marks[1] - marks[0] < 8 << 20, marks  # < 8 MiB over 150 frames (the chunk cache is bounded)


def test_without_the_ros_extra_the_bag_verbs_say_what_to_install(tmp_path, bag):
    code = textwrap.dedent(
        """
        import sys, importlib.abc

        class _Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("mcap", "mcap_ros2"):
                    raise ImportError(f"No module named {name!r}", name=name)

        sys.meta_path.insert(0, _Block())
        from gaussianbev.cli.main import main
        sys.argv = ["gbev", *sys.argv[1:]]
        main()
        """
    )
    import subprocess

    from gaussianbev.runtime.errors import install_hint

    for args in (["infer", "--bag", str(bag), "--out", str(tmp_path / "o")],
                 ["scene-to-bag", str(tmp_path), str(tmp_path / "x.mcap")]):
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.strip() == "error: ROS 2 bags (MCAP) need the mcap and mcap-ros2-support packages: " \
                                      + install_hint("ros")


def test_help_of_the_bag_verb_and_flags(run_cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    code, out, _ = run_cli(["scene-to-bag", "--help"])
    assert code == 0 and "--raw" in out and "<bool>" not in out and "BOOLEAN" not in out
    code, out, _ = run_cli(["infer", "--help"])
    for flag in ("--bag", "--cameras", "--sync-tolerance", "--ego-frame", "--ignore-distortion", "--rerun"):
        assert flag in out
    assert issubclass(BagError, UserError)


def test_raw_image_encodings_and_row_padding():
    from types import SimpleNamespace

    from gaussianbev.runtime.scene.bag import _raw_image

    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)

    def msg(enc, pixels, pad=0):
        h, w = pixels.shape[:2]
        rows = pixels.reshape(h, -1)
        step = rows.shape[1] + pad
        data = np.zeros((h, step), np.uint8)
        data[:, :rows.shape[1]] = rows
        return SimpleNamespace(encoding=enc, height=h, width=w, step=step, data=data.tobytes())

    assert np.array_equal(_raw_image(msg("bgr8", bgr, pad=3), "w"), bgr)
    assert np.array_equal(_raw_image(msg("rgb8", bgr[..., ::-1].copy()), "w"), bgr)
    bgra = np.concatenate([bgr, np.full((5, 7, 1), 255, np.uint8)], axis=2)
    assert np.array_equal(_raw_image(msg("bgra8", bgra), "w"), bgr)
    assert np.array_equal(_raw_image(msg("rgba8", bgra[..., [2, 1, 0, 3]].copy(), pad=4), "w"), bgr)
    gray = bgr[..., 0].copy()
    assert np.array_equal(_raw_image(msg("mono8", gray, pad=1), "w"), np.repeat(gray[..., None], 3, axis=2))
    with pytest.raises(BagError, match=r"w: encoding 'mono16' is not supported"):
        _raw_image(msg("mono16", gray), "w")
    short = msg("bgr8", bgr)
    short.data = short.data[:-1]
    with pytest.raises(BagError, match=r"w: 104 bytes of data for a 7x5 bgr8 image \(step 21\)"):
        _raw_image(short, "w")


def test_rig_messages_cycle_a_short_scene_checking_each_image_once(scene, monkeypatch):
    sd = SceneDir(scene)
    checks = []
    real = sd.load_image
    monkeypatch.setattr(sd, "load_image", lambda fid, cam: checks.append((fid, cam.name)) or real(fid, cam))
    ids = [sd.frame_ids[k % N_FRAMES] for k in range(7)]
    msgs = list(rig_messages(sd, ids))
    assert [m.topic for m in msgs[:3]] == ["/tf_static", info_topic("CAM_FRONT"), image_topic("CAM_FRONT")]
    assert len(msgs) == 1 + 7 * 6 * 2
    assert len(checks) == len(set(checks)) == N_FRAMES * 6  # each (frame id, camera) decoded once
    last = msgs[-1]
    stamp = DEFAULT_START_NS + 6 * DEFAULT_PERIOD_NS
    assert (last.frame, last.camera, last.log_time) == (6, sd.calib.cameras[-1].name, stamp)
    assert last.msg["header"]["stamp"] == {"sec": 1_700_000_000, "nanosec": 600_000_000}
    assert last.msg["data"] == sd.image_path(ids[6], last.camera).read_bytes()
