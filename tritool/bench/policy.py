"""`tritool bench policy`: do the tokens drive? The paper's Table 2 question on held-out planning scenes.

One small autoregressive LLaMA-style policy (tritool.policy) predicts the next 5 s of ego trajectory (10 tokens
of 0.5 s, decoded to 10 Hz) from the last 1 s of ego trajectory plus one timestep of sensor tokens from the 4
front cameras; the variants (tritool.policy.variants.VARIANTS) differ only in those tokens: none (past only),
160 pooled encoder tokens per image, frozen triplane tokens at the paper's patch shares (full or halfplane),
the same with the last lifting set trained with the policy (`-ft`), Flex scene queries, and no-past ablations.
Every variant gets the same token mixer, decoder, lr, steps, batches, data and seeds.

Data: planning scenes (tritool.synthetic.scenarios) whose manoeuvre starts after every anchor, rendered
only at the anchor frames. Splits by scene, each balanced over the five scenarios: the last `heldout` scenes
are scored and never trained on (autoencoder nor policy), the `val` scenes before them pick each policy's kept
step (lowest teacher-forced loss, checked every eval_every steps) and are not trained on either; the
autoencoder and the policies train on the rest.

Scored per held-out anchor (tritool.policy.anchor_scores): greedy ADE/FDE at 1/3/5 s, minADE_K / minFDE_K of K
samples, the collision of the greedy trajectory's swept ego footprint with the scenario's lead car or barrier,
and the teacher-forced NLL per trajectory token. Uncertainty: scene-level bootstrap over the held-out scenes
(seeds averaged per anchor first), and paired differences against past-only, patch-160, the variant an
ablation is based on (`Variant.base`: the frozen or with-past one) and the learning-free
references (tritool.policy.references: constant velocity, the nearest-past training future, and for minADE the
nearest-past hedge over the 6 future modes) on the same scenes. Timing: tokenizer (image encoder + lifting,
or + pooling, + the sensor path up to the decoder) and prefill (the decoder over sensor + past tokens), batch 1,
medians, in one process, as ratios to patch-160.
"""

from __future__ import annotations

import json
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from tritool.bench.harness import machine, time_median
from tritool.errors import TritoolError
from tritool.metrics.tables import interval, number
from tritool.metrics.tables import markdown_table as markdown
from tritool.policy.anchor_scores import HORIZONS_S, anchor_metrics, group_summary, paired_summary
from tritool.policy.training import PolicyConfig
from tritool.policy.variants import default_variants, get_variant, sensor_tokens

HEADLINE = ("ade@1s", "ade@3s", "ade@5s", "fde@5s", "minade@5s", "collision", "nll")
PAIRED = ("ade@5s", "fde@5s", "minade@5s", "collision", "nll")
REFERENCES = ("constant-velocity", "nearest-past", "nearest-past-hedge")


