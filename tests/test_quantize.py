"""`gbev quantize`: INT8 QDQ model dirs calibrated on real frames, torch-free, recorded in the manifest.

The small random-weight test model (`exported`) is quantized on a few synthetic frames (96x54
cameras, the model's 20x20 BeV grid). Tolerances, against the float model on the same frames: class
probabilities within 0.05 (max) and 0.01 (mean) of the float model's (measured: 0.012 / 0.0023), and
validation IoU within 2 points per class (3 frames of a random model: measured 0.1-0.7).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("onnx", reason="gbev quantize needs the quantize extra (onnx)")

from gaussianbev.export import quantize as qz
from gaussianbev.runtime.engine.manifest import PRECISION_FLOAT, PRECISION_INT8, ModelDirError, read_manifest
from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.scene.scene_format import SceneDir

GRID = BevGrid(-10.0, 10.0, -10.0, 10.0, 1.0)  # the test model's grid (conftest._tiny_config)
MAX_PROB_DIFF, MEAN_PROB_DIFF, MAX_IOU_DROP = 0.05, 0.01, 2.0

# torch (and the exporter's onnxscript) cannot be imported; onnx can: ONNX Runtime's quantizer needs it.
BLOCK_TORCH = textwrap.dedent(
    """
    import sys, importlib.abc

    class _Block(importlib.abc.MetaPathFinder):
        BLOCKED = ("torch", "torchvision", "onnxscript")

        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in self.BLOCKED:
                raise ImportError(f"No module named {name!r} (blocked by test_quantize)", name=name)
            return None

    sys.meta_path.insert(0, _Block())
    """
)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Calibration frames (seed 5000) and validation frames with ground truth (seed 6000, never calibrated on)."""
    from gaussianbev.data.synth import SynthParams, generate_scene_dir

    root = tmp_path_factory.mktemp("qframes")
    params = SynthParams(width=96, height=54, grid=GRID)
    generate_scene_dir(root / "calib", frames=4, seed=5000, params=params)
    generate_scene_dir(root / "val", frames=3, seed=6000, params=params)
    return root


@pytest.fixture(scope="module")
def quantized(tmp_path_factory, exported, frames):
    out = tmp_path_factory.mktemp("q") / "tiny_int8"
    rep = qz.quantize_model(exported.model_dir, frames / "calib", out, frames=3, val_data=frames / "val",
                            threads=2, splat="numpy")
    # the dir as written holds the model only: no optimized-graph caches of this machine; the
    # source dir lists a model.onnx, so the quantized one gets its own, composed from the INT8 graphs
    assert sorted(p.name for p in out.iterdir()) == ["generator.onnx", "head.onnx", "manifest.json", "model.onnx"]
    return rep


