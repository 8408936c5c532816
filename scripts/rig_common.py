"""What scripts/rig_transfer.py and scripts/rig_ablation.sh share: the evaluation rigs, their validation
splits, `gbev eval` on one of them, the records file (docs/rigs.json) and the tables of docs/rigs.md.

Why one module: the transfer table (the shipped model on every rig) and the ablation table (each training
variant on every rig) must be measured on the same frames, by the same command, and printed alike.
Every number in docs/rigs.md comes from a record here; the tables are rewritten between markers
(`<!-- rigs:NAME -->` ... `<!-- /rigs:NAME -->`), never by hand.

    python scripts/rig_common.py table transfer     # (or ablation, coverage) print a table from docs/rigs.json
    python scripts/rig_common.py write-doc          # rewrite docs/rigs.md's tables from docs/rigs.json
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
# RIGS_RECORDS / RIGS_DOC point a trial run elsewhere, so that it cannot touch the measured records
RECORDS = Path(os.environ.get("RIGS_RECORDS", REPO / "docs" / "rigs.json"))
DOC = Path(os.environ.get("RIGS_DOC", REPO / "docs" / "rigs.md"))
CLASSES = ("vehicle", "pedestrian", "drivable_area", "lane_boundary")
SHORT = {"vehicle": "vehicle", "pedestrian": "pedestrian", "drivable_area": "drivable", "lane_boundary": "lane"}
BASELINE = "nuscenes6"
VAL_SEED = 1000  # the model card's held-out validation world
VAL_FRAMES = 24
JITTER_SEEDS = (0, 1, 2)
PRESETS = ("nuscenes6", "front5", "high6", "wide4", "lowres6")


PROBES = REPO / "docs" / "rigs"  # rig files that take one preset's change apart (docs/rigs.md)


def eval_rigs(probes: bool = False) -> list[tuple[str, list[str]]]:
    """(row name, `gbev synth` rig flags) of every rig a model is measured on (and the probe rigs)."""
    rows = [(name, ["--rig", name]) for name in PRESETS]
    rows += [(f"nuscenes6+jitter{s}", ["--rig", "nuscenes6", "--rig-jitter", str(s)]) for s in JITTER_SEEDS]
    if probes:
        rows += [(p.stem, ["--rig", str(p.relative_to(REPO))]) for p in sorted(PROBES.glob("*.json"))]
    return rows


def sh(cmd: list[str]) -> str:
    return " ".join(shlex.quote(c) for c in cmd)


def run(cmd: list[str], threads: int = 1) -> None:
    """Run a command with `threads` OpenMP / torch threads (the machine is shared), echoing it."""
    print("+", sh(cmd), flush=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    subprocess.run(cmd, check=True, env=env)


def synth_command(out: Path, rig_flags: list[str], frames: int = VAL_FRAMES, seed: int = VAL_SEED,
                  workers: int = 1) -> list[str]:
    return ["gbev", "synth", "--out", str(out), "--frames", str(frames), "--seed", str(seed), "--workers",
            str(workers), "--overwrite", *rig_flags]


def render_split(out: Path, rig_flags: list[str], frames: int = VAL_FRAMES, seed: int = VAL_SEED,
                 workers: int = 1) -> list[str]:
    """Render the split once (kept when its calib.json says it has these frames of this seed); its command."""
    cmd = synth_command(out, rig_flags, frames, seed, workers)
    calib = out / "calib.json"
    if calib.is_file():
        meta = json.loads(calib.read_text()).get("meta", {})
        if meta.get("seed") == seed and meta.get("frames") == frames:
            return cmd
    run(cmd)
    return cmd


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def evaluate(target: Path, data: Path, out_json: Path, threads: int = 1) -> tuple[dict, list[str]]:
    """`gbev eval` of a model dir (runtime, float32) or a checkpoint (torch) on a split, all objects;
    the JSON it wrote and the command. Reused when the JSON names the same model, data and frames."""
    flag = "--ckpt" if Path(target).suffix == ".pt" else "--model"
    cmd = ["gbev", "eval", flag, str(target), "--data", str(data), "--json", str(out_json)]
    if flag == "--model":
        cmd += ["--threads", str(threads)]
    stamp = {"target": str(target),
             "sha256": file_sha256(target if flag == "--ckpt" else Path(target) / "manifest.json"),
             "calib_sha256": file_sha256(Path(data) / "calib.json")}
    stamp_file = out_json.with_suffix(".stamp.json")
    if out_json.is_file() and stamp_file.is_file() and json.loads(stamp_file.read_text()) == stamp:
        return json.loads(out_json.read_text()), cmd
    out_json.parent.mkdir(parents=True, exist_ok=True)
    run(cmd, threads)
    stamp_file.write_text(json.dumps(stamp) + "\n")
    return json.loads(out_json.read_text()), cmd


def model_files(target: Path) -> dict:
    """What was measured: a model dir's graph sha256s (its manifest's `files`), or a checkpoint's sha256."""
    target = Path(target)
    if target.suffix == ".pt":
        return {target.name: file_sha256(target)}
    return dict(json.loads((target / "manifest.json").read_text())["files"])


