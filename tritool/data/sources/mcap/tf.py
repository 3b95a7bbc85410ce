"""The rig's frames in an MCAP log's TF tree: the vehicle frame, the world frame, the lookups a frame needs.

T_ego_cam = TF(vehicle_frame <- camera frame_id) and T_world_ego = TF(world_frame <- vehicle_frame), both at
an image's own stamp.

Vehicle frame (`choose_vehicle_frame`, unless --vehicle-frame / vehicle_frame= names one): `base_link` when
it is in the TF tree (REP 105); else the deepest common ancestor of the cameras' frames (each camera's own
frame excluded), provided it lies below every world-like frame (`WORLDLIKE`: map, world, odom, earth, and
the world frame named by the user) — e.g. world -> odom -> chassis -> {cam_a, cam_b} gives `chassis`. Camera
frames in different trees, or meeting only at a world-like frame, have no vehicle frame: the unit is
refused with a message naming --vehicle-frame. The unit report says which frame was used and why.

World frame: the first of `WORLD_CANDIDATES` that is connected to the vehicle frame; with none,
T_world_ego is identity.
"""

from __future__ import annotations

from tritool.data.sources.mcap.tf_tree import TfTree

WORLD_CANDIDATES = ("map", "world", "odom")
DEFAULT_VEHICLE_FRAME = "base_link"
WORLDLIKE = (*WORLD_CANDIDATES, "earth")


def choose_vehicle_frame(tf: TfTree, camera_frames: list[str], world_frame: str | None = None
                         ) -> tuple[str | None, str]:
    """(vehicle frame, why) by the rule in the module docstring; (None, why not) when there is none."""
    if tf.has_frame(DEFAULT_VEHICLE_FRAME):
        return DEFAULT_VEHICLE_FRAME, f"{DEFAULT_VEHICLE_FRAME} is in the TF tree"
    frames = [f for f in dict.fromkeys(camera_frames) if f and tf.has_frame(f)]
    if not frames:
        return None, (f"no {DEFAULT_VEHICLE_FRAME} and none of the camera frames {sorted(set(camera_frames))} "
                      "is in the TF tree")
    worldlike = set(WORLDLIKE) | ({world_frame} if world_frame else set())
    chains = [tf.ancestors(f) for f in frames]
    common = set(chains[0]).intersection(*chains[1:])
    lca = next((a for a in chains[0] if a in common), None)  # the parent-first walk meets the deepest first
    if lca is None:
        roots = sorted({(c[-1] if c else f) for f, c in zip(frames, chains)})
        return None, f"no {DEFAULT_VEHICLE_FRAME}, and the camera frames {frames} have no common ancestor (roots {roots})"
    below = {a for c in chains for a in c[: c.index(lca)]}  # frames between a camera and the common ancestor
    if lca in worldlike or below & worldlike:
        w = lca if lca in worldlike else sorted(below & worldlike)[0]
        return None, (f"no {DEFAULT_VEHICLE_FRAME}, and the camera frames {frames} meet only at or above the "
                      f"world-like frame {w!r}")
    return lca, f"no {DEFAULT_VEHICLE_FRAME}: the deepest common ancestor of the camera frames {frames}"


def auto_world(tf: TfTree, vehicle_frame: str) -> str | None:
    """The first of WORLD_CANDIDATES in the tree and connected to `vehicle_frame`, else None."""
    for w in WORLD_CANDIDATES:
        if tf.has_frame(w) and tf.connected(w, vehicle_frame):
            return w
    return None


def needed_chains(vehicle_frame: str, camera_frames: list[str], world_frame: str | None) -> list[tuple[str, str]]:
    """(target, source) of every lookup a frame needs: vehicle <- each camera, then world <- vehicle."""
    chains = [(vehicle_frame, f) for f in camera_frames if f]
    if world_frame:
        chains.append((world_frame, vehicle_frame))
    return chains
