"""The splat as a standard-op ONNX graph and the single-graph model.onnx: parity with the NumPy
and numba splatters, the composed model against the three-piece pipeline, the manifest's trust checks,
the CLI, and model.onnx run from outside this package (a plain ONNX Runtime script, Node.js)."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="building the splat graph needs the graph extra (onnx)")

from gaussianbev.runtime.engine import single_graph  # noqa: E402
from gaussianbev.runtime.engine.manifest import MODEL_FILE, ModelDirError, read_manifest  # noqa: E402
from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIRS  # noqa: E402
from gaussianbev.runtime.engine.pipeline import Pipeline  # noqa: E402
from gaussianbev.runtime.geometry.bev_grid import BevGrid  # noqa: E402
from gaussianbev.runtime.splat import get_splatter  # noqa: E402
from gaussianbev.runtime.splat.numpy_backend import splat_bev  # noqa: E402
from gaussianbev.runtime.splat.onnx_graph import build_splat_model, splat_bev_graph  # noqa: E402
from gaussianbev.runtime.splat.workload import canonical_workload  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
HAS_NUMBA = importlib.util.find_spec("numba") is not None
GRID = BevGrid(-12.0, 12.0, -10.0, 10.0, 0.5)  # 48 x 40 cells: not a multiple of the 8-cell tiles


@pytest.fixture(autouse=True)
def _user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def scene(seed: int, m: int = 400, c: int = 8, grid: BevGrid = GRID):
    rng = np.random.default_rng(seed)
    pos = np.stack([rng.uniform(grid.x_min - 2, grid.x_max + 2, m), rng.uniform(grid.y_min - 2, grid.y_max + 2, m),
                    rng.uniform(-2, 3, m)], 1)
    q = rng.standard_normal((m, 4))
    return [a.astype(np.float32) for a in (pos, np.abs(rng.standard_normal((m, 3))) * 0.8 + 0.05,
                                           q / np.linalg.norm(q, axis=1, keepdims=True), rng.uniform(0, 1, (m, 1)),
                                           rng.standard_normal((m, c)))]


def rel_diff(a, b) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_splat_graph_matches_numpy(seed):
    arrays = scene(seed)
    ref, ref_stats = splat_bev(*arrays, GRID)
    bev, stats = splat_bev_graph(*arrays, GRID)
    assert bev.shape == ref.shape == (8,) + GRID.shape
    assert rel_diff(bev, ref) < 1e-5
    assert stats == ref_stats and stats.pairs_composited > 1000


def test_splat_graph_hygiene_counts_and_never_propagates():
    pos, sca, rot, opa, fea = scene(3, m=60)
    pos[0, 0] = np.nan  # non-finite
    fea[1, 2] = np.inf  # non-finite feature
    opa[2] = 0.0  # degenerate (opacity <= 0)
    rot[3] = 0.0  # a zero quaternion: NaN after normalising -> non-finite footprint, degenerate
    pos[4, :2] = [500.0, 500.0]  # far outside: culled
    opa[5] = 1e-3  # below ALPHA_MIN: kept, never composited
    ref, ref_stats = splat_bev(pos, sca, rot, opa, fea, GRID)
    bev, stats = splat_bev_graph(pos, sca, rot, opa, fea, GRID)
    assert np.isfinite(bev).all()
    assert stats == ref_stats
    assert (stats.n_dropped_nonfinite, stats.n_dropped_degenerate, stats.n_culled_outside) == (2, 2, 1)
    assert rel_diff(bev, ref) < 1e-5


def test_splat_graph_empty_and_all_dropped_give_zero_maps():
    for m in (0, 5):
        arrays = scene(4, m=m)
        if m:
            arrays[3][:] = -1.0  # every gaussian degenerate
        bev, stats = splat_bev_graph(*arrays, GRID)
        assert bev.shape == (8,) + GRID.shape and not bev.any()
        assert stats.n_input == m and stats.pairs_composited == 0


def test_huge_gaussians_cost_the_grid_not_their_radius():
    pos, sca, rot, opa, fea = scene(5, m=50)
    sca[:3] = 1e6  # radius ~ 1e7 cells: clipped to the grid, never expanded
    ref, ref_stats = splat_bev(pos, sca, rot, opa, fea, GRID)
    bev, stats = splat_bev_graph(pos, sca, rot, opa, fea, GRID)
    assert stats == ref_stats and rel_diff(bev, ref) < 1e-5


@pytest.mark.skipif(not HAS_NUMBA, reason="numba not installed (gaussianbev[fast])")
def test_splat_graph_matches_numba_on_the_canonical_workload():
    wl = canonical_workload(seed=0)
    ref, ref_stats = get_splatter("numba")(*wl.arrays(), wl.grid)
    bev, stats = get_splatter("graph")(*wl.arrays(), wl.grid)
    assert rel_diff(bev, ref) <= 1e-5
    assert stats == ref_stats


def test_splat_graph_is_standard_ops_at_the_stated_opset():
    model = build_splat_model(GRID, 8)
    onnx.checker.check_model(model, full_check=True)
    assert [(o.domain, o.version) for o in model.opset_import] == [("", 18)]
    ops = {n.op_type for n in model.graph.node}
    body = next(a.g for n in model.graph.node if n.op_type == "Loop" for a in n.attribute if a.name == "body")
    ops |= {n.op_type for n in body.node}
    assert not {o for o in ops if not onnx.defs.has(o, "")}, "every op is in the default ONNX domain"
    assert {"TopK", "NonZero", "CumSum", "MatMul", "ScatterND", "Loop"} <= ops


@pytest.mark.parametrize("precision", ["float32", "int8"])
def test_shipped_models_compose_into_a_checked_single_graph(precision):
    model_dir = DEFAULT_MODEL_DIRS[precision]
    data = single_graph.compose(model_dir)
    onnx.checker.check_model(data, full_check=True)
    m = onnx.load_from_string(data)
    assert [i.name for i in m.graph.input] == ["images", "K", "cam2ego"]
    assert [o.name for o in m.graph.output] == ["seg", "center", "offset", "splat_stats"]
    ops = {n.op_type for n in m.graph.node}
    assert ("QuantizeLinear" in ops) == (precision == "int8")
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta["gaussianbev.generator_sha256"] == read_manifest(model_dir).files["generator.onnx"]


def test_pipeline_graph_matches_numpy_on_the_shipped_model(tmp_path):
    from gaussianbev.data.synth import generate_scene_dir
    from gaussianbev.runtime.scene.scene_format import SceneDir

    generate_scene_dir(tmp_path / "scene", frames=2, seed=1000)
    sd = SceneDir(tmp_path / "scene")
    ref, graph = Pipeline.open(None, splat="numpy", threads=1), Pipeline.open(None, splat="graph", threads=1)
    assert graph.model_file.parent.parent == tmp_path / "cache" / "gaussianbev" / "single-graph"
    for fid in sd.frame_ids:
        a, b = ref.run(sd.load_images(fid), sd.calib), graph.run(sd.load_images(fid), sd.calib)
        assert np.abs(a.probs - b.probs).max() < 1e-4
        assert a.splat_stats == b.splat_stats and b.num_gaussians == a.num_gaussians
        assert b.timings["graph"] > 0 and b.timings["splat"] == b.timings["generator"] == 0
    again = Pipeline.open(None, splat="graph", threads=1)  # composed once: the cached file is reused
    assert again.model_file == graph.model_file


def test_a_tampered_cached_model_is_composed_again(caplog):
    path = Pipeline.open(None, splat="graph", threads=1).model_file
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with caplog.at_level("WARNING"):
        again = Pipeline.open(None, splat="graph", threads=1)
    assert "does not match the sha256 in its record" in caplog.text
    assert again.model_file.read_bytes() != bytes(data)


def test_export_writes_a_listed_model_onnx_that_matches_the_three_pieces(exported, tmp_path):
    m = read_manifest(exported.model_dir)
    assert MODEL_FILE in m.files and m.graphs["model"]["outputs"] == ["seg", "center", "offset", "splat_stats"]
    for name in ("seg", "center", "offset"):
        d = m.parity["single_graph"][name]
        assert d["max_abs_diff"] <= 1e-4 * max(d["scale"], 1.0)
    pipe = Pipeline.open(exported.model_dir, splat="graph", threads=1)
    assert pipe.model_file == exported.model_dir / MODEL_FILE


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_tampered_foreign_and_unlisted_model_onnx_are_refused(exported, tmp_path, run_cli, write_scene):
    write_scene(tmp_path / "scene", 1)
    d = _copy(exported.model_dir, tmp_path / "tampered")
    data = bytearray((d / MODEL_FILE).read_bytes())
    data[-100] ^= 0xFF
    (d / MODEL_FILE).write_bytes(bytes(data))
    code, _, err = run_cli(["infer", "--model", d, "--scene-dir", tmp_path / "scene", "--out", tmp_path / "o",
                            "--splat", "graph"])
    assert code != 0 and f"{d / MODEL_FILE}: sha256 does not match manifest.json" in err and "Traceback" not in err

    # another dir's model.onnx with this dir's manifest re-hashed around it: its metadata names other graphs
    other = _copy(DEFAULT_MODEL_DIRS["int8"], tmp_path / "other")
    shutil.copyfile(exported.model_dir / MODEL_FILE, other / MODEL_FILE)
    from gaussianbev.runtime.engine.manifest import write_manifest

    m = read_manifest(other)
    m.files[MODEL_FILE] = ""
    m.graphs["model"] = dict(read_manifest(exported.model_dir).graphs["model"])
    write_manifest(other, m)
    with pytest.raises(ModelDirError, match="a model.onnx from another model dir"):
        Pipeline.open(other, splat="graph")

    unlisted = _copy(DEFAULT_MODEL_DIRS["float32"], tmp_path / "unlisted")
    shutil.copyfile(exported.model_dir / MODEL_FILE, unlisted / MODEL_FILE)
    with pytest.raises(ModelDirError, match="not listed in manifest.json"):
        Pipeline.open(unlisted, splat="graph")


def test_a_dir_whose_graphs_cannot_be_composed_gives_one_line(tmp_path, run_cli):
    from gaussianbev.data.synth import generate_scene_dir

    generate_scene_dir(tmp_path / "val", frames=1, seed=3)
    d = _copy(DEFAULT_MODEL_DIRS["float32"], tmp_path / "missing")
    (d / "head.onnx").unlink()
    code, _, err = run_cli(["eval", "--model", d, "--data", tmp_path / "val", "--splat", "graph"])
    assert code != 0 and "head.onnx: listed in manifest.json but missing" in err and "Traceback" not in err
    d = _copy(DEFAULT_MODEL_DIRS["float32"], tmp_path / "modified")
    with open(d / "generator.onnx", "ab") as f:
        f.write(b"\0")
    code, _, err = run_cli(["bench", "--model", d, "--splat", "graph", "--iters", "1"])
    assert code != 0 and "generator.onnx: sha256 does not match" in err and len(err.strip().splitlines()) == 1


def test_export_model_single_graph_cli(tmp_path, run_cli):
    code, _, err = run_cli(["export", "--model", DEFAULT_MODEL_DIRS["float32"], "--single-graph"])
    assert code != 0 and "is the model shipped with this package" in err
    out = tmp_path / "int8_single"
    code, stdout, err = run_cli(["export", "--model", DEFAULT_MODEL_DIRS["int8"], "--single-graph", "--out", out])
    assert code == 0, err
    m = read_manifest(out)  # every file verified, model.onnx included
    assert MODEL_FILE in m.files and m.precisions == {"generator": "int8", "head": "int8"}
    alone = tmp_path / "alone.onnx"
    code, _, err = run_cli(["export", "--model", out, "--out", alone])
    assert code == 0 and alone.read_bytes() == (out / MODEL_FILE).read_bytes()
    code, _, err = run_cli(["export", "--model", out, "--out", alone])
    assert code != 0 and "already exists" in err


def test_infer_splat_graph_records_the_backend(tmp_path, run_cli, write_scene, exported):
    write_scene(tmp_path / "scene", 1)
    out = tmp_path / "bev"
    code, _, err = run_cli(["infer", "--model", exported.model_dir, "--scene-dir", tmp_path / "scene", "--out", out,
                            "--splat", "graph", "--save-npz"])
    assert code == 0, err
    with np.load(out / "000000.npz") as z:
        assert json.loads(str(z["run"]))["splat"] == "graph"


def _frame_inputs(tmp_path, rig: str | None = None):
    from gaussianbev.data.synth import SynthParams, generate_scene_dir
    from gaussianbev.data.synth.rig_presets import preset_rig

    params = SynthParams(rig=preset_rig(rig)) if rig else SynthParams()
    generate_scene_dir(tmp_path / "scene", frames=1, seed=1000, params=params)
    return tmp_path / "scene"


# lowres6's 4:3 sensors: the crop that puts the principal point on the manifest's principal_row, not crop_y
@pytest.mark.parametrize("rig", [None, "lowres6"])
def test_model_onnx_runs_from_a_script_that_imports_nothing_of_gaussianbev(tmp_path, rig):
    scene_dir = _frame_inputs(tmp_path, rig)
    path = Pipeline.open(None, splat="graph", threads=1).model_file
    out = tmp_path / "probs.npz"
    block = "import sys; sys.modules['gaussianbev'] = None\n"  # any import of the package fails
    code = block + f"import runpy; sys.argv = ['run_model.py', {str(path)!r}, {str(scene_dir)!r}, '000000', " \
        f"{str(out)!r}]\n" \
        + f"runpy.run_path({str(ROOT / 'examples/ort_python/run_model.py')!r}, run_name='__main__')"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    from gaussianbev.runtime.scene.scene_format import SceneDir

    sd = SceneDir(scene_dir)
    ref = Pipeline.open(None, splat="graph", threads=1).run(sd.load_images("000000"), sd.calib)
    with np.load(out) as z:
        assert np.abs(z["probs"] - ref.probs).max() < 1e-5


NODE_DIR = ROOT / "examples" / "node"


def _node_skip_reason() -> str | None:
    if os.environ.get("CI") == "true":
        return None  # .ci/run installs onnxruntime-node: in CI this test runs or fails, never skips
    if shutil.which("node") is None:
        return "node is not installed"
    if not (NODE_DIR / "node_modules" / "onnxruntime-node").is_dir():
        return "onnxruntime-node is not installed (cd examples/node && npm install --ignore-scripts)"
    return None


@pytest.mark.skipif(_node_skip_reason() is not None, reason=str(_node_skip_reason()))
@pytest.mark.parametrize("precision", ["float32", "int8"])
def test_model_onnx_runs_in_node_and_matches_python(tmp_path, precision):
    import onnxruntime as ort

    path = Pipeline(DEFAULT_MODEL_DIRS[precision], splat="graph", threads=1).model_file
    images, k, cam2ego = single_graph.sample_rig(read_manifest(DEFAULT_MODEL_DIRS[precision]))
    inp = tmp_path / "in"
    inp.mkdir()
    for name, a in (("images", images), ("K", k), ("cam2ego", cam2ego)):
        a.astype("<f4").tofile(inp / f"{name}.f32")
    (inp / "inputs.json").write_text(json.dumps({"images": list(images.shape), "K": list(k.shape),
                                                 "cam2ego": list(cam2ego.shape)}))
    res = subprocess.run(["node", str(NODE_DIR / "run_model.js"), str(path), str(inp), str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=300, env=dict(os.environ))
    assert res.returncode == 0, res.stderr
    ref = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        ["seg", "center", "offset"], {"images": images, "K": k, "cam2ego": cam2ego})
    shapes = json.loads((tmp_path / "out" / "outputs.json").read_text())
    for name, r in zip(("seg", "center", "offset"), ref):
        got = np.fromfile(tmp_path / "out" / f"{name}.f32", "<f4").reshape(shapes[name])
        assert got.shape == r.shape
        assert np.abs(got - r).max() <= 1e-4 * np.abs(r).max()
