"""A transform tree (ROS tf2 semantics) for log adapters: static and time-varying edges, slerp in between.

An edge `parent <- child` holds `T_parent_child` (maps child-frame points into the parent frame), which
is what ROS `geometry_msgs/TransformStamped` (header.frame_id = parent, child_frame_id = child) and
Foxglove `FrameTransform` (parent_frame_id, child_frame_id) carry: translation = the child's origin in
the parent frame, rotation = quaternion **x, y, z, w** (converted with `T_from_quat_xyzw`, never by
position). Every frame has at most one parent; a new parent replaces the old edge (as tf2 does). An edge keeps
the kind (static / time-varying) it was first seen with.

`lookup(target, source, t_ns)` returns `T_target_source` through the common ancestor. A time-varying edge
is interpolated between the two stamps around `t_ns` (slerp on rotation, linear on translation via
`tritool.geometry.se3.interpolate_T`); outside its stamps it is only used when the nearest stamp is within
`tolerance_ns` (tf2 never extrapolates; the tolerance covers a log's first/last image). `prune()` keeps
the history bounded on long logs.

Ingest asks the same few questions for every image (vehicle <- camera, world <- vehicle), so the route
between two frames is kept until the tree's shape changes, and the transform of an all-static route
until one of its static edges changes value.
"""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass, field

import numpy as np

from tritool.geometry.se3 import T_from_quat_xyzw, interpolate_T, invert_T


class TfLookupError(Exception):
    """A lookup that cannot be answered (frames not connected, or no transform at that time)."""


@dataclass
class _Route:
    """Edges between two frames: child frames upwards from the source and from the target to their
    common ancestor; T is the cached transform when every edge is static (valid for static_rev)."""

    up_source: list[str]
    up_target: list[str]
    static: bool
    T: np.ndarray | None = None
    static_rev: int = -1


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    mats: list[np.ndarray] = field(default_factory=list)


def transform_from_xyzw(translation_xyz, rotation_xyzw) -> np.ndarray:
    """T from a translation (x, y, z) and a quaternion in **x, y, z, w** order (ROS/Foxglove)."""
    return T_from_quat_xyzw(rotation_xyzw, translation_xyz)


