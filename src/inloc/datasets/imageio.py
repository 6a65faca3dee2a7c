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

# EXIF orientation (tag 0x0112) -> the transform that shows the image upright (as PIL's exif_transpose)
_ORIENT = {
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.swapaxes(0, 1),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: a.swapaxes(0, 1)[::-1, ::-1],
    8: lambda a: np.rot90(a, 1),
}


def _header(path: Path) -> tuple[int, int, int]:
    """(stored width, stored height, EXIF orientation 1..8) from the file header, without decoding."""
    import warnings

    from PIL import Image

    if not path.is_file():
        raise InLocError("image file not found", path)
    if path.stat().st_size == 0:
        raise InLocError("image file is empty (0 bytes)", path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # PIL's DecompressionBombWarning: we resize big images on load
            with Image.open(path) as im:
                w, h = im.size
                try:
                    o = int(im.getexif().get(0x0112, 1))
                except Exception:  # a broken EXIF block is not a broken image
                    o = 1
    except Exception as e:  # PIL raises many types for a bad header
        raise InLocError(f"not a readable image ({type(e).__name__}: {e})", path) from None
    return int(w), int(h), (o if o in _ORIENT else 1)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of the image as ``read_rgb`` returns it (EXIF orientation applied), from the header."""
    w, h, o = _header(Path(path))
    return (h, w) if o >= 5 else (w, h)


def fit_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """(w, h) after shrinking so the long side is at most ``max_side`` (never enlarged)."""
    if not max_side or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def read_rgb(path: str | Path, max_side: int | None = None) -> np.ndarray:
    """HxWx3 uint8 RGB, upright (EXIF orientation applied, as ``image_size`` reports it); grayscale, 16-bit
    and RGBA files are converted (8-bit, alpha dropped). With ``max_side``, a larger image is shrunk
    (INTER_AREA) so its long side is ``max_side``; JPEGs are decoded at 1/2, 1/4 or 1/8 scale first
    (libjpeg DCT scaling), so a huge photo never needs its full-size pixels in memory. Raises InLocError
    for a missing, empty, truncated or undecodable file.

    The only image reader: size checks and pixels agree because both come from here (OpenCV's own EXIF
    handling is switched off: it is not applied by its reduced-scale decoders)."""
    path = Path(path)
    sw, sh, orient = _header(path)
    tw, th = fit_size(sw, sh, max_side)
    data = np.fromfile(str(path), dtype=np.uint8)
    if path.suffix.lower() in (".jpg", ".jpeg") and not _jpeg_complete(data):
        raise InLocError("JPEG is truncated (no end-of-image marker)", path)
    flag = cv2.IMREAD_COLOR
    for r, f in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if -(-sw // r) >= tw and -(-sh // r) >= th and (tw, th) != (sw, sh):
            flag = f
            break
    img = cv2.imdecode(data, flag | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise InLocError("cannot decode image (corrupt, truncated or unknown format)", path)
    if (img.shape[1], img.shape[0]) != (tw, th):
        img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(_ORIENT[orient](img)) if orient != 1 else img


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
