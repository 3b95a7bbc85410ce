"""Which MCAP topic is which camera, and which calibration topic goes with it.

Every image topic is a camera named after its topic without the trailing `image*` / `compressed` / `raw` /
`rect` parts (`/CAM_FRONT/image_rect_compressed` -> `CAM_FRONT`), made unique by prefixing the topic's
other parts; each image topic takes the calibration topic sharing the longest topic prefix (unique best
only). Topics with `depth` in a part are depth images, not cameras; nor are image topics whose channel
metadata names the topic they were derived from (DERIVED_FROM_KEY: eval-recon's reconstructions and error
maps beside the originals).
"""

from __future__ import annotations

import functools
from collections import Counter

_IMAGE_SUFFIX_PARTS = {"compressed", "raw", "rect", "image"}


def _parts(topic: str) -> list[str]:
    return [p for p in topic.split("/") if p]


def _image_namespace(topic: str) -> list[str]:
    parts = _parts(topic)
    while len(parts) > 1 and (parts[-1].startswith("image") or parts[-1] in _IMAGE_SUFFIX_PARTS):
        parts = parts[:-1]
    return parts


def _calib_namespace(topic: str) -> list[str]:
    parts = _parts(topic)
    if len(parts) > 1:
        parts = parts[:-1]  # camera_info, calibration, camera_calibration, ...
    return parts


# Channel metadata key of an image topic made from another one (value: that topic), e.g. a reconstruction.
DERIVED_FROM_KEY = "tritool.derived_from"


def derived_from(channel_metadata) -> str | None:
    """The source topic a derived image channel names in its metadata, else None."""
    return (channel_metadata or {}).get(DERIVED_FROM_KEY) or None


def is_depth_topic(topic: str) -> bool:
    return any("depth" in p.lower() for p in _parts(topic))


def camera_names_for(topics: list[str]) -> dict[str, str]:
    """Image topic -> camera name: the topic without trailing image*/compressed parts, made unique."""
    return dict(_camera_names_for(tuple(topics)))


@functools.lru_cache(maxsize=256)  # every file of a recording has the same topics
def _camera_names_for(topics: tuple[str, ...]) -> dict[str, str]:
    names = {t: (_image_namespace(t) or [t])[-1] for t in topics}
    counts = Counter(names.values())
    for t in topics:
        if counts[names[t]] > 1:
            names[t] = "_".join(_image_namespace(t)) or t
    counts = Counter(names.values())
    for t in topics:
        if counts[names[t]] > 1:
            names[t] = "_".join(_parts(t)) or t
    return names


def pair_calibrations(image_topics: list[str], calib_topics: list[str]) -> dict[str, str]:
    """Image topic -> calibration topic by the longest shared topic prefix (unique best only)."""
    return dict(_pair_calibrations(tuple(image_topics), tuple(calib_topics)))


@functools.lru_cache(maxsize=256)
def _pair_calibrations(image_topics: tuple[str, ...], calib_topics: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for it in image_topics:
        ns = _image_namespace(it)
        scored = []
        for ct in calib_topics:
            cns = _calib_namespace(ct)
            n = 0
            while n < min(len(ns), len(cns)) and ns[n] == cns[n]:
                n += 1
            if n > 0:
                scored.append((n, ct))
        if scored:
            best = max(s for s, _ in scored)
            top = [ct for s, ct in scored if s == best]
            if len(top) == 1:
                out[it] = top[0]
    return out

