"""TF tree: chain composition, interpolation and quaternion order, against hand-computed transforms."""

import math

import numpy as np
import pytest

from tritool.data.sources.mcap.source import _transforms
from tritool.data.sources.mcap.tf_tree import TfLookupError, TfTree
from tritool.geometry.camera import R_WAYMOCAM_CVCAM

S = math.sqrt(0.5)
SEC = 1_000_000_000


def Rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def test_quaternion_is_read_x_y_z_w():
    # 90 deg about z, given as x, y, z, w = (0, 0, s, s); child origin at (1, 2, 0) in the parent.
    tree = TfTree()
    tree.add_xyzw("base_link", "child", [1, 2, 0], [0, 0, S, S], static=True)
    T = tree.lookup("base_link", "child", 0)
    # child x axis -> parent +y, so child point (1, 0, 0) is parent (1, 2, 0) + (0, 1, 0).
    np.testing.assert_allclose(T @ [1, 0, 0, 1], [1, 3, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], Rz(90), atol=1e-12)
    # Reading the same four numbers as w, x, y, z would be a 180 deg turn about (0, s, s): not this.
    tree.add_xyzw("base_link", "other", [0, 0, 0], [S, 0, 0, S], static=True)  # x,y,z,w: 90 deg about x
    Rx90 = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    np.testing.assert_allclose(tree.lookup("base_link", "other", 0)[:3, :3], Rx90, atol=1e-12)


@pytest.mark.parametrize("style", ["foxglove_json", "foxglove_protobuf", "ros2"])
def test_quaternion_order_at_the_message_boundary(style):
    """Foxglove and ROS messages name their quaternion fields; the adapter must read them by name."""
    rot = {"w": S, "x": 0.0, "y": 0.0, "z": S}  # deliberately not in x,y,z,w key order
    if style == "foxglove_json":
        msg = {"timestamp": {"sec": 3, "nsec": 5}, "parent_frame_id": "map", "child_frame_id": "base_link",
               "translation": {"x": 1.0, "y": 2.0, "z": 0.0}, "rotation": rot}
        out = _transforms(msg, "foxglove.FrameTransform", "foxglove")
    elif style == "foxglove_protobuf":
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

        msg = FrameTransforms()
        t = msg.transforms.add(parent_frame_id="map", child_frame_id="base_link")
        t.timestamp.seconds, t.timestamp.nanos = 3, 5
        t.translation.x, t.translation.y = 1.0, 2.0
        t.rotation.w, t.rotation.z = S, S
        out = _transforms(msg, "foxglove.FrameTransforms", "foxglove")
    else:
        from types import SimpleNamespace as N

        msg = N(transforms=[N(header=N(stamp=N(sec=3, nanosec=5), frame_id="map"), child_frame_id="base_link",
                              transform=N(translation=N(x=1.0, y=2.0, z=0.0), rotation=N(**rot)))])
        out = _transforms(msg, "tf2_msgs/msg/TFMessage", "ros2")
    (parent, child, stamp, T), = out
    assert (parent, child, stamp) == ("map", "base_link", 3 * SEC + 5)
    np.testing.assert_allclose(T[:3, :3], Rz(90), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 0])


