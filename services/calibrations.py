"""Stereo calibrations made by the service (``calibration_id``, docs/rig-and-metadata.md).

Two ways in, one table: checkerboard images of both cameras, uploaded as a ZIP with the board's
description and calibrated by :func:`pipeline.calibration.calibrate_stereo`; or an anipose
``calibration.toml`` imported as it is. Either stores the metadata's ``cameras``, which an
experiment's metadata then names by ``calibration_id``.

**Placing the rig.** The cameras stay in the calibration's own world: the one the board
defines (see :mod:`pipeline.calibration`), or anipose's (its first camera's frame). An
optional ``base_frame`` (docs/rig-and-metadata.md: ``{"R", "t_mm"}``, X_world = R·X_base + t_mm)
says where the
actuator stands in it; it is stored with the calibration, and every run on it moves the
cameras by it into the base frame unless the run's metadata gives its own ``base_frame`` or
``base_points_px``. Without one, a checkerboard's world is the base frame (the board's
``base_pair`` stood at the clamp), checked to have the clamp in front of both cameras; an
anipose file's is its first camera's, so it is only checked to have its two cameras see
something in common, and each run on it says where the actuator stands (or is refused). A
calibration takes no ``base_points_px``: clicks need a frame of the actuator at rest in both
views, which checkerboard images and a calibration file lack; a run's metadata has its
videos' first frames, and takes them there.

**The ZIP.** Its top level holds two folders, ``side/`` and ``iso/``, of PNG or JPEG images;
the two folders' images pair by sorted name (``side/03.png`` with the third of ``iso/``, so
name them alike). Directory entries and macOS's metadata (``__MACOSX/``, ``._*``,
``.DS_Store``) are ignored; anything else is refused. The archive is read straight from the
blob store, member by member, and never extracted to disk, yet member names that climb out of
their folder are refused all the same: such an archive is not a calibration set. So are
archives of more than ``MAX_MEMBERS`` entries, members over ``MAX_MEMBER_BYTES``, members or
archives that inflate more than ``MAX_RATIO`` times (zip bombs; images are compressed
already, so real ones inflate about once), and images of more pixels than the limits below,
found from their headers before anything is decoded.
"""

from __future__ import annotations

import re
import struct
import uuid
import zipfile
import zlib
from collections.abc import Mapping
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from sqlalchemy.orm import Session

from pipeline.calibration import calibrate_stereo, cameras_from_anipose_toml
from pipeline.camera import CalibrationError, Camera, check_distances
from pipeline.lazy import lazy
from pipeline.rig import BaseFrame, check_common_view
from services.errors import Invalid, NotFound, UnsupportedMedia
from services.media.video import jpeg_size
from services.metadata import BaseFrameModel, another_world, check_in_front
from services.storage.db import utcnow
from services.storage.models import Calibration

if TYPE_CHECKING:  # handed in by the route
    from services.storage.blobs import BlobStore
    from services.storage.uploads import UploadedFile

cv2 = lazy("cv2")

CAMERAS = ("side", "iso")
MAX_MEMBERS = 200
MAX_MEMBER_BYTES = 50 * 1024**2
#: uncompressed / compressed size, per member and for the whole archive
MAX_RATIO = 100
#: pixels of one image (a video frame's most, HELIXLAB_MAX_FRAME_PIXELS' default: the images
#: calibrate the cameras that film the runs), and of all images together (decoded as 8-bit grey,
#: one byte each; 64 pairs of 2 megapixels): read from every member's header before any is
#: decoded. Ten 10 000 × 10 000 PNGs of one colour fit in a 1 MB ZIP and take a minute and
#: gigabytes to decode and search for corners
MAX_IMAGE_PIXELS = 4096 * 4096
MAX_TOTAL_PIXELS = 1 << 28
#: what is read of a member for its header first: a JPEG's frame header follows its EXIF and
#: ICC segments (a member without one in this prefix is read whole)
HEADER_BYTES = 256 * 1024
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

_PNG = b"\x89PNG\r\n\x1a\n"
_IMAGE_LIST = re.compile(r"\b(side|iso)_images\[([0-9, ]+)\]")

