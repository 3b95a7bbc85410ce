"""Each camera at its own ego pose (SPEC §1): T_ref_cam = inv(T_world_ego_ref) @ T_world_ego_img @ T_ego_cam,
for fit's FrameDataset and the frame_inputs that eval-recon and export-tokens use."""

import math

import numpy as np
import pytest
import torch

from tritool.data.dataset import FrameDataset, frame_inputs, reference_poses
from tritool.data.frame import CameraImage, Frame
from tritool.data.images import encode_jpeg
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources.base import Source, Unit
from tritool.engine.config import TrainConfig, fit_config_from_dict, fit_config_to_dict, get_fit_preset
from tritool.geometry.camera import make_K, project
from tritool.geometry.se3 import make_T, transform_points
from tritool.model.render.rays import camera_rays

R_FWD = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]])  # OpenCV camera looking along ego +x
K = make_K(90.0, 90.0, 47.5, 31.5)  # 96x64 images
T_EGO_CAM = make_T(R_FWD, [1.5, 0.0, 1.5])
YAW90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
T_WORLD_REF = make_T(YAW90, [100.0, 50.0, 0.0])  # the ego at the frame's timestamp, heading world +y
T_WORLD_B = T_WORLD_REF @ make_T(np.eye(3), [1.0, 0.0, 0.0])  # 50 ms later: 1 m further forward
T0 = 1_700_000_000_000_000_000


def _frame(scene="s", index=0, T0=T0) -> Frame:
    img = encode_jpeg(np.full((64, 96, 3), 128, np.uint8))

    def cam(name, dt_ns, T_world_ego):
        return CameraImage(name=name, timestamp_ns=T0 + dt_ns, image_bytes=img, image_format="jpeg", width=96,
                           height=64, K=K, T_ego_cam=T_EGO_CAM, T_world_ego=T_world_ego)

    return Frame(scene=scene, frame_index=index, timestamp_ns=T0, T_world_ego=T_WORLD_REF,
                 cameras=[cam("A", 0, T_WORLD_REF), cam("B", 50_000_000, T_WORLD_B), cam("C", 20_000_000, None)])


# A static world point: 11.5 m ahead, 2 m left, 0.5 m up of the reference ego.
P_WORLD = transform_points(T_WORLD_REF, np.array([11.5, 2.0, 0.5]))
P_REF = np.array([11.5, 2.0, 0.5])
# By hand. Camera A (at the reference pose), centre (1.5, 0, 1.5) in the reference ego: the point is 10 m
# ahead, 2 m left, 1 m down -> OpenCV (x, y, z) = (-2, 1, 10): u = 47.5 - 90*2/10 = 29.5, v = 31.5 + 90/10 = 40.5.
# Camera B (ego 1 m further on): 9 m ahead -> (-2, 1, 9): u = 47.5 - 20 = 27.5, v = 31.5 + 10 = 41.5.
UV_A, UV_B = (29.5, 40.5), (27.5, 41.5)


def test_hand_case_a_static_point_lands_on_its_true_pixel_in_both_cameras():
    # the cameras really see it there: project with each image's own ego pose
    for T_world_ego, uv in ((T_WORLD_REF, UV_A), (T_WORLD_B, UV_B)):
        p_img_ego = transform_points(np.linalg.inv(T_world_ego), P_WORLD)
        np.testing.assert_allclose(project(K, T_EGO_CAM, p_img_ego)[0], uv, atol=1e-9)
    item = frame_inputs(_frame(), ["A", "B", "C"], (64, 96))
    assert item["T_ego_cam"].dtype == torch.float32 and item["T_ego_cam"].shape == (3, 4, 4)
    T64 = reference_poses(_frame(), _frame().cameras)
    np.testing.assert_allclose(T64[1][:3, 3], [2.5, 0.0, 1.5], atol=1e-12)  # camera B sits 1 m further on
    for T in (T64, item["T_ego_cam"].double().numpy()):  # float64, and the float32 the model gets
        np.testing.assert_allclose(project(K, T[0], P_REF)[0], UV_A, atol=1e-3)
        np.testing.assert_allclose(project(K, T[1], P_REF)[0], UV_B, atol=1e-3)
    # in float32 through the model's own projection and ray code
    Kt, Tt = item["K"], item["T_ego_cam"]
    uv, _, front = project(Kt[1], Tt[1], torch.tensor(P_REF, dtype=torch.float32))
    assert bool(front) and torch.allclose(uv, torch.tensor(UV_B), atol=1e-3)
    o, d = camera_rays(Kt[1], Tt[1], torch.tensor([UV_B]))
    t = float((P_REF[0] - o[0, 0]) / d[0, 0])  # where the ray reaches the point's x
    np.testing.assert_allclose((o + t * d)[0].numpy(), P_REF, atol=1e-4)
    # C carries no pose of its own: the frame's
    np.testing.assert_array_equal(item["T_ego_cam"][2].numpy(), T_EGO_CAM.astype(np.float32))


def test_switch_off_uses_the_frames_pose_for_every_camera():
    item = frame_inputs(_frame(), ["A", "B"], (64, 96), motion_compensation=False)
    for k in range(2):
        np.testing.assert_array_equal(item["T_ego_cam"][k].numpy(), T_EGO_CAM.astype(np.float32))
    # ... which puts B's view of the point 2 px off (the inconsistency the triplane would have to blur over)
    uv = project(K, item["T_ego_cam"][1].double().numpy(), P_REF)[0]
    np.testing.assert_allclose(uv, UV_A, atol=1e-3)
    assert math.dist(uv, UV_B) > 2


class _MovingSource(Source):
    format = "fake"

    def __init__(self):
        super().__init__(__import__("pathlib").Path("."))

    def units(self):
        return [Unit(id="s", scenes=("s",))]

    def frames(self, unit):
        yield _frame("s", 0)
        yield _frame("s", 1, T0 + 100_000_000)


def test_fit_dataset_gives_reference_frame_poses_and_the_switch_is_saved(tmp_path):
    ingest(_MovingSource(), tmp_path, IngestOptions(command="t"))
    on = FrameDataset(tmp_path, split="train", cameras="A,B", image_hw=(32, 48))[0]
    off = FrameDataset(tmp_path, split="train", cameras="A,B", image_hw=(32, 48), motion_compensation=False)[0]
    np.testing.assert_allclose(on["T_ego_cam"][1, :3, 3].numpy(), [2.5, 0.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(off["T_ego_cam"][1, :3, 3].numpy(), [1.5, 0.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(on["T_world_ego"].numpy(), T_WORLD_REF)
    # the train setting: on by default, saved with the run; runs saved before it existed trained without it
    assert TrainConfig().motion_compensation is True
    cfg = get_fit_preset("cpu-small")
    d = fit_config_to_dict(cfg)
    assert d["train"]["motion_compensation"] is True and fit_config_from_dict(d).train.motion_compensation is True
    del d["train"]["motion_compensation"]
    assert fit_config_from_dict(d).train.motion_compensation is False


def test_missing_camera_is_one_line():
    from tritool.errors import TritoolError

    with pytest.raises(TritoolError, match=r"frame lacks camera\(s\) \['D'\]"):
        frame_inputs(_frame(), ["A", "D"], (64, 96))
