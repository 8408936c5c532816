"""Gaussian generator: quaternion ops vs the NumPy conventions, hand-computed decoding cases, heads."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
from gaussianbev.config import get_preset
from gaussianbev.nn.generator import (
    GaussianGenerator,
    GeneratorExport,
    decode_gaussians,
    ground_depth,
    inverse_3x3,
    pixel_rays,
)
from gaussianbev.nn.quaternion import (
    matrix_to_quat,
    quat_from_z_to,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
)
from gaussianbev.runtime.geometry import transforms as geo

D = torch.float64


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = geo.quat_normalize(rng.normal(size=(n, 4)))
    return geo.quat_to_matrix(q)


def edge_rotations() -> np.ndarray:
    """Rotations where w = 0 or the trace is -1: where a naive (trace-only) formula breaks."""
    mats = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)]
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    mats.append(geo.quat_to_matrix(np.r_[0.0, axis]))  # 180 degrees about a skew axis
    mats.append(geo.quat_to_matrix(np.r_[1e-4, axis] / np.linalg.norm(np.r_[1e-4, axis])))
    mats += [geo.camera_rotation(yaw, pitch) for yaw in np.linspace(-np.pi, np.pi, 7) for pitch in (0.0, 0.2)]
    return np.stack(mats)


# ---------------------------------------------------------------- quaternion ops

def test_matrix_to_quat_matches_numpy_reference():
    rng = np.random.default_rng(0)
    mats = np.concatenate([random_rotations(rng, 200), edge_rotations()])
    ours = matrix_to_quat(torch.tensor(mats, dtype=D)).numpy()
    ref = np.stack([geo.matrix_to_quat(m) for m in mats])
    # Both return w >= 0; at w = 0 the sign is a free choice, so compare up to sign there.
    sign = np.where(np.sum(ours * ref, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(ours * sign, ref, atol=1e-12)
    assert (ours[:, 0] >= 0).all()
    np.testing.assert_allclose(geo.quat_to_matrix(ours), mats, atol=1e-12)


def test_quat_multiply_and_matrix_match_numpy():
    rng = np.random.default_rng(1)
    a, b = geo.quat_normalize(rng.normal(size=(50, 4))), geo.quat_normalize(rng.normal(size=(50, 4)))
    np.testing.assert_allclose(
        quat_multiply(torch.tensor(a), torch.tensor(b)).numpy(), geo.quat_multiply(a, b), atol=1e-14
    )
    np.testing.assert_allclose(quat_to_matrix(torch.tensor(a)).numpy(), geo.quat_to_matrix(a), atol=1e-14)
    v = rng.normal(size=(50, 3))
    expect = np.einsum("nij,nj->ni", geo.quat_to_matrix(a), v)
    np.testing.assert_allclose(quat_rotate(torch.tensor(a), torch.tensor(v)).numpy(), expect, atol=1e-12)


def test_q_ray_maps_optical_axis_onto_random_rays():
    rng = np.random.default_rng(2)
    k = torch.tensor([[[200.0, 0.0, 120.0], [0.0, 190.0, 56.0], [0.0, 0.0, 1.0]]], dtype=D)
    uv = rng.uniform([0, 0], [240, 112], size=(100, 2))
    rays = torch.einsum("ij,nj->ni", inverse_3x3(k)[0], torch.tensor(np.c_[uv, np.ones(100)], dtype=D))
    q = quat_from_z_to(rays)
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=D).expand(100, 3)
    unit = rays / rays.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(quat_rotate(q, ez), unit, atol=1e-12, rtol=0)
    # shortest arc: the rotation axis is perpendicular to both the optical axis and the ray
    assert q[:, 3].abs().max() < 1e-15
    angle = 2 * torch.atan2(q[:, 1:].norm(dim=-1), q[:, 0])
    torch.testing.assert_close(angle, torch.acos(unit[:, 2]), atol=1e-9, rtol=0)


def test_inverse_3x3():
    rng = np.random.default_rng(3)
    m = rng.normal(size=(20, 3, 3)) + 3 * np.eye(3)
    np.testing.assert_allclose(inverse_3x3(torch.tensor(m)).numpy(), np.linalg.inv(m), atol=1e-12)


# ---------------------------------------------------------------- decoding, hand-computed

H_F, W_F = 3, 5
REF_FOCAL = 20.0


def decode(d, k, cam2ego, offset=None, allo=None, n=1):
    """Decode constant head outputs on an (n, H_F, W_F) feature map."""
    disp = torch.full((n, 1, H_F, W_F), d, dtype=D)
    if offset is not None:
        offset = torch.tensor(offset, dtype=D).reshape(1, 3, 1, 1).expand(n, 3, H_F, W_F)
    if allo is not None:
        allo = torch.tensor(allo, dtype=D).reshape(1, 4, 1, 1).expand(n, 4, H_F, W_F)
    ones = torch.ones((n, 1, H_F, W_F), dtype=D)
    return decode_gaussians(
        disp, offset, allo, ones.expand(n, 3, H_F, W_F), 0.5 * ones, ones.expand(n, 2, H_F, W_F),
        torch.as_tensor(k, dtype=D).expand(n, 3, 3), torch.as_tensor(cam2ego, dtype=D).expand(n, 4, 4),
        ref_focal=REF_FOCAL, disparity_eps=1e-3,
    )


# Feature pixel (row 1, column 2) has its centre at input pixel (8*2 + 4, 8*1 + 4) = (20, 12):
# make that the principal point, so this pixel looks straight down the optical axis.
F_N = 200.0
K_PP = np.array([[F_N, 0.0, 20.0], [0.0, F_N, 12.0], [0.0, 0.0, 1.0]])
PP_INDEX = 1 * W_F + 2


def test_principal_point_disparity_half_lands_on_optical_axis():
    g, z = decode(0.5, K_PP, np.eye(4))
    expect_z = F_N / REF_FOCAL  # eq. 1 with d = 0.5: (f_n / f)(2 - 1) = 10 m
    assert z.shape == (1, H_F, W_F)
    torch.testing.assert_close(z, torch.full_like(z, expect_z))
    torch.testing.assert_close(g.positions[PP_INDEX], torch.tensor([0.0, 0.0, expect_z], dtype=D))
    # the neighbour one feature pixel to the right is 8 input pixels off-axis: x = z * 8 / f_n
    torch.testing.assert_close(g.positions[PP_INDEX + 1], torch.tensor([expect_z * 8 / F_N, 0.0, expect_z], dtype=D))


def test_principal_point_lands_on_right_ego_point_for_rotated_camera():
    # Camera looking left (yaw = +90 deg, level), 1.5 m up, 1 m forward: its optical axis is ego +y.
    cam2ego = geo.pose_matrix([1.0, 0.0, 1.5], geo.matrix_to_quat(geo.camera_rotation(math.pi / 2)))
    g, _ = decode(0.5, K_PP, cam2ego)
    torch.testing.assert_close(g.positions[PP_INDEX], torch.tensor([1.0, 10.0, 1.5], dtype=D))
    # Same camera tilted down by 30 deg: the axis hits the point 10 m along (0, cos 30, -sin 30).
    cam2ego = geo.pose_matrix([1.0, 0.0, 1.5], geo.matrix_to_quat(geo.camera_rotation(math.pi / 2, math.pi / 6)))
    g, _ = decode(0.5, K_PP, cam2ego)
    expect = torch.tensor([1.0, 10.0 * math.cos(math.pi / 6), 1.5 - 10.0 * math.sin(math.pi / 6)], dtype=D)
    torch.testing.assert_close(g.positions[PP_INDEX], expect)


def test_every_centre_reprojects_onto_its_pixel_with_decoded_depth():
    k = np.array([[150.0, 0.0, 19.0], [0.0, 160.0, 11.5], [0.0, 0.0, 1.0]])
    cam2ego = geo.pose_matrix([0.5, -0.3, 1.6], geo.matrix_to_quat(geo.camera_rotation(-2.0, 0.1)))
    g, z = decode(0.3, k, cam2ego)
    uv, depth = geo.project_points(k, geo.invert_pose(cam2ego), g.positions.numpy())
    rows, cols = np.meshgrid(np.arange(H_F), np.arange(W_F), indexing="ij")
    np.testing.assert_allclose(uv, np.c_[8 * cols.ravel() + 4, 8 * rows.ravel() + 4], atol=1e-9)
    np.testing.assert_allclose(depth, z.numpy().ravel(), atol=1e-12)
    np.testing.assert_allclose(depth, (155.0 / REF_FOCAL) * (1 / 0.3 - 1), atol=1e-12)  # f_n = mean(fx, fy)


def test_true_depth_probe_replaces_the_decoded_depth_where_known():
    ones = torch.ones((1, 1, H_F, W_F), dtype=D)
    truth = torch.zeros((1, H_F, W_F), dtype=D)
    truth[0, 1, 2], truth[0, 0, 0] = 7.5, 23.0  # 0 = unknown: the decoded depth stays
    args = (torch.full((1, 1, H_F, W_F), 0.5, dtype=D), None, None, ones.expand(1, 3, H_F, W_F), 0.5 * ones,
            ones.expand(1, 2, H_F, W_F), torch.as_tensor(K_PP, dtype=D)[None], torch.eye(4, dtype=D)[None])
    g, z = decode_gaussians(*args, ref_focal=REF_FOCAL, disparity_eps=1e-3, true_depth=truth)
    expect = torch.full_like(z, F_N / REF_FOCAL)
    expect[0, 1, 2], expect[0, 0, 0] = 7.5, 23.0
    torch.testing.assert_close(z, expect)
    torch.testing.assert_close(g.positions[PP_INDEX], torch.tensor([0.0, 0.0, 7.5], dtype=D))  # on its ray


def test_offset_is_added_in_camera_frame_before_the_pose():
    cam2ego = geo.pose_matrix([1.0, 2.0, 1.5], geo.matrix_to_quat(geo.camera_rotation(0.7, 0.2)))
    g0, _ = decode(0.5, K_PP, cam2ego)
    g1, _ = decode(0.5, K_PP, cam2ego, offset=[0.3, -0.2, 1.0])  # eq. 3 then eq. 4
    delta = cam2ego[:3, :3] @ np.array([0.3, -0.2, 1.0])
    np.testing.assert_allclose((g1.positions - g0.positions).numpy(), np.tile(delta, (H_F * W_F, 1)), atol=1e-12)


def test_extreme_disparities_stay_finite():
    for d in (0.0, 1.0):
        g, z = decode(d, K_PP, np.eye(4))
        assert torch.isfinite(g.positions).all() and torch.isfinite(z).all()
    _, z_far = decode(0.0, K_PP, np.eye(4))
    torch.testing.assert_close(z_far.max(), torch.tensor(10.0 * (1 / 1e-3 - 1), dtype=D))
    _, z_near = decode(1.0, K_PP, np.eye(4))
    assert 0 < z_near.min() < 0.011


def test_world_rotation_of_a_ray_aligned_box():
    """A box whose local z axis lies along the optical ray (q_a = identity) stays along the ray in the
    ego frame; with an allocentric rotation q_a, R(q_w) = R_cam2ego R(q_ray) R(q_a) (eqs. 5-6)."""
    k = np.array([[150.0, 0.0, 19.0], [0.0, 160.0, 11.5], [0.0, 0.0, 1.0]])
    rot = geo.camera_rotation(2.5, 0.15)
    cam2ego = geo.pose_matrix([0.0, 0.0, 1.5], geo.matrix_to_quat(rot))
    g, _ = decode(0.5, k, cam2ego)  # no rotation head: q_a = identity
    rays = pixel_rays(torch.tensor(k)[None], H_F, W_F).reshape(-1, 3).numpy()
    ray_ego = rays @ rot.T
    ray_ego /= np.linalg.norm(ray_ego, axis=-1, keepdims=True)
    r_w = geo.quat_to_matrix(g.rotations.numpy())
    np.testing.assert_allclose(r_w[:, :, 2], ray_ego, atol=1e-12)  # the box's z axis follows the ray
    # the ray's ego direction also points from the camera centre to the gaussian
    to_g = g.positions.numpy() - cam2ego[:3, 3]
    np.testing.assert_allclose(to_g / np.linalg.norm(to_g, axis=-1, keepdims=True), ray_ego, atol=1e-12)

    q_a = geo.quat_normalize(np.array([0.9, 0.1, -0.3, 0.2]))
    g_a, _ = decode(0.5, k, cam2ego, allo=q_a)
    q_ray = quat_from_z_to(torch.tensor(rays)).numpy()
    expect = rot[None] @ geo.quat_to_matrix(q_ray) @ geo.quat_to_matrix(q_a)[None]
    np.testing.assert_allclose(geo.quat_to_matrix(g_a.rotations.numpy()), expect, atol=1e-12)
    np.testing.assert_allclose(g_a.rotations.norm(dim=-1).numpy(), 1.0, atol=1e-12)
    # the gaussian's full box (its 8 corners) maps as R(q_w) applied to the local corners
    corners = np.array(np.meshgrid([-1, 1], [-2, 2], [-0.5, 0.5], indexing="ij")).reshape(3, -1).T
    m = 7
    ours = quat_rotate(g_a.rotations[m].expand(8, 4), torch.tensor(corners, dtype=D)).numpy()
    np.testing.assert_allclose(ours, corners @ expect[m].T, atol=1e-12)


# ---------------------------------------------------------------- the generator module

def small_rig(n: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    f = 0.75 * w
    k = torch.tensor([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]]).expand(n, 3, 3).contiguous()
    t = torch.stack([
        torch.tensor(geo.pose_matrix([1.0, 0.0, 1.5], geo.matrix_to_quat(geo.camera_rotation(2 * math.pi * i / n))),
                     dtype=torch.float32)
        for i in range(n)
    ])
    return k, t


def test_generator_shapes_order_and_initial_state():
    torch.manual_seed(0)
    cfg = get_preset("tiny").with_(offset_head=False)
    gen = GaussianGenerator(cfg).eval()
    n, h, w = 2, 32, 48
    k, t = small_rig(n, h, w)
    with torch.no_grad():
        g, z = gen(torch.randn(n, 3, h, w), k, t)
    hf, wf = h // 8, w // 8
    m = n * hf * wf
    assert [tuple(x.shape) for x in g] == [(m, 3), (m, 3), (m, 4), (m, 1), (m, cfg.embed_dim)]
    assert z.shape == (n, hf, wf)
    # (camera, row, column) order: gaussian n*H*W + r*W + c reprojects onto feature pixel (r, c) of camera n
    for cam in range(n):
        uv, depth = geo.project_points(k[cam].double().numpy(), geo.invert_pose(t[cam].double().numpy()),
                                       g.positions[cam * hf * wf:(cam + 1) * hf * wf].double().numpy())
        rows, cols = np.meshgrid(np.arange(hf), np.arange(wf), indexing="ij")
        np.testing.assert_allclose(uv, np.c_[8 * cols.ravel() + 4, 8 * rows.ravel() + 4], atol=1e-3)
        np.testing.assert_allclose(depth, z[cam].numpy().ravel(), rtol=1e-5)
    # initial biases: opacity ~ 0.5, scales ~ scale_init, near-identity allocentric rotation
    assert abs(g.opacities.mean().item() - 0.5) < 0.1
    assert abs(g.scales.mean().item() - cfg.scale_init) < 0.1
    torch.testing.assert_close(g.rotations.norm(dim=-1), torch.ones(m))
    f_n = k[0, 0, 0].item()
    assert 0.3 < z.median().item() / (f_n / cfg.ref_focal) < 3.0  # d ~ 0.5 -> z ~ f_n / f


def test_ablations_remove_heads_and_their_parameters():
    cfg = get_preset("tiny")
    full = GaussianGenerator(cfg)
    bare = GaussianGenerator(cfg.with_(rotation_head=False, offset_head=False))
    assert bare.rotation_head is None and bare.offset_head is None
    names = {n for n, _ in bare.named_parameters()}
    assert not any(n.startswith(("rotation_head", "offset_head")) for n in names)
    diff = sum(p.numel() for p in full.parameters()) - sum(p.numel() for p in bare.parameters())
    expect = (sum(p.numel() for p in full.rotation_head.parameters())
              + sum(p.numel() for p in full.offset_head.parameters()))
    assert diff == expect > 0
    # identity allocentric rotation: q_w = q_R q_ray, so the gaussians' z axes follow their rays
    bare.eval()
    k, t = small_rig(2, 32, 48)
    with torch.no_grad():
        g, _ = bare(torch.randn(2, 3, 32, 48), k, t)
    rays = pixel_rays(k.double(), 4, 6).reshape(2, -1, 3)
    ray_ego = torch.einsum("nij,nmj->nmi", t[:, :3, :3].double(), rays).reshape(-1, 3)
    ray_ego = ray_ego / ray_ego.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(quat_to_matrix(g.rotations.double())[:, :, 2], ray_ego, atol=1e-5, rtol=0)


def test_gradients_reach_every_head_and_the_backbone():
    torch.manual_seed(0)
    gen = GaussianGenerator(get_preset("tiny"))
    k, t = small_rig(2, 32, 48)
    g, z = gen(torch.randn(2, 3, 32, 48), k, t)
    loss = sum((x * torch.randn_like(x)).sum() for x in g) + z.mean()
    loss.backward()
    for name in ("disparity_head", "offset_head", "rotation_head", "scale_head", "opacity_head", "embedding_head",
                 "backbone", "neck"):
        grads = [p.grad for n, p in gen.named_parameters() if n.startswith(name)]
        assert grads and all(gr is not None and torch.isfinite(gr).all() for gr in grads), name
        assert sum(gr.abs().sum().item() for gr in grads) > 0, name


@pytest.mark.parametrize("levers", [{}, {"depth_init": "ground", "scale_mode": "pixel", "gaussians_per_pixel": 3}])
def test_generator_exports_to_onnx_with_runtime_parity(tmp_path, levers):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    gen = GaussianGenerator(get_preset("tiny").with_(**levers)).eval()
    wrapper = GeneratorExport(gen).eval()
    k, t = small_rig(2, 32, 48)
    x = torch.randn(2, 3, 32, 48)
    path = tmp_path / "generator.onnx"
    cams = torch.export.Dim("cams", min=1, max=12)
    torch.onnx.export(wrapper, (x, k, t), str(path), dynamo=True,
                      dynamic_shapes=({0: cams}, {0: cams}, {0: cams}), verbose=False)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    # a different camera count and rig than at export time: calibration is an input, not a constant
    k3, t3 = small_rig(3, 32, 48)
    k3 = k3.clone()
    k3[:, 0, 0] *= 1.3
    x3 = torch.randn(3, 3, 32, 48)
    outs = sess.run(None, {i.name: v.numpy() for i, v in zip(sess.get_inputs(), (x3, k3, t3))})
    with torch.no_grad():
        ref = wrapper(x3, k3, t3)
    assert len(outs) == 5
    for o, r in zip(outs, ref):
        np.testing.assert_allclose(o, r.numpy(), atol=2e-4, rtol=1e-4)


# ------------------------------------------------------- the lift's levers (ModelConfig.depth_init, scale_mode)

def _zero_output(head) -> None:
    """The head's last conv outputs exactly 0: the prior alone decides."""
    with torch.no_grad():
        head[-1].weight.zero_()
        head[-1].bias.zero_()


