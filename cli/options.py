"""The options several `gbev` verbs share, declared once: one flag per meaning, one help text, one bound.

| flag | meaning | verbs |
|---|---|---|
| `--model`, `-m` | exported model dir (default: `--precision`'s shipped model) | infer, eval, bench, demo, quantize |
| `--precision` | the shipped default model to run without `--model`: float32 or int8 | infer, eval, bench, demo |
| `--out`, `-o` | what the verb writes | synth, train, export, infer, demo, quantize |
| `--overwrite` | replace / recompute existing outputs (was `--force` in export and quantize) | all that write |
| `--frames`, `-n` | a number of frames | synth, demo, quantize |
| `--frame-range` | frames `A:B` by index (was `--frames` in infer) | infer |
| `--threads` | ONNX Runtime and splatter threads (>= 1; default: physical cores) | infer, eval, bench, demo, quantize |
| `--splat` | BeV splatter backend | infer, eval, bench, demo, quantize |
| `--provider` | ONNX Runtime execution provider | infer, bench |
| `--workers` | worker processes (loading or generating data) | synth, train, eval |
| `--ray-workers` | Ray actors (was `--workers` in infer) | infer |
| `--nuscenes-version` | nuScenes version of `--data nuscenes:/root` | train, eval, nuscenes-to-scene-dir |

Typed beside `--model`, `--precision` is a claim about that model: infer, eval, bench and demo
refuse one that disagrees with the model's graphs.

`gbev --version` is the program's version (`--nuscenes-version` was `--version` in train and eval).
Old spellings stay for a release as hidden aliases (`ALIASES`): they work, and print one
`deprecated:` line naming the new flag.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.engine.options import CHOICES, DEFAULTS
from gaussianbev.runtime.errors import UserError

# verb -> {old flag: new flag}; rewritten before parsing (main._Command), not shown in --help.
ALIASES: dict[str, dict[str, str]] = {
    "export": {"--force": "--overwrite"},
    "quantize": {"--force": "--overwrite"},
    "infer": {"--frames": "--frame-range", "--workers": "--ray-workers"},
    "train": {"--version": "--nuscenes-version", "--precision": "--autocast"},
    "eval": {"--version": "--nuscenes-version"},
    "nuscenes-to-scene-dir": {"--version": "--nuscenes-version"},
}

# Runtime / library parameter -> the flag a verb calls it by, where the two names differ
# (a `ParameterError` names the parameter; the CLI prints the flag).
PARAM_FLAGS: dict[str, dict[str, str]] = {
    "export": {"force": "--overwrite"},
    "quantize": {"force": "--overwrite"},
    "infer": {"frames": "--frame-range", "frame_range": "--frame-range", "workers": "--ray-workers"},
}


def flag_for(verb: str | None, param: str) -> str:
    """The command-line flag of a runtime API parameter in `verb` (`threads` -> `--threads`)."""
    return PARAM_FLAGS.get(verb or "", {}).get(param, "--" + param.replace("_", "-"))


def rewrite_aliases(verb: str, args: list[str], note) -> list[str]:
    """`args` with `verb`'s deprecated flags replaced by their new names; `note(old, new)` once per old flag.

    An old and a new spelling of one flag given together (`--frames 0 --frame-range 2`) is refused: the last
    one would win silently."""
    table = ALIASES.get(verb)
    if not table:
        return args
    names = [str(a).partition("=")[0] for a in args[: args.index("--") if "--" in args else len(args)]]
    for old, new in table.items():
        if old in names and new in names:
            raise UserError(f"{old} is the old spelling of {new}: give {new} alone")
    out, noted = [], set()
    for i, a in enumerate(args):
        if a == "--":
            out.extend(args[i:])
            break
        name, eq, value = str(a).partition("=")  # CliRunner callers may pass paths and numbers
        if name in table:
            if name not in noted:
                note(name, table[name])
                noted.add(name)
            a = table[name] + eq + value
        out.append(a)
    return out


Model = Annotated[Path | None, typer.Option("--model", "-m", help="Exported model directory (`gbev export`, "
                                            "`gbev quantize`); default: the shipped model of --precision.")]
Precision = Annotated[str, typer.Option("--precision", help="Which shipped default model runs without --model: "
                                        f"{', '.join(CHOICES['precision'])}.")]
def _check_threads(value: int | None) -> int | None:
    """--threads checked by the runtime's own rule, so a bad count is its one line (`--threads must be >= 1,
    got 0`), not typer's box, and the same in every verb (the cap above the logical cores included)."""
    from gaussianbev.runtime.engine.ort_session import check_threads

    return check_threads(value)


Threads = Annotated[int | None, typer.Option("--threads", callback=_check_threads, help="Threads for ONNX Runtime "
                                             "and the compiled splatter (default: the physical cores).")]
Splat = Annotated[str, typer.Option("--splat", help=f"BeV splatter: {', '.join(CHOICES['splat'])} "
                                    "(auto = numba when installed; graph = the single-graph model.onnx, splat "
                                    "inside, in ONNX Runtime).")]
Provider = Annotated[str, typer.Option("--provider", help="ONNX Runtime execution provider: "
                                       f"{', '.join(CHOICES['provider'])}.")]
Engine = Annotated[str, typer.Option("--engine", help=f"What runs the graphs: {', '.join(CHOICES['engine'])} "
                                     "(openvino: bfloat16 on AMX CPUs, the openvino extra).")]
NuscenesVersion = Annotated[str, typer.Option("--nuscenes-version", help="nuScenes version, for --data "
                                              "nuscenes:/root (v1.0-trainval, v1.0-mini).")]

SPLAT_DEFAULT = DEFAULTS["splat"]
PROVIDER_DEFAULT = DEFAULTS["provider"]
ENGINE_DEFAULT = DEFAULTS["engine"]
PRECISION_DEFAULT = DEFAULTS["precision"]


def progress_bar(*columns, console=None, disable: bool = False, **kwargs):
    """A transient rich Progress that draws only on a terminal: piped or captured output gets no bar and
    no blank line where the bar was (rich prints one when a transient bar stops off a terminal)."""
    from rich.console import Console
    from rich.progress import Progress

    console = console or Console()
    return Progress(*columns, console=console, transient=True, disable=disable or not console.is_terminal, **kwargs)


def precision_given(ctx: typer.Context) -> bool:
    """Whether --precision was typed (not typer's default): then, beside --model, it is a claim about the model."""
    return getattr(ctx.get_parameter_source("precision"), "name", "DEFAULT") != "DEFAULT"


def model_dir_for(ctx: typer.Context, model: Path | None, precision: str) -> Path:
    """The model dir a verb runs: --model, refused when a typed --precision disagrees with its graphs; without
    --model, the shipped model of --precision."""
    from gaussianbev.runtime.engine.options import check_choice, check_model_precision, resolve_model_dir

    check_choice("precision", precision)
    if model is not None and precision_given(ctx):
        check_model_precision(Path(model), precision)
    return resolve_model_dir(model, precision)
