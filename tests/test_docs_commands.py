"""Every shell and Python block of every docs page runs as written, or says beside it why it cannot (this
began with the README's and performance.md's `gbev` lines).

The pages run in one scratch folder, in the order a user would follow them (`CHAIN`), so each uses what the
ones before it made: training.md synthesises `data/` and trains `runs/tiny` (a few steps), deployment.md exports
it and infers with it, api.md opens that export, performance.md benches it, rigs.md's `recorded_scene` is a
scene dir made earlier, scale-out.md's fleet root is `data/`. Shortened where needed (`shorten`): at most 4
frames per synthesised scene dir, 2 training steps, 1 bench iteration without warm-up, 1 demo frame, 1 worker;
the placeholders DIR (a model dir with its checkpoint beside it), DIR_Q (an INT8 model dir), N and F are filled
in, `runtime/...` paths point into this checkout. Python blocks of a page run together in a child process
(`PY_SHORTEN` lists their shortenings).

What does not run:
- a command after a `# not run by the docs test: REASON` comment line in its block (first in a block, the line
  covers the whole block). The reason is the reader's as much as the test's;
- installing (`pip install`: this environment is the install) and the suite itself (`python -m pytest`);
- `gbev bench --preset ...`, which exports a random-weight preset first (minutes): `test_preset_command_runs`,
  marked slow;
- `PENDING_REASONS`: lines of pages this change could not edit, with the reason they still need beside them.
An optional extra that is not installed (openvino, the nuscenes extra's shapely) must give its one-line install
hint. Blocks in other languages (json, text, cpp) are read, not run; a block without a language tag is a shell
block when a line of it starts with a command (`COMMAND_WORDS`), else text (program output, a folder tree).
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
CHAIN = ("docs/synthetic-world.md", "docs/training.md", "docs/deployment.md", "docs/api.md", "docs/scene-format.md",
         "docs/performance.md", "docs/rasterizer.md", "docs/rigs.md", "docs/scale-out.md", "docs/nuscenes.md",
         "README.md")
SHELL_TAGS = {"bash", "sh", "shell", "console"}
REASON = re.compile(r"#\s*not run by the docs test:\s*(\S.*)$")
# Pages owned by other work when this test was extended: the reason each line needs beside it there.
PENDING_REASONS: dict[tuple[str, str], str] = {}
PATHS = {"docs/scale-out.md": {"/data/fleet": "data", "/data/bev": "bev-fleet"}}  # example roots -> the chain's
PY_SHORTEN = {"docs/rasterizer.md": [("range(7)", "range(1)")]}
EXTRA_MODULES = {"openvino": "openvino", "nuscenes": "shapely", "ray": "ray", "ros": "mcap", "rerun": "rerun"}
COMMAND_WORDS = {"gbev", "python", "pip", "torchrun", "ray", "nohup", "bash", "for", "rm", "cd", "export"}


def pages() -> list[str]:
    others = sorted(str(p.relative_to(REPO)) for p in (REPO / "docs").glob("*.md"))
    return [*CHAIN, *(p for p in others if p not in CHAIN)]


@dataclass(frozen=True)
class Block:
    doc: str
    line: int
    tag: str
    text: str


@dataclass(frozen=True)
class Command:
    doc: str
    line: int  # the block's first line
    text: str
    reason: str | None

    @property
    def kind(self) -> str:
        """gbev | python-module | installed | suite | said-why | preset | unrunnable."""
        if self.reason:
            return "said-why"
        words = self.text.split()
        if words[:2] == ["pip", "install"]:
            return "installed"
        if words[:3] == ["python", "-m", "pytest"]:
            return "suite"
        if words[:1] == ["gbev"]:
            return "preset" if words[1:2] == ["bench"] and "--preset" in words else "gbev"
        if words[:2] == ["python", "-m"] and len(words) > 2 and words[2].startswith("gaussianbev."):
            return "python-module"
        return "unrunnable"


def blocks(doc: str) -> list[Block]:
    text = (REPO / doc).read_text()
    out = []
    for m in re.finditer(r"^```([^\n`]*)\n(.*?)^```", text, re.M | re.S):
        tag, body = m.group(1).strip(), m.group(2)
        if not tag:
            words = [ln.split()[0] for ln in body.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
            tag = "bash" if COMMAND_WORDS & set(words) else "text"
        out.append(Block(doc, text[:m.start()].count("\n") + 1, tag, body))
    return out


def shell_commands(block: Block) -> list[Command]:
    """The commands of a shell block: `\\`-continued lines joined, `a && b` split, trailing comments dropped,
    each with the reason (if any) a `# not run by the docs test:` comment gives it."""
    out, whole, pending, first = [], None, None, True
    for raw in block.text.replace("\\\n", " ").splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = REASON.match(line)
            if m and first:
                whole = m.group(1)
            elif m:
                pending = m.group(1)
            first = False
            continue
        first = False
        code = line.split(" #")[0].strip()
        reason = whole or pending or PENDING_REASONS.get((block.doc, code))
        out.extend(Command(block.doc, block.line, part.strip(), reason) for part in code.split("&&") if part.strip())
        pending = None
    return out


def all_blocks() -> list[Block]:
    return [b for doc in pages() for b in blocks(doc)]


def all_commands() -> list[Command]:
    return [c for b in all_blocks() if b.tag in SHELL_TAGS for c in shell_commands(b)]


def test_every_command_runs_or_says_why():
    bs = all_blocks()
    assert len({b.doc for b in bs}) >= 10
    cmds = all_commands()
    bad = [f"{c.doc}:{c.line}: {c.text}" for c in cmds if c.kind == "unrunnable"]
    assert not bad, f"cannot run as written and say no reason (`# not run by the docs test: ...`): {bad}"
    kinds = {k: sum(c.kind == k for c in cmds) for k in ("gbev", "said-why", "preset", "python-module")}
    assert kinds["gbev"] >= 20 and kinds["said-why"] >= 15 and kinds["preset"] >= 2 and kinds["python-module"] >= 1
    for (doc, line), why in PENDING_REASONS.items():  # once the page says why itself, drop the entry here
        own = [c for c in cmds if c.doc == doc and c.text == line]
        assert own and all(c.reason == why for c in own), f"{doc}: {line!r} is gone or says why itself now"
    python = [b for b in bs if b.tag == "python"]
    assert {b.doc for b in python} >= {"docs/api.md", "docs/rasterizer.md"}


def test_docs_use_the_checkpoint_training_writes():
    """docs/deployment.md exported `runs/tiny/model.pt` (training writes best.pt / last.pt) and docs/api.md opened
    `runs/tiny/model_onnx`: neither existed after the pages before them."""
    for doc in pages():
        text = (REPO / doc).read_text()
        assert "runs/tiny/model.pt" not in text and "runs/tiny/model_onnx" not in text, doc


def shorten(argv: list[str], doc: str, fill: dict[str, str]) -> list[str]:
    """A docs `gbev` command made quick: frames, steps, iterations and workers capped, placeholders filled."""
    verb = argv[0]
    paths = PATHS.get(doc, {})
    args = []
    i = 0
    while i < len(argv):
        a = argv[i]
        value = argv[i + 1] if i + 1 < len(argv) else None
        if a == "--frames" and verb in ("synth", "demo"):
            args += [a, str(min(int(value), 4 if verb == "synth" else 1))]
            i += 2
            continue
        if a in ("--steps", "--epochs") and verb == "train":
            args += ["--steps", "2"]
            i += 2
            continue
        if a == "--workers":
            args += [a, "1"]
            i += 2
            continue
        if a in ("--iters", "--warmup", "--duration") and verb == "bench":
            i += 2
            continue
        args.append(paths.get(a, fill.get(a, str(REPO / a) if a.startswith("runtime/") else a)))
        i += 1
    if verb == "bench":
        args += ["--iters", "1", "--warmup", "0"]
    if verb == "demo" and "--frames" not in args:
        args += ["--frames", "1"]
    return args


def _missing_extra(code: int, err: str) -> str | None:
    """The extra an optional-extra one-line error names, when that extra is really not installed."""
    m = re.search(r"install the (\w+) extra", err)
    if code == 2 and m and len(err.strip().splitlines()) == 1:
        module = EXTRA_MODULES.get(m.group(1))
        if module and importlib.util.find_spec(module) is None:
            return m.group(1)
    return None


def _last_error_line(text: str) -> str:
    """A child's `UserError: ...` traceback line, as the one line the CLI would print."""
    lines = [ln for ln in text.strip().splitlines() if "Error: " in ln]
    return lines[-1].split("Error: ", 1)[1] + "\n" if lines else text


