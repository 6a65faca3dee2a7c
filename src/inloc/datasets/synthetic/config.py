"""Parameters of the synthetic building: one dataclass, three presets (tiny / demo / large).

Kept inside the package (not in ``inloc.config``): they describe a dataset, not the localizer.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from ...errors import InLocError


@dataclass(frozen=True)
class QueryChanges:
    """How much the building changed between scanning and query time (each 0 = off)."""

    gain: tuple[float, float] = (0.7, 1.35)  # exposure multiplier range of the query image
    color_temp: float = 0.12  # max relative red/blue shift (warm <-> cool light)
    light_jitter_m: float = 0.6  # lights moved by up to this (light placement change)
    light_power_jitter: float = 0.35  # relative change of each light's power
    p_move: float = 0.35  # fraction of movable furniture moved ...
    move_dist_m: float = 0.6  # ... by up to this much (x, y each)
    p_remove: float = 0.15  # fraction of movable furniture removed
    n_add_per_room: int = 1  # new furniture items per room
    p_occluder: float = 0.5  # probability a query has people in front of it
    max_occluders: int = 2  # people-sized boxes per query (1..max when present)
    occluder_dist_m: tuple[float, float] = (1.5, 3.5)  # their distance from the camera
    noise_sigma: float = 3.0  # Gaussian sensor noise, 8-bit units
    jpeg_quality: tuple[int, int] = (70, 92)  # query JPEG quality range


MILD = QueryChanges(
    gain=(0.85, 1.15),
    color_temp=0.05,
    light_jitter_m=0.2,
    light_power_jitter=0.15,
    p_move=0.2,
    move_dist_m=0.3,
    p_remove=0.1,
    n_add_per_room=1,
    p_occluder=0.5,
    max_occluders=1,
    occluder_dist_m=(1.8, 3.5),
    noise_sigma=2.0,
    jpeg_quality=(85, 95),
)
NONE = QueryChanges(
    gain=(1.0, 1.0),
    color_temp=0.0,
    light_jitter_m=0.0,
    light_power_jitter=0.0,
    p_move=0.0,
    move_dist_m=0.0,
    p_remove=0.0,
    n_add_per_room=0,
    p_occluder=0.0,
    max_occluders=0,
    noise_sigma=0.0,
    jpeg_quality=(95, 95),
)


@dataclass(frozen=True)
class SynthConfig:
    name: str = "demo"
    n_query_floors: int = 2
    n_confuser_floors: int = 1  # same layout as query floor 0, other furniture, no queries
    # "shared": one material library for the building (every floor's doors, chairs, carpets, tiles, books
    # and prints are identical textures: look-alike rooms) | "per_query_floor": each query floor its own
    # textures and its own photographs (confuser floors keep floor 0's): no query floor shows another
    # floor's decor, so a floor left out of the database is genuinely unmapped (benchmarks/unmapped.py)
    decor: Literal["shared", "per_query_floor"] = "shared"
    rooms_per_side: int = 2  # rooms on each side of the corridor
    scans_per_room: int = 1
    room_width_m: tuple[float, float] = (4.0, 6.0)
    room_depth_m: tuple[float, float] = (4.0, 5.5)
    corridor_width_m: tuple[float, float] = (2.0, 2.6)
    floor_height_m: tuple[float, float] = (2.7, 3.0)
    scan_height_m: tuple[float, float] = (1.4, 1.6)
    floor_offset_m: float = 30.0  # each floor's frame is shifted by up to this (x, y)
    # scans: equirectangular panorama (W x W/2) -> 36 cutouts; the point cloud keeps every
    # cloud_stride-th panorama pixel in each direction (stride 1 = one point per pixel: 2M points and
    # 0.18 deg spacing at W=2048, i.e. ~1.4 DensePV pixels of a 504x378 render of a 65 deg query at
    # equal distance: use splat 2 or the "nearby" scans to close the remaining holes)
    pano_width: int = 2048
    cloud_stride: int = 1
    cutout_size: tuple[int, int] = (640, 480)
    cutout_fov_deg: float = 60.0
    # queries: phone-like camera (4:3, ~65 deg horizontal FoV)
    n_queries: int = 40
    query_size: tuple[int, int] = (640, 480)
    query_fov_deg: float = 65.0
    query_dist_m: tuple[float, float] = (0.5, 3.0)  # horizontal distance from the scan
    query_height_m: tuple[float, float] = (1.2, 1.7)
    query_pitch_deg: float = 20.0
    query_roll_deg: float = 5.0
    query_min_overlap: float = 0.5  # fraction of query pixels whose 3D point the scan sees
    query_min_depth_m: float = 1.2  # median depth of the query view
    query_min_textured: float = 0.15  # fraction of the view on textured surfaces (not plain walls)
    changes: QueryChanges = field(default_factory=QueryChanges)

    def replace(self, **kw) -> "SynthConfig":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SynthConfig":
        d = dict(d)
        ch = QueryChanges(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("changes").items()})
        return cls(changes=ch, **{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


PRESETS: dict[str, SynthConfig] = {
    # unit-test fixture: 3 floors x 2 rooms, 6 scans = 216 cutouts at 320x240, 6 queries near the scans
    "tiny": SynthConfig(
        name="tiny",
        rooms_per_side=1,
        pano_width=1536,
        cloud_stride=1,
        cutout_size=(320, 240),
        n_queries=6,
        query_size=(320, 240),
        query_dist_m=(0.5, 1.5),
        query_pitch_deg=10.0,
        query_roll_deg=3.0,
        query_min_overlap=0.6,
        query_min_textured=0.25,
        changes=MILD,
    ),
    # make demo: 3 floors x 4 rooms, 12 scans = 432 cutouts at 640x480, 40 queries
    "demo": SynthConfig(name="demo"),
    # scale sweep: 3 floors x 10 rooms x 2 scans = 60 scans = 2160 cutouts, 60 queries (~5 min here)
    "medium": SynthConfig(
        name="medium",
        rooms_per_side=5,
        scans_per_room=2,
        room_width_m=(5.0, 8.0),
        room_depth_m=(5.0, 7.0),
        n_queries=60,
        cloud_stride=2,
    ),
    # InLoc scale: 5 floors x 28 rooms x 2 scans = 280 scans = 10080 cutouts, 356 queries
    "large": SynthConfig(
        name="large",
        n_confuser_floors=3,
        rooms_per_side=14,
        scans_per_room=2,
        room_width_m=(5.0, 8.0),
        room_depth_m=(5.0, 7.0),
        n_queries=356,
        cloud_stride=2,
    ),
}


def get_preset(preset: "str | SynthConfig") -> SynthConfig:
    if isinstance(preset, SynthConfig):
        return preset
    if preset not in PRESETS:
        raise InLocError(f"unknown synthetic preset {preset!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[preset]
