"""tritool.policy: trajectory tokens, metrics, references, collisions and the bootstrap by hand; the decoder's
cache; greedy = argmax decoding; and an oracle variant fed the true future scoring ~0 ADE and no collisions
through the same training, prediction and scoring path as every registered variant."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from tritool.errors import TritoolError
from tritool.geometry.footprint import rectangle_corners, rectangles_overlap
from tritool.policy import variants as registry
from tritool.policy.decoder import Decoder, DecoderSize
from tritool.policy.anchor_scores import anchor_metrics
from tritool.policy.metrics import displacement_errors, headings, swept_collisions
from tritool.policy.model import NoSensor, PatchSensor, Policy, past_features
from tritool.policy.references import constant_velocity, nearest_past, nearest_past_per_group
from tritool.policy.samples import Samples
from tritool.policy.stats import paired_bootstrap, scene_bootstrap
from tritool.policy.training import PolicyConfig, predict, train_policy
from tritool.policy.trajectory_tokens import TrajectoryTokenizer, speed_at_t0

EGO = (3.7, 1.0, 1.9)  # front, rear, width


# ------------------------------------------------------------------------------------ trajectory tokens
def test_trajectory_tokens_by_hand():
    tk = TrajectoryTokenizer()
    assert tk.n_tokens == 10 and tk.vocab == 13 * 17
    neutral = 8 * 17 + 8  # accel 0 m/s^2 (index 8 of -8..4), curvature 0 (index 8)
    t = np.arange(1, 51) * 0.1
    straight = np.stack([10 * t, 0 * t], -1)
    assert tk.encode(straight, 10.0).tolist() == [neutral] * 10
    np.testing.assert_allclose(tk.decode([neutral] * 10, 10.0), straight, atol=1e-12)
    # braking at 4 m/s^2 from 10 m/s: s = 10 t - 2 t^2 until the stop at 2.5 s (12.5 m), then standing
    s = np.where(t < 2.5, 10 * t - 2 * t * t, 12.5)
    braking = np.stack([s, 0 * s], -1)
    toks = tk.encode(braking, 10.0)
    assert toks.tolist() == [4 * 17 + 8] * 5 + [neutral] * 5  # accel -4 (index 4) for 2.5 s, then "hold"
    np.testing.assert_allclose(tk.decode(toks, 10.0), braking, atol=1e-12)
    # a left circle of radius 40 m (curvature 0.025, index 14) at 10 m/s
    ang = 10 * t / 40
    circle = np.stack([40 * np.sin(ang), 40 * (1 - np.cos(ang))], -1)
    toks = tk.encode(circle, 10.0)
    assert toks.tolist() == [8 * 17 + 14] * 10
    assert np.linalg.norm(tk.decode(toks, 10.0) - circle, axis=-1).max() < 5e-3
    assert speed_at_t0(np.array([[-1.0, 0.0], [0.0, 0.0]])) == pytest.approx(10.0)


def test_min_ade_k_by_hand():
    """Ground truth at rest; three samples with errors 0.5 m everywhere / 0.1 (k+1) m / 0 then 10 m from 1 s."""
    gt = np.zeros((1, 50, 2))
    k = np.arange(50)
    a = np.stack([np.full(50, 0.5), np.zeros(50)], -1)
    b = np.stack([0.1 * (k + 1), np.zeros(50)], -1)
    c = np.stack([np.zeros(50), np.where(k < 10, 0.0, 10.0)], -1)
    e = displacement_errors(np.stack([a, b, c])[None], gt)
    assert e["1s"]["ade"][0] == pytest.approx(0.0) and e["1s"]["fde"][0] == pytest.approx(0.0)  # sample c
    assert e["3s"]["ade"][0] == pytest.approx(0.5) and e["3s"]["fde"][0] == pytest.approx(0.5)  # sample a
    assert e["5s"]["ade"][0] == pytest.approx(0.5) and e["5s"]["fde"][0] == pytest.approx(0.5)
    one = displacement_errors(b[None, None], gt)  # K = 1: plain ADE / FDE of b
    assert one["1s"]["ade"][0] == pytest.approx(0.55) and one["3s"]["ade"][0] == pytest.approx(1.55)
    assert one["5s"]["ade"][0] == pytest.approx(2.55) and one["5s"]["fde"][0] == pytest.approx(5.0)
    c_only = displacement_errors(c[None, None], gt)
    assert c_only["3s"]["ade"][0] == pytest.approx(200 / 30) and c_only["5s"]["ade"][0] == pytest.approx(8.0)
    with pytest.raises(ValueError):
        displacement_errors(np.zeros((1, 1, 40, 2)), gt)


# ------------------------------------------------------------------------------------ references
def test_references_by_hand():
    # past: 1 s at 10 Hz ending at the origin, the last step (0.9, 0.1) m -> constant velocity repeats it
    past = np.zeros((1, 11, 2))
    past[0, :, 0] = np.linspace(-9.0, 0.0, 11)
    past[0, -2] = (-0.9, -0.1)
    cv = constant_velocity(past, 50)
    np.testing.assert_allclose(cv[0, 0], (0.9, 0.1))
    np.testing.assert_allclose(cv[0, 49], (45.0, 5.0))
    # the bank: pasts at 8, 10 and 12 m/s (straight), groups a / b / a; a query at 11.2 m/s
    def straight(v):
        p = np.zeros((11, 2))
        p[:, 0] = (np.arange(11) - 10) * v * 0.1
        return p

    bank = np.stack([straight(8.0), straight(10.0), straight(12.0)])
    q = straight(11.2)[None]
    assert nearest_past(q, bank).tolist() == [2]
    idx, groups = nearest_past_per_group(q, bank, ["a", "b", "a"])
    assert groups == ["a", "b"] and idx.tolist() == [[2, 1]]
    assert nearest_past(bank, bank).tolist() == [0, 1, 2]  # each its own nearest


# ------------------------------------------------------------------------------------ collisions
def test_rectangles_overlap_by_hand():
    car = rectangle_corners(np.array([0.0, 0.0]), 0.0, 3.7, 1.0, 1.9)
    np.testing.assert_allclose(car, [[3.7, -0.95], [3.7, 0.95], [-1.0, 0.95], [-1.0, -0.95]])
    box = rectangle_corners(np.array([5.0, 0.0]), 0.0, 1.0, 1.0, 1.0)  # x in [4, 6]
    assert not rectangles_overlap(car, box)  # 0.3 m apart
    assert rectangles_overlap(car, box, margin=-0.35) and not rectangles_overlap(car, box, margin=-0.25)
    near = rectangle_corners(np.array([4.5, 0.0]), 0.0, 1.0, 1.0, 1.0)  # x in [3.5, 5.5]: 0.2 m overlap
    assert rectangles_overlap(car, near)
    # a 1 m square turned 45 degrees, a corner towards the car's front face: that corner reaches 4.3 - sqrt(2)/2 < 3.7
    diamond = rectangle_corners(np.array([4.3, 0.0]), math.pi / 4, 0.5, 0.5, 1.0)
    assert rectangles_overlap(car, diamond)
    diamond_far = rectangle_corners(np.array([3.7 + math.sqrt(0.5) + 0.01, 0.0]), math.pi / 4, 0.5, 0.5, 1.0)
    assert not rectangles_overlap(car, diamond_far)
    # beside the car (y = 2 m): no overlap; rotated 90 degrees it is 4.7 m long across and does
    side = rectangle_corners(np.array([1.0, 2.0]), 0.0, 1.0, 1.0, 1.0)
    assert not rectangles_overlap(car, side)
    assert rectangles_overlap(rectangle_corners(np.array([0.0, 0.0]), math.pi / 2, 3.7, 1.0, 1.9), side)


def _objects(xy_yaw_lw: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """One case's objects, each (51, 5) -> (1, M, 51, 5), valid (1, M)."""
    return np.stack(xy_yaw_lw)[None], np.ones((1, len(xy_yaw_lw)), bool)


