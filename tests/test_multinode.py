"""Multi-node training: two torchrun node agents (`--nnodes 2 --nproc-per-node 1`, each its own launcher, as on
two machines) meet through the c10d rendezvous on localhost, train a tiny model with DDP and end with identical
replicas; a second pair of agents resumes the run from the shared out dir's last.pt, as after a node loss, and
ends with the weights of an uninterrupted two-node run."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")

from gaussianbev.training.recipe import TrainOptions

sys.path.insert(0, str(Path(__file__).parent))
from test_data import MODEL_GRID, write_toy_scene

SMALL = dict(input_h=48, input_w=96, bev=MODEL_GRID.to_dict(), embed_dim=16, bev_width=16, neck_channels=32,
             head_hidden=16)

# what `gbev train` does under torchrun, with each rank's summary in a file of its own
SCRIPT = textwrap.dedent("""
    import json, os, sys
    from gaussianbev.training.recipe import TrainOptions
    from gaussianbev.training.run import train
    summary = train(TrainOptions(**json.loads(sys.argv[1])))
    with open(os.path.join(sys.argv[2], "summary%s.json" % os.environ["RANK"]), "w") as f:
        json.dump(dict(summary, group_rank=os.environ["GROUP_RANK"],
                       restarts=os.environ["TORCHELASTIC_RESTART_COUNT"]), f)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_nodes(script: Path, opts: dict, results: Path) -> list[dict]:
    """Launch two torchrun agents (one process each) that rendezvous via c10d at 127.0.0.1:<port>; their summaries."""
    results.mkdir(parents=True)
    port, run_id = _free_port(), uuid.uuid4().hex[:8]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node", "1",
           "--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", run_id,
           "--max-restarts", "0", str(script), json.dumps(opts), str(results)]
    agents = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
              for _ in range(2)]
    outs = [a.communicate(timeout=300) for a in agents]
    for a, (_, err) in zip(agents, outs):
        assert a.returncode == 0, err[-3000:]
    summaries = {int(p.stem.removeprefix("summary")): json.loads(p.read_text()) for p in results.glob("summary*.json")}
    assert set(summaries) == {0, 1}
    assert {s["group_rank"] for s in summaries.values()} == {"0", "1"}  # two node agents, one process each
    return [summaries[0], summaries[1]]


def test_two_node_agents_through_c10d_keep_replicas_identical_and_resume(tmp_path):
    data = tmp_path / "data"
    write_toy_scene(data / "train", frames=8, seed=0)
    write_toy_scene(data / "val", frames=4, seed=99)
    script = tmp_path / "train_script.py"
    script.write_text(SCRIPT)
    run = tmp_path / "run"  # the shared out dir: both "nodes" see it at the same path
    opts = TrainOptions(data=str(data / "train"), val_data=str(data / "val"), out=str(run), batch_size=1, steps=4,
                        val_every=2, log_every=1, config_overrides=SMALL, threads=1, progress=False, seed=7,
                        stop_after=2)
    first = _two_nodes(script, opts.to_dict(), tmp_path / "first")
    for s in first:
        assert s["world_size"] == 2 and s["step"] == 2 and s["replica_max_abs_diff"] == 0.0
    assert first[0]["params_sha256"] == first[1]["params_sha256"]
    assert first[0]["val"] == first[1]["val"]
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 2

    # "a node was lost": every agent is started again with --resume, from the shared out dir's last.pt
    resumed = TrainOptions.from_dict(dict(opts.to_dict(), resume=True, stop_after=None))
    second = _two_nodes(script, resumed.to_dict(), tmp_path / "second")
    for s in second:
        assert s["world_size"] == 2 and s["step"] == 4 and s["replica_max_abs_diff"] == 0.0
    assert second[0]["params_sha256"] == second[1]["params_sha256"] != first[0]["params_sha256"]
    assert json.loads((run / "config.json").read_text())["world_size"] == 2

    straight = TrainOptions.from_dict(dict(opts.to_dict(), out=str(tmp_path / "straight"), stop_after=None))
    third = _two_nodes(script, straight.to_dict(), tmp_path / "third")
    assert third[0]["params_sha256"] == second[0]["params_sha256"]  # resuming lost nothing
    a = torch.load(run / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "straight" / "last.pt", weights_only=True)
    assert a["step"] == b["step"] == 4
    for k, v in b["model"].items():
        assert torch.equal(v, a["model"][k]), k