Finite = Annotated[float, Field(allow_inf_nan=False)]
Count = Annotated[int, Field(ge=2, le=1000)]


class Board(BaseModel):
    """The ``board`` part of a calibration upload: the checkerboard and where it stood."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    inner_corners: tuple[Count, Count] = Field(
        description="(cols, rows): inner corners per row and per column, of different parity "
        "(9 × 6, not 8 × 6)"
    )
    square_mm: Finite = Field(gt=0, le=10_000, description="side of a square, mm")
    base_pair: int = Field(
        0,
        ge=0,
        description="the image pair (by sorted name, from 0) shot with the board at the clamp; "
        "it places the base frame",
    )
    board_plane: Literal["xz", "xy"] = Field(
        "xz",
        description="xz: upright in the bending plane, face towards the side camera; "
        "xy: flat in the spiral's plane, face up",
    )
    board_origin_mm: tuple[Finite, Finite, Finite] = Field(
        (0.0, 0.0, 0.0), description="the board's origin (top-left inner corner) in the base frame"
    )

    @field_validator("inner_corners")
    @classmethod
    def _parity(cls, value: tuple[int, int]) -> tuple[int, int]:
        cols, rows = value
        if (cols - rows) % 2 == 0:
            raise ValueError(
                f"a board of {cols} × {rows} inner corners looks the same turned half round; "
                f"use counts of different parity (e.g. {cols} × {rows + 1})"
            )
        return value


def _fields(error: ValidationError, root: str) -> Invalid:
    """A refusal naming each bad field under ``root`` (``board.square_mm: …``)."""
    parts = []
    for item in error.errors():
        where = ".".join([root, *(str(p) for p in item["loc"])])
        parts.append(f"{where}: {item['msg'].removeprefix('Value error, ')}")
    return Invalid("; ".join(parts))


def parse_board(text: str) -> Board:
    """The ``board`` JSON, validated; :class:`Invalid` naming each bad field (``board.…``)."""
    try:
        return Board.model_validate_json(text)
    except ValidationError as e:
        raise _fields(e, "board") from None


# -- the ZIP --------------------------------------------------------------------------------


def _image_header(data: bytes) -> tuple[str, int, int] | None:
    """``(format, width, height)`` from a PNG's or JPEG's header, or None if it is neither."""
    if data.startswith(_PNG) and data[12:16] == b"IHDR" and len(data) >= 24:
        width, height = struct.unpack(">II", data[16:24])
        return "PNG", width, height
    size = jpeg_size(data)
    return None if size is None else ("JPEG", *size)


def _shown(name: str) -> str:
    return repr(name if len(name) <= 120 else name[:120] + "…")


def _member_camera(name: str) -> str | None:
    """Which camera's folder a member is in; None for entries to ignore. Invalid if neither."""
    shown = _shown(name)
    parts = name.split("/")
    if (
        "\x00" in name
        or "\\" in name
        or name.startswith("/")
        or re.match(r"[A-Za-z]:", name)
        or ".." in parts
    ):
        raise Invalid(f"images: member {shown} has an unsafe path (absolute or with '..')")
    if name.endswith("/") or parts[0] == "__MACOSX" or parts[-1].startswith("."):
        return None
    if parts[0] not in CAMERAS or len(parts) < 2:
        raise Invalid(
            f"images: member {shown} is not in side/ or iso/ (the ZIP's top level holds the "
            "folders side/ and iso/ of image files)"
        )
    if not parts[-1].lower().endswith(IMAGE_SUFFIXES):
        raise Invalid(f"images: member {shown} is not a PNG or JPEG image (.png, .jpg, .jpeg)")
    return parts[0]


