"""MCAP recordings: both cameras' images in one file, as labs that record with ROS 2 send them.

An upload's ``recording`` part is an MCAP file with (at least) two topics of compressed images,
either ROS 2's ``sensor_msgs/msg/CompressedImage`` (``ros2msg`` schema, CDR messages) or
Foxglove's ``foxglove.CompressedImage`` (protobuf). The metadata names the two topics
(``recording.side_topic``, ``recording.iso_topic``). :func:`split_recording` copies each topic
(its schema, channel and messages, byte for byte) into an MCAP file of its own in the blob
store; those two files are the job's ``side.video`` and ``iso.video``, and
``services.media.video`` reads them as it reads videos (decoding the images :func:`read_images`
gives it), so the rest of the pipeline runs unchanged.

**Times.** A frame's time is its message's *log time*, not its header stamp: the recorder
gives every message its log time on one clock, the recording's, while header stamps are
whatever each camera's driver wrote (often the camera's own clock, sometimes zero). Both
cameras' times count from the side topic's first frame, ``t_s = 0`` there, so the two cameras
share the recording's clock: an iso frame's ``t_s`` is already on the side camera's clock, and
the iso camera's ``offset_s`` is 0 unless the metadata gives one (a latency the recorder did
not see). An iso frame logged before the side's first has a negative ``t_s``. Each split file
carries that origin in a metadata record (``helixlab.recording``, ``time_origin_ns``), as
nanoseconds of log time; a one-topic MCAP without it counts from its own first frame.

Every refusal is a :class:`RecordingError` naming the reason: not an MCAP, not readable (a
corrupt or truncated file), a topic that is not there (with the topics that are), a topic that
is not compressed images, fewer than 2 frames, two frames at one time. (An image that does not
decode is ``services.media.video``'s to refuse, as a video's frame is.)
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from services.errors import BlobStoreError

# the mcap libraries (and protobuf under them) are imported by the functions that read or
# write a recording: every process that can take an upload imports this module, few read one;
# the blob store is only handed to split_recording
if TYPE_CHECKING:
    from mcap.reader import SeekingReader
    from mcap.records import Channel, Schema

    from services.storage.blobs import BlobInfo, BlobStore, BlobWriter

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: the compressed-image schemas a camera topic may have: (schema name, schema encoding,
#: message encoding)
IMAGE_SCHEMAS = (
    ("sensor_msgs/msg/CompressedImage", "ros2msg", "cdr"),
    ("foxglove.CompressedImage", "protobuf", "protobuf"),
)
#: the metadata record of a split file, and its key: the log time its ``t_s = 0`` is at
ORIGIN_RECORD, ORIGIN_KEY = "helixlab.recording", "time_origin_ns"
#: the split files' header; a fixed name (this module's path when it was written), so the same
#: recording splits to the same bytes, and a run of it to the same cache key, as it always has
LIBRARY = "helixlab services.recording"
NS_PER_S = 1_000_000_000


class RecordingError(ValueError):
    """A recording that cannot serve as an experiment's cameras; the message says why."""


def is_mcap(path: Path) -> bool:
    """Whether the file starts with MCAP's magic bytes (False for one that cannot be read)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


@dataclass(frozen=True)
class _Topic:
    """One topic of a recording: its channel and schema."""

    channel: Channel
    schema: Schema | None

    @property
    def kind(self) -> str:
        """The schema's name, or what there is instead."""
        return self.schema.name if self.schema is not None else "no schema"

    def check_images(self) -> None:
        """Raise unless the topic's messages are compressed images that can be decoded."""
        schema, channel = self.schema, self.channel
        found = (
            (schema.name, schema.encoding, channel.message_encoding) if schema is not None else None
        )
        if found in IMAGE_SCHEMAS:
            return
        names = " or ".join(
            f"{name} ({encoding} schema, {message} messages)"
            for name, encoding, message in IMAGE_SCHEMAS
        )
        if found is None:
            detail = f"has no schema ({channel.message_encoding or 'no'} messages)"
        else:
            detail = f"is {found[0]} ({found[1]} schema, {found[2]} messages)"
        raise RecordingError(
            f"topic {channel.topic} {detail}, not a compressed image topic: {names}"
        )


