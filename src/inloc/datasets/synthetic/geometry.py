"""Floor plans of the synthetic building: rooms off a corridor, walls with doorways, furniture as boxes.

A floor (local frame, then shifted by the floor's own offset) is a corridor along x with
``rooms_per_side`` rooms on each side. Walls are thin boxes with doorway gaps and lintels; every
solid is an axis-aligned box, grouped into ``Item`` s so query-time changes move or remove whole
pieces of furniture. Long boxes are split into <= 2.5 m pieces so the renderer's cone culling is tight.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .config import QueryChanges, SynthConfig
from .render import DECOR, FURNITURE, OCCLUDER, STRUCTURE, Scene
from .textures import PHOTOS, Material, books, carpet, door, load_photo, person, plain, procedural_poster, tiles, wood

WALL_T = 0.15
DOOR_W, DOOR_H = 1.0, 2.1
MAX_PIECE = 2.5
SIDES = {"S": 3, "N": 2, "W": 1, "E": 0}  # wall side of a room -> face index looking into the room


@dataclass
class Item:
    """Boxes that move together (a chair, a table with legs, a wall piece)."""

    kind: int
    lo: np.ndarray
    hi: np.ndarray
    mat: np.ndarray  # kx6 face materials
    label: str = ""
    room: int = -1
    movable: bool = False

    def shifted(self, dx: float, dy: float) -> "Item":
        d = np.array([dx, dy, 0.0])
        return replace(self, lo=self.lo + d, hi=self.hi + d)


@dataclass
class ScanSpot:
    scan_id: str
    room: int
    position: np.ndarray  # floor frame
    yaw: float  # scan frame rotation about z (radians)

    @property
    def P_after(self) -> np.ndarray:
        """4x4 scan -> floor."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        P = np.eye(4)
        P[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        P[:3, 3] = self.position
        return P


@dataclass
class FloorPlan:
    name: str
    height: float
    rooms: np.ndarray  # Rx4 x0 y0 x1 y1 (wall centre lines, floor frame)
    room_is_corridor: list[bool]
    structure: list[Item]
    furniture: list[Item]  # movable items (changed at query time)
    lights: np.ndarray
    light_power: np.ndarray
    light_room: np.ndarray
    scans: list[ScanSpot] = field(default_factory=list)
    has_queries: bool = True

    def interior(self, r: int, margin: float = 0.0) -> np.ndarray:
        x0, y0, x1, y1 = self.rooms[r]
        m = WALL_T / 2 + margin
        return np.array([x0 + m, y0 + m, x1 - m, y1 - m])

    def scene(
        self,
        materials: list[Material],
        furniture: list[Item] | None = None,
        extra: list[Item] = (),
        lights: np.ndarray | None = None,
        light_power: np.ndarray | None = None,
        light_color: np.ndarray | None = None,
    ) -> Scene:
        items = self.structure + list(self.furniture if furniture is None else furniture) + list(extra)
        return Scene(
            np.concatenate([i.lo for i in items]),
            np.concatenate([i.hi for i in items]),
            np.concatenate([i.mat for i in items]).astype(np.int32),
            np.concatenate([np.full(len(i.lo), i.kind, np.int8) for i in items]),
            materials,
            self.rooms,
            self.lights if lights is None else lights,
            self.light_power if light_power is None else light_power,
            self.light_room,
            np.ones(3, np.float32) if light_color is None else light_color,
        )


# --------------------------------------------------------------------------------------- materials
def make_materials(rng: np.random.Generator, photos: tuple[str, ...] = PHOTOS) -> tuple[list[Material], dict[str, int]]:
    """A material library: with ``SynthConfig.decor = "shared"`` the building's one library, shared by all
    floors (identical doors, chairs, tiles, prints); with "per_query_floor" one per query floor (own
    textures from its own generator, its own subset of the ``photos``)."""
    mats: list[Material] = []
    idx: dict[str, int] = {}

    def add(name, tex, size):
        idx[name] = len(mats)
        mats.append(Material(name, tex.astype(np.float32), size))

    palette = [(0.92, 0.91, 0.88), (0.85, 0.86, 0.86), (0.9, 0.85, 0.75), (0.78, 0.84, 0.88), (0.88, 0.9, 0.82)]
    for k, ci in enumerate(rng.permutation(len(palette))[:4]):
        add(f"paint{k}", plain(rng, palette[ci], amp=0.025), (2.0, 2.0))
    add("white", plain(rng, (0.95, 0.95, 0.95), amp=0.01), (1.0, 1.0))
    add("tiles", tiles(rng, (0.72, 0.7, 0.66), (0.45, 0.43, 0.4)), (0.6, 0.6))
    add("ceiling", tiles(rng, (0.93, 0.93, 0.92), (0.75, 0.75, 0.75), grout_frac=0.02, amp=0.02), (0.6, 0.6))
    cpairs = [
        ((0.55, 0.2, 0.2), (0.3, 0.3, 0.35)),
        ((0.2, 0.3, 0.5), (0.5, 0.5, 0.45)),
        ((0.35, 0.45, 0.25), (0.6, 0.55, 0.4)),
    ]
    for k, (c1, c2) in enumerate(cpairs):
        add(f"carpet{k}", carpet(rng, c1, c2), (1.5, 1.5))
    add("wood_light", wood(rng, (0.75, 0.58, 0.4)), (1.2, 1.2))
    add("wood_dark", wood(rng, (0.42, 0.28, 0.18)), (1.2, 1.2))
    add("door", door(rng, (0.6, 0.45, 0.3)), None)
    add("chair", plain(rng, tuple(rng.random(3) * 0.5 + 0.2), amp=0.05), (0.5, 0.5))
    add("metal", plain(rng, (0.55, 0.56, 0.58), amp=0.05), (1.0, 1.0))
    add("concrete", plain(rng, (0.7, 0.7, 0.68), amp=0.12), (1.5, 1.5))
    for k in range(4):
        add(f"books{k}", books(rng), None)
    for name in photos:
        add(f"photo_{name}", load_photo(name), None)
    for k in range(4):
        add(f"print{k}", procedural_poster(rng), None)
    for k in range(6):
        add(f"person{k}", person(rng), None)
    return mats, idx


# --------------------------------------------------------------------------------------- boxes
def _split(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a box into pieces no longer than MAX_PIECE along x and y."""
    nx, ny = (np.ceil((hi[:2] - lo[:2]) / MAX_PIECE).astype(int)).clip(1)
    xs, ys = np.linspace(lo[0], hi[0], nx + 1), np.linspace(lo[1], hi[1], ny + 1)
    X0, Y0 = np.meshgrid(xs[:-1], ys[:-1], indexing="ij")
    X1, Y1 = np.meshgrid(xs[1:], ys[1:], indexing="ij")
    n = X0.size
    return (
        np.stack([X0.ravel(), Y0.ravel(), np.full(n, lo[2])], 1),
        np.stack([X1.ravel(), Y1.ravel(), np.full(n, hi[2])], 1),
    )


def _item(kind, boxes, mats, label="", room=-1, movable=False, split=False) -> Item:
    lo, hi, mm = [], [], []
    for (a, b), m in zip(boxes, mats):
        a, b = np.asarray(a, float), np.asarray(b, float)
        if split:
            a, b = _split(a, b)
        else:
            a, b = a[None], b[None]
        lo.append(a), hi.append(b), mm.append(np.tile(np.asarray(m, int), (len(a), 1)))
    return Item(kind, np.concatenate(lo), np.concatenate(hi), np.concatenate(mm), label, room, movable)


def _m6(all_: int, front: int | None = None, face: int | None = None) -> list[int]:
    m = [all_] * 6
    if front is not None:
        m[face] = front
    return m


# ------------------------------------------------------------------------------------ floor layout
@dataclass(frozen=True)
class Layout:
    widths_s: tuple[float, ...]
    widths_n: tuple[float, ...]
    depth_s: float
    depth_n: float
    corridor: float
    height: float
    doors_s: tuple[float, ...]  # doorway centre as a fraction of each room's width
    doors_n: tuple[float, ...]


def make_layout(cfg: SynthConfig, rng: np.random.Generator) -> Layout:
    n = cfg.rooms_per_side
    ws = rng.uniform(*cfg.room_width_m, n)
    wn = rng.dirichlet(np.full(n, 8.0)) * ws.sum() if n > 1 else ws.copy()
    wn = np.clip(wn, cfg.room_width_m[0] * 0.8, None)
    wn *= ws.sum() / wn.sum()
    return Layout(
        tuple(ws),
        tuple(wn),
        float(rng.uniform(*cfg.room_depth_m)),
        float(rng.uniform(*cfg.room_depth_m)),
        float(rng.uniform(*cfg.corridor_width_m)),
        float(rng.uniform(*cfg.floor_height_m)),
        tuple(rng.uniform(0.25, 0.75, n)),
        tuple(rng.uniform(0.25, 0.75, n)),
    )


class _FloorBuilder:
    def __init__(
        self,
        name: str,
        lay: Layout,
        cfg: SynthConfig,
        mats: dict[str, int],
        rng: np.random.Generator,
        has_queries: bool,
    ):
        self.name, self.lay, self.cfg, self.M, self.rng = name, lay, cfg, mats, rng
        self.has_queries = has_queries
        self.H = lay.height
        self.rooms: list[tuple[float, float, float, float]] = []
        self.corridor: list[bool] = []
        self.doors: dict[int, tuple[str, float, float]] = {}  # room -> (side, a, b) doorway interval
        self.structure: list[Item] = []
        self.furniture: list[Item] = []

    # walls --------------------------------------------------------------------------------------
    def wall(self, axis: int, at: float, a: float, b: float, gaps: list[tuple[float, float]]) -> None:
        """A wall along x (axis 0, at y=at) or y (axis 1, at x=at) from a to b with doorway gaps."""
        th, H = WALL_T / 2, self.H
        cuts = [a - th] + [v for g in sorted(gaps) for v in g] + [b + th]
        boxes = []
        for s, e in zip(cuts[::2], cuts[1::2]):
            if e - s > 1e-3:
                boxes.append((s, e, 0.0, H))
        for s, e in sorted(gaps):
            boxes.append((s, e, DOOR_H, H))
        for s, e, z0, z1 in boxes:
            lo = [s, at - th, z0] if axis == 0 else [at - th, s, z0]
            hi = [e, at + th, z1] if axis == 0 else [at + th, e, z1]
            self.structure.append(_item(STRUCTURE, [(lo, hi)], [[-1] * 6], "wall", split=True))

    def build_structure(self) -> None:
        L = self.lay
        xs = np.concatenate([[0], np.cumsum(L.widths_s)])
        xn = np.concatenate([[0], np.cumsum(L.widths_n)])
        ys, yc = L.depth_s, L.depth_s + L.corridor
        yn = yc + L.depth_n
        Lx = float(xs[-1])
        gaps_s, gaps_n = [], []
        for i in range(len(L.widths_s)):
            self.rooms.append((xs[i], 0.0, xs[i + 1], ys)), self.corridor.append(False)
            c = xs[i] + WALL_T + DOOR_W / 2 + L.doors_s[i] * (L.widths_s[i] - 2 * WALL_T - DOOR_W)
            gaps_s.append((c - DOOR_W / 2, c + DOOR_W / 2))
            self.doors[len(self.rooms) - 1] = ("N", *gaps_s[-1])
        self.rooms.append((0.0, ys, Lx, yc)), self.corridor.append(True)
        for i in range(len(L.widths_n)):
            self.rooms.append((xn[i], yc, xn[i + 1], yn)), self.corridor.append(False)
            c = xn[i] + WALL_T + DOOR_W / 2 + L.doors_n[i] * (L.widths_n[i] - 2 * WALL_T - DOOR_W)
            gaps_n.append((c - DOOR_W / 2, c + DOOR_W / 2))
            self.doors[len(self.rooms) - 1] = ("S", *gaps_n[-1])
        self.wall(0, 0.0, 0.0, Lx, []), self.wall(0, yn, 0.0, Lx, [])
        self.wall(1, 0.0, 0.0, yn, []), self.wall(1, Lx, 0.0, yn, [])
        self.wall(0, ys, 0.0, Lx, gaps_s), self.wall(0, yc, 0.0, Lx, gaps_n)
        for x in xs[1:-1]:
            self.wall(1, x, 0.0, ys, [])
        for x in xn[1:-1]:
            self.wall(1, x, yc, yn, [])
        # floors and ceilings per room
        floor_mats = ["tiles", "carpet0", "carpet1", "carpet2", "wood_light"]
        for r, (x0, y0, x1, y1) in enumerate(self.rooms):
            fm = self.M["tiles"] if self.corridor[r] else self.M[floor_mats[self.rng.integers(len(floor_mats))]]
            self.structure.append(
                _item(
                    STRUCTURE,
                    [([x0, y0, -0.1], [x1, y1, 0.0])],
                    [_m6(self.M["concrete"], fm, 5)],
                    "floor",
                    r,
                    split=True,
                )
            )
            self.structure.append(
                _item(
                    STRUCTURE,
                    [([x0, y0, self.H], [x1, y1, self.H + 0.1])],
                    [_m6(self.M["concrete"], self.M["ceiling"], 4)],
                    "ceiling",
                    r,
                    split=True,
                )
            )

    def paint_walls(self) -> None:
        """Each wall face takes the paint of the room it faces."""
        paint = [self.M[f"paint{self.rng.integers(4)}"] for _ in self.rooms]
        rooms = np.array(self.rooms)
        for it in self.structure:
            if it.label != "wall":
                continue
            c = (it.lo + it.hi) / 2
            for f in range(6):
                p = c.copy()
                ax, sgn = f // 2, (1 if f % 2 else -1)
                p[:, ax] = (it.hi if sgn > 0 else it.lo)[:, ax] + 0.1 * sgn
                inside = (
                    (p[:, None, 0] >= rooms[:, 0])
                    & (p[:, None, 0] <= rooms[:, 2])
                    & (p[:, None, 1] >= rooms[:, 1])
                    & (p[:, None, 1] <= rooms[:, 3])
                )
                r = np.where(inside.any(1), inside.argmax(1), 0)
                it.mat[:, f] = np.array(paint)[r]

    # furniture ---------------------------------------------------------------------------------
    def wall_item(
        self,
        r: int,
        side: str,
        a: float,
        b: float,
        depth: float,
        z0: float,
        z1: float,
        kind: int,
        front: int,
        other: int,
        label: str,
        used: dict,
    ) -> Item:
        x0, y0, x1, y1 = self.interior_rect(r)
        if side == "S":
            lo, hi = [a, y0, z0], [b, y0 + depth, z1]
        elif side == "N":
            lo, hi = [a, y1 - depth, z0], [b, y1, z1]
        elif side == "W":
            lo, hi = [x0, a, z0], [x0 + depth, b, z1]
        else:
            lo, hi = [x1 - depth, a, z0], [x1, b, z1]
        used.setdefault(side, []).append((a, b, z0, z1))
        return _item(kind, [(lo, hi)], [_m6(other, front, SIDES[side])], label, r)

    def interior_rect(self, r: int) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = self.rooms[r]
        m = WALL_T / 2
        return x0 + m, y0 + m, x1 - m, y1 - m

    def free_interval(self, r, side, width, z0, z1, used) -> tuple[float, float] | None:
        x0, y0, x1, y1 = self.interior_rect(r)
        a0, b0 = (x0, x1) if side in "SN" else (y0, y1)
        for _ in range(30):
            a = self.rng.uniform(a0 + 0.1, b0 - width - 0.1) if b0 - a0 > width + 0.2 else None
            if a is None:
                return None
            b = a + width
            if all(b + 0.1 < s or a - 0.1 > e or z1 < zs or z0 > ze for s, e, zs, ze in used.get(side, [])):
                return a, b
        return None

    def free_spot(self, r, w, d, occupied, margin=0.25) -> tuple[float, float] | None:
        x0, y0, x1, y1 = self.interior_rect(r)
        for _ in range(40):
            if x1 - x0 < w + 2 * margin or y1 - y0 < d + 2 * margin:
                return None
            x = self.rng.uniform(x0 + margin, x1 - margin - w)
            y = self.rng.uniform(y0 + margin, y1 - margin - d)
            if all(x + w < a or x > b or y + d < c or y > e for a, c, b, e in occupied):
                occupied.append((x - 0.3, y - 0.3, x + w + 0.3, y + d + 0.3))
                return x, y
        return None

    def table(self, x, y, w, d, r) -> Item:
        h, M = self.rng.uniform(0.72, 0.76), self.M
        top = ([x, y, h - 0.04], [x + w, y + d, h])
        legs = [
            ([lx, ly, 0.0], [lx + 0.05, ly + 0.05, h - 0.04])
            for lx in (x + 0.03, x + w - 0.08)
            for ly in (y + 0.03, y + d - 0.08)
        ]
        tm = M["wood_light"] if self.rng.random() < 0.5 else M["wood_dark"]
        return _item(FURNITURE, [top] + legs, [[tm] * 6] + [[M["metal"]] * 6] * 4, "table", r, True)

    def chair(self, x, y, facing, r) -> Item:
        M, s = self.M, 0.45
        seat = ([x, y, 0.43], [x + s, y + s, 0.48])
        bx = {
            "S": ([x, y + s - 0.05, 0.48], [x + s, y + s, 0.92]),
            "N": ([x, y, 0.48], [x + s, y + 0.05, 0.92]),
            "W": ([x + s - 0.05, y, 0.48], [x + s, y + s, 0.92]),
            "E": ([x, y, 0.48], [x + 0.05, y + s, 0.92]),
        }
        legs = [([lx, ly, 0.0], [lx + 0.04, ly + 0.04, 0.43]) for lx in (x, x + s - 0.04) for ly in (y, y + s - 0.04)]
        return _item(
            FURNITURE, [seat, bx[facing]] + legs, [[M["chair"]] * 6] * 2 + [[M["metal"]] * 6] * 4, "chair", r, True
        )

    def cabinet(self, x, y, w, d, r) -> Item:
        h = self.rng.uniform(0.6, 1.2)
        m = self.M["wood_dark"] if self.rng.random() < 0.5 else self.M["metal"]
        return _item(FURNITURE, [([x, y, 0.0], [x + w, y + d, h])], [[m] * 6], "cabinet", r, True)

    def furnish(self, r: int, scan_xy: list[np.ndarray], photos: list[str], aspects: dict[str, float]) -> None:
        rng, M = self.rng, self.M
        occupied = [(p[0] - 0.8, p[1] - 0.8, p[0] + 0.8, p[1] + 0.8) for p in scan_xy]
        used: dict = {}
        if r in self.doors:  # keep the doorway and the floor in front of it free
            side, a, b = self.doors[r]
            used[side] = [(a - 0.3, b + 0.3, 0.0, 10.0)]
            x0, y0, x1, y1 = self.interior_rect(r)
            occupied.append((a - 0.3, y1 - 1.4, b + 0.3, y1) if side == "N" else (a - 0.3, y0, b + 0.3, y0 + 1.4))
        sides = [s for s in "SNWE"]
        # shelves (textured fronts) against walls
        for _ in range(rng.integers(1, 4)):
            side = sides[rng.integers(4)]
            w, h = rng.uniform(0.8, 1.6), rng.uniform(1.6, 2.0)
            iv = self.free_interval(r, side, w, 0.0, h, used)
            if iv:
                it = self.wall_item(
                    r, side, *iv, 0.35, 0.0, h, STRUCTURE, M[f"books{rng.integers(4)}"], M["wood_dark"], "shelf", used
                )
                self.structure.append(it)
                occupied.append((it.lo[0, 0] - 0.1, it.lo[0, 1] - 0.1, it.hi[0, 0] + 0.1, it.hi[0, 1] + 0.1))
        # posters / photographs and closed doors on walls
        for _ in range(rng.integers(3, 7)):
            side = sides[rng.integers(4)]
            name = photos[rng.integers(len(photos))]
            w = rng.uniform(0.7, 1.5)
            hgt = w * float(np.clip(aspects.get(name, 0.75), 0.5, 1.2))  # the print's own aspect ratio
            zc = rng.uniform(1.3, 1.7)
            iv = self.free_interval(r, side, w, zc - hgt / 2, zc + hgt / 2, used)
            if iv:
                self.structure.append(
                    self.wall_item(
                        r, side, *iv, 0.02, zc - hgt / 2, zc + hgt / 2, DECOR, M[name], M["white"], "poster", used
                    )
                )
        if rng.random() < 0.7:
            side = sides[rng.integers(4)]
            iv = self.free_interval(r, side, 0.95, 0.0, DOOR_H, used)
            if iv:
                self.structure.append(
                    self.wall_item(r, side, *iv, 0.04, 0.0, DOOR_H, DECOR, M["door"], M["white"], "door", used)
                )
        # a pillar in big rooms
        x0, y0, x1, y1 = self.interior_rect(r)
        if (x1 - x0) * (y1 - y0) > 24 and rng.random() < 0.6:
            sp = self.free_spot(r, 0.4, 0.4, occupied, margin=0.8)
            if sp:
                self.structure.append(
                    _item(
                        STRUCTURE,
                        [([sp[0], sp[1], 0.0], [sp[0] + 0.4, sp[1] + 0.4, self.H])],
                        [[M["concrete"]] * 6],
                        "pillar",
                        r,
                    )
                )
        # tables with identical chairs, cabinets (movable)
        for _ in range(rng.integers(1, 3)):
            w, d = rng.uniform(1.0, 1.8), rng.uniform(0.6, 0.9)
            if rng.random() < 0.5:
                w, d = d, w
            sp = self.free_spot(r, w + 1.0, d + 1.0, occupied)
            if not sp:
                continue
            x, y = sp[0] + 0.5, sp[1] + 0.5
            self.furniture.append(self.table(x, y, w, d, r))
            for k in range(rng.integers(1, 4)):
                side = "SNWE"[rng.integers(4)]
                cx = {
                    "S": (x + rng.uniform(0, w - 0.45), y - 0.5),
                    "N": (x + rng.uniform(0, w - 0.45), y + d + 0.05),
                    "W": (x - 0.5, y + rng.uniform(0, d - 0.45)),
                    "E": (x + w + 0.05, y + rng.uniform(0, d - 0.45)),
                }
                facing = {"S": "N", "N": "S", "W": "E", "E": "W"}[side]
                if (side in "SN" and w >= 0.45) or (side in "WE" and d >= 0.45):
                    self.furniture.append(self.chair(*cx[side], facing, r))
        for _ in range(rng.integers(0, 3)):
            w, d = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.6)
            sp = self.free_spot(r, w, d, occupied)
            if sp:
                self.furniture.append(self.cabinet(*sp, w, d, r))

    def lights(self):
        pos, room, power = [], [], []
        for r, (x0, y0, x1, y1) in enumerate(self.rooms):
            nx, ny = max(1, round((x1 - x0) / 3.5)), max(1, round((y1 - y0) / 3.5))
            for i in range(nx):
                for j in range(ny):
                    pos.append([x0 + (i + 0.5) * (x1 - x0) / nx, y0 + (j + 0.5) * (y1 - y0) / ny, self.H - 0.05])
                    room.append(r), power.append(self.rng.uniform(2.2, 3.0))
        return np.array(pos), np.array(power), np.array(room)


def make_floor(
    name: str,
    lay: Layout,
    cfg: SynthConfig,
    materials: dict[str, int],
    rng: np.random.Generator,
    has_queries: bool,
    offset: np.ndarray,
    aspects: dict[str, float] | None = None,
) -> FloorPlan:
    """One floor: structure, scans (about one per room), furniture, lights; shifted by ``offset``."""
    b = _FloorBuilder(name, lay, cfg, materials, rng, has_queries)
    b.build_structure()
    b.paint_walls()
    photos = [k for k in materials if k.startswith("photo_") or k.startswith("print")]
    photos = [photos[i] for i in rng.permutation(len(photos))[: max(3, len(photos) // 2)]]
    scans: list[ScanSpot] = []
    for r in range(len(b.rooms)):
        if b.corridor[r]:
            continue
        x0, y0, x1, y1 = b.interior_rect(r)
        k = cfg.scans_per_room
        along_x = (x1 - x0) >= (y1 - y0)
        spots = []
        for i in range(k):
            fx = (i + 0.5) / k if along_x else 0.5
            fy = (i + 0.5) / k if not along_x else 0.5
            jx, jy = rng.uniform(-0.12, 0.12, 2) * [
                (x1 - x0) / (k if along_x else 1),
                (y1 - y0) / (1 if along_x else k),
            ]
            p = np.array([x0 + fx * (x1 - x0) + jx, y0 + fy * (y1 - y0) + jy, rng.uniform(*cfg.scan_height_m)])
            spots.append(p)
            scans.append(ScanSpot(f"{len(scans):03d}", r, p, float(rng.uniform(0, 2 * np.pi))))
        b.furnish(r, spots, photos, aspects or {})
    lp, lpow, lroom = b.lights()
    d = np.asarray(offset, float)
    shift = lambda it: replace(it, lo=it.lo + d, hi=it.hi + d)  # noqa: E731
    rooms = np.array(b.rooms) + np.array([d[0], d[1], d[0], d[1]])
    for s in scans:
        s.position = s.position + d
    return FloorPlan(
        name,
        lay.height,
        rooms,
        b.corridor,
        [shift(i) for i in b.structure],
        [shift(i) for i in b.furniture],
        lp + d,
        lpow,
        lroom,
        scans,
        has_queries,
    )


def query_time_furniture(
    plan: FloorPlan, ch: QueryChanges, materials: dict[str, int], rng: np.random.Generator
) -> list[Item]:
    """The floor's furniture when the queries were taken: some moved, some removed, some added."""
    out = []
    for it in plan.furniture:
        u = rng.random()
        if u < ch.p_remove:
            continue
        if u < ch.p_remove + ch.p_move:
            it = it.shifted(*rng.uniform(-ch.move_dist_m, ch.move_dist_m, 2))
        out.append(it)
    for r in range(len(plan.rooms)):
        if plan.room_is_corridor[r]:
            continue
        x0, y0, x1, y1 = plan.interior(r, 0.3)
        for _ in range(ch.n_add_per_room):
            w, d, h = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.7), rng.uniform(0.5, 1.1)
            if x1 - x0 < w or y1 - y0 < d:
                continue
            x, y = rng.uniform(x0, x1 - w), rng.uniform(y0, y1 - d)
            m = materials["chair"] if rng.random() < 0.5 else materials["wood_light"]
            out.append(_item(FURNITURE, [([x, y, 0.0], [x + w, y + d, h])], [[m] * 6], "added", r, True))
    return out


def person_box(xy: np.ndarray, rng: np.random.Generator, materials: dict[str, int]) -> Item:
    """A people-sized occluder standing at ``xy``."""
    w, d, h = rng.uniform(0.4, 0.55), rng.uniform(0.25, 0.35), rng.uniform(1.55, 1.9)
    m = materials[f"person{rng.integers(6)}"]
    lo, hi = [xy[0] - w / 2, xy[1] - d / 2, 0.0], [xy[0] + w / 2, xy[1] + d / 2, h]
    return _item(OCCLUDER, [(lo, hi)], [[m] * 6], "person")