@dataclass
class PolicyBenchConfig:
    work: Path = Path("runs/bench-policy")
    # Sizes chosen by measurement (README "Do the tokens drive?"): at 400 scenes every policy memorised its
    # 825 training anchors (validation loss lowest after ~350 steps of 16); at 1500 it still improves at 1000.
    scenes: int = 1500
    heldout: int = 150  # the last scenes of the set (the five scenarios in turn: a multiple of 5 is balanced)
    val: int = 50  # the scenes before them: the policies' validation scenes (a multiple of 5)
    data_seed: int = 0
    frames: int = 71
    anchor_stride: int = 10  # anchors at frames 10 and 20 (t0 = 1.0 and 2.0 s); only they are rendered
    image_hw: tuple[int, int] = (64, 96)  # rendered and autoencoder input size
    cameras: tuple[str, ...] = ("CAM_FRONT_WIDE", "CAM_FRONT_TELE", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT")
    grid: tuple[int, int, int] = (48, 48, 24)
    grid_extent_xy: float = 72.0  # metres to the box edge in x and y
    grid_inner_xy: float = 48.0  # fine cells out to here: the lead car (20-45 m) and barrier (<= 52 m) ahead
    ae_steps: int = 600
    ae_depth: float = 0.02  # weight of the depth L1 (metres) beside the RGB L1 (the scenes' depth labels)
    ae_overrides: list[str] = field(default_factory=list)
    variants: tuple[str, ...] = field(default_factory=default_variants)
    seeds: tuple[int, ...] = (0,)  # one per variant fits the 45 CPU-minute budget; intervals are over scenes
    policy: PolicyConfig = field(default_factory=lambda: PolicyConfig(steps=1000, batch=16))
    policy_workers: int | None = None  # processes training policies side by side (None: up to 2, the CPU count)
    bootstrap_draws: int = 4000
    timing_repeats: int = 5
    reference_decoder: str | None = "tiny"  # also time the prefill with bench prefill's decoder of this size
    workers: int | None = None  # scene rendering processes
    threads: int | None = None  # torch threads (None: leave as is)

    @classmethod
    def quick(cls, work: Path) -> "PolicyBenchConfig":
        """CI size: 15 scenes (5 held out, 5 validation), 1 anchor each, 1 camera, tiny images, a few steps; one
        variant of every sensor kind."""
        return cls(work=work, scenes=15, heldout=5, val=5, frames=61, image_hw=(24, 40), cameras=("CAM_FRONT_WIDE",),
                   variants=("past", "patch-160", "tri-8-8-8-half", "tri-8-8-8-half-no-past", "tri-8-8-8-half-ft",
                             "flex-180"),
                   ae_steps=2, seeds=(0,), policy=PolicyConfig(steps=2, batch=2, eval_every=1), policy_workers=1,
                   timing_repeats=1, bootstrap_draws=200, ae_overrides=["train.rays_per_step=256"])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["work"] = str(self.work)
        return json.loads(json.dumps(d))

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyBenchConfig":
        d = dict(d)
        d["work"] = Path(d["work"])
        d["policy"] = PolicyConfig(**d["policy"])
        for k in ("image_hw", "cameras", "grid", "variants", "seeds"):
            d[k] = tuple(d[k])
        return cls(**d)


def scene_splits(scenes: list[dict], heldout: int, val: int) -> dict[str, list[str]]:
    """{"train", "val", "test"} scene names: test the last `heldout`, val the `val` before them; both must hold
    every scenario equally often."""
    from tritool.synthetic.scenarios import PLANNING_SCENARIOS

    if heldout < 1 or val < 0 or heldout + val >= len(scenes):
        raise TritoolError(f"--heldout ({heldout}) + --val ({val}) must leave training scenes of {len(scenes)}")
    test = scenes[len(scenes) - heldout:]
    vals = scenes[len(scenes) - heldout - val: len(scenes) - heldout]
    for name, part in (("held-out", test), ("validation", vals)):
        counts = {s: sum(1 for x in part if x["scenario"] == s) for s in PLANNING_SCENARIOS}
        if part and len(set(counts.values())) != 1:
            raise TritoolError(f"the {name} scenes are not balanced over the scenarios ({counts}); use a multiple "
                               f"of {len(PLANNING_SCENARIOS)}")
    return {"train": [s["name"] for s in scenes[: len(scenes) - heldout - val]], "val": [s["name"] for s in vals],
            "test": [s["name"] for s in test]}


def autoencoder_config(cfg: PolicyBenchConfig, not_trained: list[str]):
    from tritool.engine.config import get_fit_preset, override_fit

    over = [f"grid.sx={cfg.grid[0]}", f"grid.sy={cfg.grid[1]}", f"grid.sz={cfg.grid[2]}",
            f"grid.extent_xy={cfg.grid_extent_xy}", f"grid.inner_extent_xy={cfg.grid_inner_xy}",
            f"image_hw={json.dumps(list(cfg.image_hw))}", f"train.steps={cfg.ae_steps}",
            f"train.lambda_depth={cfg.ae_depth}", f"train.val_scenes={json.dumps(not_trained)}",
            "train.checkpoint_every=100000", "train.log_every=50", *cfg.ae_overrides]
    return override_fit(get_fit_preset("cpu-small"), over)


# ----------------------------------------------------------------------------------------- scoring
def scenario_groups(samples, idx: np.ndarray) -> dict[str, np.ndarray]:
    """Masks over the scored anchors: all, vision (every scenario but cruise), each scenario, and the anchors
    whose manoeuvre had begun by t0 (none by the scenarios' construction; reported if any)."""
    from tritool.synthetic.scenarios import PLANNING_SCENARIOS, VISION_SCENARIOS

    sc = samples.scenario[idx]
    out = {"all": np.ones(len(idx), bool), "vision": np.isin(sc, VISION_SCENARIOS)}
    for s in PLANNING_SCENARIOS:
        out[s] = sc == s
    start = np.asarray(samples.doc["maneuver_start_s"], dtype=np.float64)[idx]
    t0 = np.asarray(samples.doc["frame_index"], dtype=np.float64)[idx] * 0.1
    out["pre_started"] = np.nan_to_num(start, nan=np.inf) <= t0
    return out


def reference_predictions(samples) -> dict[str, dict]:
    """Learning-free predictions for the scored anchors: {name: {"greedy" (N, F, 2)[, "sampled" (N, K, F, 2)]}}."""
    from tritool.policy.references import constant_velocity, nearest_past, nearest_past_per_group

    tr, te = samples.idx["train"].numpy(), samples.idx["test"].numpy()
    fut = samples.future
    cv = constant_velocity(samples.past_xy[te], fut.shape[1])
    nn = nearest_past(samples.past_xy[te], samples.past_xy[tr])
    hedge, _ = nearest_past_per_group(samples.past_xy[te], samples.past_xy[tr], samples.group[tr])
    hedge_xy = fut[tr][hedge]  # (N, G, F, 2)
    return {"constant-velocity": {"greedy": cv, "sampled": cv[:, None]},
            "nearest-past": {"greedy": fut[tr][nn], "sampled": fut[tr][nn][:, None]},
            "nearest-past-hedge": {"greedy": fut[tr][nn], "sampled": hedge_xy}}


def score(samples, pred: dict, ego) -> dict[str, np.ndarray]:
    te = samples.idx["test"].numpy()
    objs, valid = samples.doc["objects"][te].numpy(), samples.doc["objects_valid"][te].numpy()
    return anchor_metrics(pred["greedy"], samples.future[te], objs, valid, ego, pred.get("sampled"), pred.get("nll"))


# ----------------------------------------------------------------------------------------- policy jobs
def _policy_job(job) -> dict:
    """Train and score one (variant, seed) policy on the cached anchors (runs in a worker process)."""
    from tritool.synthetic.scenarios import EGO_FOOTPRINT
    from tritool.policy.samples import Samples
    from tritool.policy.training import predict, train_policy
    from tritool.policy.variants import build_policy

    anchors_path, splits, traj_tokens, cfg_dict, name, seed, keep_state = job
    cfg = PolicyBenchConfig.from_dict(cfg_dict)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    doc = torch.load(anchors_path, map_location="cpu", weights_only=True, mmap=True)
    data = Samples(doc, splits, traj_tokens=traj_tokens)
    v = get_variant(name)
    torch.manual_seed(seed)
    model = build_policy(v, data, cfg.policy.size, cfg.policy.mixer_layers, cfg.policy.token_dropout)
    info = train_policy(model, data, v, cfg.policy, seed)
    t = time.perf_counter()
    metrics = score(data, predict(model, data, v, data.idx["test"], cfg.policy, seed), EGO_FOOTPRINT)
    info["predict_s"] = time.perf_counter() - t
    return {"name": name, "seed": seed, "info": info, "metrics": metrics, "params": model.parameter_counts(),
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
def time_variants(models: dict, doc: dict, samples, cfg: PolicyBenchConfig) -> dict:
    """Per variant at batch 1 on the first held-out anchor: tokenizer = image encoder (+ lifting for triplanes,
    + pooling for patches) + the sensor path up to the decoder (input layer, mixer); prefill = the decoder over
    sensor + past tokens. Medians of cfg.timing_repeats."""
    from tritool.data.dataset import frame_loader
    from tritool.data.frame_shards import ShardSet
    from tritool.engine.checkpoint import load_model
    from tritool.policy.decoder import SIZES, Decoder
    from tritool.policy.variants import sensor_inputs
    from tritool.tokens.encode import patch_tokens

    ae, mcfg, _ = load_model(Path(doc["checkpoint"]), "cpu")
    i = int(samples.idx["test"][0])
    shards = ShardSet(Path(doc["shards"]))
    ref = next(r for r in shards.refs(scenes=[doc["scene"][i]])
               if int(shards.read_columns(r, ["timestamp_ns"])["timestamp_ns"]) == int(doc["timestamp_ns"][i]))
    loader = frame_loader(shards, [ref], list(doc["cameras"]), tuple(mcfg.model.image_hw),
                          motion_compensation=mcfg.train.motion_compensation, workers=0)
    item = next(iter(loader))
    loader.close()
    imgs, K, T = item["images"][None], item["K"][None], item["T_ego_cam"][None]
    reps, warm = cfg.timing_repeats, 1
    ref_dec = None
    if cfg.reference_decoder:
        if cfg.reference_decoder not in SIZES:
            raise TritoolError(f"reference decoder size {cfg.reference_decoder!r} is not one of {', '.join(SIZES)}")
        torch.manual_seed(0)
        ref_dec = Decoder(SIZES[cfg.reference_decoder]).eval()
    with torch.no_grad():
        enc = {"none": 0.0,
               "triplane": time_median(lambda: ae.encode(imgs, K, T), reps, warm)["median_s"],
               "patch": time_median(lambda: patch_tokens(ae.image_features(imgs)), reps, warm)["median_s"]}
        # the fine-tuned variants run the encoder and the frozen first lifting set(s) before their sensor path
        enc["triplane-ft"] = time_median(lambda: ae.lifting.query_states(ae.image_features(imgs), K, T,
                                                                         tuple(imgs.shape[-2:]),
                                                                         len(ae.lifting.sets) - 1), reps, warm)["median_s"]
        enc["flex"] = enc["patch"]
        out = {}
        idx = samples.idx["test"][:1]
        for name, model in models.items():
            v = get_variant(name)
            x, past = sensor_inputs(v, samples, idx), samples.past_input(idx, v.past)
            path = time_median(lambda: model.sensor_sequence(x, 1, past.device), reps, warm)["median_s"]
            total = time_median(lambda: model.prefill(x, past), reps, warm)["median_s"]
            tok = enc[v.sensor] + (path if v.sensor != "none" else 0.0)
            prefill = max(total - (path if v.sensor != "none" else 0.0), 0.0)
            n = sensor_tokens(v, samples.grid, samples.n_cams)
            out[name] = {"tokenizer_ms": 1e3 * tok, "prefill_ms": 1e3 * prefill, "total_ms": 1e3 * (tok + prefill),
                         "sequence": n + 1}
            if ref_dec is not None:  # the same sequence through a wider decoder (random weights, as bench prefill)
                xr = torch.randn(1, n + 1, ref_dec.blocks[0].qkv.in_features)
                out[name]["prefill_ref_ms"] = 1e3 * time_median(lambda: ref_dec(xr), reps, warm)["median_s"]
                out[name]["total_ref_ms"] = 1e3 * tok + out[name]["prefill_ref_ms"]
    for key in ("total_ms", "total_ref_ms"):
        base = out.get("patch-160", {}).get(key)
        for v in out.values():
            if key in v:
                v[key.replace("total", "ratio").replace("_ms", "") + "_vs_patch"] = v[key] / base if base else None
    return out


# ----------------------------------------------------------------------------------------- the run
class _StageClock:
    """Wall and CPU seconds (this process + its finished children) of each stage: stages[name + "_s"] and
    stages[name + "_cpu_s"]."""

    def __init__(self, stages: dict):
        self.stages = stages

    @staticmethod
    def _cpu() -> float:
        return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                     resource.getrusage(resource.RUSAGE_CHILDREN)))

    def start(self) -> None:
        self.t, self.c = time.perf_counter(), self._cpu()

    def stop(self, name: str) -> None:
        self.stages[f"{name}_s"] = time.perf_counter() - self.t
        self.stages[f"{name}_cpu_s"] = self._cpu() - self.c


