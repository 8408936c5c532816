"""Peak RSS of `gbev infer --bag` over a long bag (a 10 GB bag must not be read into memory).

Makes a bag of N frames (default 2,000) of the synthetic world's six 400x225 cameras (8 scenes cycled; JPEG
CompressedImage, CameraInfo per image, /tf_static; zstd chunks), then runs the batch in this process:
the bag frame source in, a results bag (--out results.mcap) and a Rerun recording (--rerun) out, the
shipped default model. Resident memory (VmRSS) is sampled every 100 frames; the report gives the open
time (the index pass), frames/s, and RSS after the first 100 frames against the last and the peak
(VmHWM). Needs the ros and rerun extras.

    python scripts/bag_rss.py --frames 2000 --work /tmp/bag_rss --json bag_rss.json
    python scripts/bag_rss.py --frames 2000 --work /tmp/bag_rss --outputs png   # the same run into PNGs
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path


def rss_mib() -> float:
    """Resident memory now (VmRSS), MiB; the peak is the bench's `peak_rss_mib` (VmHWM)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def make_bag(work: Path, frames: int) -> Path:
    """The long bag: a small synthetic scene's frames cycled, through the writer of `gbev scene-to-bag`."""
    from mcap_ros2.writer import Writer

    from gaussianbev.runtime.scene.bag_write import rig_messages, write_messages
    from gaussianbev.runtime.scene.scene_format import SceneDir

    base = work / "base"
    if not base.exists():
        subprocess.run(["gbev", "synth", "--out", str(base), "--frames", "8", "--seed", "0", "--width", "400",
                        "--height", "225"], check=True, stdout=subprocess.DEVNULL)
    sd = SceneDir(base)
    bag = work / f"long_{frames}.mcap"
    if bag.exists():
        return bag
    with open(bag, "wb") as f:
        w = Writer(f)
        write_messages(w, rig_messages(sd, [sd.frame_ids[k % len(sd.frame_ids)] for k in range(frames)]))
        w.finish()
    return bag


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bag_rss"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--outputs", choices=("bags", "png"), default="bags",
                    help="bags: a results .mcap and a Rerun recording; png: a PNG per frame (the baseline)")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    bag = make_bag(args.work, args.frames)

    from gaussianbev.runtime import BatchRun
    from gaussianbev.runtime.cpu_features import cpu_model
    from gaussianbev.runtime.evaluation.bench import peak_rss_mib
    from gaussianbev.runtime.scene.bag import BagFrames

    rss0 = rss_mib()
    t = time.perf_counter()
    src = BagFrames(bag)
    open_s = time.perf_counter() - t
    samples = []
    t = time.perf_counter()
    outputs = ({"out": args.work / "results.mcap", "rerun": args.work / "out.rrd"} if args.outputs == "bags" else
               {"out": args.work / "png"})
    with BatchRun(src, outputs.pop("out"), **outputs, overwrite=True, splat="numpy", threads=args.threads,
                  mosaic=False) as run:
        for k, _ in enumerate(run, 1):
            if k % 100 == 0:
                samples.append((k, round(rss_mib(), 1)))
                print(f"frame {k}: RSS {samples[-1][1]} MiB", file=sys.stderr, flush=True)
    seconds = time.perf_counter() - t
    report = {
        "command": "python " + " ".join(sys.argv),
        "machine": {"cpu": cpu_model(), "python": platform.python_version()},
        "frames": len(src), "bag_mib": round(bag.stat().st_size / 2**20, 1),
        "outputs": args.outputs,
        **({"results_mcap_mib": round((args.work / "results.mcap").stat().st_size / 2**20, 1),
            "rrd_mib": round((args.work / "out.rrd").stat().st_size / 2**20, 1)} if args.outputs == "bags" else {}),
        "open_seconds": round(open_s, 2), "frames_per_second": round(len(src) / seconds, 2),
        "rss_before_open_mib": round(rss0, 1), "rss_samples_mib": samples,
        "rss_at_100_mib": samples[0][1], "rss_at_end_mib": samples[-1][1],
        "peak_rss_mib": round(peak_rss_mib(), 1),
        "summary": run.summary.line(),
    }
    print(json.dumps(report, indent=1))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
