"""Tiny in-memory frames and a fake Source for shard/ingest tests (no files needed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import encode_jpeg
from tritool.data.sources.base import Source, Unit
from tritool.data.sources.options import SourceOptions, option
from tritool.geometry import camera, se3

R_FWD = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]])  # OpenCV camera looking along ego +x
R_BACK = np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0.0]])  # looking along ego -x


def make_frame(scene: str, index: int, hw=(16, 24), t0_ns: int = 1_700_000_000_000_000_000) -> Frame:
    h, w = hw
    ts = t0_ns + index * 100_000_000
    cams = []
    for k, (name, R) in enumerate((("CAM_BACK", R_BACK), ("CAM_FRONT", R_FWD))):
        img = np.full((h, w, 3), (40 * index + 60 * k) % 255, dtype=np.uint8)
        cams.append(CameraImage(
            name=name, timestamp_ns=ts + k * 1000, image_bytes=encode_jpeg(img), image_format="jpeg",
            width=w, height=h, K=camera.make_K(20.0, 20.0, (w - 1) / 2, (h - 1) / 2),
            T_ego_cam=se3.make_T(R, [1.0 - 2 * k, 0.0, 1.5]),
        ))
    return Frame(scene=scene, frame_index=index, timestamp_ns=ts,
                 T_world_ego=se3.make_T(np.eye(3), [index * 1.0, 0, 0]), cameras=cams)


@dataclass(frozen=True)
class FakeOptions(SourceOptions):
    n: int = option(3, help="frames per scene")


class FakeSource(Source):
    """`scenes` -> n frames each; optionally raise `fail_with` after `fail_after` frames of `fail_scene`.
    Fault injection is no option: it changes whether a run finishes, not what a finished unit holds (ingest's
    fingerprint)."""

    format = "fake"
    Options = FakeOptions

    def __init__(self, scenes=("a", "b", "c"), n=3, fail_scene=None, fail_after=0, fail_with=KeyboardInterrupt):
        super().__init__(Path("."), FakeOptions(scenes=tuple(scenes), n=n))
        self.scenes, self.n = list(scenes), n
        self.fail_scene, self.fail_after, self.fail_with = fail_scene, fail_after, fail_with
        self.visited: list[str] = []

    def units(self):
        return [Unit(id=s, scenes=(s,)) for s in self.scenes]

    def frames(self, unit):
        self.visited.append(unit.id)
        for i in range(self.n):
            if unit.id == self.fail_scene and i == self.fail_after:
                raise self.fail_with()
            yield make_frame(unit.id, i)
