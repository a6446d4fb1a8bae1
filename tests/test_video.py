"""Reading experiment videos: frame times from the container, and every way a file is refused.

Real files are written to a temporary folder: MP4 by :func:`write_video`, AVI and raw MJPEG
by OpenCV's writer. OpenCV cannot write irregular timestamps, so variable-frame-rate MP4s are
made by rewriting the time-to-sample table (``stts``) of one it wrote: the frames stay, their
durations change. PyAV, where installed (an optional test dependency), writes what neither
can: H.264 with B-frames at irregular times, an MP4 with its index first, a sound-only file.
"""

from __future__ import annotations

import fractions
import re
import struct
import tracemalloc

import cv2
import numpy as np
import pytest

from services.media.video import (
    MAX_UNTIMED_RUN,
    VideoError,
    VideoFrame,
    probe_video,
    read_frames,
    scan_video,
    write_video,
)

WIDTH, HEIGHT = 160, 120


def frames(count: int, width: int = WIDTH, height: int = HEIGHT):
    """Frames that tell each other apart: a bright square moving one step per frame."""
    for i in range(count):
        image = np.full((height, width, 3), 60, np.uint8)
        image[20:50, 10 + 4 * i : 40 + 4 * i] = (200, 180, 160)
        yield image


def write_cv2(path, fourcc: str, count: int, fps: float = 30.0):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for image in frames(count):
        writer.write(image)
    writer.release()
    return path


