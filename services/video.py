"""Video files: writing the synthetic renderer's frames (reading comes with ingest)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np


def write_video(path: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Encode BGR ``uint8`` frames of one size as an MP4 (MPEG-4 Part 2, OpenCV's FFmpeg).

    Frames are written as they come, so memory stays flat in the video's length.

    Returns
    -------
    count : int
        Frames written.
    """
    path = Path(path)
    writer = None
    count = 0
    try:
        for frame in frames:
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                raise ValueError(f"frames must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
            if writer is None:
                height, width = frame.shape[:2]
                writer = cv2.VideoWriter(
                    str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height)
                )
                if not writer.isOpened():
                    raise OSError(f"cannot open {path} for writing an MP4 video")
            writer.write(frame)
            count += 1
    finally:
        if writer is not None:
            writer.release()
    if count == 0:
        raise ValueError("no frames to write")
    return count
