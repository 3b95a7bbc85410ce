"""The policy variants: one registry entry each (`VARIANTS`); what a sensor kind builds and reads is in
`SENSORS`. Adding a variant is one `Variant(...)` line (a new kind of sensor adds one `SensorKind`).

Triplane names are the paper's patch sizes on its 96x96x48 grid; on a smaller grid the patch is scaled by
the same factor (48x48x24: (8,8,8) -> (4,4,4), (4,6,6) -> (2,3,3)), so every variant has the paper's token
count (288 / 180 / 704 / 416 per timestep) and each token covers the same share of the planes. Flex gets the
(8,8,8)-halfplane count of scene queries (180).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from tritool.errors import TritoolError
from tritool.policy.decoder import DecoderSize
from tritool.policy.model import (PAST_FEATURES, FlexSensor, NoSensor, PatchSensor, Policy, TriplaneFtSensor,
                                  TriplaneSensor)
from tritool.policy.samples import Samples
from tritool.tokens.budget import PATCH_BASELINE_PER_IMAGE
from tritool.tokens.patchify import TokenLayout, patchify_triplane
from tritool.model.triplane import Triplane

PAPER_GRID = (96, 96, 48)


@dataclass(frozen=True)
class Variant:
    name: str
    sensor: str  # a key of SENSORS
    paper_patch: tuple[int, int, int] | None = None  # triplane / Flex: the paper's patch on 96x96x48
    halfplane: bool = False
    past: bool = True  # False: the no-past ablation (the current speed only)
    default: bool = True  # in the default run (the others are opt-in with --variants)
    about: str = ""
    base: str | None = None  # the variant this one ablates (paired with it when both run)


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("past", "none", about="past trajectory only"),
    Variant("patch-160", "patch", about="160 pooled image-encoder tokens per camera"),
    Variant("tri-8-8-8-half", "triplane", (8, 8, 8), True, about="frozen triplane tokens, halfplane"),
    Variant("tri-8-8-8-half-no-past", "triplane", (8, 8, 8), True, past=False,
            about="tri-8-8-8-half with the current speed instead of the past", base="tri-8-8-8-half"),
    # opt-in (--variants): beyond the default run's 45 CPU-minute budget
    Variant("patch-160-no-past", "patch", past=False, default=False,
            about="patch-160 with the current speed instead of the past", base="patch-160"),
    Variant("tri-8-8-8", "triplane", (8, 8, 8), default=False, about="frozen triplane tokens, full planes"),
    Variant("tri-4-6-6", "triplane", (4, 6, 6), default=False, about="frozen triplane tokens, full planes"),
    Variant("tri-4-6-6-half", "triplane", (4, 6, 6), True, default=False, about="frozen triplane tokens, halfplane"),
    Variant("tri-8-8-8-half-ft", "triplane-ft", (8, 8, 8), True, default=False,
            about="halfplane triplane whose last lifting set trains with the policy", base="tri-8-8-8-half"),
    Variant("tri-4-6-6-half-ft", "triplane-ft", (4, 6, 6), True, default=False,
            about="halfplane triplane whose last lifting set trains with the policy", base="tri-4-6-6-half"),
    Variant("flex-180", "flex", (8, 8, 8), True, default=False,
            about="Flex: 180 scene queries over all patch tokens, trained"),
)}


def default_variants() -> tuple[str, ...]:
    return tuple(n for n, v in VARIANTS.items() if v.default)


def get_variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise TritoolError(f"unknown policy variant {name!r}; have {', '.join(VARIANTS)}")
    return VARIANTS[name]


def triplane_patch(paper_patch: tuple[int, int, int], grid: tuple[int, int, int]) -> tuple[int, int, int]:
    """The patch on `grid` that covers the same share of each plane as the paper's patch on 96x96x48."""
    scale = [P / g for P, g in zip(PAPER_GRID, grid)]
    name = "-".join(map(str, paper_patch))
    if len(set(scale)) != 1 or scale[0] < 1:
        raise TritoolError(f"grid {tuple(grid)} is not 96x96x48 scaled down by one factor; the paper's patch "
                           f"sizes cannot be mapped onto it")
    out = []
    for p in paper_patch:
        q = p / scale[0]
        if q != int(q) or q < 1:
            raise TritoolError(f"paper patch {name} scaled by 1/{scale[0]:g} is not whole on grid {tuple(grid)}")
        out.append(int(q))
    return tuple(out)


