"""The ONNX Runtime pipeline vs the torch model, the NumPy splatter vs the torch rasterizer, the
model-directory checks, ORT session options and the decode prefetcher."""

from __future__ import annotations

import importlib.util
import json
import shutil
import threading
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the torch model is the reference (gaussianbev[train])")

from gaussianbev.nn.rasterizer import rasterize_bev  # noqa: E402
from gaussianbev.runtime.engine.manifest import read_manifest  # noqa: E402
from gaussianbev.runtime.engine.ort_session import (  # noqa: E402
    ProviderError,
    SessionConfig,
    resolve_providers,
    session_options,
)
from gaussianbev.runtime.engine.pipeline import STAGES, Pipeline  # noqa: E402
from gaussianbev.runtime.engine.prefetch import prefetch  # noqa: E402
from gaussianbev.runtime.errors import UserError  # noqa: E402
from gaussianbev.runtime.geometry.preprocess import prepare_frame  # noqa: E402
from gaussianbev.runtime.scene.scene_format import Calib  # noqa: E402

NO_NUMBA = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                              reason="numba not installed (gaussianbev[fast])")


@pytest.fixture(scope="module", params=["numpy", pytest.param("numba", marks=NO_NUMBA)])
def setup(request, exported, tiny_config, random_model):
    ex = exported
    cfg = tiny_config()
    return random_model(cfg), cfg, ex, Pipeline(ex.model_dir, splat=request.param)


def synthetic_world_frame(seed: int, grid):
    """Frame 0 of the synthetic world for `seed`, rendered at the test rig's size."""
    from gaussianbev.data.synth.generate import SynthParams, make_frame

    _, frame, _ = make_frame(seed, 0, SynthParams(width=96, height=54, grid=grid))
    return frame.images


def torch_probs(model, images, calib):
    x, k = prepare_frame(images, calib.intrinsics(), (32, 64))
    with torch.no_grad():
        out = model(torch.from_numpy(x)[None], torch.tensor(k, dtype=torch.float32)[None],
                    torch.tensor(calib.cam2ego(), dtype=torch.float32)[None])
    return torch.sigmoid(out["seg"][0]).numpy(), out


@pytest.mark.parametrize("n_cams,source", [(6, "world"), (5, "smooth")])
def test_pipeline_matches_torch_model(setup, n_cams, source, rig, smooth_images):
    model, cfg, _, pipe = setup
    calib = Calib(cameras=rig(n=n_cams))
    images = synthetic_world_frame(3, cfg.bev) if source == "world" else smooth_images(n_cams, 2)
    ref, _ = torch_probs(model, images, calib)
    res = pipe.run(images, calib)
    assert res.probs.shape == (4, 20, 20) and res.probs.dtype == np.float32
    assert np.abs(res.probs - ref).max() < 1e-3
    # masks: identical up to a handful of cells whose probability sits on the threshold
    assert int(((ref >= 0.5) != res.masks).sum()) <= 3
    assert res.num_gaussians == n_cams * 4 * 8 and res.dropped == 0
    assert list(res.timings) == list(STAGES) and all(v >= 0 for v in res.timings.values())
    assert res.timings["generator"] > 0 and res.timings["head"] > 0 and res.timings["decode"] == 0


def test_splatter_matches_torch_rasterizer_on_generator_output(setup, rig, smooth_images):
    _, cfg, _, pipe = setup
    calib = Calib(cameras=rig())
    x, k = prepare_frame(smooth_images(6, 9), calib.intrinsics(), (32, 64))
    g = pipe.gaussians(x, k.astype(np.float32), calib.cam2ego().astype(np.float32))
    # A trained model's gaussians are larger and more opaque than a random one's: scale them up so
    # many overlap per cell and the front-to-back compositing order matters.
    g["scales"] = g["scales"] * 4.0
    g["opacities"] = np.clip(g["opacities"] * 1.6, 0, 1)
    ours, stats = pipe.splat(g)
    ref = rasterize_bev(*(torch.from_numpy(g[n])
                          for n in ("positions", "scales", "rotations", "opacities", "features")),
                        cfg.bev).numpy()
    assert ours.shape == ref.shape == (8, 20, 20)
    assert np.abs(ref).max() > 0.1 and (np.abs(ref).sum(0) > 0).mean() > 0.3  # a real, well-covered map
    assert np.abs(ours - ref).max() < 1e-5 * max(1.0, np.abs(ref).max())
    assert stats.n_input == 6 * 32