def test_ground_depth_puts_each_ray_on_the_ground_plane():
    k, t = small_rig(3, 32, 48)
    k, t = k.double(), t.double()
    z0 = ground_depth(k, t, 4, 6, z_max=30.0)
    rays = pixel_rays(k, 4, 6)
    p_ego = torch.einsum("nij,nhwj->nhwi", t[:, :3, :3], z0[..., None] * rays) + t[:, None, None, :3, 3]
    # pitch-0 cameras at 1.5 m: rows below the principal point (v > 16) look down and meet z = 0
    below = rays[..., 1] > 0
    assert below.any() and (~below).any()
    hit = below & (z0 < 30.0)
    torch.testing.assert_close(p_ego[..., 2][hit], torch.zeros_like(p_ego[..., 2][hit]), atol=1e-9, rtol=0)
    # hand-computed: row 3 (v = 28) is 12 px below the centre with f = 36, so the ray drops 1/3 per metre
    torch.testing.assert_close(z0[:, 3], torch.full_like(z0[:, 3], 1.5 * 36.0 / 12.0))
    # at or above the horizon: the far clamp
    torch.testing.assert_close(z0[~below], torch.full_like(z0[~below], 30.0))


@pytest.mark.parametrize("mode", ["constant", "ground"])
def test_depth_init_starts_where_the_config_says(mode):
    torch.manual_seed(0)
    cfg = get_preset("tiny").with_(depth_init=mode)
    gen = GaussianGenerator(cfg).eval()
    _zero_output(gen.disparity_head)
    k, t = small_rig(2, 32, 48)
    with torch.no_grad():
        _, z = gen(torch.randn(2, 3, 32, 48), k, t)
    if mode == "ground":  # grid +-25 m: the far clamp is its corner, 25 * sqrt(2) m
        expect = ground_depth(k, t, 4, 6, z_max=25.0 * math.sqrt(2))
    else:  # eq. 1 at d = 0.5
        expect = torch.full_like(z, k[0, 0, 0].item() / cfg.ref_focal)
    torch.testing.assert_close(z, expect, rtol=1e-5, atol=1e-5)


