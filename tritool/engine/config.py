"""Training configuration (composed with the model's ModelConfig) and its presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from tritool.coerce import build
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.model.presets import (ModelConfig, apply_overrides, config_from_dict, config_to_dict, get_preset,
                                   parse_value)


@dataclass
class TrainConfig:
    steps: int = 1500
    frames_per_step: int = 1  # frames per step per process (each frame: all selected cameras)
    rays_per_step: int = 2048  # random rays for the L1 term, over all cameras of the step's frames
    lpips_patches: int = 2  # patches per step rendered for LPIPS (0 disables LPIPS)
    patch_size: int = 32
    patch_stride: int = 1
    lambda_lpips: float = 0.5  # paper §4: lambda_LPIPS = lambda_1 = 0.5
    lambda_l1: float = 0.5
    lambda_depth: float = 0.0  # > 0 uses depth labels when the shards carry them (appendix B)
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    min_lr_ratio: float = 0.05  # cosine decays to lr * min_lr_ratio
    grad_clip: float = 1.0
    seed: int = 0
    checkpoint_every: int = 250
    keep_checkpoints: int = 3
    log_every: int = 10
    num_workers: int | None = None  # DataLoader processes decoding images; None: automatic (dataset.auto_workers)
    cams: str = "all"
    val_scenes: list[str] | None = None  # held out besides the manifest's val split (see train.run_scenes)
    time_budget_s: float | None = None  # wall-clock budget of the training loop; plans the step count (time_budget.py)
    threads: int | None = None  # intra-op threads; None: chosen at the start (engine/threads.py); runs record theirs
    motion_compensation: bool = True  # each camera at its own image's ego pose, in the frame's reference ego frame
    max_image_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS  # decoding refuses images whose header claims more


@dataclass
class FitConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    preset: str = "cpu-small"


TRAIN_PRESETS = {
    # cpu-small is L1 only: within a 10-minute CPU budget LPIPS gradients cost held-out PSNR (sample_data/,
    # 600 steps, held-out synth-0002 7 cams: L1 alone 20.05 dB, + LPIPS 0.02 on one 32x32 patch 19.63 dB,
    # in earlier 500-step runs the paper's 0.5 / 0.5 was 1.7 dB below L1 alone). The paper preset keeps them.
    # 6144 rays x 16 samples (model preset) instead of 4096 x 32: a 15% cheaper step, as good per step
    # (20.03 vs 20.05 dB at 600 steps), so 2400 steps fit in ~9 minutes on 2 cores. lr 5e-3: +0.37 dB over 3e-3 at 600 steps.
    "cpu-small": TrainConfig(steps=2400, rays_per_step=6144, lpips_patches=0, lambda_lpips=0.0, lr=5e-3),
    # cpu-real: cpu-small's schedule; `fit --time-budget-min 15` sets its step count on a given machine.
    "cpu-real": TrainConfig(steps=2400, rays_per_step=6144, lpips_patches=0, lambda_lpips=0.0, lr=5e-3),
    "paper": TrainConfig(steps=100_000, frames_per_step=1, rays_per_step=8192, lpips_patches=4, lr=4e-4,
                         warmup_steps=1000, checkpoint_every=2000),
}


def get_fit_preset(name: str) -> FitConfig:
    from tritool.errors import TritoolError

    if name not in TRAIN_PRESETS:
        raise TritoolError(f"unknown preset {name!r}; choose from {', '.join(TRAIN_PRESETS)}")
    return FitConfig(model=get_preset(name), train=dataclasses.replace(TRAIN_PRESETS[name]), preset=name)


def fit_config_to_dict(cfg: FitConfig) -> dict:
    return {"preset": cfg.preset, "model": config_to_dict(cfg.model), "train": dataclasses.asdict(cfg.train)}


def fit_config_from_dict(d: dict) -> FitConfig:
    # Runs saved before the switch existed trained with every camera at the frame's ego pose: keep that.
    train = {"motion_compensation": False, **d["train"]}
    return FitConfig(model=config_from_dict(d["model"]), train=build(TrainConfig, train, "train"),
                     preset=d.get("preset", "?"))


def override_fit(cfg: FitConfig, overrides: list[str]) -> FitConfig:
    """'train.lr=1e-3' / 'model.encoder.backbone=resnet18' / 'lifting.variant=grid' (model is the default root)."""
    from tritool.errors import TritoolError

    model_over = []
    train = dataclasses.asdict(cfg.train)
    for o in overrides:
        if "=" not in o:
            raise TritoolError(f"override {o!r} must look like key=value")
        key, value = o.split("=", 1)
        if key.startswith("train."):
            name = key[len("train."):]
            if name not in train:
                raise TritoolError(f"unknown train setting {name!r}; have {', '.join(train)}")
            train[name] = parse_value(value)
        else:
            model_over.append(o[len("model."):] if key.startswith("model.") else o)
    return FitConfig(model=apply_overrides(cfg.model, model_over) if model_over else cfg.model,
                     train=build(TrainConfig, train, "train"), preset=cfg.preset)


def set_fields(cfg: FitConfig, values: dict) -> FitConfig:
    """Copy of cfg with typed values by field path ('train.steps', 'fsq_levels', 'model.lifting.variant'; model
    is the default root), each coerced and checked as every config value is (tritool.coerce); no text round
    trip. What fit's typed flags set (cli/fit.py FIT_FLAGS)."""
    from tritool.errors import TritoolError

    train = dataclasses.asdict(cfg.train)
    model = config_to_dict(cfg.model)
    for key, value in values.items():
        path = key.split(".")
        if path[0] == "train":
            node, path = train, path[1:]
        else:
            node, path = model, path[1:] if path[0] == "model" else path
        for part in path[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
        if not isinstance(node, dict) or path[-1] not in node:
            raise TritoolError(f"no config field {key!r}")
        node[path[-1]] = value
    return FitConfig(model=config_from_dict(model, type(cfg.model)) if model != config_to_dict(cfg.model) else cfg.model,
                     train=build(TrainConfig, train, "train"), preset=cfg.preset)
