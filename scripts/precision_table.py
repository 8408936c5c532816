"""End to end and per graph, every precision x engine of one model against torch eager, interleaved.

Contenders (each timed end to end from the preprocessed frame: generator, splat, head, sigmoid; the
runtime's per-stage timings give the graphs): ONNX Runtime float32 (the float model dir), ONNX Runtime
INT8 (its `gbev quantize` twin), OpenVINO bf16 on the float dir (optional), torch eager float32 and
torch eager under bfloat16 autocast (the checkpoint; `export/bench_torch.TorchEager`). One round runs
each once, in an order that rotates every round; medians over --rounds after 2 warm-up rounds.

  python scripts/precision_table.py --float DIR --int8 DIR_Q --ckpt CKPT [--rounds 15] [--threads 2] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# As in `gbev bench` (where the numba splatter sets it before torch loads): OpenMP threads sleep after a
# parallel region instead of spinning, so torch's workers do not steal the cores from whatever runs next.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.engine.result import Timings
from gaussianbev.runtime.scene.scene_format import SceneDir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--float", dest="float_dir", type=Path, required=True)
    ap.add_argument("--int8", dest="int8_dir", type=Path, required=True)
    ap.add_argument("--ckpt", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--no-openvino", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    pipes = {"ORT float32": Pipeline(args.float_dir, threads=args.threads),
             "ORT int8": Pipeline(args.int8_dir, threads=args.threads)}
    if not args.no_openvino:
        pipes["OpenVINO bf16"] = Pipeline(args.float_dir, threads=args.threads, engine="openvino")
    base = pipes["ORT float32"]
    with tempfile.TemporaryDirectory() as tmp:
        from gaussianbev.data.synth import generate_scene_dir

        generate_scene_dir(Path(tmp) / "s", frames=1, seed=0)
        scene = SceneDir(Path(tmp) / "s")
        x, k, c2e = base.preprocess(scene.load_images(scene.frame_ids[0]), scene.calib)
    def runner(p):
        return lambda t: p.run_arrays(x, k, c2e, t).probs

    runs = {name: runner(p) for name, p in pipes.items()}
    if args.ckpt:
        from gaussianbev.export.bench_torch import TorchEager

        t32 = TorchEager(args.ckpt, args.threads)
        tbf = t32.with_bf16()
        runs["torch float32"] = lambda t: t32(x, k, c2e)
        runs["torch bf16 autocast"] = lambda t: tbf(x, k, c2e)
    names = list(runs)
    e2e = {n: [] for n in names}
    stages = {n: {"generator": [], "splat": [], "head": []} for n in pipes}
    probs = {}
    for r in range(args.rounds + 2):
        order = names[r % len(names):] + names[:r % len(names)]
        for n in order:
            t = Timings()
            t0 = time.perf_counter()
            probs[n] = runs[n](t)
            dt = time.perf_counter() - t0
            if r >= 2:
                e2e[n].append(dt)
                if n in stages:
                    for s in stages[n]:
                        stages[n][s].append(t[s])
    ref = probs["ORT float32"]
    out = {}
    for n in names:
        med = 1e3 * float(np.median(e2e[n]))
        out[n] = {"e2e_ms_p50": med, "max_abs_diff_probs_vs_ort_float32": float(np.max(np.abs(probs[n] - ref)))}
        if n in stages:
            out[n].update({f"{s}_ms_p50": 1e3 * float(np.median(v)) for s, v in stages[n].items()})
    print("| contender | generator ms | splat ms | head ms | end to end ms | vs torch fp32 | vs torch bf16 |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for n, v in out.items():
        vs = [f"{out[t]['e2e_ms_p50'] / v['e2e_ms_p50']:.2f}x" if t in out else "-" for t in ("torch float32",
                                                                                             "torch bf16 autocast")]
        g = [f"{v[s + '_ms_p50']:.1f}" if s + "_ms_p50" in v else "-" for s in ("generator", "splat", "head")]
        print(f"| {n} | {' | '.join(g)} | {v['e2e_ms_p50']:.1f} | {vs[0]} | {vs[1]} |")
    if args.json:
        from gaussianbev.runtime.evaluation.bench import machine_info

        args.json.write_text(json.dumps({"command": sys.argv, "rows": out, "rounds": args.rounds,
                                         "threads": args.threads, "machine": machine_info()}, indent=1) + "\n")


if __name__ == "__main__":
    main()
