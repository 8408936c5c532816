"""One flag per meaning across the verbs, shared help texts, old spellings as hidden aliases,
the same --precision selection in every verb that runs the default model, no "1 frames" and no
leading blank line."""

from __future__ import annotations

import pytest
import typer

from gaussianbev.cli.main import app
from gaussianbev.cli.options import ALIASES, rewrite_aliases
from gaussianbev.runtime.errors import ParameterError, UserError

SHARED = ("--threads", "--splat", "--provider", "--engine", "--precision", "--model")
DEFAULT_MODEL_VERBS = ("infer", "eval", "bench", "demo")


def _commands() -> dict:
    group = typer.main.get_command(app)
    return dict(group.commands)


def _option(cmd, flag):
    return next((p for p in cmd.params if flag in p.opts), None)


def test_shared_options_have_one_help_and_one_bound():
    cmds = _commands()
    for flag in SHARED:
        helps, bounds = {}, set()
        for name, cmd in cmds.items():
            p = _option(cmd, flag)
            if p is None or name == "train" or name in ("quantize", "export") and flag == "--model":
                continue  # train: torch's threads and training precision; quantize: the float model it starts
                # from; export: the model dir it adds model.onnx to (no shipped-model default)
            helps.setdefault(p.help, []).append(name)
            bounds.add(p.min)
        assert len(helps) == 1, (flag, helps)
        assert len(bounds) == 1, (flag, bounds)


def test_one_name_per_meaning():
    cmds = _commands()
    for name, cmd in cmds.items():
        frames = _option(cmd, "--frames")
        if frames is not None:
            assert frames.type_descriptor.annotation is int, f"{name} --frames is not a count"
        assert _option(cmd, "--force") is None, name
        assert _option(cmd, "--version") is None, f"{name} --version is not the program's version"
        out = _option(cmd, "--out")
        assert out is None or "-o" in out.opts, f"{name} --out has no -o"
        model = _option(cmd, "--model")
        assert model is None or "-m" in model.opts, f"{name} --model has no -m"
    assert _option(cmds["infer"], "--workers") is None and _option(cmds["infer"], "--ray-workers") is not None
    for verb in DEFAULT_MODEL_VERBS:
        p = _option(cmds[verb], "--precision")
        assert p is not None and p.default == "float32", verb


