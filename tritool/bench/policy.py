"""`tritool bench policy`: do the tokens drive? The paper's Table 2 question on held-out planning scenes.

One small autoregressive LLaMA-style Transformer (the decoder of `bench prefill`, tritool/bench/policy_model.py)
predicts the next 5 s of ego trajectory (10 tokens of 0.5 s, decoded to 10 Hz) from the last 1 s of ego
trajectory plus one timestep of sensor tokens from the 4 front cameras, with the sensor tokens being

- `past`: none (past trajectory only);
- `patch-160`: the trained autoencoder's image encoder, each feature map pooled to 160 tokens (10 x 16);
- `tri-8-8-8`, `tri-8-8-8-half`, `tri-4-6-6`, `tri-4-6-6-half`: triplane tokens of the same autoencoder,
  full or halfplane; the names are the paper's patch sizes on its 96x96x48 grid, and on a smaller grid the
  patch is scaled by the same factor (48x48x24: (4,4,4) and (2,3,3)), so every variant has the paper's
  token count (288 / 180 / 704 / 416 per timestep) and each token covers the same share of the planes;
- `flex-180`: Flex scene tokens (Yang et al. 2025) at the (8,8,8)-halfplane count, trained end to end with the
  policy on the (frozen, precomputed) 160 image tokens per camera.

Same steps, batches, data and seeds for every variant. The autoencoder and every policy train only on the
training scenes; every 10th training scene is the policies' validation scene (not fitted on; the weights of
the step with the lowest validation loss, checked every 50 steps, are kept, the same rule for every variant);
all numbers are on held-out scenes, listed with the trained ones in the output. Timing:
tokenizer (image encoder + lifting, or encoder + pooling, then the policy's sensor adapter) and prefill
(the decoder over sensor tokens + past token), batch 1, medians, in one process, as ratios to patch-160.
"""

from __future__ import annotations

import json
import math
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from tritool.bench.harness import machine, time_median
from tritool.bench.prefill import DecoderSize
from tritool.errors import TritoolError

PAPER_GRID = (96, 96, 48)
PAPER_PATCHES = {"8-8-8": (8, 8, 8), "4-6-6": (4, 6, 6)}
VARIANTS = ("past", "patch-160", "tri-8-8-8", "tri-8-8-8-half", "tri-4-6-6", "tri-4-6-6-half", "flex-180")
HORIZONS_S = (1.0, 3.0, 5.0)
GROUPS_FIXED = ("all", "vision", "cruise")


