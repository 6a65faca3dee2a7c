"""Point-cloud rendering for DensePV: project coloured points, z-buffer, nearest point wins.

The render camera is the query camera scaled by ``render_scale`` (paper: 1/8 of 4032x3024 = 504x378).
Vectorised: one ``np.minimum.at`` into the depth buffer over linear pixel indices, then the points whose
depth equals the buffer value write their colour (ties are broken arbitrarily, they have equal depth).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

from .. import kernels
from ..config import PVConfig
from ..errors import InLocError
from ..geometry import Camera, Pose

NEAR = 1e-3  # m: points closer than this to the camera centre are dropped (no division blow-up)


@dataclass(frozen=True)
class Rendering:
    rgb: np.ndarray  # HxWx3 uint8 (0 where no point)
    depth: np.ndarray  # HxW float32 z-depth, inf where no point
    mask: np.ndarray  # HxW bool, pixels that received a point

    @property
    def mask_fraction(self) -> float:
        return float(self.mask.mean()) if self.mask.size else 0.0


def empty_rendering(camera: Camera) -> Rendering:
    h, w = camera.height, camera.width
    return Rendering(np.zeros((h, w, 3), np.uint8), np.full((h, w), np.inf, np.float32), np.zeros((h, w), bool))


def render_scale(camera: Camera, cfg: PVConfig) -> float:
    """Scale of the query image at which DensePV renders and compares.

    ``cfg.render_scale`` if set (paper preset: 1/8); otherwise the scale giving about
    ``cfg.render_target_pixels`` pixels (default 504*378, the paper's 1/8 of a 4032x3024 query), never
    above 1: a 4032x3024 query -> 1/8 (504x378), a 640x480 query -> 0.7875 (504x378), a 320x240 one -> 1.
    """
    if cfg.render_scale is not None:
        if not 0 < cfg.render_scale <= 1:
            raise InLocError(f"pv.render_scale must be in (0, 1], got {cfg.render_scale}")
        return float(cfg.render_scale)
    return float(min(1.0, np.sqrt(cfg.render_target_pixels / (camera.width * camera.height))))


def render_camera(camera: Camera, cfg: PVConfig) -> Camera:
    """The query camera at the DensePV render scale."""
    s = render_scale(camera, cfg)
    return camera if s == 1.0 else camera.scaled_by(s)


_local = threading.local()


def _scratch(n: int) -> np.ndarray:
    """An int64 work array of ``n`` items, kept per thread across calls: a fresh one of ~10 MB a rendering
    would cost a page fault per 4 KB page."""
    buf = getattr(_local, "buf", None)
    if buf is None or len(buf) < n:
        buf = _local.buf = np.empty(max(n, 1), np.int64)
    return buf[:n]


@kernels.jit
def _zbuffer_kernel(p, rgb, w, h, splat, near, depth, img, where):
    """Compiled twin of ``render_points``' numpy path: projected points ``p`` (N, 3) float32 (u z, v z, z)
    with colours ``rgb`` (N, 3) uint8 into ``depth`` (H*W,) float32, inf, and ``img`` (H*W, 3) uint8, zeros;
    points with z <= ``near`` are dropped. ``where``: scratch, each drawn point's pixel, v * w + u (splat 1)
    or (v0 + r) << 32 | (u0 + r) in the splat-padded image; -1 = not drawn."""
    r = splat // 2
    one = np.float32(1.0)
    lo_u, hi_u = np.float32(-r - 0.5), np.float32(w + r - 0.5)
    lo_v, hi_v = np.float32(-r - 0.5), np.float32(h + r - 0.5)
    for i in range(p.shape[0]):  # 1: the nearest depth per pixel
        z = p[i, 2]
        inv = one / z
        x, y = p[i, 0] * inv, p[i, 1] * inv
        if not (z > near and x >= lo_u and x < hi_u and y >= lo_v and y < hi_v):
            where[i] = -1
            continue
        u0 = min(max(np.int64(np.rint(x)), -r), w - 1 + r)
        v0 = min(max(np.int64(np.rint(y)), -r), h - 1 + r)
        if splat == 1:  # (the general loops below run ~2x slower for one pixel)
            k = v0 * w + u0
            where[i] = k
            if z < depth[k]:
                depth[k] = z
            continue
        where[i] = ((v0 + r) << 32) | (u0 + r)  # (no division to decode it: ~25 cycles each)
        for v in range(max(v0 - r, 0), min(v0 - r + splat, h)):
            for u in range(max(u0 - r, 0), min(u0 - r + splat, w)):
                if z < depth[v * w + u]:
                    depth[v * w + u] = z
    for i in range(p.shape[0]):  # 2: the colours of the points at that depth, in order (the last wins)
        c = where[i]
        if c < 0:
            continue
        z = p[i, 2]
        if splat == 1:
            if z == depth[c]:
                img[c, 0], img[c, 1], img[c, 2] = rgb[i, 0], rgb[i, 1], rgb[i, 2]
            continue
        v0, u0 = (c >> 32) - r, (c & 0xFFFFFFFF) - r
        for v in range(max(v0 - r, 0), min(v0 - r + splat, h)):
            for u in range(max(u0 - r, 0), min(u0 - r + splat, w)):
                k = v * w + u
                if z == depth[k]:
                    img[k, 0], img[k, 1], img[k, 2] = rgb[i, 0], rgb[i, 1], rgb[i, 2]


def render_points(xyz: np.ndarray, rgb: np.ndarray, pose: Pose, camera: Camera, splat: int = 1) -> Rendering:
    """Render world points (N,3) with colours (N,3 uint8) seen by ``camera`` at ``pose`` (world -> camera).

    Each point covers the pixel its projection rounds to (``splat`` > 1: a ``splat x splat`` square
    around it, a documented option that closes holes between sparse points; 1 in the paper preset).
    Returns an empty rendering (mask all False) when no point is in front of the camera.
    """
    xyz = np.asarray(xyz)
    rgb = np.asarray(rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape:
        raise InLocError(f"render_points: points {xyz.shape} / colours {rgb.shape} must both be Nx3")
    if splat < 1:
        raise InLocError(f"render_points: splat must be >= 1, got {splat}")
    h, w = camera.height, camera.width
    # one 3x4 projection K [R | t]: rows give (u z, v z, z); cv2.transform is much faster than numpy here
    P = (camera.K @ np.hstack([pose.R, pose.t[:, None]])).astype(np.float32)
    p = cv2.transform(np.ascontiguousarray(xyz, dtype=np.float32).reshape(-1, 1, 3), P).reshape(-1, 3)
    if kernels.enabled():  # the same rendering in one compiled pass over the points
        depth = np.full(h * w, np.inf, np.float32)
        img = np.zeros((h * w, 3), np.uint8)
        _zbuffer_kernel(
            p, np.ascontiguousarray(rgb, np.uint8), w, h, splat, np.float32(NEAR), depth, img, _scratch(len(p))
        )
        return Rendering(img.reshape(h, w, 3), depth.reshape(h, w), np.isfinite(depth).reshape(h, w))
    p = p.T.copy()
    x, y, z = p  # contiguous rows: the element-wise passes below are memory-bound
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / z
        x *= inv
        y *= inv
    r = splat // 2  # square [-r, splat-1-r] around the projection
    lo_u, hi_u = -r - 0.5, w + r - 0.5  # pixels that round into the (splat-padded) image
    lo_v, hi_v = -r - 0.5, h + r - 0.5
    sel = np.flatnonzero((z > NEAR) & (x >= lo_u) & (x < hi_u) & (y >= lo_v) & (y < hi_v))
    if sel.size == 0:
        return empty_rendering(camera)
    u = np.rint(x[sel]).astype(np.int32)
    v = np.rint(y[sel]).astype(np.int32)
    z = z[sel]
    # rint of a value just below w - 0.5 + r can reach w + r: clip into the padded range
    np.clip(u, -r, w - 1 + r, out=u)
    np.clip(v, -r, h - 1 + r, out=v)
    if splat > 1:
        du, dv = np.meshgrid(np.arange(splat, dtype=np.int32) - r, np.arange(splat, dtype=np.int32) - r)
        u = (u[:, None] + du.ravel()).ravel()
        v = (v[:, None] + dv.ravel()).ravel()
        z, sel = np.repeat(z, splat * splat), np.repeat(sel, splat * splat)
        keep = np.flatnonzero((u >= 0) & (u < w) & (v >= 0) & (v < h))
        u, v, z, sel = u[keep], v[keep], z[keep], sel[keep]
    idx = v * w + u
    depth = np.full(h * w, np.inf, np.float32)
    np.minimum.at(depth, idx, z)
    win = np.flatnonzero(z == depth[idx])
    # each pixel's colour as one 3-byte item: a gather and an in-order put of items, ~3x faster than numpy's
    # row indexing of (N, 3) uint8 (the same pixels; of equal-depth points the last in order wins either way)
    img = np.zeros(h * w, "V3")
    np.put(img, idx[win], np.ascontiguousarray(rgb, np.uint8).view("V3").reshape(-1).take(sel[win]))
    mask = np.isfinite(depth)
    return Rendering(img.view(np.uint8).reshape(h, w, 3), depth.reshape(h, w), mask.reshape(h, w))


def fill_holes(rendering: Rendering, size: int = 3) -> Rendering:
    """Inpaint blank pixels enclosed by rendered ones (closing of the mask with a ``size`` square).

    Optional (``PVConfig.fill_holes``, off in the paper preset): sparse scans leave pinholes whose
    zero pixels create spurious gradients. The returned mask is the closed mask.
    """
    k = np.ones((size, size), np.uint8)
    m8 = rendering.mask.astype(np.uint8)
    closed = cv2.morphologyEx(m8, cv2.MORPH_CLOSE, k).astype(bool)
    holes = closed & ~rendering.mask
    if not holes.any():
        return rendering
    rgb = cv2.inpaint(rendering.rgb, holes.astype(np.uint8), size, cv2.INPAINT_TELEA)
    depth = rendering.depth.copy()
    d = np.where(rendering.mask, depth, 0).astype(np.float32)
    wsum = cv2.blur(m8.astype(np.float32), (size, size))
    dmean = cv2.blur(d, (size, size)) / np.maximum(wsum, 1e-6)
    depth[holes] = np.where(wsum[holes] > 0, dmean[holes], np.inf)
    return Rendering(rgb, depth, closed)