def test_swept_collisions_by_hand():
    t = np.arange(1, 51) * 0.1
    straight = np.stack([10 * t, 0 * t], -1)[None]  # 10 m/s along x
    # a static box (1 m long, 2 m wide) centred at x = 30.5: the front bumper (x + 3.7) touches its face x = 30
    # when the ego is at 26.3 m, i.e. after 2.63 s: first hit in the step ending at waypoint 27 (2.7 s)
    box = np.tile([30.5, 0.0, 0.0, 1.0, 2.0], (51, 1))
    objs, valid = _objects([box])
    assert swept_collisions(straight, objs, valid, EGO).tolist() == [27]
    assert swept_collisions(straight, objs, valid, EGO, horizon_steps_=26).tolist() == [0]  # not within 2.6 s
    # braking at 4 m/s^2 stops at 12.5 m: never reaches it
    s = np.where(t < 2.5, 10 * t - 2 * t * t, 12.5)
    assert swept_collisions(np.stack([s, 0 * s], -1)[None], objs, valid, EGO).tolist() == [0]
    # a lead car 20 m ahead at the same 10 m/s: never hit; the same car standing still: hit
    lead = np.stack([20 + 10 * np.arange(51) * 0.1, np.zeros(51), np.zeros(51), np.full(51, 4.5), np.full(51, 1.8)], -1)
    assert swept_collisions(straight, *_objects([lead]), EGO).tolist() == [0]
    parked = np.tile([20.0, 0.0, 0.0, 4.5, 1.8], (51, 1))  # rear face at 17.75: bumper there at 14.05 m -> step 15
    assert swept_collisions(straight, *_objects([parked]), EGO).tolist() == [15]
    # the same box one lane over (y = 3.5): passes beside it; the invalid object slot is ignored
    beside = box.copy()
    beside[:, 1] = 3.5
    objs2, valid2 = _objects([beside, box])
    valid2[0, 1] = False
    assert swept_collisions(straight, objs2, valid2, EGO).tolist() == [0]
    # a turning trajectory's heading follows its motion: a quarter circle of radius 20 m heads along +y at the end
    ang = np.linspace(0, math.pi / 2, 51)[1:]
    arc = np.stack([20 * np.sin(ang), 20 * (1 - np.cos(ang))], -1)[None]
    assert headings(arc)[0, -1] == pytest.approx(math.pi / 2 - (math.pi / 2) / 100, abs=1e-6)
    assert headings(np.zeros((1, 5, 2)))[0].tolist() == [0.0] * 6  # standing still keeps heading 0