def layout_of(v: Variant, grid: tuple[int, int, int], channels: int) -> TokenLayout:
    return TokenLayout(tuple(grid), triplane_patch(v.paper_patch, grid), v.halfplane, channels)


# ------------------------------------------------------------------------------------------- sensor kinds
@dataclass(frozen=True)
class SensorKind:
    """tokens(variant, grid, n_cams) -> sensor tokens per timestep the decoder reads;
    build(variant, samples, dim) -> the sensor module; inputs(variant, samples, idx) -> its batch input."""

    tokens: Callable[[Variant, tuple, int], int]
    build: Callable[[Variant, Samples, int], torch.nn.Module]
    inputs: Callable[[Variant, Samples, torch.Tensor], object]


def _tri_tokens(v, grid, n_cams):
    return sum(layout_of(v, grid, 1).counts().values())


def _tri_inputs(v, s: Samples, idx):
    """The tokens export-tokens writes for this layout (tritool.tokens.encode.token_arrays: patchified float16
    planes), as float32, as tritool.tokens.TokenDataset returns them."""
    toks = patchify_triplane(Triplane(*s.planes(idx)), layout_of(v, s.grid, s.feat_dim))
    return {p: t.float() for p, t in toks.items()}


def _ft_build(v, s: Samples, dim):
    return TriplaneFtSensor(s.lifting, s.lift_first_set, s.image_hw, layout_of(v, s.grid, s.feat_dim), dim,
                            s.stats["planes"])


def _ft_inputs(v, s: Samples, idx):
    d = s.doc
    return d["lift_state"][idx].float(), d["features"][idx].float(), d["K"][idx].float(), d["T_ego_cam"][idx].float()


SENSORS: dict[str, SensorKind] = {
    "none": SensorKind(lambda v, grid, n_cams: 0, lambda v, s, dim: NoSensor(dim), lambda v, s, idx: None),
    "patch": SensorKind(lambda v, grid, n_cams: PATCH_BASELINE_PER_IMAGE * n_cams,
                        lambda v, s, dim: PatchSensor(s.patch.shape[-1], s.patch.shape[1], dim, s.stats["patch"]),
                        lambda v, s, idx: s.patch[idx]),
    "triplane": SensorKind(_tri_tokens,
                           lambda v, s, dim: TriplaneSensor(layout_of(v, s.grid, s.feat_dim), dim, s.stats["planes"]),
                           _tri_inputs),
    "triplane-ft": SensorKind(_tri_tokens, _ft_build, _ft_inputs),
    "flex": SensorKind(_tri_tokens,
                       lambda v, s, dim: FlexSensor(s.patch.shape[-1], s.patch.shape[1], _tri_tokens(v, s.grid, 0),
                                                    dim, s.stats["patch"]),
                       lambda v, s, idx: s.patch[idx]),
}


def sensor_tokens(v: Variant, grid: tuple[int, int, int], n_cams: int) -> int:
    return SENSORS[v.sensor].tokens(v, tuple(grid), n_cams)


def sensor_inputs(v: Variant, samples: Samples, idx: torch.Tensor):
    return SENSORS[v.sensor].inputs(v, samples, idx)


def build_policy(v: Variant, samples: Samples, size: DecoderSize, mixer_layers: int,
                 token_dropout: float = 0.0) -> Policy:
    """The variant's policy: its sensor + the shared mixer, decoder and head (trajectory tokenizer of samples)."""
    if v.sensor not in SENSORS:
        raise TritoolError(f"variant {v.name}: unknown sensor kind {v.sensor!r}; have {', '.join(SENSORS)}")
    sensor = SENSORS[v.sensor].build(v, samples, size.dim)
    past_dim = PAST_FEATURES * (samples.past_steps + 1) + 1 if v.past else 1
    tk = samples.tokenizer
    return Policy(sensor, size, past_dim, tk.vocab, tk.n_tokens, mixer_layers, token_dropout)
