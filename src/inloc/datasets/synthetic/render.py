"""Exact ray casting against axis-aligned boxes, with Lambertian shading (numpy, chunked, CPU).

Every solid of the building (walls, slabs, furniture, posters, people) is an axis-aligned box; a ray's
first hit is found with the slab test, vectorised over (rays x boxes) in image tiles. Each tile only
tests the boxes whose bounding cone meets the tile's cone of rays, so cost grows with depth
complexity, not with the number of boxes. Depth / range are exact (no rasterisation error), so the
ground truth of cutouts and queries agrees to float precision.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ...errors import InLocError
from ...geometry import Camera, Pose
from ..panorama import pano_bearings
from .textures import Material, linear_to_srgb8, sample_texture

# box kinds
STRUCTURE, FURNITURE, DECOR, OCCLUDER = 0, 1, 2, 3
# texture axes per face (-x,+x,-y,+y,-z,+z): (u axis, u sign, v axis, v sign), image right/down as
# seen by a viewer facing the face
_FACE_UV = ((1, -1, 2, -1), (1, 1, 2, -1), (0, 1, 2, -1), (0, -1, 2, -1), (0, 1, 1, 1), (0, 1, 1, -1))


@dataclass
class Scene:
    """One floor (in its floor frame) at one moment: boxes, their face materials, rooms and lights."""

    lo: np.ndarray  # Mx3 box minima
    hi: np.ndarray  # Mx3 box maxima
    face_mat: np.ndarray  # Mx6 material index per face (-x,+x,-y,+y,-z,+z)
    kind: np.ndarray  # M box kind (STRUCTURE / FURNITURE / DECOR / OCCLUDER)
    materials: list[Material]
    rooms: np.ndarray  # Rx4 room rectangles x0 y0 x1 y1 (lights only light their room)
    lights: np.ndarray  # Lx3 point light positions
    light_power: np.ndarray  # L
    light_room: np.ndarray  # L room index
    light_color: np.ndarray = field(default_factory=lambda: np.ones(3, np.float32))
    ambient: float = 0.22

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, float).reshape(-1, 3)
        self.hi = np.asarray(self.hi, float).reshape(-1, 3)
        if self.lo.shape != self.hi.shape or np.any(self.hi <= self.lo):
            raise InLocError("scene boxes need lo < hi on every axis")

    def contains(self, X: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """N bools: is the point inside (or within ``margin`` of) any box."""
        X = np.asarray(X, float).reshape(-1, 1, 3)
        return np.any(np.all((X >= self.lo - margin) & (X <= self.hi + margin), axis=2), axis=1)


@dataclass
class Hits:
    t: np.ndarray  # distance along the (unit) ray, inf = miss
    box: np.ndarray  # index of the box hit, -1 = miss
    face: np.ndarray  # face index 0..5, -1 = miss


def _safe_inv(d: np.ndarray) -> np.ndarray:
    d = np.where(np.abs(d) < 1e-12, np.float32(1e-12), d)
    return 1.0 / d


def _slab(lo_o: np.ndarray, hi_o: np.ndarray, d: np.ndarray, o: np.ndarray | None = None):
    """First hit of rays (n, dirs ``d``) with boxes (m, relative to the ray origin unless ``o``
    gives per-ray origins). Returns (t, box index, face). Per-axis (n x m) arrays: reducing over a
    trailing axis of 3 is slow in numpy."""
    inv = _safe_inv(d)
    tmins, tn, tf = [], None, None
    for a in range(3):
        if o is None:
            t1, t2 = lo_o[None, :, a] * inv[:, a, None], hi_o[None, :, a] * inv[:, a, None]
        else:
            t1 = (lo_o[None, :, a] - o[:, a, None]) * inv[:, a, None]
            t2 = (hi_o[None, :, a] - o[:, a, None]) * inv[:, a, None]
        mn, mx = np.minimum(t1, t2), np.maximum(t1, t2)
        tmins.append(mn)
        tn = mn if tn is None else np.maximum(tn, mn)
        tf = mx if tf is None else np.minimum(tf, mx)
    tn = np.where((tf >= tn) & (tn > 1e-6), tn, np.inf)
    j = tn.argmin(axis=1)
    r = np.arange(len(d))
    t = tn[r, j]
    axis = np.where(tmins[0][r, j] == t, 0, np.where(tmins[1][r, j] == t, 1, 2))
    face = 2 * axis + (d[r, axis] < 0)
    hit = np.isfinite(t)
    return t, np.where(hit, j, -1), np.where(hit, face, -1)


def cast(scene: Scene, origins: np.ndarray, dirs: np.ndarray, chunk: int = 2048) -> Hits:
    """Brute-force first hits of N unit rays (origins 3 or Nx3); for few rays (tests, visibility)."""
    dirs = np.asarray(dirs, float).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins, float).reshape(-1, 3), dirs.shape)
    out = [_slab(scene.lo, scene.hi, dirs[i : i + chunk], o[i : i + chunk]) for i in range(0, len(dirs), chunk)]
    if not out:
        e = np.zeros(0)
        return Hits(e, e.astype(int), e.astype(int))
    return Hits(*(np.concatenate(a) for a in zip(*out)))


def cast_image(scene: Scene, origin: np.ndarray, dirs: np.ndarray, tile: int = 32) -> Hits:
    """First hits of an HxW grid of unit rays from one origin, tile by tile with cone culling."""
    o = np.asarray(origin, float).reshape(3)
    H, W = dirs.shape[:2]
    lo_o, hi_o = (scene.lo - o).astype(np.float32), (scene.hi - o).astype(np.float32)
    dirs = np.asarray(dirs, np.float32)
    c = (lo_o + hi_o) / 2
    dist = np.linalg.norm(c, axis=1)
    rad = np.linalg.norm(hi_o - lo_o, axis=1) / 2 + 1e-6
    inside = dist <= rad
    bc = c / np.maximum(dist, 1e-12)[:, None]
    b_ang = np.where(inside, np.pi, np.arcsin(np.clip(rad / np.maximum(dist, 1e-12), 0, 1)))
    t = np.full((H, W), np.inf, np.float32)
    box = np.full((H, W), -1, np.int64)
    face = np.full((H, W), -1, np.int64)
    for y in range(0, H, tile):
        for x in range(0, W, tile):
            d = dirs[y : y + tile, x : x + tile].reshape(-1, 3)
            ax = d.sum(0)
            ax /= np.linalg.norm(ax) + 1e-12
            t_ang = np.arccos(np.clip((d @ ax).min(), -1, 1))
            sel = np.flatnonzero(np.arccos(np.clip(bc @ ax, -1, 1)) <= t_ang + b_ang + 1e-6)
            if len(sel) == 0:
                continue
            tt, bb, ff = _slab(lo_o[sel], hi_o[sel], d)
            shp = dirs[y : y + tile, x : x + tile].shape[:2]
            t[y : y + tile, x : x + tile] = tt.reshape(shp)
            box[y : y + tile, x : x + tile] = np.where(bb >= 0, sel[np.maximum(bb, 0)], -1).reshape(shp)
            face[y : y + tile, x : x + tile] = ff.reshape(shp)
    return Hits(t, box, face)


def room_of(scene: Scene, X: np.ndarray) -> np.ndarray:
    """Room index of each point (by x, y), -1 outside every room."""
    X = np.asarray(X).reshape(-1, 3)
    r = scene.rooms
    inside = (
        (X[:, None, 0] >= r[None, :, 0])
        & (X[:, None, 0] <= r[None, :, 2])
        & (X[:, None, 1] >= r[None, :, 1])
        & (X[:, None, 1] <= r[None, :, 3])
    )
    return np.where(inside.any(1), inside.argmax(1), -1)


def face_normals(face: np.ndarray) -> np.ndarray:
    n = np.zeros((len(face), 3), np.float32)
    ok = face >= 0
    n[np.flatnonzero(ok), face[ok] // 2] = np.where(face[ok] % 2 == 1, 1.0, -1.0)
    return n


def shade(scene: Scene, X: np.ndarray, box: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Linear RGB (Nx3) of surface points: texture albedo x (ambient + lights of the point's room)."""
    X = np.asarray(X, np.float32).reshape(-1, 3)
    box, face = box.reshape(-1), face.reshape(-1)
    ok = box >= 0
    bc, fc = np.maximum(box, 0), np.maximum(face, 0)
    uvf = np.array(_FACE_UV)[fc]
    r = np.arange(len(X))
    pu, pv = X[r, uvf[:, 0]], X[r, uvf[:, 2]]
    mat = np.where(ok, scene.face_mat[bc, fc], -1)
    order = np.argsort(mat, kind="stable")
    ms, starts = np.unique(mat[order], return_index=True)
    albedo = np.zeros((len(X), 3), np.float32)
    for m, idx in zip(ms, np.split(order, starts[1:])):
        if m < 0:
            continue
        material, b, f = scene.materials[m], bc[idx], uvf[idx]
        if material.size_m is None:  # fit to the face
            lo_u, hi_u = scene.lo[b, f[:, 0]], scene.hi[b, f[:, 0]]
            lo_v, hi_v = scene.lo[b, f[:, 2]], scene.hi[b, f[:, 2]]
            u = np.where(f[:, 1] > 0, pu[idx] - lo_u, hi_u - pu[idx]) / (hi_u - lo_u)
            v = np.where(f[:, 3] > 0, pv[idx] - lo_v, hi_v - pv[idx]) / (hi_v - lo_v)
        else:
            u = f[:, 1] * pu[idx] / material.size_m[0]
            v = f[:, 3] * pv[idx] / material.size_m[1]
        albedo[idx] = sample_texture(material, u.astype(np.float32), v.astype(np.float32))
    room = room_of(scene, X + 0.05 * face_normals(face))
    room[~ok] = -1
    light = np.full(len(X), scene.ambient, np.float32)
    order = np.argsort(room, kind="stable")
    rs, starts = np.unique(room[order], return_index=True)
    lights = np.asarray(scene.lights, np.float32)
    for rm, idx in zip(rs, np.split(order, starts[1:])):
        ls = np.flatnonzero(scene.light_room == rm)
        if rm < 0 or len(ls) == 0:
            continue
        ax, sg = fc[idx] // 2, np.where(fc[idx] % 2 == 1, 1.0, -1.0).astype(np.float32)
        for li in ls:
            v = lights[li] - X[idx]
            d2 = np.einsum("ij,ij->i", v, v)
            cos = sg * v[np.arange(len(idx)), ax] / np.sqrt(d2 + 1e-12)  # normal is +-axis
            light[idx] += np.float32(scene.light_power[li]) * np.maximum(cos, 0) / (d2 + 0.5)
    return albedo * light[:, None] * scene.light_color[None, :]