def test_pixel_scales_are_a_bounded_multiple_of_the_pixel_footprint():
    torch.manual_seed(0)
    cfg = get_preset("tiny").with_(depth_init="ground", scale_mode="pixel", scale_pixel_range=(0.5, 3.0))
    gen = GaussianGenerator(cfg).eval()
    k, t = small_rig(2, 32, 48)
    x = torch.randn(2, 3, 32, 48)
    footprint = lambda z: (z * 8 / k[0, 0, 0]).reshape(-1, 1)  # noqa: E731
    _zero_output(gen.scale_head)
    with torch.no_grad():
        gen.scale_head[-1].bias.fill_(math.log(0.2 / 0.8))  # sigmoid 0.2 -> 0.5 + 2.5 * 0.2 = 1 footprint
        g, z = gen(x, k, t)
    torch.testing.assert_close(g.scales, footprint(z).expand(-1, 3), rtol=1e-5, atol=1e-6)
    with torch.no_grad():  # any head output stays within the range
        gen.scale_head[-1].bias.copy_(torch.tensor([-50.0, 0.0, 50.0]))
        g, z = gen(x, k, t)
    ratio = g.scales / footprint(z)
    torch.testing.assert_close(ratio[:, 0], torch.full_like(ratio[:, 0], 0.5))
    torch.testing.assert_close(ratio[:, 1], torch.full_like(ratio[:, 1], 1.75))
    torch.testing.assert_close(ratio[:, 2], torch.full_like(ratio[:, 2], 3.0))
    # the fresh head starts at one footprint
    fresh = GaussianGenerator(cfg).eval()
    with torch.no_grad():
        g, z = fresh(x, k, t)
    assert 0.8 < (g.scales / footprint(z)).median().item() < 1.25


