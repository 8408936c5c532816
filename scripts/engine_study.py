"""Per-graph latency by precision and engine: ONNX Runtime float32 / INT8 QDQ, OpenVINO bf16 / f32 / INT8.

For one float model dir and its `gbev quantize` twin, each graph runs on one real input (the first
frame of --scene-dir through the runtime's preprocessing; the head on that frame's splatted BeV map)
in every engine, interleaved round by round, medians of --repeats (wall ms), --threads threads.
OpenVINO (optional: `pip install openvino`) reads the .onnx files directly; its models are reshaped
to the input's static shape first (a dynamic camera axis costs it dearly), with
INFERENCE_NUM_THREADS = --threads, PERFORMANCE_HINT LATENCY, and INFERENCE_PRECISION_HINT bf16 (its
default on AMX CPUs) or f32. Prints a markdown table; --json writes every number.

  python scripts/engine_study.py --float DIR --int8 DIR_Q [--scene-dir S] --threads 2 --repeats 15
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gaussianbev.runtime.engine.manifest import GENERATOR_FILE, HEAD_FILE
from gaussianbev.runtime.engine.ort_session import SessionConfig, create_session
from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.scene.scene_format import SceneDir


def ort_runner(path: Path, threads: int):
    s = create_session(path, SessionConfig(threads=threads, save_optimized=False))
    return lambda feed: s.run(None, feed)


def ov_runner(path: Path, feed: dict, threads: int, precision: str):
    import openvino as ov

    core = ov.Core()
    model = core.read_model(str(path))
    model.reshape({k: list(v.shape) for k, v in feed.items()})
    cfg = {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": precision}
    compiled = core.compile_model(model, "CPU", cfg)
    req = compiled.create_infer_request()
    return lambda f: req.infer(f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--float", dest="float_dir", type=Path, required=True)
    ap.add_argument("--int8", dest="int8_dir", type=Path, required=True)
    ap.add_argument("--scene-dir", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-openvino", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    pipe = Pipeline(args.float_dir, threads=args.threads, save_optimized=False)
    with tempfile.TemporaryDirectory() as tmp:
        scene_dir = args.scene_dir
        if scene_dir is None:
            from gaussianbev.data.synth import generate_scene_dir

            scene_dir = Path(tmp) / "scene"
            generate_scene_dir(scene_dir, frames=1, seed=0)
        scene = SceneDir(scene_dir)
        x, k, c2e = pipe.preprocess(scene.load_images(scene.frame_ids[0]), scene.calib)
    bev, _ = pipe.splat(pipe.gaussians(x, k, c2e))
    feeds = {"generator": {"images": x, "K": k, "cam2ego": c2e}, "head": {"bev": bev[None].astype(np.float32)}}
    ref = {"generator": pipe.gaussians(x, k, c2e), "head": pipe.head_logits(bev)}
    rows = {}
    for graph, file in (("generator", GENERATOR_FILE), ("head", HEAD_FILE)):
        feed = feeds[graph]
        runners = {"ORT float32": ort_runner(args.float_dir / file, args.threads),
                   "ORT int8 (QDQ)": ort_runner(args.int8_dir / file, args.threads)}
        if not args.no_openvino:
            try:
                runners["OpenVINO bf16"] = ov_runner(args.float_dir / file, feed, args.threads, "bf16")
                runners["OpenVINO f32"] = ov_runner(args.float_dir / file, feed, args.threads, "f32")
                runners["OpenVINO int8 (QDQ)"] = ov_runner(args.int8_dir / file, feed, args.threads, "bf16")
            except ImportError:
                print("openvino not installed: ONNX Runtime only", file=sys.stderr)
        times = {name: [] for name in runners}
        outs = {}
        for r in range(args.repeats + 2):
            for name, run in runners.items():
                t0 = time.perf_counter()
                out = run(feed)
                if r >= 2:
                    times[name].append(time.perf_counter() - t0)
                outs[name] = out
        rows[graph] = {}
        for name in runners:
            out = outs[name]
            vals = list(out.values()) if isinstance(out, dict) or hasattr(out, "values") else list(out)
            first = np.asarray(vals[0]).reshape(-1)
            want = np.asarray(list(ref[graph].values())[0]).reshape(-1) if graph == "generator" else \
                ref[graph]["seg"].reshape(-1)
            diff = float(np.max(np.abs(first - want))) if first.shape == want.shape else None
            rows[graph][name] = {"ms_p50": 1e3 * float(np.median(times[name])),
                                 "ms_min": 1e3 * float(np.min(times[name])),
                                 "max_abs_diff_first_output": diff}
            print(f"{graph:9s} {name:22s} p50 {rows[graph][name]['ms_p50']:8.1f} ms  "
                  f"min {rows[graph][name]['ms_min']:8.1f}"
                  f"  |d first output| {diff}", file=sys.stderr, flush=True)
    print("| graph | engine / precision | p50 ms | min ms | vs ORT float32 (p50) |")
    print("|---|---|---:|---:|---:|")
    for graph, r in rows.items():
        base = r["ORT float32"]["ms_p50"]
        for name, v in r.items():
            print(f"| {graph} | {name} | {v['ms_p50']:.1f} | {v['ms_min']:.1f} | {base / v['ms_p50']:.2f}x |")
    if args.json:
        from gaussianbev.runtime.evaluation.bench import machine_info

        args.json.write_text(json.dumps({"command": sys.argv, "rows": rows, "machine": machine_info(),
                                         "threads": args.threads, "repeats": args.repeats}, indent=1) + "\n")


if __name__ == "__main__":
    main()
