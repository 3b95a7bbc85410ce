"""Frame shards as a Ray Dataset feeding a training loop (README "Training at scale"; `pip install 'tritool[ray]'`).

    python examples/ray_frames.py SHARDS [--hw 160x256] [--cams all] [--steps 20] [--address auto]

Ray Data reads the shards (tritool.ray.read_shards: one row per frame, manifest-checked, sha256-verified in
the read tasks), CPU workers decode and resize through the loader's own path (tritool.ray.decode_frames ->
tritool.data.dataset.frame_inputs: the same images, K and camera poses `tritool fit` trains on), and the loop
takes torch batches (iter_torch_batches): images (B, N, 3, H, W), K (B, N, 3, 3), T_ego_cam (B, N, 4, 4).
The model here is a stand-in (a per-pixel linear autoencoder, L1); put yours in its place.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import ray  # noqa: E402

import tritool.ray  # noqa: E402
from tritool.cli.values import parse_hw  # noqa: E402
from tritool.data.dataset import resolve_cameras  # noqa: E402
from tritool.data.frame_shards import ShardSet  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("shards", type=Path)
    ap.add_argument("--hw", default="160x256", help="HxW the images are resized to")
    ap.add_argument("--cams", default="all")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--address", default=None, help="a running cluster (auto, ray://HOST:10001); default: local")
    a = ap.parse_args(argv)

    ray.init(address=a.address, include_dashboard=False if a.address is None else None, log_to_driver=False)
    cams = resolve_cameras(ShardSet(a.shards, verify=False).camera_names, a.cams)
    hw = parse_hw(a.hw)
    frames = tritool.ray.read_shards(a.shards, split="train").map_batches(
        tritool.ray.decode_frames, batch_format="pyarrow", batch_size=a.batch, num_cpus=1,
        fn_kwargs={"cameras": cams, "image_hw": hw})

    model = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 1), torch.nn.ReLU(), torch.nn.Conv2d(8, 3, 1))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    step = 0
    while step < a.steps:
        for batch in frames.select_columns(["images", "K", "T_ego_cam"]).iter_torch_batches(batch_size=a.batch):
            images = batch["images"].flatten(0, 1)  # (B*N, 3, H, W): every camera of every frame
            loss = (model(images) - images).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            print(f"step {step}  images {tuple(batch['images'].shape)}  K {tuple(batch['K'].shape)}  "
                  f"L1 {loss.item():.4f}")
            if step >= a.steps:
                break
    ray.shutdown()


if __name__ == "__main__":
    main()