def run_policy_bench(cfg: PolicyBenchConfig, log: Callable[[str], None] = print) -> dict:
    for v in cfg.variants:
        sensor_tokens(get_variant(v), cfg.grid, len(cfg.cameras))  # bad names / patch sizes fail before any work
    if cfg.anchor_stride < 1 or cfg.policy.steps < 1 or cfg.policy.batch < 1:
        raise TritoolError("anchor_stride, steps and batch must be >= 1")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    stages: dict = {}
    clock = _StageClock(stages)
    data = _prepare(cfg, clock, log)
    samples = data["samples"]
    te = samples.idx["test"].numpy()
    groups = scenario_groups(samples, te)
    refs = _references(samples, te, data["tokenizer"])

    clock.start()
    outcomes = _train_policies(cfg, data, groups, log)
    clock.stop("policies")
    results, models = _variant_results(cfg, samples, outcomes, refs, samples.scene[te], groups)
    references = {name: {"summary": group_summary(m, samples.scene[te], groups, None, cfg.bootstrap_draws)}
                  for name, m in refs.items()}

    clock.start()
    timing = time_variants(models, data["doc"], samples, cfg)
    for name in results:
        results[name]["timing"] = timing[name]
    clock.stop("timing")
    usage = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    counts = {g: int(m.sum()) for g, m in groups.items()}
    return {
        "benchmark": "policy",
        "config": cfg.to_dict(),
        "machine": machine(),
        "scenes": {**data["splits"], "scenario_of": {s["name"]: s["scenario"] for s in data["scen"]["scenes"]},
                   "autoencoder_trained_on": json.loads((data["run"] / "config.json").read_text()).get("train_scenes")},
        "anchors": {k: int(len(v)) for k, v in samples.idx.items()} | {"scored_by_group": counts},
        "paths": {"data": str(data["data_dir"]), "shards": str(data["shards"]), "autoencoder": str(data["ckpt"]),
                  "anchors": str(data["anchors_path"])},
        "definitions": _definitions(cfg),
        "references": references,
        "variants": results,
        "stages_s": stages,
        "wall_s": time.perf_counter() - t_start,
        "cpu_s": sum(u.ru_utime + u.ru_stime for u in usage),
    }