def _members(archive: zipfile.ZipFile, archive_bytes: int) -> dict[str, list[zipfile.ZipInfo]]:
    """Each camera's image members, sorted by name; every limit of the module docstring."""
    infos = archive.infolist()
    if len(infos) > MAX_MEMBERS:
        raise Invalid(f"images: the ZIP has {len(infos)} members, more than {MAX_MEMBERS}")
    members: dict[str, list[zipfile.ZipInfo]] = {name: [] for name in CAMERAS}
    for info in infos:
        camera = _member_camera(info.filename)
        if camera is None:
            continue
        name = _shown(info.filename)
        if info.flag_bits & 0x1:
            raise Invalid(f"images: member {name} is encrypted")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise Invalid(
                f"images: member {name} uses compression method {info.compress_type}; "
                "use stored or deflate"
            )
        if info.file_size > MAX_MEMBER_BYTES:
            raise Invalid(
                f"images: member {name} is {info.file_size} bytes uncompressed, more than "
                f"{MAX_MEMBER_BYTES}"
            )
        if info.file_size > MAX_RATIO * max(info.compress_size, 1):
            raise Invalid(
                f"images: member {name} inflates from {info.compress_size} to {info.file_size} "
                f"bytes, more than {MAX_RATIO} times (a zip bomb?)"
            )
        members[camera].append(info)
    # members that overlap in the archive each look harmless; their sum does not
    total = sum(info.file_size for info in infos)
    if total > MAX_RATIO * max(archive_bytes, 1):
        raise Invalid(
            f"images: the ZIP's members add up to {total} bytes from {archive_bytes}, more than "
            f"{MAX_RATIO} times its size (a zip bomb?)"
        )
    for found in members.values():
        found.sort(key=lambda info: info.filename)
    counts = {camera: len(found) for camera, found in members.items()}
    if counts["side"] == 0 or counts["iso"] == 0:
        raise Invalid(
            f"images: the ZIP has {counts['side']} image(s) in side/ and {counts['iso']} in "
            "iso/; both folders need the images of every pair"
        )
    if counts["side"] != counts["iso"]:
        raise Invalid(
            f"images: {counts['side']} images in side/ and {counts['iso']} in iso/; they pair "
            "by sorted name, so both need the same number"
        )
    return members


def _decode(archive: zipfile.ZipFile, info: zipfile.ZipInfo, pixels: int) -> np.ndarray:
    """One member as an 8-bit grey image; ``pixels`` is the count decoded before it."""
    name = _shown(info.filename)
    try:
        with archive.open(info) as member:
            data = member.read(MAX_MEMBER_BYTES + 1)
    except (zipfile.BadZipFile, zlib.error, EOFError) as e:
        raise Invalid(f"images: member {name} cannot be read: {e}") from None
    header = _image_header(data)
    if header is None:
        raise Invalid(f"images: member {name} is not a PNG or JPEG image")
    kind, width, height = header
    if width * height > MAX_IMAGE_PIXELS:
        raise Invalid(
            f"images: member {name} is {width}×{height} px, more than {MAX_IMAGE_PIXELS} pixels"
        )
    if pixels + width * height > MAX_TOTAL_PIXELS:
        raise Invalid(f"images: the images have more than {MAX_TOTAL_PIXELS} pixels in all")
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise Invalid(f"images: member {name} cannot be decoded as a {kind} image")
    return image


def _check_headers(archive: zipfile.ZipFile, members: Mapping[str, list[zipfile.ZipInfo]]) -> None:
    """Refuse images of more pixels than :data:`MAX_IMAGE_PIXELS` each or
    :data:`MAX_TOTAL_PIXELS` together, from their headers, before any is decoded."""
    total = 0
    for info in (info for camera in CAMERAS for info in members[camera]):
        name = _shown(info.filename)
        try:
            with archive.open(info) as member:
                data = member.read(HEADER_BYTES)
                header = _image_header(data)
                if header is None and len(data) == HEADER_BYTES:
                    header = _image_header(data + member.read(MAX_MEMBER_BYTES))
        except (zipfile.BadZipFile, zlib.error, EOFError) as e:
            raise Invalid(f"images: member {name} cannot be read: {e}") from None
        if header is None:
            raise Invalid(f"images: member {name} is not a PNG or JPEG image")
        _, width, height = header
        if width * height > MAX_IMAGE_PIXELS:
            raise Invalid(
                f"images: member {name} is {width}×{height} px, more than the "
                f"{MAX_IMAGE_PIXELS} pixels an image may have"
            )
        total += width * height
        if total > MAX_TOTAL_PIXELS:
            raise Invalid(
                f"images: the images have more than the {MAX_TOTAL_PIXELS} pixels a "
                f"calibration may decode in all (at {name})"
            )


