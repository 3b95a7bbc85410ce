"""The bundled synthetic scene ingests identically from every layout in sample_data/ (nuScenes, MCAP, Waymo v2)."""

import numpy as np
import pytest

from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.synthetic.generate import LAYOUT_COPY_SCENE, SAMPLE_FRAMES, WAYMO_IDS
from tritool.data.sources.waymo.v1 import CAMERA_NAMES as WAYMO_NAMES

WAYMO_TO_RIG = {WAYMO_NAMES.get(i, f"CAMERA_{i}"): name for name, i in WAYMO_IDS.items()}


@pytest.fixture(scope="module")
def layouts(repo_root, tmp_path_factory):
    sd = repo_root / "sample_data"
    out = {}
    for fmt, path, opts in (("nuscenes", sd / "nuscenes", {"scenes": [LAYOUT_COPY_SCENE]}),
                            ("mcap", sd / "mcap", {}), ("waymo-v2", sd / "waymo_v2", {})):
        d = tmp_path_factory.mktemp(fmt)
        src = open_source(path, "auto", opts)
        assert src.format == fmt  # --format auto detects each layout
        ingest(src, d, IngestOptions(command="t"))
        out[fmt] = list(ShardSet(d).iter_frames())
    return out


def _by_rig_name(frame, fmt):
    return {(WAYMO_TO_RIG[c.name] if fmt == "waymo-v2" else c.name): c for c in frame.cameras}


@pytest.mark.parametrize("other", ["mcap", "waymo-v2"])
def test_same_calibrations_poses_and_images(layouts, other):
    ref, got = layouts["nuscenes"], layouts[other]
    assert len(ref) == len(got) == SAMPLE_FRAMES == 8
    for fa, fb in zip(ref, got):
        ca, cb = _by_rig_name(fa, "nuscenes"), _by_rig_name(fb, other)
        assert sorted(ca) == sorted(cb)
        for name in ca:
            a, b = ca[name], cb[name]
            np.testing.assert_allclose(b.K, a.K, atol=1e-9, err_msg=name)
            np.testing.assert_allclose(b.T_ego_cam, a.T_ego_cam, atol=1e-9, err_msg=name)
            assert b.image_bytes == a.image_bytes and b.timestamp_ns == a.timestamp_ns
            # per-image ego pose: exact in nuScenes/Waymo, from the /tf tree (interpolated) in MCAP
            np.testing.assert_allclose(b.T_world_ego, a.T_world_ego, atol=1e-3 if other == "mcap" else 1e-9)
        assert fb.timestamp_ns == fa.timestamp_ns  # the earliest camera (CAM_FRONT_WIDE, offset 0)
        np.testing.assert_allclose(fb.T_world_ego, fa.T_world_ego, atol=1e-3 if other == "mcap" else 1e-9)