def _prepare(cfg: PolicyBenchConfig, clock: "_StageClock", log) -> dict:
    """The cached stages (bench/policy_data.py): planning scenes -> shards -> autoencoder -> encoded anchors,
    and the anchors as samples."""
    from tritool.bench.policy_data import (encode_anchors, ensure_autoencoder, ensure_planning_data, ensure_shards,
                                           fingerprint)
    from tritool.engine.config import fit_config_to_dict
    from tritool.policy.samples import Samples
    from tritool.policy.trajectory_tokens import TrajectoryTokenizer
    from tritool.synthetic.planning import PlanningDataConfig

    work = Path(cfg.work)
    work.mkdir(parents=True, exist_ok=True)
    clock.start()
    pcfg = PlanningDataConfig(scenes=cfg.scenes, seed=cfg.data_seed, frames=cfg.frames, image_hw=tuple(cfg.image_hw),
                              cameras=tuple(cfg.cameras), depth=cfg.ae_depth > 0, anchor_stride=cfg.anchor_stride,
                              render="anchors")
    data_dir, scen = ensure_planning_data(work, pcfg, cfg.workers, log)
    clock.stop("scenes")
    splits = scene_splits(scen["scenes"], cfg.heldout, cfg.val)
    not_trained = splits["val"] + splits["test"]

    clock.start()
    h_data = data_dir.name.split("-", 1)[1]
    shards = ensure_shards(data_dir, work / f"shards-{fingerprint([h_data, not_trained])}", not_trained, log)
    clock.stop("ingest")

    clock.start()
    fit_cfg = autoencoder_config(cfg, not_trained)
    run = work / f"ae-{fingerprint([h_data, fit_config_to_dict(fit_cfg)])}"
    ckpt = ensure_autoencoder(shards, run, fit_cfg, not_trained, log)
    clock.stop("autoencoder")

    clock.start()
    lift = any(get_variant(v).sensor == "triplane-ft" for v in cfg.variants)
    anchors_path = work / f"anchors-{fingerprint([run.name, cfg.anchor_stride, lift])}.pt"
    doc = encode_anchors(ckpt, shards, scen["scenes"], anchors_path, log, lift_state=lift)
    doc = {**doc, "shards": str(shards)}
    clock.stop("encode")
    tokenizer = TrajectoryTokenizer()
    return {"data_dir": data_dir, "scen": scen, "splits": splits, "shards": shards, "run": run, "ckpt": ckpt,
            "anchors_path": anchors_path, "doc": doc, "tokenizer": tokenizer,
            "samples": Samples(doc, splits, tokenizer)}


