"""Exactness, IoU, latency and memory of the single-graph model.onnx against the three-piece pipeline.

    python scripts/single_graph_report.py [--out docs/single_graph.json] [--repeats 20] [--skip-paper]

1. Exactness of the splat graph alone against numba: the canonical workload (`splat.workload`) and the
   gaussians of 20 validation frames of the shipped model; max abs difference over the map's scale.
2. IoU on the validation split (the model card's: `gbev synth --seed 1000 --frames 60`) of
   `--splat graph` against `--splat numba`, float32 and INT8.
3. Latency, interleaved in one process (medians over --repeats frames each, the same preprocessed
   input): three-piece with numba against model.onnx, on the shipped tiny model and a random-weight
   paper-preset export; model.onnx's time split by op and by part (its node names carry the prefixes
   generator/, splat/, head/).
4. Peak RSS of each, in a fresh process per pipeline.
Writes the JSON and prints the tables docs/deployment.md quotes. Needs the train, fast and graph extras.
"""

from __future__ import annotations

import argparse
import collections
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
VAL = ROOT / "build" / "single_graph" / "val"


def val_split() -> Path:
    if not (VAL / "calib.json").is_file():
        subprocess.run(["gbev", "synth", "--out", str(VAL), "--frames", "60", "--seed", "1000", "--overwrite"],
                       check=True)
    return VAL


def exactness(val: Path) -> dict:
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.scene.scene_format import SceneDir
    from gaussianbev.runtime.splat import get_splatter
    from gaussianbev.runtime.splat.workload import canonical_workload

    numba, graph = get_splatter("numba"), get_splatter("graph")
    wl = canonical_workload(0)
    ref, rs = numba(*wl.arrays(), wl.grid)
    bev, gs = graph(*wl.arrays(), wl.grid)
    out = {"canonical": {"max_abs_diff": float(np.abs(bev - ref).max()), "scale": float(np.abs(ref).max()),
                         "stats_equal": rs == gs, "pairs": rs.pairs_composited}}
    pipe = Pipeline.open(None, splat="numba", threads=2)
    sd = SceneDir(val)
    rel = []
    for fid in sd.frame_ids[:20]:
        x, k, c2e = pipe.preprocess(sd.load_images(fid), sd.calib)
        g = pipe.gaussians(x, k, c2e)
        arrays = [g[n] for n in ("positions", "scales", "rotations", "opacities", "features")]
        ref, rs = numba(*arrays, pipe.grid)
        bev, gs = graph(*arrays, pipe.grid)
        rel.append(float(np.abs(bev - ref).max() / np.abs(ref).max()))
        assert rs == gs, (fid, rs, gs)
    out["shipped_frames"] = {"frames": len(rel), "max_rel_diff": max(rel), "median_rel_diff": float(np.median(rel))}
    return out


def iou(val: Path) -> dict:
    from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIRS
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.evaluation.evaluator import evaluate_pipeline, frames_with_gt

    out = {}
    for precision, model_dir in DEFAULT_MODEL_DIRS.items():
        res = {}
        for splat in ("numba", "graph"):
            pipe = Pipeline.open(model_dir, splat=splat, threads=2)
            res[splat] = evaluate_pipeline(pipe, frames_with_gt(val), 0, 0.5)["iou"]
        res["max_abs_diff"] = max(abs(res["graph"][c] - res["numba"][c]) for c in res["numba"])
        out[precision] = res
    return out


