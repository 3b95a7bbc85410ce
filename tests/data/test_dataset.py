import numpy as np
import pytest
import torch

from tests.data.fixtures import FakeSource
from tritool.cli.values import parse_hw
from tritool.data.dataset import FrameDataset, resolve_cameras
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.errors import TritoolError

RIG = ["CAM_FRONT_WIDE", "CAM_FRONT_TELE", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_REAR", "CAM_REAR_LEFT", "CAM_REAR_RIGHT"]


def test_resolve_cameras():
    assert resolve_cameras(RIG, "4") == RIG[:4]
    assert resolve_cameras(RIG, 7) == RIG and resolve_cameras(RIG, "all") == RIG
    assert resolve_cameras(RIG, "CAM_REAR,CAM_FRONT_TELE") == ["CAM_REAR", "CAM_FRONT_TELE"]
    with pytest.raises(TritoolError, match="only 7 cameras"):
        resolve_cameras(RIG, "9")
    with pytest.raises(TritoolError, match="at least one"):
        resolve_cameras(RIG, "0")
    with pytest.raises(TritoolError, match="unknown camera"):
        resolve_cameras(RIG, "CAM_X")


def test_parse_hw():
    assert parse_hw("320x512") == (320, 512)
    for bad in ("0x10", "abc", "10x", "-1x5"):
        with pytest.raises(TritoolError):
            parse_hw(bad)


def test_dataset_resizes_and_rescales_K(tmp_path):
    ingest(FakeSource(scenes=("a", "b"), n=2), tmp_path, IngestOptions(val_scenes=["b"], command="t"))
    ds = FrameDataset(tmp_path, split="train", cameras="1", image_hw=(8, 12))
    assert len(ds) == 2 and ds.cameras == ["CAM_FRONT"]
    item = ds[1]
    assert item["images"].shape == (1, 3, 8, 12) and item["scene"] == "a" and item["frame_index"] == 1
    # 24x16 -> 12x8 halves: fx 20 -> 10, cx 11.5 -> (11.5+0.5)*0.5-0.5 = 5.5
    np.testing.assert_allclose(item["K"][0].numpy(), [[10, 0, 5.5], [0, 10, 3.5], [0, 0, 1]])
    assert float(item["images"].mean()) == pytest.approx(100 / 255, abs=0.02)  # CAM_FRONT grey of frame 1: 40*1 + 60
    val = FrameDataset(tmp_path, split="val", cameras="all")
    assert [val[i]["scene"] for i in range(len(val))] == ["b", "b"]
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["images"].shape == (2, 1, 3, 8, 12)


def test_empty_split_is_a_clear_error(tmp_path):
    ingest(FakeSource(scenes=("a",), n=1), tmp_path, IngestOptions(command="t"))
    with pytest.raises(TritoolError, match="split 'val' has no frames"):
        FrameDataset(tmp_path, split="val")
