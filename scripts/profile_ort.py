"""Where ONNX Runtime spends a model directory's time: per op type and the slowest nodes.

Runs generator.onnx and head.onnx of a `gbev export` directory with the runtime's own session
options (`runtime.engine.ort_session.session_options`) plus ORT's profiler, on the export's sample inputs
(generator) and a random BeV map (head), and prints milliseconds per run. The source of the
"What dominates" figures in docs/performance.md:

    python scripts/profile_ort.py DIR --threads 1        # DIR: e.g. what `gbev bench --preset paper` exports
    python scripts/profile_ort.py DIR --threads 1 --ckpt CKPT   # also torch eager's generator and head

With --ckpt (the export's checkpoint) it also times torch eager's generator and BeV head on the same
inputs and thread count (median of --runs, after a warm-up), for the per-graph comparison.
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

from gaussianbev.config import ModelConfig
from gaussianbev.export.onnx_export import sample_inputs
from gaussianbev.runtime.engine.manifest import read_manifest
from gaussianbev.runtime.engine.ort_session import SessionConfig, session_options


def profile(path: Path, arrays: tuple[np.ndarray, ...], threads: int, runs: int, prefix: str) -> list[dict]:
    """Kernel events of `runs` runs of the graph at `path` on `arrays` (its inputs, in order)."""
    so = session_options(SessionConfig(threads=threads))
    so.enable_profiling = True
    so.profile_file_prefix = prefix
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    feed = {i.name: a for i, a in zip(sess.get_inputs(), arrays)}
    sess.run(None, feed)  # warm-up: its events are dropped below
    for _ in range(runs):
        sess.run(None, feed)
    events = json.loads(Path(sess.end_profiling()).read_text())
    nodes = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    return nodes[len(nodes) // (runs + 1):]


def report(name: str, nodes: list[dict], runs: int, top: int) -> None:
    by_op, by_node, shapes = collections.Counter(), collections.Counter(), {}
    for e in nodes:
        by_op[e["args"].get("op_name", "?")] += e["dur"]
        by_node[e["name"]] += e["dur"]
        shapes[e["name"]] = e["args"].get("input_type_shape")
    total = sum(by_op.values()) / runs / 1e3
    print(f"{name}: {total:.0f} ms of kernels per run")
    for op, us in by_op.most_common(top):
        print(f"  {op:24s} {us / runs / 1e3:8.1f} ms")
    print("  slowest nodes:")
    for node, us in by_node.most_common(top):
        print(f"  {us / runs / 1e3:8.1f} ms  {node.removesuffix('_kernel_time')[:40]:40s} {shapes[node]}")


def torch_times(ckpt: Path, threads: int, runs: int, inputs, bev: np.ndarray) -> dict[str, float]:
    import time

    import torch

    from gaussianbev.export.bench_torch import TorchEager

    model = TorchEager(ckpt, threads).model

    def median_ms(fn) -> float:
        fn()
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return float(np.median(times)) * 1e3

    with torch.inference_mode():
        bev_t = torch.from_numpy(bev)
        return {"generator": median_ms(lambda: model.generator(*inputs)),
                "head": median_ms(lambda: model.bev_head(bev_t))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--ckpt", type=Path, help="the export's checkpoint: also time torch eager")
    args = ap.parse_args()
    manifest = read_manifest(args.model_dir)
    cfg = ModelConfig.from_dict(manifest.config)
    images, k, cam2ego = sample_inputs(cfg, 6)
    with tempfile.TemporaryDirectory() as tmp:
        gen_inputs = (images.numpy(), k.numpy(), cam2ego.numpy())
        nodes = profile(args.model_dir / "generator.onnx", gen_inputs, args.threads, args.runs, f"{tmp}/gen")
        report("generator", nodes, args.runs, args.top)
        bev = np.random.default_rng(0).standard_normal((1, cfg.embed_dim) + cfg.bev.shape).astype(np.float32)
        nodes = profile(args.model_dir / "head.onnx", (bev,), args.threads, args.runs, f"{tmp}/head")
        report("head", nodes, args.runs, args.top)
    if args.ckpt:
        for graph, ms in torch_times(args.ckpt, args.threads, args.runs, (images, k, cam2ego), bev).items():
            print(f"torch eager {graph}: {ms:.0f} ms (median of {args.runs})")


if __name__ == "__main__":
    main()