@contextlib.contextmanager
def _reading(path: Path) -> Iterator[IO[bytes]]:
    """The file opened for reading; whatever the MCAP library raises on it is a
    RecordingError, since a corrupt file can make it raise anything (struct, zstd, lz4,
    key and value errors as well as its own)."""
    try:
        with open(path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise RecordingError("not an MCAP file: it does not start with MCAP's magic bytes")
            f.seek(0)
            yield f
    except (RecordingError, OSError, BlobStoreError):
        raise
    except Exception as e:  # see the docstring: the library's errors are not one type
        raise RecordingError(
            f"not a readable MCAP file (corrupt or truncated): {type(e).__name__}: {e}"
        ) from None


def _limit(f: IO[bytes]) -> int:
    """The longest record to read: a record cannot be longer than the file, and a corrupt
    length must not make the reader allocate more."""
    return max(os.fstat(f.fileno()).st_size, 1)


def _reader(f: IO[bytes]) -> SeekingReader:
    from mcap.reader import SeekingReader

    return SeekingReader(f, validate_crcs=True, record_size_limit=_limit(f))


def _topics(reader: SeekingReader, f: IO[bytes]) -> dict[str, list[_Topic]]:
    """Every topic's channels, from the summary or, without one, from a pass over the file."""
    from mcap.records import Channel, Schema
    from mcap.stream_reader import StreamReader

    summary = reader.get_summary()
    if summary is not None and summary.channels:
        schemas, channels = summary.schemas, list(summary.channels.values())
    else:
        f.seek(0)
        schemas, channels = {}, []
        for record in StreamReader(f, record_size_limit=_limit(f)).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels.append(record)
    topics: dict[str, list[_Topic]] = {}
    for channel in channels:
        schema = schemas.get(channel.schema_id) if channel.schema_id else None
        topics.setdefault(channel.topic, []).append(_Topic(channel, schema))
    return topics


def _find(topics: Mapping[str, list[_Topic]], topic: str, where: str) -> _Topic:
    if topic not in topics:
        listed = ", ".join(f"{name} ({found[0].kind})" for name, found in sorted(topics.items()))
        raise RecordingError(
            f"{where}: no topic {topic} in the recording; it has "
            + (listed if listed else "no topics")
        )
    if len(topics[topic]) > 1:
        raise RecordingError(f"{where}: topic {topic} has {len(topics[topic])} channels, not one")
    found = topics[topic][0]
    found.check_images()
    return found


def _indexed(reader: SeekingReader) -> bool:
    summary = reader.get_summary()
    return summary is not None and bool(summary.chunk_indexes)


class _Counted:
    """A blob writer as the stream an MCAP writer needs: ``write`` and ``tell``."""

    def __init__(self, blob: BlobWriter) -> None:
        self.blob = blob
        self.position = 0

    def write(self, data: bytes) -> int:
        self.blob.write(data)
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position


def split_recording(path: Path, topics: Mapping[str, str], store: BlobStore) -> dict[str, BlobInfo]:
    """Each camera's topic of a recording as an MCAP file of its own, in the blob store.

    Parameters
    ----------
    path : Path
        The recording.
    topics : mapping
        ``{"side": topic, "iso": topic}``; ``side`` must be there: its first frame is
        ``t_s = 0`` for every camera.
    store : BlobStore

    Returns
    -------
    dict
        Per camera, the stored file's digest and size. The same recording and topics always
        give the same bytes.

    Raises
    ------
    RecordingError
        Not an MCAP, not readable, a topic missing or not compressed images, fewer than 2
        frames on a topic, two frames of a topic at one log time.
    """
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    cameras = {topic: camera for camera, topic in topics.items()}
    with _reading(path) as f:
        reader = _reader(f)
        found = _topics(reader, f)
        chosen = {
            camera: _find(found, topic, f"{camera}_topic") for camera, topic in topics.items()
        }
        for camera, topic in chosen.items():  # here, where the upload part is the recording
            try:
                _decoder(topic)
            except RecordingError as e:
                raise RecordingError(f"{camera}_topic: {e}") from None
        blobs = {camera: store.writer() for camera in topics}
        with contextlib.ExitStack() as stack:
            for blob in blobs.values():
                stack.enter_context(blob)  # discarded unless committed
            writers, channel_ids = {}, {}
            for camera, topic in chosen.items():
                # the images are compressed already: chunks need not be
                writer = Writer(_Counted(blobs[camera]), compression=CompressionType.NONE)
                writer.start(profile="", library=LIBRARY)
                schema_id = 0
                if topic.schema is not None:
                    schema_id = writer.register_schema(
                        topic.schema.name, topic.schema.encoding, topic.schema.data
                    )
                channel_ids[camera] = writer.register_channel(
                    topic.channel.topic,
                    topic.channel.message_encoding,
                    schema_id,
                    dict(topic.channel.metadata),
                )
                writers[camera] = writer
            last = dict.fromkeys(topics, -1)
            counts = dict.fromkeys(topics, 0)
            origin = 0
            # log-time order needs the chunk index; without one, the file's order, and a frame
            # out of order is refused rather than every message held in memory to sort
            for _, channel, message in reader.iter_messages(
                topics=list(cameras), log_time_order=_indexed(reader)
            ):
                camera = cameras[channel.topic]
                if message.log_time <= last[camera]:
                    raise RecordingError(
                        f"topic {channel.topic}: frame {counts[camera]} is logged at "
                        f"{message.log_time} ns, not after the frame before it "
                        f"({last[camera]} ns); frame times must increase"
                    )
                if counts["side"] == 0 and camera == "side":
                    origin = message.log_time
                last[camera] = message.log_time
                counts[camera] += 1
                writers[camera].add_message(
                    channel_ids[camera],
                    message.log_time,
                    message.data,
                    message.publish_time,
                    message.sequence,
                )
            for camera, count in counts.items():
                if count < 2:
                    raise RecordingError(
                        f"topic {topics[camera]} has {count} frame(s), at least 2 are needed"
                    )
            stored = {}
            for camera, writer in writers.items():
                writer.add_metadata(ORIGIN_RECORD, {ORIGIN_KEY: str(origin)})
                writer.finish()
                stored[camera] = blobs[camera].commit()
    return stored


def frame_count(path: Path) -> int | None:
    """The frames of a one-topic MCAP by its summary's statistics; None without them."""
    try:
        with _reading(Path(path)) as f:
            summary = _reader(f).get_summary()
    except (RecordingError, OSError):
        return None
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)


