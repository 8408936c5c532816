"""Adopt a finished `gbev train` run as a build's stage instead of training it again.

A staged build (scripts/build_default_model.sh) whose first stage is exactly a run that already exists
(the ablation's row with the same recipe) takes that run: checked to have finished its schedule and to
have been trained with the stage's recipe, then copied to the stage's directory, where the build's
`finished` check keeps it. Options that do not change the model (threads, loader workers, the frame
cache, progress output) may differ; the copy's config.json still records them.

    python scripts/adopt_run.py SRC DEST --expect '{"steps": 4000, "lr": 0.001, ...}'

`--expect` is a JSON object of `gbev train` options (config.json's "train" keys); "data" and "val_data"
compare as resolved paths. Exit 1 with one line naming the first difference; DEST is not touched then.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_finished import finished  # noqa: E402


def recipe_difference(run: Path, expect: dict) -> str | None:
    """The first option where RUN's recipe differs from `expect`, as a sentence; None when it matches."""
    if not finished(run):
        return f"{run}: not a finished run (no metrics.jsonl 'final' line at the end of its schedule)"
    train = json.loads((run / "config.json").read_text()).get("train", {})
    for key, want in expect.items():
        got = train.get(key)
        if key in ("data", "val_data"):
            same = got is not None and Path(got).resolve() == Path(want).resolve()
        else:
            same = got == want
        if not same:
            return f"{run}: trained with {key} = {got!r}, the stage needs {want!r}"
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dest", type=Path)
    ap.add_argument("--expect", required=True, help="JSON object of the stage's gbev train options")
    args = ap.parse_args()
    problem = recipe_difference(args.src, json.loads(args.expect))
    if problem:
        raise SystemExit(f"adopt_run: {problem}")
    if args.dest.exists():
        raise SystemExit(f"adopt_run: {args.dest} already exists; remove it to adopt {args.src}")
    tmp = args.dest.with_name(args.dest.name + ".adopting")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(args.src, tmp)
    (tmp / "adopted_from.txt").write_text(f"{args.src.resolve()}\n")
    tmp.rename(args.dest)
    print(f"{args.dest}: adopted {args.src}")


if __name__ == "__main__":
    main()