@dataclass
class PolicyBenchConfig:
    work: Path = Path("runs/bench-policy")
    scenes: int = 120
    heldout: int = 20  # the last scenes of the set (the five scenarios in turn, so balanced when a multiple of 5)
    data_seed: int = 0
    frames: int = 71
    anchor_stride: int = 2  # every 2nd anchor frame of a scene (10, 12, .., 20): neighbours are near copies
    image_hw: tuple[int, int] = (48, 72)  # rendered and autoencoder input size
    cameras: tuple[str, ...] = ("CAM_FRONT_WIDE", "CAM_FRONT_TELE", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT")
    grid: tuple[int, int, int] = (48, 48, 24)
    ae_steps: int = 600
    ae_overrides: list[str] = field(default_factory=list)
    variants: tuple[str, ...] = VARIANTS
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 300
    batch: int = 8
    lr: float = 2e-3
    weight_decay: float = 0.01
    token_dropout: float = 0.0  # training-time dropout of whole sensor tokens (the same for every variant)
    eval_every: int = 50  # steps between validation losses (the best step's weights are kept)
    val_every: int = 10  # every val_every-th training scene is the policies' validation scene (not fitted on)
    policy_workers: int | None = None  # processes training policies side by side (None: up to 2, the CPU count)
    dim: int = 64
    layers: int = 2
    heads: int = 4
    ffn: int = 172
    flex_layers: int = 2
    samples: int = 6  # K of minADE_K
    temperature: float = 1.0
    timing_repeats: int = 5
    reference_decoder: str | None = "tiny"  # also time the prefill with bench prefill's decoder of this size
    workers: int | None = None  # scene rendering processes
    threads: int | None = None  # torch threads (None: leave as is)

    @classmethod
    def quick(cls, work: Path) -> "PolicyBenchConfig":
        """CI size: 2 scenes (one held out), 1 anchor each, 1 camera, tiny images, a few steps (a smoke test)."""
        return cls(work=work, scenes=2, heldout=1, frames=61, image_hw=(24, 40), cameras=("CAM_FRONT_WIDE",),
                   ae_steps=2, seeds=(0,), steps=2, policy_workers=1,
                   batch=2, timing_repeats=1, ae_overrides=["image_hw=[24,40]", "train.rays_per_step=256"])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["work"] = str(self.work)
        return json.loads(json.dumps(d))

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyBenchConfig":
        d = dict(d)
        d["work"] = Path(d["work"])
        for k in ("image_hw", "cameras", "grid", "variants", "seeds"):
            d[k] = tuple(d[k])
        return cls(**d)


def triplane_patch(paper_name: str, grid: tuple[int, int, int]) -> tuple[int, int, int]:
    """The patch on `grid` that covers the same share of each plane as the paper's patch on 96x96x48."""
    scale = [P / g for P, g in zip(PAPER_GRID, grid)]
    if len(set(scale)) != 1 or scale[0] < 1:
        raise TritoolError(f"grid {grid} is not 96x96x48 scaled down by one factor; the paper's patch sizes "
                           f"cannot be mapped onto it")
    out = []
    for p in PAPER_PATCHES[paper_name]:
        q = p / scale[0]
        if q != int(q) or q < 1:
            raise TritoolError(f"paper patch {paper_name} scaled by 1/{scale[0]:g} is not whole on grid {grid}")
        out.append(int(q))
    return tuple(out)


def variant_spec(name: str, cfg: PolicyBenchConfig) -> dict:
    from tritool.tokens.budget import token_budget

    if name not in VARIANTS:
        raise TritoolError(f"unknown policy variant {name!r}; have {', '.join(VARIANTS)}")
    if name == "past":
        return {"kind": "none", "tokens": 0}
    if name == "patch-160":
        return {"kind": "patch", "tokens": 160 * len(cfg.cameras)}
    if name.startswith("tri-"):
        paper = name[4:9]
        half = name.endswith("-half")
        patch = triplane_patch(paper, cfg.grid)
        n = token_budget(cfg.grid, patch, halfplane=half)["per_timestep"]
        return {"kind": "triplane", "paper_patch": list(PAPER_PATCHES[paper]), "patch": list(patch), "halfplane": half,
                "tokens": n}
    if name == "flex-180":
        n = token_budget(cfg.grid, triplane_patch("8-8-8", cfg.grid), halfplane=True)["per_timestep"]
        return {"kind": "flex", "tokens": n, "encoder_layers": cfg.flex_layers}
    raise TritoolError(f"unknown policy variant {name!r}; have {', '.join(VARIANTS)}")


# ----------------------------------------------------------------------------------------- data
class Samples:
    """Anchor samples: sensor inputs (float16 as cached, standardised per batch with training statistics), past
    features, trajectory tokens and the ground-truth future, split into train / validation / scored anchors."""

    def __init__(self, doc: dict, train_scenes: list[str], tokenizer, val_scenes: list[str] = (),
                 traj_tokens: np.ndarray | None = None):
        from tritool.bench.policy_model import past_features
        from tritool.bench.trajectory_tokens import speed_at_t0

        self.doc = doc
        scenes = doc["scene"]
        fit = set(train_scenes) - set(val_scenes)
        self.train_idx = torch.tensor([i for i, s in enumerate(scenes) if s in fit], dtype=torch.long)
        self.val_idx = torch.tensor([i for i, s in enumerate(scenes) if s in set(val_scenes)], dtype=torch.long)
        self.test_idx = torch.tensor([i for i, s in enumerate(scenes) if s not in set(train_scenes)], dtype=torch.long)
        if not len(self.train_idx) or not len(self.test_idx):
            raise TritoolError("the policy benchmark needs anchors in both trained and held-out scenes")
        xy, yaw = doc["xy"].double().numpy(), doc["yaw"].double().numpy()
        P = 10
        self.future = xy[:, P + 1:]
        self.v0 = np.array([speed_at_t0(p) for p in xy[:, : P + 1]])
        if traj_tokens is None:
            traj_tokens = trajectory_targets(doc, tokenizer)
        self.tokens = torch.as_tensor(traj_tokens, dtype=torch.long)
        self.past = past_features(torch.from_numpy(xy[:, : P + 1]).float(), torch.from_numpy(yaw[:, : P + 1]).float(),
                                  torch.from_numpy(self.v0).float())
        # Inputs standardised per channel with statistics of the training anchors only (every sensor input alike:
        # patch tokens over anchors and tokens, each plane over anchors and cells).
        self.stats = {"patch": _channel_stats(doc["patch"], self.train_idx, channel_dim=2)}
        for p in ("xy", "xz", "yz"):
            self.stats[p] = _channel_stats(doc[f"planes_{p}"], self.train_idx, channel_dim=1)
        self.scenario = doc["scenario"]

    def sensor(self, kind: str, idx: torch.Tensor):
        if kind == "none":
            return None
        if kind in ("patch", "flex"):
            m, sd = self.stats["patch"]
            return (self.doc["patch"][idx].float() - m) / sd
        out = []
        for p in ("xy", "xz", "yz"):
            m, sd = self.stats[p]
            out.append((self.doc[f"planes_{p}"][idx].float() - m) / sd)
        return tuple(out)


def trajectory_targets(doc: dict, tokenizer) -> np.ndarray:
    """(A, n_tokens) trajectory tokens of every anchor's ground-truth future."""
    from tritool.bench.trajectory_tokens import speed_at_t0

    xy = doc["xy"].double().numpy()
    return np.stack([tokenizer.encode(x[11:], speed_at_t0(x[:11])) for x in xy])


def _channel_stats(x: torch.Tensor, idx: torch.Tensor, channel_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std per channel over the anchors idx (and every other axis), accumulated in float64 chunks;
    shaped to broadcast against a batch of x."""
    C = x.shape[channel_dim]
    total, sq, n = torch.zeros(C, dtype=torch.float64), torch.zeros(C, dtype=torch.float64), 0
    dims = [d for d in range(x.dim()) if d != channel_dim]
    for chunk in idx.split(64):
        v = x[chunk].double()
        total += v.sum(dim=dims)
        sq += (v * v).sum(dim=dims)
        n += v.numel() // C
    mean = total / n
    std = (sq / n - mean * mean).clamp_min(0).sqrt().clamp_min(1e-4)
    shape = [1] * x.dim()
    shape[channel_dim] = C
    return mean.float().view(shape), std.float().view(shape)


def build_policy(name: str, cfg: PolicyBenchConfig, doc: dict, tokenizer):
    from tritool.bench.policy_model import (PAST_FEATURES, FlexSensor, NoSensor, PatchSensor, Policy,
                                            TriplaneSensor)
    from tritool.tokens.patchify import TokenLayout

    spec = variant_spec(name, cfg)
    size = DecoderSize(cfg.dim, cfg.layers, cfg.heads, cfg.ffn)
    C = int(doc["patch"].shape[-1])
    n_cams = len(doc["cameras"])
    if spec["kind"] == "none":
        sensor = NoSensor(cfg.dim)
    elif spec["kind"] == "patch":
        sensor = PatchSensor(C, int(doc["patch"].shape[1]), cfg.dim)
    elif spec["kind"] == "triplane":
        layout = TokenLayout(tuple(doc["grid"]), tuple(spec["patch"]), spec["halfplane"], int(doc["feat_dim"]))
        sensor = TriplaneSensor(layout, cfg.dim)
    else:
        sensor = FlexSensor(C, n_cams, int(doc["patch"].shape[1]) // n_cams, spec["tokens"],
                            DecoderSize(cfg.dim, cfg.flex_layers, cfg.heads, cfg.ffn))
    past_dim = PAST_FEATURES * 11 + 1
    return Policy(sensor, size, past_dim, tokenizer.vocab, tokenizer.n_tokens, cfg.token_dropout), spec


def train_policy(model, data: Samples, kind: str, cfg: PolicyBenchConfig, seed: int) -> dict:
    """AdamW, warm-up + cosine, `cfg.steps` steps of `cfg.batch` training anchors in a seeded epoch order.

    Every `cfg.eval_every` steps the teacher-forced loss on the validation scenes (training scenes the policy does
    not fit on) is measured; the weights of the best such step are kept (the same rule for every variant)."""
    import copy

    from tritool.bench.policy_model import lr_at

    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    g = torch.Generator().manual_seed(int(seed) * 7919 + 17)
    n = len(data.train_idx)
    order = torch.empty(0, dtype=torch.long)
    losses, curve = [], []
    best = (math.inf, 0, None)
    t0 = time.perf_counter()
    model.train()
    for step in range(cfg.steps):
        if len(order) < cfg.batch:
            order = torch.cat([order, torch.randperm(n, generator=g)])
        idx = data.train_idx[order[: cfg.batch]]
        order = order[cfg.batch:]
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg.steps, cfg.lr, max(1, cfg.steps // 10))
        loss = model.loss(data.sensor(kind, idx), data.past[idx], data.tokens[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(float(loss.detach()))
        if len(data.val_idx) and cfg.eval_every and ((step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps):
            v = validation_loss(model, data, kind)
            curve.append([step + 1, v])
            if v < best[0]:
                best = (v, step + 1, copy.deepcopy(model.state_dict()))
            model.train()
    model.eval()
    if best[2] is not None:
        model.load_state_dict(best[2])
    tail = losses[-max(1, len(losses) // 10):]
    return {"train_s": time.perf_counter() - t0, "final_loss": float(np.mean(tail)), "first_loss": losses[0],
            "best_step": best[1] if best[2] is not None else cfg.steps,
            "best_val_loss": best[0] if best[2] is not None else None, "val_curve": curve}


@torch.no_grad()
def validation_loss(model, data: Samples, kind: str) -> float:
    model.eval()
    total, n = 0.0, 0
    for chunk in data.val_idx.split(32):
        total += float(model.loss(data.sensor(kind, chunk), data.past[chunk], data.tokens[chunk])) * len(chunk)
        n += len(chunk)
    return total / max(n, 1)


def evaluate_policy(model, data: Samples, kind: str, cfg: PolicyBenchConfig, tokenizer, seed: int) -> dict:
    """Greedy and K sampled trajectories for every held-out anchor -> per-anchor errors."""
    from tritool.bench.trajectory_tokens import displacement_errors

    g = torch.Generator().manual_seed(int(seed) * 104729 + 3)
    greedy, samples = [], []
    idx_all = data.test_idx
    for chunk in idx_all.split(32):
        gt, st = model.generate(data.sensor(kind, chunk), data.past[chunk], cfg.samples, g, cfg.temperature)
        greedy.append(gt.numpy())
        samples.append(st.numpy())
    greedy, samples = np.concatenate(greedy), np.concatenate(samples)
    v0 = data.v0[idx_all.numpy()]
    pred = tokenizer.decode(greedy, v0)[:, None]  # (N, 1, S, 2)
    pred_k = tokenizer.decode(samples, v0[:, None])  # (N, K, S, 2)
    gt = data.future[idx_all.numpy()]
    return {"single": displacement_errors(pred, gt, HORIZONS_S), "min_k": displacement_errors(pred_k, gt, HORIZONS_S)}


def group_metrics(errors: dict, scenarios: list[str]) -> dict:
    """Per-anchor errors -> means per group (all, vision-dependent scenarios, each scenario)."""
    from tritool.synthetic.scenarios import PLANNING_SCENARIOS, VISION_SCENARIOS

    sc = np.asarray(scenarios)
    groups = {"all": np.ones(len(sc), bool), "vision": np.isin(sc, VISION_SCENARIOS)}
    for s in PLANNING_SCENARIOS:
        groups[s] = sc == s
    out = {}
    for gname, m in groups.items():
        if not m.any():
            continue
        out[gname] = {"n": int(m.sum())}
        for h in errors["single"]:
            e1, ek = errors["single"][h], errors["min_k"][h]
            out[gname][h] = {"ade": float(e1["ade"][m].mean()), "fde": float(e1["fde"][m].mean()),
                             "min_ade": float(ek["ade"][m].mean()), "min_fde": float(ek["fde"][m].mean())}
    return out


def summarise(per_seed: dict) -> dict:
    """{seed: group metrics} -> {group: {h: {metric: [mean, std]}}} over seeds (std with ddof=0 for 1 seed)."""
    seeds = list(per_seed)
    first = per_seed[seeds[0]]
    out = {}
    for gname, g in first.items():
        out[gname] = {"n": g["n"]}
        for h, metrics in g.items():
            if h == "n":
                continue
            out[gname][h] = {}
            for m in metrics:
                vals = np.array([per_seed[s][gname][h][m] for s in seeds])
                out[gname][h][m] = [float(vals.mean()), float(vals.std(ddof=1) if len(vals) > 1 else 0.0)]
    return out


def _policy_job(job) -> dict:
    """Train and score one (variant, seed) policy on the cached tokens (runs in a worker process)."""
    from tritool.bench.trajectory_tokens import TrajectoryTokenizer

    tokens_path, train_scenes, val_scenes, traj_tokens, cfg_dict, name, seed, keep_state = job
    cfg = PolicyBenchConfig.from_dict(cfg_dict)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    doc = torch.load(tokens_path, map_location="cpu", weights_only=True)
    tokenizer = TrajectoryTokenizer()
    data = Samples(doc, train_scenes, tokenizer, val_scenes, traj_tokens)
    scored = [doc["scenario"][i] for i in data.test_idx.tolist()]
    torch.manual_seed(seed)
    model, spec = build_policy(name, cfg, doc, tokenizer)
    info = train_policy(model, data, spec["kind"], cfg, seed)
    metrics = group_metrics(evaluate_policy(model, data, spec["kind"], cfg, tokenizer, seed), scored)
    return {"name": name, "seed": seed, "info": info, "metrics": metrics,
            "state": model.state_dict() if keep_state else None}


def _pool_size(workers: int | None) -> int:
    import os

    return min(2, os.cpu_count() or 1) if workers is None else max(1, workers)


def _run_jobs(jobs: list, workers: int | None):
    """Yield job results as they finish: in this process for one worker, else in spawned processes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    workers = _pool_size(workers)
    if workers == 1 or len(jobs) == 1:
        for j in jobs:
            yield _policy_job(j)
        return
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
        for f in as_completed([pool.submit(_policy_job, j) for j in jobs]):
            yield f.result()


# ----------------------------------------------------------------------------------------- timing
def time_variants(models: dict, specs: dict, ckpt: Path, doc: dict, data: Samples, cfg: PolicyBenchConfig) -> dict:
    """Per variant at batch 1: tokenizer = image encoder (+ lifting for triplanes, + pooling for patches) + the
    policy's sensor adapter; prefill = the decoder over sensor + past tokens. Medians of cfg.timing_repeats."""
    from tritool.bench.policy_data import patch_tokens
    from tritool.data.dataset import FrameDataset
    from tritool.engine.checkpoint import load_model

    ae, mcfg, _ = load_model(ckpt, "cpu")
    i = int(data.test_idx[0])
    ds = FrameDataset(Path(doc["shards"]), split=None, cameras="all", image_hw=tuple(mcfg.model.image_hw),
                      scenes=[doc["scene"][i]], motion_compensation=mcfg.train.motion_compensation)
    item = next(ds[j] for j, r in enumerate(ds.refs) if r.frame_index == doc["frame_index"][i])
    imgs, K, T = item["images"][None], item["K"][None], item["T_ego_cam"][None]
    reps, warm = cfg.timing_repeats, 1
    with torch.no_grad():
        enc = {
            "none": 0.0,
            "triplane": time_median(lambda: ae.encode(imgs, K, T), reps, warm)["median_s"],
            "patch": time_median(lambda: patch_tokens(ae.encoder(item["images"])), reps, warm)["median_s"],
        }
        enc["flex"] = enc["patch"]
        out = {}
        idx = data.test_idx[:1]
        for name, model in models.items():
            kind = specs[name]["kind"]
            x, past = data.sensor(kind, idx), data.past[idx]
            adapter = 0.0 if kind == "none" else time_median(lambda: model.sensor(x), reps, warm)["median_s"]
            total = time_median(lambda: model.prefill(x, past), reps, warm)["median_s"]
            tok = enc[kind] + adapter
            out[name] = {"tokenizer_ms": 1e3 * tok, "prefill_ms": 1e3 * max(total - adapter, 0.0),
                         "total_ms": 1e3 * (tok + max(total - adapter, 0.0)),
                         "sequence": specs[name]["tokens"] + 1}
            if cfg.reference_decoder:  # the same sequence through a wider decoder (random weights, as bench prefill)
                ref = _reference_decoder(cfg.reference_decoder)
                xr = torch.randn(1, specs[name]["tokens"] + 1, ref.blocks[0].qkv.in_features)
                out[name]["prefill_ref_ms"] = 1e3 * time_median(lambda: ref(xr), reps, warm)["median_s"]
                out[name]["total_ref_ms"] = 1e3 * tok + out[name]["prefill_ref_ms"]
    for key in ("total_ms", "total_ref_ms"):
        base = out.get("patch-160", {}).get(key)
        for v in out.values():
            if key in v:
                v[key.replace("total", "ratio").replace("_ms", "") + "_vs_patch"] = v[key] / base if base else None
    return out


_REFERENCE: dict = {}


def _reference_decoder(size: str):
    from tritool.bench.prefill import SIZES, Decoder

    if size not in SIZES:
        raise TritoolError(f"reference decoder size {size!r} is not one of {', '.join(SIZES)}")
    if size not in _REFERENCE:
        torch.manual_seed(0)
        _REFERENCE[size] = Decoder(SIZES[size]).eval()
    return _REFERENCE[size]


# ----------------------------------------------------------------------------------------- the run
def run_policy_bench(cfg: PolicyBenchConfig, log: Callable[[str], None] = print) -> dict:
    from tritool.bench.policy_data import (encode_anchors, ensure_autoencoder, ensure_planning_data, ensure_shards,
                                           fingerprint)
    from tritool.bench.trajectory_tokens import TrajectoryTokenizer, displacement_errors
    from tritool.synthetic.planning import PlanningDataConfig
    from tritool.engine.config import get_fit_preset, override_fit

    for v in cfg.variants:
        variant_spec(v, cfg)  # bad names / patch sizes fail before any work
    if cfg.anchor_stride < 1 or cfg.steps < 1 or cfg.batch < 1:
        raise TritoolError("anchor_stride, steps and batch must be >= 1")
    if not 1 <= cfg.heldout < cfg.scenes:
        raise TritoolError(f"--heldout must be between 1 and scenes - 1 ({cfg.scenes - 1}), got {cfg.heldout}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    stages = {}
    work = Path(cfg.work)
    work.mkdir(parents=True, exist_ok=True)

    t = time.perf_counter()
    pcfg = PlanningDataConfig(scenes=cfg.scenes, seed=cfg.data_seed, frames=cfg.frames, image_hw=tuple(cfg.image_hw),
                              cameras=tuple(cfg.cameras))
    data_dir, scen = ensure_planning_data(work, pcfg, cfg.workers, log)
    stages["scenes_s"] = time.perf_counter() - t
    names = [s["name"] for s in scen["scenes"]]
    heldout = names[-cfg.heldout:]
    train_scenes = names[: -cfg.heldout]

    t = time.perf_counter()
    h_data = data_dir.name.split("-", 1)[1]
    shards = ensure_shards(data_dir, work / f"shards-{fingerprint([h_data, heldout])}", heldout, log)
    stages["ingest_s"] = time.perf_counter() - t

    t = time.perf_counter()
    over = [f"grid.sx={cfg.grid[0]}", f"grid.sy={cfg.grid[1]}", f"grid.sz={cfg.grid[2]}",
            f"grid.inner_extent_xy={36.0 if cfg.grid[0] >= 48 else 24.0}", f"train.steps={cfg.ae_steps}",
            f"train.val_scenes={json.dumps(heldout)}", "train.checkpoint_every=100000", "train.log_every=50",
            *cfg.ae_overrides]
    fit_cfg = override_fit(get_fit_preset("cpu-small"), over)
    from tritool.engine.config import fit_config_to_dict

    run = work / f"ae-{fingerprint([h_data, fit_config_to_dict(fit_cfg)])}"
    ckpt = ensure_autoencoder(shards, run, fit_cfg, heldout, log)
    stages["autoencoder_s"] = time.perf_counter() - t

    t = time.perf_counter()
    tokens_path = work / f"tokens-{fingerprint([run.name, cfg.anchor_stride])}.pt"
    anchored = [{**s_, "anchor_frames": s_["anchor_frames"][::cfg.anchor_stride]} for s_ in scen["scenes"]]
    doc = encode_anchors(ckpt, shards, anchored, tokens_path, log)
    doc["shards"] = str(shards)
    stages["encode_s"] = time.perf_counter() - t

    tokenizer = TrajectoryTokenizer()
    val_scenes = train_scenes[cfg.val_every - 1::cfg.val_every] if cfg.val_every else []
    traj_tokens = trajectory_targets(doc, tokenizer)
    data = Samples(doc, train_scenes, tokenizer, val_scenes, traj_tokens)
    scored = [doc["scenario"][i] for i in data.test_idx.tolist()]
    floor = displacement_errors(tokenizer.decode(data.tokens[data.test_idx].numpy(), data.v0[data.test_idx.numpy()])[:, None],
                                data.future[data.test_idx.numpy()], HORIZONS_S)
    t = time.perf_counter()
    job_cfg = cfg.to_dict()
    if cfg.threads is None and _pool_size(cfg.policy_workers) > 1:
        job_cfg["threads"] = 1  # one thread per worker: more would oversubscribe the cores the pool already fills
    jobs = [(str(tokens_path), train_scenes, val_scenes, traj_tokens, job_cfg, name, seed, seed == cfg.seeds[0])
            for name in cfg.variants for seed in cfg.seeds]
    outcomes = {}
    for res in _run_jobs(jobs, cfg.policy_workers):
        outcomes[(res["name"], res["seed"])] = res
        info, m = res["info"], res["metrics"]
        log(f"policy {res['name']} seed {res['seed']}: loss {info['first_loss']:.2f} -> {info['final_loss']:.2f} in "
            f"{info['train_s']:.0f} s (kept step {info['best_step']}); held-out minADE_{cfg.samples}@5s "
            f"{m['all']['5s']['min_ade']:.2f} m, ADE@5s {m['all']['5s']['ade']:.2f} m")
    results: dict = {}
    models: dict = {}
    specs: dict = {}
    for name in cfg.variants:
        torch.manual_seed(cfg.seeds[0])
        model, spec = build_policy(name, cfg, doc, tokenizer)
        model.load_state_dict(outcomes[(name, cfg.seeds[0])]["state"])
        models[name], specs[name] = model.eval(), spec
        per_seed = {s_: outcomes[(name, s_)]["metrics"] for s_ in cfg.seeds}
        results[name] = {**spec, "params": sum(p.numel() for p in model.parameters()),
                         "seeds": {str(s_): {"metrics": per_seed[s_], **outcomes[(name, s_)]["info"]} for s_ in cfg.seeds},
                         "summary": summarise(per_seed)}
    stages["policies_s"] = time.perf_counter() - t
    t = time.perf_counter()
    timing = time_variants(models, specs, ckpt, doc, data, cfg)
    for name in results:
        results[name]["timing"] = timing[name]
    stages["timing_s"] = time.perf_counter() - t
    usage = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return {
        "benchmark": "policy",
        "config": cfg.to_dict(),
        "machine": machine(),
        "scenes": {"trained": train_scenes, "scored": heldout, "policy_validation": val_scenes,
                   "scenario_of": {s["name"]: s["scenario"] for s in scen["scenes"]},
                   "autoencoder_trained_on": json.loads((run / "config.json").read_text()).get("train_scenes")},
        "anchors": {"trained": int(len(data.train_idx)), "validation": int(len(data.val_idx)),
                    "scored": int(len(data.test_idx)),
                    "scored_by_scenario": {s: scored.count(s) for s in sorted(set(scored))}},
        "paths": {"data": str(data_dir), "shards": str(shards), "autoencoder": str(ckpt)},
        "tokenizer_floor": group_metrics({"single": floor, "min_k": floor}, scored),
        "definitions": {
            "ADE@T / FDE@T": "greedy (argmax) trajectory: mean / final L2 over the 10 Hz waypoints up to T",
            "minADE_K@T": f"best of K={cfg.samples} trajectories sampled token by token from the policy's softmax "
                          f"(temperature {cfg.temperature}), per horizon",
            "ms/step": "tokenizer (encoder + lifting or pooling + the policy's sensor adapter) + prefill (decoder over "
                       "sensor + past tokens), batch 1, median; 'reference decoder': the prefill through bench "
                       "prefill's decoder of that size instead (random weights), to show where larger decoders go",
            "tokens": f"sensor tokens per timestep ({len(cfg.cameras)} cameras); the decoder also reads 1 past token",
            "vision": "curve_left, curve_right, lead_brake, obstacle scenes",
            "spread": "mean and sample standard deviation over the seeds",
        },
        "variants": results,
        "stages_s": stages,
        "wall_s": time.perf_counter() - t_start,
        "cpu_s": sum(u.ru_utime + u.ru_stime for u in usage),
    }


# ----------------------------------------------------------------------------------------- reporting
def _pm(v) -> str:
    return f"{v[0]:.2f} ± {v[1]:.2f}"


def table_rows(result: dict, group: str = "all") -> list[list[str]]:
    """Rows of the paper-style table: variant, tokens/timestep, minADE_K @1/3/5 s, ADE/FDE @5 s, time per step
    with the policy's decoder and with the reference decoder (both as ratios to patch-160)."""
    def ms(tm, key, ratio):
        if key not in tm:
            return "-"
        r = tm.get(ratio)
        return f"{tm[key]:.1f}" + (f" ({r:.2f})" if r else "")

    rows = []
    for name, r in result["variants"].items():
        s = r["summary"].get(group)
        if s is None:
            continue
        tm = r.get("timing", {})
        rows.append([name, str(r["tokens"]), _pm(s["1s"]["min_ade"]), _pm(s["3s"]["min_ade"]), _pm(s["5s"]["min_ade"]),
                     _pm(s["5s"]["ade"]), _pm(s["5s"]["fde"]), ms(tm, "total_ms", "ratio_vs_patch"),
                     ms(tm, "total_ref_ms", "ratio_ref_vs_patch")])
    return rows


def table_header(result: dict) -> list[str]:
    k = result["config"]["samples"]
    ref = result["config"].get("reference_decoder") or "-"
    return ["variant", "tokens/step", f"minADE{k}@1s", f"minADE{k}@3s", f"minADE{k}@5s", "ADE@5s", "FDE@5s",
            "ms/step (vs patch)", f"ms/step, {ref} decoder (vs patch)"]


def markdown_table(result: dict, group: str = "all") -> str:
    head = table_header(result)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(result, group)]
    return "\n".join(lines)


def figure(result: dict, path) -> None:
    """PNG like the paper's Table 2 (+ Fig. 4's time axis): minADE_K at 1/3/5 s per variant on all held-out
    scenes and on the vision-dependent ones (error bars: std over seeds), and time per step vs tokens."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["variants"])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    width = 0.8 / len(HORIZONS_S)
    for ax, group in zip(axes[:2], ("all", "vision")):
        for hi, h in enumerate(HORIZONS_S):
            key = f"{h:g}s"
            vals = [result["variants"][n]["summary"].get(group, {}).get(key, {}).get("min_ade", [np.nan, 0]) for n in names]
            ax.bar(np.arange(len(names)) + hi * width, [v[0] for v in vals], width, yerr=[v[1] for v in vals],
                   capsize=2, label=f"@{key}")
        ax.set_xticks(np.arange(len(names)) + width, names, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel(f"minADE_{result['config']['samples']} (m)")
        n = result["variants"][names[0]]["summary"].get(group, {}).get("n", 0)
        ax.set_title(f"held-out, {group} ({n} anchors)")
        ax.legend(fontsize=8)
    ax = axes[2]
    ref = result["config"].get("reference_decoder")
    for i, n in enumerate(names):
        r = result["variants"][n]
        c = f"C{i % 10}"
        ax.scatter(r["tokens"], r["timing"]["total_ms"], s=30, color=c, marker="o")
        ax.annotate(n, (r["tokens"], r["timing"]["total_ms"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        if "total_ref_ms" in r["timing"]:
            ax.scatter(r["tokens"], r["timing"]["total_ref_ms"], s=30, color=c, marker="^")
    ax.set_xlabel("sensor tokens per timestep")
    ax.set_ylabel("tokenizer + prefill (ms, batch 1)")
    if ref:
        ax.scatter([], [], marker="o", color="k", label="policy decoder")
        ax.scatter([], [], marker="^", color="k", label=f"{ref} decoder")
        ax.legend(fontsize=8)
    ax.set_title(result["machine"].get("gpu", "CPU"))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(result: dict, out_json: Path) -> dict:
    """JSON + Markdown table (all and vision-dependent scenes) + PNG beside it."""
    from tritool.atomic import write_bytes_atomic, write_json_atomic

    out_json = Path(out_json)
    write_json_atomic(out_json, result)
    md = (f"held-out, all scenarios\n\n{markdown_table(result, 'all')}\n\n"
          f"held-out, vision-dependent scenarios\n\n{markdown_table(result, 'vision')}\n")
    write_bytes_atomic(out_json.with_suffix(".md"), md.encode())
    figure(result, out_json.with_suffix(".png"))
    return {"json": str(out_json), "table": str(out_json.with_suffix(".md")), "figure": str(out_json.with_suffix(".png"))}