def _prepare(doc: str, work: Path) -> None:
    """Inputs a page names without making them itself."""
    if doc == "docs/rigs.md":  # a rig file of the user's, and a recorded scene dir
        shutil.copy(REPO / "docs" / "rigs" / "nuscenes6-224x126.json", work / "my_rig.json")
        shutil.copytree(work / "demo_scene", work / "recorded_scene")
    if doc == "docs/robotics.md":  # a recorded bag: the page's own `gbev scene-to-bag frames/ drive.mcap`
        gbev = shutil.which("gbev", path=str(Path(sys.executable).parent)) or "gbev"
        subprocess.run([gbev, "scene-to-bag", "demo_scene", "drive.mcap"], cwd=work, capture_output=True,
                       timeout=120, check=False)


def _run_python(doc: str, code: str, work: Path) -> tuple[int, str]:
    for old, new in PY_SHORTEN.get(doc, []):
        assert old in code, (doc, old)
        code = code.replace(old, new)
    proc = subprocess.run([sys.executable, "-c", code], cwd=work, capture_output=True, text=True, timeout=300,
                          check=False)
    return proc.returncode, proc.stdout + proc.stderr


def test_every_docs_block_runs_in_a_chain_that_makes_its_own_inputs(tmp_path, monkeypatch, run_cli):
    """The pages in CHAIN order in one folder (~2 minutes on 2 cores: 2 training steps, one export)."""
    pytest.importorskip("torch", reason="the chain trains and exports (the train extra)")
    import torch

    threads = torch.get_num_threads()
    monkeypatch.chdir(tmp_path)
    fill = {"DIR": "runs/tiny/best_onnx", "DIR_Q": str(REPO / "runtime" / "default_model_int8"), "N": "1",
            "F": str(tmp_path / "f.json")}
    failures, ran = [], []
    try:
        for doc in pages():
            _prepare(doc, tmp_path)
            python = []
            for block in blocks(doc):
                if block.tag == "python":
                    if REASON.match(block.text.lstrip().splitlines()[0]):
                        continue
                    python.append(block.text)
                    continue
                if block.tag not in SHELL_TAGS:
                    continue
                for cmd in shell_commands(block):
                    if cmd.kind not in ("gbev", "python-module"):
                        continue
                    words = shlex.split(cmd.text)
                    if cmd.kind == "gbev":
                        args = shorten(words[1:], doc, fill)
                        code, _, err = run_cli(args)
                    else:
                        proc = subprocess.run([sys.executable, *words[1:]], capture_output=True, text=True,
                                              timeout=300, check=False)
                        code, err = proc.returncode, proc.stderr
                        args = words
                    ran.append(f"{doc}: {cmd.text}")
                    if code != 0 and not _missing_extra(code, err):
                        failures.append(f"{doc}:{cmd.line}: {' '.join(map(str, args))} -> exit {code}: "
                                        f"{err.strip()[-400:]}")
                    elif code == 0:
                        for j in (args[k + 1] for k, a in enumerate(args) if a == "--json"):
                            if not Path(j).is_file():
                                failures.append(f"{doc}:{cmd.line}: {cmd.text}: no {j}")
            if python:
                code, text = _run_python(doc, "\n".join(python), tmp_path)
                ran.append(f"{doc}: {len(python)} python block(s)")
                if code != 0 and not _missing_extra(2, _last_error_line(text)):
                    failures.append(f"{doc}: python blocks -> exit {code}: {text.strip()[-600:]}")
    finally:
        torch.set_num_threads(threads)  # gbev train --threads 1 ran in this process
    assert not failures, "\n".join(failures)
    assert len(ran) >= 28, ran
    assert (tmp_path / "runs" / "tiny" / "best_onnx" / "manifest.json").is_file()
    assert (tmp_path / "frame3.png").is_file() and (tmp_path / "out" / "000000.png").is_file()