def read_images(blobs: BlobStore, images_zip: UploadedFile) -> dict[str, tuple[list, list[str]]]:
    """The upload's images per camera, in pair order, with their member names.

    Returns
    -------
    dict
        ``{"side": (images, names), "iso": (images, names)}``, images ``(H, W) uint8``.

    Raises
    ------
    UnsupportedMedia
        415 when the upload is not a ZIP.
    Invalid
        422 for every refusal of the module docstring, naming the member.
    """
    out: dict[str, tuple[list, list[str]]] = {}
    with blobs.open(images_zip.blob.digest) as file:
        try:
            archive = zipfile.ZipFile(file)
        except (zipfile.BadZipFile, EOFError):
            raise UnsupportedMedia("images: not a ZIP archive") from None
        with archive:
            members = _members(archive, images_zip.blob.size)
            _check_headers(archive, members)
            pixels = 0
            for camera in CAMERAS:
                images = []
                for info in members[camera]:
                    images.append(_decode(archive, info, pixels))
                    pixels += images[-1].size
                out[camera] = (images, [info.filename for info in members[camera]])
    return out


# -- the calibrations -----------------------------------------------------------------------


def _named(message: str, names: Mapping[str, list[str]]) -> str:
    """A pipeline message with ``side_images[1, 3]`` written as the members' names."""

    def members(match: re.Match) -> str:
        camera, indices = match.group(1), match.group(2)
        listed = names[camera]
        return ", ".join(
            listed[int(i)] if int(i) < len(listed) else f"{camera}_images[{i}]"
            for i in indices.split(",")
        )

    return _IMAGE_LIST.sub(members, message)


def parse_base_frame(text: str | None) -> BaseFrame | None:
    """The optional ``base_frame`` JSON, validated; :class:`Invalid` naming each bad field."""
    if text is None:
        return None
    try:
        model = BaseFrameModel.model_validate_json(text)
    except ValidationError as e:
        raise _fields(e, "base_frame") from None
    return BaseFrame.from_dict(model.model_dump())


def _check_placed(cameras: Mapping[str, Camera], base_frame: BaseFrame | None, field: str) -> None:
    """Refuse a calibration that puts the clamp, its base frame's origin, behind a camera or
    at a distance no bench has (a calibration in metres); ``field`` names what made the
    cameras (their world is the base frame without one)."""
    placed = cameras if base_frame is None else base_frame.place(cameras)
    try:
        check_in_front(placed)
        check_distances(placed)
    except CalibrationError as e:
        if base_frame is None:
            raise Invalid(f"{field}: {e}; {another_world('base_frame')}") from None
        raise Invalid(f"base_frame: placed by it, {e}") from None


def _store(
    session: Session,
    cameras: Mapping[str, Camera],
    report: dict[str, Any],
    base_frame: BaseFrame | None,
) -> Calibration:
    calibration = Calibration(
        id=str(uuid.uuid4()),
        cameras={name: cameras[name].to_dict() for name in CAMERAS},
        report=report,
        base_frame=None if base_frame is None else base_frame.to_dict(),
        created_at=utcnow(),
    )
    session.add(calibration)
    session.flush()
    return calibration


