"""Generate the synthetic building and write it in the InLoc layout (through ``InLocWriter``).

Per scan: an RGB + range equirectangular panorama is ray cast in the scan frame, cut into 36 views
by ``panorama_to_cutouts`` (XYZcut in the scan frame), and its pixels (every ``cloud_stride``-th)
become the scan's coloured point cloud. Queries are rendered by the same renderer in a changed
building (moved / added / removed furniture, people, other lights), then exposure, colour
temperature, sensor noise and JPEG are applied; their reference poses are exact.

Besides the InLoc layout the output holds ``synthetic/building.json`` (preset + seed: the scene can
be rebuilt with ``load_building``) and ``synthetic/queries.json`` (what changed in each query).
"""

from __future__ import annotations

import json
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ...errors import InLocError
from ...geometry import Camera, Pose
from ..inloc_layout import InLocWriter
from ..panorama import cutout_camera, cutout_rotation, panorama_to_cutouts
from .config import SynthConfig, get_preset
from .geometry import FloorPlan, Item, make_floor, make_layout, make_materials, person_box, query_time_furniture
from .render import OCCLUDER, Scene, cast, pano_dirs, render_pano, render_view_full
from .textures import PHOTOS, Material, linear_to_srgb8


@dataclass
class Building:
    config: SynthConfig
    seed: int
    materials: list[Material]
    mat_index: dict[str, int]
    floors: list[FloorPlan]
    query_furniture: dict[str, list[Item]] = field(default_factory=dict)

    def floor(self, name: str) -> FloorPlan:
        for f in self.floors:
            if f.name == name:
                return f
        raise InLocError(f"no floor {name!r} in the synthetic building (floors: {[f.name for f in self.floors]})")

    def scan_scene(self, floor: str) -> Scene:
        """The floor as scanned (database side)."""
        return self.floor(floor).scene(self.materials)

    def query_scene(self, floor: str, extra: list[Item] = (), **light) -> Scene:
        """The floor at query time (changed furniture; ``extra`` = e.g. people)."""
        f = self.floor(floor)
        return f.scene(self.materials, self.query_furniture.get(floor, f.furniture), extra, **light)


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), *stream])


def floor_names(cfg: SynthConfig) -> list[str]:
    return [f"F{k + 1}" for k in range(cfg.n_query_floors + cfg.n_confuser_floors)]


def build_building(preset: str | SynthConfig, seed: int) -> Building:
    """The whole building (geometry, materials, lights, scan spots, query-time furniture) from a seed."""
    cfg = get_preset(preset)
    mats, idx = make_materials(_rng(seed, 0))
    floor_idx = [idx] * (cfg.n_query_floors + cfg.n_confuser_floors)  # each floor's library (name -> index)
    if cfg.decor == "per_query_floor":  # query floor k > 0: its own textures and photographs (disjoint subsets)
        for k in range(1, cfg.n_query_floors):
            own, own_idx = make_materials(_rng(seed, 6, k), PHOTOS[k :: cfg.n_query_floors])
            floor_idx[k] = {n: i + len(mats) for n, i in own_idx.items()}
            mats = mats + own
        if cfg.n_query_floors > 1:  # floor 0 (and its confusers) keep the first library, less the others' photos
            floor_idx[0] = {
                n: i for n, i in idx.items() if not n.startswith("photo_") or n[6:] in PHOTOS[0 :: cfg.n_query_floors]
            }
            floor_idx[cfg.n_query_floors :] = [floor_idx[0]] * cfg.n_confuser_floors
    elif cfg.decor != "shared":
        raise InLocError(f"synthetic decor must be 'shared' or 'per_query_floor', got {cfg.decor!r}")
    aspects = {m.name: m.tex.shape[0] / m.tex.shape[1] for m in mats}
    floors = []
    base_layout = None
    for k, name in enumerate(floor_names(cfg)):
        is_q = k < cfg.n_query_floors
        lay_rng = _rng(seed, 1, k)
        # confuser floors repeat the layout of the first floor (as similar buildings do)
        lay = make_layout(cfg, lay_rng) if (is_q or base_layout is None) else base_layout
        base_layout = base_layout or lay
        off = np.r_[_rng(seed, 2, k).uniform(-cfg.floor_offset_m, cfg.floor_offset_m, 2), 0.0]
        floors.append(make_floor(name, lay, cfg, floor_idx[k], _rng(seed, 3, k), is_q, off, aspects))
    qf = {
        f.name: query_time_furniture(f, cfg.changes, floor_idx[k], _rng(seed, 4, k))
        for k, f in enumerate(floors)
        if f.has_queries
    }
    return Building(cfg, int(seed), mats, idx, floors, qf)


