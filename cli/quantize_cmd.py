"""`gbev quantize`: a model dir -> an INT8 (QDQ) model dir calibrated on the user's frames (torch-free).

The work is `gaussianbev.export.quantize.quantize_model`; this module parses options and prints.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .options import SPLAT_DEFAULT, Splat, Threads

_DEFAULTS_NOTE = "(default: the configuration measured best on the shipped model, docs/performance.md)"
DEFAULT_METHOD = "minmax"  # mirrors export.quantize.DEFAULT_METHOD (not imported: that module loads onnx)


# Keyword-only, so that the required --calib-data and --out can follow --model in the help.
def quantize(
    *,
    model: Annotated[Path | None, typer.Option("--model", "-m", help="Float model directory (default: the shipped "
                                               "model).")] = None,
    calib_data: Annotated[Path | None, typer.Option("--calib-data", help="Required (except with --list-groups): "
                                                    "scene dir (or folder of scene dirs) to calibrate on, frames "
                                                    "like those the model will see.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Required (except with --list-groups): the "
                                             "quantized model directory to write.")] = None,
    frames: Annotated[int, typer.Option("--frames", "-n", help="Calibration frames, spread over "
                                        "--calib-data.")] = 16,
    graphs: Annotated[str, typer.Option("--graphs", help="Graphs to quantize: generator, head or "
                                        "generator,head.")] = "generator,head",
    method: Annotated[str, typer.Option("--method", help="Calibration: minmax (the default: 0.1 IoU points below "
                                        "percentile, 2.3x quicker, memory bounded by the model), entropy, or "
                                        "percentile (the most accurate measured, what the shipped INT8 model uses; "
                                        "holds every activation of every calibration frame), docs/performance.md.")
                                        ] = DEFAULT_METHOD,
    keep_float: Annotated[str | None, typer.Option("--keep-float", help="Comma-separated node groups left float, "
                                                   "e.g. generator.out,generator.decode,head.out "
                                                   f"{_DEFAULTS_NOTE}; 'none' for none.")] = None,
    op_types: Annotated[str | None, typer.Option("--op-types", help="Only quantize these op types: Conv for both "
                                                 "graphs, head.Conv for one; 'all' for every op type ONNX Runtime "
                                                 f"quantizes {_DEFAULTS_NOTE}.")] = None,
    val_data: Annotated[Path | None, typer.Option("--val-data", help="Scene dirs with ground truth, never used for "
                                                  "calibration: IoU of float vs quantized goes into the "
                                                  "manifest.")] = None,
    val_frames: Annotated[int | None, typer.Option("--val-frames", help="Validate on this many frames of "
                                                   "--val-data (default: all).")] = None,
    threads: Threads = None,
    splat: Splat = SPLAT_DEFAULT,
    list_groups: Annotated[bool, typer.Option("--list-groups", help="Print the node groups of --model's graphs "
                                              "and exit.")] = False,
    compact: Annotated[bool, typer.Option("--compact", help="Smaller files: drop the exporter's per-node debug "
                                          "metadata and shorten internal tensor names (same numbers).")] = False,
    reduce_range: Annotated[bool, typer.Option("--reduce-range/--full-range", help="7-bit weights: exact INT8 "
                                               "arithmetic on CPUs without VNNI (AVX2) as well, where 8-bit weights "
                                               "saturate (docs/performance.md); --full-range for 8-bit weights, exact "
                                               "on VNNI / AMX-INT8 CPUs only.")] = True,
    force: Annotated[bool, typer.Option("--overwrite", help="Replace an existing --out.")] = False,
) -> None:
    """INT8 static quantization (ONNX Runtime QDQ, per-channel weights) calibrated on real frames."""
    from rich.console import Console

    from gaussianbev.export import quantize as qz
    from gaussianbev.runtime.errors import UserError

    console = Console()
    qz.require_quantize_tools()
    if list_groups:
        import onnx

        from gaussianbev.runtime.engine.manifest import read_manifest
        from gaussianbev.runtime.engine.options import resolve_model_dir

        src = resolve_model_dir(model)
        if read_manifest(src).quantization.get("compact"):
            raise UserError(f"{src}: its graphs were written --compact (no module scopes left): list the groups "
                            "of the float model dir it was quantized from")
        for g, f in qz.GRAPHS.items():
            console.print(f"{g}: {', '.join(qz.all_groups(onnx.load(str(src / f), load_external_data=False), g))}",
                          highlight=False)
        return
    for value, flag in ((calib_data, "--calib-data"), (out, "--out")):
        if value is None:
            raise UserError(f"gbev quantize needs {flag} (or --list-groups)")
    keep = None if keep_float is None else (() if keep_float.strip().lower() == "none" else qz.parse_list(keep_float))
    if val_frames is not None and val_frames < 1:
        from gaussianbev.runtime.errors import ParameterError

        raise ParameterError("val_frames", f"{{name}} must be >= 1, got {val_frames}")
    with console.status("quantizing") as status:
        rep = qz.quantize_model(model, calib_data, out, frames=frames, graphs=qz.parse_graphs(graphs), method=method,
                                keep_float=keep, op_types=None if op_types is None else
                                (() if op_types.strip().lower() == "all" else qz.parse_list(op_types)),
                                val_data=val_data, val_frames=val_frames, threads=threads, splat=splat, force=force,
                                compact=compact, reduce_range=reduce_range, log=lambda s: status.update(s))
    for line in qz.describe(rep):
        console.print(line, highlight=False)


def register(app: typer.Typer) -> None:
    app.command("quantize")(quantize)
