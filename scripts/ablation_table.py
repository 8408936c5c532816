"""Tables of docs/ablation.md from finished `gbev train` runs named ROW-seedS (scripts/ablation.sh):
per row the mean and spread over seeds of each class IoU (last weights, i.e. equal steps; threshold
0.5; all objects and visibility > 40 %), median seconds per step and trainable parameters.

    python scripts/ablation_table.py --runs build/ablation/runs --val-data build/ablation/val [--json out.json]
    python scripts/ablation_table.py --runs build/ablation/runs --curves vehicle,lane_boundary --seed 0
    python scripts/ablation_table.py --runs build/ablation/runs --val-data VAL --records docs/ablation.json

`--records` merges one record per evaluated run into a JSON list (docs/ablation.json), keyed by run name and
step: lift, the model-config fields that differ from the preset (the variant), seed, steps, IoU with all
objects and with visibility > 40 %, sec/step and the machine (`--machine`, default this one's CPU).

`--rows` keeps some rows only; `--curves` prints the validation curves from the training logs instead
(every --val-every steps, all objects), which needs no evaluation and no torch.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import statistics
from pathlib import Path

from gaussianbev.training.run_log import read_run_log

CACHE = "ablation_eval.json"  # per run: its summary, keyed by the last.pt and validation split it was made from


def _cache_key(run: Path, val: Path) -> dict:
    return {"last_pt_sha256": hashlib.sha256((run / "last.pt").read_bytes()).hexdigest(),
            "val_data": str(val.resolve()), "threshold": 0.5}


def cached_summary(run: Path, val: Path) -> dict | None:
    """The run's saved summary if it was made from this last.pt and this validation split, else None."""
    return _read_cache(run, _cache_key(run, val))


def _read_cache(run: Path, key: dict) -> dict | None:
    cache = run / CACHE
    if not cache.is_file():
        return None
    cached = json.loads(cache.read_text())
    if cached.get("key") != key:
        return None
    summary = cached["summary"]
    summary["iou"] = {int(v): iou for v, iou in summary["iou"].items()}
    return summary


def run_summary(run: Path, val: Path) -> dict:
    """Evaluate a run's last weights (all objects and vis > 40 %); reuses the run's cached summary when
    neither last.pt nor the validation split changed, so the table can be re-made as rows finish."""
    key = _cache_key(run, val)  # hashes last.pt once, for both the lookup and the write
    summary = _read_cache(run, key)
    if summary is not None:
        return summary
    from gaussianbev.training.checkpoint import load_model
    from gaussianbev.training.evaluate import evaluate_checkpoint

    steps = [r for r in read_run_log(run).lines if "sec_per_step" in r]
    model, cfg, rest = load_model(run / "last.pt")
    iou = {vis: evaluate_checkpoint(run / "last.pt", val, min_visibility=vis, device="cpu")["iou"] for vis in (0, 2)}
    summary = {"run": run.name, "step": int(rest["step"]), "lift": cfg.lift,
               "sec_per_step": statistics.median(r["sec_per_step"] for r in steps[1:] or steps),
               "params": sum(p.numel() for p in model.parameters()), "iou": iou}
    (run / CACHE).write_text(json.dumps({"key": key, "summary": summary}, indent=2) + "\n")
    return summary


