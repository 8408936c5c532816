"""Where rig frames come from: the `FrameSource` protocol and the one frame index over scene dirs.

Training, evaluation (torch and runtime), `Pipeline.stream`, `gbev infer` and `gbev demo` all read
frames through this face, addressed by position, so a scene dir, a folder of scene dirs and the
nuScenes adapter (`gaussianbev.data.nuscenes.adapter.NuScenesFrames`) are interchangeable.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import ParameterError, UserError, warn
from .scene_format import Calib, SceneDir, SceneFormatError


@runtime_checkable
class FrameSource(Protocol):
    """Rig frames by index 0..len-1; `frame_ids[i]` names frame i in messages and outputs."""

    frame_ids: Sequence[str]

    def __len__(self) -> int: ...

    def calib(self, i: int) -> Calib: ...

    def load_images(self, i: int) -> list[np.ndarray]:
        """BGR uint8 images of frame i in `calib(i)` camera order."""
        ...

    def load_gt(self, i: int) -> dict[str, np.ndarray]:
        """Ground-truth arrays of frame i (`scene_format.GT_KEYS`); an error where there is none."""
        ...

    def gt_where(self, i: int) -> str:
        """Where frame i's ground truth comes from (a file path, or a description), for messages."""
        ...


@dataclass(frozen=True)
class FrameRef:
    """One frame of a scene dir under a root: the scene, its path relative to the root, the frame id."""

    scene: SceneDir
    scene_rel: Path  # Path(".") when the root is the scene dir itself
    frame_id: str

    @property
    def name(self) -> str:
        """`<scene path relative to the root>/<frame id>`, unique over every scene dir found below one root
        however deep; `<scene dir name>/<frame id>` when the root is the scene dir itself."""
        rel = self.scene_rel.as_posix()
        return f"{self.scene.root.name if rel == '.' else rel}/{self.frame_id}"


def frame_input(scene: SceneDir, frame_id: str, verify: bool = False) -> dict:
    """{"scene": absolute scene dir path, "frame": frame id, "digest": `SceneDir.input_digest`}: what an
    output of the frame records it was made from, and what a rerun compares before skipping it; with
    `verify`, "bytes" too (`SceneDir.input_bytes_digest`: a read of every image, `--verify-inputs`).

    A frame with ground truth adds "truth" (the gt file's size and mtime): its picture draws a truth
    panel, so a gt/ file added, changed or removed makes a rerun recompute rather than skip."""
    made_from = {"scene": str(scene.root.resolve()), "frame": frame_id, "digest": scene.input_digest(frame_id)}
    if verify:
        made_from["bytes"] = scene.input_bytes_digest(frame_id)
    try:
        st = os.stat(scene.gt_path(frame_id))
    except OSError:
        st = None
    if st is None or not stat.S_ISREG(st.st_mode):
        return made_from  # no ground truth: the record (and so the output's bytes) as without this key
    made_from["truth"] = f"gt/{frame_id}.npz:{st.st_size}:{st.st_mtime_ns}"
    return made_from


def input_of(source, i: int, verify: bool = False) -> dict | None:
    """`source.input_of(i)` for a frame source that knows its files (scene dirs), else None; `verify`: with
    a hash of the input's bytes (`check_input_hashes` says first whether the source can)."""
    fn = getattr(source, "input_of", None)
    if not callable(fn):
        return None
    return fn(i, verify=True) if verify else fn(i)


def check_input_hashes(source) -> None:
    """A ParameterError naming `verify_inputs` for a frame source whose inputs cannot be hashed by their
    bytes (only scene dirs' files are: `hashes_inputs`)."""
    if not getattr(source, "hashes_inputs", False):
        raise ParameterError("verify_inputs", f"{{name}} hashes the image files of scene dirs, which the frames "
                                              f"of a {type(source).__name__} are not (leave out {{name}})")