@dataclass(frozen=True)
class EncodedImage:
    """One frame of a camera's topic, as recorded.

    Parameters
    ----------
    index : int
        Position in log-time order, from 0.
    t_s : float, s
        Log time after the origin the file records (the side topic's first frame), or after
        its own first frame when it records none.
    data : bytes
        The compressed image (JPEG, PNG …), for ``cv2.imdecode``.
    format : str
        What the message says it is (``jpeg``, ``png``, ``rgb8; jpeg compressed bgr8`` …).
    """

    index: int
    t_s: float
    data: bytes
    format: str


def read_images(path: Path) -> Iterator[EncodedImage]:
    """The compressed images of a one-topic MCAP (a split recording), in log-time order.

    ``services.media.video`` decodes them, with a video's checks.

    Raises
    ------
    RecordingError
        Not an MCAP, not readable, not one topic of compressed images, a message that is not
        the topic's type, or a frame whose time does not come after the one before it.
    """
    path = Path(path)
    with _reading(path) as f:
        reader = _reader(f)
        found = _topics(reader, f)
        if len(found) != 1:
            raise RecordingError(f"has {len(found)} topics, not the one camera's")
        (topic,) = found
        decode = _decoder(_find(found, topic, "topic"))
        origin = _origin(reader)
        last = None
        for index, (_, _, message) in enumerate(
            reader.iter_messages(log_time_order=_indexed(reader))
        ):
            if last is not None and message.log_time <= last:
                raise RecordingError(
                    f"frame {index} is logged at {message.log_time} ns, not after the frame "
                    f"before it ({last} ns); frame times must increase"
                )
            if origin is None:
                origin = message.log_time
            last = message.log_time
            decoded = decode(message.data)
            yield EncodedImage(
                index,
                (message.log_time - origin) / NS_PER_S,
                bytes(decoded.data),
                str(decoded.format),
            )


def _decoder(topic: _Topic) -> Any:
    """The topic's message decoder; a schema the libraries cannot parse is named as such, not
    taken for a corrupt file (their errors are not one type either)."""
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    for factory in (Ros2DecoderFactory(), ProtobufDecoderFactory()):
        try:
            decode = factory.decoder_for(topic.channel.message_encoding, topic.schema)
        except Exception as e:
            encoding = topic.schema.encoding if topic.schema is not None else "no"
            raise RecordingError(
                f"topic {topic.channel.topic}: its schema {topic.kind} ({encoding}) cannot be "
                f"read: {type(e).__name__}: {e}"
            ) from None
        if decode is not None:
            return decode
    raise RecordingError(f"topic {topic.channel.topic}: no decoder for {topic.kind}")


def _origin(reader: SeekingReader) -> int | None:
    for record in reader.iter_metadata():
        if record.name == ORIGIN_RECORD and ORIGIN_KEY in record.metadata:
            value = record.metadata[ORIGIN_KEY]
            if not value.isdigit():
                raise RecordingError(f"metadata {ORIGIN_RECORD}.{ORIGIN_KEY} is not a number")
            return int(value)
    return None