def test_quantize_help_has_one_default_and_says_what_is_required(run_cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    code, out, _ = run_cli(["quantize", "--help"])
    assert code == 0
    assert "(default 16)" not in out and "[default: 16]" in out
    assert out.count("Required (except with --list-groups)") == 2


def test_rewrite_aliases():
    notes = []
    args = rewrite_aliases("infer", ["--frames", "0:2", "--workers=2", "--frames", "1", "--", "--frames"],
                           lambda old, new: notes.append((old, new)))
    assert args == ["--frame-range", "0:2", "--ray-workers=2", "--frame-range", "1", "--", "--frames"]
    assert notes == [("--frames", "--frame-range"), ("--workers", "--ray-workers")]
    assert rewrite_aliases("synth", ["--frames", "3"], lambda *a: pytest.fail("synth --frames is current")) == \
        ["--frames", "3"]
    assert set(ALIASES) <= set(_commands())


def test_old_spelling_still_works_with_one_deprecation_line(tmp_path, exported, write_scene, run_cli):
    scene = tmp_path / "scene"
    write_scene(scene, 2)
    code, out, err = run_cli(["infer", "--scene-dir", scene, "--out", tmp_path / "o", "--model", exported.model_dir,
                              "--splat", "numpy", "--frames", "0"])
    assert code == 0, err
    assert err.strip().splitlines() == ["deprecated: --frames is now --frame-range (the old spelling goes in a "
                                        "later release)"]
    assert out.startswith("1 frame in ") and (tmp_path / "o" / "000000.png").is_file()
    assert not (tmp_path / "o" / "000001.png").exists()


def test_synth_and_infer_output_starts_with_its_line(tmp_path, exported, run_cli):
    """No blank line first (a transient progress bar off a terminal), and "1 frame", not "1 frames"."""
    scene = tmp_path / "s"  # ground truth on the test model's grid: its picture has a truth panel, no warning
    code, out, err = run_cli(["synth", "--out", scene, "--frames", "1", "--width", "64", "--height", "36",
                              "--grid-extent", "10", "--grid-res", "1"])
    assert code == 0, err
    assert out.startswith("wrote 1 frame to ") and not err.strip()
    code, out, err = run_cli(["infer", "--scene-dir", scene, "--out", tmp_path / "o", "--model", exported.model_dir,
                              "--splat", "numpy"])
    assert code == 0, err
    assert out.startswith("1 frame in ") and err == ""


@pytest.mark.parametrize("verb, args", [("infer", ["--frames", "0", "--frame-range", "2"]),
                                        ("infer", ["--frame-range=2", "--frames=0"]),
                                        ("eval", ["--version", "v1.0-mini", "--nuscenes-version", "v1.0-mini"]),
                                        ("export", ["--force", "--overwrite"])])
def test_old_and_new_spelling_of_one_flag_together_are_refused(verb, args, run_cli):
    """Given both, the last of the two won silently; now they are refused."""
    old = next(a.partition("=")[0] for a in args if a.partition("=")[0] in ALIASES[verb])
    new = ALIASES[verb][old]
    with pytest.raises(UserError, match=f"^{old} is the old spelling of {new}: give {new} alone$"):
        rewrite_aliases(verb, args, lambda *a: None)
    code, out, err = run_cli([verb, *args])
    assert code == 2 and err.strip().splitlines() == [f"error: {old} is the old spelling of {new}: give {new} alone"]
    assert rewrite_aliases(verb, ["--", *args], lambda *a: None) == ["--", *args]  # after `--`: not flags


@pytest.mark.parametrize("verb", ["infer", "eval", "bench", "demo", "quantize"])
def test_threads_zero_is_the_runtimes_one_line(verb, run_cli, tmp_path):
    """docs/api.md promises `--threads must be >= 1, got 0`, not typer's box; nothing runs."""
    code, out, err = run_cli([verb, "--threads", "0", *(["--splat-only"] if verb == "bench" else [])])
    assert code == 2 and err == "error: --threads must be >= 1, got 0\n", err
    assert not list(tmp_path.iterdir())


def test_threads_above_the_logical_cores_warn_and_far_above_are_refused(run_cli, monkeypatch):
    """`--threads 4096` on 2 cores took 30 s a frame, silently."""
    from gaussianbev.runtime.engine import ort_session

    monkeypatch.setattr(ort_session, "logical_cores", lambda: 2)
    monkeypatch.setattr(ort_session, "_warned_threads", set())
    code, _, err = run_cli(["bench", "--splat-only", "--threads", "4096"])
    assert code == 2 and err.startswith("error: --threads 4096 is over 4x the 2 logical cores here (at most 8;"), err
    assert len(err.strip().splitlines()) == 1
    assert ort_session.check_threads(8) == 8
    with pytest.raises(ParameterError, match="^threads 9 is over 4x"):
        ort_session.SessionConfig(threads=9)
    assert ort_session._warned_threads == {8}
    assert ort_session.check_threads(2) == 2 and ort_session._warned_threads == {8}  # at the cores: no warning


def test_quantize_method_help_default_and_performance_doc_agree(run_cli, monkeypatch):
    """The help said "default: the configuration measured best" of a default (minmax) that
    docs/performance.md measures 0.1 points below percentile, the method the shipped INT8 model uses."""
    import re
    from pathlib import Path

    pytest.importorskip("onnx")
    from gaussianbev.cli.quantize_cmd import DEFAULT_METHOD
    from gaussianbev.export.quantize import DEFAULT_METHOD as LIBRARY_DEFAULT

    doc = (Path(__file__).resolve().parents[1] / "docs" / "performance.md").read_text()
    table = doc[doc.index("### Calibration method"):doc.index("### Weight range")]
    rows = {m.group(1).strip("* "): m.group(0) for m in re.finditer(r"^\| ([^|]+?) \|.*$", table, re.M)}
    default = [name for name in rows if "(the CLI default)" in name]
    best = [name for name, row in rows.items() if row.startswith("| **")]
    assert default == [f"{LIBRARY_DEFAULT} (the CLI default)"] and DEFAULT_METHOD == LIBRARY_DEFAULT
    assert len(best) == 1 and best[0].startswith("percentile") and "the shipped model" in best[0]
    monkeypatch.setenv("COLUMNS", "400")
    code, out, _ = run_cli(["quantize", "--help"])
    line = " ".join(next(ln for ln in out.splitlines() if "--method" in ln).split())
    assert code == 0 and f"{DEFAULT_METHOD} (the default:" in line and f"[default: {DEFAULT_METHOD}]" in out
    assert "percentile (the most accurate measured, what the shipped INT8 model uses" in line
    assert "measured best" not in line
