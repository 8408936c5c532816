"""Sensitivity of a model dir to INT8 quantization, per graph and per block group (docs/performance.md).

For each configuration (which graph, which groups stay float, which op types, which calibration
method) this quantizes with `gaussianbev.export.quantize` on the same calibration frames, measures
the IoU on validation frames through the runtime (`Pipeline.stream` + `Evaluator`, threshold 0.5,
all objects) and times each graph's ONNX Runtime session against the float one, interleaved, medians
of `--repeats` runs (wall and process CPU time), on the first calibration frame's inputs.
Torch-free. Prints a markdown table and writes every number to --json.

  python scripts/quantize_study.py --model runtime/default_model --calib-data CAL --val-data VAL \
      --frames 16 --threads 2 --json study.json [--only NAME,NAME] [--repeats 15]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gaussianbev.export import quantize as qz
from gaussianbev.runtime.engine.manifest import read_manifest, write_manifest
from gaussianbev.runtime.engine.ort_session import SessionConfig, create_session
from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.evaluation.evaluator import Evaluator, frames_with_gt

DECODE = ["generator.out", "generator.decode"]


def configs(groups: dict[str, list[str]]) -> list[dict]:
    """The study's configurations: graph alone, block groups alone, groups kept float, op types, methods."""
    gen_blocks = [g for g in groups["generator"] if g.count(".") >= 1 and not g.endswith((".out", ".se", ".silu"))
                  and g != "generator.decode"]
    head_blocks = [g for g in groups["head"] if not g.endswith(".out") and g != "head.other"]

    def alone(graph_blocks, block, extra_float=()):
        return [b for b in graph_blocks if b != block] + list(extra_float)

    c = [
        {"name": "G all", "graphs": ["generator"], "keep": []},
        {"name": "G -decode", "graphs": ["generator"], "keep": ["generator.decode"]},
        {"name": "G -decode -out", "graphs": ["generator"], "keep": DECODE},
        {"name": "G -decode -out -silu", "graphs": ["generator"], "keep": DECODE + ["generator.silu"]},
        {"name": "G -decode -out -se", "graphs": ["generator"], "keep": DECODE + ["generator.se"]},
        {"name": "G -decode -out -silu -se", "graphs": ["generator"],
         "keep": DECODE + ["generator.silu", "generator.se"]},
        {"name": "G Conv only -decode -out", "graphs": ["generator"], "keep": DECODE, "op_types": ["Conv"]},
        {"name": "G Conv+SiLU -decode -out", "graphs": ["generator"], "keep": DECODE,
         "op_types": ["Conv", "Sigmoid", "Mul"]},
        {"name": "G Conv+SiLU+Add -decode -out", "graphs": ["generator"], "keep": DECODE,
         "op_types": ["Conv", "Sigmoid", "Mul", "Add"]},
    ]
    c += [{"name": f"G only {b.split('.', 1)[1]}", "graphs": ["generator"], "keep": alone(gen_blocks, b, DECODE)}
          for b in gen_blocks]
    c += [
        {"name": "H all", "graphs": ["head"], "keep": []},
        {"name": "H -out", "graphs": ["head"], "keep": ["head.out"]},
        {"name": "H -heads", "graphs": ["head"], "keep": ["head.heads"]},
        {"name": "H Conv only -out", "graphs": ["head"], "keep": ["head.out"], "op_types": ["Conv"]},
    ]
    c += [{"name": f"H only {b.split('.', 1)[1]}", "graphs": ["head"], "keep": alone(head_blocks, b, ["head.out"])}
          for b in head_blocks]
    for method in qz.METHODS:
        c.append({"name": f"both default {method}", "graphs": ["generator", "head"],
                  "keep": list(qz.DEFAULT_KEEP_FLOAT),
                  "method": method, "op_types": list(qz.DEFAULT_OP_TYPES) or None})
    return c


def time_sessions(paths: dict[str, Path], feed: dict, threads: int, repeats: int) -> dict:
    """{name: {wall_ms, cpu_ms}} medians of interleaved runs (one run of each per round, after 2 warm-ups)."""
    cfg = SessionConfig(threads=threads, save_optimized=False)
    sess = {k: create_session(p, cfg) for k, p in paths.items()}
    wall = {k: [] for k in sess}
    cpu = {k: [] for k in sess}
    for r in range(repeats + 2):
        for k, s in sess.items():
            t0, c0 = time.perf_counter(), time.process_time()
            s.run(None, feed)
            if r >= 2:
                wall[k].append(time.perf_counter() - t0)
                cpu[k].append(time.process_time() - c0)
    return {k: {"wall_ms": 1e3 * float(np.median(wall[k])), "cpu_ms": 1e3 * float(np.median(cpu[k]))} for k in sess}


