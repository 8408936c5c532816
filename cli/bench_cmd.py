"""`gbev bench`: latency of the torch-free pipeline per stage, optionally against torch eager, or of the
splatter alone on the canonical workload.

The pipeline bench reads and decodes the frame's images from disk every iteration (the page cache
keeps the reads cheap, so "decode" is essentially JPEG decoding) and runs every stage of
`Pipeline.run_frame`. `--preset` without `--model` exports a randomly initialised model in a child
process (so torch and the export never inflate the bench's peak RSS) into a temporary directory.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import typer
from gaussianbev.runtime.errors import UserError

PROVIDERS = ("cpu", "cuda", "tensorrt", "auto")
SPLATTERS = ("numpy", "numba", "auto")


def _need_torch(what: str) -> None:
    """UserError naming the missing package when torch (or the exporter's onnx / onnxscript) is absent."""
    import importlib.util

    for mod in ("torch", "onnx", "onnxscript"):
        try:
            found = importlib.util.find_spec(mod) is not None  # finds, does not import (RSS stays torch-free)
        except ImportError:
            found = False
        if not found:
            raise UserError(f"{what} needs {mod}: pip install 'gaussianbev[train]'")


def _export_in_child(preset: str, root: str) -> tuple[str, str]:
    """Runs in the spawned child: only there are torch and the exporter imported."""
    from gaussianbev.export.bench_torch import export_random_preset

    r = export_random_preset(preset, root)
    return str(r.ckpt), str(r.model_dir)


def _export_random(preset: str, root: Path, console) -> tuple[Path, Path]:
    """Random-weight export of `preset` in a spawned child process: (checkpoint, model dir)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    t0 = time.perf_counter()
    with console.status(f"exporting a randomly initialised '{preset}' model (no checkpoint needed)"), \
            ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        ckpt, model_dir = pool.submit(_export_in_child, preset, str(root)).result()
    console.print(f"exported random-weight '{preset}' model in {time.perf_counter() - t0:.0f} s", highlight=False)
    return Path(ckpt), Path(model_dir)


def _torch_checkpoint(model: Path, manifest, ckpt: Optional[Path]) -> Path:
    """The checkpoint a model dir was exported from: --ckpt, else the source name next to the dir."""
    if ckpt is None:
        name = (manifest.versions.get("source") or {}).get("checkpoint")
        guess = model.parent / name if name else None
        if guess is None or not guess.is_file():
            raise UserError(f"--compare-torch needs the checkpoint {model} was exported from: pass --ckpt")
        ckpt = guess
    return ckpt


def _synthetic_scene(root: Path) -> Path:
    """One frame of the synthetic world at the rig's default size (torch-free)."""
    from gaussianbev.synth import generate_scene_dir

    out = root / "synthetic_scene"
    generate_scene_dir(out, frames=1, seed=0)
    return out


def _fmt_stats(st: dict) -> list[str]:
    return [f"{st[k]:.1f}" for k in ("min", "p50", "p90", "p99", "mean")]


def _print_pipeline(console, rep: dict) -> None:
    from gaussianbev.runtime.pipeline import STAGES
    from rich.table import Table

    m, st = rep["model"], rep["settings"]
    weights = "RANDOM weights (timing is real; masks are meaningless)" if m["weights"] == "random" else f"weights: {m['weights']}"
    table = Table(title=f"gbev bench: {m['preset']} preset, {weights}", title_justify="left")
    for col in ("stage", "min ms", "p50 ms", "p90 ms", "p99 ms", "mean ms", "share"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    total = rep["e2e"]["mean"]
    for name in STAGES:
        s = rep["stages"][name]
        table.add_row(name, *_fmt_stats(s), f"{100 * s['mean'] / total:.0f} %")
    table.add_row("end to end", *_fmt_stats(rep["e2e"]), "100 %", style="bold")
    table.add_row("compute (no decode)", *_fmt_stats(rep["compute"]), "")
    if "torch" in rep:
        table.add_row("torch eager e2e", *_fmt_stats(rep["torch"]["e2e"]), "", style="yellow")
    console.print(table)
    mach = rep["machine"]
    rows = [
        ("model", f"{m['dir']} ({m['preset']}, weights {m['weights']})"),
        ("input", f"{m['cameras']} cameras {m['camera_wh'][0]}x{m['camera_wh'][1]} -> network {m['input_hw'][1]}x{m['input_hw'][0]}"),
        ("gaussians", (f"{m['gaussians']:,} (C = {m['embed_dim']}), BeV {m['bev_hw'][0]}x{m['bev_hw'][1]}, "
                       f"{rep['splat_stats'].get('pairs_composited', 0):,} pairs composited")),
        ("provider", ", ".join(st["providers"])),
        ("threads", f"ONNX Runtime {st['threads']}, splatter {st['splat_threads'] or '-'}"
                    + (f", torch {rep['torch']['threads']}" if "torch" in rep else "")
                    + f"; spinning {'on' if st['allow_spinning'] else 'off'}"),
        ("splat backend", st["splat"]),
        ("frames", f"{st['scene']}: {st['frames']} frame(s); decode = {st['decode']}"),
        ("fps", f"{rep['fps']:.2f} (1000 / mean e2e), {rep['fps_p50']:.2f} at p50"),
        ("peak RSS", f"{rep['peak_rss_mib']:.0f} MiB" + (" (includes the torch model)" if "torch" in rep else "")),
        ("iterations", f"{rep['iterations']} measured after {st['warmup']} warm-up"),
        ("machine", (f"{mach['cpu']}, {mach['physical_cores']} physical / {mach['logical_cores']} logical cores, "
                     f"load avg {mach['load_avg_1_5_15']}")),
    ]
    for k, v in rows:
        console.print(f"[bold]{k:>13}[/bold]  {v}", highlight=False)


def _print_splat(console, rep: dict) -> None:
    from rich.table import Table

    w = rep["workload"]
    table = Table(title=f"gbev bench --splat-only: M = {w['gaussians']:,}, C = {w['channels']}, "
                        f"{w['bev_hw'][0]}x{w['bev_hw'][1]} BeV at {w['resolution_m']} m, seed {w['seed']}, "
                        f"{rep['threads']} thread(s)",
                  title_justify="left")
    for col in ("backend", "min ms", "p50 ms", "p90 ms", "p99 ms", "mean ms", "pairs P", "bound ms", "p50 / bound", "target"):
        table.add_column(col, justify="left" if col == "backend" else "right")
    for name, b in rep["backends"].items():
        target = f"<= {b['target_ratio']:g} {'met' if b['met'] else 'MISSED'}" if b["target_ratio"] else "-"
        table.add_row(name, *_fmt_stats(b["time"]), f"{b['pairs']:,}", f"{b['bound_ms']:.2f}", f"{b['ratio_p50']:.1f}", target)
    console.print(table)
    mach = rep["machine"]
    console.print(f"bound = 2 P C / R for {rep['threads']} thread(s), R = {rep['matmul_gflops']:.1f} GFLOP/s "
                  f"({rep['matmul_gflops_per_core']:.1f} per thread) = max(NumPy float32 matmul on {rep['matmul_threads']} "
                  f"BLAS thread(s), as many as the splatter: {rep['matmul_gflops_measured']:.1f}; {rep['threads']} x the "
                  f"1-thread rate {rep['matmul_gflops_1_thread']:.1f}), measured now; "
                  f"{mach['cpu']}, {mach['physical_cores']} physical cores, load avg {mach['load_avg_1_5_15']}",
                  highlight=False)
    cpu = "; ".join(f"{n} {b['cpu']['p50']:.1f} ms = {b['cpu_ratio_p50']:.1f}x" for n, b in rep["backends"].items())
    console.print(f"CPU time p50 against the 1-thread bound: {cpu}", highlight=False)
    if rep["matmul_contended"]:
        console.print(f"[yellow]note:[/yellow] multi-threaded BLAS ran under half the 1-thread rate per thread (busy "
                      f"cores), so R is {rep['threads']} x the 1-thread rate; on busy cores the splat's wall time "
                      f"suffers too: --threads 1 gives the cleanest figure", highlight=False)


def _write_json(path: Path, rep: dict) -> None:
    from gaussianbev.runtime.fileio import atomic_write_bytes

    try:
        atomic_write_bytes(path, (json.dumps(rep, indent=2) + "\n").encode())
    except OSError as e:
        raise UserError(f"{path}: cannot write ({e.strerror or e})") from None


def bench(
    model: Optional[Path] = typer.Option(None, "--model", help="Model directory written by `gbev export`."),
    preset: Optional[str] = typer.Option(None, "--preset", help="paper or tiny: export a random-weight model of it first."),
    ckpt: Optional[Path] = typer.Option(None, "--ckpt", help="Checkpoint of --model for --compare-torch "
                                        "(default: the export's source checkpoint next to the model dir)."),
    scene_dir: Optional[Path] = typer.Option(None, "--scene-dir", help="Frames to run (default: one synthetic frame)."),
    warmup: int = typer.Option(2, "--warmup", help="Unmeasured iterations first."),
    iters: Optional[int] = typer.Option(None, "--iters", help="Measured iterations (default 10)."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Measure for this many seconds instead of --iters."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="Threads for ONNX Runtime, the splatter "
                                          "and torch (default: the physical cores)."),
    splat: str = typer.Option("auto", "--splat", help=f"BeV splatter: {', '.join(SPLATTERS)}."),
    provider: str = typer.Option("cpu", "--provider", help=f"ONNX Runtime provider: {', '.join(PROVIDERS)}."),
    spin: Optional[bool] = typer.Option(None, "--spin/--no-spin", help="ONNX Runtime worker spinning "
                                        "(default: the pipeline's default)."),
    compare_torch: bool = typer.Option(False, "--compare-torch", help="Also time torch eager on the same weights and inputs."),
    splat_only: bool = typer.Option(False, "--splat-only", help="Time the splatter alone on the canonical workload."),
    seed: int = typer.Option(0, "--seed", help="Seed of the --splat-only workload."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write every figure to this JSON file."),
) -> None:
    """Time the runtime per stage (decode .. postprocess), optionally against torch eager."""
    from gaussianbev.runtime import bench as rb
    from rich.console import Console

    if splat not in SPLATTERS:
        raise UserError(f"--splat {splat!r}: choose from {', '.join(SPLATTERS)}")
    if provider not in PROVIDERS:
        raise UserError(f"--provider {provider!r}: choose from {', '.join(PROVIDERS)}")
    loop = rb.Loop(warmup=warmup, iters=iters, duration=duration)
    console = Console()
    base = {"format": rb.JSON_FORMAT, "command": ["gbev", *sys.argv[1:]],
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": rb.machine_info()}

    if splat_only:
        if model or preset or compare_torch:
            raise UserError("--splat-only times the splatter alone: drop --model / --preset / --compare-torch")
        backends = ["numpy", "numba"] if splat == "auto" and rb.numba_available() else [rb.resolve_splat(splat)]
        n_threads = threads or rb.physical_cores()
        splat_threads = rb.set_splat_threads("numba", n_threads) if "numba" in backends else None
        with console.status("timing the splatter (numba compiles on first use)"):
            rep = {**base, "kind": "splat-only", "settings": {"warmup": loop.warmup, "iters": loop.iters,
                                                              "duration": loop.duration, "splat_threads": splat_threads},
                   **rb.splat_bench(backends, loop, seed=seed, threads=n_threads)}
        rep["peak_rss_mib"] = rb.peak_rss_mib()
        _print_splat(console, rep)
        summary = "; ".join(f"{n} {b['time']['p50']:.1f} ms = {b['ratio_p50']:.1f}x the bound" for n, b in rep["backends"].items())
        console.print(f"splat-only, {rep['threads']} thread(s): {summary}", highlight=False)
        if json_out:
            _write_json(json_out, rep)
        return

    if model is not None and preset is not None:
        raise UserError("give --model or --preset, not both")
    if preset is not None:
        from gaussianbev.config import PRESETS  # torch-free

        if preset not in PRESETS:
            raise UserError(f"--preset {preset!r}: choose from {', '.join(PRESETS)}")
    if compare_torch or (preset is not None and model is None):
        _need_torch("--compare-torch" if compare_torch else "--preset (exporting a model)")
    with tempfile.TemporaryDirectory(prefix="gbev-bench-") as tmp:
        tmp = Path(tmp)
        weights = "checkpoint"
        if model is None and preset is not None:
            ckpt, model = _export_random(preset, tmp, console)
            weights = "random"
        elif model is None:
            from .infer_cmd import default_model_dir

            model = default_model_dir()
            if model is None:
                raise UserError("give --model DIR or --preset paper|tiny (no default model is shipped with this installation)")
        rep = _bench_pipeline(console, rb, base, model, ckpt, weights, scene_dir, tmp, loop, threads, splat, provider,
                              spin, compare_torch)
    _print_pipeline(console, rep)
    line = (f"{rep['model']['preset']}: end to end p50 {rep['e2e']['p50']:.1f} ms ({rep['fps']:.2f} fps), "
            f"splat {rep['stages']['splat']['p50']:.1f} ms ({rep['settings']['splat']}), "
            f"peak RSS {rep['peak_rss_mib']:.0f} MiB")
    if "torch" in rep:
        t = rep["torch"]
        line += (f"; torch eager p50 {t['e2e']['p50']:.1f} ms: speedup {t['speedup_p50']:.2f}x at p50, "
                 f"{t['speedup_mean']:.2f}x on means")
    console.print(line, highlight=False)
    if json_out:
        _write_json(json_out, rep)


def _bench_pipeline(console, rb, base, model, ckpt, weights, scene_dir, tmp, loop, threads, splat, provider, spin,
                    compare_torch) -> dict:
    from gaussianbev.runtime.pipeline import Pipeline
    from gaussianbev.runtime.scene_format import SceneDir

    kwargs = {} if spin is None else {"allow_spinning": spin}
    pipe = Pipeline(model, provider=provider, threads=threads, splat=splat, **kwargs)
    backend = rb.resolve_splat(splat)
    n_threads = pipe.session_config.intra_op_threads
    splat_threads = rb.set_splat_threads(backend, n_threads)
    if scene_dir is None:
        with console.status("generating a synthetic frame"):
            scene_dir = _synthetic_scene(tmp)
        scene_label = "synthetic (gaussianbev.synth, 1 frame, seed 0)"
    else:
        scene_label = str(scene_dir)
    decode = "images read from disk and decoded every iteration (page-cached reads)"
    scene = SceneDir(scene_dir)
    if not scene.frame_ids:
        raise UserError(f"{scene_dir}: scene dir has no frames")
    torch_fn = None
    if compare_torch:
        from gaussianbev.export.bench_torch import TorchEager

        ckpt = _torch_checkpoint(Path(model), pipe.manifest, ckpt)
        torch_fn = TorchEager(ckpt, n_threads)
        if torch_fn.cfg.to_dict() != pipe.manifest.config:
            raise UserError(f"{ckpt}: its model config differs from the one {model} was exported from")
    with console.status(f"timing {'runtime and torch eager, interleaved' if torch_fn else 'the runtime'}"):
        samples = rb.pipeline_bench(pipe, scene, loop, torch_fn)
    res = samples.last
    cam = scene.calib.cameras[0]
    m = pipe.manifest
    rep = {
        **base,
        "kind": "pipeline",
        "model": {"dir": str(model), "preset": m.config.get("name", "?"), "weights": weights,
                  "input_hw": list(pipe.input_hw), "cameras": len(scene.calib.cameras), "camera_wh": [cam.width, cam.height],
                  "gaussians": res.num_gaussians, "embed_dim": m.embed_dim, "bev_hw": list(m.bev_grid.shape),
                  "backbone": m.config.get("backbone")},
        "settings": {"provider": provider, "providers": list(pipe.providers), "threads": n_threads,
                     "splat_threads": splat_threads, "splat": backend, "allow_spinning": pipe.session_config.allow_spinning,
                     "warmup": loop.warmup, "iters": loop.iters, "duration": loop.duration, "decode": decode,
                     "scene": scene_label,
                     "frames": len(scene.frame_ids)},
        **rb.pipeline_report(samples),
        "splat_stats": res.splat_stats,
        "peak_rss_mib": rb.peak_rss_mib(),
    }
    if "torch" in rep:
        rep["torch"].update({"threads": torch_fn.threads, "checkpoint": str(ckpt),
                             "measures": "decode + preprocess + torch eager (generator, torch rasterizer, BeV head, "
                                         "sigmoid) in inference_mode, interleaved with the runtime"})
    return rep


def register(app: typer.Typer) -> None:
    app.command("bench")(bench)
