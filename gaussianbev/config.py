"""Model presets as plain dataclasses: saved in checkpoints and manifests as dicts (no pickles)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from .runtime.geometry.bev_grid import CLASSES, BevGrid
from .runtime.geometry.feature_grid import feature_size

LIFTS = ("gaussian", "projection")  # ModelConfig.lift
DEPTH_INITS = ("constant", "ground")  # ModelConfig.depth_init
SCALE_MODES = ("free", "pixel")  # ModelConfig.scale_mode


@dataclass(frozen=True)
class ModelConfig:
    name: str = "tiny"
    backbone: str = "resnet18"  # efficientnet_b0..b4, resnet18/34/50
    input_h: int = 224
    input_w: int = 480
    neck_channels: int = 128  # C_F
    neck_hidden: int = 512  # width of the Simple-BEV neck's two 3x3 convs (Simple-BEV: 512)
    embed_dim: int = 128  # C, channels of each gaussian's feature and of the BeV map
    head_hidden: int = 64  # width of the light gaussian heads
    # f in eq. 1, in pixels of the network input. z = (f_n / f)(1/d - 1): chosen so that d = 0.5
    # decodes to ~10 m for the preset's typical focal f_n, a sensible start for a sigmoid head.
    ref_focal: float = 36.0
    disparity_eps: float = 1e-3  # d is clamped to [eps, 1 - eps] so z stays finite
    bev: BevGrid = field(default_factory=BevGrid)
    bev_backbone: bool = True  # Table 4 ablation: False = heads straight on the rasterized map
    bev_width: int = 64  # LSS BevEncode stem width (layers w, 2w, 4w; up-stages 4w, 2w); LSS: 64
    # Not in LSS or the paper: a branch from the rasterized map at the grid's own resolution, added to
    # BevEncode's output (whose finest skip is at half resolution, 1 m cells at 0.5 m). Pedestrians cover
    # 1-2 cells: docs/training.md, "Pedestrians". Its last conv starts at zero, so it fine-tunes from a
    # checkpoint without it.
    bev_fine_skip: bool = False
    rotation_head: bool = True  # False = identity allocentric rotation
    offset_head: bool = True  # False = zero 3D offset
    depth_supervision: bool = True
    early_supervision: bool = True
    lambda_depth: float = 1.0
    # BCE positive weight per class (CLASSES order). Simple-BEV's 2.13 for every class left the
    # pedestrians (0.03 % of cells) at probability ~0.003 on their own cells: docs/training.md.
    pos_weight: tuple[float, ...] = (2.13, 2.13, 2.13, 2.13)
    # Soft-Dice weight per class (CLASSES order), added to eq. 7 for the main and early heads; 0 = off (the
    # paper's loss). A 1-2 cell target under BCE alone ends as a 20-cell blob: docs/training.md, "Pedestrians".
    dice_weight: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    # Eq. 8's weight on feature pixels whose ground-truth depth lands on a (vehicle, pedestrian) box; 1 = the
    # paper's plain mean. Pedestrians are 0.8 % of the known pixels: docs/training.md, "Pedestrians".
    depth_object_weight: tuple[float, ...] = (1.0, 1.0)
    classes: tuple[str, ...] = CLASSES
    scale_init: float = 0.5  # metres; bias of the scale head so initial gaussians cover a few cells
    # Levers on the gaussian lift (docs/ablation.md, "Levers"); the defaults are the paper's model.
    # depth_init "constant": eq. 1's disparity is the head's sigmoid alone (d = 0.5 at the start, ~10 m everywhere).
    # "ground": the head's output is added to the logit of the disparity at the depth where the pixel's ray meets
    # the ground plane z = 0 of the ego frame (known from K and cam2ego, an input), so the start is the flat world.
    depth_init: str = "constant"
    # scale_mode "free": |head| in metres (the paper's). "pixel": per axis a sigmoid-bounded multiple, within
    # scale_pixel_range, of the feature pixel's footprint at its depth, z * stride / f_n (pixelSplat's scales).
    scale_mode: str = "free"
    scale_pixel_range: tuple[float, ...] = (0.25, 4.0)
    # K gaussians per feature pixel along its ray (pixelSplat lifts 3 per pixel), each with its own disparity,
    # offset, rotation, scale and opacity, sharing the pixel's feature; they start spread along the ray by
    # factors exp(depth_spread * (k - (K - 1) / 2)) of the single start depth. 1 = the paper's one per pixel.
    gaussians_per_pixel: int = 1
    depth_spread: float = 0.5
    # View transform: "gaussian" (GaussianBeV) or "projection" (Simple-BEV's bilinear projection lift,
    # projection_lift.py: a baseline for training and torch evaluation; no depth head, no export).
    lift: str = "gaussian"
    # Projection lift only: voxel centres at lift_z_levels evenly spaced heights, the centres of equal
    # slabs of [lift_z_min, lift_z_max] in metres (ego frame, z up, ground at z = 0).
    lift_z_min: float = -1.0
    lift_z_max: float = 3.0
    lift_z_levels: int = 8

    def __post_init__(self) -> None:
        if self.lift not in LIFTS:
            raise ValueError(f"unknown lift '{self.lift}' (choose from {', '.join(LIFTS)})")
        if self.depth_init not in DEPTH_INITS:
            raise ValueError(f"unknown depth_init '{self.depth_init}' (choose from {', '.join(DEPTH_INITS)})")
        if self.scale_mode not in SCALE_MODES:
            raise ValueError(f"unknown scale_mode '{self.scale_mode}' (choose from {', '.join(SCALE_MODES)})")
        if self.gaussians_per_pixel < 1:
            raise ValueError(f"gaussians_per_pixel must be at least 1, got {self.gaussians_per_pixel}")
        if len(self.scale_pixel_range) != 2 or not 0 < self.scale_pixel_range[0] < self.scale_pixel_range[1]:
            raise ValueError(f"scale_pixel_range must be (low, high) with 0 < low < high, got {self.scale_pixel_range}")

    @property
    def feature_hw(self) -> tuple[int, int]:
        return feature_size(self.input_h), feature_size(self.input_w)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["bev"] = self.bev.to_dict()
        d["classes"] = list(self.classes)
        d["pos_weight"] = list(self.pos_weight)
        d["dice_weight"] = list(self.dice_weight)
        d["depth_object_weight"] = list(self.depth_object_weight)
        d["scale_pixel_range"] = list(self.scale_pixel_range)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config key '{unknown[0]}'")
        d = dict(d)
        if "bev" in d:
            d["bev"] = BevGrid.from_dict(d["bev"])
        for key in ("classes", "pos_weight", "dice_weight", "depth_object_weight", "scale_pixel_range"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)

    def with_(self, **kw) -> ModelConfig:
        return replace(self, **kw)


PRESETS: dict[str, ModelConfig] = {
    # The paper's low-resolution setting: EfficientNet-B4, 224x480 -> 28x60 features, C = 128,
    # 200x200 BeV over 100 m at 0.5 m.
    "paper": ModelConfig(
        name="paper",
        backbone="efficientnet_b4",
        input_h=224,
        input_w=480,
        neck_channels=128,
        embed_dim=128,
        head_hidden=128,
        ref_focal=36.0,  # nuScenes / synthetic rig at 480 px wide: f_n ~ 360 px
        bev=BevGrid(-50.0, 50.0, -50.0, 50.0, 0.5),
    ),
    # Small enough to train to a useful IoU on 2 CPU cores within an hour and to ship (2.6 M
    # parameters): EfficientNet-B0 up to stride 16 trains ~2x faster per step than ResNet-18 here
    # (measured on 2 loaded cores) at half the parameters. 112x240 input,
    # 14x30 features per camera (2,520 gaussians), C = 32, 100x100 BeV covering +-25 m at 0.5 m
    # (an exact crop of the synthetic world's default 200x200 ground truth).
    "tiny": ModelConfig(
        name="tiny",
        backbone="efficientnet_b0",
        input_h=112,
        input_w=240,
        neck_channels=64,
        neck_hidden=128,
        embed_dim=32,
        head_hidden=32,
        bev_width=32,  # half of LSS's BevEncode
        # pedestrians (0.05 % of this grid's cells) weighted 10: at 2.13 they never rose above p ~ 0.004
        # on their own cells (docs/training.md, "Pedestrians")
        pos_weight=(2.13, 10.0, 2.13, 2.13),
        ref_focal=18.0,  # synthetic rig at 240 px wide: f_n ~ 180 px
        bev=BevGrid(-25.0, 25.0, -25.0, 25.0, 0.5),
    ),
}


def get_preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset '{name}' (choose from {', '.join(PRESETS)})") from None