def test_run_arrays_gaussians_match_torch_generator(setup, rig, smooth_images):
    model, _, _, pipe = setup
    calib = Calib(cameras=rig())
    x, k = prepare_frame(smooth_images(6, 4), calib.intrinsics(), (32, 64))
    _, out = torch_probs(model, smooth_images(6, 4), calib)
    res = pipe.run_arrays(x, k.astype(np.float32), calib.cam2ego().astype(np.float32))
    np.testing.assert_allclose(res.probs, torch.sigmoid(out["seg"][0]).numpy(), atol=1e-3)
    np.testing.assert_allclose(res.center, torch.sigmoid(out["center"][0, 0]).numpy(), atol=1e-3)
    np.testing.assert_allclose(res.offset, out["offset"][0].numpy(), atol=1e-3)
    with pytest.raises(ValueError, match=r"expected images \(N,3,32,64\)"):
        pipe.run_arrays(x[:, :, :16], k, calib.cam2ego())


def test_pipeline_rejects_images_that_do_not_match_the_calibration(setup, rig, smooth_images):
    *_, pipe = setup
    calib = Calib(cameras=rig())
    with pytest.raises(UserError, match=r"^5 images for a rig of 6 cameras"):
        pipe.run(smooth_images(5, 0), calib)
    images = smooth_images(6, 0)
    images[2] = images[2][:50]
    with pytest.raises(UserError, match=r"^camera CAM_BACK_RIGHT: image is 96x50 but the calibration says 96x54$"):
        pipe.run(images, calib)


def copy_model(tmp_path, exported):
    d = tmp_path / "model"
    shutil.copytree(exported.model_dir, d)
    return d


