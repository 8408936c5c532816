"""Training and the torch evaluation: `run.Run` / `open_run` (a run's state and its step loop),
`recipe` (the run's options and how its data, model, optimiser and schedule are built), `step` (the
one optimizer step, its record, the metrics window, the progress bar), `checkpoint`, `distributed`,
`evaluate` (validation IoU and `gbev eval --ckpt`) and `run_log` (metrics.jsonl read back).

May import: torch, `gaussianbev.nn`, `gaussianbev.data`, `gaussianbev.config` and `gaussianbev.runtime`;
nothing of export or the CLI. Importing this package loads nothing: import the module you need.
"""
