"""Materials of the synthetic building: procedural textures and scikit-image's bundled photographs.

All textures are float32 HxWx3 in *linear* RGB (0..1), tileable where they repeat, and deterministic
from the generator passed in. A material maps a box face to texture coordinates either by world
position (``size_m`` = metres per texture repeat: walls, floors, wood) or by stretching the texture
over the face (``size_m is None``: doors, posters, shelf fronts, people).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# skimage.data images that ship with the wheel (no download) and are colour photographs
PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "immunohistochemistry",
    "stereo_motorcycle",
    "colorwheel",
    "retina",
    "cat",
)


@dataclass(frozen=True)
class Material:
    name: str
    tex: np.ndarray  # HxWx3 float32 linear RGB
    size_m: tuple[float, float] | None  # metres per repeat (u, v); None = fit to the face


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.power(np.clip(x, 0, 1), 2.2).astype(np.float32)


def linear_to_srgb8(x: np.ndarray) -> np.ndarray:
    return (np.power(np.clip(x, 0, 1), 1 / 2.2) * 255 + 0.5).astype(np.uint8)


def fractal_noise(rng: np.random.Generator, h: int, w: int, beta: float = 2.0, channels: int = 1) -> np.ndarray:
    """Tileable 1/f^beta noise (FFT-filtered white noise), zero mean, unit std, HxWxC."""
    white = rng.standard_normal((channels, h, w))
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    n = np.fft.ifft2(np.fft.fft2(white) / f ** (beta / 2)).real
    n -= n.mean(axis=(1, 2), keepdims=True)
    n /= n.std(axis=(1, 2), keepdims=True) + 1e-12
    return np.moveaxis(n, 0, -1).astype(np.float32)


def _rgb(c) -> np.ndarray:
    return srgb_to_linear(np.asarray(c, np.float32))


def plain(rng, color, amp: float = 0.03, n: int = 128) -> np.ndarray:
    """Nearly uniform paint: low-texture walls (slight smooth noise only)."""
    return np.clip(_rgb(color) * (1 + amp * fractal_noise(rng, n, n, beta=3.0)), 0, 1)


def tiles(rng, color, grout, n: int = 128, grout_frac: float = 0.05, amp: float = 0.05) -> np.ndarray:
    """One square tile with a grout border (repeats with the world coordinates)."""
    t = plain(rng, color, amp, n)
    g = max(1, int(round(n * grout_frac)))
    t[:g], t[:, :g] = _rgb(grout), _rgb(grout)
    return t


def carpet(rng, c1, c2, n: int = 512) -> np.ndarray:
    """Two-colour mottled carpet (rich in texture: dense features match on it)."""
    a = fractal_noise(rng, n, n, beta=1.6)
    m = 1 / (1 + np.exp(-2.5 * a))
    fine = 1 + 0.12 * fractal_noise(rng, n, n, beta=0.5)
    return np.clip((_rgb(c1) * m + _rgb(c2) * (1 - m)) * fine, 0, 1)


def wood(rng, color, n: int = 256) -> np.ndarray:
    """Grain stretched along u."""
    g = fractal_noise(rng, n // 8, n, beta=2.0)
    g = np.repeat(g, 8, axis=0)
    return np.clip(_rgb(color) * (1 + 0.18 * g + 0.04 * fractal_noise(rng, n, n, beta=1.0)), 0, 1)


def door(rng, color, w: int = 96, h: int = 224) -> np.ndarray:
    """An identical panelled door (fit to the door face): frame, two panels, a handle."""
    t = wood(rng, color, 256)[:h, :w] if h <= 256 else wood(rng, color, 512)[:h, :w]
    dark = t * 0.6
    b = w // 10
    for y0, y1 in ((h // 12, h // 2 - b // 2), (h // 2 + b // 2, h - h // 12)):
        t[y0 : y0 + 2, b : w - b] = dark[y0 : y0 + 2, b : w - b]
        t[y1 - 2 : y1, b : w - b] = dark[y1 - 2 : y1, b : w - b]
        t[y0:y1, b : b + 2] = dark[y0:y1, b : b + 2]
        t[y0:y1, w - b - 2 : w - b] = dark[y0:y1, w - b - 2 : w - b]
    t[h // 2 - 3 : h // 2 + 3, w - 2 * b : w - b] = _rgb((0.8, 0.8, 0.75))
    return t


def books(rng, n_shelves: int = 5, w: int = 256, h: int = 320) -> np.ndarray:
    """Shelf front: boards and rows of books of random widths and colours."""
    board = _rgb((0.45, 0.32, 0.2))
    t = np.empty((h, w, 3), np.float32)
    t[:] = board
    rows = np.linspace(0, h, n_shelves + 1).astype(int)
    for r0, r1 in zip(rows[:-1], rows[1:]):
        widths = rng.integers(4, 14, size=64)
        edges = np.concatenate([[0], np.cumsum(widths)])
        edges = edges[edges < w - 4]
        cols = rng.random((len(edges), 3)) * 0.8 + 0.1
        idx = np.searchsorted(edges, np.arange(w), side="right") - 1
        heights = r1 - 5 - rng.integers(0, (r1 - r0) // 3 + 1, size=len(edges))
        yy = np.arange(r0 + 3, r1 - 5)[:, None]
        book = yy >= heights[idx][None, :]
        sl = t[r0 + 3 : r1 - 5]
        sl[book] = _rgb(cols[np.broadcast_to(idx, book.shape)[book]])
        sl[:, idx == len(edges) - 1] = board * 0.4
    return np.clip(t * (1 + 0.05 * fractal_noise(rng, h, w, beta=1.0)), 0, 1)


def person(rng, w: int = 64, h: int = 256) -> np.ndarray:
    """A people-sized occluder: head, shirt, trousers bands (fit to the box)."""
    t = np.empty((h, w, 3), np.float32)
    skin = _rgb(rng.choice([(0.85, 0.68, 0.55), (0.55, 0.38, 0.28), (0.95, 0.8, 0.7)]))
    t[: h // 8] = skin
    t[h // 8 : h // 2] = _rgb(rng.random(3) * 0.8 + 0.1)
    t[h // 2 :] = _rgb(rng.random(3) * 0.5 + 0.05)
    return np.clip(t * (1 + 0.08 * fractal_noise(rng, h, w, beta=1.5)), 0, 1)


def procedural_poster(rng, w: int = 256, h: int = 192) -> np.ndarray:
    """A colourful abstract print (blobs of colour with sharp edges)."""
    a = fractal_noise(rng, h, w, beta=2.2, channels=3)
    q = np.floor((a + 2.5) * 1.2) / 6
    return srgb_to_linear(np.clip(q, 0, 1))


def load_photo(name: str) -> np.ndarray:
    """A skimage.data colour photograph as linear float RGB (bundled with scikit-image: offline)."""
    import skimage.data

    im = getattr(skimage.data, name)()
    im = im[0] if isinstance(im, tuple) else im
    im = np.asarray(im)
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=2)
    im = im[..., :3].astype(np.float32)
    if im.max() > 1.5:
        im /= 255.0
    step = max(1, max(im.shape[:2]) // 512)  # keep textures small: posters are < 1.5 m wide
    return srgb_to_linear(np.ascontiguousarray(im[::step, ::step]))


def sample_texture(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup at texture coordinates (u right, v down) in repeats (tiled) or 0..1 (fit)."""
    tex = mat.tex
    h, w = tex.shape[:2]
    flat = tex.reshape(-1, 3)
    x, y = u * np.float32(w) - np.float32(0.5), v * np.float32(h) - np.float32(0.5)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    if mat.size_m is None:  # fit: clamp at the face border
        xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
        ya, yb = np.clip(y0, 0, h - 1) * w, np.clip(y0 + 1, 0, h - 1) * w
    else:  # tiled: wrap
        xa, xb = np.mod(x0, w), np.mod(x0 + 1, w)
        ya, yb = np.mod(y0, h) * w, np.mod(y0 + 1, h) * w
    top = flat[ya + xa] * (1 - fx) + flat[ya + xb] * fx
    bot = flat[yb + xa] * (1 - fx) + flat[yb + xb] * fx
    return top * (1 - fy) + bot * fy
