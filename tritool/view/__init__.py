"""Looking at data and results in 3D: Rerun recordings (`tritool view`) and Foxglove MCAP (`eval-recon --mcap`).

Modules:
  recording   shards (+ run, + tokens) -> one Rerun recording: rig, images, depth, reconstructions, planes,
              trajectories on the frames' timeline (`write_recording`; the entity layout is in its doc)
  planes      the triplane in 3D: each plane as a mesh whose vertices are the grid's cell boundaries
              (tritool.geometry.grid), PCA colours (tritool.metrics.report); the grid's boxes
  blueprint   the layout the viewer opens with: the 3D view and one image row per camera
  viewer      open a written .rrd: the native viewer (--spawn) or the web viewer on loopback (--serve),
              both Rerun's own (the rerun-sdk wheel's CLI)
  eval_mcap   eval-recon's evaluated frames as Foxglove CompressedImage / CameraCalibration / TF topics
"""
