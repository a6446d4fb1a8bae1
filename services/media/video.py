"""Video files: reading an experiment's frames with their times, and writing synthetic ones.

Frames are decoded by OpenCV's bundled FFmpeg, one at a time, so memory stays flat in the
video's length. Each frame's time is its presentation timestamp in the container, read as
``CAP_PROP_POS_MSEC`` after the frame is decoded (FFmpeg's best-effort timestamp, in
presentation order even with B-frames), so a variable-frame-rate phone video comes out with
its real times. Times are counted from the first frame: ``t_s = 0`` there, which is what a
camera's ``offset_s`` refers to (docs/rig-and-metadata.md).

Only where the container has no timestamp does a time come from elsewhere:

- a raw elementary stream (MJPEG, MPEG-4 Part 2, H.264/HEVC Annex B, Y4M) has none at all,
  so every time is ``index / fps`` with the rate the stream itself states: Y4M's header, or
  an H.264 stream's sequence parameter set (its VUI timing information, which FFmpeg's raw
  reader ignores for a 25 fps guess). A raw stream that states no rate (MJPEG, H.264 without
  timing information, HEVC and MPEG-4 Part 2, whose headers are not read here) is refused,
  asking for a container: a guessed rate would give wrong times, and velocities, that still
  pass every quality gate. ``timestamps_source`` is then ``"frame-rate"``, as it is for a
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

A file that starts with MCAP's magic bytes is one camera's topic of a recording
(``services.media.recording``): its frames are its JPEG (or PNG) images, their times the recording's
log times, and the same checks hold (the size, at least 2 frames, times that increase).

A video may cost only so much (:class:`VideoLimits`, which whoever holds the settings passes
down; the settings' defaults otherwise): a frame of more pixels
than ``HELIXLAB_MAX_FRAME_PIXELS`` is refused from what the headers declare (Y4M, MJPEG, AVI,
MP4/MOV: :func:`declared_frame_size`) before FFmpeg opens the file, and from FFmpeg's figure
before the first frame is decoded; a video of more frames than ``HELIXLAB_MAX_VIDEO_FRAMES``
from its container's frame count where it lists one, otherwise once one frame too many decodes.
"""

from __future__ import annotations

import math
import os
import re
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Literal

import numpy as np

from pipeline.lazy import lazy
from services.media import recording
from services.settings import MAX_FRAME_PIXELS, MAX_VIDEO_FRAMES

if TYPE_CHECKING:
    from services.settings import Settings


def _quiet(cv2: ModuleType) -> None:
    """OpenCV's own log level, set as the module is first used (importing it would cost an
    idle server tens of MB)."""
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


cv2 = lazy("cv2", configure=_quiet)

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
    """A file that cannot serve as an experiment's video; the message names the file and why.

    ``reason`` is the why alone, for messages about a file whose path is not the reader's
    (a blob in the store): the uploader knows it by the camera's name.
    """

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = path, reason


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


def quiet_decoders() -> None:
    """Keep FFmpeg's own log lines off the terminal, beside helixlab's one-line refusals that
    give their reasons (OpenCV's are quieted as cv2 is first used, :func:`_quiet`).

    For the process's entry (the API's, a worker's, a command's) to call before its first
    video opens: FFmpeg's level is read when the first capture opens the backend.
    """
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


@dataclass(frozen=True)
class VideoLimits:
    """What one video may cost to decode; the settings' defaults unless given.

    Parameters
    ----------
    max_frames : int
        Frames a video may have (``HELIXLAB_MAX_VIDEO_FRAMES``).
    max_frame_pixels : int
        Width × height of a frame (``HELIXLAB_MAX_FRAME_PIXELS``).
    """

    max_frames: int = MAX_VIDEO_FRAMES
    max_frame_pixels: int = MAX_FRAME_PIXELS

    @classmethod
    def of(cls, settings: Settings) -> VideoLimits:
        """The limits ``settings`` name."""
        return cls(settings.max_video_frames, settings.max_frame_pixels)

    def check_pixels(self, path: Path, width: int, height: int, source: str) -> None:
        """VideoError unless a ``width`` × ``height`` px frame is allowed; ``source`` says who
        claims that size."""
        if width * height > self.max_frame_pixels:
            raise VideoError(
                path,
                f"frames of {width}×{height} px ({source}) are more than the "
                f"{self.max_frame_pixels} pixels a frame may have (HELIXLAB_MAX_FRAME_PIXELS)",
            )

    def check_frames(self, path: Path, count: int, what: str) -> None:
        """VideoError if ``count`` frames are more than allowed; ``what`` says how many came."""
        if count > self.max_frames:
            raise VideoError(
                path,
                f"{what}, more than the {self.max_frames} frames a video may have "
                "(HELIXLAB_MAX_VIDEO_FRAMES)",
            )