def find_scene_dirs_recursive(path: str | os.PathLike) -> list[Path]:
    """Every scene dir (a folder holding calib.json) at or below `path`, in sorted relative-path order;
    [] when there is none.

    A scene dir's own subfolders (its cameras, gt/) are not searched; hidden folders (`.name`) are
    skipped; folder symlinks are followed, each real folder once (no loops).
    """
    root = Path(path)
    if not root.is_dir():
        return []
    found: list[Path] = []
    seen: set[str] = set()

    def walk(folder: Path) -> None:
        real = os.path.realpath(folder)
        if real in seen:
            return
        seen.add(real)
        if (folder / "calib.json").is_file():
            found.append(folder)
            warn_inner_scene_dirs(folder)
            return
        try:
            entries = list(os.scandir(folder))
        except OSError as e:
            if folder != root:
                warn(f"{folder}: skipped while looking for scene dirs ({e.strerror or e})")
            return  # unreadable folder: nothing found there
        subs = []
        for entry in entries:
            if entry.name.startswith("."):
                continue
            try:
                if entry.is_dir():
                    subs.append(entry.name)
            except OSError as e:  # a symlink loop (ELOOP), a dangling or unreadable entry: that entry alone
                warn(f"{folder / entry.name}: skipped while looking for scene dirs ({e.strerror or e})")
        for name in sorted(subs):
            walk(folder / name)

    walk(root)  # depth-first over sorted names = sorted by relative path parts
    return found


def inner_scene_dirs(scene: str | os.PathLike) -> list[Path]:
    """The scene dirs directly inside scene dir `scene` (subfolders holding calib.json, hidden ones and
    gt/ aside), sorted: a scene dir's subfolders are its cameras, so these are never run with it."""
    scene = Path(scene)
    try:
        entries = list(os.scandir(scene))
    except OSError:
        return []  # SceneDir names an unreadable scene dir
    real = os.path.realpath(scene)
    inner = []
    for entry in entries:
        if entry.name.startswith(".") or entry.name == "gt":
            continue
        sub = scene / entry.name
        try:
            if entry.is_dir() and (sub / "calib.json").is_file() and os.path.realpath(sub) != real:
                inner.append(sub)
        except OSError:
            continue  # a loop or an unreadable entry: not a scene dir anyone can run
    return sorted(inner)


def warn_inner_scene_dirs(scene: str | os.PathLike) -> None:
    """One warning line for each scene dir inside scene dir `scene`, naming it and how to run it."""
    for inner in inner_scene_dirs(scene):
        warn(f"{inner}: a scene dir inside scene dir {scene} is not run with it (a scene dir's folders are its "
             f"cameras and gt/); give it as a scene dir of its own, or move it out of {Path(scene).name}/")


class NoSceneDirs(SceneFormatError):
    """A path that is neither a scene dir nor a folder with scene dirs below it."""


