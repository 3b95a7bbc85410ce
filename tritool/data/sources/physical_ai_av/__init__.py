"""NVIDIA PhysicalAI-Autonomous-Vehicles (7 cameras of the Hyperion 8 rig, f-theta lenses, H.264 MP4 per camera,
egomotion) from a local copy of its Hugging Face repository: `source.PhysicalAIAVSource`.

No real clip could be downloaded where this was written: the layout below is read from the dataset's own
developer kit and documentation, and the adapter is verified against the devkit only (its own
FThetaCameraModel, tests/geometry/test_ftheta.py; its readers on our synthetic copy,
tests/data/test_physical_ai_av.py), never against real files. Sources (stored copies through the project's
search tool; research notes /work/notes/i24-research.md sections a.1-a.9, c.1-c.3):

[devkit] NVlabs/physical_ai_av, PyPI `physical-ai-av` 0.2.3: dataset.py (features.csv, clip_index.parquet,
  chunk zips, `clip_files_in_zip` member templates), calibration.py (intrinsics rows -> FThetaCameraModel;
  extrinsics `Rotation.from_quat([qx, qy, qz, qw])` + `[x, y, z]`, a rig <- sensor transform), egomotion.py
  (timestamp, qx..qw, x, y, z, vx.., ax.., curvature), video.py (frame i of the MP4 = row i of the timestamps
  table, column `timestamp`; strictly increasing; closest frame *before* a requested time),
  utils/camera_models.py (the f-theta equations, geometry/camera.py).
[card] the Hugging Face dataset card: column lists of camera_intrinsics (width, height, cx, cy, bw_poly_0..4,
  fw_poly_0..4), sensor_extrinsics, egomotion; "~100 1080p mp4 files recorded at 30fps" per chunk.
[wiki] github.com/NVlabs/physical_ai_av/wiki: 2. Coordinate Systems (rig frame: origin at the rear axle's
  centre on the ground, x forward, y left, z up; the anchor frame: the rig at the clip's start, yaw zeroed),
  3. Sensor Details (timestamps in microseconds relative to the clip, 0..20,000,000; cameras asynchronous),
  4. Egomotion (~100 Hz, anchor <- rig).
[ncore] NVIDIA NCore (nvidia.github.io/ncore, its PAI conversion page and sensor code): camera axes x right,
  y down, z out of the lens; `pixels_to_image_points(i) = i + 0.5`.

Layout read (features.csv wins where present; these are its values as the devkit and third-party readers see
them):

    clip_index.parquet                                            clip_id -> chunk (+ split, clip_is_valid)
    camera/<cam>/<cam>.chunk_{chunk:04d}.zip                      {clip_id}.<cam>.mp4, {clip_id}.<cam>.timestamps.parquet
    labels/egomotion/egomotion.chunk_{chunk:04d}.zip              {clip_id}.egomotion.parquet
    calibration/camera_intrinsics/camera_intrinsics.chunk_{chunk:04d}.parquet   rows (clip_id, camera_name)
    calibration/sensor_extrinsics/sensor_extrinsics.chunk_{chunk:04d}.parquet   rows (clip_id, sensor_name)

Conventions, and which are assumptions:
- camera frame = OpenCV (x right, y down, z forward) [devkit docstring, ncore]; T_ego_cam = the extrinsics'
  rig <- camera transform, quaternion x, y, z, w [devkit]; ego frame = the rig frame [wiki] (tritool's ego
  axes, SPEC §1); world = the clip's anchor frame [wiki, devkit]. ASSUMPTION, not checked on a real clip:
  a Hugging Face discussion (#38, unanswered in the stored copy) reports negative camera z for visible
  objects with one reading of the extrinsics.
- cx, cy: ASSUMPTION that they use NVIDIA's pixel frame (pixel i's centre at i + 0.5) [ncore], so tritool's
  principal point is cx - 0.5, cy - 0.5 (calibration.PIXEL_CENTRE_SHIFT; each image's extra_json keeps the
  dataset's values). Below what the devkit cross-check can see (the devkit has no pixel convention).
- f-theta: both polynomials stored (`distortion_model` "ftheta"); K is the pinhole the data path undistorts
  to (geometry/camera.py ftheta_pinhole_K: the full field of view along both image axes).
- timestamps: microseconds relative to the clip [wiki] (the card says absolute; either way they are stored
  as given, x 1000 ns): shards of this format are not at Unix-epoch times.
- clips with clip_is_valid false in clip_index.parquet are left out (counted in the manifest's source entry).
- Stored images are re-encodes (a video frame has no source bytes): JPEG at quality 95 by default, or raw RGB.
"""

from tritool.data.sources.physical_ai_av.source import PhysicalAIAVOptions, PhysicalAIAVSource

__all__ = ["PhysicalAIAVOptions", "PhysicalAIAVSource"]
