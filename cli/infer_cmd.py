"""`gbev infer`: run an exported model over a scene dir, torch-free, and write BeV PNGs (and npz).

One frame selected and `--out x.png`: that file. Otherwise `--out` is a directory with one
`<frame_id>.png` (and `<frame_id>.npz`) per frame. Frames whose outputs exist are skipped unless
`--overwrite`; a bad frame is reported and skipped, and the exit code is 1 at the end.
"""

from __future__ import annotations

import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from gaussianbev.runtime.errors import UserError

PROVIDERS = ("cpu", "cuda", "tensorrt", "auto")
SPLATTERS = ("numpy", "numba", "auto")
WRITE_AHEAD = 2  # frames whose PNGs may still be rendering while the next one infers
BEV_MIN_PIXELS = 400  # BeV cells are upscaled by an integer factor until the map is at least this big


def parse_frames(text: str | None, n: int) -> slice:
    """`A:B` (python slice semantics over the sorted frame ids), `A:`, `:B`, or a single index `A`."""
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
    raise UserError(f"--frames {text!r}: expected A:B, A:, :B or A (indices into the sorted frame ids)")


def default_model_dir() -> Path | None:
    """The model shipped inside the package (runtime/default_model/), when a release ships one."""
    from gaussianbev import runtime

    d = Path(runtime.__file__).parent / "default_model"
    return d if (d / "manifest.json").is_file() else None


def _outputs(out: Path, frame_ids: list[str], save_npz: bool) -> dict[str, list[Path]]:
    """frame_id -> the files its run writes (PNG first)."""
    if out.suffix.lower() == ".png":
        if len(frame_ids) != 1:
            raise UserError(f"{out}: --out is a .png file but {len(frame_ids)} frames are selected; give a directory")
        files = {frame_ids[0]: [out] + ([out.with_suffix(".npz")] if save_npz else [])}
    else:
        if out.exists() and not out.is_dir():
            raise UserError(f"{out}: exists and is not a directory (give a directory, or a .png path for one frame)")
        files = {f: [out / f"{f}.png"] + ([out / f"{f}.npz"] if save_npz else []) for f in frame_ids}
    return files