class SceneFrames:
    """The frames of one scene dir or of a root of scene dirs, scene by scene, frame ids sorted.

    The scene dirs are found at any depth below `path` (`find_scene_dirs_recursive`: the one discovery
    of `Pipeline.stream`, `gbev infer`, training and evaluation). `require_gt` keeps only frames with
    `gt/<frame>.npz` (training, evaluation); `strict=False` lists frames that miss a camera image too
    (they fail one by one when loaded, as `gbev infer` reports them). `frame_ids` are the bare frame
    ids for a single scene dir and qualified ones (`FrameRef.name`: `<scene path relative to the
    root>/<frame id>`) for a root, unless `qualified` says otherwise. A root that holds no scene dir
    raises `NoSceneDirs`.

    `skip_bad=True`: a scene dir whose calib.json (or camera folders) cannot be used is left out and
    named in `bad` ((path, reason) pairs) and in one warning line naming every one; the others run.
    Without it (or when no scene dir is usable) the first bad one raises its one-line error.
    """

    def __init__(self, path: str | os.PathLike, require_gt: bool = False, strict: bool = True,
                 qualified: bool | None = None, skip_bad: bool = False):
        self.root = Path(path)
        if (self.root / "calib.json").is_file():
            dirs = [self.root]
            warn_inner_scene_dirs(self.root)
        else:
            dirs = find_scene_dirs_recursive(self.root)
        if not dirs:
            raise NoSceneDirs(f"{self.root}: data directory not found" if not self.root.is_dir() else
                              f"{self.root}: neither a scene dir (no calib.json) nor a folder of scene dirs")
        self.scenes: list[SceneDir] = []
        self.bad: list[tuple[Path, str]] = []
        for p in dirs:
            try:
                self.scenes.append(SceneDir(p, strict=strict))
            except UserError as e:
                if not skip_bad:
                    raise
                self.bad.append((p, str(e)))
        if self.bad:
            more = f" (and {len(self.bad) - 1} more unusable scene dir(s))" if len(self.bad) > 1 else ""
            if not self.scenes:
                raise UserError(f"{self.bad[0][1]}{more}")
            warn(f"{len(self.bad)} of {len(dirs)} scene dirs under {self.root} skipped: "
                 + "; ".join(why for _, why in self.bad))
        self.refs = [FrameRef(s, s.root.relative_to(self.root), f) for s in self.scenes for f in s.frame_ids
                     if not require_gt or s.has_gt(f)]
        qualified = len(dirs) > 1 or dirs[0] != self.root if qualified is None else qualified
        self.frame_ids = [r.name if qualified else r.frame_id for r in self.refs]

    @classmethod
    def of_scene(cls, scene: SceneDir, require_gt: bool = False) -> SceneFrames:
        """The frames of an already opened scene dir (bare frame ids), without listing it again."""
        src = cls.__new__(cls)
        src.root, src.scenes, src.bad = scene.root, [scene], []
        src.refs = [FrameRef(scene, Path("."), f) for f in scene.frame_ids if not require_gt or scene.has_gt(f)]
        src.frame_ids = [r.frame_id for r in src.refs]
        return src

    def __len__(self) -> int:
        return len(self.refs)

    def calib(self, i: int) -> Calib:
        return self.refs[i].scene.calib

    def load_images(self, i: int) -> list[np.ndarray]:
        r = self.refs[i]
        return r.scene.load_images(r.frame_id)

    def has_gt(self, i: int) -> bool:
        r = self.refs[i]
        return r.scene.has_gt(r.frame_id)

    def load_gt(self, i: int) -> dict[str, np.ndarray]:
        r = self.refs[i]
        return r.scene.load_gt(r.frame_id)

    def gt_where(self, i: int) -> str:
        r = self.refs[i]
        return str(r.scene.gt_path(r.frame_id))

    hashes_inputs = True  # its frames are files: `input_of(i, verify=True)` hashes their bytes

    def input_of(self, i: int, verify: bool = False) -> dict:
        """What frame i is made from, as outputs record it (`frame_input`)."""
        r = self.refs[i]
        return frame_input(r.scene, r.frame_id, verify)

    def calib_groups(self) -> list[int]:
        """The first frame index of each scene dir that has frames (calibration is per scene dir)."""
        first: dict[int, int] = {}
        for i, r in enumerate(self.refs):
            first.setdefault(id(r.scene), i)
        return list(first.values())


def open_source(source: str | os.PathLike | SceneDir | FrameSource, require_gt: bool = False,
                strict: bool = False) -> FrameSource:
    """A FrameSource for a path (scene dir or folder of them), a `SceneDir`, or a FrameSource as is.

    `require_gt` (`Pipeline.stream(with_gt=True)`) on scene dirs whose frames have no ground truth at all
    is a ParameterError naming `with_gt`, not a stream of 0 frames."""
    if isinstance(source, (SceneDir, str, os.PathLike)):
        src = (SceneFrames.of_scene(source, require_gt) if isinstance(source, SceneDir) else
               SceneFrames(source, require_gt=require_gt, strict=strict, skip_bad=True))
        if require_gt and not src.refs and any(s.frame_ids for s in src.scenes):
            where = (src.scenes[0].root if len(src.scenes) == 1
                     else f"any of the {len(src.scenes)} scene dirs of {src.root}")
            raise ParameterError("with_gt", f"{{name}}: no frame of {where} has ground truth (gt/<frame>.npz)",
                                 python="with_gt=True")
        return src
    if isinstance(source, FrameSource):
        return source
    raise ParameterError("source", f"{{name}} must be a scene dir path, a SceneDir or a FrameSource, "
                                   f"got {type(source).__name__}")


