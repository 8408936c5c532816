"""Tables of `gbev bench` reports for people (the reports themselves are built in `runtime/evaluation/bench.py`)."""

from __future__ import annotations

from gaussianbev.runtime.engine.result import STAGES, THREE_PIECE

GRAPH_ROW = "model.onnx"  # the graph stage's row: generator, splat and head in one ONNX Runtime call


def shown_stages(rep: dict) -> list[str]:
    """The stages a report's pipeline has: the three pieces, or model.onnx in their place (--splat graph)."""
    graph = rep["settings"]["splat"] == "graph"
    return [s for s in STAGES if (s not in THREE_PIECE if graph else s != "graph")]


def _fmt_stats(st: dict) -> list[str]:
    return [f"{st[k]:.1f}" for k in ("min", "p50", "p90", "p99", "mean")]


def print_pipeline(console, rep: dict) -> None:
    from rich.table import Table

    m, st = rep["model"], rep["settings"]
    weights = ("RANDOM weights (timing is real; masks are meaningless)" if m["weights"] == "random"
               else f"weights: {m['weights']}")
    table = Table(title=f"gbev bench: {m['preset']} preset, {weights}", title_justify="left")
    for col in ("stage", "min ms", "p50 ms", "p90 ms", "p99 ms", "mean ms", "share"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    total = rep["e2e"]["mean"]
    for name in shown_stages(rep):
        s = rep["stages"][name]
        table.add_row(GRAPH_ROW if name == "graph" else name, *_fmt_stats(s), f"{100 * s['mean'] / total:.0f} %")
    table.add_row("end to end", *_fmt_stats(rep["e2e"]), "100 %", style="bold")
    table.add_row("compute (no decode)", *_fmt_stats(rep["compute"]), "")
    if "torch" in rep:
        table.add_row("torch eager e2e", *_fmt_stats(rep["torch"]["e2e"]), "", style="yellow")
    if "torch_bf16" in rep:
        table.add_row("torch bf16 e2e", *_fmt_stats(rep["torch_bf16"]["e2e"]), "", style="yellow")
    console.print(table)
    if st["splat"] == "graph":
        console.print(f"{GRAPH_ROW}: generator, splat and head in one ONNX Runtime call, timed as one stage (the "
                      "splat's own share is inside it; `gbev bench --splat-only` times the splat graph alone)",
                      highlight=False)
    mach = rep["machine"]
    rows = [
        ("model", f"{m['dir']} ({m['preset']}, weights {m['weights']})"),
        ("precision", precision_text(m)),
        ("input", f"{m['cameras']} cameras {m['camera_wh'][0]}x{m['camera_wh'][1]} -> network "
                  f"{m['input_hw'][1]}x{m['input_hw'][0]}"),
        ("gaussians", (f"{m['gaussians']:,} (C = {m['embed_dim']}), BeV {m['bev_hw'][0]}x{m['bev_hw'][1]}, "
                       f"{rep['splat_stats'].get('pairs_composited', 0):,} pairs composited")),
        ("provider", ", ".join(st["providers"]) + (f" (engine {st['engine']})" if st.get("engine") else "")),
        ("threads", f"ONNX Runtime {st['threads']}, splatter {st['splat_threads'] or '-'}"
                    + (f", torch {rep['torch']['threads']}" if "torch" in rep else "")
                    + f"; spinning {'on' if st['allow_spinning'] else 'off'}"),
        ("splat backend", st["splat"]),
        ("frames", f"{st['scene']}: {st['frames']} frame(s); decode = {st['decode']}"),
        ("fps", f"{rep['fps']:.2f} (1000 / mean e2e), {rep['fps_p50']:.2f} at p50"),
        ("peak RSS", f"{rep['peak_rss_mib']:.0f} MiB" + (" (includes the torch model)" if "torch" in rep else "")),
        ("iterations", f"{rep['iterations']} measured after {st['warmup']} warm-up"),
        ("machine", (f"{mach['cpu']}, {mach['physical_cores']} physical / {mach['logical_cores']} logical cores, "
                     f"load avg {mach['load_avg_1_5_15']}")),
    ]
    for k, v in rows:
        console.print(f"[bold]{k:>13}[/bold]  {v}", highlight=False)


SPLAT_WIDTH = 78  # the splat-only report fits an 80-column terminal, as trtexec's and onnxruntime_perf_test's do


def splat_report_lines(rep: dict) -> list[str]:
    """The splat-only report as lines of at most SPLAT_WIDTH characters: one row per backend (times in ms, p50
    against the bound and CPU time against the 1-thread bound), the workload and the bound above, the rate R and
    the machine below. Targets (and whether they were met) are in the JSON, not here: a ratio above a target
    is a measurement, not a failure."""
    import textwrap

    w, t = rep["workload"], rep["threads"]
    pairs = {b["pairs"] for b in rep["backends"].values()}
    bound = {round(b["bound_ms"], 2) for b in rep["backends"].values()}
    lines = [f"gbev bench --splat-only: M = {w['gaussians']:,}, C = {w['channels']}, BeV "
             f"{w['bev_hw'][0]}x{w['bev_hw'][1]} at {w['resolution_m']} m, seed {w['seed']}",
             f"{t} thread(s); P = {', '.join(f'{p:,}' for p in sorted(pairs))} pairs composited; bound 2 P C / R = "
             f"{', '.join(f'{b:.2f}' for b in sorted(bound))} ms",
             "",
             f"{'backend':<8}{'min':>8}{'p50':>8}{'p90':>8}{'p99':>8}{'mean':>8}{'p50/bound':>11}{'CPU/bound':>11}",
             f"{'':<8}{'ms':>8}{'ms':>8}{'ms':>8}{'ms':>8}{'ms':>8}{'':>11}{'(1 thread)':>11}"]
    for name, b in rep["backends"].items():
        st = b["time"]
        lines.append(f"{name:<8}" + "".join(f"{st[k]:>8.1f}" for k in ("min", "p50", "p90", "p99", "mean"))
                     + f"{b['ratio_p50']:>10.1f}x{b['cpu_ratio_p50']:>10.1f}x")
    mach = rep["machine"]
    prose = (f"R = {rep['matmul_gflops']:.1f} GFLOP/s for {t} thread(s) ({rep['matmul_gflops_per_core']:.1f} per "
             f"thread), measured now: the larger of NumPy float32 matmul on {rep['matmul_threads']} BLAS thread(s) "
             f"({rep['matmul_gflops_measured']:.1f}) and {t} x the 1-thread rate "
             f"({rep['matmul_gflops_1_thread']:.1f}). "
             f"{mach['cpu']}, {mach['physical_cores']} physical cores, load avg {mach['load_avg_1_5_15']}.")
    if rep["matmul_contended"]:
        prose += (f" Note: multi-threaded BLAS ran under half the 1-thread rate per thread (busy cores), so R is {t} x "
                  "the 1-thread rate; on busy cores the splat's wall time suffers too: --threads 1 gives the "
                  "cleanest figure.")
    return [*lines, "", *textwrap.wrap(prose, SPLAT_WIDTH, break_on_hyphens=False)]


def print_splat(console, rep: dict) -> None:
    for line in splat_report_lines(rep):
        console.print(line, highlight=False, markup=False, soft_wrap=True)


def precision_text(model: dict) -> str:
    """`generator int8, head float32` (reports written before precisions were recorded: float32)."""
    prec = model.get("precision") or {"generator": "float32", "head": "float32"}
    return ", ".join(f"{g} {p}" for g, p in prec.items())


def pipeline_line(rep: dict) -> str:
    """The one-line summary of a pipeline report."""
    line = (f"{rep['model']['preset']}: end to end p50 {rep['e2e']['p50']:.1f} ms ({rep['fps']:.2f} fps), "
            + (f"model.onnx {rep['stages']['graph']['p50']:.1f} ms (generator + splat + head), "
               if rep['settings']['splat'] == "graph" else
               f"splat {rep['stages']['splat']['p50']:.1f} ms ({rep['settings']['splat']}), ")
            + f"peak RSS {rep['peak_rss_mib']:.0f} MiB")
    if "torch" in rep:
        t = rep["torch"]
        line += (f"; torch eager p50 {t['e2e']['p50']:.1f} ms: speedup {t['speedup_p50']:.2f}x at p50, "
                 f"{t['speedup_mean']:.2f}x on means")
    if "torch_bf16" in rep:
        t = rep["torch_bf16"]
        line += (f"; torch bf16 autocast p50 {t['e2e']['p50']:.1f} ms: speedup {t['speedup_p50']:.2f}x at p50, "
                 f"{t['speedup_mean']:.2f}x on means")
    return line


def splat_line(rep: dict) -> str:
    """The one-line summary of a splat-only report (p50 per backend: the table above has the rest)."""
    summary = ", ".join(f"{n} {b['time']['p50']:.1f} ms" for n, b in rep["backends"].items())
    return f"splat-only, {rep['threads']} thread(s), p50: {summary}"
