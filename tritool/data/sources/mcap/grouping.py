"""Camera images -> frames, while the log streams: which images belong together, and when a frame is due.

An image joins the pending group whose anchor (first image stamp) is closest to its stamp, within
`sync_tolerance_ns`, among the groups that have no image of its camera yet; otherwise it starts a new
group (groups stay sorted by anchor). A group is settled once the newest image stamp seen (the
watermark) is more than sync tolerance + lookahead past its anchor (no later image can join it any more),
and waited out once the watermark is more than `tf_wait_ns` past it (it goes even if its transforms have
not arrived). An image stamped at or before the last emitted frame is late: its frame is already written.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tritool.data.sources.mcap.messages import ImageMsg


@dataclass
class Group:
    anchor: int
    images: dict[str, ImageMsg] = field(default_factory=dict)  # image topic -> its image
    nbytes: int = 0

    @property
    def last(self) -> int:
        return max(i.stamp_ns for i in self.images.values())


class PendingFrames:
    def __init__(self, sync_tolerance_ns: int, lookahead_ns: int, tf_wait_ns: int, max_bytes: int):
        self.sync_tolerance_ns = sync_tolerance_ns
        self.lookahead_ns = lookahead_ns
        self.tf_wait_ns = tf_wait_ns
        self.max_bytes = max_bytes
        self.groups: list[Group] = []
        self.nbytes = 0
        self.watermark: int | None = None
        self.last_frame_ts: int | None = None  # timestamp of the last frame emitted
        self.max_images = 0  # the most images held at once (reported)

    def add(self, topic: str, img: ImageMsg) -> bool:
        """Hold `img` in its group; False (and not held) when it is late."""
        s = img.stamp_ns
        if self.last_frame_ts is not None and s <= self.last_frame_ts:
            return False  # its frame was already written (arrived later than lookahead_s)
        self.watermark = s if self.watermark is None else max(self.watermark, s)
        best = None
        for g in self.groups:
            d = abs(s - g.anchor)
            if topic not in g.images and d <= self.sync_tolerance_ns and (best is None or d < best[0]):
                best = (d, g)
        if best is None:
            g = Group(anchor=s)
            i = 0
            while i < len(self.groups) and self.groups[i].anchor <= s:
                i += 1
            self.groups.insert(i, g)
        else:
            g = best[1]
        g.images[topic] = img
        g.nbytes += len(img.data)
        self.nbytes += len(img.data)
        self.max_images = max(self.max_images, sum(len(p.images) for p in self.groups))
        return True

    def settled(self, g: Group) -> bool:
        return self.watermark is not None and self.watermark - g.anchor > self.sync_tolerance_ns + self.lookahead_ns

    def waited_out(self, g: Group) -> bool:
        return self.watermark is not None and self.watermark - g.anchor > self.tf_wait_ns

    def over_budget(self) -> bool:
        return self.nbytes > self.max_bytes

    def pop(self) -> Group:
        g = self.groups.pop(0)
        self.nbytes -= g.nbytes
        return g

    def clear(self) -> None:
        self.groups.clear()
        self.nbytes = 0