def _cell(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{statistics.mean(values):.1f} ± {(max(values) - min(values)) / 2:.1f}"


def tables(rows: dict[str, list[dict]]) -> str:
    classes = list(next(iter(rows.values()))[0]["iou"][0])
    out = []
    for vis, title in ((0, "all objects"), (2, "visibility > 40 %")):
        out.append(f"IoU, {title} (mean ± half-range over seeds; last weights)\n")
        out.append("| row | seeds | steps | " + " | ".join(classes) + " | sec/step | parameters |")
        out.append("|---|---|---|" + "---|" * len(classes) + "---|---|")
        for name, runs in rows.items():
            cells = [_cell([r["iou"][vis][c] for r in runs]) for c in classes]
            out.append(f"| {name} | {len(runs)} | {runs[0]['step']} | " + " | ".join(cells)
                       + f" | {statistics.median(r['sec_per_step'] for r in runs):.2f} | "
                       f"{runs[0]['params'] / 1e6:.2f} M |")
        out.append("")
    return "\n".join(out)


def curves(runs: dict[str, Path], classes: list[str]) -> str:
    """One table per class: the training log's validation IoU of each run at each validation step."""
    hist = {name: {r["step"]: r["val"] for r in read_run_log(run).val_history} for name, run in runs.items()}
    steps = sorted({s for h in hist.values() for s in h})
    out = []
    for c in classes:
        out.append(f"{c} IoU on the validation split during training (all objects)\n")
        out.append("| step | " + " | ".join(hist) + " |")
        out.append("|---|" + "---|" * len(hist))
        for s in steps:
            cells = [f"{h[s][c]:.1f}" if s in h and c in h[s] else "-" for h in hist.values()]
            out.append(f"| {s} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def run_record(run: Path, summary: dict, machine: str) -> dict:
    """The docs/ablation.json record of one evaluated run."""
    from gaussianbev.config import ModelConfig, get_preset

    cfg = json.loads((run / "config.json").read_text())["model"]
    preset = get_preset(cfg.get("name", "tiny")).to_dict()
    variant = {k: v for k, v in ModelConfig.from_dict(cfg).to_dict().items() if preset.get(k) != v}
    m = re.fullmatch(r"(.+)-seed(\d+)", run.name)
    return {"run": run.name, "row": m.group(1), "lift": summary["lift"], "variant": variant, "seed": int(m.group(2)),
            "steps": summary["step"], "iou_all": summary["iou"][0], "iou_vis40": summary["iou"][2],
            "sec_per_step": round(summary["sec_per_step"], 3), "machine": machine}


def merge_records(path: Path, new: list[dict]) -> None:
    """Upsert `new` into the JSON list at `path` by (run, steps, machine), keeping every other record."""
    old = json.loads(path.read_text()) if path.is_file() else []
    keys = {(r["run"], r["steps"], r["machine"]) for r in new}
    kept = [r for r in old if (r.get("run"), r.get("steps"), r.get("machine")) not in keys]
    path.write_text(json.dumps(kept + new, indent=1) + "\n")


def recorded_machine(path: Path, run_name: str, steps: int) -> str | None:
    """The machine the records at `path` name for run `run_name` at `steps`; None if there is no such record."""
    if not path.is_file():
        return None
    for rec in json.loads(path.read_text()):
        if rec.get("run") == run_name and rec.get("steps") == steps and rec.get("machine"):
            return rec["machine"]
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--val-data", type=Path, help="the validation split (needed unless --curves)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--rows", help="comma-separated rows to keep (default: every finished row)")
    ap.add_argument("--curves", help="comma-separated classes: print their validation curves from the logs")
    ap.add_argument("--seed", type=int, help="with --curves, one seed's runs only")
    ap.add_argument("--records", type=Path, help="merge one record per run into this JSON list (docs/ablation.json)")
    ap.add_argument("--machine", help="the machine the runs trained on (default: this CPU's model)")
    args = ap.parse_args()
    if not args.runs.is_dir():
        raise SystemExit(f"{args.runs}: not a directory of runs")
    keep = set(args.rows.split(",")) if args.rows else None
    finished: dict[str, tuple[str, Path]] = {}  # run name -> (row, run dir)
    for run in sorted(args.runs.iterdir()):
        m = re.fullmatch(r"(.+)-seed(\d+)", run.name)
        log = run / "metrics.jsonl"
        if not m or not log.is_file() or not read_run_log(run).final:
            continue
        if (keep is None or m.group(1) in keep) and (args.seed is None or int(m.group(2)) == args.seed):
            finished[run.name] = (m.group(1), run)
    if not finished:
        raise SystemExit(f"{args.runs}: no finished runs named ROW-seedS"
                         + (f" among rows {args.rows}" if keep else ""))
    if args.curves:
        print(curves({name: run for name, (_, run) in finished.items()}, args.curves.split(",")))
        return
    if args.val_data is None:
        raise SystemExit("--val-data is needed to evaluate the runs (or use --curves)")
    rows: dict[str, list[dict]] = {}
    records = []
    machine = args.machine
    if args.records and machine is None:
        from gaussianbev.runtime.cpu_features import cpu_flags, cpu_model, native_bf16

        simd = "AVX-512" if "avx512f" in cpu_flags() else "AVX2"
        machine = f"{cpu_model()} ({simd}, {'native' if native_bf16() else 'no native'} bf16)"
    for row, run in finished.values():
        rows.setdefault(row, []).append(run_summary(run, args.val_data))
        if args.records:
            records.append(run_record(run, rows[row][-1], machine))
    print(tables(rows))
    if args.records:
        merge_records(args.records, records)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
