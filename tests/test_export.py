"""`gbev export`: ONNX Runtime vs torch parity of the exported graphs, the manifest, and every error path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="needs onnx (the train extra)")
import onnxruntime as ort

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")

from gaussianbev.config import ModelConfig
from gaussianbev.export import onnx_export
from gaussianbev.export.onnx_export import ExportError, HeadExport, sample_inputs
from gaussianbev.nn.generator import GeneratorExport
from gaussianbev.runtime.engine.manifest import MANIFEST_FORMAT, read_manifest, sha256_file
from gaussianbev.training.checkpoint import CHECKPOINT_FORMAT, save_checkpoint


def session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def model_and_dir(exported, tiny_config, random_model):
    ex = exported
    cfg = tiny_config()
    return random_model(cfg), cfg, ex


def tol(ref: np.ndarray) -> float:
    return onnx_export.RTOL * float(np.abs(ref).max()) + onnx_export.ATOL


@pytest.mark.parametrize("n_cams", [5, 6, 1])
def test_generator_parity_any_camera_count(model_and_dir, n_cams):
    model, cfg, ex = model_and_dir
    sess = session(ex.model_dir / "generator.onnx")
    x, k, t = sample_inputs(cfg, n_cams, seed=40 + n_cams)
    ours = sess.run(None, {"images": x.numpy(), "K": k.numpy(), "cam2ego": t.numpy()})
    with torch.no_grad():
        ref = [r.numpy() for r in GeneratorExport(model.generator)(x, k, t)]
    m = n_cams * cfg.feature_hw[0] * cfg.feature_hw[1]
    assert [o.shape for o in ours] == [(m, 3), (m, 3), (m, 4), (m, 1), (m, cfg.embed_dim)]
    for a, r in zip(ours, ref):
        assert np.abs(a - r).max() <= tol(r)
    # Calibration is an input: moving the rig moves the gaussians by exactly that rigid motion.
    t2 = t.clone()
    t2[:, :3, 3] += torch.tensor([1.0, -2.0, 0.5])
    moved = sess.run(["positions"], {"images": x.numpy(), "K": k.numpy(), "cam2ego": t2.numpy()})[0]
    np.testing.assert_allclose(moved - ours[0], np.broadcast_to([1.0, -2.0, 0.5], moved.shape), atol=1e-4)


def test_head_parity(model_and_dir):
    model, cfg, ex = model_and_dir
    sess = session(ex.model_dir / "head.onnx")
    g = torch.Generator().manual_seed(3)
    bev = torch.relu(torch.randn(1, cfg.embed_dim, *cfg.bev.shape, generator=g))
    ours = sess.run(["seg", "center", "offset"], {"bev": bev.numpy()})
    with torch.no_grad():
        ref = [r.numpy() for r in HeadExport(model.bev_head)(bev)]
    assert [o.shape for o in ours] == [(1, 4, 20, 20), (1, 1, 20, 20), (1, 2, 20, 20)]
    for a, r in zip(ours, ref):
        assert np.abs(a - r).max() <= tol(r)


def test_manifest_describes_the_export(model_and_dir):
    _, cfg, ex = model_and_dir
    d = json.loads((ex.model_dir / "manifest.json").read_text())
    assert d["format"] == MANIFEST_FORMAT
    assert d["input"]["height"] == 32 and d["input"]["width"] == 64
    assert (d["input"]["resize"], d["input"]["crop_x"], d["input"]["crop_y"]) == ("cover", 0.5, 1.0)
    assert d["input"]["channel_order"] == "RGB" and d["input"]["mean"] == [0.485, 0.456, 0.406]
    assert d["bev_grid"] == cfg.bev.to_dict()
    assert d["num_gaussians_per_camera"] == 4 * 8 and d["embed_dim"] == 8
    assert ModelConfig.from_dict(d["config"]) == cfg
    assert d["opset"] == 18 and d["versions"]["torch"] == torch.__version__
    assert d["rasterizer"]["ALPHA_MAX"] == 0.99 and d["rasterizer"]["T_MIN"] == 1e-4
    for name in ("generator.onnx", "head.onnx"):
        assert d["files"][name] == sha256_file(ex.model_dir / name)
        onnx.checker.check_model(str(ex.model_dir / name), full_check=True)
    # parity figures of the export's own check: both camera counts, every output, within tolerance
    assert set(d["parity"]["generator"]) == {"2_cameras", "6_cameras"}
    for per_output in [*d["parity"]["generator"].values(), d["parity"]["head"]]:
        for fig in per_output.values():
            assert fig["max_abs_diff"] <= onnx_export.RTOL * fig["scale"] + onnx_export.ATOL
    # the camera axis is dynamic and M follows it; the head is fixed-size
    gen = onnx.load(str(ex.model_dir / "generator.onnx"))
    assert gen.graph.input[0].type.tensor_type.shape.dim[0].dim_param
    assert [o.name for o in gen.graph.output] == ["positions", "scales", "rotations", "opacities", "features"]
    assert not any(ex.root.glob(".*tmp"))  # nothing half-written left beside the model dir
    read_manifest(ex.model_dir)


def test_export_cli_refuses_existing_dir_then_force_replaces(model_and_dir, run_cli, tmp_path):
    _, _, ex = model_and_dir
    code, _, err = run_cli(["export", "--ckpt", ex.ckpt])
    assert code == 2
    assert f"{ex.model_dir}: already exists (pass --overwrite to replace it)" in err
    out = tmp_path / "forced"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    code, _, err = run_cli(["export", "--ckpt", ex.ckpt, "--out", out, "--overwrite"])
    assert code == 2 and f"{out}: not a model directory (no manifest.json); refusing to replace it" in err
    (out / "manifest.json").write_text("{}")  # an older export: replaced
    code, stdout, err = run_cli(["export", "--ckpt", ex.ckpt, "--out", out, "--overwrite", "--opset", "20"])
    assert code == 0, err
    assert "max abs diff" in stdout
    assert not (out / "stale.txt").exists()
    m = read_manifest(out)
    assert m.opset == 20 and m.versions["source"] == {"checkpoint": "tiny.pt", "step": 7,
                                                      "sha256": sha256_file(ex.ckpt)}  # what --compare-torch loads
    assert onnx.load(str(out / "head.onnx")).opset_import[0].version == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["forced"]


def test_export_fails_above_tolerance_and_leaves_nothing(monkeypatch, tmp_path, tiny_config, random_model):
    cfg = tiny_config()
    monkeypatch.setattr(onnx_export, "RTOL", 0.0)
    monkeypatch.setattr(onnx_export, "ATOL", 0.0)
    with pytest.raises(ExportError, match=r"differs from torch by .* \(tolerance 0 = 0 x scale"):
        onnx_export.export_model(random_model(cfg), cfg, tmp_path / "m")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("case", ["missing", "corrupt", "foreign", "wrong_format", "wrong_weights", "opset"])
def test_export_errors(case, tmp_path, run_cli, tiny_config, random_model):
    ckpt = tmp_path / "model.pt"
    args = ["export", "--ckpt", ckpt]
    if case == "corrupt":
        ckpt.write_bytes(b"\x80\x02 definitely not a zip")
        expect = f"{ckpt}: not a readable checkpoint"
    elif case == "foreign":
        torch.save({"state_dict": {"w": torch.zeros(2)}}, ckpt)
        expect = f"{ckpt}: not a gaussianbev checkpoint (format None, expected {CHECKPOINT_FORMAT!r})"
    elif case == "wrong_format":
        torch.save({"format": "gaussianbev-checkpoint/0", "config": {}, "model": {}}, ckpt)
        expect = f"{ckpt}: not a gaussianbev checkpoint (format 'gaussianbev-checkpoint/0'"
    elif case == "wrong_weights":
        save_checkpoint(ckpt, {"w": torch.zeros(2)}, tiny_config())
        expect = f"{ckpt}: weights do not fit the model its config describes"
    elif case == "opset":
        save_checkpoint(ckpt, random_model(tiny_config()).state_dict(), tiny_config())
        args += ["--opset", "11"]
        expect = "--opset 11 is not supported (choose 18..23)"
    else:
        expect = f"{ckpt}: checkpoint not found"
    code, _, err = run_cli(args)
    assert code == 2
    assert expect in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "model_onnx").exists()


def test_weights_that_do_not_fit_give_one_error_through_export_and_eval(tmp_path, tiny_config, random_model):
    from gaussianbev.export.onnx_export import export_checkpoint
    from gaussianbev.training.checkpoint import CheckpointError, load_model
    from gaussianbev.training.evaluate import evaluate_checkpoint

    ckpt = tmp_path / "model.pt"
    state = random_model(tiny_config()).state_dict()
    state.pop(next(iter(state)))
    save_checkpoint(ckpt, state, tiny_config())
    messages = []
    for load in (lambda: export_checkpoint(ckpt), lambda: evaluate_checkpoint(ckpt, tmp_path / "no-data", device="cpu"),
                 lambda: load_model(str(ckpt))):
        with pytest.raises(CheckpointError) as e:
            load()
        messages.append(str(e.value))
    assert messages[0].startswith(f"{ckpt}: weights do not fit the model its config describes (")
    assert len(messages[0].splitlines()) == 1
    assert messages == [messages[0]] * 3
    assert not (tmp_path / "model_onnx").exists()


def test_parity_matches_outputs_by_name_and_graph_names_are_checked():
    class Sess:
        def __init__(self, inputs, outputs):
            self.i, self.o = inputs, outputs

        def get_inputs(self):
            return [type("V", (), {"name": n}) for n in self.i]

        def get_outputs(self):
            return [type("V", (), {"name": n}) for n in self.o]

    a, b = np.zeros((2, 3), np.float32), np.ones((2, 3), np.float32)
    ref = {"x": torch.from_numpy(a), "y": torch.from_numpy(b)}
    assert onnx_export._max_diffs({"y": b, "x": a}, ref, ("x", "y"))["y"]["max_abs_diff"] == 0.0
    assert onnx_export._max_diffs({"x": b, "y": a}, ref, ("x", "y"))["x"]["max_abs_diff"] == 1.0
    with pytest.raises(ExportError, match="output 'y' is missing from the ONNX Runtime outputs"):
        onnx_export._max_diffs({"x": a}, ref, ("x", "y"))
    onnx_export._check_graph_names("head.onnx", Sess(["bev"], ["seg", "center", "offset"]), ("bev",),
                                   ("seg", "center", "offset"))
    with pytest.raises(ExportError, match=r"^head\.onnx: the exported graph's outputs are "
                                          r"\['seg', 'offset', 'center'\], "
                                          r"the runtime expects \['seg', 'center', 'offset'\]$"):
        onnx_export._check_graph_names("head.onnx", Sess(["bev"], ["seg", "offset", "center"]), ("bev",),
                                       ("seg", "center", "offset"))


def test_export_default_out_is_beside_the_checkpoint_unless_that_is_inside_a_package(tmp_path, monkeypatch, exported,
                                                                                     run_cli):
    """`gbev export --ckpt runtime/default_model/model.pt` wrote into the shipped model's folder
    (site-packages in an install); it goes to the current directory, a run's checkpoint still gets its dir beside."""
    import shutil

    import gaussianbev.runtime
    from gaussianbev.cli.export_cmd import default_out

    shipped = Path(gaussianbev.runtime.__file__).parent / "default_model" / "model.pt"
    assert default_out(shipped) == Path("model_onnx")
    assert default_out(tmp_path / "site-packages" / "x" / "m.pt") == Path("m_onnx")
    assert default_out(tmp_path / "runs" / "tiny" / "best.pt") == tmp_path / "runs" / "tiny" / "best_onnx"
    pkg = tmp_path / "venv" / "lib" / "site-packages" / "gaussianbev" / "runtime" / "default_model"
    pkg.mkdir(parents=True)
    shutil.copy(exported.ckpt, pkg / "model.pt")
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    code, out, err = run_cli(["export", "--ckpt", pkg / "model.pt", "--no-single-graph"])
    assert code == 0, err
    assert out.startswith("wrote model_onnx ")
    assert read_manifest(work / "model_onnx").files and [p.name for p in pkg.iterdir()] == ["model.pt"]
