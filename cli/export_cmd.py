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
    ckpt: Annotated[Path | None, typer.Option("--ckpt",
                                              help="Training checkpoint (.pt) written by `gbev train`.")] = None,
    model: Annotated[Path | None, typer.Option("--model", "-m", help="An existing model dir to add model.onnx to "
                                               "(with --single-graph; torch-free, needs the graph extra).")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o",
        help="Model directory to write (default: <ckpt stem>_onnx/ next to the checkpoint, or in the current "
             "directory for a checkpoint inside an installed package or the shipped model); with --model: a new "
             "model dir holding a copy plus model.onnx, or a file name ending in .onnx for the graph alone "
             "(default: into the --model dir).")] = None,
    opset: Annotated[int, typer.Option("--opset",
        help="ONNX opset of both graphs (18..23).")] = DEFAULT_OPSET,
    single_graph: Annotated[bool, typer.Option("--single-graph/--no-single-graph",
        help="Also write model.onnx: generator, splat and head in one standard-op graph that any ONNX Runtime "
             "runs (docs/deployment.md).")] = True,
    force: Annotated[bool, typer.Option("--overwrite", metavar="",
        help="Replace an existing model directory.")] = False,
) -> None:
    """Export generator.onnx + head.onnx (+ model.onnx) + manifest.json, checked against torch with ONNX Runtime;
    or, with --model, add the single-graph model.onnx to an existing model dir."""
    if (ckpt is None) == (model is None):
        raise UserError("give --ckpt CKPT (export a checkpoint) or --model DIR (add model.onnx to a model dir)"
                        + (", not both" if ckpt is not None else ""))
    if model is not None:
        return _single_graph(model, out, single_graph, force)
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
        report = export_checkpoint(ckpt, out if out is not None else default_out(ckpt), opset=opset, force=force,
                                   single_graph=single_graph, log=lambda msg: status.update(msg))
    gen = report.parity["generator"]
    worst_gen = max(d["max_abs_diff"] for per_n in gen.values() for d in per_n.values())
    worst_head = max(d["max_abs_diff"] for d in report.parity["head"].values())
    mb = sum(report.sizes.values()) / 1e6
    typer.echo(
        f"wrote {report.out_dir} ({mb:.1f} MB, opset {opset}) in {report.seconds:.1f} s; ONNX Runtime vs "
        f"torch max abs diff: gaussians {worst_gen:.2e} ({', '.join(gen)}), head {worst_head:.2e}"
        + (f"; model.onnx vs the three pieces: {_worst(report.parity['single_graph']):.2e}"
           if "single_graph" in report.parity else "")
    )


def inside_package(path: Path) -> bool:
    """Whether `path` lies inside an installed package or this project's own package folders (the shipped
    model's runtime/default_model/ among them): places `gbev export` never writes to unasked."""
    import gaussianbev
    import gaussianbev.runtime

    real = path.resolve()
    roots = {Path(m.__file__).resolve().parent for m in (gaussianbev, gaussianbev.runtime)}
    return (any(real.is_relative_to(r) for r in roots)
            or any(p in ("site-packages", "dist-packages") for p in real.parts))


def default_out(ckpt: Path) -> Path:
    """`<ckpt stem>_onnx/` beside the checkpoint (`runs/tiny/best.pt` -> `runs/tiny/best_onnx/`), or in the
    current directory where the checkpoint is inside a package (`runtime/default_model/model.pt` -> `model_onnx/`)."""
    name = f"{ckpt.stem}_onnx"
    return Path(name) if inside_package(ckpt.parent) else ckpt.with_name(name)


def _worst(parity: dict) -> float:
    return max(d["max_abs_diff"] for d in parity.values() if isinstance(d, dict))


def _single_graph(model: Path, out: Path | None, single_graph: bool, force: bool) -> None:
    if not single_graph:
        raise UserError("--model with --no-single-graph has nothing to do (--model adds model.onnx)")
    from rich.console import Console

    from gaussianbev.export.single_graph import write_single_graph
    from gaussianbev.runtime.splat.onnx_graph import require_onnx

    require_onnx()
    with Console(stderr=True).status("composing model.onnx"):
        report = write_single_graph(model, out, force=force)
    where = f"; listed in {report.model_dir / 'manifest.json'}" if report.model_dir is not None else ""
    typer.echo(f"wrote {report.path} ({report.size / 1e6:.1f} MB, generator + splat + head of {model}){where}")


def register(app: typer.Typer) -> None:
    app.command("export")(export)
