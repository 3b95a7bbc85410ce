"""Synthetic sample rig: procedural street scenes ray-cast (numpy) into a 7-camera rig with exact
calibrations, per-image ego poses and ground-truth depth.

- `rig`: the cameras (names, mounts, K for an image size).
- `scene`: `make_scene(seed)` -> `SceneSpec` (road, boxes, movers, look) with an analytic trajectory
  `spec.trajectory.T_world_ego(t)`.
- `raycast`: `render_view` / `render_camera` -> RGB uint8 + camera-z depth.
- `generate`: `generate_scene(seed, name, n_frames, image_hw)` -> list[Frame]; `write_sample_data(out_dir)`.
- `nuscenes_writer`: `write_nuscenes(frames_by_scene, out_dir)` (real nuScenes v1.0 layout + depth/).
"""

from .generate import (
    DEFAULT_DEPTH_SCALE,
    HELD_OUT_SCENE,
    SAMPLE_FRAMES,
    SAMPLE_SCENES,
    generate_sample_scenes,
    generate_scene,
    street_scenes,
    write_sample_data,
)
from .nuscenes_writer import write_nuscenes
from .raycast import render_camera, render_view
from .rig import CAMERA_NAMES, DEFAULT_IMAGE_HW, FRONT_CAMERAS, REAR_CAMERAS, RIG, CameraSpec, camera_spec, rig_cameras
from .scene import Box, Mover, Road, SceneSpec, Trajectory, make_scene

__all__ = [
    "CAMERA_NAMES", "DEFAULT_DEPTH_SCALE", "DEFAULT_IMAGE_HW", "FRONT_CAMERAS", "HELD_OUT_SCENE", "REAR_CAMERAS",
    "RIG", "SAMPLE_FRAMES", "SAMPLE_SCENES", "Box", "CameraSpec", "Mover", "Road", "SceneSpec", "Trajectory",
    "camera_spec", "generate_sample_scenes", "generate_scene", "make_scene", "render_camera",
    "render_view", "rig_cameras", "street_scenes", "write_nuscenes", "write_sample_data",
]