def edit_manifest(d, **changes):
    m = json.loads((d / "manifest.json").read_text())
    m.update(changes)
    (d / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("case", ["no_dir", "no_manifest", "bad_json", "format", "missing_file", "sha", "rasterizer",
                                  "crop", "not_onnx"])
def test_model_dir_errors(case, tmp_path, exported):
    d = copy_model(tmp_path, exported)
    m = json.loads((d / "manifest.json").read_text())
    if case == "no_dir":
        d = tmp_path / "nowhere"
        expect = f"{d}: model directory not found"
    elif case == "no_manifest":
        (d / "manifest.json").unlink()
        expect = f"{d / 'manifest.json'}: not found"
    elif case == "bad_json":
        (d / "manifest.json").write_text("{")
        expect = f"{d / 'manifest.json'}: not valid JSON"
    elif case == "format":
        edit_manifest(d, format="gaussianbev-model/2")
        expect = f"{d / 'manifest.json'}: unknown model format 'gaussianbev-model/2'"
    elif case == "missing_file":
        (d / "head.onnx").unlink()
        expect = f"{d / 'head.onnx'}: listed in manifest.json but missing"
    elif case == "sha":
        blob = bytearray((d / "generator.onnx").read_bytes())
        blob[-10] ^= 0xFF
        (d / "generator.onnx").write_bytes(bytes(blob))
        expect = f"{d / 'generator.onnx'}: sha256 does not match manifest.json"
    elif case == "rasterizer":
        edit_manifest(d, rasterizer={**m["rasterizer"], "ALPHA_MAX": 0.999})
        expect = f"{d / 'manifest.json'}: rasterizer constants"
    elif case == "crop":
        edit_manifest(d, input={**m["input"], "crop_y": 0.5})
        expect = f"{d / 'manifest.json'}: unsupported input crop_y 0.5 (this runtime implements 1.0)"
    else:  # a file whose sha256 matches but is not a model: ORT's load error, named
        (d / "head.onnx").write_bytes(b"not onnx")
        m["files"]["head.onnx"] = __import__("hashlib").sha256(b"not onnx").hexdigest()
        edit_manifest(d, files=m["files"])
        expect = f"{d / 'head.onnx'}: ONNX Runtime cannot load this model"
    with pytest.raises(UserError) as e:
        Pipeline(d, splat="numpy")
    assert str(e.value).startswith(expect), str(e.value)
    assert "\n" not in str(e.value)


def test_providers_and_session_options(exported):
    assert resolve_providers("cpu") == ["CPUExecutionProvider"]
    assert resolve_providers("auto")[-1] == "CPUExecutionProvider"
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(ProviderError,
                           match=r"^execution provider 'cuda' \(CUDAExecutionProvider\) is not available"):
            resolve_providers("cuda")
    with pytest.raises(ProviderError, match="unknown provider 'tpu'"):
        resolve_providers("tpu")
    so = session_options(SessionConfig(threads=3, allow_spinning=False))
    assert so.intra_op_num_threads == 3 and so.inter_op_num_threads == 1
    assert so.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert session_options(SessionConfig(allow_spinning=True)).get_session_config_entry(
        "session.intra_op.allow_spinning") == "1"
    assert session_options(SessionConfig()).intra_op_num_threads >= 1
    auto = Pipeline(exported.model_dir, provider="auto", threads=1, splat="numpy")
    assert auto.providers[-1] == "CPUExecutionProvider" and auto.providers[0] == resolve_providers("auto")[0]


def test_prefetch_keeps_order_returns_errors_and_overlaps():
    lock = threading.Lock()
    in_flight, peak = [0], [0]

    def load(i):
        with lock:
            in_flight[0] += 1
            peak[0] = max(peak[0], in_flight[0])
        time.sleep(0.05)
        with lock:
            in_flight[0] -= 1
        if i == 3:
            raise ValueError("bad frame 3")
        return i * 10

    t0 = time.perf_counter()
    got = []
    for item in prefetch(load, range(8), workers=2, ahead=2):
        time.sleep(0.05)  # the "inference" of the frame
        got.append((item.key, item.value, None if item.error is None else str(item.error)))
        assert item.seconds >= 0.04
    elapsed = time.perf_counter() - t0
    assert got == [(i, None if i == 3 else i * 10, "bad frame 3" if i == 3 else None) for i in range(8)]
    assert peak[0] <= 2
    assert elapsed < 0.8 * 8 * 0.1  # serial would take 0.8 s; overlapped ~0.45 s
    inline = list(prefetch(load, range(2), workers=0))
    assert [i.value for i in inline] == [0, 10]


def test_manifest_roundtrip_reads_what_export_wrote(exported):
    m = read_manifest(exported.model_dir)
    assert m.feature_hw == (4, 8) and m.num_gaussians_per_camera == 32
    assert m.bev_grid.shape == (20, 20) and m.input.height == 32


def test_threads_reach_the_compiled_splatter_in_every_thread_that_runs_frames(exported, rig):
    """`threads` is numba's thread count too: numba's count is per calling thread, so the
    pipeline sets it in the thread that opens it and in any other thread that runs its frames."""
    numba = pytest.importorskip("numba")
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one numba thread at most here: nothing to tell apart")
    pipe = Pipeline(exported.model_dir, threads=1, splat="numba")
    assert pipe.splat_threads == 1 and numba.get_num_threads() == 1
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)  # as another user of numba in this thread might
    cams = rig(64, 32, n=2)
    x = np.zeros((2, 3, 32, 64), np.float32)
    k = np.stack([c.K for c in cams]).astype(np.float32)
    c2e = np.stack([c.cam2ego for c in cams]).astype(np.float32)
    seen = {}

    def worker():
        seen["before"] = numba.get_num_threads()
        pipe.run_arrays(x, k, c2e)
        seen["after"] = numba.get_num_threads()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"before": numba.config.NUMBA_NUM_THREADS, "after": 1}


def test_results_name_their_model_and_precision(exported, rig):
    pipe = Pipeline(exported.model_dir, splat="numpy")
    cams = rig(64, 32, n=2)
    res = pipe.run_arrays(np.zeros((2, 3, 32, 64), np.float32), np.stack([c.K for c in cams]).astype(np.float32),
                          np.stack([c.cam2ego for c in cams]).astype(np.float32))
    assert res.model == pipe.model_label == f"{exported.model_dir.name} (float32)"