def _references(samples, te: np.ndarray, tokenizer) -> dict:
    """Per-anchor metrics of the learning-free references and the two sanity floors: the true future itself,
    and its trajectory tokens decoded."""
    from tritool.synthetic.scenarios import EGO_FOOTPRINT

    refs = {name: score(samples, p, EGO_FOOTPRINT) for name, p in reference_predictions(samples).items()}
    refs["truth"] = score(samples, {"greedy": samples.future[te]}, EGO_FOOTPRINT)
    refs["trajectory-tokens"] = score(samples, {"greedy": tokenizer.decode(samples.tokens[te].numpy(), samples.v0[te])},
                                      EGO_FOOTPRINT)
    return refs


def _train_policies(cfg: PolicyBenchConfig, data: dict, groups: dict, log) -> dict:
    """Every (variant, seed) trained and scored in the job pool; (name, seed) -> its outcome."""
    job_cfg = cfg.to_dict()
    if cfg.threads is None and _pool_size(cfg.policy_workers) > 1:
        job_cfg["threads"] = 1  # one thread per worker: more would oversubscribe the cores the pool already fills
    traj_tokens = data["samples"].tokens.numpy()  # encoded once, shared with the policy jobs
    jobs = [(str(data["anchors_path"]), data["splits"], traj_tokens, job_cfg, name, seed, seed == cfg.seeds[0])
            for name in cfg.variants for seed in cfg.seeds]
    outcomes = {}
    for res in _run_jobs(jobs, cfg.policy_workers):
        outcomes[(res["name"], res["seed"])] = res
        info, m = res["info"], res["metrics"]
        vis = groups["vision"]
        log(f"policy {res['name']} seed {res['seed']}: loss {info['first_loss']:.2f} -> {info['final_loss']:.2f} in "
            f"{info['train_s']:.0f} s (kept step {info['best_step']}); held-out vision ADE@5s "
            f"{m['ade@5s'][vis].mean():.2f} m, collisions {100 * m['collision'][vis].mean():.0f}%")
    return outcomes


