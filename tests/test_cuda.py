"""Training and torch evaluation on a CUDA device: the engine moves model, batches and rasterizer (its
torch path) to the GPU, bf16 autocast runs there, and DDP would use NCCL. Skipped without a GPU."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (none here)")

sys.path.insert(0, str(Path(__file__).parent))
from test_data import MODEL_GRID, write_toy_scene
from test_train import SMALL


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("cuda")
    return write_toy_scene(root / "train", frames=8, seed=0), write_toy_scene(root / "val", frames=4, seed=99)


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_training_runs_on_cuda_in_every_precision(toy, tmp_path, precision):
    from gaussianbev.training.recipe import TrainOptions
    from gaussianbev.training.run import open_run

    opts = TrainOptions(data=str(toy[0]), val_data=str(toy[1]), out=str(tmp_path / "run"), batch_size=2, steps=4,
                        val_every=4, log_every=1, config_overrides=SMALL, progress=False, device="cuda",
                        autocast=precision)
    with open_run(opts) as run:
        assert next(run.module.parameters()).device.type == "cuda"
        records = list(run.steps())
        summary = run.finish()
    assert summary["step"] == 4 and records[-1].val is not None
    assert all(r.losses["total"] == r.losses["total"] for r in records)  # finite (NaN != NaN)
    payload = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert payload["train_options"]["autocast"] == precision and "cuda_rng" in payload


def test_rasterizer_torch_path_on_cuda_matches_cpu():
    from gaussianbev.nn.rasterizer import rasterize_bev

    g = torch.Generator().manual_seed(0)
    m = 300
    pos = torch.cat([torch.rand(m, 2, generator=g) * 10 - 5, torch.rand(m, 1, generator=g)], 1)
    scales = torch.rand(m, 3, generator=g) * 0.5 + 0.1
    rot = torch.nn.functional.normalize(torch.randn(m, 4, generator=g), dim=1)
    opac = torch.rand(m, 1, generator=g)
    feats = torch.randn(m, 8, generator=g)
    cpu = [t.clone().requires_grad_(True) for t in (pos, scales, rot, opac, feats)]
    gpu = [t.cuda().requires_grad_(True) for t in (pos, scales, rot, opac, feats)]
    a = rasterize_bev(*cpu, MODEL_GRID, backend="torch")
    b = rasterize_bev(*gpu, MODEL_GRID, backend="auto")  # auto on CUDA tensors: the torch path
    torch.testing.assert_close(b.cpu(), a, atol=1e-4, rtol=1e-4)
    a.square().sum().backward()
    b.square().sum().backward()
    for x, y in zip(cpu, gpu):
        torch.testing.assert_close(y.grad.cpu(), x.grad, atol=1e-3, rtol=1e-3)


def test_torch_evaluation_on_cuda(toy, tmp_path):
    from gaussianbev.training.evaluate import evaluate_checkpoint
    from gaussianbev.training.recipe import TrainOptions
    from gaussianbev.training.run import train

    train(TrainOptions(data=str(toy[0]), out=str(tmp_path / "run"), batch_size=2, steps=2, config_overrides=SMALL,
                       progress=False, device="cuda"))
    gpu = evaluate_checkpoint(tmp_path / "run" / "last.pt", toy[1], device="cuda")
    cpu = evaluate_checkpoint(tmp_path / "run" / "last.pt", toy[1], device="cpu")
    assert gpu["frames"] == cpu["frames"] == 4
    for k, v in cpu["iou"].items():
        assert gpu["iou"][k] == pytest.approx(v, abs=2.0), k


def test_distributed_backend_is_nccl_on_cuda(monkeypatch):
    from gaussianbev.training import distributed

    calls = {}
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setattr(distributed.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(distributed.dist, "init_process_group", lambda backend: calls.setdefault("backend", backend))
    info = distributed.init_distributed("cuda")
    assert info.backend == "nccl" and calls["backend"] == "nccl" and info.device == "cuda:0"