# ------------------------------------------------------------------------------------------ queries
@dataclass
class QuerySpec:
    name: str
    floor: str
    scan_id: str
    camera: Camera
    pose: Pose  # floor -> camera, exact
    people: list[Item]
    gain: float
    color: tuple[float, float, float]
    lights: np.ndarray
    light_power: np.ndarray
    noise_sigma: float
    jpeg_quality: int
    noise_seed: int
    distance_m: float


def query_camera(cfg: SynthConfig) -> Camera:
    return Camera.from_fov(cfg.query_size[0], cfg.query_size[1], cfg.query_fov_deg)


def _rz_cam(roll: float) -> np.ndarray:
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


TEXTURED = ("carpet", "books", "photo_", "print", "wood", "door")


def _view_ok(
    b: Building, f: FloorPlan, scene_q: Scene, scene_s: Scene, cam: Camera, pose: Pose, scan_pos: np.ndarray
) -> bool:
    """Cheap check on a 32x24 ray grid: far enough from what it looks at, enough texture to match on,
    and mostly seen by the scan."""
    cfg = b.config
    g = Camera.from_fov(32, 24, cfg.query_fov_deg)
    d_cam = g.bearings(g.pixel_grid().reshape(-1, 2))
    d = d_cam @ pose.R
    h = cast(scene_q, pose.center, d)
    if not np.all(np.isfinite(h.t)) or np.median(h.t * d_cam[:, 2]) < cfg.query_min_depth_m:
        return False
    mat = scene_q.face_mat[h.box, h.face]
    textured = np.array([m.name.startswith(TEXTURED) for m in scene_q.materials])[mat]
    if textured.mean() < cfg.query_min_textured:
        return False
    X = pose.center + d * h.t[:, None]
    v = X - scan_pos
    r = np.linalg.norm(v, axis=1)
    hs = cast(scene_s, scan_pos, v / r[:, None])
    return float(np.mean(np.abs(hs.t - r) < 0.03)) >= cfg.query_min_overlap


def make_query_specs(b: Building) -> list[QuerySpec]:
    """Query poses 0.5-3 m from scans (random yaw, pitch, small roll) and each query's changes."""
    cfg, ch = b.config, b.config.changes
    cam = query_camera(cfg)
    qfloors = [f for f in b.floors if f.has_queries]
    specs = []
    for i in range(cfg.n_queries):
        rng = _rng(b.seed, 5, i)
        f = qfloors[i % len(qfloors)]
        scene_s = b.scan_scene(f.name)
        scene_q = b.query_scene(f.name)
        pose = None
        for attempt in range(400):
            scan = f.scans[rng.integers(len(f.scans))]
            dist = rng.uniform(*cfg.query_dist_m) * (1 if attempt < 300 else 0.6)
            a = rng.uniform(0, 2 * np.pi)
            c = np.r_[scan.position[:2] + dist * np.array([np.cos(a), np.sin(a)]), rng.uniform(*cfg.query_height_m)]
            x0, y0, x1, y1 = f.interior(scan.room, 0.35)
            if not (x0 <= c[0] <= x1 and y0 <= c[1] <= y1) or scene_q.contains(c, 0.35)[0]:
                continue
            yaw, pitch = rng.uniform(0, 360), rng.uniform(-cfg.query_pitch_deg, cfg.query_pitch_deg)
            R = _rz_cam(np.deg2rad(rng.uniform(-cfg.query_roll_deg, cfg.query_roll_deg))) @ cutout_rotation(yaw, pitch)
            cand = Pose.from_center(R, c)
            if _view_ok(b, f, scene_q, scene_s, cam, cand, scan.position):
                pose = cand
                break
        if pose is None:
            raise InLocError(f"synthetic: could not place query {i} on floor {f.name} (seed {b.seed})")
        people = []
        if ch.max_occluders > 0 and rng.random() < ch.p_occluder:
            fwd = pose.R[2, :2] / (np.linalg.norm(pose.R[2, :2]) + 1e-12)
            half = np.deg2rad(cfg.query_fov_deg) * 0.45
            for _ in range(rng.integers(1, ch.max_occluders + 1)):
                for _try in range(20):
                    ang = np.arctan2(fwd[1], fwd[0]) + rng.uniform(-half, half)
                    xy = pose.center[:2] + rng.uniform(*ch.occluder_dist_m) * np.array([np.cos(ang), np.sin(ang)])
                    x0, y0, x1, y1 = f.interior(scan.room, 0.3)
                    if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
                        people.append(person_box(xy, rng, b.mat_index))
                        break
        t = rng.uniform(-ch.color_temp, ch.color_temp)
        lights = (
            f.lights
            + np.c_[rng.uniform(-ch.light_jitter_m, ch.light_jitter_m, (len(f.lights), 2)), np.zeros(len(f.lights))]
        )
        power = f.light_power * (1 + rng.uniform(-ch.light_power_jitter, ch.light_power_jitter, len(f.lights)))
        q = int(rng.integers(ch.jpeg_quality[0], ch.jpeg_quality[1] + 1))
        specs.append(
            QuerySpec(
                f"query_{i:04d}.jpg",
                f.name,
                scan.scan_id,
                cam,
                pose,
                people,
                float(rng.uniform(*ch.gain)),
                (1 + t, 1.0, 1 - t),
                lights,
                power,
                ch.noise_sigma,
                q,
                int(rng.integers(2**31)),
                float(np.linalg.norm(pose.center[:2] - scan.position[:2])),
            )
        )
    return specs