class TfTree:
    def __init__(self, tolerance_ns: int = 0):
        self.tolerance_ns = int(tolerance_ns)
        self._edges: dict[str, _Edge] = {}
        self.version = 0  # bumped whenever the tree's shape changes (new edge, new parent)
        self.static_rev = 0  # bumped whenever a static edge gets a different value
        self.reparented = 0
        self._frames_cache: tuple[int, set[str]] | None = None
        self._routes: dict[tuple[str, str], _Route | None] = {}
        self._routes_version = 0

    # ------------------------------------------------------------------------------------ building
    def add(self, parent: str, child: str, T_parent_child: np.ndarray, stamp_ns: int = 0, static: bool = False):
        if not parent or not child:
            raise ValueError(f"transform needs both frame ids (parent={parent!r}, child={child!r})")
        if parent == child:
            raise ValueError(f"transform from frame {child!r} to itself")
        T = np.asarray(T_parent_child, dtype=np.float64)
        e = self._edges.get(child)
        if e is None or e.parent != parent:
            if e is not None:
                self.reparented += 1
            if self._creates_cycle(parent, child):
                raise ValueError(f"transform {parent!r} <- {child!r} would make a cycle in the TF tree")
            e = self._edges[child] = _Edge(parent, static)
            self.version += 1
        # As in tf2, an edge keeps the kind it was first seen with: a static edge published again on
        # /tf stays static (latest value), a time-varying one published on /tf_static gains a sample.
        if e.static:
            if not (e.mats and np.array_equal(e.mats[0], T)):
                self.static_rev += 1
            e.stamps, e.mats = [int(stamp_ns)], [T]
            return
        i = bisect_left(e.stamps, int(stamp_ns))
        if i < len(e.stamps) and e.stamps[i] == stamp_ns:
            e.mats[i] = T  # same stamp again: the newer message wins
        else:
            e.stamps.insert(i, int(stamp_ns))
            e.mats.insert(i, T)

    def add_xyzw(self, parent, child, translation_xyz, rotation_xyzw, stamp_ns=0, static=False):
        self.add(parent, child, transform_from_xyzw(translation_xyz, rotation_xyzw), stamp_ns, static)

    def _creates_cycle(self, parent: str, child: str) -> bool:
        f, seen = parent, set()
        while f in self._edges and f not in seen:
            if f == child:
                return True
            seen.add(f)
            f = self._edges[f].parent
        return f == child

    def prune(self, before_ns: int) -> None:
        """Forget time-varying samples older than `before_ns`, keeping the last one before it."""
        for e in self._edges.values():
            if not e.static and len(e.stamps) > 2:
                i = bisect_left(e.stamps, int(before_ns)) - 1
                if i > 0:
                    del e.stamps[:i]
                    del e.mats[:i]

    # ------------------------------------------------------------------------------------- queries
    def frames(self) -> set[str]:
        return set(self._frames())

    def _frames(self) -> set[str]:
        """Every frame id (cached until the tree's shape changes; callers must not modify it)."""
        if self._frames_cache is None or self._frames_cache[0] != self.version:
            self._frames_cache = (self.version, set(self._edges) | {e.parent for e in self._edges.values()})
        return self._frames_cache[1]

    def has_frame(self, frame: str) -> bool:
        return frame in self._frames()

    def parent(self, frame: str) -> str | None:
        e = self._edges.get(frame)
        return None if e is None else e.parent

    def ancestors(self, frame: str) -> list[str]:
        """The frames above `frame`, its parent first, up to its tree's root ([] for a root or unknown frame)."""
        return self._path_to_root(frame)[1:]

    def _path_to_root(self, frame: str) -> list[str]:
        path = [frame]
        while path[-1] in self._edges:
            path.append(self._edges[path[-1]].parent)
            if len(path) > len(self._edges) + 1:  # cannot happen (add() refuses cycles); be safe
                raise TfLookupError(f"cycle in the TF tree above {frame!r}")
        return path

    def _route(self, target: str, source: str) -> _Route | None:
        """The edges between two frames (None when not connected), cached until the tree's shape changes."""
        if self._routes_version != self.version:
            self._routes.clear()
            self._routes_version = self.version
        key = (target, source)
        if key in self._routes:
            return self._routes[key]
        up_s, up_t = self._path_to_root(source), self._path_to_root(target)
        common = set(up_t)
        anc = next((f for f in up_s if f in common), None)
        route = None
        if anc is not None:
            up_s, up_t = up_s[: up_s.index(anc)], up_t[: up_t.index(anc)]
            route = _Route(up_s, up_t, all(self._edges[c].static for c in up_s + up_t))
        self._routes[key] = route
        return route

    def chain(self, target: str, source: str) -> list[str] | None:
        """Child frames of the edges between target and source (None when not connected)."""
        if target == source:
            return []
        route = self._route(target, source)
        return None if route is None else route.up_source + route.up_target

    def connected(self, a: str, b: str) -> bool:
        return self.chain(a, b) is not None

    def dynamic_edges(self, target: str, source: str) -> list[str]:
        return [c for c in (self.chain(target, source) or []) if not self._edges[c].static]

    def latest_stamp(self, child: str) -> int | None:
        e = self._edges.get(child)
        return None if e is None or not e.stamps else e.stamps[-1]

    def covers(self, target: str, source: str, t_ns: int) -> bool:
        """True when every time-varying edge between the frames has a sample at or after t_ns."""
        return all(self._edges[c].stamps[-1] >= t_ns for c in self.dynamic_edges(target, source))

    def edge_at(self, child: str, t_ns: int) -> np.ndarray:
        e = self._edges[child]
        if e.static:
            return e.mats[0]
        st = e.stamps
        i = bisect_left(st, int(t_ns))
        if i < len(st) and st[i] == t_ns:
            return e.mats[i]
        if 0 < i < len(st):
            alpha = (t_ns - st[i - 1]) / (st[i] - st[i - 1])
            return interpolate_T(e.mats[i - 1], e.mats[i], alpha)
        j = 0 if i == 0 else len(st) - 1
        if abs(int(t_ns) - st[j]) <= self.tolerance_ns:
            return e.mats[j]
        raise TfLookupError(
            f"no transform {e.parent!r} <- {child!r} at t={t_ns} ns: it has samples from {st[0]} to {st[-1]} "
            f"(off by {abs(int(t_ns) - st[j]) / 1e6:.1f} ms; tolerance {self.tolerance_ns / 1e6:g} ms)"
        )

    def lookup(self, target: str, source: str, t_ns: int) -> np.ndarray:
        """T_target_source at time t_ns (maps source-frame points into the target frame)."""
        if target == source:
            return np.eye(4)
        known = self._frames()
        for f in (target, source):
            if f not in known:
                raise TfLookupError(f"frame {f!r} is not in the TF tree (frames: {sorted(self.frames())})")
        route = self._route(target, source)
        if route is None:
            raise TfLookupError(
                f"frames {target!r} and {source!r} are not connected in the TF tree "
                f"(roots {self._path_to_root(target)[-1]!r} and {self._path_to_root(source)[-1]!r})"
            )
        if route.static and route.T is not None and route.static_rev == self.static_rev:
            return route.T.copy()  # a copy: callers keep (and may change) what they get
        T = self._compose(route.up_source, t_ns)
        if route.up_target:  # else the target is the common ancestor (e.g. vehicle <- camera, world <- vehicle)
            T = invert_T(self._compose(route.up_target, t_ns)) @ T
        elif len(route.up_source) == 1:
            T = T.copy()  # the edge's own matrix: callers keep (and may change) what they get
        if route.static:
            route.T, route.static_rev = T, self.static_rev
            return T.copy()
        return T

    def _compose(self, children_upwards: list[str], t_ns: int) -> np.ndarray:
        """T_ancestor_frame for the path frame -> ... -> ancestor (children listed from the frame up)."""
        if not children_upwards:
            return np.eye(4)
        T = self.edge_at(children_upwards[0], t_ns)
        for c in children_upwards[1:]:
            T = self.edge_at(c, t_ns) @ T
        return T
