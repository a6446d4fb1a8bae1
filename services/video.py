"""Video files: reading an experiment's frames with their times, and writing synthetic ones.

Frames are decoded by OpenCV's bundled FFmpeg, one at a time, so memory stays flat in the
video's length. Each frame's time is its presentation timestamp in the container, read as
``CAP_PROP_POS_MSEC`` after the frame is decoded (FFmpeg's best-effort timestamp, in
presentation order even with B-frames), so a variable-frame-rate phone video comes out with
its real times. Times are counted from the first frame: ``t_s = 0`` there, which is what a
camera's ``offset_s`` refers to (SPEC §5).

Only where the container has no timestamp does a time come from elsewhere:

- a raw elementary stream (MJPEG, MPEG-4 Part 2, H.264/HEVC Annex B, Y4M) has none at all,
  so every time is ``index / fps`` with the rate the stream declares (FFmpeg assumes 25 fps
  where it declares none); ``timestamps_source`` is then ``"frame-rate"``, as it is for a
  container none of whose frames after the first has a timestamp;
- a frame of a container whose timestamp is missing or does not come after the previous
  frame's (MPEG-PS leaves the last frame without one; some muxers repeat a timestamp) is
  placed between its neighbours' timestamps in proportion to its index (or, at the end and
  past ``MAX_UNTIMED_RUN`` such frames in a row, one mean frame interval apart);
  ``untimed_frames`` counts them.

A file is refused with :class:`VideoError`, naming the file and the reason, when it is not a
video, when it decodes fewer than 2 frames, when it is truncated (fewer frames decode than the
container's own frame count; MP4/MOV and AVI store one, other containers only an estimate from
duration × rate that a variable frame rate makes wrong, so there nothing is claimed and
nothing checked), and when its frames are not the camera's ``image_size``.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

# FFmpeg's and OpenCV's own log lines would reach the terminal beside helixlab's one-line
# refusals, which give their reasons; set before the first capture opens the backend
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

TimestampsSource = Literal["container", "frame-rate"]

# leading bytes of streams that carry no timestamps: JPEG SOI (MJPEG), YUV4MPEG2, and MPEG
# start codes (MPEG-1/2/4 video, H.264/HEVC Annex B); an MPEG program stream also begins with
# a start code but is a container, with timestamps in its pack headers (code 0xBA)
_RAW_PREFIXES = (b"\xff\xd8\xff", b"YUV4MPEG2")
_START_CODES = (b"\x00\x00\x01", b"\x00\x00\x00\x01")
_PROGRAM_STREAM_PACK = 0xBA
#: longest run of frames without a usable timestamp held back to be placed between neighbours
MAX_UNTIMED_RUN = 4
# ISO-BMFF/QuickTime top-level boxes one of which opens such a file
_ISO_FIRST_BOXES = {b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip", b"pnot"}


class VideoError(ValueError):
    """A file that cannot serve as an experiment's video; the message names the file and why."""


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`probe_video` learnt by decoding a whole video.

    Parameters
    ----------
    path : Path
        The file.
    frame_count : int
        Frames decoded (at least 2).
    width, height : int
        Frame size, pixels.
    fps : float
        Mean frame rate, 1/s: ``(frame_count − 1)`` intervals over the first-to-last frame
        span for container times; the stream's declared rate for ``"frame-rate"`` times.
    duration_s : float
        ``frame_count / fps``: the last frame's time plus one mean frame interval, s.
    timestamps_source : {"container", "frame-rate"}
        Where the frame times come from (module docstring).
    untimed_frames : int
        Frames of a container-timed video whose own timestamp was missing or not after the
        previous one, and whose time was therefore placed between their neighbours'.
    """

    path: Path
    frame_count: int
    width: int
    height: int
    fps: float
    duration_s: float
    timestamps_source: TimestampsSource
    untimed_frames: int = 0


@dataclass(frozen=True, eq=False)
class VideoFrame:
    """One decoded frame.

    Parameters
    ----------
    index : int
        Position in presentation order, from 0.
    t_s : float
        Time since the first frame, s (module docstring).
    image : (height, width, 3) uint8
        BGR pixels.
    """

    index: int
    t_s: float
    image: np.ndarray


def probe_video(path: Path, expected_size: Sequence[int] | None = None) -> VideoInfo:
    """Decode a whole video once, check it, and describe it.

    Every frame is decoded (converted to BGR only for the first): neither truncation nor the
    true frame count and rate of a variable-frame-rate video can be known otherwise.

    Parameters
    ----------
    path : Path
        The video file.
    expected_size : (2,) int, optional
        The camera's ``image_size``, [width, height] px, that the frames must have.

    Returns
    -------
    info : VideoInfo

    Raises
    ------
    VideoError
        Not a video, fewer than 2 decodable frames, truncated, or the wrong frame size.
    """
    decoder = _Decoder(Path(path), expected_size, images=False)
    for _ in decoder:
        pass
    return _info(decoder)


def _info(decoder: _Decoder) -> VideoInfo:
    """What a finished pass of ``decoder`` found."""
    return VideoInfo(
        path=decoder.path,
        frame_count=decoder.count,
        width=decoder.size[0],
        height=decoder.size[1],
        fps=decoder.fps,
        duration_s=decoder.count / decoder.fps,
        timestamps_source=decoder.source,
        untimed_frames=decoder.untimed_frames,
    )


def check_start(path: Path, expected_size: Sequence[int] | None = None) -> None:
    """Check the start of a video only: it opens, two frames decode, the size is the camera's.

    What an upload's probe needs before its job is queued, at the cost of two frames whatever
    the video's length; the ``ingest`` stage decodes it whole (truncation shows only at the end).

    Raises
    ------
    VideoError
        Not a video, fewer than 2 decodable frames, or the wrong frame size.
    """
    frames = iter(_Decoder(Path(path), expected_size, images=False))
    try:
        for _ in range(2):
            next(frames)
    except StopIteration:  # the decoder raises its own reason at the end of a short video
        pass
    finally:
        frames.close()


def frame_count_hint(path: Path) -> int | None:
    """The frame count the container declares (for progress), without decoding; None if none."""
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    try:
        count = capture.get(cv2.CAP_PROP_FRAME_COUNT) if capture.isOpened() else 0
    finally:
        capture.release()
    return int(count) if math.isfinite(count) and count > 0 else None


def read_frames(
    path: Path, expected_size: Sequence[int] | None = None, *, described: list | None = None
) -> Iterator[VideoFrame]:
    """Yield a video's frames with their times, one at a time.

    ``described``, a list, receives the :class:`VideoInfo` of the video once its last frame is
    read (a tracker reading the frames needs no separate probe for it).

    The checks of :func:`probe_video` are made as the frames come: a file that is not a video
    or has the wrong size raises before the first frame; one that is truncated or has fewer
    than 2 frames raises after its last decodable frame.

    Parameters
    ----------
    path : Path
        The video file.
    expected_size : (2,) int, optional
        The camera's ``image_size``, [width, height] px.

    Yields
    ------
    frame : VideoFrame

    Raises
    ------
    VideoError
        As :func:`probe_video`.
    """
    decoder = _Decoder(Path(path), expected_size, images=True)
    for index, t_s, image in decoder:
        yield VideoFrame(index, t_s, image)
    if described is not None:
        described.append(_info(decoder))


class _Decoder:
    """One pass over a video: frames with their times, then the end-of-video checks.

    With ``images`` False only the first frame is converted to BGR (``grab`` without
    ``retrieve`` after it), so probing costs the decoding alone. After a full pass ``count``,
    ``size``, ``fps``, ``source`` and ``untimed_frames`` describe the video.
    """

    def __init__(self, path: Path, expected_size: Sequence[int] | None, *, images: bool):
        self.path = path
        self.expected_size = None if expected_size is None else tuple(int(v) for v in expected_size)
        self.images = images
        self.count = 0
        self.size = (0, 0)
        self.fps = math.nan
        self.source: TimestampsSource = "container"
        self.untimed_frames = 0

    def __iter__(self) -> Iterator[tuple[int, float, np.ndarray | None]]:
        path = self.path
        head = _head(path)
        capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        try:
            if not capture.isOpened():
                raise VideoError(f"{path}: {_unopenable_reason(path, head)}")
            claimed = _claimed_count(head, capture.get(cv2.CAP_PROP_FRAME_COUNT))
            declared_fps = capture.get(cv2.CAP_PROP_FPS)
            if not (math.isfinite(declared_fps) and declared_fps > 0):
                declared_fps = 25.0  # FFmpeg's own assumption for a stream that declares none
            timeline = _Timeline(declared_fps, raw=_is_raw_stream(head))
            first_shape: tuple[int, ...] | None = None
            while True:
                if self.images or first_shape is None:
                    ok, image = capture.read()
                else:
                    ok, image = capture.grab(), None
                if not ok:
                    break
                if image is not None:
                    if first_shape is None:
                        first_shape = image.shape
                        self.size = image.shape[1], image.shape[0]
                        self._check_size()
                    elif image.shape != first_shape:
                        raise VideoError(
                            f"{path}: frame {self.count} is {_wh(image.shape)} px, "
                            f"the first frame {_wh(first_shape)} px"
                        )
                self.count += 1
                yield from timeline.add(capture.get(cv2.CAP_PROP_POS_MSEC), image)
            yield from timeline.close()
        finally:
            capture.release()
        if claimed is not None and self.count < claimed:
            raise VideoError(
                f"{path}: truncated: read {self.count} of the {claimed} frames the container lists"
            )
        if self.count == 0:
            raise VideoError(f"{path}: not a video: it opens but no frame decodes")
        if self.count < 2:
            raise VideoError(f"{path}: only 1 frame decodes, at least 2 are needed")
        self.source, self.untimed_frames = timeline.source, timeline.untimed
        self.fps = declared_fps if self.source == "frame-rate" else (self.count - 1) / timeline.t_s

    def _check_size(self) -> None:
        if self.expected_size is not None and self.size != self.expected_size:
            width, height = self.expected_size
            raise VideoError(
                f"{self.path}: frames are {self.size[0]}×{self.size[1]} px, "
                f"the camera's image_size is {width}×{height} px"
            )


class _Timeline:
    """Frame times, in order, from the container's timestamps (module docstring).

    A frame whose timestamp is missing or not after the last one waits until the next frame
    with a usable timestamp, and is then placed between the two in proportion to its index;
    at most ``MAX_UNTIMED_RUN`` frames wait, so memory stays bounded, and a longer run (or one
    at the end) is placed at the mean frame interval so far.
    """

    def __init__(self, declared_fps: float, *, raw: bool) -> None:
        self.declared_fps = declared_fps
        self.source: TimestampsSource = "frame-rate" if raw else "container"
        self.untimed = 0
        self.t_s = 0.0  # the last time given out, s
        self._count = 0
        self._first_ms = 0.0
        self._anchor = 0  # index of the frame the last time was given to
        self._timed = 0  # index of the last frame timed by its own timestamp
        self._waiting: list[tuple[int, np.ndarray | None]] = []

    def add(self, pos_ms: float, image: np.ndarray | None) -> list[tuple[int, float, object]]:
        index = self._count
        self._count += 1
        if self.source == "frame-rate":
            self.t_s = index / self.declared_fps
            return [(index, self.t_s, image)]
        if index == 0:
            self._first_ms = pos_ms
            return [(0, 0.0, image)]
        t_s = (pos_ms - self._first_ms) / 1000.0
        # OpenCV reports a missing timestamp as 0, which never comes after the first frame's
        if not (math.isfinite(t_s) and t_s > self.t_s):
            self.untimed += 1
            self._waiting.append((index, image))
            return self._place_waiting() if len(self._waiting) > MAX_UNTIMED_RUN else []
        span = index - self._anchor
        ready = [
            (k, self.t_s + (t_s - self.t_s) * (k - self._anchor) / span, waiting)
            for k, waiting in self._waiting
        ]
        ready.append((index, t_s, image))
        self._waiting.clear()
        self.t_s, self._anchor, self._timed = t_s, index, index
        return ready

    def close(self) -> list[tuple[int, float, object]]:
        if self.source == "container" and self._timed == 0 and self._count > 1:
            # not one frame after the first had a timestamp: every time is the rate's
            self.source, self.untimed = "frame-rate", 0
        return self._place_waiting()

    def _place_waiting(self) -> list[tuple[int, float, object]]:
        # the mean interval so far: frame 0 is at t = 0
        interval_s = self.t_s / self._anchor if self._anchor else 1.0 / self.declared_fps
        ready = [
            (k, self.t_s + (k - self._anchor) * interval_s, waiting) for k, waiting in self._waiting
        ]
        self._waiting.clear()
        if ready:
            self._anchor, self.t_s = ready[-1][0], ready[-1][1]
        return ready


def _wh(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}×{shape[0]}"


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(16)
    except FileNotFoundError:
        raise VideoError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise VideoError(f"{path}: a directory, not a video") from None
    except OSError as e:
        raise VideoError(f"{path}: cannot be read: {e.strerror}") from None


def _is_raw_stream(head: bytes) -> bool:
    if head.startswith(_RAW_PREFIXES):
        return True
    for code in _START_CODES:
        if head.startswith(code) and len(head) > len(code):
            return head[len(code)] != _PROGRAM_STREAM_PACK
    return False


def _is_iso_media(head: bytes) -> bool:
    return head[4:8] in _ISO_FIRST_BOXES


def _is_avi(head: bytes) -> bool:
    return head[:4] == b"RIFF" and head[8:12] == b"AVI "


def _claimed_count(head: bytes, reported: float) -> int | None:
    """The frame count the container stores, or None where OpenCV's figure is an estimate."""
    if not (_is_iso_media(head) or _is_avi(head)):
        return None
    if not (math.isfinite(reported) and reported > 0):
        return None
    return round(reported)


def _unopenable_reason(path: Path, head: bytes) -> str:
    if not head:
        return "not a video: the file is empty"
    if _is_iso_media(head):
        boxes = _top_level_boxes(path)
        if b"moov" not in boxes:
            return (
                "truncated: read 0 frames; the MP4 has no 'moov' box (its index of frames), "
                "as when a recording is cut off before it is finalised"
            )
    return "not a video: FFmpeg finds no video stream it can decode"


def _top_level_boxes(path: Path) -> list[bytes]:
    """The types of an ISO-BMFF file's top-level boxes, up to the first that is cut off."""
    types = []
    size_total = path.stat().st_size
    with open(path, "rb") as f:
        offset = 0
        while offset + 8 <= size_total:
            f.seek(offset)
            size, kind = struct.unpack(">I4s", f.read(8))
            if size == 1:
                (size,) = struct.unpack(">Q", f.read(8))
            elif size == 0:
                size = size_total - offset
            if size < 8 or offset + size > size_total:
                break
            types.append(kind)
            offset += size
    return types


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
