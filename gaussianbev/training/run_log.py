"""A training run's metrics.jsonl, read back: where each stretch of the run ran and how long it took.

A long run spans sessions and machines (it resumes bit for bit from last.pt), so the machine, device,
autocast mode and threads are written as a `{"segment": ...}` line each time `gbev train` starts or
resumes the run (`segment_record`), and the wall time is summed from the logged windows
(`sec_per_step` x steps of each window, validations included) rather than from file times, which
would count the hours between sessions. Logs from before segment lines read as one segment whose
machine is unknown.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..runtime.cpu_features import cpu_flags, cpu_model, native_bf16

UNRECORDED = "not recorded (a log from before segment records)"


def autocast_of(segment: dict) -> str | None:
    """A segment's autocast mode (logs from before the mode had its own name call it `precision`)."""
    return segment.get("autocast", segment.get("precision"))


def segment_record(step: int, device: str, autocast: str, world_size: int) -> dict:
    """What this process trains on from `step`: the line `Run` writes at every start and resume."""
    import torch

    gpu = torch.cuda.get_device_name(device) if device.startswith("cuda") else None
    flags = cpu_flags()
    simd = "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else platform.machine()
    return {"step": step, "machine": gpu or cpu_model(), "cpu": cpu_model(), "simd": simd,
            "native_bf16": native_bf16(), "device": device, "autocast": autocast,
            "threads": torch.get_num_threads(), "world_size": world_size, "torch": torch.__version__,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


@dataclass
class Segment:
    """One start or resume of a run, to the next one (or the end of the log)."""

    info: dict
    first_step: int  # the step it started from (0 for a fresh run)
    last_step: int  # the last step it logged
    wall_seconds: float = 0.0

    @property
    def machine(self) -> str:
        return self.info.get("machine", UNRECORDED)

    def describe(self) -> str:
        """'steps 0-1500 on AMD EPYC (cpu, fp32, 1 thread), 74 min'."""
        where = self.machine
        if "device" in self.info:
            threads = self.info.get("threads")
            where += f" ({self.info['device']}, {autocast_of(self.info)}, {threads} thread{'s' * (threads != 1)})"
        return f"steps {self.first_step}-{self.last_step} on {where}, {self.wall_seconds / 60:.0f} min"


@dataclass
class RunLog:
    lines: list[dict]
    segments: list[Segment] = field(default_factory=list)

    @property
    def wall_seconds(self) -> float:
        return sum(s.wall_seconds for s in self.segments)

    @property
    def val_history(self) -> list[dict]:
        """One validation per step, in step order: a run killed past its last checkpoint logged steps that
        its resumed run logs again, and the resumed run's line is the one its weights belong to."""
        by_step = {int(d["step"]): d for d in self.lines if "val" in d and "step" in d}
        return [by_step[s] for s in sorted(by_step)]

    @property
    def final(self) -> dict:
        return next((d["final"] for d in reversed(self.lines) if "final" in d), {})


def read_run_log(run: Path) -> RunLog:
    """Parse RUN/metrics.jsonl into segments with their steps and wall time."""
    path = Path(run) / "metrics.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    log = RunLog(lines)
    current, prev_step = None, 0
    for d in lines:
        if "segment" in d:
            prev_step = int(d["segment"].get("step", prev_step))
            current = Segment(d["segment"], first_step=prev_step, last_step=prev_step)
            log.segments.append(current)
        elif "sec_per_step" in d and "step" in d:
            if current is None:  # a log from before segment lines
                current = Segment({}, first_step=0, last_step=0)
                log.segments.append(current)
            step = int(d["step"])
            current.wall_seconds += float(d["sec_per_step"]) * max(0, step - prev_step)
            current.last_step = prev_step = step
    return log