def test_quantized_dir_verifies_records_and_runs(quantized, exported, frames):
    m = read_manifest(quantized.out_dir)  # every sha256 checked
    assert m.precisions == {"generator": PRECISION_INT8, "head": PRECISION_INT8} == quantized.precision
    q = m.quantization
    assert q["method"] == qz.DEFAULT_METHOD and q["quant_format"] == "QDQ" and q["per_channel"] is True
    assert q["weight_type"] == "QInt8" and q["activation_type"] == "QUInt8"
    assert q["reduce_range"] is True and 60 <= int8_weight_peak(quantized.out_dir / "head.onnx") <= 64  # 7 bits
    cal = q["calibration"]
    # 3 frames spread over the 4: indices 0, 2 (rounded 1.5), 3 of the sorted frame ids
    names = [f"{(frames / 'calib').name}/{i:06d}" for i in (0, 2, 3)]
    assert cal["frames"] == 3 and cal["first_frames"] == names
    assert cal["frame_list_sha256"] == hashlib.sha256(("\n".join(names) + "\n").encode()).hexdigest()
    assert q["graphs"]["generator"]["keep_float"] == ["generator.out", "generator.decode"]
    assert q["graphs"]["head"]["keep_float"] == ["head.out"]
    assert q["graphs"]["generator"]["quantized_ops"]["Conv"] > 0 and q["graphs"]["head"]["quantized_ops"]["Conv"] > 0
    assert q["source_model"]["files"] == read_manifest(exported.model_dir).files
    v = q["validation"]
    assert v["frames"] == 3 and set(v["iou_float"]) == set(v["iou_quantized"]) == set(v["iou_drop"])
    for cls, drop in v["iou_drop"].items():
        assert drop is None or abs(drop) <= MAX_IOU_DROP, (cls, v)
    # the graphs really are QDQ
    import onnx

    ops = {n.op_type for n in onnx.load(str(quantized.out_dir / "head.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    # probabilities through Pipeline against the float model's on frames calibration never saw
    f = Pipeline.open(exported.model_dir, threads=2, splat="numpy")
    qp = Pipeline.open(quantized.out_dir, threads=2, splat="numpy")
    scene = SceneDir(frames / "val")
    for fid in scene.frame_ids:
        images = scene.load_images(fid)
        a, b = f.run(images, scene.calib).probs, qp.run(images, scene.calib).probs
        d = np.abs(a - b)
        assert d.max() <= MAX_PROB_DIFF and d.mean() <= MEAN_PROB_DIFF, (fid, d.max(), d.mean())
    # the float model's manifest (no precision recorded) still reads as float32
    assert read_manifest(exported.model_dir).precisions == {"generator": PRECISION_FLOAT, "head": PRECISION_FLOAT}


def int8_weight_peak(path) -> int:
    """The largest |value| among a graph's INT8 initializers (the quantized weights and their zero points)."""
    import onnx
    from onnx import numpy_helper

    vals = [numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer
            if t.data_type == onnx.TensorProto.INT8]
    return max(int(np.abs(v.astype(np.int32)).max()) for v in vals)


def test_full_range_weights_warn_on_a_cpu_without_vnni(exported, frames, tmp_path, caplog, monkeypatch):
    import logging

    from gaussianbev.runtime import cpu_features
    from gaussianbev.runtime.engine import pipeline

    full = qz.quantize_model(exported.model_dir, frames / "calib", tmp_path / "full", frames=2, graphs=["head"],
                             reduce_range=False, threads=1, splat="numpy")
    assert full.quantization["reduce_range"] is False and int8_weight_peak(full.out_dir / "head.onnx") == 127
    assert "7-bit" not in " ".join(qz.describe(full))
    assert ("note: 8-bit weights on a CPU without VNNI" in " ".join(qz.describe(full))) == (
        not cpu_features.exact_int8_dot())
    seven = qz.quantize_model(exported.model_dir, frames / "calib", tmp_path / "seven", frames=2, graphs=["head"],
                              threads=1, splat="numpy")
    assert "(7-bit range)" in qz.describe(seven)[1]
    pipeline._warned.clear()
    monkeypatch.setattr(cpu_features, "exact_int8_dot", lambda: False)  # an AVX2-only CPU
    with caplog.at_level(logging.WARNING, logger="gaussianbev"):
        for d in (full.out_dir, full.out_dir, seven.out_dir, exported.model_dir):
            Pipeline.open(d, threads=1, splat="numpy")
    msgs = [r.getMessage() for r in caplog.records if r.name.startswith("gaussianbev")]
    assert len(msgs) == 1 and msgs[0].startswith(f"{full.out_dir / 'manifest.json'}: INT8 graphs with 8-bit weights")
    assert "gbev quantize" in msgs[0]
    pipeline._warned.clear()
    monkeypatch.setattr(cpu_features, "exact_int8_dot", lambda: True)  # VNNI / AMX-INT8: exact either way
    assert not pipeline.warn_int8_saturation(full.out_dir, read_manifest(full.out_dir), ["CPUExecutionProvider"])
    monkeypatch.setattr(cpu_features, "exact_int8_dot", lambda: False)
    assert not pipeline.warn_int8_saturation(full.out_dir, read_manifest(full.out_dir), ["CUDAExecutionProvider"])


def test_other_verbs_take_the_quantized_dir(quantized, frames, tmp_path, run_cli):
    code, out, err = run_cli(["eval", "--model", quantized.out_dir, "--data", frames / "val", "--splat", "numpy"])
    assert code == 0, err
    assert "drivable_area" in out
    code, out, err = run_cli(["infer", "--model", quantized.out_dir, "--scene-dir", frames / "val", "--out",
                              tmp_path / "bev", "--splat", "numpy", "--frames", "0:1"])
    assert code == 0, err
    assert (tmp_path / "bev" / "000000.png").is_file()


def test_quantize_cli_runs_without_torch(exported, frames, tmp_path):
    out = tmp_path / "head_int8"
    code = BLOCK_TORCH + textwrap.dedent(
        """
        import sys
        from gaussianbev.cli.main import main
        sys.argv = ["gbev", "quantize", "--model", sys.argv[1], "--calib-data", sys.argv[2], "--out", sys.argv[3],
                    "--frames", "2", "--graphs", "head", "--method", "percentile", "--splat", "numpy"]
        try:
            main()
        except SystemExit as e:
            rc = e.code
        else:
            rc = 0
        print("LOADED", sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "onnxscript")), "CODE", rc)
        """
    )
    proc = subprocess.run([sys.executable, "-c", code, str(exported.model_dir), str(frames / "calib"), str(out)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert "LOADED [] CODE 0" in proc.stdout, proc.stdout + proc.stderr
    assert "generator float32, head int8" in proc.stdout
    m = read_manifest(out)
    assert m.precisions == {"generator": "float32", "head": "int8"}
    assert m.quantization["method"] == "percentile" and m.quantization["calibration"]["frames"] == 2
    assert "validation" not in m.quantization
    assert (out / "generator.onnx").read_bytes() == (exported.model_dir / "generator.onnx").read_bytes()
    # a quantized graph is not quantized again
    with pytest.raises(ModelDirError, match="already int8"):
        qz.quantize_model(out, frames / "calib", tmp_path / "again", graphs=["head"])


def _one_line_error(run_cli, args, *needles):
    code, _, err = run_cli(["quantize", *map(str, args)])
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_bad_inputs_give_one_line_errors(exported, frames, tmp_path, run_cli, rig):
    model, calib = exported.model_dir, frames / "calib"
    base = ["--model", model, "--out", tmp_path / "q"]
    # no frames: an empty folder, a scene dir with a calibration but no images
    (tmp_path / "empty").mkdir()
    _one_line_error(run_cli, [*base, "--calib-data", tmp_path / "empty"], "empty")
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(calib / "calib.json", bare / "calib.json")
    for cam in json.loads((calib / "calib.json").read_text())["cameras"]:
        (bare / cam["name"]).mkdir()
    _one_line_error(run_cli, [*base, "--calib-data", bare], "no frames")
    _one_line_error(run_cli, [*base, "--calib-data", tmp_path / "missing"], "not found")
    _one_line_error(run_cli, [*base, "--calib-data", calib, "--frames", "0"], "--frames")
    # a model dir without the graphs it needs
    broken = tmp_path / "nohead"
    shutil.copytree(model, broken)
    (broken / "head.onnx").unlink()
    _one_line_error(run_cli, ["--model", broken, "--out", tmp_path / "q", "--calib-data", calib], "head.onnx")
    # a calibration whose rig does not match its images: 0 cameras, images of another size than it says
    zero = tmp_path / "zero"
    shutil.copytree(calib, zero)
    d = json.loads((zero / "calib.json").read_text())
    d["cameras"] = []
    (zero / "calib.json").write_text(json.dumps(d))
    _one_line_error(run_cli, [*base, "--calib-data", zero], "cameras")
    other = tmp_path / "other_size"
    shutil.copytree(calib, other)
    d = json.loads((other / "calib.json").read_text())
    for cam in d["cameras"]:
        cam["width"], cam["height"] = 192, 108  # the images stay 96x54
    (other / "calib.json").write_text(json.dumps(d))
    _one_line_error(run_cli, [*base, "--calib-data", other], "calibration frame", "96x54")
    # options
    _one_line_error(run_cli, [*base, "--calib-data", calib, "--method", "kl"], "--method", "minmax")
    _one_line_error(run_cli, [*base, "--calib-data", calib, "--graphs", "neck"], "--graphs")
    _one_line_error(run_cli, [*base, "--calib-data", calib, "--keep-float", "generator.nope"], "--keep-float")
    (tmp_path / "exists").mkdir()
    _one_line_error(run_cli, ["--model", model, "--out", tmp_path / "exists", "--calib-data", calib], "--overwrite")
    assert not (tmp_path / "q").exists()


def test_node_groups_of_the_exported_graphs(exported):
    import onnx

    gen = qz.all_groups(onnx.load(str(exported.model_dir / "generator.onnx")), "generator")
    head = qz.all_groups(onnx.load(str(exported.model_dir / "head.onnx")), "head")
    for g in ("generator.backbone.features.0", "generator.neck", "generator.decode", "generator.out", "generator.silu",
              "generator.se", "generator.disparity_head.out"):
        assert g in gen, gen
    for g in ("head.encoder.stem", "head.encoder.layer1", "head.encoder.up2", "head.heads.segmentation.out",
              "head.out"):
        assert g in head, head
    groups = qz.node_groups(onnx.load(str(exported.model_dir / "head.onnx")), "head")
    assert len(qz.select_nodes(groups, ["head.out"])) == 3  # the three heads' last convs
    assert qz.spread(10, 3) == [0, 4, 9] and qz.spread(3, 8) == [0, 1, 2] and qz.spread(5, None) == [0, 1, 2, 3, 4]


def test_manifest_precision_is_checked(exported, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(exported.model_dir, d)
    man = json.loads((d / "manifest.json").read_text())
    man["precision"] = {"head": "fp8"}
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelDirError, match="precision"):
        read_manifest(d)


def test_openvino_engine_runs_the_same_model(exported, quantized, frames):
    pytest.importorskip("openvino", reason="the OpenVINO engine is the openvino extra")
    scene = SceneDir(frames / "val")
    images = scene.load_images(scene.frame_ids[0])
    ref = Pipeline.open(exported.model_dir, threads=2, splat="numpy").run(images, scene.calib).probs
    ov = Pipeline.open(exported.model_dir, threads=2, splat="numpy", engine="openvino")
    assert ov.providers[0].startswith("OpenVINO") and ov.engine == "openvino"
    d = np.abs(ov.run(images, scene.calib).probs - ref)
    assert d.max() <= MAX_PROB_DIFF and d.mean() <= MEAN_PROB_DIFF, (d.max(), d.mean())  # bf16 on AMX, f32 elsewhere
    # the INT8 QDQ dir too (OpenVINO reads QDQ graphs)
    d = np.abs(Pipeline.open(quantized.out_dir, threads=2, splat="numpy", engine="openvino")
               .run(images, scene.calib).probs - ref)
    assert d.max() <= 2 * MAX_PROB_DIFF, d.max()


def test_engine_choice_is_checked(exported):
    from gaussianbev.runtime.errors import ParameterError

    with pytest.raises(ParameterError, match="engine 'tvm': choose from onnxruntime, openvino"):
        Pipeline.open(exported.model_dir, engine="tvm")


def test_shipped_int8_default_model_fits_and_records_its_validation():
    from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIRS, default_model_dir

    if default_model_dir("int8") is None:
        pytest.skip("no INT8 default model in runtime/default_model_int8/")
    total = sum(p.stat().st_size for d in DEFAULT_MODEL_DIRS.values() for p in d.iterdir()
                if not p.name.startswith(".") and "ort-opt" not in p.name)
    assert total < 20e6, total  # both shipped model dirs together
    m = read_manifest(default_model_dir("int8"))
    assert m.precisions == {"generator": "int8", "head": "int8"}
    assert m.config == read_manifest(default_model_dir()).config
    v = m.quantization["validation"]
    assert v["frames"] == 60 and v["scene_meta"]["seed"] == 1000
    assert m.quantization["calibration"]["scene_meta"]["seed"] not in (1, 1000)  # never a train / val seed
    for cls in ("vehicle", "drivable_area", "lane_boundary"):
        assert v["iou_drop"][cls] <= 1.0, v
    assert m.quantization["reduce_range"] is True  # exact INT8 on CPUs without VNNI too


def test_quantized_dir_gets_its_own_model_onnx(quantized):
    pytest.importorskip("onnx")
    import onnx

    m = read_manifest(quantized.out_dir)
    model = onnx.load(str(quantized.out_dir / "model.onnx"))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["gaussianbev.generator_sha256"] == m.files["generator.onnx"]  # the INT8 graph, not the float one
    assert "QuantizeLinear" in {n.op_type for n in model.graph.node}
    pipe = Pipeline.open(quantized.out_dir, splat="graph", threads=1)
    assert pipe.model_file == quantized.out_dir / "model.onnx"