def _variant_results(cfg: PolicyBenchConfig, samples, outcomes: dict, refs: dict, scenes_te, groups: dict):
    """(variant -> its summary, seeds, parameters and paired differences; variant -> its first seed's model)."""
    from tritool.policy.variants import build_policy

    draws = cfg.bootstrap_draws
    per_anchor, results, models = {}, {}, {}
    for name in cfg.variants:
        per_seed = [outcomes[(name, s)]["metrics"] for s in cfg.seeds]
        per_anchor[name] = {k: np.mean([m[k] for m in per_seed], axis=0) for k in per_seed[0]}
        v = get_variant(name)
        torch.manual_seed(cfg.seeds[0])
        model = build_policy(v, samples, cfg.policy.size, cfg.policy.mixer_layers, cfg.policy.token_dropout)
        model.load_state_dict(outcomes[(name, cfg.seeds[0])]["state"])
        models[name] = model.eval()
        results[name] = {**asdict(v), "tokens": sensor_tokens(v, samples.grid, samples.n_cams),
                         "params": outcomes[(name, cfg.seeds[0])]["params"],
                         "summary": group_summary(per_anchor[name], scenes_te, groups, per_seed, draws),
                         "seeds": {str(s): {k: val for k, val in outcomes[(name, s)]["info"].items()}
                                   for s in cfg.seeds}}
    for name in cfg.variants:
        paired = {}
        for other in dict.fromkeys(("past", "patch-160", get_variant(name).base)):
            if other in per_anchor and other != name:
                paired[other] = paired_summary(per_anchor[name], per_anchor[other], scenes_te, groups, PAIRED, draws)
        for other in REFERENCES:
            paired[other] = paired_summary(per_anchor[name], refs[other], scenes_te, groups, PAIRED, draws)
        results[name]["paired"] = paired
    return results, models