def evaluate(model_dir: Path, source, threads: int) -> dict:
    pipe = Pipeline(model_dir, threads=threads, splat="auto", save_optimized=False)
    ev = Evaluator(source, pipe.grid, 0, pipe.threshold)
    for fr in pipe.stream(source, with_gt=True):
        ev.add(fr)
    return {k: float(v) for k, v in ev.acc.iou().items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--calib-data", type=Path, required=True)
    ap.add_argument("--val-data", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=qz.DEFAULT_FRAMES)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--only", default=None, help="comma-separated configuration names (or name prefixes)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import onnx

    from gaussianbev.runtime.engine.options import resolve_model_dir

    src = resolve_model_dir(args.model)
    groups = {g: qz.all_groups(onnx.load(str(src / f)), g) for g, f in qz.GRAPHS.items()}
    pipe = Pipeline(src, threads=args.threads, save_optimized=False)
    t0 = time.perf_counter()
    calib = qz.collect_calibration(pipe, args.calib_data, args.frames)
    print(f"calibration: {len(calib.frame_names)} frames in {calib.seconds:.1f} s", file=sys.stderr)
    source = frames_with_gt(args.val_data)
    float_iou = evaluate(src, source, args.threads)
    print(f"float IoU {float_iou}", file=sys.stderr)
    feeds = {"generator": calib.generator_feeds[0], "head": {"bev": calib.bev[0]}}
    todo = configs(groups)
    if args.only:
        want = [w.strip() for w in args.only.split(",")]
        todo = [c for c in todo if any(c["name"] == w or c["name"].startswith(w) for w in want)]
    rows = []

    def save():
        if args.json:
            from gaussianbev.runtime.evaluation.bench import machine_info

            args.json.write_text(json.dumps({"command": sys.argv, "float_iou": float_iou, "rows": rows,
                                             "groups": groups,
                                             "calibration": calib.record(), "threads": args.threads,
                                             "machine": machine_info(), "seconds": time.perf_counter() - t0},
                                            indent=1) + "\n")

    with tempfile.TemporaryDirectory(prefix="gbev-qstudy-") as tmp:
        for n, c in enumerate(todo):
            d = Path(tmp) / f"m{n}"
            d.mkdir()
            method = c.get("method", qz.DEFAULT_METHOD)
            rec = {}
            try:
                for g, f in qz.GRAPHS.items():
                    if g in c["graphs"]:
                        feed_list = (qz.per_camera(calib.generator_feeds) if g == "generator"
                                     else [{"bev": b} for b in calib.bev])
                        r = qz.quantize_graph(src / f, d / f, g, feed_list, method, c["keep"], c.get("op_types"))
                        rec[g] = r.record()
                    else:
                        (d / f).write_bytes((src / f).read_bytes())
            except Exception as e:  # a calibrator that fails on this graph is a result too
                rows.append({**c, "method": method, "error": f"{type(e).__name__}: {e}"})
                print(f"{c['name']}: FAILED {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                save()
                continue
            m = read_manifest(src)
            m.precision = {g: ("int8" if g in c["graphs"] else "float32") for g in qz.GRAPHS}
            write_manifest(d, m)
            iou = evaluate(d, source, args.threads)
            times = {}
            for g in c["graphs"]:
                t = time_sessions({"float": src / qz.GRAPHS[g], "int8": d / qz.GRAPHS[g]}, feeds[g], args.threads,
                                  args.repeats)
                times[g] = {**t, "speedup_wall": t["float"]["wall_ms"] / t["int8"]["wall_ms"],
                            "speedup_cpu": t["float"]["cpu_ms"] / t["int8"]["cpu_ms"]}
            row = {**c, "method": method, "iou": iou, "drop": {k: float_iou[k] - iou[k] for k in iou},
                   "times": times, "quantize": rec}
            rows.append(row)
            tm = "; ".join(f"{g} {t['float']['wall_ms']:.1f} -> {t['int8']['wall_ms']:.1f} ms"
                           for g, t in times.items())
            qs = "+".join(f"{v['seconds']:.0f}" for v in rec.values())
            print(f"{c['name']}: drop veh {row['drop']['vehicle']:.2f} driv {row['drop']['drivable_area']:.2f} "
                  f"lane {row['drop']['lane_boundary']:.2f}; {tm}; quantized in {qs} s", file=sys.stderr, flush=True)
            save()
    print("| configuration | graph ms float -> int8 (wall, speedup; CPU speedup) | vehicle | drivable | lane "
          "| drop (v / d / l) |")
    print("|---|---|---:|---:|---:|---|")
    print(f"| float | - | {float_iou['vehicle']:.2f} | {float_iou['drivable_area']:.2f} | "
          f"{float_iou['lane_boundary']:.2f} | - |")
    for r in rows:
        if "error" in r:
            print(f"| {r['name']} ({r['method']}) | failed: {r['error'][:80]} | | | | |")
            continue
        tm = "; ".join(f"{g} {t['float']['wall_ms']:.1f} -> {t['int8']['wall_ms']:.1f} ({t['speedup_wall']:.2f}x; "
                       f"{t['speedup_cpu']:.2f}x)" for g, t in r["times"].items())
        i, dr = r["iou"], r["drop"]
        print(f"| {r['name']} ({r['method']}) | {tm} | {i['vehicle']:.2f} | {i['drivable_area']:.2f} | "
              f"{i['lane_boundary']:.2f} | {dr['vehicle']:+.2f} / {dr['drivable_area']:+.2f} / "
              f"{dr['lane_boundary']:+.2f} |")
    save()


if __name__ == "__main__":
    main()