@dataclass
class RenderedQuery:
    rgb: np.ndarray  # HxWx3 uint8, after gain / colour / noise (before JPEG)
    depth: np.ndarray  # HxW z-depth in the changed scene (NaN = none)
    occluder_mask: np.ndarray  # HxW bool: pixels showing a person


def render_query(b: Building, s: QuerySpec) -> RenderedQuery:
    scene = b.query_scene(
        s.floor, s.people, lights=s.lights, light_power=s.light_power, light_color=np.asarray(s.color, np.float32)
    )
    r, depth = render_view_full(scene, s.camera, s.pose)
    rgb = linear_to_srgb8(r.linear * s.gain).astype(np.float32)
    if s.noise_sigma > 0:
        rgb += np.random.default_rng(s.noise_seed).normal(0, s.noise_sigma, rgb.shape)
    return RenderedQuery(np.clip(rgb + 0.5, 0, 255).astype(np.uint8), depth, r.kind == OCCLUDER)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise InLocError("cannot encode query JPEG")
    return buf.tobytes()


# --------------------------------------------------------------------------------------------- scans
def scan_pano(b: Building, floor: str, scan_id: str):
    """(RGB HxWx3 uint8, range HxW float32) panorama of a scan, in its scan frame."""
    f = b.floor(floor)
    s = next(s for s in f.scans if s.scan_id == scan_id)
    r, rng = render_pano(b.scan_scene(floor), s.P_after, b.config.pano_width)
    return r.rgb, rng


def pano_xyz(rng: np.ndarray) -> np.ndarray:
    """HxWx3 float32 scan-frame points of a range panorama (NaN where no range)."""
    return pano_dirs(rng.shape[1]) * rng[..., None]


def scan_cloud(rgb: np.ndarray, xyz: np.ndarray, stride: int):
    """The scan's coloured point cloud (scan frame) from its panorama, every ``stride``-th pixel."""
    xyz, col = xyz[::stride, ::stride].reshape(-1, 3), rgb[::stride, ::stride].reshape(-1, 3)
    ok = np.all(np.isfinite(xyz), axis=1)
    return xyz[ok], col[ok]


