"""Prove at validate time that a file is a video, before a model loads or an arm moves.

FFmpeg opens almost anything: its tty demuxer renders ~640 bytes of text as a 640x400
"video" in which the detector sees nobody, so the arm would be told NORMAL. OpenCV does not
say which demuxer it used, so the file must first start like a known video container, then
give a decodable first frame of a sane shape and a usable frame rate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

MIN_SIDE, MAX_SIDE = 16, 16384
"""Pixels: a first frame outside this on either side is not footage."""
MAX_FPS = 1000.0
HEAD_BYTES = 512


def _mp4(h: bytes) -> bool:
    return h[4:8] in (b"ftyp", b"moov", b"mdat", b"free", b"wide", b"skip", b"pnot")


def _mpeg_ts(h: bytes) -> bool:
    return any(
        len(h) > start + 2 * size and all(h[start + k * size] == 0x47 for k in range(3))
        for start, size in ((0, 188), (4, 192))
    )


CONTAINERS: dict[str, Callable[[bytes], bool]] = {
    "MP4/MOV": _mp4,
    "AVI": lambda h: h[:4] == b"RIFF" and h[8:12] == b"AVI ",
    "Matroska/WebM": lambda h: h[:4] == b"\x1a\x45\xdf\xa3",
    "MPEG-TS": _mpeg_ts,
    "MPEG-PS": lambda h: h[:4] in (b"\x00\x00\x01\xba", b"\x00\x00\x01\xb3"),
    "GIF": lambda h: h[:6] in (b"GIF87a", b"GIF89a"),
    "FLV": lambda h: h[:3] == b"FLV",
    "Ogg": lambda h: h[:4] == b"OggS",
    "ASF/WMV": lambda h: h[:8] == b"\x30\x26\xb2\x75\x8e\x66\xcf\x11",
}
"""Container name -> a test of the file's first bytes."""


def container_of(head: bytes) -> str | None:
    return next((name for name, matches in CONTAINERS.items() if matches(head)), None)


def check_video(path: Path, fps: float | None) -> None:
    """Raise ValueError saying why `path` is not a replayable video; `fps` overrides the file's."""
    if not path.exists():
        raise ValueError(f"video file not found: {path}")
    if not path.is_file():
        raise ValueError(f"{path} is not a regular file (a directory, FIFO or device)")
    info = path.stat()
    try:
        reported = _probe(str(path.resolve()), info.st_size, info.st_mtime_ns)
    except ValueError as exc:
        raise ValueError(f"{path} {exc}") from None
    if fps is None and not 0 < reported <= MAX_FPS:
        raise ValueError(f"{path} reports no usable frame rate (got {reported:g}); set fps")


@lru_cache(maxsize=16)
def _probe(path: str, size: int, mtime_ns: int) -> float:
    """The file's reported frame rate (nan if none), once it proved to be a video."""
    if size == 0:
        raise ValueError("is empty, not a video")
    with open(path, "rb") as file:
        head = file.read(HEAD_BYTES)
    container = container_of(head)
    if container is None:
        raise ValueError(
            "is not a video file: its first bytes match no known container "
            f"({', '.join(CONTAINERS)})"
        )
    import cv2

    cap = cv2.VideoCapture(path)
    try:
        if not cap.isOpened():
            raise ValueError(f"starts like {container} but cannot be opened (truncated?)")
        ok, first = cap.read()
        reported = float(cap.get(cv2.CAP_PROP_FPS) or math.nan)
    finally:
        cap.release()
    if not ok or first is None:
        raise ValueError("has no decodable first frame (truncated, or an unknown codec?)")
    _sane_shape(first.shape)
    return reported if math.isfinite(reported) else math.nan


def _sane_shape(shape: tuple[int, ...]) -> None:
    colour = len(shape) == 3 and shape[2] == 3
    if not colour or not all(MIN_SIDE <= side <= MAX_SIDE for side in shape[:2]):
        raise ValueError(
            f"has a first frame of shape {shape}, expected height and width in "
            f"[{MIN_SIDE}, {MAX_SIDE}] and 3 colour channels"
        )
