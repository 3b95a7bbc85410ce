"""`tritool bench policy`: trajectory targets and tokens by hand, minADE_K by hand, the decoder's cache, the
patch-size mapping, and the quick benchmark path end to end (smoke: structure, held-out bookkeeping)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from tritool.bench.policy import PolicyBenchConfig, triplane_patch, variant_spec
from tritool.bench.policy_data import patch_grid, patch_tokens, sample_ego_trajectory
from tritool.bench.policy_model import NoSensor, PatchSensor, Policy, past_features
from tritool.bench.prefill import Decoder, DecoderSize
from tritool.bench.trajectory_tokens import TrajectoryTokenizer, displacement_errors, speed_at_t0
from tritool.errors import TritoolError
from tritool.geometry.se3 import make_T


def _Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


# ------------------------------------------------------------------------------------ trajectory targets
def test_trajectory_targets_by_hand():
    """Poses i = 0..5 at 10 Hz: yaw 0.1 i, position (i, 0) in a world turned by 90 deg; t0 = frame 2."""
    W = make_T(_Rz(math.pi / 2), [5.0, -3.0, 0.0])
    poses = np.stack([W @ make_T(_Rz(0.1 * i), [float(i), 0.0, 0.0]) for i in range(6)])
    ts = 1_000_000_000 + np.arange(6, dtype=np.int64) * 100_000_000
    tr = sample_ego_trajectory(ts, poses, int(ts[2]), 2, 3)
    # waypoint k is frame 2 + (k - 2): in the ego frame at frame 2 (yaw 0.2, at (2, 0)), frame j sits at
    # Rz(-0.2) (j - 2, 0) with yaw 0.1 (j - 2)
    want_xy = [[(j - 2) * math.cos(0.2), -(j - 2) * math.sin(0.2)] for j in range(6)]
    np.testing.assert_allclose(tr["xy"], want_xy, atol=1e-12)
    np.testing.assert_allclose(tr["yaw"], [0.1 * (j - 2) for j in range(6)], atol=1e-12)
    assert tr["valid"].tolist() == [True] * 6
    np.testing.assert_array_equal(tr["t_ns"], ts)
    short = sample_ego_trajectory(ts, poses, int(ts[4]), 2, 3)  # runs past the last frame: never extrapolated
    assert short["valid"].tolist() == [True, True, True, True, False, False]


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


def test_past_features_layout():
    xy = torch.tensor([[[-20.0, 5.0], [0.0, 0.0]]])
    f = past_features(xy, torch.tensor([[math.pi / 2, 0.0]]), torch.tensor([10.0]))
    torch.testing.assert_close(f, torch.tensor([[-1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]]), atol=1e-7, rtol=0)


# ------------------------------------------------------------------------------------ tokens per variant
def test_patch_tokens_pool_each_image_to_160():
    assert patch_grid(160, 16, 24) == (10, 16) and patch_grid(160, 20, 32) == (10, 16)
    f = torch.arange(2 * 1 * 20 * 32, dtype=torch.float32).view(2, 1, 20, 32)
    t = patch_tokens(f)
    assert t.shape == (320, 1)
    # token (image 1, row 0, col 0) is the mean of the 2x2 cells rows 0-1, cols 0-1 of image 1
    assert float(t[160, 0]) == pytest.approx(float(f[1, 0, :2, :2].mean()))
    assert float(t[16, 0]) == pytest.approx(float(f[0, 0, 2:4, :2].mean()))  # row 1 of image 0


def test_paper_patch_sizes_map_onto_the_benchmark_grid():
    assert triplane_patch("8-8-8", (48, 48, 24)) == (4, 4, 4)
    assert triplane_patch("4-6-6", (48, 48, 24)) == (2, 3, 3)
    assert triplane_patch("4-6-6", (96, 96, 48)) == (4, 6, 6)
    with pytest.raises(TritoolError):
        triplane_patch("4-6-6", (64, 64, 32))  # 6 * 64/96 is not whole
    with pytest.raises(TritoolError):
        triplane_patch("8-8-8", (32, 32, 24))  # not one scale factor
    cfg = PolicyBenchConfig()
    # the paper's token counts per timestep (SPEC §5) on the half-size grid
    assert {v: variant_spec(v, cfg)["tokens"] for v in cfg.variants} == {
        "past": 0, "patch-160": 640, "tri-8-8-8": 288, "tri-8-8-8-half": 180, "tri-4-6-6": 704,
        "tri-4-6-6-half": 416, "flex-180": 180}
    with pytest.raises(TritoolError):
        variant_spec("tri-2-2-2", cfg)


# ------------------------------------------------------------------------------------ the quick path
def test_bench_policy_quick_cli(tmp_path):
    """Smoke: the whole pipeline at CI size through the CLI (no metric assertions)."""
    from typer.testing import CliRunner

    from tritool.cli.app import app

    out = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["bench", "policy", "--quick", "--work", str(tmp_path / "w"), "--out", str(out),
                                   "--threads", "1"])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert out.with_suffix(".md").is_file() and out.with_suffix(".png").stat().st_size > 1000
    assert list(r["variants"]) == list(PolicyBenchConfig().variants)
    trained, scored = r["scenes"]["trained"], r["scenes"]["scored"]
    assert trained and scored and not set(trained) & set(scored)
    assert r["scenes"]["autoencoder_trained_on"] == trained
    for name, v in r["variants"].items():
        s = v["summary"]["all"]
        assert set(s) >= {"n", "1s", "3s", "5s"} and set(s["5s"]) == {"ade", "fde", "min_ade", "min_fde"}
        assert v["timing"]["total_ms"] > 0 and list(v["seeds"]) == ["0"]
    assert r["variants"]["patch-160"]["timing"]["ratio_vs_patch"] == pytest.approx(1.0)
    # a rerun reuses every stage (scenes, shards, autoencoder, tokens) and scores the same way
    res2 = CliRunner().invoke(app, ["bench", "policy", "--quick", "--work", str(tmp_path / "w"), "--out",
                                    str(tmp_path / "r2.json"), "--threads", "1"])
    assert res2.exit_code == 0, res2.output
    assert res2.output.count("reusing") == 4
    r2 = json.loads((tmp_path / "r2.json").read_text())
    assert r2["variants"]["tri-8-8-8"]["summary"] == r["variants"]["tri-8-8-8"]["summary"]
    bad = CliRunner().invoke(app, ["bench", "policy", "--quick", "--work", str(tmp_path / "w"), "--variants", "nope"])
    assert bad.exit_code == 2 and "unknown policy variant" in bad.output