def cameras_of(data: Path) -> int:
    return len(json.loads((Path(data) / "calib.json").read_text())["cameras"])


def machine() -> str:
    from gaussianbev.runtime.cpu_features import cpu_model

    return cpu_model()


# ---- records (docs/rigs.json) ------------------------------------------------------------------------

def load_records() -> dict:
    return json.loads(RECORDS.read_text()) if RECORDS.is_file() else {}


@contextlib.contextmanager
def records_lock():
    """Two ablation processes (VARIANTS split over the cores) write the same records: one at a time."""
    with open(RECORDS.with_name(RECORDS.name + ".lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def save_record(section: str, key: dict, record: dict) -> None:
    """Replace the record of `section` whose fields in `key` match, where it stands, or add it at the end."""
    with records_lock():
        data = load_records()
        rows = data.setdefault(section, [])
        new = {**key, **record}
        at = [i for i, r in enumerate(rows) if all(r.get(k) == v for k, v in key.items())]
        if at:
            rows[at[0]] = new
            for i in reversed(at[1:]):
                del rows[i]
        else:
            rows.append(new)
        tmp = RECORDS.with_name(RECORDS.name + ".tmp")
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        tmp.replace(RECORDS)


def recorded(variant: str, flags: str) -> bool:
    """Whether the ablation records hold `variant`, trained with `flags`, on every rig the reference row has:
    a finished variant whose run dir is gone (another machine, a fresh checkout) is not trained again."""
    rows = load_records().get("ablation", [])
    rigs = {r["rig"] for r in rows if r.get("steps") == 0}
    mine = {r["rig"] for r in rows if r.get("variant") == variant and r.get("flags", "") == flags}
    return bool(rigs) and rigs <= mine


# ---- tables ------------------------------------------------------------------------------------------

def _fmt(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def _delta(x, base) -> str:
    return "-" if x is None or base is None else f"{x - base:+.1f}"


def table(rows: list[dict], label: str) -> str:
    """Markdown: one line per record, IoU per class and the change against the same model's nuscenes6."""
    head = f"| {label} | rig | cameras | " + " | ".join(SHORT[c] for c in CLASSES) + " | " + \
        " | ".join(f"d {SHORT[c]}" for c in CLASSES) + " |"
    lines = [head, "|" + "---|" * (3 + 2 * len(CLASSES))]
    base = {r[label]: r["iou"] for r in rows if r["rig"] == BASELINE}
    for r in rows:
        b = base.get(r[label], {})
        lines.append(f"| {r[label]} | {r['rig']} | {r['cameras']} | "
                     + " | ".join(_fmt(r["iou"].get(c)) for c in CLASSES)
                     + " | " + " | ".join(_delta(r["iou"].get(c), b.get(c)) for c in CLASSES) + " |")
    return "\n".join(lines)


def coverage_table(rows: list[dict]) -> str:
    """Markdown of scripts/rig_coverage.py's records: each class's change against nuscenes6 over every cell,
    then over the rig's covered cells only (nuscenes6 scored on the same cells)."""
    head = "| model | rig | covered | " + " | ".join(f"d {SHORT[c]} all / covered" for c in CLASSES) + " |"
    lines = [head, "|" + "---|" * (3 + len(CLASSES))]
    for r in rows:
        cells = [f"{_delta(r['iou'].get(c), r['baseline_iou'].get(c))} / "
                 f"{_delta(r['iou_covered'].get(c), r['baseline_iou_covered'].get(c))}" for c in CLASSES]
        lines.append(f"| {r['model']} | {r['rig']} | {100 * r['covered_fraction']:.0f} % | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def section_table(section: str) -> str:
    rows = load_records().get(section, [])
    if not rows:
        return "(no records yet)"
    if section == "coverage":
        return coverage_table(rows)
    return table(rows, "model" if section == "transfer" else "variant")


def write_doc(doc: Path = DOC) -> None:
    """Rewrite every `<!-- rigs:SECTION -->` ... `<!-- /rigs:SECTION -->` block of the doc from the records."""
    with records_lock():
        text = doc.read_text()
        for section in ("transfer", "ablation", "coverage"):
            pattern = re.compile(rf"(<!-- rigs:{section} -->\n).*?(<!-- /rigs:{section} -->)", re.S)
            text = pattern.sub(lambda m, s=section: m.group(1) + section_table(s) + "\n" + m.group(2), text)
        doc.write_text(text)


if __name__ == "__main__":
    args = sys.argv[1:]
    if args[:1] == ["table"] and len(args) == 2:
        print(section_table(args[1]))
    elif args == ["write-doc"]:
        write_doc()
    elif args[:1] == ["recorded"] and len(args) == 3:  # exit 0 when the variant is measured on every rig
        sys.exit(0 if recorded(args[1], args[2]) else 1)
    else:
        raise SystemExit("usage: python scripts/rig_common.py table transfer|ablation | write-doc | "
                         "recorded VARIANT FLAGS")