def generate(
    preset: str | SynthConfig,
    seed: int,
    out: str | Path,
    overwrite: bool = False,
    progress: bool = True,
    workers: int = 2,
) -> Path:
    """Generate the building and write it as an InLoc layout at ``out`` (complete or absent).
    ``workers`` threads write the cutouts; the output does not depend on it."""
    from tqdm import tqdm

    cfg = get_preset(preset)
    if Path(out).exists() and not overwrite:  # fail before minutes of rendering
        raise InLocError("output folder exists (pass overwrite=True / --overwrite to replace it)", Path(out))
    b = build_building(cfg, seed)
    cam = cutout_camera(cfg.cutout_size[0], cfg.cutout_size[1], cfg.cutout_fov_deg)
    scans = [(f, s) for f in b.floors for s in f.scans]
    specs = make_query_specs(b)  # before any rendering: an unplaceable query fails fast
    with (
        InLocWriter(out, overwrite=overwrite) as w,
        ThreadPoolExecutor(max(1, workers)) as pool,
        ThreadPoolExecutor(1) as ahead,
    ):
        # the .mat writes are zlib-bound and zlib releases the GIL: cutouts are written on threads
        # while the next panorama renders; the database sidecars are put back into a fixed order below
        pending, order = [], []
        nxt = ahead.submit(scan_pano, b, scans[0][0].name, scans[0][1].scan_id)
        for k, (f, s) in enumerate(tqdm(scans, desc=f"synth {cfg.name}: scans", disable=not progress, unit="scan")):
            rgb, rng = nxt.result()
            if k + 1 < len(scans):
                nxt = ahead.submit(scan_pano, b, scans[k + 1][0].name, scans[k + 1][1].scan_id)
            P, xyz = s.P_after, pano_xyz(rng)
            w.add_scan(f.name, f.name, s.scan_id, P)  # the alignment first: cutouts need it
            pending.append(
                pool.submit(w.add_scan, f.name, f.name, s.scan_id, P, *scan_cloud(rgb, xyz, cfg.cloud_stride))
            )
            floor_to_scan = Pose(P[:3, :3], P[:3, 3]).inverse()
            for c in panorama_to_cutouts(rgb, xyz, cam):
                pending.append(
                    pool.submit(
                        w.add_cutout,
                        f.name,
                        f.name,
                        s.scan_id,
                        c.yaw,
                        c.pitch,
                        c.rgb,
                        c.xyz,
                        cam,
                        c.pose_in_scan @ floor_to_scan,
                    )
                )
            while len(pending) > 74:  # bound memory: at most ~two scans in flight
                order.append(pending.pop(0).result())
        order += [p.result() for p in pending]
        order = [n for n in order if n is not None]  # add_scan returns None
        w.db_cams = {n: w.db_cams[n] for n in order}
        w.db_poses = {n: w.db_poses[n] for n in order}
        meta = []
        with tempfile.TemporaryDirectory(dir=w.stage) as tmp:

            def one(s: QuerySpec):
                rq = render_query(b, s)
                p = Path(tmp) / s.name
                p.write_bytes(encode_jpeg(rq.rgb, s.jpeg_quality))
                return p, float(rq.occluder_mask.mean())

            for s, (p, occ) in tqdm(
                zip(specs, pool.map(one, specs)),
                total=len(specs),
                unit="query",
                desc=f"synth {cfg.name}: queries",
                disable=not progress,
            ):
                w.add_query(s.name, None, s.camera, s.pose, s.floor, src_path=p)
                meta.append(
                    {
                        "name": s.name,
                        "floor": s.floor,
                        "scan": s.scan_id,
                        "distance_m": round(s.distance_m, 4),
                        "people": len(s.people),
                        "occluded_fraction": round(occ, 4),
                        "gain": round(s.gain, 4),
                        "color": [round(v, 4) for v in s.color],
                        "jpeg_quality": s.jpeg_quality,
                        "noise_sigma": s.noise_sigma,
                    }
                )
        side = w.stage / "synthetic"
        side.mkdir()
        (side / "building.json").write_text(
            json.dumps(
                {
                    "seed": int(seed),
                    "config": cfg.to_dict(),
                    "query_floors": [f.name for f in b.floors if f.has_queries],
                    "confuser_floors": [f.name for f in b.floors if not f.has_queries],
                },
                indent=1,
            )
        )
        (side / "queries.json").write_text(json.dumps(meta, indent=1))
    return Path(out)


def load_building(out: str | Path) -> Building:
    """Rebuild the in-memory building of a generated folder (from ``synthetic/building.json``)."""
    p = Path(out) / "synthetic" / "building.json"
    if not p.is_file():
        raise InLocError("not a generated synthetic building (missing synthetic/building.json)", p)
    try:
        d = json.loads(p.read_text())
        cfg = SynthConfig.from_dict(d["config"])
    except (ValueError, KeyError, TypeError) as e:
        raise InLocError(f"cannot parse building description ({e})", p) from None
    return build_building(cfg, int(d["seed"]))