@dataclass(frozen=True)
class VideoFile:
    """A video a stage reads: its file, and the limits it is decoded under."""

    path: Path
    limits: VideoLimits = VideoLimits()

    def __fspath__(self) -> str:
        return str(self.path)


def probe_video(
    path: Path, expected_size: Sequence[int] | None = None, *, limits: VideoLimits | None = None
) -> VideoInfo:
    """Decode a whole video once, check it, and describe it.

    Every frame is decoded (converted to BGR only for the first): neither truncation nor the
    true frame count and rate of a variable-frame-rate video can be known otherwise.

    Parameters
    ----------
    path : Path
        The video file.
    expected_size : (2,) int, optional
        The camera's ``image_size``, [width, height] px, that the frames must have.
    limits : VideoLimits, optional
        What the video may cost; the settings' defaults when left out.

    Returns
    -------
    info : VideoInfo

    Raises
    ------
    VideoError
        Not a video, fewer than 2 decodable frames, truncated, or the wrong frame size.
    """
    return _passed(_Decoder(Path(path), expected_size, images=False, limits=limits))


def scan_video(
    path: Path, expected_size: Sequence[int] | None = None, *, limits: VideoLimits | None = None
) -> VideoInfo:
    """Describe a whole video from its container: its first frame decoded, every other frame
    counted and timed from its packet (:func:`probe_video` decodes them all).

    Some 20 times cheaper than decoding: the ingest stage's description of a job's videos,
    whose frames the track stage decodes next, with :func:`read_frames`' checks. Truncation,
    the frame count and a variable rate are known from the packets; what only decoding can
    find (a frame that does not decode, or decodes to another size) is found there.

    Parameters
    ----------
    path, expected_size, limits
        As :func:`probe_video`.

    Returns
    -------
    info : VideoInfo

    Raises
    ------
    VideoError
        Not a video, fewer than 2 frames, truncated, or a first frame of the wrong size.
    """
    try:
        return _passed(
            _Decoder(Path(path), expected_size, images=False, limits=limits, packets=True)
        )
    except _NoRawMode:  # a backend that cannot hand packets over undecoded
        return probe_video(path, expected_size, limits=limits)


def _passed(decoder: _Decoder) -> VideoInfo:
    """What one whole pass of ``decoder`` found."""
    for _ in decoder:
        pass
    return _info(decoder)


class _NoRawMode(Exception):
    """FFmpeg's raw mode (packets, not frames) is not available for a file."""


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


def check_start(
    path: Path, expected_size: Sequence[int] | None = None, *, limits: VideoLimits | None = None
) -> None:
    """Check the start of a video only: it opens, two frames decode, the size is the camera's.

    What an upload's probe needs before its job is queued, at the cost of two frames whatever
    the video's length; the ``ingest`` stage decodes it whole (truncation shows only at the end).

    Raises
    ------
    VideoError
        Not a video, fewer than 2 decodable frames, or the wrong frame size.
    """
    frames = iter(_Decoder(Path(path), expected_size, images=False, limits=limits))
    try:
        for _ in range(2):
            next(frames)
    except StopIteration:  # the decoder raises its own reason at the end of a short video
        pass
    finally:
        frames.close()


def frame_count_hint(path: Path) -> int | None:
    """The frame count the container declares (for progress), without decoding; None if none."""
    if recording.is_mcap(path):
        return recording.frame_count(path)
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    try:
        count = capture.get(cv2.CAP_PROP_FRAME_COUNT) if capture.isOpened() else 0
    finally:
        capture.release()
    return int(count) if math.isfinite(count) and count > 0 else None


