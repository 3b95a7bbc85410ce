"""ImageEnc backends: output shapes and strides, normalisation, offline weight loading (SPEC §3.1, §7)."""

import pytest
import torch
import torchvision

from tritool.errors import TritoolError
from tritool.model.encoders import (
    IMAGENET_MEAN,
    DinoV2Encoder,
    ResNetEncoder,
    SmallCNN,
    build_encoder,
    torch_hub_checkpoint_path,
)
from tritool.model.presets import EncoderConfig


@pytest.mark.parametrize("stride, hw", [(1, (64, 96)), (2, (32, 48)), (4, (16, 24)), (8, (8, 12))])
def test_small_cnn_shapes(stride, hw):
    enc = SmallCNN(out_channels=16, stride=stride, width=8)
    out = enc(torch.rand(3, 3, 64, 96))
    assert out.shape == (3, 16, *hw) and enc.stride == stride and enc.out_channels == 16


def test_small_cnn_rejects_other_strides():
    with pytest.raises(ValueError):
        SmallCNN(stride=16)
    with pytest.raises(ValueError):
        SmallCNN(stride=3)


def _proj_input(enc, images):
    seen = {}
    enc.proj.register_forward_hook(lambda m, inp, out: seen.setdefault("x", inp[0]))
    enc(images)
    return seen["x"]


@pytest.mark.parametrize("stride", [2, 4])
def test_small_cnn_unshuffle_skip_carries_every_pixel(stride):
    """rgb_skip="unshuffle": the projection sees the normalised image's stride x stride blocks, channel
    c * stride^2 + dy * stride + dx of cell (i, j) = pixel (stride * i + dy, stride * j + dx) of colour c."""
    enc = SmallCNN(out_channels=8, stride=stride, width=8, rgb_skip="unshuffle")
    img = torch.rand(2, 3, 8, 16)
    x = _proj_input(enc, img)
    body = enc.body(enc.normalize(img)).shape[1]
    assert x.shape == (2, body + 3 * stride * stride, 8 // stride, 16 // stride)
    skip = x[:, body:]
    norm = enc.normalize(img)
    for c, dy, dx, i, j in [(0, 0, 0, 0, 0), (1, stride - 1, 1, 1, 2), (2, 1, stride - 1, 0, 3)]:
        ch = c * stride * stride + dy * stride + dx
        assert skip[1, ch, i, j] == norm[1, c, stride * i + dy, stride * j + dx]


def test_small_cnn_pool_skip_is_the_block_mean_and_bool_means_pool():
    img = torch.rand(1, 3, 8, 8)
    for flag in (True, "pool"):
        enc = SmallCNN(out_channels=4, stride=4, width=8, rgb_skip=flag)
        x = _proj_input(enc, img)
        assert enc.rgb_skip == "pool" and x.shape[1] == enc.body(img).shape[1] + 3
        torch.testing.assert_close(x[0, -3:, 1, 0], enc.normalize(img)[0, :, 4:8, 0:4].mean((-1, -2)))
    assert SmallCNN(out_channels=4, width=8, rgb_skip=False).proj.in_channels == 16  # stages of 8, 16
    with pytest.raises(ValueError, match="rgb_skip"):
        SmallCNN(rgb_skip="pixels")
    with pytest.raises(ValueError, match="divisible"):
        SmallCNN(out_channels=4, stride=4, width=8, rgb_skip="unshuffle")(torch.rand(1, 3, 10, 12))


def test_imagenet_normalisation_inside_encoder():
    enc = SmallCNN(out_channels=4, width=8)
    img = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1).expand(2, 3, 5, 7)
    assert torch.equal(enc.normalize(img), torch.zeros(2, 3, 5, 7))
    white = enc.normalize(torch.ones(1, 3, 1, 1))
    torch.testing.assert_close(white.flatten(), torch.tensor([(1 - 0.485) / 0.229, (1 - 0.456) / 0.224,
                                                              (1 - 0.406) / 0.225]))


@pytest.mark.parametrize("stage, stride, hw", [(1, 4, (16, 24)), (2, 8, (8, 12)), (3, 16, (4, 6))])
def test_resnet18_truncation(stage, stride, hw):
    enc = ResNetEncoder("resnet18", out_channels=24, stage=stage)
    assert enc.stride == stride
    assert enc(torch.rand(1, 3, 64, 96)).shape == (1, 24, *hw)


def _resnet18_file(tmp_path, wrap: str | None = None):
    torch.manual_seed(0)
    net = torchvision.models.resnet18(weights=None)
    sd = net.state_dict()
    path = tmp_path / "r18.pth"
    torch.save({wrap: sd} if wrap else sd, path)
    return net, path