def parse_frames(text: str | None, n: int, param: str = "frames") -> slice:
    """`A:B` (python slice semantics over the sorted frame ids), `A:`, `:B`, or a single index `A`;
    a bad text is a ParameterError naming `param`."""
    if text is None:
        return slice(None)
    parts = text.split(":")
    try:
        if len(parts) == 1:
            i = int(parts[0])
            i = i + n if i < 0 else i
            return slice(i, i + 1) if 0 <= i < n else slice(0, 0)
        if len(parts) == 2:
            return slice(*(int(p) if p.strip() else None for p in parts))
    except ValueError:
        pass
    raise ParameterError(param, f"{{name}} {text!r}: expected A:B, A:, :B or A (indices into the sorted frame ids)")


def select_frames(frames: str | slice | Sequence[int] | None, n: int, param: str = "frames") -> list[int] | range:
    """Frame indices of a selection: None (all), `A:B` text, a slice, or explicit indices."""
    if frames is None:
        return range(n)
    if isinstance(frames, str):
        frames = parse_frames(frames, n, param)
    if isinstance(frames, slice):
        return range(n)[frames]
    out = []
    for i in frames:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):  # 0.7 ran frame 0
            raise ParameterError(param, f"{{name}}: frame index {repr(i)[:40]} is not a whole number")
        out.append(int(i))
    bad = [i for i in out if not 0 <= i < n]
    if bad:
        raise ParameterError(param, f"{{name}}: frame index {bad[0]} is out of range for {n} frames")
    return out


def open_scene_or_root(scene_dir: str | os.PathLike, frame_range: str | None = None) -> tuple[FrameSource, list[int]]:
    """(frame source, selected source indices) of `gbev infer`'s --scene-dir: the scene dir itself, or
    every scene dir found at any depth below a root without calib.json (frame ids `<scene rel
    path>/<frame id>`). `frame_range` (`A:B`) selects within each scene dir, where `Pipeline.stream`'s
    `frames` selects over the whole source. Frames missing a camera image are listed (they fail one
    by one when run)."""
    scene_dir = Path(scene_dir)
    src = None
    if not (scene_dir / "calib.json").is_file():
        try:
            src = SceneFrames(scene_dir, strict=False, qualified=True, skip_bad=True)
        except NoSceneDirs:
            pass  # not a root of scene dirs: SceneDir below names what is wrong with it as a scene dir
    if src is None:  # one scene dir (or the one-line error of a path that is none)
        scene = SceneDir(scene_dir, strict=False)
        warn_inner_scene_dirs(scene_dir)
        if not scene.frame_ids:
            raise UserError(f"{scene_dir}: scene dir has no frames (no images in the camera folders)")
        selected = list(select_frames(frame_range, len(scene.frame_ids), "frame_range"))
        if not selected:
            raise ParameterError("frame_range", f"{{name}} {frame_range}: selects no frame of the "
                                                f"{len(scene.frame_ids)} in {scene_dir}")
        return open_source(scene), selected
    empty = [s.root for s in src.scenes if not s.frame_ids]
    if empty:
        more = f" (and {len(empty) - 1} more)" if len(empty) > 1 else ""
        warn(f"{empty[0]}: scene dir has no frames{more}; skipped")
    if not src.refs:
        raise UserError(f"{scene_dir}: none of its {len(src.scenes)} scene dirs has frames")
    selected, start = [], 0
    for scene in src.scenes:  # refs are scene by scene, each scene's frame ids sorted
        n = len(scene.frame_ids)
        if n:
            selected += [start + i for i in select_frames(frame_range, n, "frame_range")]
        start += n
    if not selected:
        raise ParameterError("frame_range", f"{{name}} {frame_range}: selects no frame in any of the "
                                            f"{len(src.scenes)} scene dirs under {scene_dir}")
    return src, selected
