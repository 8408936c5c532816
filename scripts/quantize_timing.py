"""Per-graph latency of several quantization configurations, all interleaved in one loop.

`quantize_study.py` times each configuration against the float graph in its own short loop, so a
busy spell of the shared machine moves whole rows. Here every variant of a graph (float + each
configuration) runs once per round, round after round, and the medians over --rounds compare them
under the same load. Torch-free.

  python scripts/quantize_timing.py --model runtime/default_model --calib-data CAL --frames 16 --threads 2 \
      --rounds 40 --configs "G all,G -decode -out,..." [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from quantize_study import configs

from gaussianbev.export import quantize as qz
from gaussianbev.runtime.engine.ort_session import SessionConfig, create_session
from gaussianbev.runtime.engine.pipeline import Pipeline


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--calib-data", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=qz.DEFAULT_FRAMES)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--configs", required=True, help="comma-separated names of quantize_study.configs()")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import onnx

    from gaussianbev.runtime.engine.options import resolve_model_dir

    src = resolve_model_dir(args.model)
    groups = {g: qz.all_groups(onnx.load(str(src / f)), g) for g, f in qz.GRAPHS.items()}
    pipe = Pipeline(src, threads=args.threads, save_optimized=False)
    calib = qz.collect_calibration(pipe, args.calib_data, args.frames)
    by_name = {c["name"]: c for c in configs(groups)}
    want = [w.strip() for w in args.configs.split(",") if w.strip()]
    feeds = {"generator": calib.generator_feeds[0], "head": {"bev": calib.bev[0]}}
    cfg = SessionConfig(threads=args.threads, save_optimized=False)
    out = {}
    with tempfile.TemporaryDirectory(prefix="gbev-qtime-") as tmp:
        for graph, file in qz.GRAPHS.items():
            paths = {"float": src / file}
            for n, name in enumerate(want):
                c = by_name[name]
                if graph not in c["graphs"]:
                    continue
                d = Path(tmp) / f"{graph}{n}.onnx"
                f = qz.per_camera(calib.generator_feeds) if graph == "generator" else [{"bev": b} for b in calib.bev]
                qz.quantize_graph(src / file, d, graph, f, c.get("method", qz.DEFAULT_METHOD), c["keep"],
                                  c.get("op_types"))
                paths[name] = d
            if len(paths) == 1:
                continue
            sess = {k: create_session(p, cfg) for k, p in paths.items()}
            wall = {k: [] for k in sess}
            cpu = {k: [] for k in sess}
            for r in range(args.rounds + 3):
                for k, s in sess.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    s.run(None, feeds[graph])
                    if r >= 3:
                        wall[k].append(time.perf_counter() - t0)
                        cpu[k].append(time.process_time() - c0)
            base_w, base_c = np.median(wall["float"]), np.median(cpu["float"])
            out[graph] = {}
            for k in sess:
                w, c = float(np.median(wall[k])), float(np.median(cpu[k]))
                out[graph][k] = {"wall_ms_p50": 1e3 * w, "cpu_ms_p50": 1e3 * c,
                                 "wall_ms_min": 1e3 * float(np.min(wall[k])),
                                 "speedup_wall": float(base_w / w), "speedup_cpu": float(base_c / c)}
                print(f"| {graph} | {k} | {1e3 * w:.1f} | {1e3 * float(np.min(wall[k])):.1f} | {base_w / w:.2f}x | "
                      f"{1e3 * c:.1f} | {base_c / c:.2f}x |", flush=True)
    if args.json:
        from gaussianbev.runtime.evaluation.bench import machine_info

        args.json.write_text(json.dumps({"command": sys.argv, "rows": out, "machine": machine_info(),
                                         "rounds": args.rounds, "threads": args.threads}, indent=1) + "\n")


if __name__ == "__main__":
    main()