def _render(result, images, names, mosaic: bool, title: str):
    """The BeV classes over a dark background (10 m grid, ego marker, legend), cameras beside it."""
    import math

    from gaussianbev.runtime.visualize import camera_mosaic, colorize_bev, side_by_side

    scale = max(1, math.ceil(BEV_MIN_PIXELS / max(result.grid.shape)))
    bev = colorize_bev(result.probs, result.grid, threshold=result.threshold, scale=scale)
    if not mosaic or images is None:
        return side_by_side([bev], [title])
    rows = 1 if len(images) <= 3 else 2
    tile_h = max(16, bev.shape[0] // rows)
    tile_w = max(16, round(tile_h * images[0].shape[1] / images[0].shape[0]))
    return side_by_side([bev, camera_mosaic(images, names, (tile_w, tile_h))], [title, "cameras"])


def _write_outputs(paths: list[Path], result, images, names, mosaic: bool, title: str) -> None:
    """Render and write one frame's PNG (and npz), each atomically; UserError naming a file that cannot be written."""
    from gaussianbev.runtime.fileio import atomic_write_bytes, encode_image, npz_bytes

    blobs = [encode_image(paths[0], _render(result, images, names, mosaic, title))]
    if len(paths) > 1:
        blobs.append(npz_bytes({
            "probs": result.probs, "masks": result.masks.astype(np.uint8), "center": result.center,
            "offset": result.offset, "grid": result.grid.as_array(),
        }))
    for path, blob in zip(paths, blobs):
        try:
            atomic_write_bytes(path, blob)
        except OSError as e:
            raise UserError(f"{path}: cannot write ({e.strerror or e})") from None


def infer(
    scene_dir: Path = typer.Option(..., "--scene-dir", help="Scene dir with calib.json and one folder per camera."),
    out: Path = typer.Option(..., "--out", help="Output .png (one frame) or directory (one PNG per frame)."),
    model: Optional[Path] = typer.Option(None, "--model", help="Model directory written by `gbev export`."),
    frames: Optional[str] = typer.Option(None, "--frames", help="Frames A:B by index in sorted frame-id order."),
    save_npz: bool = typer.Option(False, "--save-npz", help="Also write probabilities and masks as .npz."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo frames whose outputs already exist."),
    provider: str = typer.Option("cpu", "--provider", help=f"ONNX Runtime execution provider: {', '.join(PROVIDERS)}."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="ONNX Runtime threads (default: the physical cores)."),
    splat: str = typer.Option("auto", "--splat", help=f"BeV splatter: {', '.join(SPLATTERS)} (auto = numba when installed)."),
    mosaic: bool = typer.Option(True, "--mosaic/--no-mosaic", help="Put the camera mosaic beside the BeV map."),
    threshold: float = typer.Option(0.5, "--threshold", help="Probability at which a cell counts as the class."),
    workers: int = typer.Option(2, "--decode-workers", min=0, help="Threads decoding upcoming frames (0 = inline)."),
) -> None:
    """Predict BeV vehicle / pedestrian / drivable-area / lane-boundary maps for a scene dir."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from gaussianbev.runtime.pipeline import Pipeline, Timings
    from gaussianbev.runtime.prefetch import prefetch
    from gaussianbev.runtime.scene_format import SceneDir

    if provider not in PROVIDERS:
        raise UserError(f"--provider {provider!r}: choose from {', '.join(PROVIDERS)}")
    if splat not in SPLATTERS:
        raise UserError(f"--splat {splat!r}: choose from {', '.join(SPLATTERS)}")
    model = model if model is not None else default_model_dir()
    if model is None:
        raise UserError("--model is required: no default model is shipped with this installation (see `gbev export`)")
    scene = SceneDir(scene_dir, strict=False)
    if not scene.frame_ids:
        raise UserError(f"{scene_dir}: scene dir has no frames (no images in the camera folders)")
    selected = scene.frame_ids[parse_frames(frames, len(scene.frame_ids))]
    if not selected:
        raise UserError(f"--frames {frames}: selects no frame of the {len(scene.frame_ids)} in {scene_dir}")
    outputs = _outputs(out, selected, save_npz)
    todo = [f for f in selected if overwrite or not all(p.exists() for p in outputs[f])]
    skipped = len(selected) - len(todo)
    pipe = Pipeline(model, provider=provider, threads=threads, splat=splat, threshold=threshold)
    names = scene.calib.names
    err = Console(stderr=True)
    failed: list[str] = []
    done = 0
    totals = Timings()
    t0 = time.perf_counter()
    # Rendering + PNG encoding (~20 % of a tiny-preset frame) runs on a writer thread while the next
    # frame infers; at most WRITE_AHEAD frames wait there, so memory stays bounded.
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=err, transient=True, disable=len(todo) <= 1) as progress, \
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="gbev-write") as writer:
        task = progress.add_task("infer", total=len(todo))
        pending: deque[tuple[str, Future]] = deque()

        def report(fid: str, e: UserError) -> None:
            failed.append(fid)
            progress.console.print(f"[red]frame {fid}: {e}[/red]", highlight=False, soft_wrap=True)

        def drain(keep: int) -> None:
            nonlocal done
            while len(pending) > keep:
                fid, fut = pending.popleft()
                try:
                    fut.result()
                    done += 1
                except UserError as e:
                    report(fid, e)
                progress.advance(task)

        for item in prefetch(scene.load_images, todo, workers=workers):
            fid = item.key
            progress.update(task, description=f"frame {fid}")
            try:
                if item.error is not None:
                    raise item.error
                timings = Timings(decode=item.seconds)
                result = pipe.run(item.value, scene.calib, timings)
            except UserError as e:
                report(fid, e)
                progress.advance(task)
                continue
            for k, v in timings.items():
                totals[k] += v
            title = f"BeV {fid}"
            pending.append((fid, writer.submit(_write_outputs, outputs[fid], result, item.value, names, mosaic, title)))
            drain(WRITE_AHEAD)
        drain(0)
    elapsed = time.perf_counter() - t0
    summary = f"{done} frames in {elapsed:.2f} s ({done / elapsed if elapsed > 0 else 0.0:.2f} frames/s)"
    if done:
        compute = sum(v for k, v in totals.items() if k != "decode") / done
        summary += f"; compute {compute * 1e3:.0f} ms/frame ({1.0 / compute if compute > 0 else 0.0:.2f} frames/s)"
    if skipped:
        summary += f"; {skipped} skipped (outputs exist; --overwrite to redo)"
    if failed:
        summary += f"; {len(failed)} failed: {', '.join(failed)}"
    typer.echo(summary)
    if failed:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("infer")(infer)
