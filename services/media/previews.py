"""A video's first frame as a PNG, for the web page's upload form (docs/rig-and-metadata.md,
placing the rig).

The page shows each chosen video's first frame so that the user can click the clamp, the rest
tip and the start of a markerless track on it. A browser decodes H.264, VP9 and AV1 itself,
but not MPEG-4 Part 2 (OpenCV's ``mp4v``, what ``helixlab synth`` writes) nor many codecs labs
record in; for those it sends the file here, and gets back the very frame the pipeline will
see, decoded by the same reader (``services.media.video``), at the video's own size.

The upload is streamed to a scratch folder of its own (the system's temporary folder,
``TMPDIR``), never into the blob store, and removed with the folder once the frame is encoded:
a preview leaves nothing behind.
"""

from __future__ import annotations

import tempfile
from itertools import islice
from pathlib import Path

import anyio.to_thread
import numpy as np
from starlette.requests import Request

from pipeline.lazy import lazy
from services.errors import BlobStoreError, Invalid, UnsupportedMedia
from services.media.video import VideoError, VideoLimits, read_frames
from services.storage.blobs import BlobStore
from services.storage.uploads import read_multipart

cv2 = lazy("cv2")

#: the multipart field that carries the video
FIELD = "video"
# frames decoded before answering: the upload's own probe (``check_start``) refuses a file of
# fewer than 2, and a preview should not accept what the upload then refuses
_FRAMES_CHECKED = 2


def first_frame(path: Path, limits: VideoLimits | None = None) -> np.ndarray:
    """The first frame of a video, once a second one has decoded too.

    Parameters
    ----------
    path : Path
        A video file (any container and codec OpenCV's FFmpeg reads, or one camera's MCAP).
    limits : VideoLimits, optional
        What the video may cost (the settings'); their defaults when left out.

    Returns
    -------
    image : (height, width, 3) uint8
        BGR pixels of frame 0, as the pipeline's tracker sees it.

    Raises
    ------
    VideoError
        Not a video, fewer than 2 frames decode, or over the video limits (``VideoLimits``).
    """
    frames = read_frames(path, limits=limits)
    try:
        # the reader raises, with its reason, for a file that yields fewer than 2 frames
        decoded = list(islice(frames, _FRAMES_CHECKED))
    finally:
        frames.close()  # releases the decoder now, not when the generator is collected
    return decoded[0].image


def png(image: np.ndarray) -> bytes:
    """``image`` (BGR, uint8) encoded losslessly as PNG bytes."""
    ok, encoded = cv2.imencode(".png", image)
    if not ok:  # only an empty or non-uint8 image fails, which a decoded frame is not
        raise ValueError(f"cannot encode an image of shape {image.shape} as PNG")
    return encoded.tobytes()


async def first_frame_png(request: Request, max_file_bytes: int, limits: VideoLimits) -> bytes:
    """Stream the request's multipart ``video`` to a scratch file, and answer its first frame.

    Parameters
    ----------
    request : starlette.requests.Request
        A multipart/form-data request with one file field, ``video``, whose body is unread.
    max_file_bytes : int
        The upload limit (``HELIXLAB_MAX_UPLOAD_BYTES``).
    limits : VideoLimits
        What the video may cost to decode (``HELIXLAB_MAX_VIDEO_FRAMES``, ``…_FRAME_PIXELS``).

    Returns
    -------
    bytes
        The first frame as PNG, at the video's size.

    Raises
    ------
    ServiceError
        As ``read_multipart``: 415 not multipart, 400 malformed, 413 over the limit, 422 no
        ``video`` field; 415 when the file is not a video; 422 when it is one that cannot
        serve (a single frame, over the frame or pixel limits); 503 without temporary space.
    """
    try:
        scratch = tempfile.TemporaryDirectory(prefix="helixlab-preview-")
    except OSError as e:
        raise BlobStoreError(f"no temporary folder for the preview ({e.strerror or e})") from e
    with scratch as folder:
        store = BlobStore(Path(folder))
        upload = await read_multipart(
            request,
            store,
            file_fields={FIELD},
            json_fields=set(),
            max_file_bytes=max_file_bytes,
            max_json_bytes=0,
        )
        path = store.path(upload.files[FIELD].blob.digest)
        try:
            image = await anyio.to_thread.run_sync(first_frame, path, limits)
        except VideoError as e:
            kind = UnsupportedMedia if e.reason.startswith("not a video") else Invalid
            # the reason alone: the scratch path means nothing to the client
            raise kind(f"{FIELD}: {e.reason}") from None
        return await anyio.to_thread.run_sync(png, image)