def cut_in_half(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


@pytest.fixture
def mp4(tmp_path):
    path = tmp_path / "run.mp4"
    write_video(path, frames(24), fps=30.0)
    return path


def test_a_constant_rate_mp4_is_probed_and_read_with_its_times(mp4):
    info = probe_video(mp4, expected_size=[WIDTH, HEIGHT])
    assert (info.path, info.frame_count, info.width, info.height) == (mp4, 24, WIDTH, HEIGHT)
    assert info.fps == pytest.approx(30.0, rel=1e-9)
    assert info.duration_s == pytest.approx(24 / 30.0, rel=1e-9)
    assert info.timestamps_source == "container" and info.untimed_frames == 0
    read = list(read_frames(mp4, expected_size=(WIDTH, HEIGHT)))
    assert [frame.index for frame in read] == list(range(24))
    np.testing.assert_allclose([frame.t_s for frame in read], np.arange(24) / 30.0, atol=1e-9)
    for frame, original in zip(read, frames(24), strict=True):
        assert isinstance(frame, VideoFrame)
        assert frame.image.shape == (HEIGHT, WIDTH, 3) and frame.image.dtype == np.uint8
        assert np.abs(frame.image.astype(int) - original).mean() < 3


def test_frames_come_one_at_a_time(tmp_path):
    path = tmp_path / "long.mp4"
    write_video(path, frames(30, 320, 240), fps=30.0)
    frame_bytes = 320 * 240 * 3
    tracemalloc.start()
    try:
        count = sum(1 for _ in read_frames(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == 30
    assert peak < 4 * frame_bytes  # a held frame or two, never the video


def test_a_raw_stream_without_a_stated_rate_is_refused_asking_for_a_container(tmp_path):
    # raw MJPEG stores no rate: FFmpeg would read it at a guessed 25 fps, whatever it was
    path = write_cv2(tmp_path / "run.mjpeg", "MJPG", 10)
    with pytest.raises(VideoError, match=r"run\.mjpeg: a raw MJPEG stream states no frame rate"):
        probe_video(path)
    with pytest.raises(VideoError, match="in a container with its timestamps"):
        next(read_frames(path))


def write_raw_h264(path, fps: int, count: int = 12):
    """A raw H.264 Annex B stream (no container) by x264, which states ``fps`` in its SPS."""
    av = pytest.importorskip("av")
    with av.open(str(path), "w", format="h264") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for image in frames(count):
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.mark.parametrize("fps", [50, 30, 12])
def test_a_raw_h264_stream_is_timed_by_the_rate_its_sps_states(tmp_path, fps):
    # FFmpeg's raw reader says 25 fps for each of them
    path = write_raw_h264(tmp_path / "run.h264", fps)
    assert cv2.VideoCapture(str(path), cv2.CAP_FFMPEG).get(cv2.CAP_PROP_FPS) == 25.0
    info = probe_video(path, expected_size=[WIDTH, HEIGHT])
    assert info.timestamps_source == "frame-rate" and info.fps == fps
    np.testing.assert_allclose([f.t_s for f in read_frames(path)], np.arange(12) / fps)


class BitWriter:
    """Bits of an H.264 RBSP, with its Exp-Golomb codes, to build parameter sets with."""

    def __init__(self) -> None:
        self.bits = ""

    def u(self, n: int, value: int) -> BitWriter:
        self.bits += format(value, f"0{n}b") if n else ""
        return self

    def ue(self, value: int) -> BitWriter:
        code = format(value + 1, "b")
        self.bits += "0" * (len(code) - 1) + code
        return self

    def rbsp(self) -> bytes:
        bits = self.bits + "1"  # rbsp_stop_one_bit, then zeros to a byte
        bits += "0" * (-len(bits) % 8)
        return int(bits, 2).to_bytes(len(bits) // 8, "big")


def baseline_sps(timing: tuple[int, int] | None) -> bytes:
    """A baseline-profile SPS of 160 × 128 px, with VUI timing (units, scale) if given."""
    w = BitWriter().u(8, 66).u(8, 0).u(8, 30).ue(0)  # profile, constraints, level, id
    w.ue(0).ue(0).ue(0)  # log2_max_frame_num − 4, POC type 0, log2_max_poc_lsb − 4
    w.ue(1).u(1, 0).ue(9).ue(7)  # one reference frame, no gaps, 10 × 8 macroblocks
    w.u(1, 1).u(1, 1).u(1, 0)  # frames only, direct 8×8, no cropping
    w.u(1, timing is not None)
    if timing is not None:
        w.u(1, 0).u(1, 0).u(1, 0).u(1, 0)  # no SAR, overscan, signal type, chroma location
        w.u(1, 1).u(32, timing[0]).u(32, timing[1]).u(1, 1)
    return w.rbsp()


def test_the_sps_rate_is_time_scale_over_two_ticks():
    from services.media.video import h264_sps_fps

    assert h264_sps_fps(baseline_sps((1001, 60000))) == pytest.approx(29.97, abs=0.001)
    assert h264_sps_fps(baseline_sps((1, 50))) == 25.0
    assert h264_sps_fps(baseline_sps(None)) is None
    assert h264_sps_fps(baseline_sps((0, 50))) is None
    assert h264_sps_fps(b"\x42") is None  # cut short: no rate, not an exception


def test_a_raw_h264_stream_without_timing_is_refused(tmp_path):
    # x264 always states a rate: a stream of its slices behind an SPS that states none
    x264 = write_raw_h264(tmp_path / "x264.h264", 30).read_bytes()
    path = tmp_path / "untimed.h264"
    path.write_bytes(b"\x00\x00\x00\x01\x67" + baseline_sps(None) + x264)
    with pytest.raises(VideoError, match=r"a raw H\.264 stream whose SPS states no frame rate"):
        probe_video(path)


def test_an_avi_is_timed_by_its_container(tmp_path):
    path = write_cv2(tmp_path / "run.avi", "MJPG", 12, fps=24.0)
    info = probe_video(path)
    assert info.timestamps_source == "container" and info.fps == pytest.approx(24.0)
    np.testing.assert_allclose([f.t_s for f in read_frames(path)], np.arange(12) / 24.0)


# -- variable frame rate --------------------------------------------------------------------


def retime_mp4(path, durations) -> int:
    """Give the frames of an MP4 that OpenCV wrote new durations, in its track's time units.

    The ``stts`` box inside ``moov/trak/mdia/minf/stbl`` is replaced by one entry per frame
    and the sizes of the boxes around it follow; OpenCV writes ``moov`` after the frame data,
    so no chunk offset moves. Returns the track's timescale (units per second).
    """
    data = bytearray(path.read_bytes())

    def children(start: int, end: int) -> dict[bytes, tuple[int, int]]:
        found, offset = {}, start
        while offset + 8 <= end:
            size, kind = struct.unpack_from(">I4s", data, offset)
            found[kind] = (offset, size)
            offset += size
        return found

    top = children(0, len(data))
    assert top[b"moov"][0] > top[b"mdat"][0]
    chain = [top[b"moov"]]
    for kind in (b"trak", b"mdia", b"minf", b"stbl", b"stts"):
        offset, size = chain[-1]
        inside = children(offset + 8, offset + size)
        if kind == b"minf":
            header = inside[b"mdhd"][0]
            timescale = struct.unpack_from(">I", data, header + (28 if data[header + 8] else 20))[0]
        chain.append(inside[kind])
    offset, size = chain[-1]
    ((count, duration),) = [struct.unpack_from(">II", data, offset + 16)]
    assert struct.unpack_from(">I", data, offset + 12)[0] == 1 and count == len(durations)
    assert sum(durations) == count * duration  # the edit list keeps the track's length
    table = struct.pack(">I4sII", 16 + 8 * count, b"stts", 0, count)
    table += b"".join(struct.pack(">II", 1, d) for d in durations)
    data[offset : offset + size] = table
    for parent, parent_size in chain[:-1]:
        struct.pack_into(">I", data, parent, parent_size + len(table) - size)
    path.write_bytes(bytes(data))
    return timescale


def test_a_variable_frame_rate_mp4_comes_out_with_its_own_times(tmp_path):
    path = tmp_path / "phone.mp4"
    write_video(path, frames(12), fps=30.0)
    # 512 units of 1/15360 s per frame at 30 fps; the same total, unevenly shared
    durations = [512, 256, 1280, 512, 1024, 512, 384, 256, 256, 512, 384, 256]
    timescale = retime_mp4(path, durations)
    expected = np.concatenate([[0], np.cumsum(durations[:-1])]) / timescale
    info = probe_video(path)
    assert info.timestamps_source == "container" and info.untimed_frames == 0
    assert info.fps == pytest.approx(11 / expected[-1])
    read = list(read_frames(path))
    np.testing.assert_allclose([f.t_s for f in read], expected, atol=1e-9)
    # the frames themselves are untouched, in order
    columns = [np.flatnonzero(f.image[35, :, 0] > 130)[0] for f in read]
    np.testing.assert_array_equal(np.diff(columns), 4)


def test_repeated_timestamps_are_placed_between_their_neighbours(tmp_path):
    path = tmp_path / "repeats.mp4"
    write_video(path, frames(12), fps=30.0)
    # a zero duration gives the next frame the same timestamp: frames 4, 8 and 9 repeat
    # their predecessor's, and go evenly between the timestamps around them
    durations = [512, 512, 512, 0, 1024, 512, 512, 0, 0, 1536, 512, 512]
    timescale = retime_mp4(path, durations)
    info = probe_video(path)
    assert info.timestamps_source == "container" and info.untimed_frames == 3
    times = [f.t_s for f in read_frames(path)]
    np.testing.assert_allclose(times, np.arange(12) * 512 / timescale, atol=1e-9)


def test_a_long_run_without_timestamps_is_timed_at_the_mean_interval(tmp_path):
    path = tmp_path / "stuck.mp4"
    stuck = MAX_UNTIMED_RUN + 2
    count = 4 + stuck + 1
    write_video(path, frames(count), fps=30.0)
    timescale = retime_mp4(path, [512] * 3 + [0] * stuck + [512 * (stuck + 1), 512])
    times = np.array([f.t_s for f in read_frames(path)])
    # the first MAX_UNTIMED_RUN + 1 of the run go at the mean interval; the one left waiting
    # when the next timestamp comes is placed between them
    placed = 4 + MAX_UNTIMED_RUN + 1
    np.testing.assert_allclose(times[:placed], np.arange(placed) * 512 / timescale, atol=1e-9)
    assert times[placed] == pytest.approx((times[placed - 1] + times[-1]) / 2)
    assert times[-1] == pytest.approx((count - 1) * 512 / timescale)


def encode_with_pyav(path, codec: str, pts_ms, **options):
    """Frames at ``pts_ms`` (ms) through PyAV, or a skip where it is not installed."""
    av = pytest.importorskip("av")
    millisecond = fractions.Fraction(1, 1000)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=30, options=options)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.time_base = stream.codec_context.time_base = millisecond
        for image, pts in zip(frames(len(pts_ms)), pts_ms, strict=True):
            frame = av.VideoFrame.from_ndarray(image, format="bgr24")
            frame.pts, frame.time_base = pts, millisecond
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_a_variable_frame_rate_h264_with_b_frames_comes_out_in_presentation_order(tmp_path):
    # as phones write: frames are stored in decoding order, shown in another
    path = tmp_path / "phone.mp4"
    pts_ms = [0, 33, 66, 100, 150, 183, 200, 300, 333, 366, 400, 410, 420, 430, 500, 533, 700]
    encode_with_pyav(path, "libx264", pts_ms, bf="2", preset="ultrafast")
    info = probe_video(path)
    assert info.timestamps_source == "container" and info.untimed_frames == 0
    assert info.frame_count == len(pts_ms)
    read = list(read_frames(path))
    np.testing.assert_allclose([f.t_s for f in read], np.array(pts_ms) / 1000, atol=1e-9)
    columns = [np.flatnonzero(f.image[35, :, 0] > 130)[0] for f in read]
    assert np.all(np.diff(columns) > 0)


@pytest.mark.parametrize(("width", "height"), [(1280, 720), (1920, 1080)])
def test_h264_with_b_frames_at_60_fps_is_read_at_its_frame_times(tmp_path, width, height):
    # helixlab synth --codec h264 writes this: frames stored in decoding order (B-frames
    # after the frames they refer to) must come out in presentation order at k/fps
    av = pytest.importorskip("av")
    path = tmp_path / "camera.mp4"
    count = 20
    assert write_video(path, frames(count, width, height), 60.0, codec="h264") == count
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert (stream.width, stream.height) == (width, height)
        packets = [p for p in container.demux(stream) if p.pts is not None]
    pts = [p.pts for p in packets]
    assert pts != sorted(pts), "no B-frames: decoding order is presentation order"
    info = probe_video(path)
    assert info.frame_count == count and info.fps == pytest.approx(60.0)
    assert info.timestamps_source == "container" and info.untimed_frames == 0
    read = list(read_frames(path))
    np.testing.assert_allclose([f.t_s for f in read], np.arange(count) / 60.0, atol=1e-9)
    # in presentation order: the square moves right one step a frame
    columns = [np.flatnonzero(f.image[35, :, 0] > 130)[0] for f in read]
    np.testing.assert_array_equal(columns, 10 + 4 * np.arange(count))


def test_h264_takes_its_crf_and_mpeg4_none(tmp_path):
    pytest.importorskip("av")
    sizes = {}
    for crf in (18, 40):
        path = tmp_path / f"crf{crf}.mp4"
        write_video(path, frames(12), 30.0, codec="h264", crf=crf)
        sizes[crf] = path.stat().st_size
    assert sizes[40] < sizes[18]
    with pytest.raises(ValueError, match=r"crf is H\.264's"):
        write_video(tmp_path / "x.mp4", frames(2), 30.0, crf=28)
    with pytest.raises(ValueError, match="codec must be"):
        write_video(tmp_path / "x.mp4", frames(2), 30.0, codec="vp9")
    with pytest.raises(ValueError, match="no frames"):
        write_video(tmp_path / "none.mp4", [], 30.0, codec="h264")
    assert not (tmp_path / "none.mp4").exists()


# -- refusals --------------------------------------------------------------------------------


def test_a_text_file_named_mp4_is_not_a_video(tmp_path):
    path = tmp_path / "notes.mp4"
    path.write_text("frame 1: tip at 320, 240\n" * 20)
    with pytest.raises(VideoError, match=r"notes\.mp4: not a video"):
        probe_video(path)
    with pytest.raises(VideoError, match="not a video"):
        next(read_frames(path))


def test_an_empty_or_missing_file_is_not_a_video(tmp_path):
    empty = tmp_path / "empty.mp4"
    empty.touch()
    with pytest.raises(VideoError, match=r"empty\.mp4: not a video: the file is empty"):
        probe_video(empty)
    with pytest.raises(VideoError, match=r"gone\.mp4: no such file"):
        probe_video(tmp_path / "gone.mp4")
    with pytest.raises(VideoError, match="not a video"):
        probe_video(tmp_path)


def test_a_file_without_a_video_stream_is_not_a_video(tmp_path):
    av = pytest.importorskip("av")
    path = tmp_path / "sound.m4a"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("aac", rate=8000)
        frame = av.AudioFrame.from_ndarray(
            np.zeros((1, 1024), np.float32), format="fltp", layout="mono"
        )
        frame.sample_rate = 8000
        for packet in [*stream.encode(frame), *stream.encode()]:
            container.mux(packet)
    with pytest.raises(VideoError, match=r"sound\.m4a: not a video"):
        probe_video(path)


def test_a_single_frame_video_is_refused(tmp_path):
    path = tmp_path / "still.mp4"
    write_video(path, frames(1), fps=30.0)
    with pytest.raises(VideoError, match=r"still\.mp4: only 1 frame decodes, at least 2"):
        probe_video(path)
    reader = read_frames(path)
    assert next(reader).index == 0
    with pytest.raises(VideoError, match="only 1 frame"):
        next(reader)


def test_an_mp4_cut_in_half_is_truncated(mp4):
    # OpenCV writes the frame index (moov) last: half a file has none
    cut_in_half(mp4)
    with pytest.raises(VideoError, match=r"run\.mp4: truncated: read 0 frames; .*'moov'"):
        probe_video(mp4)


def test_an_avi_cut_in_half_is_truncated_after_the_frames_that_remain(tmp_path):
    path = cut_in_half(write_cv2(tmp_path / "run.avi", "MJPG", 30))
    with pytest.raises(VideoError, match=r"run\.avi: truncated: read (\d+) of the 30 frames"):
        probe_video(path)
    reader = read_frames(path)
    read = []
    with pytest.raises(VideoError, match=r"truncated: read (\d+) of the 30") as refused:
        for frame in reader:
            read.append(frame)
    assert 0 < len(read) < 30
    assert f"read {len(read)} of the 30 frames" in str(refused.value)


def test_a_faststart_mp4_cut_in_half_is_truncated_with_its_frame_count(tmp_path):
    # with the index first, as phones and editors write, the file claims all its frames
    av = pytest.importorskip("av")
    path = tmp_path / "phone.mp4"
    rng = np.random.default_rng(0)
    with av.open(str(path), "w", options={"movflags": "faststart"}) as container:
        stream = container.add_stream("mpeg4", rate=30)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for _ in range(30):
            noise = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(noise, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    cut_in_half(path)
    with pytest.raises(VideoError, match=r"phone\.mp4: truncated: read \d+ of the 30 frames"):
        probe_video(path)


def test_frames_of_another_size_than_the_cameras_are_refused(mp4):
    with pytest.raises(VideoError, match=r"run\.mp4: frames are 160×120 px, .* 640×480 px"):
        probe_video(mp4, expected_size=[640, 480])
    with pytest.raises(VideoError, match="the camera's image_size is 120×160 px"):
        next(read_frames(mp4, expected_size=(120, 160)))


def test_write_video_refuses_what_it_cannot_encode(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        write_video(tmp_path / "none.mp4", [], fps=30.0)
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        write_video(tmp_path / "grey.mp4", [np.zeros((8, 8), np.uint8)], fps=30.0)


# -- describing a video from its packets (the ingest stage) --------------------------------


def _mp4(path, count: int = 24):
    write_video(path, frames(count), fps=30.0)
    return path


def _vfr_mp4(path):
    write_video(path, frames(12), fps=30.0)
    retime_mp4(path, [512, 256, 1280, 512, 1024, 512, 384, 256, 256, 512, 384, 256])
    return path


def _repeats_mp4(path):
    write_video(path, frames(12), fps=30.0)
    retime_mp4(path, [512, 512, 512, 0, 1024, 512, 512, 0, 0, 1536, 512, 512])
    return path


def _b_frames_mp4(path):
    pts_ms = [0, 33, 66, 100, 150, 183, 200, 300, 333, 366, 400, 410, 420, 430, 500, 533, 700]
    encode_with_pyav(path, "libx264", pts_ms, bf="2", preset="ultrafast")
    return path


def _faststart_cut(path):
    av = pytest.importorskip("av")
    with av.open(str(path), "w", options={"movflags": "faststart"}) as container:
        stream = container.add_stream("mpeg4", rate=30)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for image in frames(30):
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return cut_in_half(path)


#: (file name, how it is made): every kind of timing probe_video is tested on above
DESCRIBED = {
    "constant rate": ("run.mp4", _mp4),
    "avi": ("run.avi", lambda p: write_cv2(p, "MJPG", 12, fps=24.0)),
    "variable rate": ("phone.mp4", _vfr_mp4),
    "repeated timestamps": ("repeats.mp4", _repeats_mp4),
    "b-frames, variable rate": ("phone.mp4", _b_frames_mp4),
    "raw h264": ("run.h264", lambda p: write_raw_h264(p, 50)),
}
#: (file name, how it is made): files probe_video refuses for what their packets show
REFUSED = {
    "cut mp4": ("run.mp4", lambda p: cut_in_half(_mp4(p))),
    "cut avi": ("run.avi", lambda p: cut_in_half(write_cv2(p, "MJPG", 30))),
    "cut faststart mp4": ("phone.mp4", _faststart_cut),
    "one frame": ("still.mp4", lambda p: _mp4(p, 1)),
    "text": ("notes.mp4", lambda p: p.write_text("not a video") and p),
}


@pytest.mark.parametrize("kind", list(DESCRIBED))
def test_the_packets_describe_a_video_as_decoding_it_does(tmp_path, kind):
    name, make = DESCRIBED[kind]
    path = make(tmp_path / name)
    assert scan_video(path, expected_size=[WIDTH, HEIGHT]) == probe_video(path)


@pytest.mark.parametrize("kind", list(REFUSED))
def test_the_packets_refuse_what_decoding_refuses_for_them(tmp_path, kind):
    name, make = REFUSED[kind]
    path = make(tmp_path / name)
    with pytest.raises(VideoError) as decoded:
        probe_video(path)
    with pytest.raises(VideoError) as scanned:
        scan_video(path)
    # the counts may differ by one: the frame a cut goes through is a packet, but no frame
    assert re.sub(r"\d+", "N", scanned.value.reason) == re.sub(r"\d+", "N", decoded.value.reason)


def test_the_packets_check_the_first_frames_size(mp4):
    with pytest.raises(VideoError, match=r"frames are 160×120 px, .* 640×480 px"):
        scan_video(mp4, expected_size=[640, 480])
