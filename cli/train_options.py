"""`gbev train`'s flags -> `gaussianbev.training.recipe.TrainOptions`: the checks that name a flag, and the
overrides of the preset's model config that the flags make.

CLI-only (every message names a flag); `cli/train_cmd.py` declares the flags and drains the run.
"""

from __future__ import annotations

from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.feature_grid import FEATURE_STRIDE

# flags that, given, set the preset's ModelConfig field of the same name as they are
CONFIG_FLAGS = ("bev_backbone", "bev_fine_skip", "rotation_head", "offset_head", "depth_supervision",
                "early_supervision", "lambda_depth", "lift", "depth_init", "scale_mode", "head_hidden",
                "gaussians_per_pixel")


def input_size(value: str | None) -> tuple[int, int] | None:
    """--input-size HxW: positive multiples of the feature stride (the backbone's stride-8 map)."""
    if value is None:
        return None
    try:
        h, w = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise UserError(f"--input-size must look like 112x240 (height x width), got {value!r}") from None
    if h <= 0 or w <= 0 or h % FEATURE_STRIDE or w % FEATURE_STRIDE:
        raise UserError(f"--input-size {value}: height and width must be positive multiples of {FEATURE_STRIDE}")
    return h, w


def class_weights(value: str, n_classes: int, flag: str = "--pos-weight", allow_zero: bool = False) -> list[float]:
    try:
        weights = [float(v) for v in value.split(",")]
    except ValueError:
        raise UserError(f"{flag} must be numbers separated by commas, got {value!r}") from None
    if len(weights) == 1:
        weights *= n_classes
    kind = "non-negative" if allow_zero else "positive"
    if len(weights) != n_classes or min(weights) < 0 or (min(weights) == 0 and not allow_zero):
        raise UserError(f"{flag} {value}: give one {kind} weight or {n_classes} (one per class)")
    return weights


def _ranges(value: str | None, flag: str, what: str) -> list[float] | None:
    """--rig-turn / --rig-shift: one non-negative number for all three axes, or three."""
    if value is None:
        return None
    try:
        ranges = [float(v) for v in value.split(",")]
    except ValueError:
        raise UserError(f"{flag} must be numbers separated by commas, got {value!r}") from None
    if len(ranges) == 1:
        ranges *= 3
    if len(ranges) != 3 or not all(0 <= r < float("inf") for r in ranges):
        raise UserError(f"{flag} {value}: give one non-negative {what} or three")
    return ranges


def rig_augment(p: dict) -> dict:
    """The `data.Augmentation` fields of the rig augmentation flags that are on (empty: off, the shipped recipe)."""
    out: dict = {}
    turn = _ranges(p["rig_turn"], "--rig-turn", "angle in degrees (yaw, pitch, roll)")
    if turn is not None and max(turn) > 0:
        if max(turn) >= 45:
            raise UserError(f"--rig-turn {p['rig_turn']}: turns must stay below 45 degrees")
        out["turn_deg"] = turn
    shift = _ranges(p["rig_shift"], "--rig-shift", "distance in metres (x, y, z)")
    if shift is not None and max(shift) > 0:
        out["shift_m"] = shift
    for flag, key, field_, ok, span in (("--rig-focal", "rig_focal", "focal", lambda v: 0 <= v < 1, "[0, 1)"),
                                        ("--rig-principal", "rig_principal", "principal", lambda v: 0 <= v <= 0.5,
                                         "[0, 0.5]")):
        if not ok(p[key]):
            raise UserError(f"{flag} must be in {span}, got {p[key]}")
        if p[key] > 0:
            out[field_] = p[key]
    if p["camera_dropout"] < 0:
        raise UserError(f"--camera-dropout must be a number of cameras >= 0 (0 = off), got {p['camera_dropout']}")
    if p["camera_dropout"] > 0:
        out["min_cameras"] = p["camera_dropout"]
    return out


def config_overrides(p: dict, base) -> dict:
    """The ModelConfig fields the flags in `p` (train's parameters by name) change from the preset `base`."""
    from gaussianbev.config import DEPTH_INITS, LIFTS, SCALE_MODES
    from gaussianbev.runtime.geometry.bev_grid import BevGrid

    lift, bev_range = p["lift"], p["bev_range"]
    if lift is not None and lift not in LIFTS:
        raise UserError(f"--lift must be one of {', '.join(LIFTS)}, got {lift!r}")
    for flag, value, choices in (("--depth-init", p["depth_init"], DEPTH_INITS),
                                 ("--scale-mode", p["scale_mode"], SCALE_MODES)):
        if value is not None and value not in choices:
            raise UserError(f"{flag} must be one of {', '.join(choices)}, got {value!r}")
    over: dict = {}
    hw = input_size(p["input_size"])
    if hw is not None:
        over["input_h"], over["input_w"] = hw
    if bev_range is not None:
        try:
            res = base.bev.resolution
            over["bev"] = BevGrid(-bev_range, bev_range, -bev_range, bev_range, res).to_dict()
        except ValueError as e:
            raise UserError(f"--bev-range {bev_range}: {e}") from None
    over.update((key, p[key]) for key in CONFIG_FLAGS if p[key] is not None)
    if p["pos_weight"] is not None:
        over["pos_weight"] = class_weights(p["pos_weight"], len(base.classes))
    if p["dice_weight"] is not None:
        over["dice_weight"] = class_weights(p["dice_weight"], len(base.classes), "--dice-weight", allow_zero=True)
    if p["depth_object_weight"] is not None:
        over["depth_object_weight"] = class_weights(p["depth_object_weight"], 2, "--depth-object-weight")
    return over


def train_options(p: dict):
    """`TrainOptions` of `gbev train`'s parameters `p` (by name), every flag checked (UserError naming it)."""
    from gaussianbev.config import get_preset
    from gaussianbev.training.recipe import TrainOptions

    try:
        base = get_preset(p["preset"])
    except ValueError as e:
        raise UserError(str(e)) from None
    over = config_overrides(p, base)
    init, backbone_weights, val_data, frame_cache = p["init"], p["backbone_weights"], p["val_data"], p["frame_cache"]
    if init is not None and not init.is_file():
        raise UserError(f"{init}: checkpoint not found")
    if backbone_weights is not None and not backbone_weights.is_file():
        raise UserError(f"{backbone_weights}: backbone weights not found")
    same = ("preset", "steps", "epochs", "batch_size", "lr", "weight_decay", "workers", "seed", "resume", "overwrite",
            "val_every", "log_every", "threads", "augment", "min_visibility", "device", "stop_after", "progress",
            "autocast", "split", "true_depth", "depth_teacher")
    opts = TrainOptions(
        data=str(p["data"]), out=str(p["out"]), val_data=str(val_data) if val_data else None,
        backbone_weights=str(backbone_weights) if backbone_weights else None, init=str(init) if init else None,
        frame_cache=str(frame_cache) if frame_cache else None, config_overrides=over, rig_augment=rig_augment(p),
        nuscenes_version=p["version"], **{k: p[k] for k in same},
    )
    for name, key in (("--batch-size", "batch_size"), ("--val-every", "val_every"), ("--log-every", "log_every")):
        if p[key] < 1:
            raise UserError(f"{name} must be at least 1, got {p[key]}")
    return opts