@pytest.mark.parametrize("wrap", [None, "state_dict", "no_fc"])
def test_resnet_loads_local_state_dict(tmp_path, wrap):
    net, path = _resnet18_file(tmp_path, None if wrap == "no_fc" else wrap)
    if wrap == "no_fc":  # a backbone-only checkpoint (classifier stripped) loads too
        sd = torch.load(path, weights_only=True)
        torch.save({k: v for k, v in sd.items() if not k.startswith("fc.")}, path)
    enc = ResNetEncoder("resnet18", out_channels=8, stage=2, weights=str(path))
    assert torch.equal(enc.stem[0].weight, net.conv1.weight)
    assert torch.equal(enc.stem[1].running_var, net.bn1.running_var)
    assert torch.equal(enc.stages[1][0].conv1.weight, net.layer2[0].conv1.weight)


def test_missing_weights_file_names_the_path(tmp_path):
    missing = tmp_path / "nope" / "r18.pth"
    with pytest.raises(TritoolError) as e:
        ResNetEncoder("resnet18", weights=str(missing))
    assert str(missing) in str(e.value)


def test_cache_without_download_names_the_cache_file_then_loads_it(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    expected = tmp_path / "torch_home" / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
    assert torch_hub_checkpoint_path("https://download.pytorch.org/models/resnet18-f37072fd.pth") == expected
    with pytest.raises(TritoolError) as e:
        ResNetEncoder("resnet18", weights="cache", allow_download=False)
    assert str(expected) in str(e.value) and "allow_download" in str(e.value)
    net, path = _resnet18_file(tmp_path)
    expected.parent.mkdir(parents=True)
    path.rename(expected)
    enc = ResNetEncoder("resnet18", weights="cache")
    assert torch.equal(enc.stem[0].weight, net.conv1.weight)


def test_wrong_architecture_weights_raise(tmp_path):
    path = tmp_path / "small.pth"
    torch.save(SmallCNN(width=8).state_dict(), path)
    with pytest.raises(TritoolError) as e:
        ResNetEncoder("resnet18", weights=str(path))
    assert "do not match" in str(e.value)


def test_dinov2_small_patch_map_and_weight_loading(tmp_path, monkeypatch):
    torch.manual_seed(0)
    enc = DinoV2Encoder(out_channels=16)
    assert enc.stride == 14
    assert sum(p.numel() for p in enc.vit.parameters()) == 22_056_192  # ViT-S/14, 22M (paper §4)
    # 28 x 42 is 2 x 3 patches; 30 x 40 rounds to the same patch grid (resized, not padded).
    assert enc(torch.rand(2, 3, 28, 42)).shape == (2, 16, 2, 3)
    assert enc(torch.rand(1, 3, 30, 40)).shape == (1, 16, 2, 3)
    # An official facebookresearch checkpoint has the timm keys plus mask_token; timm's filter drops it.
    sd = {k: v.clone() for k, v in enc.vit.state_dict().items()}
    sd["mask_token"] = torch.zeros(1, 384)
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(sd, path)
    loaded = DinoV2Encoder(out_channels=16, weights=str(path))
    for k, v in enc.vit.state_dict().items():
        assert torch.equal(loaded.vit.state_dict()[k], v), k
    # "cache" looks for the official file in the torch hub cache and never downloads by default.
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    monkeypatch.setattr("tritool.model.encoders._hf_cache_candidates", lambda: [])
    with pytest.raises(TritoolError) as e:
        DinoV2Encoder(weights="cache")
    assert str(tmp_path / "th" / "hub" / "checkpoints" / "dinov2_vits14_pretrain.pth") in str(e.value)


def test_build_encoder_from_config():
    enc = build_encoder(EncoderConfig(backbone="small_cnn", out_channels=8, stride=8, width=8))
    assert isinstance(enc, SmallCNN) and enc.stride == 8
    with pytest.raises(TritoolError):
        build_encoder(EncoderConfig(backbone="vgg"))


def test_dinov2_checkpointing_gives_the_same_values_and_gradients():
    """encoder.checkpoint recomputes the ViT blocks in backward: same output and gradients, and the flag
    reaches timm (the benchmark's memory saving depends on it)."""
    x = torch.rand(2, 3, 28, 42)
    out = []
    for ckpt in (False, True):
        torch.manual_seed(0)
        enc = build_encoder(EncoderConfig(backbone="dinov2_small", out_channels=8, checkpoint=ckpt))
        assert enc.vit.grad_checkpointing is ckpt
        xi = x.clone().requires_grad_(True)
        y = enc(xi)
        y.square().sum().backward()
        out.append((y.detach(), xi.grad, enc.vit.blocks[3].mlp.fc1.weight.grad))
    for a, b in zip(*out):
        torch.testing.assert_close(a, b)
