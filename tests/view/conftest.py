"""Shards and a tiny run for the view / eval MCAP tests: three 3-camera scenes (a, b train; c held out), each
camera a solid, distinct colour, FRONT_LEFT with plumb_bob distortion, FRONT with ground-truth depth, every
image with its own ego pose (tests/data/io_frames: cameras 4 and 8 ms after the frame)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.data.io_frames import CAMS, FRAME_DT_NS, T0_NS, T_ego_cam, T_world_ego_at
from tests.engine_fixtures import train_tiny
from tritool.cli.app import app
from tritool.data.frame import CameraImage, Frame
from tritool.data.images import encode_jpeg, encode_png
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources.base import Source, Unit
from tritool.geometry.camera import make_K

W, H = 48, 32
COLOURS = {"FRONT": (230, 30, 30), "FRONT_LEFT": (30, 200, 40), "SIDE_LEFT": (40, 60, 220)}
DISTORTION = {"FRONT_LEFT": np.array([0.05, -0.01, 0.001, -0.0005, 0.002])}
DEPTH_M = 7.5  # FRONT's depth everywhere, stored in cm
SCENES = ("a", "b", "c")
FRAMES = 3
EVAL_HW = (16, 24)  # the tiny run's training size


def K_of(j: int) -> np.ndarray:
    return make_K(30.0 + j, 31.0 + j, (W - 1) / 2 + 0.25, (H - 1) / 2 - 0.5)


def make_scene(scene: str, n: int = FRAMES) -> list[Frame]:
    t_scene = T0_NS + SCENES.index(scene) * 10 * FRAME_DT_NS if scene in SCENES else T0_NS
    frames = []
    for i in range(n):
        ts = t_scene + i * FRAME_DT_NS
        cams = []
        for j, (name, (yaw, dt)) in enumerate(CAMS.items()):
            img = np.full((H, W, 3), COLOURS[name], np.uint8)
            dist = DISTORTION.get(name)
            depth = None
            if name == "FRONT":
                depth = encode_png(np.full((H, W), int(DEPTH_M * 100), np.uint16))
            cams.append(CameraImage(
                name=name, timestamp_ns=ts + dt, image_bytes=encode_jpeg(img, quality=95), image_format="jpeg",
                width=W, height=H, K=K_of(j), T_ego_cam=T_ego_cam(yaw, (1.5, 0.1 * j, 1.6)),
                distortion_model="plumb_bob" if dist is not None else "none",
                distortion=dist if dist is not None else np.zeros(0),
                T_world_ego=T_world_ego_at(ts + dt), depth_bytes=depth, depth_scale=0.01 if depth else 0.0))
        frames.append(Frame(scene=scene, frame_index=i, timestamp_ns=ts, T_world_ego=T_world_ego_at(ts), cameras=cams))
    return frames


class ColourSource(Source):
    format = "fake"

    def __init__(self, scenes=SCENES):
        super().__init__(path=__import__("pathlib").Path("."))
        self.scenes = list(scenes)

    def units(self):
        return [Unit(id=s, scenes=(s,)) for s in self.scenes]

    def frames(self, unit):
        yield from make_scene(unit.id)


@pytest.fixture(scope="session")
def colour_shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("view_shards")
    ingest(ColourSource(), out, IngestOptions(val_scenes=["c"], command="t"))
    return out


@pytest.fixture(scope="session")
def colour_run(tmp_path_factory, colour_shards):
    """A tiny run (16x24 images, 8x8x4 grid) trained 3 steps on scenes a, b."""
    return train_tiny(colour_shards, tmp_path_factory.mktemp("view_run") / "r", steps=3)


@pytest.fixture(scope="session")
def evaluated(colour_shards, colour_run, tmp_path_factory):
    """eval-recon of the held-out scene c with --mcap: (mcap path, metrics.json, console output)."""
    out = tmp_path_factory.mktemp("eval_mcap")
    res = CliRunner().invoke(app, ["eval-recon", str(colour_run), "--data", str(colour_shards), "--cams", "1", "--cams",
                                   "all", "--resolution", "12x18,16x24", "--out", str(out / "e"), "--mcap",
                                   str(out / "eval.mcap"), "--workers", "0"])
    assert res.exit_code == 0, res.output
    return out / "eval.mcap", json.loads((out / "e" / "metrics.json").read_text()), res.output
