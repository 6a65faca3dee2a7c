"""Image and small-file I/O at the edge, with errors that name the file (OpenCV underneath)."""
from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..errors import InLocError


def read_rgb(path: str | Path) -> np.ndarray:
    """HxWx3 uint8 RGB; raises InLocError for a missing, truncated or undecodable file."""
    path = Path(path)
    if not path.is_file():
        raise InLocError("image file not found", path)
    return decode_rgb(np.fromfile(str(path), dtype=np.uint8), path)


def decode_rgb(data: bytes | np.ndarray, name: str | Path | None = None) -> np.ndarray:
    """Encoded image bytes (JPEG, PNG, ... as OpenCV reads them; EXIF orientation applied) -> HxWx3 uint8
    RGB; raises InLocError naming ``name`` for empty, corrupt or truncated data."""
    data = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise InLocError("cannot decode image (corrupt, truncated or unknown format)", name)
    if data[:3].tobytes() == b"\xff\xd8\xff" and not _jpeg_complete(data):  # JPEG by its magic bytes
        raise InLocError("JPEG is truncated (no end-of-image marker)", name)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _jpeg_complete(data: np.ndarray) -> bool:
    tail = data[-64:].tobytes()
    return b"\xff\xd9" in tail


def read_depth_png(path: str | Path) -> np.ndarray:
    """uint16 depth PNG as stored (no scaling)."""
    path = Path(path)
    if not path.is_file():
        raise InLocError("depth file not found", path)
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise InLocError("cannot decode depth image", path)
    if d.ndim != 2 or d.dtype != np.uint16:
        raise InLocError(f"depth must be a single-channel uint16 PNG, got {d.dtype} {d.shape}", path)
    return d


def write_rgb(path: str | Path, rgb: np.ndarray, quality: int = 95) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise InLocError("cannot encode image", path)
    with atomic_path(path) as tmp:
        buf.tofile(str(tmp))


def write_depth_png(path: str | Path, depth_u16: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp) + ".png", np.asarray(depth_u16, np.uint16)):
            raise InLocError("cannot write depth PNG", path)
        os.replace(str(tmp) + ".png", tmp)


def read_matrix(path: str | Path, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A whitespace-separated numeric text matrix; checks shape and finiteness."""
    path = Path(path)
    if not path.is_file():
        raise InLocError("file not found", path)
    try:
        M = np.loadtxt(str(path), ndmin=2)
    except ValueError as e:
        raise InLocError(f"not a numeric matrix ({e})", path) from None
    if shape is not None and M.shape != shape:
        raise InLocError(f"expected a {shape} matrix, got {M.shape}", path)
    if not np.all(np.isfinite(M)):
        raise InLocError("matrix contains NaN or inf", path)
    return M


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path beside ``path``; renamed onto it only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