def test_lever_settings_round_trip_and_bad_values_are_refused():
    from gaussianbev.config import ModelConfig
    cfg = get_preset("tiny").with_(depth_init="ground", scale_mode="pixel", scale_pixel_range=(0.5, 2.0))
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("depth_init", "scale_mode", "scale_pixel_range")}
    assert ModelConfig.from_dict(old).depth_init == "constant"  # a checkpoint from before: the paper's model
    for bad, match in (({"depth_init": "lidar"}, "unknown depth_init"), ({"scale_mode": "big"}, "unknown scale_mode"),
                       ({"scale_pixel_range": (2.0, 1.0)}, "scale_pixel_range")):
        with pytest.raises(ValueError, match=match):
            cfg.with_(**bad)


@pytest.mark.parametrize("depth_init", ["constant", "ground"])
def test_k_gaussians_per_pixel_lie_on_the_pixel_ray_spread_in_depth(depth_init):
    torch.manual_seed(0)
    kk = 3
    cfg = get_preset("tiny").with_(offset_head=False, depth_init=depth_init, gaussians_per_pixel=kk, depth_spread=0.4)
    gen = GaussianGenerator(cfg).eval()
    _zero_output(gen.disparity_head)
    with torch.no_grad():  # the spread alone: the start biases of the K disparities
        gen.disparity_head[-1].bias.copy_(torch.tensor([0.4, 0.0, -0.4]))
        _zero_output(gen.opacity_head)  # equal opacities: the pixel's depth is the plain geometric mean
    n, h, w = 2, 32, 48
    k, t = small_rig(n, h, w)
    with torch.no_grad():
        g, z = gen(torch.randn(n, 3, h, w), k, t)
    hf, wf = h // 8, w // 8
    assert [tuple(x.shape) for x in g] == [(n * kk * hf * wf, 3), (n * kk * hf * wf, 3), (n * kk * hf * wf, 4),
                                           (n * kk * hf * wf, 1), (n * kk * hf * wf, cfg.embed_dim)]
    assert z.shape == (n, hf, wf)
    pos = g.positions.reshape(n, kk, hf * wf, 3)
    feats = g.features.reshape(n, kk, hf * wf, -1)
    depths = []
    for cam in range(n):
        for j in range(kk):  # (camera, k, row, column) order: every one of the K reprojects onto its own pixel
            uv, d = geo.project_points(k[cam].double().numpy(), geo.invert_pose(t[cam].double().numpy()),
                                       pos[cam, j].double().numpy())
            rows, cols = np.meshgrid(np.arange(hf), np.arange(wf), indexing="ij")
            np.testing.assert_allclose(uv, np.c_[8 * cols.ravel() + 4, 8 * rows.ravel() + 4], atol=1e-3)
            depths.append(d)
        torch.testing.assert_close(feats[cam, 1], feats[cam, 0])  # the pixel's one feature, shared
    depths = np.asarray(depths).reshape(n, kk, -1)
    # logit shifts of +0.4, 0, -0.4 scale the start depth by e^-0.4, 1, e^0.4 (where no clamp binds)
    np.testing.assert_allclose(depths[:, 0] / depths[:, 1], np.exp(-0.4), rtol=1e-4)
    np.testing.assert_allclose(depths[:, 2] / depths[:, 1], np.exp(0.4), rtol=1e-4)
    np.testing.assert_allclose(z.reshape(n, -1).numpy(), depths[:, 1], rtol=1e-4)  # geometric mean = the middle


def test_k_gaussians_start_spread_by_depth_spread():
    cfg = get_preset("tiny").with_(gaussians_per_pixel=3, depth_spread=0.5)
    bias = GaussianGenerator(cfg).disparity_head[-1].bias.detach()
    torch.testing.assert_close(bias, torch.tensor([0.5, 0.0, -0.5]))
    with pytest.raises(ValueError, match="gaussians_per_pixel"):
        cfg.with_(gaussians_per_pixel=0)
