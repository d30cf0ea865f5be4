"""Frames of a stored episode by step index, whatever the source (encoded MP4 or a clip of a source video).

Step i of an episode is frame i of its video clip for every camera: ingest guarantees it (encoded
streams have one frame per step; human clips have one step per frame).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline import video
from pipeline.errors import BadInput


def video_ref(episode: dict[str, Any], camera: str | None = None) -> dict[str, Any]:
    """The episode's video for ``camera`` (default: the first, i.e. the registry's primary camera)."""
    refs = episode["videos"] or []
    if not refs:
        raise BadInput(
            "no_video",
            f"episode {episode['episode_id']} of {episode['dataset_id']} has no video",
            episode.get("source_uri", ""),
            episode["episode_id"],
        )
    if camera is None:
        return refs[0]
    for r in refs:
        if r["camera"] == camera:
            return r
    raise BadInput(
        "missing_camera",
        f"episode {episode['episode_id']} has no camera '{camera}' (has {[r['camera'] for r in refs]})",
        episode.get("source_uri", ""),
        episode["episode_id"],
    )


def read_episode_frames(
    episode: dict[str, Any],
    indices: Sequence[int] | None = None,
    *,
    camera: str | None = None,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """uint8 [N, H, W, 3] RGB frames at the given step indices (all steps if None).

    The video may be a local file or an object-store URI (decoded from the node's cache); a video that
    cannot be fetched raises StorageError, one that does not decode BadInput."""
    ref = video_ref(episode, camera)
    out = video.read_frames(
        ref["uri"],
        list(indices) if indices is not None else None,
        start_s=ref["start_s"],
        end_s=ref["end_s"],
        size=size,
    )
    want = len(indices) if indices is not None else ref["num_frames"]
    if len(out.frames) != want:
        raise BadInput(
            "frame_count_mismatch",
            f"{ref['uri']}: decoded {len(out.frames)} frames, expected {want}",
            ref["uri"],
            episode["episode_id"],
        )
    return out.frames
