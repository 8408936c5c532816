"""Write the INT8 section of docs/model-card.md from runtime/default_model_int8/manifest.json.

The float card is rewritten by scripts/ship_default_model.py whenever the float model is retrained,
and the INT8 twin is rebuilt after it (scripts/build_default_model_int8.sh runs this last), so the
section comes from what `gbev quantize` recorded rather than from a hand edit that can go stale.
It refuses an INT8 manifest whose source hashes are not the shipped float model's files. Torch-free.

Usage: python scripts/model_card_int8.py [--int8 DIR] [--float DIR] [--card FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
HEADING = "## The INT8 model"
LIMIT_MB = 20.0  # the package's size limit for both model dirs together (tests/test_default_model.py)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def _size_mb(model_dir: Path) -> dict[str, float]:
    return {p.name: p.stat().st_size / 1e6 for p in sorted(model_dir.iterdir())
            if p.is_file() and not p.name.startswith(".") and "ort-opt" not in p.name}


def render(int8_dir: Path, float_dir: Path) -> str:
    q = json.loads((int8_dir / "manifest.json").read_text())["quantization"]
    src = q["source_model"]["files"]
    for name, digest in src.items():
        if _sha256(float_dir / name) != digest:
            raise SystemExit(f"{int8_dir / 'manifest.json'}: quantized from another {name} than {float_dir / name}; "
                             "rebuild it with bash scripts/build_default_model_int8.sh")
    cal, val = q["calibration"], q["validation"]
    classes = list(val["iou_float"])
    rows = [("float32 (`runtime/default_model`)", val["iou_float"]),
            ("INT8 (`runtime/default_model_int8`)", val["iou_quantized"]),
            ("drop (float - INT8)", val["iou_drop"])]
    table = "\n".join(f"| {title} | " + " | ".join(_fmt(r[c]) for c in classes) + " |" for title, r in rows)
    worst = max(val["iou_drop"].values())
    ms = val["compute_ms_p50"]
    sizes, float_sizes = _size_mb(int8_dir), _size_mb(float_dir)
    int8_total, both = sum(sizes.values()), sum(sizes.values()) + sum(float_sizes.values())
    graphs = ", ".join(f"{name.removesuffix('.onnx')} {mb:.1f} MB"
                       for name, mb in sizes.items() if name.endswith(".onnx"))
    kept = ", ".join(f"`{k}`" for k in q["keep_float"])
    meta = cal["scene_meta"]
    only = [o.split(".", 1) for o in q.get("op_types") or []]
    rr = " in a 7-bit range (exact on CPUs with or without VNNI)" if q.get("reduce_range") else ""
    cpu = val.get("cpu")
    where = (f" on {cpu['model']}, {'with' if cpu['exact_int8_dot'] else 'without'} VNNI") if cpu else ""
    ops = "".join(f"; in the {g} only {op} is quantized" for g, op in only)
    return f"""{HEADING} (`runtime/default_model_int8/`)

The float model above quantized by `gbev quantize` (ONNX Runtime static INT8, {q['quant_format']}, per-channel
{'INT8' if q['weight_type'] == 'QInt8' else q['weight_type']} weights{rr}, \
{q['activation_type'].removeprefix('Q').upper()} activations; `bash scripts/build_default_model_int8.sh`
rebuilds it, torch-free, and writes this section from its manifest). Its `manifest.json` records all of
this under `precision` and `quantization`, including the frame-list sha256s of both splits. `gbev infer`,
`eval`, `bench` and `demo` run it with `--precision int8` (the float model by default), or `--model
runtime/default_model_int8` like any model dir.

- Calibration: {cal['frames']} frames of `{cal['data']}` ({meta.get('generator')} version {meta.get('version')},
  seed {meta.get('seed')}, a seed no model trained or validated on); {q['method']} calibration
  ({json.dumps(q.get('calibrator_options', {}))}; the method is chosen in docs/performance.md, "Low precision").
- Kept float: {kept} (the generator's decoding tail, eqs. 1-6, and the heads' last convs){ops}.
- Validation: {val['frames']} frames (synthetic seed {val['scene_meta'].get('seed')}, the float card's split, which
  calibration never saw), threshold {val['threshold']}, all objects, through the runtime:

| model | {' | '.join(classes)} |
|---|{'---|' * len(classes)}
{table}

Largest drop {worst:.2f} IoU points ({'within' if worst <= 1.0 else 'outside'} the 1.0-point bar). Compute per frame
in that validation (same process, 2 threads{where}; {val.get('note', '')}): {ms['quantized']:.1f} ms INT8
vs {ms['float']:.1f} ms float32 ({ms['float'] / ms['quantized']:.2f}x). Files: {int8_total:.1f} MB ({graphs}); with the
float model dir {both:.1f} MB, {'under' if both < LIMIT_MB else 'over'} the package's {LIMIT_MB:.0f} MB.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--int8", type=Path, default=REPO / "runtime" / "default_model_int8")
    ap.add_argument("--float", dest="float_dir", type=Path, default=REPO / "runtime" / "default_model")
    ap.add_argument("--card", type=Path, default=REPO / "docs" / "model-card.md")
    args = ap.parse_args()
    for path in (args.int8 / "manifest.json", args.card):
        if not path.is_file():
            sys.exit(f"{path}: not found")
    section = render(args.int8, args.float_dir)
    text = args.card.read_text()
    head = text.split(HEADING)[0].rstrip("\n")
    args.card.write_text(head + "\n\n" + section)
    print(f"{args.card}: INT8 section written")


if __name__ == "__main__":
    main()
