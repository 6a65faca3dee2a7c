"""The synthetic building: layout read-back, ground-truth consistency, determinism, query changes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from inloc.cli import main as cli_main
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.datasets.synthetic import (
    PRESETS,
    build_building,
    cast,
    generate,
    load_building,
    make_query_specs,
    render_query,
    render_view,
)
from inloc.datasets.synthetic.config import NONE
from inloc.errors import InLocError
from inloc.geometry import project_points

# a building small enough to generate twice in a test (2 scans, 72 cutouts of 64x48, 2 queries)
MICRO = PRESETS["tiny"].replace(
    name="micro",
    n_query_floors=1,
    n_confuser_floors=0,
    pano_width=256,
    cutout_size=(64, 48),
    n_queries=2,
    query_size=(64, 48),
    cloud_stride=4,
)


@pytest.fixture(scope="module")
def tiny(tiny_building):
    return read_inloc_layout(tiny_building), load_building(tiny_building)


def test_layout_reads_back(tiny, tiny_building):
    ds, b = tiny
    assert len(ds.database) == 6 * 36 and len(ds.queries) == 6
    assert ds.query_floors == ("F1", "F2") and ds.floors == ["F1", "F2", "F3"]  # F3: confuser, no queries
    assert all(q.pose is not None and q.floor in ds.query_floors for q in ds.queries)
    assert all((q.camera.width, q.camera.height) == (320, 240) for q in ds.queries)
    assert all(q.load_image().shape == (240, 320, 3) for q in ds.queries[:2])
    assert len(ds.scans) == 6
    xyz, rgb = ds.scans["F1/000"].load()
    assert len(xyz) == 1536 * 768 and rgb.dtype == np.uint8  # one point per panorama pixel
    # the scan -> floor transform is a real one (rotation about z + translation), not the identity
    P = ds.scans["F1/000"].scan_to_floor
    assert abs(P[2, 2] - 1) < 1e-12 and np.linalg.norm(P[:3, 3]) > 1 and abs(P[0, 0] - 1) > 1e-6
    # floors live in their own frames (different offsets)
    c = {f: np.mean([d.pose.center for d in ds.database if d.floor == f], axis=0) for f in ds.floors}
    assert np.linalg.norm(c["F1"][:2] - c["F2"][:2]) > 1.0
    # the scan's point cloud lies on the analytic surfaces: rays from the scan centre hit at the same range
    s = b.floor("F1").scans[0]
    pts = xyz[np.random.default_rng(0).choice(len(xyz), 200, replace=False)].astype(float)
    v = pts - s.position
    r = np.linalg.norm(v, axis=1)
    h = cast(b.scan_scene("F1"), s.position, v / r[:, None])
    assert np.abs(h.t - r).max() < 2e-3


def test_xyzcut_matches_analytic_geometry(tiny):
    ds, b = tiny
    rng = np.random.default_rng(1)
    for d in [ds.database[i] for i in (0, 17, 40, 100, 150, 215)]:
        xyz = d.load_xyz()
        assert not np.isnan(xyz).any()  # closed building: every ray hits
        uv = np.stack([rng.integers(0, d.camera.width, 30), rng.integers(0, d.camera.height, 30)], 1)
        X = xyz[uv[:, 1], uv[:, 0]].astype(float)
        c = d.pose.center
        v = X - c
        r = np.linalg.norm(v, axis=1)
        hits = cast(b.scan_scene(d.floor), c, v / r[:, None])  # independent ray cast, floor frame
        assert np.abs(hits.t - r).max() < 2e-3, d.name
        px, _ = project_points(d.pose, d.camera, X)  # the point belongs to its pixel
        assert np.abs(px - uv).max() < 1.5, d.name


def test_cutout_points_land_on_the_same_surface_in_the_query(tiny):
    """Cutout 3D points projected with the query's written reference pose land on the surface the
    query image shows (its depth as rendered at generation) and have the colour the unchanged
    building has there."""
    ds, b = tiny
    db = ds.db_by_name()
    specs = {s.name: s for s in make_query_specs(b)}
    cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for q in ds.queries:
        spec = specs[q.name]
        scan = f"{q.floor}/{spec.scan_id}"
        if scan not in cache:  # pitch-0 cutouts of the query's scan (the full ring of yaws)
            names = [n for n in db if db[n].scan == scan and n.endswith("_0.jpg")]
            cache[scan] = (
                np.concatenate([db[n].load_xyz().reshape(-1, 3)[::5] for n in names]),
                np.concatenate([db[n].load_image().reshape(-1, 3)[::5] for n in names]).astype(float),
            )
        X, col = cache[scan]
        depth_q = render_query(b, spec).depth  # the query as generated
        rgb_u, depth_u = render_view(b.scan_scene(q.floor), spec.camera, spec.pose)  # unchanged building
        px, z = project_points(q.pose, q.camera, X)  # the pose read from the files
        inside = (
            (z > 0.1)
            & (px[:, 0] > -0.5)
            & (px[:, 0] < q.camera.width - 0.5)
            & (px[:, 1] > -0.5)
            & (px[:, 1] < q.camera.height - 0.5)
        )
        assert inside.sum() > 1000, q.name
        iu, iv = np.round(px[inside]).astype(int).T
        same = np.abs(depth_q[iv, iu] - z[inside]) < 0.02
        # most points are the very surface the query sees (others: hidden from the query, moved
        # furniture, people)
        assert same.mean() > 0.5, q.name
        # in the unchanged building a point seen by the scan is never in front of the surface the
        # query sees (it would float in free space; slack: rounding to a pixel on slanted surfaces)
        assert np.quantile(depth_u[iv, iu] - z[inside], 0.99) < 0.05, q.name
        assert np.abs(rgb_u[iv, iu][same] - col[inside][same]).mean() < 8, q.name
        assert np.allclose(q.pose.matrix(), spec.pose.matrix(), atol=1e-9)


def _array_bytes(v) -> bytes:
    """The data of a loaded .mat variable; a cell array (object dtype: the scans' ``A``) element by element."""
    v = np.asarray(v)
    if v.dtype == object:
        return b"".join(_array_bytes(e) for e in v.ravel())
    return np.ascontiguousarray(v).tobytes()


def test_same_seed_identical_files_different_seed_different_building(tmp_path):
    a = generate(MICRO, 3, tmp_path / "a", progress=False, workers=3)
    c = generate(MICRO, 3, tmp_path / "c", progress=False, workers=1)

    def digest(root: Path) -> dict[str, str]:
        out = {}
        for p in sorted(root.rglob("*")):
            if p.is_file():
                if p.suffix == ".mat":  # the MAT header carries a creation date: hash the variables
                    m = scipy.io.loadmat(str(p))
                    data = b"".join(k.encode() + _array_bytes(m[k]) for k in sorted(m) if not k.startswith("__"))
                else:
                    data = p.read_bytes()
                out[str(p.relative_to(root))] = hashlib.sha256(data).hexdigest()
        return out

    da = digest(a)
    assert len([k for k in da if k.endswith(".jpg")]) == 72 + 2
    assert da == digest(c)
    b0, b1 = build_building(MICRO, 3), build_building(MICRO, 4)
    s0, s1 = b0.scan_scene("F1"), b1.scan_scene("F1")
    assert s0.lo.shape != s1.lo.shape or not np.allclose(s0.lo, s1.lo)
    assert not np.allclose(b0.floors[0].scans[0].position, b1.floors[0].scans[0].position)


def test_query_changes_are_applied(tiny):
    ds, b = tiny
    plan = b.floor("F1")
    qf = b.query_furniture["F1"]
    assert any(i.label == "added" for i in qf)  # n_add_per_room > 0
    specs = make_query_specs(b)
    with_people = [s for s in specs if s.people]
    assert with_people, "the tiny preset must have occluded queries"
    s = with_people[0]
    rq = render_query(b, s)
    assert rq.occluder_mask.any() and rq.rgb.shape == (240, 320, 3)
    # without the changes: no people, no gain / colour / noise -> same pixels as the plain render
    b_none = build_building(PRESETS["tiny"].replace(changes=NONE), 0)
    assert b_none.query_furniture["F1"] is not None
    assert [i.label for i in b_none.query_furniture["F1"]] == [i.label for i in b_none.floor("F1").furniture]
    s0 = make_query_specs(b_none)[0]
    assert not s0.people and s0.gain == 1.0
    r0 = render_query(b_none, s0)
    assert not r0.occluder_mask.any()
    plain_rgb, _ = render_view(b_none.query_scene(s0.floor), s0.camera, s0.pose)
    assert np.abs(r0.rgb.astype(int) - plain_rgb).max() <= 1
    # with changes the same pose renders differently (lights, gain, noise)
    s1 = specs[0]
    r1 = render_query(b, s1)
    base, _ = render_view(b.scan_scene(s1.floor), s1.camera, s1.pose)
    assert np.abs(r1.rgb.astype(float) - base).mean() > 2.0
    assert plan.furniture is not qf


def test_errors_and_cli(tmp_path, tiny_building):
    with pytest.raises(InLocError):
        generate("nope", 0, tmp_path / "x")
    with pytest.raises(InLocError):
        generate("tiny", 0, tiny_building)  # exists, no overwrite
    with pytest.raises(InLocError):
        load_building(tmp_path)
    assert cli_main(["synth", "--preset", "tiny", "--out", str(tiny_building)]) == 2
    assert not list(tmp_path.iterdir())  # nothing half-written


def _floor_textures(b, name):
    f = b.floor(name)
    return {
        int(m)
        for it in f.structure + f.furniture + b.query_furniture.get(name, [])
        for m in np.unique(it.mat)
        if m >= 0
    }


def test_per_query_floor_decor_shares_no_texture():
    """decor="shared": every floor shows the same doors / prints / carpets (look-alike rooms);
    "per_query_floor": the second query floor shares no texture or photograph with the others (a floor left
    out of the database is then genuinely unmapped), the confuser keeps floor 0's library."""
    cfg = PRESETS["tiny"]
    shared = build_building(cfg, 0)
    own = build_building(cfg.replace(decor="per_query_floor"), 0)
    t = {n: _floor_textures(shared, n) for n in ("F1", "F2", "F3")}
    assert t["F2"] & (t["F1"] | t["F3"])  # identical textures across floors
    u = {n: _floor_textures(own, n) for n in ("F1", "F2", "F3")}
    assert u["F2"] and not u["F2"] & (u["F1"] | u["F3"])
    assert u["F3"] <= set(range(len(shared.materials)))  # confuser: floor 0's library
    photos = lambda b, ts: {b.materials[i].name for i in ts if b.materials[i].name.startswith("photo_")}  # noqa: E731
    assert not photos(own, u["F2"]) & photos(own, u["F1"] | u["F3"])
    # the same layout (walls) either way: only the decor differs
    assert np.allclose(shared.floor("F2").rooms, own.floor("F2").rooms)
    with pytest.raises(InLocError, match="decor"):
        build_building(cfg.replace(decor="mixed"), 0)