def read_frames(
    path: Path,
    expected_size: Sequence[int] | None = None,
    *,
    described: list | None = None,
    limits: VideoLimits | None = None,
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
    limits : VideoLimits, optional
        What the video may cost; the settings' defaults when left out.

    Yields
    ------
    frame : VideoFrame

    Raises
    ------
    VideoError
        As :func:`probe_video`.
    """
    decoder = _Decoder(Path(path), expected_size, images=True, limits=limits)
    for index, t_s, image in decoder:
        yield VideoFrame(index, t_s, image)
    if described is not None:
        described.append(_info(decoder))


class _Decoder:
    """One pass over a video: frames with their times, then the end-of-video checks.

    With ``images`` False only the first frame is converted to BGR (``grab`` without
    ``retrieve`` after it), so probing costs the decoding alone; with ``packets`` too, only the
    first frame is decoded and the others are counted and timed from the container's packets
    (:func:`scan_video`). After a full pass ``count``, ``size``, ``fps``, ``source`` and
    ``untimed_frames`` describe the video.
    """

    def __init__(
        self,
        path: Path,
        expected_size: Sequence[int] | None,
        *,
        images: bool,
        limits: VideoLimits | None = None,
        packets: bool = False,
    ):
        self.path = path
        self.expected_size = None if expected_size is None else tuple(int(v) for v in expected_size)
        self.images = images
        self.packets = packets and not images
        self.limits = limits if limits is not None else VideoLimits()
        self.count = 0
        self.size = (0, 0)
        self.fps = math.nan
        self.source: TimestampsSource = "container"
        self.untimed_frames = 0

    def __iter__(self) -> Iterator[tuple[int, float, np.ndarray | None]]:
        path = self.path
        head = _head(path)
        if head.startswith(recording.MCAP_MAGIC):
            yield from self._recording()
            return
        declared = declared_frame_size(path)
        if declared is not None:  # before FFmpeg, which may decode a frame to open the file
            self.limits.check_pixels(path, *declared, "as the container's headers declare")
        capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        try:
            if not capture.isOpened():
                raise VideoError(path, f"{_unopenable_reason(path, head)}")
            self.limits.check_pixels(
                path,
                _whole(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
                _whole(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                "as FFmpeg opens the file",
            )
            claimed = _claimed_count(head, capture.get(cv2.CAP_PROP_FRAME_COUNT))
            if claimed is not None:
                self.limits.check_frames(path, claimed, f"the container lists {claimed} frames")
            declared_fps = capture.get(cv2.CAP_PROP_FPS)
            raw = _is_raw_stream(head)
            if raw:
                declared_fps = raw_stream_fps(path, head, declared_fps)
            elif not (math.isfinite(declared_fps) and declared_fps > 0):
                declared_fps = 25.0  # FFmpeg's own assumption; only untimed frames use it
            timeline = _Timeline(declared_fps, raw=raw)
            first_shape: tuple[int, ...] | None = None
            if self.packets:
                ok, image = capture.read()
                capture.release()  # the first frame's size is all this pass decodes
                if ok:
                    self.size = image.shape[1], image.shape[0]
                    self._check_size()
                    yield from self._packet_times(timeline)
            while not self.packets:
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
                            path,
                            f"frame {self.count} is {_wh(image.shape)} px, "
                            f"the first frame {_wh(first_shape)} px",
                        )
                self.count += 1
                self.limits.check_frames(path, self.count, f"frame {self.count} decodes")
                yield from timeline.add(capture.get(cv2.CAP_PROP_POS_MSEC), image)
            yield from timeline.close()
        finally:
            capture.release()
        if claimed is not None and self.count < claimed:
            raise VideoError(
                path, f"truncated: read {self.count} of the {claimed} frames the container lists"
            )
        if self.count == 0:
            raise VideoError(path, "not a video: it opens but no frame decodes")
        if self.count < 2:
            raise VideoError(path, "only 1 frame decodes, at least 2 are needed")
        self.source, self.untimed_frames = timeline.source, timeline.untimed
        self.fps = declared_fps if self.source == "frame-rate" else (self.count - 1) / timeline.t_s

    def _packet_times(self, timeline: _Timeline) -> Iterator[tuple[int, float, None]]:
        """Every frame counted and timed from its packet, none decoded (FFmpeg's raw mode).

        Packets come in the order they are decoded, which with B-frames is not the order they
        are shown: their times, sorted, are the frames' (a missing time, 0, stays first, where
        the timeline takes it for untimed)."""
        path = self.path
        capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        try:
            if not (capture.isOpened() and capture.set(cv2.CAP_PROP_FORMAT, -1)):
                raise _NoRawMode
            times = []
            while capture.grab():
                times.append(capture.get(cv2.CAP_PROP_POS_MSEC))
                self.limits.check_frames(path, len(times), f"frame {len(times)} is read")
        finally:
            capture.release()
        first = times[:1]
        for pos_ms in first + sorted(times[1:]):
            self.count += 1
            yield from timeline.add(pos_ms, None)

    def _recording(self) -> Iterator[tuple[int, float, np.ndarray]]:
        """The frames of one camera's MCAP (``services.media.recording``), checked as a video's are;
        their times are the recording's log times, which need no repair."""
        path, limits = self.path, self.limits
        listed = recording.frame_count(path)
        if listed is not None:
            limits.check_frames(path, listed, f"the recording lists {listed} frames")
        first_shape: tuple[int, ...] | None = None
        first_t = last_t = 0.0
        try:
            for frame in recording.read_images(path):
                declared = _encoded_size(frame.data)
                if declared is not None:  # before decoding it
                    limits.check_pixels(path, *declared, f"as image {frame.index} declares")
                data = np.frombuffer(frame.data, dtype=np.uint8)
                image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
                if image is None:
                    raise VideoError(
                        path,
                        f"frame {frame.index} does not decode as an image "
                        f"(format {frame.format!r}, {data.size} bytes)",
                    )
                if first_shape is None:
                    first_shape, first_t = image.shape, frame.t_s
                    self.size = image.shape[1], image.shape[0]
                    limits.check_pixels(path, *self.size, "as the first image decodes")
                    self._check_size()
                elif image.shape != first_shape:
                    raise VideoError(
                        path,
                        f"frame {self.count} is {_wh(image.shape)} px, "
                        f"the first frame {_wh(first_shape)} px",
                    )
                last_t = frame.t_s
                self.count += 1
                limits.check_frames(path, self.count, f"frame {self.count} decodes")
                yield self.count - 1, frame.t_s, image
        except recording.RecordingError as e:
            raise VideoError(path, f"{e}") from None
        if self.count < 2:
            raise VideoError(path, f"{self.count} image(s) decode, at least 2 are needed")
        self.source, self.untimed_frames = "container", 0
        self.fps = (self.count - 1) / (last_t - first_t)

    def _check_size(self) -> None:
        if self.expected_size is not None and self.size != self.expected_size:
            width, height = self.expected_size
            raise VideoError(
                self.path,
                f"frames are {self.size[0]}×{self.size[1]} px, "
                f"the camera's image_size is {width}×{height} px",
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


def _whole(value: float) -> int:
    return int(value) if math.isfinite(value) and value > 0 else 0


def _encoded_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` px a JPEG's or PNG's header declares; None for other images."""
    if data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) >= 24:
        width, height = struct.unpack(">II", data[16:24])  # IHDR, the first chunk
        return width, height
    return jpeg_size(data)


def _wh(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}×{shape[0]}"


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(16)
    except FileNotFoundError:
        raise VideoError(path, "no such file") from None
    except IsADirectoryError:
        raise VideoError(path, "a directory, not a video") from None
    except OSError as e:
        raise VideoError(path, f"cannot be read: {e.strerror}") from None


def _is_raw_stream(head: bytes) -> bool:
    if head.startswith(_RAW_PREFIXES):
        return True
    for code in _START_CODES:
        if head.startswith(code) and len(head) > len(code):
            return head[len(code)] != _PROGRAM_STREAM_PACK
    return False


#: bytes of a raw stream searched for its H.264 sequence parameter set
SPS_SEARCH_BYTES = 1 << 16
_ASK_FOR_A_CONTAINER = (
    "give it in a container with its timestamps (MP4, MKV, AVI; e.g. "
    "ffmpeg -framerate FPS -i IN -c copy OUT.mp4)"
)


def raw_stream_fps(path: Path, head: bytes, ffmpeg_fps: float) -> float:
    """The frame rate a raw elementary stream states, fps; :class:`VideoError` if none.

    Y4M states it in its header, which FFmpeg reads (``ffmpeg_fps``); H.264 in its sequence
    parameter set's VUI timing information, which FFmpeg's raw reader ignores. No other raw
    stream's rate is read: MJPEG has none, and FFmpeg's 25 fps for it is a guess.
    """
    if head.startswith(b"YUV4MPEG2"):
        if math.isfinite(ffmpeg_fps) and ffmpeg_fps > 0:
            return ffmpeg_fps
        raise VideoError(path, f"a Y4M stream without a frame rate; {_ASK_FOR_A_CONTAINER}")
    if head.startswith(b"\xff\xd8\xff"):
        raise VideoError(path, f"a raw MJPEG stream states no frame rate; {_ASK_FOR_A_CONTAINER}")
    try:
        with open(path, "rb") as f:
            data = f.read(SPS_SEARCH_BYTES)
    except OSError as e:
        raise VideoError(path, f"cannot be read: {e.strerror}") from None
    kind, fps = _annex_b_rate(data)
    if fps is not None:
        return fps
    if kind == "h264":
        reason = "a raw H.264 stream whose SPS states no frame rate (no VUI timing information)"
    else:
        reason = f"a raw {kind} elementary stream: its frame rate is not read"
    raise VideoError(path, f"{reason}; {_ASK_FOR_A_CONTAINER}")


def _annex_b_rate(data: bytes) -> tuple[str, float | None]:
    """What an Annex B / MPEG start-code stream is, and the rate its H.264 SPS states.

    >>> sps = "6764000cacd942847e5840000003004000001903c50a6580"  # x264's, at 50 fps
    >>> _annex_b_rate(bytes.fromhex("00000001" + sps))
    ('h264', 50.0)
    """
    # a 4-byte start code leaves its leading zero on the unit before: trailing zeros go
    units = [u.rstrip(b"\x00") for u in re.split(b"\x00\x00\x01", data)]
    units = [u for u in units if u]
    first = units[0] if units else b""
    # HEVC's NAL header: forbidden bit, 6-bit type, then a layer id and temporal id of 1
    if len(first) > 1 and (first[0] >> 1) & 0x3F in (32, 33, 34, 35) and first[1] == 0x01:
        return "HEVC", None
    if first and first[0] & 0x80 == 0 and first[0] & 0x1F in (1, 5, 6, 7, 8, 9):
        for unit in units:
            if unit[0] & 0x1F == 7 and unit[0] & 0x80 == 0:
                return "h264", h264_sps_fps(unit[1:])
        return "h264", None
    return "MPEG-4 Part 2 or MPEG-1/2", None


class _Bits:
    """An RBSP read bit by bit, with H.264's Exp-Golomb codes (ITU-T H.264 §9.1)."""

    def __init__(self, rbsp: bytes) -> None:
        self.value, self.left = int.from_bytes(rbsp, "big"), 8 * len(rbsp)

    def u(self, n: int) -> int:
        if n > self.left:
            raise ValueError("SPS ends early")
        self.left -= n
        return (self.value >> self.left) & ((1 << n) - 1)

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
            if zeros > 31:
                raise ValueError("bad Exp-Golomb code")
        return (1 << zeros) - 1 + self.u(zeros)

    def se(self) -> int:
        k = self.ue()
        return (k + 1) // 2 if k % 2 else -(k // 2)


# profiles whose SPS carries chroma format, bit depths and scaling matrices (H.264 §7.3.2.1.1)
_HIGH_PROFILES = {100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135}


def h264_sps_fps(payload: bytes) -> float | None:
    """The frame rate an H.264 SPS (its payload after the NAL header) states, fps, or None
    when it has no VUI timing information or cannot be read.

    fps = time_scale / (2 · num_units_in_tick): a tick is a field (H.264 §E.2.1).
    """
    rbsp = re.sub(b"\x00\x00\x03", b"\x00\x00", payload)  # emulation prevention
    try:
        bits = _Bits(rbsp)
        profile = bits.u(8)
        bits.u(16)  # constraint flags, level
        bits.ue()  # seq_parameter_set_id
        if profile in _HIGH_PROFILES:
            chroma = bits.ue()
            if chroma == 3:
                bits.u(1)
            bits.ue(), bits.ue(), bits.u(1)  # bit depths, qpprime_y_zero_transform_bypass
            if bits.u(1):  # seq_scaling_matrix_present
                for i in range(12 if chroma == 3 else 8):
                    if bits.u(1):
                        last = next_ = 8
                        for _ in range(16 if i < 6 else 64):
                            if next_:
                                next_ = (last + bits.se() + 256) % 256
                            last = next_ or last
        bits.ue()  # log2_max_frame_num_minus4
        order = bits.ue()
        if order == 0:
            bits.ue()
        elif order == 1:
            bits.u(1), bits.se(), bits.se()
            for _ in range(bits.ue()):
                bits.se()
        bits.ue(), bits.u(1), bits.ue(), bits.ue()  # refs, gaps, width and height
        if not bits.u(1):  # frame_mbs_only
            bits.u(1)
        bits.u(1)  # direct_8x8_inference
        if bits.u(1):  # frame cropping
            bits.ue(), bits.ue(), bits.ue(), bits.ue()
        if not bits.u(1):  # vui_parameters_present
            return None
        if bits.u(1) and bits.u(8) == 255:  # aspect ratio, extended SAR
            bits.u(32)
        if bits.u(1):  # overscan
            bits.u(1)
        if bits.u(1):  # video signal type
            bits.u(4)
            if bits.u(1):
                bits.u(24)
        if bits.u(1):  # chroma sample location
            bits.ue(), bits.ue()
        if not bits.u(1):  # timing_info_present
            return None
        units, scale = bits.u(32), bits.u(32)
    except ValueError:
        return None
    if units == 0 or scale == 0:
        return None
    return scale / (2 * units)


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
    """The types of an ISO-BMFF file's top-level boxes, up to the first that is cut off (or
    the ``_MAX_BOXES``-th: real files have a handful)."""
    types = []
    size_total = path.stat().st_size
    with open(path, "rb") as f:
        offset = 0
        while offset + 8 <= size_total and len(types) < _MAX_BOXES:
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


# -- what a video's headers declare, read before anything is decoded --------------------------

# the most of a file read for its headers: a Y4M or AVI header, and the start of an MJPEG
# frame, fit in the first; an MP4's index of frames (moov) of a long video in the second
_HEADER_BYTES = 64 << 10
_MOOV_BYTES = 16 << 20
# top-level boxes or chunks looked at before giving up: a file of nothing but tiny ones would
# otherwise take as many seeks as it has bytes / 8
_MAX_BOXES = 4096
# JPEG start-of-frame markers, which carry the image size: C0–CF but DHT, JPG and DAC
_JPEG_FRAMES = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# ISO-BMFF boxes on the way from a track's media box to its sample descriptions
_ISO_PATH = (b"minf", b"stbl", b"stsd")


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` px from a JPEG's frame header, or None if ``data`` has none.

    >>> import cv2, numpy as np
    >>> ok, jpeg = cv2.imencode(".jpg", np.zeros((3, 5, 3), np.uint8))
    >>> jpeg_size(jpeg.tobytes())
    (5, 3)
    """
    if not data.startswith(b"\xff\xd8"):
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in _JPEG_FRAMES:
            if i + 9 > len(data):
                return None
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return width, height
        if marker in (0xD9, 0xDA):  # the image or its scan began before any frame header
            return None
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def declared_frame_size(path: Path) -> tuple[int, int] | None:
    """The largest frame a video's headers declare, ``(width, height)`` px, without decoding.

    Read from Y4M's stream header, a raw MJPEG stream's first frame header, AVI's main and
    video stream headers and its first MJPEG frame, and MP4/MOV's visual sample entries; None
    for other formats, or where the headers say nothing (OpenCV's figure, after FFmpeg has
    opened the file, is checked then).
    """
    with open(path, "rb") as f:
        data = f.read(_HEADER_BYTES)
    sizes: list[tuple[int, int]] = []
    if data.startswith(b"YUV4MPEG2"):
        line = data.split(b"\n", 1)[0].split()
        fields = {token[:1]: token[1:] for token in line[1:]}
        try:
            sizes.append((int(fields[b"W"]), int(fields[b"H"])))
        except (KeyError, ValueError):
            pass
    elif data.startswith(b"\xff\xd8\xff"):
        size = jpeg_size(data)
        if size is not None:
            sizes.append(size)
    elif _is_avi(data[:12]):
        sizes.extend(_avi_sizes(path))
    elif _is_iso_media(data[:8]):
        sizes.extend(_iso_sizes(path))
    return max(sizes, key=lambda s: s[0] * s[1], default=None)


def _avi_sizes(path: Path) -> list[tuple[int, int]]:
    """Frame sizes an AVI declares: its main header, its video streams' formats, and its first
    MJPEG frame's own header; read chunk by chunk, seeking past everything else."""
    sizes: list[tuple[int, int]] = []
    video_stream = False
    visited = 0
    with open(path, "rb") as f:
        end_of_file = os.fstat(f.fileno()).st_size

        def walk(start: int, end: int) -> bool:
            """True once the first video frame was read: nothing after it is a header."""
            nonlocal video_stream, visited
            offset = start
            while offset + 8 <= end and visited < _MAX_BOXES:
                visited += 1
                f.seek(offset)
                header = f.read(12)
                kind, size = header[:4], int.from_bytes(header[4:8], "little")
                payload, stop = offset + 8, min(offset + 8 + size, end)
                if kind == b"LIST":
                    if header[8:12] in (b"hdrl", b"strl", b"movi", b"rec ") and walk(
                        payload + 4, stop
                    ):
                        return True
                elif kind in (b"avih", b"strh", b"strf"):
                    f.seek(payload)
                    data = f.read(min(size, 64))
                    if kind == b"avih" and len(data) >= 40:
                        sizes.append(struct.unpack("<II", data[32:40]))
                    elif kind == b"strh":
                        video_stream = data[:4] == b"vids"
                    elif kind == b"strf" and video_stream and len(data) >= 12:
                        width, height = struct.unpack("<ii", data[4:12])
                        sizes.append((abs(width), abs(height)))  # negative height: top-down
                elif kind[2:] == b"dc":  # a compressed frame: an MJPEG one says its size
                    f.seek(payload)
                    size_of_frame = jpeg_size(f.read(min(size, _HEADER_BYTES)))
                    if size_of_frame is not None:
                        sizes.append(size_of_frame)
                    return True
                offset = payload + size + (size & 1)  # chunks are padded to an even size
            return False

        walk(12, end_of_file)
    return sizes


def _iso_children(data: bytes) -> Iterator[tuple[bytes, bytes]]:
    """``(type, payload)`` of the ISO-BMFF boxes in ``data``, up to the first cut off."""
    i = 0
    while i + 8 <= len(data):
        size, kind = struct.unpack(">I4s", data[i : i + 8])
        header = 8
        if size == 1 and i + 16 <= len(data):
            (size,) = struct.unpack(">Q", data[i + 8 : i + 16])
            header = 16
        elif size == 0:
            size = len(data) - i
        if size < header or i + size > len(data):
            return
        yield kind, data[i + header : i + size]
        i += size


def _iso_sizes(path: Path) -> list[tuple[int, int]]:
    """Width and height of every visual sample entry of every video track of an MP4/MOV."""
    size_total = path.stat().st_size
    moov = b""
    with open(path, "rb") as f:
        offset = 0
        for _ in range(_MAX_BOXES):
            if offset + 8 > size_total:
                break
            f.seek(offset)
            size, kind = struct.unpack(">I4s", f.read(8))
            header = 8
            if size == 1:
                (size,) = struct.unpack(">Q", f.read(8))
                header = 16
            elif size == 0:
                size = size_total - offset
            if size < header:
                break
            if kind == b"moov":
                if size > _MOOV_BYTES:
                    return []
                moov = f.read(size - header)
                break
            offset += size
    sizes = []
    for kind, trak in _iso_children(moov):
        if kind != b"trak":
            continue
        boxes = dict(_iso_children(trak))
        mdia = dict(_iso_children(boxes.get(b"mdia", b"")))
        if mdia.get(b"hdlr", b"")[8:12] != b"vide":
            continue
        box = boxes.get(b"mdia", b"")
        for name in _ISO_PATH:
            box = dict(_iso_children(box)).get(name, b"")
        # stsd: version and flags, an entry count, then one box per sample description
        for _, entry in _iso_children(box[8:]):
            if len(entry) >= 28:
                sizes.append(struct.unpack(">HH", entry[24:28]))
    return sizes


def write_video(
    path: Path,
    frames: Iterable[np.ndarray],
    fps: float,
    *,
    codec: Literal["mpeg4", "h264"] = "mpeg4",
    crf: int | None = None,
) -> int:
    """Encode BGR ``uint8`` frames of one size as an MP4.

    ``mpeg4`` is MPEG-4 Part 2 through OpenCV's FFmpeg; ``h264`` is H.264 through libx264
    (PyAV) at constant rate factor ``crf`` (default ``H264_CRF``) with ``H264_B_FRAMES``
    B-frames, as cameras and phones write it: frames stored in decoding order, shown in
    presentation order. Frames are written as they come, so memory stays flat in the video's
    length.

    Returns
    -------
    count : int
        Frames written.
    """
    path = Path(path)
    if codec == "h264":
        return _write_h264(path, frames, fps, H264_CRF if crf is None else crf)
    if codec != "mpeg4":
        raise ValueError(f"codec must be mpeg4 or h264, got {codec!r}")
    if crf is not None:
        raise ValueError("crf is H.264's; mpeg4 takes none")
    writer = None
    count = 0
    try:
        for frame in frames:
            _check_frame(frame)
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


#: H.264's defaults: the constant rate factor, the B-frames between references, and x264's
#: speed preset (veryfast keeps its 3 B-frames and encodes 1080p at several times real time)
H264_CRF = 28
H264_B_FRAMES = 3
H264_PRESET = "veryfast"


def _check_frame(frame: np.ndarray) -> None:
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frames must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")


def _write_h264(path: Path, frames: Iterable[np.ndarray], fps: float, crf: int) -> int:
    """H.264 (libx264) in MP4 through PyAV; frame k's presentation time is k/fps."""
    import fractions

    import av  # here, not at the top: ``helixlab --help`` need not load FFmpeg's libraries

    if not 0 <= crf <= 51:
        raise ValueError(f"crf must be in 0-51, got {crf}")
    rate = fractions.Fraction(fps).limit_denominator(1001)
    count = 0
    container = None
    try:
        container = av.open(str(path), "w", format="mp4")
        stream = None
        for frame in frames:
            _check_frame(frame)
            if stream is None:
                height, width = frame.shape[:2]
                stream = container.add_stream(
                    "libx264",
                    rate=rate,
                    options={"crf": str(crf), "preset": H264_PRESET, "bf": str(H264_B_FRAMES)},
                )
                stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
                stream.codec_context.time_base = 1 / rate
            picture = av.VideoFrame.from_ndarray(frame, format="bgr24")
            picture.pts, picture.time_base = count, 1 / rate
            for packet in stream.encode(picture):
                container.mux(packet)
            count += 1
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    except av.FFmpegError as e:
        raise OSError(f"cannot write {path} as H.264: {e}") from None
    finally:
        if container is not None:
            container.close()
    if count == 0:
        path.unlink(missing_ok=True)
        raise ValueError("no frames to write")
    return count