# ------------------------------------------------------------------------------------ bootstrap
def test_scene_bootstrap_known_answers():
    scenes = np.repeat(np.arange(20), 3)  # 20 scenes x 3 anchors
    const = scene_bootstrap(np.full(60, 2.5), scenes)
    assert const["mean"] == const["lo"] == const["hi"] == 2.5 and const["scenes"] == 20 and const["anchors"] == 60
    rng = np.random.default_rng(0)
    a = rng.normal(size=60)
    d = paired_bootstrap(a + 0.75, a, scenes)  # a constant shift: the paired interval is the shift, exactly
    assert d["mean"] == pytest.approx(0.75) and d["lo"] == pytest.approx(0.75) and d["hi"] == pytest.approx(0.75)
    assert d["excludes_zero"] and not paired_bootstrap(a, a, scenes)["excludes_zero"]
    # 0/1 per scene (all anchors of a scene alike), 8 ones in 20: a resampled mean is Binomial(20, 0.4) / 20,
    # whose 2.5% / 97.5% quantiles are 4/20 and 12/20
    v = np.repeat((np.arange(20) < 8).astype(float), 3)
    b = scene_bootstrap(v, scenes, draws=20000)
    assert b["mean"] == pytest.approx(0.4) and b["lo"] == pytest.approx(0.20) and b["hi"] == pytest.approx(0.60)
    # resampling anchors instead of scenes would pretend 60 independent values: the interval would be narrower
    by_anchor = scene_bootstrap(v, np.arange(60), draws=20000)
    assert by_anchor["hi"] - by_anchor["lo"] < 0.75 * (b["hi"] - b["lo"])
    with pytest.raises(ValueError):
        scene_bootstrap(np.zeros(3), np.zeros(2))


