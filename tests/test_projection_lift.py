"""The Simple-BEV projection lift (`ModelConfig.lift = "projection"`): geometry against the camera model,
camera averaging with unseen cameras contributing nothing, gradients, and the CLI (train, export refusal)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
from typer.testing import CliRunner

from gaussianbev.cli.main import app
from gaussianbev.config import ModelConfig, get_preset
from gaussianbev.data.synth.rig import CameraSpec, make_camera
from gaussianbev.nn.losses import GaussianBeVLoss
from gaussianbev.nn.model import GaussianBeV, ProjectionBeV, build_model
from gaussianbev.nn.projection_lift import ProjectionLift, height_levels, project_points, voxel_centers
from gaussianbev.runtime.geometry import transforms as geo
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.geometry.feature_grid import FEATURE_STRIDE

sys.path.insert(0, str(Path(__file__).parent))
from test_data import write_toy_scene
from test_model import rig

torch.set_num_threads(1)
H, W = 32, 64  # network input; 4 x 8 feature map
GRID = BevGrid(-8.0, 8.0, -8.0, 8.0, 1.0)  # 16 x 16 cells


def _camera(yaw_deg: float, hfov_deg: float = 90.0, pitch_deg: float = 5.0, t=(1.0, 0.2, 1.5)):
    cam = make_camera(CameraSpec("cam", t, yaw_deg, hfov_deg, pitch_deg), W, H)
    return cam, torch.tensor(cam.K, dtype=torch.float32), torch.tensor(cam.cam2ego, dtype=torch.float32)


def _coordinate_features(n: int = 1) -> torch.Tensor:
    """(n, 2, H_F, W_F): channel 0 = the feature column index, channel 1 = the feature row index."""
    h_f, w_f = H // FEATURE_STRIDE, W // FEATURE_STRIDE
    rows, cols = torch.meshgrid(torch.arange(h_f, dtype=torch.float32), torch.arange(w_f, dtype=torch.float32),
                                indexing="ij")
    return torch.stack([cols, rows])[None].expand(n, 2, h_f, w_f).contiguous()


def test_voxel_centers_follow_the_bev_layout_and_height_levels():
    z = height_levels(-1.0, 3.0, 8)
    np.testing.assert_allclose(z, [-0.75, -0.25, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75])
    v = voxel_centers(GRID, z)
    assert v.shape == (8, 16, 16, 3)
    xs, ys = GRID.cell_centers()
    torch.testing.assert_close(v[3, 2, 5], torch.tensor([xs[2], ys[5], z[3]], dtype=torch.float32))
    assert v[0, 0, 0, 0] == 7.5 and v[0, 0, 0, 1] == 7.5  # row 0 forward (+x), column 0 left (+y)
    assert v[0, 1, 0, 0] < v[0, 0, 0, 0] and v[0, 0, 1, 1] < v[0, 0, 0, 1]
    with pytest.raises(ValueError, match="lift_z_levels"):
        height_levels(1.0, 1.0, 4)


def test_voxels_project_where_the_camera_model_says_and_sample_the_right_feature():
    cam, k, cam2ego = _camera(yaw_deg=20.0)
    pts = np.array([[10.0, 4.0, 0.5], [6.0, -1.0, 0.0], [20.0, 7.0, 2.0], [4.0, 2.5, -0.5], [10.0, -9.0, 0.5]])
    # by hand: K (R^T (p - t)), divided by depth
    r, t = cam.cam2ego[:3, :3], cam.cam2ego[:3, 3]
    p_cam = (pts - t) @ r  # rows of R^T (p - t)
    uvw = p_cam @ cam.K.T
    expect = uvw[:, :2] / uvw[:, 2:]
    ref_uv, ref_z = geo.project_points(cam.K, geo.invert_pose(cam.cam2ego), pts)  # the project's camera model
    np.testing.assert_allclose(expect, ref_uv, atol=1e-9)
    uv, visible = project_points(torch.tensor(pts, dtype=torch.float32), k[None], cam2ego[None], (H, W))
    np.testing.assert_allclose(uv[0].numpy(), expect, atol=1e-4, rtol=0)
    inside = (ref_z > 0.1) & (expect[:, 0] >= 0) & (expect[:, 0] < W) & (expect[:, 1] >= 0) & (expect[:, 1] < H)
    assert inside[:2].all() and not inside.all()  # both kinds of point are exercised
    np.testing.assert_array_equal(visible[0].numpy(), inside)
    # behind the camera: never seen, even where the division would land inside the image
    behind = torch.tensor(np.array([2 * t - pts[0]]), dtype=torch.float32)  # p_cam -> -p_cam: the same pixel
    assert not project_points(behind, k[None], cam2ego[None], (H, W))[1].any()

    # Sampling: a feature map that encodes its own coordinates returns f = (p - 4) / 8 at every voxel
    # whose projection lies between feature centres (bilinear is exact on a linear map) and the edge
    # feature in the half-pixel margin (border padding); voxels the camera does not see get 0.
    lift = ProjectionLift(GRID, height_levels(-1.0, 3.0, 4), 2, 4)
    vol = lift.volume(_coordinate_features()[None], k[None, None], cam2ego[None, None], (H, W))[0]  # (2, Z, H, W)
    v = lift.voxels.double().numpy()
    vc = (v - t) @ r @ cam.K.T
    vz = ((v - t) @ r)[:, 2]
    pix = vc[:, :2] / vc[:, 2:]
    seen = (vz > 0.1) & (pix[:, 0] >= 0) & (pix[:, 0] < W) & (pix[:, 1] >= 0) & (pix[:, 1] < H)
    assert 50 < seen.sum() < len(seen)
    h_f, w_f = H // FEATURE_STRIDE, W // FEATURE_STRIDE
    f = np.clip((pix - 4) / 8, 0, [w_f - 1, h_f - 1])
    got = vol.reshape(2, -1).T.numpy()
    np.testing.assert_allclose(got[seen], f[seen], atol=2e-4, rtol=0)
    assert (got[~seen] == 0).all()
    interior = seen & (f[:, 0] > 0) & (f[:, 0] < w_f - 1) & (f[:, 1] > 0) & (f[:, 1] < h_f - 1)
    assert interior.sum() > 20 and np.ptp(f[interior, 0]) > 2  # real interpolation, not the clamp


def test_cameras_that_do_not_see_a_voxel_contribute_nothing():
    _, k0, t0 = _camera(yaw_deg=0.0, pitch_deg=0.0, t=(0.0, 0.0, 1.5))
    _, k1, t1 = _camera(yaw_deg=180.0, pitch_deg=0.0, t=(0.0, 0.0, 1.5))
    k, cam2ego = torch.stack([k0, k1])[None], torch.stack([t0, t1])[None]
    lift = ProjectionLift(GRID, height_levels(-1.0, 3.0, 2), 3, 4)
    _, vis = project_points(lift.voxels, k[0], cam2ego[0], (H, W))
    front, back = vis[0] & ~vis[1], vis[1] & ~vis[0]
    none = ~vis[0] & ~vis[1]
    assert front.sum() > 20 and back.sum() > 20 and none.sum() > 20 and not (vis[0] & vis[1]).any()
    g = torch.Generator().manual_seed(0)
    f0 = torch.rand(3, H // 8, W // 8, generator=g) + 1.0  # all positive: any averaging shows
    f1 = torch.rand(3, H // 8, W // 8, generator=g) + 5.0
    both = lift.volume(torch.stack([f0, f1])[None], k, cam2ego, (H, W)).reshape(3, -1)
    alone = lift.volume(f0[None, None], k[:, :1], cam2ego[:, :1], (H, W)).reshape(3, -1)
    assert torch.equal(both[:, front], alone[:, front])  # exactly the forward camera's sample
    assert (both[:, front] < 2.0).all() and (both[:, back] > 5.0).all()
    assert torch.equal(both[:, none], torch.zeros_like(both[:, none]))
    other = lift.volume(torch.stack([f0, -100 * f1])[None], k, cam2ego, (H, W)).reshape(3, -1)
    assert torch.equal(other[:, front], both[:, front]) and torch.equal(other[:, none], both[:, none])
    # two cameras that both see a voxel: the mean of their samples
    twin = lift.volume(torch.stack([f0, f1])[None], torch.stack([k0, k0])[None], torch.stack([t0, t0])[None], (H, W))
    torch.testing.assert_close(twin.reshape(3, -1)[:, front], 0.5 * (alone[:, front] + lift.volume(
        f1[None, None], k[:, :1], cam2ego[:, :1], (H, W)).reshape(3, -1)[:, front]))


def _six_camera_rig(b: int, n: int = 6):
    return rig(b, n, pitch=0.1)


def test_the_sparse_lift_equals_grid_sample_values_and_gradients():
    """The sampling matrix against torch's bilinear sampler (align_corners, border padding), camera-averaged
    by hand: every voxel of a 6-camera rig, two samples, and the gradient reaching the feature maps."""
    import torch.nn.functional as F

    b, n, c = 2, 6, 5
    k, t = _six_camera_rig(b, n)
    lift = ProjectionLift(GRID, height_levels(-1.0, 3.0, 3), c, 4)
    feats = torch.randn(b, n, c, H // 8, W // 8, generator=torch.Generator().manual_seed(3), requires_grad=True)
    uv, vis = project_points(lift.voxels, k.flatten(0, 1), t.flatten(0, 1), (H, W))
    assert vis.any(0).float().mean() > 0.5 and (vis.sum(0) >= 2).any()  # seen, some voxels by two cameras
    f = (uv - 4) / 8
    norm = torch.stack([2 * f[..., 0] / (W // 8 - 1) - 1, 2 * f[..., 1] / (H // 8 - 1) - 1], -1)
    s = F.grid_sample(feats.flatten(0, 1), norm[:, None], mode="bilinear", padding_mode="border",
                      align_corners=True)[:, :, 0] * vis[:, None]  # (B*N, C, P)
    ref = s.reshape(b, n, c, -1).sum(1) / vis.reshape(b, n, -1).sum(1).clamp_min(1)[:, None]
    got = lift.volume(feats, k, t, (H, W))
    assert got.shape == (b, c, 3, *GRID.shape)
    torch.testing.assert_close(got.reshape(b, c, -1), ref, atol=1e-5, rtol=1e-5)
    g = torch.randn(got.shape, generator=torch.Generator().manual_seed(4))
    grad_ref, = torch.autograd.grad(ref, feats, g.reshape(b, c, -1))
    grad_got, = torch.autograd.grad(got, feats, g)
    assert grad_ref.abs().sum() > 0
    torch.testing.assert_close(grad_got, grad_ref, atol=1e-5, rtol=1e-5)


def test_config_lift_choices_and_loss_depth_rule(tiny_config):
    cfg = tiny_config().with_(lift="projection")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert ModelConfig.from_dict({k: v for k, v in cfg.to_dict().items()
                                  if not k.startswith("lift")}).lift == "gaussian"
    with pytest.raises(ValueError, match=r"unknown lift 'nope' \(choose from gaussian, projection\)"):
        cfg.with_(lift="nope")
    assert cfg.depth_supervision  # the preset's; the loss turns it off for the projection lift
    assert not GaussianBeVLoss.from_config(cfg).depth_supervision
    assert GaussianBeVLoss.from_config(cfg.with_(lift="gaussian")).depth_supervision
    assert isinstance(build_model(cfg.with_(lift="gaussian")), GaussianBeV)


def test_projection_model_outputs_and_gradients(tiny_config):
    torch.manual_seed(0)
    cfg = tiny_config().with_(lift="projection")
    model = build_model(cfg)
    assert isinstance(model, ProjectionBeV)
    b, n = 2, 6
    k, t = _six_camera_rig(b, n)
    out = model(torch.randn(b, n, 3, H, W), k, t)
    hb, wb = cfg.bev.shape
    assert {key: tuple(v.shape) for key, v in out.items()} == {
        "seg": (b, 4, hb, wb), "center": (b, 1, hb, wb), "offset": (b, 2, hb, wb), "bev": (b, cfg.embed_dim, hb, wb),
        "early_seg": (b, 4, hb, wb), "early_center": (b, 1, hb, wb), "early_offset": (b, 2, hb, wb)}
    masks = (torch.rand(b, 4, hb, wb) > 0.7).float()
    batch = {"masks": masks, "valid": torch.ones(b, 4, hb, wb), "center": torch.rand(b, 1, hb, wb),
             "offset": torch.randn(b, 2, hb, wb), "has_instance": torch.ones(b),
             "depth": torch.rand(b, n, H // 8, W // 8)}
    loss, logs = GaussianBeVLoss.from_config(cfg)(out, batch)
    assert "depth" not in logs and math.isfinite(logs["total"])
    loss.backward()
    first_conv = next(m for m in model.backbone.modules() if isinstance(m, torch.nn.Conv2d))
    for name, grad in (("backbone conv", first_conv.weight.grad),
                       ("height collapse", model.lift.collapse[0].weight.grad)):
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name
    # bfloat16 autocast: the geometry and the sampling stay float32, the outputs finite
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        vol = model.lift.volume(model.image_features(torch.randn(n, 3, H, W)).reshape(1, n, -1, H // 8, W // 8),
                                k[:1], t[:1], (H, W))
        out16 = model(torch.randn(1, n, 3, H, W), k[:1], t[:1])
    assert vol.dtype == torch.float32 and all(torch.isfinite(v.float()).all() for v in out16.values())


@pytest.fixture(scope="module")
def projection_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("projection-lift")
    data = write_toy_scene(root / "train", frames=2, seed=0)  # 4 cameras, 96x48 images
    run = root / "run"
    res = CliRunner().invoke(app, ["train", "--data", data, "--out", run, "--lift", "projection", "--steps", 2,
                                   "--batch-size", 1, "--input-size", "48x96", "--bev-range", 6, "--threads", 1,
                                   "--no-progress", "--log-every", 1, "--val-every", 2])
    assert res.exit_code == 0, res.output
    return run


def test_gbev_train_lift_projection_writes_a_projection_checkpoint(projection_run):
    from gaussianbev.training.checkpoint import load_checkpoint, load_model

    cfg, _, rest = load_checkpoint(projection_run / "last.pt")
    assert cfg.lift == "projection" and rest["step"] == 2
    assert isinstance(load_model(projection_run / "last.pt").model, ProjectionBeV)
    res = CliRunner().invoke(app, ["eval", "--ckpt", projection_run / "last.pt", "--data",
                                   projection_run.parent / "train"])
    assert res.exit_code == 0 and "IoU" in res.output, res.output  # torch evaluation works as for GaussianBeV


def test_gbev_train_rejects_an_unknown_lift(run_cli, tmp_path):
    code, _, err = run_cli(["train", "--data", tmp_path, "--out", tmp_path / "run", "--lift", "nope"])
    assert code != 0 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "--lift" in err and "gaussian, projection" in err


def test_gbev_export_refuses_a_projection_checkpoint(run_cli, projection_run, tmp_path):
    for mod in ("onnx", "onnxscript", "onnxruntime"):
        pytest.importorskip(mod, reason="gbev export needs the train extra")
    code, _, err = run_cli(["export", "--ckpt", projection_run / "last.pt", "--out", tmp_path / "m"])
    assert code != 0 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "projection-lift models" in err and "last.pt" in err
    assert not (tmp_path / "m").exists()


def test_presets_default_to_the_gaussian_lift():
    assert get_preset("tiny").lift == get_preset("paper").lift == "gaussian"
