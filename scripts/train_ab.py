"""`gbev train` steps/s of two checkouts, interleaved (old, new, old, new, ...: same data, same threads,
the same share of a busy machine), from each run's metrics.jsonl `sec_per_step` (first line dropped).

    git worktree add /tmp/old fdc98b2        # the commit to compare with, then a package tree for PYTHONPATH:
    mkdir -p /tmp/oldpkg && cp -r /tmp/old/gaussianbev /tmp/oldpkg/ && for d in runtime export cli; do
        ln -sfn /tmp/old/$d /tmp/oldpkg/gaussianbev/$d; done
    python scripts/train_ab.py --old-path /tmp/oldpkg --data DIR [--steps 30] [--rounds 3] [--threads 2] \\
        [-- extra new flags]

Run it from a directory without a `gaussianbev/` folder (the current directory comes first on sys.path).
Prints the median sec/step of each side over all its logged windows, and old / new.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from gaussianbev.training.run_log import read_run_log


def one(pythonpath: str | None, args, out: Path, extra: list[str]) -> list[float]:
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    env.pop("PYTHONPATH", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    cmd = [sys.executable, "-c", "from gaussianbev.cli.main import main; main()", "train", "--data", args.data,
           "--out", str(out), "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--threads",
           str(args.threads), "--workers", str(args.workers), "--log-every", str(args.log_every), "--val-every",
           str(10**6), "--no-progress", "--overwrite", "--preset", args.preset, *extra]
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    return [r["sec_per_step"] for r in read_run_log(out).lines if "sec_per_step" in r][1:]


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-path", required=True, help="PYTHONPATH that imports the old checkout's gaussianbev")
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--log-every", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=2)
    args = ap.parse_args(argv)
    sec = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            sec["old"] += one(args.old_path, args, Path(tmp) / f"old{r}", [])
            sec["new"] += one(None, args, Path(tmp) / f"new{r}", extra)
            print(json.dumps({"round": r, **{k: round(statistics.median(v), 3) for k, v in sec.items()}}), flush=True)
    med = {k: statistics.median(v) for k, v in sec.items()}
    print(json.dumps({"threads": args.threads, "workers": args.workers, "batch_size": args.batch_size,
                      "steps": args.steps, "rounds": args.rounds, "new_flags": extra,
                      "sec_per_step": {k: round(v, 3) for k, v in med.items()},
                      "steps_per_s_ratio_new_over_old": round(med["old"] / med["new"], 2)}))


if __name__ == "__main__":
    main()