# ------------------------------------------------------------------------------------ decoder, policy
def test_decoder_cache_equals_one_pass():
    torch.manual_seed(0)
    dec = Decoder(DecoderSize(32, 2, 4, 64)).double()
    x = torch.randn(2, 9, 32, dtype=torch.double)
    caches = [{} for _ in dec.blocks]
    parts = [dec(x[:, :5], caches), dec(x[:, 5:6], caches), dec(x[:, 6:], caches)]
    torch.testing.assert_close(torch.cat(parts, 1), dec(x), atol=1e-12, rtol=0)
    enc = Decoder(DecoderSize(32, 1, 4, 64), causal=False).double()
    y = enc(x)  # bidirectional: the first token depends on the last
    x2 = x.clone()
    x2[:, -1] += 1.0
    assert (enc(x2)[:, 0] - y[:, 0]).abs().max() > 1e-6


def test_policy_greedy_generation_is_argmax_decoding():
    torch.manual_seed(0)
    size = DecoderSize(32, 2, 4, 64)
    pol = Policy(PatchSensor(8, 6, 32), size, past_dim=45, vocab=20, n_traj_tokens=4).double().eval()
    sensor = torch.randn(3, 6, 8, dtype=torch.double)
    past = torch.randn(3, 45, dtype=torch.double)
    greedy, samples = pol.generate(sensor, past, 5, torch.Generator().manual_seed(1))
    assert greedy.shape == (3, 4) and samples.shape == (3, 5, 4)
    # naive decoding: the whole sequence again for every token, no cache
    toks = torch.zeros(3, 0, dtype=torch.long)
    with torch.no_grad():
        for _ in range(4):
            x = torch.cat([pol.prefix(sensor, past), pol.tok(toks)], 1)
            nxt = pol.head(pol.decoder(x)[:, -1]).argmax(-1)
            toks = torch.cat([toks, nxt[:, None]], 1)
    assert torch.equal(greedy, toks)
    # teacher forcing scores the same sequence: logits of token t+1 come from position L + t
    logits = pol(sensor, past, toks)
    assert torch.equal(logits.argmax(-1), toks)
    past_only = Policy(NoSensor(32), size, past_dim=45, vocab=20, n_traj_tokens=4)
    assert past_only.prefix(None, past.float()).shape == (3, 1, 32)
    counts = pol.parameter_counts()
    assert counts["mixer"] > 0 and counts["total"] == sum(p.numel() for p in pol.parameters())
    assert past_only.parameter_counts()["mixer"] == 0 and past_only.parameter_counts()["slots"] == 0


def test_past_features_layout():
    xy = torch.tensor([[[-20.0, 5.0], [0.0, 0.0]]])
    f = past_features(xy, torch.tensor([[math.pi / 2, 0.0]]), torch.tensor([10.0]))
    torch.testing.assert_close(f, torch.tensor([[-1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]]), atol=1e-7, rtol=0)


# ------------------------------------------------------------------------------------ the oracle
class OracleSensor(nn.Module):
    """Reads the true future tokens (B, T): one embedding per (slot, token); a policy that can copy them."""

    def __init__(self, vocab: int, n_tokens: int, dim: int):
        super().__init__()
        self.n_in = self.n_out = n_tokens
        self.emb = nn.Embedding(vocab, dim)

    def embed(self, x):
        return self.emb(x)

    def select(self, h):
        return h


