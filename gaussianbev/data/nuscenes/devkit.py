"""Opening nuScenes through the official devkit, with one clear UserError per user mistake.

The devkit answers a wrong path, a missing version folder or a missing map file with bare
assertions or tracebacks deep inside; everything here checks first and names the file. The devkit
is imported lazily: `gaussianbev.data.nuscenes` imports without it, and says what to install.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

from gaussianbev.runtime.errors import UserError, install_hint

from .tables import LOCATIONS, TABLES

INSTALL_HINT = f"{install_hint('nuscenes')} (nuscenes-devkit==1.2.0)"
# nuScenes' own split names; v1.0-mini calls its two splits mini_train / mini_val.
_MINI_SPLITS = {"train": "mini_train", "val": "mini_val"}


def require_devkit():
    """The devkit's `nuscenes.nuscenes` module (it imports the devkit's dependencies), or a UserError."""
    try:
        return importlib.import_module("nuscenes.nuscenes")
    except ImportError as e:
        raise UserError(f"the nuScenes adapter needs nuscenes-devkit ({e}); {INSTALL_HINT}") from None


def check_dataroot(dataroot: str | os.PathLike, version: str) -> Path:
    """The data root, after checking it exists and holds the version folder with every table."""
    root = Path(dataroot)
    if not root.is_dir():
        raise UserError(f"{root}: nuScenes data root not found")
    vdir = root / version
    if not vdir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
        raise UserError(f"{vdir}: no nuScenes version folder '{version}' in the data root "
                        f"(found: {', '.join(found) if found else 'none'})")
    for name in TABLES:
        if not (vdir / f"{name}.json").is_file():
            raise UserError(f"{vdir / name}.json: table missing from nuScenes version {version}")
    return root


def open_nuscenes(dataroot: str | os.PathLike, version: str):
    """`nuscenes.NuScenes` of a checked data root (verbose off)."""
    root = check_dataroot(dataroot, version)
    require_devkit()
    from nuscenes.nuscenes import NuScenes

    for rec in json.loads((root / version / "map.json").read_text()):
        if not (root / rec["filename"]).is_file():
            raise UserError(f"{root / rec['filename']}: map raster listed in {version}/map.json not found")
    try:
        return NuScenes(version=version, dataroot=str(root), verbose=False)
    except (AssertionError, KeyError, json.JSONDecodeError) as e:
        raise UserError(f"{root / version}: the nuScenes devkit cannot load this version "
                        f"({type(e).__name__}: {e})") from None


def map_expansion_path(dataroot: str | os.PathLike, location: str) -> Path:
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


def check_map_expansion(dataroot: str | os.PathLike, location: str, log_name: str = "") -> Path:
    path = map_expansion_path(dataroot, location)
    where = f" (log {log_name})" if log_name else ""
    if location not in LOCATIONS:
        raise UserError(f"{path}: location '{location}'{where} is not a nuScenes map location ({', '.join(LOCATIONS)})")
    if not path.is_file():
        raise UserError(f"{path}: map expansion for location '{location}'{where} not found; install the nuScenes "
                        "map expansion (v1.3) under <dataroot>/maps/expansion/ or turn the map layers off")
    return path


def open_map(dataroot: str | os.PathLike, location: str):
    """`NuScenesMap` of one location, after checking its expansion JSON is there."""
    path = check_map_expansion(dataroot, location)
    require_devkit()
    from nuscenes.map_expansion.map_api import NuScenesMap

    try:
        return NuScenesMap(dataroot=str(dataroot), map_name=location)
    except (KeyError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not a usable nuScenes map expansion ({type(e).__name__}: {e})") from None
    except Exception as e:
        if "outdated map version" in str(e):
            raise UserError(f"{path}: map expansion older than v1.3; download the v1.3 map expansion") from None
        raise


def split_scenes(dataroot: str | os.PathLike, version: str, split: str | None, scene_names: list[str]) -> list[str]:
    """Scene names of `split` among `scene_names` (the version's scene table, in table order).

    - None or "all": every scene of the version;
    - `<dataroot>/<version>/splits.json` ({split: [scene names]}, the devkit's custom-split file)
      naming the split: those scenes (this package's writer makes one; it also overrides "train"/"val");
    - otherwise the devkit's official splits (`create_splits_scenes`); for v1.0-mini "train" / "val"
      mean mini_train / mini_val.
    """
    if split is None or split == "all":
        return list(scene_names)
    custom = Path(dataroot) / version / "splits.json"
    listed: list[str] | None = None
    if custom.is_file():
        try:
            table = json.loads(custom.read_text())
        except json.JSONDecodeError as e:
            raise UserError(f"{custom}: not valid JSON ({e})") from None
        if split in table:
            listed = table[split]
            if not isinstance(listed, list):
                raise UserError(f"{custom}: split '{split}' must be a list of scene names")
    if listed is None:
        require_devkit()
        from nuscenes.utils.splits import create_splits_scenes

        official = create_splits_scenes()
        name = _MINI_SPLITS.get(split, split) if version.endswith("mini") else split
        if name not in official:
            raise UserError(f"--split {split}: unknown split (official: {', '.join(sorted(official))}, or 'all', "
                            f"or a name in {custom})")
        listed = official[name]
    wanted = set(listed)
    chosen = [s for s in scene_names if s in wanted]
    if not chosen:
        raise UserError(f"{Path(dataroot) / version}: split '{split}' selects none of its {len(scene_names)} scenes "
                        f"(write {custom} or pick scenes by name)")
    return chosen
