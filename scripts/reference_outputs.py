"""Reference outputs of `gbev infer`, hashed, to prove a refactor changes no byte of what users get.

Writes a small synthetic scene, runs `gbev infer --save-npz` on it for every shipped precision and every
CPU splat backend, and records the sha256 of each PNG and npz. Run it before a refactor with --write,
after it with --check: any difference is listed and the exit code is 1.

    python scripts/reference_outputs.py --write build/reference_outputs.json
    python scripts/reference_outputs.py --check build/reference_outputs.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

PRECISIONS = ("float32", "int8")
SPLATS = ("numpy", "numba")
FIXED_MTIME = 1_700_000_000


def digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.suffix in (".png", ".npz")}


def run(frames: int, seed: int, threads: int, work: Path) -> dict[str, dict[str, str]]:
    # one fixed work dir, not a temporary one: the outputs record the scene's path, so it must not change
    out: dict[str, dict[str, str]] = {}
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    scene = work / "scene"
    subprocess.run(["gbev", "synth", "--out", str(scene), "--frames", str(frames), "--seed", str(seed),
                    "--workers", "1"], check=True, stdout=subprocess.DEVNULL)
    # without gt/: pictures of scenes with ground truth gain a truth panel, a change of its own
    shutil.rmtree(scene / "gt", ignore_errors=True)
    for f in scene.rglob("*"):  # the outputs' input digest is by size and mtime: fix the mtimes
        os.utime(f, (FIXED_MTIME, FIXED_MTIME))
    for precision in PRECISIONS:
        for splat in SPLATS:
            key = f"{precision}/{splat}"
            dest = work / precision / splat
            subprocess.run(["gbev", "infer", "--scene-dir", str(scene), "--out", str(dest), "--save-npz",
                            "--precision", precision, "--splat", splat, "--threads", str(threads)],
                           check=True, stdout=subprocess.DEVNULL)
            out[key] = digests(dest)
            print(f"{key}: {len(out[key])} files", file=sys.stderr)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", type=Path, help="record the digests here")
    mode.add_argument("--check", type=Path, help="compare with digests recorded here")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--work", type=Path, default=Path("build/reference_outputs"), help="scratch dir, emptied first")
    args = ap.parse_args()
    if args.write:
        record = {"frames": args.frames, "seed": args.seed, "threads": args.threads,
                  "outputs": run(args.frames, args.seed, args.threads, args.work)}
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {args.write}")
        return 0
    record = json.loads(args.check.read_text())
    now = run(record["frames"], record["seed"], record["threads"], args.work)
    diffs = [f"{key}/{name}" for key, files in record["outputs"].items() for name, sha in files.items()
             if now.get(key, {}).get(name) != sha]
    diffs += [f"{key}/{name} (new)" for key, files in now.items() for name in files
              if name not in record["outputs"].get(key, {})]
    total = sum(len(files) for files in record["outputs"].values())
    if diffs:
        print(f"{len(diffs)} of {total} outputs differ:\n  " + "\n  ".join(diffs))
        return 1
    print(f"all {total} outputs byte-identical to {args.check}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
