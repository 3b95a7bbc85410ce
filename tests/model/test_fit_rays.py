"""fit's ray sampler: its random stream is pinned (resumes and the README's numbers depend on it).

The expected draws were computed from the sampler as it stood in engine/train.py before it moved to
model/render/rays.py: (camera, row, column) of every ray, random rays first, then the LPIPS patches."""

import torch

from tritool.engine.train import step_generator
from tritool.model.render.rays import select_rays

B, N, H, W = 2, 3, 12, 16


def _batch(with_depth: bool = True) -> dict:
    c = torch.arange(N).view(1, N, 1, 1).expand(B, N, H, W)
    v = torch.arange(H).view(1, 1, H, 1).expand(B, N, H, W)
    u = torch.arange(W).view(1, 1, 1, W).expand(B, N, H, W)
    batch = {"images": torch.stack([c, v, u], 2).float(),  # each pixel holds its own (camera, row, column)
             "K": torch.tensor([[10.0, 0, 8], [0, 10.0, 6], [0, 0, 1]]).expand(B, N, 3, 3).clone(),
             "T_ego_cam": torch.eye(4).expand(B, N, 4, 4).clone()}
    if with_depth:
        batch["depth"] = (100 * c + v * W + u).float()
    return batch


def test_random_rays_and_patches_draw_the_pinned_pixels():
    origins, dirs, target, depth, n_rand = select_rays(_batch(), 5, 2, 3, 2, step_generator(0, 5, 0))
    assert n_rand == 5 and origins.shape == dirs.shape == target.shape == (B, 23, 3) and depth.shape == (B, 23)
    assert target.long().tolist() == [
        [[1, 11, 14], [1, 10, 0], [1, 11, 1], [2, 1, 11], [1, 11, 1], [2, 4, 4], [2, 4, 6], [2, 4, 8], [2, 6, 4],
         [2, 6, 6], [2, 6, 8], [2, 8, 4], [2, 8, 6], [2, 8, 8], [1, 1, 2], [1, 1, 4], [1, 1, 6], [1, 3, 2], [1, 3, 4],
         [1, 3, 6], [1, 5, 2], [1, 5, 4], [1, 5, 6]],
        [[1, 10, 4], [2, 8, 13], [1, 3, 2], [2, 1, 7], [2, 4, 7], [1, 7, 8], [1, 7, 10], [1, 7, 12], [1, 9, 8],
         [1, 9, 10], [1, 9, 12], [1, 11, 8], [1, 11, 10], [1, 11, 12], [2, 4, 4], [2, 4, 6], [2, 4, 8], [2, 6, 4],
         [2, 6, 6], [2, 6, 8], [2, 8, 4], [2, 8, 6], [2, 8, 8]]]
    assert depth[0, :3].tolist() == [290.0, 260.0, 277.0]
    # directions through those pixels: K^-1 [u, v, 1] (identity pose)
    assert torch.allclose(dirs[0, :3], torch.tensor([[0.6, 0.5, 1.0], [-0.8, 0.4, 1.0], [-0.7, 0.5, 1.0]]))


def test_random_rays_without_patches_or_depth_draw_the_pinned_pixels():
    _, _, target, depth, n_rand = select_rays(_batch(False), 4, 0, 32, 1, step_generator(3, 0, 1))
    assert n_rand == 4 and depth is None
    assert target.long().tolist() == [[[0, 0, 5], [1, 11, 11], [0, 8, 2], [2, 10, 8]],
                                      [[2, 4, 14], [0, 1, 14], [2, 0, 6], [0, 7, 0]]]