def _planning_doc(n_scenes: int = 12) -> dict:
    """Constructed anchors (no images): straight at 10 m/s behind a lead car that keeps the speed, braking at
    4 m/s^2 behind one that stops, a left arc of radius 40 m; one anchor per scene, the three in turn."""
    t = np.arange(-10, 51) * 0.1
    xy, objects, scen = [], [], []
    for i in range(n_scenes):
        kind = ("straight", "brake", "curve")[i % 3]
        v = 9.0 + (i % 4) * 0.5
        s = np.where(t <= 0, v * t, np.where(t < v / 4, v * t - 2 * t * t, v * v / 8)) if kind == "brake" else v * t
        if kind == "curve":
            ang = np.maximum(s, 0) / 40
            p = np.stack([np.where(s > 0, 40 * np.sin(ang), s), np.where(s > 0, 40 * (1 - np.cos(ang)), 0.0)], -1)
        else:
            p = np.stack([s, 0 * s], -1)
        xy.append(p)
        lead_x = 25 + (v * t[10:] if kind != "brake" else np.minimum(v * t[10:], v * v / 8))
        lead = np.stack([lead_x, 0 * lead_x, 0 * lead_x, np.full(51, 4.5), np.full(51, 1.8)], -1)
        objects.append(lead[None] if kind != "curve" else np.zeros((1, 51, 5)))
        scen.append(kind)
    xy = np.stack(xy)
    yaw = np.zeros(xy.shape[:2])
    return {"scene": [f"s{i}" for i in range(n_scenes)], "scenario": scen, "xy": torch.from_numpy(xy),
            "yaw": torch.from_numpy(yaw), "objects": torch.from_numpy(np.stack(objects)),
            "objects_valid": torch.tensor([[s != "curve"] for s in scen]), "frame_index": [10] * n_scenes,
            "maneuver_start_s": [float("nan")] * n_scenes, "past_steps": 10}


def test_oracle_variant_fed_the_true_future_scores_zero(monkeypatch):
    """A registry entry with its own sensor kind (the true future tokens as input) goes through build_policy,
    train_policy, predict and anchor_metrics like every variant: it reaches the trajectory tokens' own floor
    (ADE@5s ~0) and no collisions, where the past-only policy trained the same way cannot tell the futures apart."""
    oracle = registry.SensorKind(lambda v, grid, n_cams: 10, lambda v, s, dim: OracleSensor(s.tokenizer.vocab, 10, dim),
                                 lambda v, s, idx: s.tokens[idx])
    monkeypatch.setitem(registry.SENSORS, "oracle", oracle)
    monkeypatch.setitem(registry.VARIANTS, "oracle", registry.Variant("oracle", "oracle", default=False))
    doc = _planning_doc(24)  # each (kind, speed) twice: once in the first 12 scenes, once in the scored last 12
    names = doc["scene"]
    # the truth itself scores 0 and never collides (the constructed futures stop behind their lead cars)
    data = Samples(doc, {"train": names[:12], "test": names[12:]})
    te = data.idx["test"].numpy()
    objs, valid = doc["objects"][te].numpy(), doc["objects_valid"][te].numpy()
    truth = anchor_metrics(data.future[te], data.future[te], objs, valid, EGO)
    assert truth["ade@5s"].max() == 0 and truth["collision"].sum() == 0
    cfg = PolicyConfig(dim=32, layers=1, heads=2, ffn=64, mixer_layers=1, steps=150, batch=12, lr=1e-2, eval_every=0)
    scores = {}
    for name in ("oracle", "past"):
        v = registry.get_variant(name)
        torch.manual_seed(0)
        model = registry.build_policy(v, data, cfg.size, cfg.mixer_layers)
        train_policy(model, data, v, cfg, seed=0)
        pred = predict(model, data, v, data.idx["test"], cfg, seed=0)
        scores[name] = anchor_metrics(pred["greedy"], data.future[te], objs, valid, EGO, pred["sampled"], pred["nll"])
    floor = data.tokenizer.decode(data.tokens[te].numpy(), data.v0[te])
    floor_ade = displacement_errors(floor[:, None], data.future[te])["5s"]["ade"]
    assert floor_ade.max() < 0.1
    np.testing.assert_allclose(scores["oracle"]["ade@5s"], floor_ade, atol=1e-9)  # every token copied
    assert scores["oracle"]["collision"].sum() == 0 and scores["oracle"]["nll"].mean() < 0.05
    assert scores["past"]["ade@5s"].mean() > 1.0  # the past (straight, 9-10.5 m/s) cannot tell brake / curve apart


def test_samples_refuse_overlapping_splits_and_empty_test():
    doc = _planning_doc(6)
    with pytest.raises(TritoolError, match="both"):
        Samples(doc, {"train": ["s0", "s1"], "test": ["s1"]})
    with pytest.raises(TritoolError, match="test"):
        Samples(doc, {"train": ["s0"], "test": []})


