"""Checkpoints: config + weights in a plain dict that `torch.load(weights_only=True)` accepts.

Nothing is ever unpickled beyond tensors and primitive containers, so a checkpoint from an
untrusted source cannot run code.
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from ..config import ModelConfig
from ..runtime.errors import UserError
from ..runtime.fileio import atomic_write_bytes

if TYPE_CHECKING:
    from ..nn.model import GaussianBeV

CHECKPOINT_FORMAT = "gaussianbev-checkpoint/1"


class CheckpointError(UserError):
    pass


def save_checkpoint(path: str | os.PathLike, model_state: dict, cfg: ModelConfig, **extra) -> None:
    """Write atomically: {'format', 'config', 'model', **extra} (extra: step, optimizer, ...)."""
    import torch

    payload = {"format": CHECKPOINT_FORMAT, "config": cfg.to_dict(), "model": model_state, **extra}
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike, map_location: str = "cpu") -> tuple[ModelConfig, dict, dict]:
    """(config, model state dict, the rest of the payload); CheckpointError for any unusable file."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        with warnings.catch_warnings():  # torch's 2-line "Detected pickle protocol N" before its own refusal
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt or foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint ({_one_line(e)})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: not a gaussianbev checkpoint (format {got!r}, expected {CHECKPOINT_FORMAT!r})")
    try:
        cfg = ModelConfig.from_dict(payload["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: checkpoint config is invalid ({e})") from None
    state = payload.get("model")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: checkpoint has no model weights")
    rest = {k: v for k, v in payload.items() if k not in ("format", "config", "model")}
    return cfg, state, rest


class LoadedModel(NamedTuple):
    model: GaussianBeV  # as `build_model` leaves it (training mode); callers choose eval()
    config: ModelConfig
    extra: dict  # the payload beyond config and weights: step, optimizer, train_options, ...


def load_weights(model, state: dict, path: str | os.PathLike, new_modules: tuple[str, ...] = ()) -> None:
    """Load `state` strictly, so every caller reports a checkpoint that does not fit in one line.

    `new_modules`: parameter-name prefixes that `state` may lack (a fine-tune adding a module that starts
    as an identity, e.g. the BeV fine skip); every other key must match."""
    if new_modules:
        own = model.state_dict()
        state = {**{k: v for k, v in own.items() if k.startswith(new_modules) and k not in state}, **state}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        text = str(e).strip()
        first = text.splitlines()[0][:200] if text else type(e).__name__
        raise CheckpointError(f"{Path(path)}: weights do not fit the model its config describes ({first})") from None


def _one_line(e: BaseException) -> str:
    """torch's whole message on one line (its refusals end in the caveat that matters: do it only if you
    trust the file), without terminal colour codes."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip()
    return " ".join(text.split()) if text else type(e).__name__


def check_finite(state: dict, path: str | os.PathLike) -> None:
    """CheckpointError naming the first tensor holding NaN or Inf (a diverged run's weights)."""
    import torch

    for name, t in state.items():
        if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            raise CheckpointError(f"{Path(path)}: weight '{name}' holds {bad} NaN/Inf value(s) of {t.numel()} "
                                  "(the training run diverged); use an earlier checkpoint")


def load_model(path: str | os.PathLike, map_location: str = "cpu") -> LoadedModel:
    """The model a checkpoint's config describes, with its weights: what export, bench and eval share.
    Weights holding NaN or Inf are refused (CheckpointError naming the tensor)."""
    from ..nn.model import build_model

    path = Path(path)
    cfg, state, rest = load_checkpoint(path, map_location)
    check_finite(state, path)
    model = build_model(cfg)
    load_weights(model, state, path)
    return LoadedModel(model, cfg, rest)