def _definitions(cfg: PolicyBenchConfig) -> dict:
    from tritool.synthetic.scenarios import EGO_FOOTPRINT

    return {
        "ade@T / fde@T": "greedy (argmax) trajectory: mean / final L2 over the 10 Hz waypoints up to T (m)",
        "minade@T": f"best of K={cfg.policy.samples} trajectories sampled token by token (temperature "
                    f"{cfg.policy.temperature}), per horizon (m)",
        "collision": "share of anchors whose greedy trajectory's swept ego footprint "
                     f"{list(EGO_FOOTPRINT)} (front, rear, width m) hits the lead car or barrier within 5 s",
        "nll": "teacher-forced cross-entropy of the true trajectory tokens (nats per token)",
        "interval": f"95% scene-level bootstrap ({cfg.bootstrap_draws} draws) over the held-out scenes, seeds averaged "
                    "per anchor first; seed_std: std of the group mean over seeds",
        "paired": "variant minus the other on the same anchors, scene-bootstrap 95% interval (negative: the "
                  "variant is better for errors, collisions and nll)",
        "references": "constant-velocity: last past step repeated; nearest-past: the future of the training "
                      "anchor with the nearest past (L2 over the past waypoints); nearest-past-hedge: its minADE "
                      "takes the nearest-past future within each of the 6 groups (scenarios, obstacle split by "
                      "stop / lane change); truth: the true future; trajectory-tokens: its tokens decoded",
        "tokens": f"sensor tokens per timestep ({len(cfg.cameras)} cameras); the decoder also reads 1 past token",
        "params": "trainable parameters: sensor (input layer, queries, fine-tuned lifting), slots (per-token "
                  "embeddings), mixer (the same for every sensor variant), decoder (past MLP, decoder, head)",
        "ms/step": "tokenizer (encoder + lifting or pooling + the sensor path to the decoder) + prefill, batch 1",
        "vision": "curve_left, curve_right, lead_brake, obstacle scenes",
    }


# ----------------------------------------------------------------------------------------- reporting
def _ci(m: dict, scale: float = 1.0, digits: int = 2) -> str:
    return interval(m, scale, digits)


COMPACT = (0, 1, 5, 7, 9, 10, 12)  # the terminal's columns: variant, tokens, ADE@5s, collisions, minADE, vs past, ms


def table_header(result: dict, compact: bool = False) -> list[str]:
    k = result["config"]["policy"]["samples"]
    head = ["variant", "tokens/step", "params sensor+mixer / total", "ADE@1s", "ADE@3s", "ADE@5s", "FDE@5s",
            "collisions %", "NLL/token", f"minADE{k}@5s", "ΔADE@5s vs past", "ΔADE@5s vs patch-160",
            "ms/step (vs patch)"]
    return [head[i] for i in COMPACT] if compact else head


def table_rows(result: dict, group: str = "vision", compact: bool = False) -> list[list[str]]:
    """Rows: the references first, then the variants; each metric mean [95% interval]."""
    rows = _rows(result, group)
    return [[r[i] for i in COMPACT] for r in rows] if compact else rows