def create_calibration(
    session: Session,
    blobs: BlobStore,
    board_text: str,
    images_zip: UploadedFile,
    base_frame_text: str | None = None,
) -> Calibration:
    """A stereo calibration from a ZIP of checkerboard image pairs (module docstring).

    Parameters
    ----------
    session : Session
        Flushed, not committed: the caller owns the transaction.
    blobs : BlobStore
        Holds the upload.
    board_text : str
        The ``board`` JSON (:class:`Board`).
    images_zip : UploadedFile
        The ``images`` ZIP in the store.
    base_frame_text : str, optional
        The ``base_frame`` JSON: where the actuator stands in the board's world (module
        docstring).

    Returns
    -------
    Calibration
        ``cameras`` the metadata's object; ``report`` how it was made: ``source: "checkerboard"``,
        the RMS figures (``rms_px``, ``per_image_rms_px``), ``pairs_used``, ``not_found``,
        ``base_pair``, ``board``, the member ``images`` per camera in pair order and the ZIP's
        ``images_digest``.

    Raises
    ------
    Invalid
        A bad board field (named), a refused ZIP or image (named), a base pair that is not a
        pair, or a calibration that cannot be made (too few boards found, RMS over 1 px, …:
        the pipeline's reason, with image names), or one that puts the base frame's origin
        behind a camera (named); a bad ``base_frame`` (named), or one that puts the clamp
        behind a camera.
    UnsupportedMedia
        415 when ``images`` is not a ZIP.
    """
    board = parse_board(board_text)
    base_frame = parse_base_frame(base_frame_text)
    images = read_images(blobs, images_zip)
    names = {camera: images[camera][1] for camera in CAMERAS}
    pairs = len(names["side"])
    if board.base_pair >= pairs:
        raise Invalid(f"board.base_pair: {board.base_pair} is not an image pair (0–{pairs - 1})")
    try:
        result = calibrate_stereo(
            images["side"][0],
            images["iso"][0],
            board.inner_corners,
            board.square_mm,
            board.base_pair,
            board_plane=board.board_plane,
            board_origin_mm=board.board_origin_mm,
        )
    except CalibrationError as e:
        raise Invalid(f"calibration: {_named(str(e), names)}") from None
    # the board's origin, or the base frame given, may put the actuator anywhere
    _check_placed(result.cameras, base_frame, "calibration")
    report = {key: value for key, value in result.to_dict().items() if key != "cameras"}
    report = {
        "source": "checkerboard",
        **report,
        "images": names,
        "images_digest": images_zip.blob.digest,
    }
    return _store(session, result.cameras, report, base_frame)


def import_anipose(
    session: Session,
    toml_text: str,
    side: str,
    iso: str,
    base_frame: Mapping[str, Any] | None = None,
) -> Calibration:
    """A calibration from an anipose ``calibration.toml``, its cameras as they are.

    The file's translations are read as mm and its cameras kept in its world frame
    (:func:`pipeline.calibration.cameras_from_anipose_toml`): anipose's is its first camera's.
    ``base_frame`` (docs/rig-and-metadata.md, validated) says where the actuator stands in that
    world; without
    it, each run on the calibration says so (its metadata's ``base_frame`` or
    ``base_points_px``), or its cameras must have the base frame as their world (checked
    then). ``report`` says it was imported (``source: "anipose"``) and which tables were the
    side and iso cameras.

    Raises
    ------
    Invalid
        ``anipose_toml: …`` with the file's fault (not TOML, no such camera, bad field, two
        cameras that see nothing in common); ``base_frame: …`` when the base frame puts the
        clamp behind a camera.
    """
    frame = None if base_frame is None else BaseFrame.from_dict(base_frame)
    try:
        cameras = cameras_from_anipose_toml(toml_text, side=side, iso=iso)
    except CalibrationError as e:
        raise Invalid(f"anipose_toml: {e}") from None
    if frame is None:
        # the file's world is anipose's, its first camera's: where the actuator stands in it is
        # for the runs to say (base_frame or base_points_px), and checked then
        try:
            check_common_view(cameras["side"], cameras["iso"])
        except CalibrationError as e:
            raise Invalid(f"anipose_toml: {e}") from None
    else:
        _check_placed(cameras, frame, "anipose_toml")
    return _store(session, cameras, {"source": "anipose", "side": side, "iso": iso}, frame)


def get_calibration(session: Session, calibration_id: str) -> Calibration:
    calibration = session.get(Calibration, calibration_id)
    if calibration is None:
        raise NotFound(f"no calibration {calibration_id}")
    return calibration
