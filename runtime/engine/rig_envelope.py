"""The training rig envelope: which camera geometries a model saw in training, and how far a rig is outside it.

Why: the graphs take the calibration as an input, so any rig runs, but the masks lose IoU where the
geometry leaves what training saw (docs/rigs.md: a van's mount -3.2 vehicle IoU, five cameras -8.1,
120-degree lenses -14.4, 4:3 sensors -16.7). A user who moves a camera should hear it once, not
find out from the masks.

Each camera is summarised as the network sees it, after the resize / crop: mount height, yaw, pitch
and roll of its optical axis, focal length and principal-point row in network-input pixels, and the
factor its images are resized by (their resolution against training's). The
envelope (`model_card.training_rig` of a manifest, written at export from the training data's
calib.json files and the training augmentation) keeps their ranges, widened by what the augmentation
showed the model (random image scale and crop placement, the BeV rotation and flip, rig turns,
shifts, camera dropout; not focal or principal-point jitter, measured not to make those rigs
harmless). The tolerance beyond that is the re-mount docs/rigs.md measured as harmless (every camera
moved up to +-10 cm and turned up to +-3 deg: -0.5 to -1.7 vehicle IoU); everything past it was
measured to cost 3 points or more, or was not measured.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry.bev_grid import BevGrid
from ..geometry.preprocess import plan_camera, plan_resize_crop
from ..scene.scene_format import Calib

FORMAT = "gaussianbev-training-rig/1"
HEIGHT_TOL_M = 0.10  # the re-mount measured harmless (docs/rigs.md, "nuscenes6+jitter")
ANGLE_TOL_DEG = 3.0
FOCAL_TOL = 0.02  # the resize's rounding only: no focal change was measured harmless
# BeV ground no camera sees, in points of the grid beyond the training rig's: eight re-mounts of nuscenes6
# (the harmless +-10 cm / +-3 deg) cover 97.5-98.0 % of the shipped grid against nuscenes6's 97.8 %; front5
# (no rear camera) covers 88.6 % and loses 8.1 vehicle IoU, nearly all of it there (docs/rigs.md, "Coverage")
COVERAGE_TOL = 0.02


def ground_coverage(calib: Calib, input_hw: tuple[int, int], grid: BevGrid,
                    principal_row: float | None = None) -> np.ndarray:
    """(H, W) bool: BeV cells whose ground point (cell centre, z = 0) projects, in front of a camera, into
    its network input (the runtime's resize / crop under the model's `principal_row`). No model finds
    anything on ground no camera sees."""
    xs, ys = grid.cell_centers()
    x, y = np.meshgrid(xs, ys, indexing="ij")
    ground = np.stack([x, y, np.zeros_like(x), np.ones_like(x)]).reshape(4, -1)  # ego frame, homogeneous
    seen = np.zeros(ground.shape[1], dtype=bool)
    h, w = input_hw
    for cam in calib.cameras:
        k = plan_camera((cam.width, cam.height), float(cam.K[1][2]), input_hw, principal_row).adjust_k(cam.K)
        p = (np.asarray(k, np.float64) @ (np.linalg.inv(cam.cam2ego) @ ground)[:3])  # OpenCV axes: z forward
        z = p[2]
        front = z > 1e-6
        u = np.where(front, p[0] / np.where(front, z, 1.0), -1.0)
        v = np.where(front, p[1] / np.where(front, z, 1.0), -1.0)
        seen |= front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return seen.reshape(grid.shape)


def camera_summaries(calib: Calib, input_hw: tuple[int, int], scale: float = 1.0, crop_y: float = 1.0,
                     principal_row: float | None = None) -> list[dict]:
    """Per camera, what the network sees of its geometry (degrees, metres, network-input pixels, and the
    image's resize factor) under the resize / crop of `plan_resize_crop(scale, crop_y)` (training), or,
    given a model's `principal_row`, the runtime's (`plan_camera`)."""
    out = []
    for cam in calib.cameras:
        wh = (cam.width, cam.height)
        plan = (plan_resize_crop(wh, input_hw, scale=scale, crop_y=crop_y) if principal_row is None
                else plan_camera(wh, float(cam.K[1][2]), input_hw, principal_row))
        k = plan.adjust_k(cam.K)
        r = np.asarray(cam.rotation_matrix, dtype=np.float64)
        x_axis, axis = r[:, 0], r[:, 2]  # the image's right and the optical axis, in the ego frame (z up)
        out.append({
            "name": cam.name, "height_m": float(cam.translation[2]),
            "yaw_deg": math.degrees(math.atan2(axis[1], axis[0])),  # left positive
            "pitch_deg": math.degrees(math.asin(max(-1.0, min(1.0, -axis[2])))),  # down positive
            "roll_deg": math.degrees(math.asin(max(-1.0, min(1.0, -x_axis[2])))),  # right side down positive
            "focal_px": float(k[0, 0]), "cy_px": float(k[1, 2]), "resize": float(plan.scale_y),
        })
    return out


def envelope(calibs: list[Calib], input_hw: tuple[int, int], augment: dict | None = None, source: str = "",
             grid: BevGrid | None = None) -> dict:
    """The envelope of training rigs `calibs` under the training augmentation `augment` (its ranges:
    scale, crop_y, yaw_deg (BeV rotation), flip_prob, turn_deg (yaw, pitch, roll), shift_m (x, y, z),
    focal, principal, min_cameras; absent = not used); with the model's `grid`, also the least share of
    it a training rig's cameras see (`ground_coverage`, all cameras: dropout hides ground, not the truth)."""
    aug = dict(augment or {})
    scales = tuple(aug.get("scale") or (1.0, 1.0))
    crops = tuple(aug.get("crop_y") or (1.0, 1.0))
    turn = list(aug.get("turn_deg") or (0.0, 0.0, 0.0))
    shift = list(aug.get("shift_m") or (0.0, 0.0, 0.0))
    flip = float(aug.get("flip_prob") or 0.0) > 0
    cams = [c for calib in calibs for c in camera_summaries(calib, input_hw)]
    if not cams:
        raise ValueError("no training cameras")
    seen = [c for calib in calibs for s in scales for cy in crops for c in camera_summaries(calib, input_hw, s, cy)]
    counts = sorted({len(c.cameras) for c in calibs})
    yaws = {round(c["yaw_deg"], 2) for c in cams} | ({round(-c["yaw_deg"], 2) for c in cams} if flip else set())
    rolls = [c["roll_deg"] for c in cams] + ([-c["roll_deg"] for c in cams] if flip else [])

    def span(values):
        return [float(min(values)), float(max(values))]

    env = {
        "format": FORMAT, "source": source, "input_hw": list(input_hw),
        "cameras": [int(aug.get("min_cameras") or counts[0]), counts[-1]],
        "yaws_deg": sorted(((y + 180.0) % 360.0) - 180.0 for y in yaws),
        "height_m": span([c["height_m"] for c in cams]), "pitch_deg": span([c["pitch_deg"] for c in cams]),
        "roll_deg": span(rolls), "focal_px": span([c["focal_px"] for c in seen]),
        "cy_px": span([c["cy_px"] for c in seen]),
        # the row a model dir's `input.principal_row` keeps every camera's principal point on (`plan_camera`)
        "principal_row_px": float(np.median([c["cy_px"] for c in cams])),
        "resize": span([c["resize"] for c in seen]),
        "tolerance": {"height_m": HEIGHT_TOL_M + abs(shift[2]),
                      "yaw_deg": ANGLE_TOL_DEG + float(aug.get("yaw_deg") or 0.0) + abs(turn[0]),
                      "pitch_deg": ANGLE_TOL_DEG + abs(turn[1]), "roll_deg": ANGLE_TOL_DEG + abs(turn[2]),
                      # focal and principal-point jitter do not widen it: the model fine-tuned with focal +-20 %
                      # and principal point +-15 % still loses 14.7 vehicle IoU on wide4's 69 px focal length
                      # and 8.7 on lowres6's horizon row, both inside those ranges (docs/rigs.md, the ablation)
                      "focal_rel": FOCAL_TOL, "principal_rel": 0.0},
        "augment": aug,
    }
    if grid is not None:
        env["covered"] = float(min(ground_coverage(c, input_hw, grid).mean() for c in calibs))
    return env


def _yaw_gap(yaw: float, yaws: list[float]) -> float:
    return min(abs((yaw - y + 180.0) % 360.0 - 180.0) for y in yaws)


def outside(calib: Calib, input_hw: tuple[int, int], env: dict, grid: BevGrid | None = None,
            principal_row: float | None = None) -> list[str]:
    """How `calib` (under the runtime's resize / crop with the model's `principal_row`) leaves the envelope
    `env`: one phrase per kind of difference, naming the cameras (empty: inside). With the model's `grid`
    and an envelope that records its coverage, also ground of the grid no camera sees beyond what the
    training rig left unseen."""
    tol = env["tolerance"]
    cams = camera_summaries(calib, input_hw, principal_row=principal_row)
    n = len(cams)
    out = []
    lo, hi = env["cameras"]
    if not lo <= n <= hi:
        out.append(f"{n} cameras (trained on {lo if lo == hi else f'{lo}-{hi}'})")

    def names(hits: list[dict]) -> str:
        if len(hits) == n and n > 1:
            return f"all {n} cameras"
        shown = ", ".join(c["name"] for c in hits[:3])
        return shown + (f" +{len(hits) - 3} more" if len(hits) > 3 else "")

    def values(hits, key, digits, unit):
        vals = sorted({round(c[key], digits) for c in hits})
        text = f"{vals[0]:.{digits}f}" if len(vals) == 1 else f"{vals[0]:.{digits}f} to {vals[-1]:.{digits}f}"
        return text + unit

    def ranged(what: str, key: str, slack, unit: str, digits: int) -> None:
        """Cameras whose `key` lies outside [a - slack_lo, b + slack_hi], slack(c) = (slack_lo, slack_hi)."""
        a, b = env[key]
        hits = [c for c in cams if not a - slack(c)[0] <= c[key] <= b + slack(c)[1]]
        if hits:
            out.append(f"{what} {values(hits, key, digits, unit)} on {names(hits)} "
                       f"(trained {a:.{digits}f} to {b:.{digits}f}{unit})")

    def both(x: float):
        return lambda c: (x, x)

    ranged("mount height", "height_m", both(tol["height_m"]), " m", 2)
    far = [c for c in cams if _yaw_gap(c["yaw_deg"], env["yaws_deg"]) > tol["yaw_deg"]]
    if far:
        gap = max(_yaw_gap(c["yaw_deg"], env["yaws_deg"]) for c in far)
        out.append(f"yaw {values(far, 'yaw_deg', 0, ' deg')} on {names(far)}, up to {gap:.0f} deg from every "
                   f"training camera")
    ranged("pitch", "pitch_deg", both(tol["pitch_deg"]), " deg", 1)
    ranged("roll", "roll_deg", both(tol["roll_deg"]), " deg", 1)
    fa, fb = env["focal_px"]
    ranged("focal length in the network input", "focal_px",
           lambda c: (fa * tol["focal_rel"], fb * tol["focal_rel"]), " px", 0)
    # the horizon's row moves by f tan(pitch): the pitch tolerance in pixels, plus the principal-point jitter
    ranged("principal-point row in the network input", "cy_px",
           lambda c: (c["focal_px"] * math.tan(math.radians(tol["pitch_deg"]))
                      + tol["principal_rel"] * input_hw[0],) * 2,
           " px", 0)
    if env.get("resize"):  # envelopes written before it have none
        # the image's own resolution: lowres6's 224x168 enlarged 1.07x lost 4.1 vehicle IoU with its principal
        # row matched, 800x450 shrunk 0.30x lost 1.4 / 1.7 (vehicle / drivable), training shrank 0.54-0.66x
        ra, rb = env["resize"]
        ranged("image resize to the network input", "resize", lambda c: (ra * FOCAL_TOL, rb * FOCAL_TOL), "x", 2)
    if grid is not None and env.get("covered") is not None:
        covered = float(ground_coverage(calib, input_hw, grid, principal_row).mean())
        if covered < env["covered"] - COVERAGE_TOL:
            out.append(f"its cameras see {100 * covered:.0f} % of the BeV ground (the training rig "
                       f"{100 * env['covered']:.0f} %): nothing is found where no camera looks")
    return out