def _preset_params():
    for c in all_commands():
        if c.kind == "preset":
            yield pytest.param(c, id=f"{c.doc}: {c.text}", marks=[pytest.mark.slow])


@pytest.mark.parametrize("cmd", list(_preset_params()))
def test_preset_command_runs(cmd, tmp_path, monkeypatch, run_cli):
    """`gbev bench --preset paper|tiny ...` exports a random-weight model first (minutes): outside the chain."""
    pytest.importorskip("torch")
    monkeypatch.chdir(tmp_path)
    args = shorten(shlex.split(cmd.text)[1:], cmd.doc, {"F": str(tmp_path / "f.json")})
    code, out, err = run_cli(args)
    assert code == 0 or _missing_extra(code, err), err


@pytest.mark.parametrize("name", ["default_model", "default_model_int8"])
def test_shipped_models_find_their_checkpoint_and_match_its_config(name):
    """`gbev bench --compare-torch` without --ckpt: model.pt inside the float dir, the INT8 twin's relative
    path, and configs compared as ModelConfigs (keys added since the export take their defaults)."""
    pytest.importorskip("torch")
    from gaussianbev.export.bench_torch import same_config
    from gaussianbev.runtime.engine.manifest import read_manifest
    from gaussianbev.runtime.evaluation.bench import source_checkpoint
    from gaussianbev.training.checkpoint import load_checkpoint

    d = REPO / "runtime" / name
    if not (d / "manifest.json").is_file():
        pytest.skip(f"runtime/{name} is not in this checkout")
    m = read_manifest(d)
    ckpt = source_checkpoint(d, m)
    assert ckpt is not None and ckpt.resolve() == (REPO / "runtime" / "default_model" / "model.pt").resolve()
    cfg = load_checkpoint(ckpt)[0]
    assert same_config(cfg, m.config)
    assert not same_config(cfg.with_(embed_dim=cfg.embed_dim + 1), m.config)