@dataclass
class Rendered:
    rgb: np.ndarray  # HxWx3 uint8 (sRGB)
    linear: np.ndarray  # HxWx3 float32 linear RGB, before tone mapping
    t: np.ndarray  # HxW range along the ray (inf = miss)
    box: np.ndarray  # HxW box index (-1 = miss)
    kind: np.ndarray  # HxW box kind (-1 = miss)


def render_rays(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> Rendered:
    """Render an HxW grid of unit rays (floor frame) from one origin."""
    H, W = dirs.shape[:2]
    hits = cast_image(scene, origin, dirs)
    tt = np.where(np.isfinite(hits.t), hits.t, 0.0)
    X = (np.asarray(origin, np.float32) + dirs.reshape(-1, 3) * tt.reshape(-1, 1)).astype(np.float32)
    lin = shade(scene, X, hits.box.reshape(-1), hits.face.reshape(-1)).reshape(H, W, 3)
    kind = np.where(hits.box >= 0, scene.kind[np.maximum(hits.box, 0)], -1)
    return Rendered(linear_to_srgb8(lin), lin, hits.t, hits.box, kind)


def view_rays(camera: Camera, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(HxWx3 unit world directions, HxW cos between ray and optical axis) of a pinhole view."""
    d_cam = camera.bearings(camera.pixel_grid().reshape(-1, 2))
    return (d_cam @ pose.R).reshape(camera.height, camera.width, 3), d_cam[:, 2].reshape(camera.height, camera.width)


def render_view_full(scene: Scene, camera: Camera, pose: Pose) -> tuple[Rendered, np.ndarray]:
    """Render a perspective view (pose world(floor) -> camera); also returns the z-depth (NaN = miss)."""
    dirs, cosz = view_rays(camera, pose)
    r = render_rays(scene, pose.center, dirs)
    depth = np.where(np.isfinite(r.t), r.t * cosz, np.nan).astype(np.float32)
    return r, depth


def render_view(scene: Scene, camera: Camera, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """RGB (HxWx3 uint8) and z-depth (HxW float32, NaN = nothing hit) of an arbitrary view."""
    r, depth = render_view_full(scene, camera, pose)
    return r.rgb, depth


@lru_cache(maxsize=2)
def pano_dirs(width: int) -> np.ndarray:
    """Cached (read-only) float32 bearings of a width x width/2 panorama, scan frame."""
    d = pano_bearings(width, width // 2).astype(np.float32)
    d.flags.writeable = False
    return d


def render_pano(scene: Scene, scan_to_floor: np.ndarray, width: int) -> tuple[Rendered, np.ndarray]:
    """Equirectangular panorama (width x width/2, convention of ``inloc.datasets.panorama``) of a
    scan whose 4x4 scan -> floor transform is given. Returns (render, range HxW float32, NaN = none)."""
    if width % 2:
        raise InLocError(f"panorama width must be even, got {width}")
    P = np.asarray(scan_to_floor, float)
    dirs = pano_dirs(width) @ P[:3, :3].T.astype(np.float32)
    r = render_rays(scene, P[:3, 3], dirs)
    rng = np.where(np.isfinite(r.t), r.t, np.nan).astype(np.float32)
    return r, rng
