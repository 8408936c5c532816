"""The model and its layers (torch): image backbones (EfficientNet, ResNet), the neck, the gaussian
generator, the differentiable rasterizer and its compiled compositing kernel, the BeV head, the
projection-lift baseline, quaternions, the losses, `GaussianBeV` / `build_model`, and which parts may
run in low precision (`precision`).

May import: torch, `gaussianbev.config` and `gaussianbev.runtime` (the geometry and the splat contract
the runtime shares); nothing of `data`, `training`, export or the CLI. Importing this package loads
nothing: import the module you need.
"""
