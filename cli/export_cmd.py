"""`gbev export`: a training checkpoint -> a verified ONNX model directory for the torch-free runtime."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.errors import UserError, install_hint

DEFAULT_OPSET = 18  # mirrors export.onnx_export.DEFAULT_OPSET (not imported: that module loads torch)
TORCH_MISSING = "gbev export needs torch: " + install_hint("train")


# Boolean flags get metavar="": typer's rich help would otherwise give them a <bool> type column.
def export(
    ckpt: Annotated[Path, typer.Option("--ckpt", help="Training checkpoint (.pt) written by `gbev train`.")],
    out: Annotated[Path | None, typer.Option("--out", "-o",
        help="Model directory to write (default: <ckpt stem>_onnx/ next to the checkpoint).")] = None,
    opset: Annotated[int, typer.Option("--opset",
        help="ONNX opset of both graphs (18..23).")] = DEFAULT_OPSET,
    force: Annotated[bool, typer.Option("--overwrite", metavar="",
        help="Replace an existing model directory.")] = False,
) -> None:
    """Export generator.onnx + head.onnx + manifest.json, checked against torch with ONNX Runtime."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UserError(TORCH_MISSING) from None
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise UserError(f"gbev export needs {e.name}: {install_hint('train')}") from None
    from rich.console import Console

    from gaussianbev.export.onnx_export import export_checkpoint

    console = Console(stderr=True)
    with console.status("exporting") as status:
        report = export_checkpoint(ckpt, out, opset=opset, force=force, log=lambda msg: status.update(msg))
    gen = report.parity["generator"]
    worst_gen = max(d["max_abs_diff"] for per_n in gen.values() for d in per_n.values())
    worst_head = max(d["max_abs_diff"] for d in report.parity["head"].values())
    mb = sum(report.sizes.values()) / 1e6
    typer.echo(
        f"wrote {report.out_dir} ({mb:.1f} MB, opset {opset}) in {report.seconds:.1f} s; ONNX Runtime vs "
        f"torch max abs diff: gaussians {worst_gen:.2e} ({', '.join(gen)}), head {worst_head:.2e}"
    )


def register(app: typer.Typer) -> None:
    app.command("export")(export)