def test_missing_rotation_is_identity_and_zero_quaternion_is_refused():
    out = _transforms({"parent_frame_id": "a", "child_frame_id": "b", "translation": {"x": 1}},
                      "foxglove.FrameTransform", "foxglove")
    np.testing.assert_allclose(out[0][3], np.array([[1, 0, 0, 1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    with pytest.raises(ValueError, match="unit quaternion"):
        _transforms({"parent_frame_id": "a", "child_frame_id": "b", "rotation": {"x": 0, "y": 0, "z": 0, "w": 0}},
                    "foxglove.FrameTransform", "foxglove")


def _rig_tree():
    """map -> base_link (time-varying) -> camera_link (static) -> camera_optical_frame (static, ROS optical)."""
    tree = TfTree()
    tree.add_xyzw("map", "base_link", [0, 0, 0], [0, 0, 0, 1], stamp_ns=0)
    tree.add_xyzw("map", "base_link", [10, 0, 0], [0, 0, S, S], stamp_ns=10 * SEC)
    tree.add_xyzw("base_link", "camera_link", [2, 0, 1], [0, 0, 0, 1], static=True)
    # REP 103 optical frame: rpy (-pi/2, 0, -pi/2) = quaternion x, y, z, w (-0.5, 0.5, -0.5, 0.5).
    tree.add_xyzw("camera_link", "camera_optical_frame", [0, 0, 0], [-0.5, 0.5, -0.5, 0.5], static=True)
    tree.add_xyzw("base_link", "left_link", [0, 1, 1], [0, 0, S, S], static=True)
    return tree


def test_chain_composition_matches_hand_computed():
    tree = _rig_tree()
    T = tree.lookup("base_link", "camera_optical_frame", 0)
    # The ROS optical frame IS the OpenCV camera (x right, y down, z forward) on a forward-looking link.
    np.testing.assert_allclose(T[:3, :3], R_WAYMOCAM_CVCAM, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [2, 0, 1], atol=1e-12)
    # inverse direction
    np.testing.assert_allclose(tree.lookup("camera_optical_frame", "base_link", 0) @ T, np.eye(4), atol=1e-12)
    # through a time-varying edge at t = 10 s: map <- base is (Rz(90), (10, 0, 0)).
    # camera optical origin (0,0,0) -> base (2, 0, 1) -> map (10, 2, 1); optical z (forward) -> map +y.
    T_map_cam = tree.lookup("map", "camera_optical_frame", 10 * SEC)
    np.testing.assert_allclose(T_map_cam @ [0, 0, 0, 1], [10, 2, 1, 1], atol=1e-12)
    np.testing.assert_allclose(T_map_cam[:3, 2], [0, 1, 0], atol=1e-12)
    # siblings via their common parent: left_link origin in camera_link coordinates is (-2, 1, 0).
    np.testing.assert_allclose(tree.lookup("camera_link", "left_link", 0)[:3, 3], [-2, 1, 0], atol=1e-12)
    assert tree.chain("map", "camera_optical_frame") == ["camera_optical_frame", "camera_link", "base_link"]
    assert tree.dynamic_edges("map", "camera_optical_frame") == ["base_link"]


def test_interpolation_is_slerp_plus_linear():
    tree = _rig_tree()
    T = tree.lookup("map", "base_link", 5 * SEC)
    np.testing.assert_allclose(T[:3, :3], Rz(45), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [5, 0, 0], atol=1e-12)
    T = tree.lookup("map", "base_link", int(2.5 * SEC))
    np.testing.assert_allclose(T[:3, :3], Rz(22.5), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [2.5, 0, 0], atol=1e-12)
    # exact stamps return the stored sample
    np.testing.assert_allclose(tree.lookup("map", "base_link", 10 * SEC)[:3, :3], Rz(90), atol=1e-12)


def test_no_extrapolation_beyond_tolerance():
    tree = _rig_tree()
    with pytest.raises(TfLookupError, match="no transform 'map' <- 'base_link'"):
        tree.lookup("map", "base_link", 11 * SEC)
    tree.tolerance_ns = 2 * SEC
    np.testing.assert_allclose(tree.lookup("map", "base_link", 11 * SEC)[:3, 3], [10, 0, 0])
    assert tree.covers("map", "camera_link", 10 * SEC) and not tree.covers("map", "camera_link", 10 * SEC + 1)


def test_unconnected_and_unknown_frames():
    tree = _rig_tree()
    tree.add_xyzw("odom", "other", [0, 0, 0], [0, 0, 0, 1], static=True)
    with pytest.raises(TfLookupError, match="not connected"):
        tree.lookup("base_link", "other", 0)
    with pytest.raises(TfLookupError, match="not in the TF tree"):
        tree.lookup("base_link", "nowhere", 0)
    assert tree.chain("base_link", "other") is None
    with pytest.raises(ValueError, match="cycle"):
        tree.add_xyzw("camera_optical_frame", "map", [0, 0, 0], [0, 0, 0, 1], static=True)


def test_reparent_static_kind_and_prune():
    tree = TfTree()
    tree.add_xyzw("a", "c", [1, 0, 0], [0, 0, 0, 1], static=True)
    tree.add_xyzw("a", "c", [2, 0, 0], [0, 0, 0, 1], stamp_ns=5)  # same edge on /tf: stays static, new value
    np.testing.assert_allclose(tree.lookup("a", "c", 123)[:3, 3], [2, 0, 0])
    tree.add_xyzw("b", "c", [3, 0, 0], [0, 0, 0, 1], static=True)  # new parent replaces the edge
    assert tree.parent("c") == "b" and tree.reparented == 1
    for i in range(10):
        tree.add_xyzw("w", "v", [i, 0, 0], [0, 0, 0, 1], stamp_ns=i * SEC)
    tree.prune(5 * SEC + 1)
    np.testing.assert_allclose(tree.lookup("w", "v", int(5.5 * SEC))[:3, 3], [5.5, 0, 0])  # kept sample 5
    with pytest.raises(TfLookupError):
        tree.lookup("w", "v", 3 * SEC)


def test_cached_static_routes_follow_new_values_and_new_edges():
    """lookup() keeps the route between two frames and the transform of an all-static route; a static edge
    that gets a new value, a new edge on the route, and a caller that changes the returned matrix must
    all be seen by the next lookup."""
    tree = _rig_tree()
    T = tree.lookup("base_link", "camera_optical_frame", 0)
    T[:3, 3] = 99.0  # the caller's copy
    np.testing.assert_allclose(tree.lookup("base_link", "camera_optical_frame", 0)[:3, 3], [2, 0, 1], atol=1e-12)
    T = tree.lookup("map", "base_link", 10 * SEC)  # one time-varying edge, at one of its own stamps
    T[:3, 3] = 99.0
    np.testing.assert_allclose(tree.lookup("map", "base_link", 10 * SEC)[:3, 3], [10, 0, 0], atol=1e-12)
    rev = tree.static_rev
    tree.add_xyzw("base_link", "camera_link", [2, 0, 1], [0, 0, 0, 1], static=True)  # same value again
    assert tree.static_rev == rev
    tree.add_xyzw("base_link", "camera_link", [3, 0, 1], [0, 0, 0, 1], static=True)  # moved camera
    np.testing.assert_allclose(tree.lookup("base_link", "camera_optical_frame", 0)[:3, 3], [3, 0, 1], atol=1e-12)
    # re-parenting camera_link onto a new, moving frame: the route now has a time-varying edge
    tree.add_xyzw("base_link", "mast", [0, 0, 0], [0, 0, 0, 1], stamp_ns=0)
    tree.add_xyzw("base_link", "mast", [0, 0, 4], [0, 0, 0, 1], stamp_ns=10 * SEC)
    tree.add_xyzw("mast", "camera_link", [3, 0, 1], [0, 0, 0, 1], static=True)
    assert tree.chain("base_link", "camera_optical_frame") == ["camera_optical_frame", "camera_link", "mast"]
    np.testing.assert_allclose(tree.lookup("base_link", "camera_optical_frame", 5 * SEC)[:3, 3], [3, 0, 3],
                               atol=1e-12)