def test_registry_adding_a_variant_is_one_entry():
    assert set(registry.default_variants()) <= set(registry.VARIANTS)
    with pytest.raises(TritoolError, match="unknown policy variant"):
        registry.get_variant("tri-2-2-2")
    assert registry.triplane_patch((8, 8, 8), (48, 48, 24)) == (4, 4, 4)
    assert registry.triplane_patch((4, 6, 6), (48, 48, 24)) == (2, 3, 3)
    assert registry.triplane_patch((4, 6, 6), (96, 96, 48)) == (4, 6, 6)
    with pytest.raises(TritoolError):
        registry.triplane_patch((4, 6, 6), (64, 64, 32))  # 6 * 64/96 is not whole
    with pytest.raises(TritoolError):
        registry.triplane_patch((8, 8, 8), (32, 32, 24))  # not one scale factor
    # the paper's token counts per timestep (SPEC §5) on the half-size grid, 4 cameras
    counts = {n: registry.sensor_tokens(v, (48, 48, 24), 4) for n, v in registry.VARIANTS.items()}
    assert counts == {"past": 0, "patch-160": 640, "patch-160-no-past": 640, "tri-8-8-8": 288, "tri-8-8-8-half": 180,
                      "tri-4-6-6": 704, "tri-4-6-6-half": 416, "tri-8-8-8-half-no-past": 180,
                      "tri-8-8-8-half-ft": 180, "tri-4-6-6-half-ft": 416, "flex-180": 180}
    # an ablation names the variant it changes one thing of (the benchmark pairs the two)
    bases = {n: v.base for n, v in registry.VARIANTS.items() if v.base}
    assert bases == {"tri-8-8-8-half-no-past": "tri-8-8-8-half", "patch-160-no-past": "patch-160",
                     "tri-8-8-8-half-ft": "tri-8-8-8-half", "tri-4-6-6-half-ft": "tri-4-6-6-half"}
    for n, b in bases.items():
        v, w = registry.VARIANTS[n], registry.VARIANTS[b]
        assert (v.paper_patch, v.halfplane) == (w.paper_patch, w.halfplane) and w.base is None


def test_fine_tuned_triplane_sensor_starts_from_the_frozen_planes():
    """TriplaneFtSensor on cached query states gives the frozen TriplaneSensor's tokens at the start, and only
    the lifting's last set and output layers (plus the token layer) train."""
    from tests.model.test_lifting import GRID, H, W, _lifting, _rig
    from tritool.model.triplane import Triplane
    from tritool.policy.model import TriplaneFtSensor, TriplaneSensor
    from tritool.tokens.patchify import TokenLayout

    lift = _lifting()
    torch.manual_seed(1)
    feats = torch.randn(2, 3, 5, 8, 12)
    K, T = _rig(3)
    K, T = K.expand(2, -1, -1, -1), T.expand(2, -1, -1, -1)
    layout = TokenLayout(GRID.shape, (2, 2, 2), True, 12)
    stats = {p: (torch.randn(12), torch.rand(12) + 0.5) for p in ("xy", "xz", "yz")}
    ft = TriplaneFtSensor(lift, 1, (H, W), layout, 8, stats)
    frozen = TriplaneSensor(layout, 8, stats)
    frozen.tokenizer.load_state_dict(ft.tokenizer.state_dict())
    with torch.no_grad():
        planes = Triplane(*lift(feats, K, T, (H, W)))
        states = lift.query_states(feats, K, T, (H, W), 1)
        torch.testing.assert_close(ft.embed((states, feats, K, T)), frozen.embed(planes), atol=1e-5, rtol=1e-5)
    trained = {n for n, p in ft.named_parameters() if p.requires_grad}
    assert trained and all(n.startswith(("lifting.sets.1.", "lifting.out_", "tokenizer.")) for n in trained)
    assert any(n.startswith("lifting.sets.1.") for n in trained)
    assert not any(n.startswith(("lifting.sets.0.", "lifting.pos_mlp")) for n in trained)