def op_profile(model_file: Path, feeds: dict, threads: int, runs: int = 5) -> dict:
    """ms per run of model.onnx by part (generator/, splat/, head/ node-name prefixes) and its top ops."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.enable_profiling = True
    so.profile_file_prefix = str(Path(tempfile.mkdtemp()) / "ort")
    so.log_severity_level = 3
    s = ort.InferenceSession(str(model_file), so, providers=["CPUExecutionProvider"])
    for _ in range(runs + 1):
        s.run(None, feeds)
    events = json.loads(Path(s.end_profiling()).read_text())
    parts, ops = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time"):
            continue
        name, op = e["name"], e["args"]["op_name"]
        part = name.split("/")[0] if "/" in name else "other"
        if part == "splat" and op == "Loop":
            continue  # its body's nodes are counted themselves
        parts[part] += e["dur"]
        ops[f"{part}:{op}"] += e["dur"]
    n = runs + 1
    return {"by_part_ms": {k: v / n / 1e3 for k, v in parts.most_common()},
            "top_ops_ms": {k: v / n / 1e3 for k, v in ops.most_common(12)}}


def latency(model_dir: Path, label: str, repeats: int, threads: int) -> dict:
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.scene.scene_format import SceneDir

    three = Pipeline.open(model_dir, splat="numba", threads=threads)
    graph = Pipeline.open(model_dir, splat="graph", threads=threads)
    sd = SceneDir(val_split())
    fid = sd.frame_ids[0]
    x, k, c2e = three.preprocess(sd.load_images(fid), sd.calib)
    times = {"three_piece_numba": [], "model_onnx": []}
    stages = collections.defaultdict(list)
    for i in range(repeats + 2):  # two warm-up rounds, then interleaved
        for key, pipe in (("three_piece_numba", three), ("model_onnx", graph)):
            t0 = time.perf_counter()
            res = pipe.run_arrays(x, k, c2e)
            dt = time.perf_counter() - t0
            if i >= 2:
                times[key].append(dt)
                if key == "three_piece_numba":
                    for s in ("generator", "splat", "head"):
                        stages[s].append(res.timings[s])
    med = {k: float(np.median(v) * 1e3) for k, v in times.items()}
    return {"model": label, "threads": threads, "repeats": repeats, "median_ms": med,
            "ratio_graph_over_three_piece": med["model_onnx"] / med["three_piece_numba"],
            "three_piece_stages_median_ms": {s: float(np.median(v) * 1e3) for s, v in stages.items()},
            "model_onnx_profile": op_profile(graph.model_file, {"images": x, "K": k, "cam2ego": c2e}, threads),
            "gaussians": int(x.shape[0] * three.manifest.num_gaussians_per_camera)}


# the bench's peak_rss_mib: VmHWM, not ru_maxrss (Linux carries that over from the parent through fork and exec)
RSS_CHILD = """
import sys
from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.evaluation.bench import peak_rss_mib
from gaussianbev.runtime.scene.scene_format import SceneDir
pipe = Pipeline.open(sys.argv[1], splat=sys.argv[2], threads=int(sys.argv[3]))
sd = SceneDir(sys.argv[4])
for fid in sd.frame_ids[:5]:
    pipe.run(sd.load_images(fid), sd.calib)
print(peak_rss_mib())
"""


def peak_rss(model_dir: Path, threads: int) -> dict:
    out = {}
    for splat in ("numba", "graph"):
        res = subprocess.run([sys.executable, "-c", RSS_CHILD, str(model_dir), splat, str(threads), str(val_split())],
                             capture_output=True, text=True, check=True)
        out[splat] = float(res.stdout.strip().splitlines()[-1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "single_graph.json")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-paper", action="store_true", help="no paper-preset latency (its export takes minutes)")
    ap.add_argument("--only", choices=("exactness", "iou", "latency", "rss"), action="append")
    args = ap.parse_args()
    from gaussianbev.runtime import cpu_features
    from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIR

    parts = set(args.only or ("exactness", "iou", "latency", "rss"))
    report = json.loads(args.out.read_text()) if args.out.is_file() else {}
    report["machine"] = {"cpu": cpu_features.cpu_model(), "flags": sorted(
        f for f in cpu_features.cpu_flags() if f in ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16"))}
    report["command"] = " ".join(["python", "scripts/single_graph_report.py", *sys.argv[1:]])
    val = val_split()
    if "exactness" in parts:
        report["exactness"] = exactness(val)
        print("exactness", json.dumps(report["exactness"]))
    if "iou" in parts:
        report["iou"] = iou(val)
        print("iou", json.dumps(report["iou"]))
    if "latency" in parts:
        report["latency"] = {"tiny": latency(DEFAULT_MODEL_DIR, "shipped default model (tiny)", args.repeats,
                                             args.threads)}
        print("latency tiny", json.dumps(report["latency"]["tiny"]))
        if not args.skip_paper:
            from rich.console import Console

            from gaussianbev.export.random_export import export_random_in_child

            with tempfile.TemporaryDirectory() as tmp:
                _, paper_dir, _ = export_random_in_child("paper", Path(tmp), Console(stderr=True).status)
                report["latency"]["paper"] = latency(paper_dir, "paper preset, random weights", args.repeats,
                                                     args.threads)
                if "rss" in parts:
                    report["peak_rss_mib_paper"] = peak_rss(paper_dir, args.threads)
            print("latency paper", json.dumps(report["latency"]["paper"]))
    if "rss" in parts:
        report["peak_rss_mib_tiny"] = peak_rss(DEFAULT_MODEL_DIR, args.threads)
        print("rss", report["peak_rss_mib_tiny"], report.get("peak_rss_mib_paper"))
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
