"""Every `gbev` command of the README's and docs/performance.md's shell blocks runs (issue 27, item 2).

The commands are read from the documents themselves, so a doc that drifts from the CLI fails here.
They run shortened (`--iters 1 --warmup 0` for `gbev bench`, `--frames 1` for `gbev demo`); the
placeholders (`DIR`: a model dir with its checkpoint beside it, `DIR_Q`: an INT8 model dir, `N`, `F`)
are filled in. Commands that export a random-weight preset first (minutes on 2 cores) are marked slow.
An optional extra that is not installed (`--engine openvino`) must give its one-line install hint.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = ("README.md", "docs/performance.md")


def doc_commands(doc: str) -> list[list[str]]:
    """The `gbev` commands (argv without `gbev`) of a document's ```bash blocks, comments and `... &&` prefixes dropped."""
    text = (REPO / doc).read_text()
    cmds = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            for part in line.split("&&"):
                words = shlex.split(part)
                if words[:1] == ["gbev"]:
                    cmds.append(words[1:])
    return cmds


COMMANDS = [(doc, cmd) for doc in DOCS for cmd in doc_commands(doc)]


def test_the_docs_have_commands():
    assert any(c[:1] == ["demo"] for _, c in COMMANDS)
    assert sum(c[:1] == ["bench"] for _, c in COMMANDS) >= 8


def _params():
    for doc, cmd in COMMANDS:
        slow = "--preset" in cmd
        yield pytest.param(cmd, id=f"{doc}: gbev {' '.join(cmd)}", marks=[pytest.mark.slow] if slow else [])


@pytest.mark.parametrize("cmd", list(_params()))
def test_doc_command_runs(cmd, tmp_path, monkeypatch, exported, run_cli):
    monkeypatch.chdir(tmp_path)
    fill = {"DIR": str(exported.model_dir), "DIR_Q": str(REPO / "runtime" / "default_model_int8"), "N": "1",
            "F": str(tmp_path / "f.json")}
    args = [fill.get(a, str(REPO / a) if a.startswith("runtime/") else a) for a in cmd]
    if args[0] == "bench":
        args = [a for i, a in enumerate(args) if a not in ("--iters",) and (i == 0 or args[i - 1] != "--iters")]
        args += ["--iters", "1", "--warmup", "0"]
    elif args[0] == "demo":
        args += ["--frames", "1", "--out", str(tmp_path / "demo")]
    code, out, err = run_cli(args)
    if "--engine" in args and args[args.index("--engine") + 1] == "openvino" and not importlib.util.find_spec("openvino"):
        assert code == 2 and "openvino extra" in err and len(err.strip().splitlines()) == 1, err
        return
    assert code == 0, err
    jsons = [args[i + 1] for i, a in enumerate(args) if a == "--json"]
    for j in jsons:
        assert Path(j).is_file()


@pytest.mark.parametrize("name", ["default_model", "default_model_int8"])
def test_shipped_models_find_their_checkpoint_and_match_its_config(name):
    """`gbev bench --compare-torch` without --ckpt: model.pt inside the float dir, the INT8 twin's relative
    path, and configs compared as ModelConfigs (keys added since the export take their defaults)."""
    pytest.importorskip("torch")
    from gaussianbev.checkpoint import load_checkpoint
    from gaussianbev.export.bench_torch import same_config
    from gaussianbev.runtime.engine.manifest import read_manifest
    from gaussianbev.runtime.evaluation.bench import source_checkpoint

    d = REPO / "runtime" / name
    if not (d / "manifest.json").is_file():
        pytest.skip(f"runtime/{name} is not in this checkout")
    m = read_manifest(d)
    ckpt = source_checkpoint(d, m)
    assert ckpt is not None and ckpt.resolve() == (REPO / "runtime" / "default_model" / "model.pt").resolve()
    cfg = load_checkpoint(ckpt)[0]
    assert same_config(cfg, m.config)
    assert not same_config(cfg.with_(embed_dim=cfg.embed_dim + 1), m.config)