def _rows(result: dict, group: str) -> list[list[str]]:
    rows = []
    for name, r in result["references"].items():
        s = r["summary"].get(group)
        if s is None:
            continue
        rows.append([f"*{name}*", "-", "-", _ci(s["ade@1s"]), _ci(s["ade@3s"]), _ci(s["ade@5s"]), _ci(s["fde@5s"]),
                     _ci(s["collision"], 100, 0), "-", _ci(s["minade@5s"]) if "minade@5s" in s else "-", "-", "-", "-"])
    for name, r in result["variants"].items():
        s = r["summary"].get(group)
        if s is None:
            continue
        p, tm = r["params"], r.get("timing", {})
        pair = r.get("paired", {})

        def delta(other):
            d = pair.get(other, {}).get(group, {}).get("ade@5s")
            return interval(d, signed=True) if d else "-"

        ms = f"{tm['total_ms']:.1f}" + (f" ({tm['ratio_vs_patch']:.2f})" if tm.get("ratio_vs_patch") else "") \
            if "total_ms" in tm else "-"
        rows.append([name, str(r["tokens"]), f"{(p['sensor'] + p['slots'] + p['mixer']) / 1e3:.0f}k / "
                     f"{p['total'] / 1e3:.0f}k", _ci(s["ade@1s"]), _ci(s["ade@3s"]), _ci(s["ade@5s"]),
                     _ci(s["fde@5s"]), _ci(s["collision"], 100, 0), _ci(s["nll"]), _ci(s["minade@5s"]),
                     delta("past"), delta("patch-160"), ms])
    return rows


def markdown_table(result: dict, group: str = "vision") -> str:
    return markdown(table_header(result), table_rows(result, group))


def scenario_table(result: dict, metric: str = "ade@5s") -> str:
    """One row per variant / reference, one column per scenario group: the metric's mean."""
    from tritool.synthetic.scenarios import PLANNING_SCENARIOS

    cols = ["all", "vision", *PLANNING_SCENARIOS]
    entries = [(f"*{n}*", r) for n, r in result["references"].items()] + list(result["variants"].items())
    scale = 100 if metric == "collision" else 1
    return markdown([metric, *cols], [[name] + [number(scale * r["summary"][c][metric]["mean"])
                                                if c in r["summary"] and metric in r["summary"][c] else "-"
                                                for c in cols] for name, r in entries])


def figure(result: dict, path) -> None:
    """PNG: greedy ADE@5s and collision rate on the vision scenes per variant and reference (95% intervals),
    and time per step against tokens."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = [(n, r) for n, r in result["references"].items() if n not in ("truth",)] + list(result["variants"].items())
    names = [n for n, _ in entries]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.4))
    for ax, metric, scale, label in ((axes[0], "ade@5s", 1, "greedy ADE@5s (m)"),
                                     (axes[1], "collision", 100, "collisions (%)")):
        vals = [r["summary"]["vision"][metric] for _, r in entries]
        mean = np.array([scale * v["mean"] for v in vals])
        err = np.array([[scale * (v["mean"] - v["lo"]) for v in vals], [scale * (v["hi"] - v["mean"]) for v in vals]])
        colors = ["#999999" if n in result["references"] else "C0" for n in names]
        ax.bar(np.arange(len(names)), mean, yerr=err, capsize=2, color=colors)
        ax.set_xticks(np.arange(len(names)), names, rotation=40, ha="right", fontsize=7)
        ax.set_ylabel(label)
        ax.set_title(f"held-out vision scenes ({result['anchors']['scored_by_group']['vision']} anchors)")
    ax = axes[2]
    ref = result["config"].get("reference_decoder")
    for i, (n, r) in enumerate(result["variants"].items()):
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
    """JSON + Markdown tables (vision and all scenes, per scenario) + PNG beside it."""
    from tritool.atomic import write_bytes_atomic, write_json_atomic

    out_json = Path(out_json)
    write_json_atomic(out_json, result)
    md = (f"held-out, vision scenarios (mean [95% scene-bootstrap interval])\n\n{markdown_table(result, 'vision')}\n\n"
          f"held-out, all scenarios\n\n{markdown_table(result, 'all')}\n\n"
          f"greedy ADE@5s per scenario\n\n{scenario_table(result, 'ade@5s')}\n\n"
          f"collisions (%) per scenario\n\n{scenario_table(result, 'collision')}\n")
    write_bytes_atomic(out_json.with_suffix(".md"), md.encode())
    figure(result, out_json.with_suffix(".png"))
    return {"json": str(out_json), "table": str(out_json.with_suffix(".md")), "figure": str(out_json.with_suffix(".png"))}
