"""Named rigs beside the default: the cameras a user is likely to bring instead of nuScenes' six.

Why these: each one changes one thing users of other BeV deployments ask about - the camera
count and coverage, the mount, the lens, the sensor - so the transfer table of docs/rigs.md can say
which change costs what. All are exact pinholes (no lens distortion), square pixels, principal point
at the image centre. `gbev synth --list-rigs` prints them; `resolve_rig` also reads rig files.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from gaussianbev.runtime.errors import UserError

from .rig import DEFAULT_HEIGHT, DEFAULT_WIDTH, RIG, CameraSpec, Rig, make_rig

# Five cameras, no rear one: wider front corners and rear corners turned further back; 36 degrees behind
# the car are seen by none.
FRONT5 = (
    CameraSpec("CAM_FRONT", (1.70, 0.00, 1.51), 0.0, 70.0, 1.0),
    CameraSpec("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -60.0, 75.0),
    CameraSpec("CAM_BACK_RIGHT", (1.04, -0.48, 1.56), -122.0, 80.0),
    CameraSpec("CAM_BACK_LEFT", (1.04, 0.48, 1.56), 122.0, 80.0),
    CameraSpec("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 60.0, 75.0),
)
HIGH_MOUNT_M, HIGH_PITCH_DEG = 0.5, 6.0
HIGH6 = tuple(CameraSpec(s.name, (s.translation[0], s.translation[1], s.translation[2] + HIGH_MOUNT_M), s.yaw_deg,
                         s.hfov_deg, HIGH_PITCH_DEG) for s in RIG)
# Four 120-degree cameras, one per side, pitched down 8 degrees (a surround-view layout, but pinhole: real
# lenses that wide are fisheyes, which this world does not render).
WIDE4 = (
    CameraSpec("CAM_FRONT", (1.90, 0.00, 1.55), 0.0, 120.0, 8.0),
    CameraSpec("CAM_RIGHT", (1.00, -0.95, 1.45), -90.0, 120.0, 8.0),
    CameraSpec("CAM_BACK", (-0.20, 0.00, 1.55), 180.0, 120.0, 8.0),
    CameraSpec("CAM_LEFT", (1.00, 0.95, 1.45), 90.0, 120.0, 8.0),
)
LOWRES_WH = (224, 168)  # 4:3, below the tiny preset's 240-pixel input width (so upsampled, not shrunk)

PRESETS: dict[str, tuple[str, Callable[[], list]]] = {
    "nuscenes6": ("six nuScenes-like cameras (the default; docs/synthetic-world.md)",
                  lambda: make_rig(DEFAULT_WIDTH, DEFAULT_HEIGHT)),
    "front5": ("five cameras, no rear one: front 70 deg, corners at +-60 (75 deg) and +-122 (80 deg); "
               "36 deg behind unseen", lambda: make_rig(DEFAULT_WIDTH, DEFAULT_HEIGHT, FRONT5)),
    "high6": (f"nuscenes6 mounted {HIGH_MOUNT_M} m higher (a van) and pitched {HIGH_PITCH_DEG:g} deg down",
              lambda: make_rig(DEFAULT_WIDTH, DEFAULT_HEIGHT, HIGH6)),
    "wide4": ("four 120-deg cameras (front, right, back, left) pitched 8 deg down; pinhole, no lens distortion",
              lambda: make_rig(DEFAULT_WIDTH, DEFAULT_HEIGHT, WIDE4)),
    "lowres6": (f"nuscenes6's poses and horizontal fields of view on {LOWRES_WH[0]}x{LOWRES_WH[1]} (4:3) sensors",
                lambda: make_rig(*LOWRES_WH)),
}


def preset_rig(name: str) -> Rig:
    if name not in PRESETS:
        raise UserError(f"unknown rig {name!r} (presets: {', '.join(PRESETS)})")
    return Rig.of(name, PRESETS[name][1](), f"rig {name}")


def resolve_rig(spec: str) -> Rig:
    """A preset by name, else a rig file (or a scene dir's calib.json, or the scene dir itself)."""
    if spec in PRESETS:
        return preset_rig(spec)
    path = Path(spec)
    if path.is_dir() and (path / "calib.json").is_file():
        path = path / "calib.json"
    if not path.is_file():
        raise UserError(f"--rig {spec}: neither a preset ({', '.join(PRESETS)}) nor a rig file")
    from .rig_file import read_rig

    return read_rig(path)


def describe_rigs() -> list[str]:
    """One line per preset: name, camera count, image size, what it is."""
    lines = []
    for name, (text, build) in PRESETS.items():
        cams = build()
        lines.append(f"{name:<10} {len(cams)} cameras  {cams[0].width}x{cams[0].height}  {text}")
    return lines
