"""DensePV: renderer, DenseRootSIFT reference, PV score, acceptance rule."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from inloc import kernels
from inloc.config import AcceptanceConfig, PVConfig, get_config
from inloc.datasets.model import ArrayPoints, DatabaseImage, Scan
from inloc.errors import InLocError
from inloc.features.dense_sift import dense_sift
from inloc.geometry import Camera, Pose, look_at
from inloc.verify import (
    CandidateEvidence,
    decide,
    pv_score,
    render_points,
    render_scale,
    select_best,
    verify_candidates,
)
from inloc.verify.points import CandidatePoints, ScanCache, fuse
from inloc.verify.render import fill_holes

# ------------------------------------------------------------------------ analytic textured room
ROOM = np.array([5.0, 4.0, 2.5])  # box [0,5] x [0,4] x [0,2.5] m, z up
_rng = np.random.default_rng(7)
_NOISE = _rng.random((3, 52, 42, 27)).astype(np.float32)  # value noise on a 10 cm lattice, per channel


def texture(p: np.ndarray) -> np.ndarray:
    """Colour (N,3 uint8) of room surface points: smooth value noise + sharp stripes (non-repetitive)."""
    c = (p / 0.1).T
    n = np.stack([map_coordinates(_NOISE[k], c, order=1, mode="nearest") for k in range(3)], 1)
    sharp = (map_coordinates(_NOISE[0], c * 0.37, order=1, mode="nearest") > 0.5)[:, None]
    return np.clip(40 + 150 * n + 60 * sharp, 0, 255).astype(np.uint8)


def raycast(pose: Pose, cam: Camera) -> np.ndarray:
    """Exact image of the room interior seen from ``pose`` (camera inside the room)."""
    c = pose.center
    d = cam.bearings(cam.pixel_grid().reshape(-1, 2)) @ pose.R  # world directions
    with np.errstate(divide="ignore"):
        tt = np.where(d > 0, (ROOM - c) / d, np.where(d < 0, -c / d, np.inf))
    p = c + d * tt.min(1, keepdims=True)
    return texture(p).reshape(cam.height, cam.width, 3)


def room_points(spacing: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Coloured points on the 6 faces of the room, on a regular grid."""
    pts = []
    for ax in range(3):
        a, b = [k for k in range(3) if k != ax]
        ga, gb = np.meshgrid(np.arange(spacing / 2, ROOM[a], spacing), np.arange(spacing / 2, ROOM[b], spacing))
        for val in (0.0, ROOM[ax]):
            p = np.zeros((ga.size, 3))
            p[:, a], p[:, b], p[:, ax] = ga.ravel(), gb.ravel(), val
            pts.append(p)
    xyz = np.concatenate(pts).astype(np.float32)
    return xyz, texture(xyz.astype(float))


@pytest.fixture(scope="module")
def room():
    xyz, rgb = room_points()
    cam = Camera.from_fov(320, 240, 60)
    pose = look_at([1.2, 1.0, 1.3], [4.0, 3.0, 1.1])
    return xyz, rgb, cam, pose, raycast(pose, cam)


def perturb(pose: Pose, dt=(0, 0, 0), rotvec_deg=(0, 0, 0)) -> Pose:
    """Move the camera centre by ``dt`` (world) and rotate the camera by ``rotvec_deg`` (camera frame)."""
    dR = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix()
    return Pose.from_center(dR @ pose.R, pose.center + np.asarray(dt, float))


# ----------------------------------------------------------------------------------- renderer
def test_render_reproduces_view_on_masked_pixels(room):
    xyz, rgb, cam, pose, img = room
    r = render_points(xyz, rgb, pose, cam)
    assert r.rgb.shape == img.shape and r.mask.dtype == bool
    assert r.mask.mean() > 0.9  # 1 cm points, >= ~1 px apart: a few pinholes only
    err = np.abs(r.rgb.astype(int) - img.astype(int))[r.mask]
    assert np.median(err) <= 3 and np.mean(err) < 6  # nearest-point colour vs exact ray cast
    assert np.all(np.isinf(r.depth[~r.mask])) and np.all(r.depth[r.mask] > 0)
    # depth of the z-buffer = true z-depth of the ray cast surface (within the point spacing)
    c = pose.center
    d = cam.bearings(cam.pixel_grid().reshape(-1, 2)) @ pose.R
    with np.errstate(divide="ignore"):
        tt = np.where(d > 0, (ROOM - c) / d, np.where(d < 0, -c / d, np.inf)).min(1)
    zt = (tt * (d @ pose.R.T)[:, 2]).reshape(cam.height, cam.width)
    assert np.median(np.abs(r.depth[r.mask] - zt[r.mask])) < 0.01


def test_render_zbuffer_nearest_wins():
    cam = Camera(10, 10, 5, 5, 11, 11)
    xyz = np.array([[0, 0, 5.0], [0, 0, 2.0], [0, 0, 3.0], [0.2, 0, 1.0]], np.float32)
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8)
    r = render_points(xyz, rgb, Pose.identity(), cam)
    assert r.mask.sum() == 2 and tuple(r.rgb[5, 5]) == (0, 255, 0) and r.depth[5, 5] == 2.0
    assert tuple(r.rgb[5, 7]) == (9, 9, 9)
    r3 = render_points(xyz[1:2], rgb[1:2], Pose.identity(), cam, splat=3)
    assert r3.mask.sum() == 9 and r3.mask[4:7, 4:7].all()


def test_render_colours_match_a_per_point_zbuffer():
    """Every rendered pixel holds the colour of its nearest point, and of equal-depth points the last one in
    order (what frustum culling keeps by preserving the stored order): a per-point loop as reference."""
    rng = np.random.default_rng(4)
    cam = Camera(40, 40, 15.5, 11.5, 32, 24)
    xyz = np.concatenate([rng.uniform([-1, -1, 1], [1, 1, 3], (3000, 3)), np.tile([[0.1, 0.05, 2.0]], (5, 1))]).astype(
        np.float32
    )  # 5 points at one depth
    rgb = rng.integers(0, 256, xyz.shape, dtype=np.uint8)
    for splat in (1, 3):
        r = render_points(xyz, rgb, Pose.identity(), cam, splat=splat)
        depth = np.full((24, 32), np.inf, np.float32)
        img = np.zeros((24, 32, 3), np.uint8)
        zs = xyz[:, 2]
        us = np.rint(xyz[:, 0] / zs * 40 + 15.5).astype(int)
        vs = np.rint(xyz[:, 1] / zs * 40 + 11.5).astype(int)
        lo = -(splat // 2)
        for i in range(len(xyz)):
            for dv in range(lo, lo + splat):
                for du in range(lo, lo + splat):
                    u, v = us[i] + du, vs[i] + dv
                    if 0 <= u < 32 and 0 <= v < 24 and zs[i] <= depth[v, u]:
                        depth[v, u], img[v, u] = zs[i], rgb[i]
        assert np.array_equal(r.mask, np.isfinite(depth)) and np.array_equal(r.rgb, img)
        assert r.rgb.flags.writeable and r.rgb.dtype == np.uint8 and r.rgb.shape == (24, 32, 3)


def test_render_behind_and_bad_input():
    cam = Camera(10, 10, 5, 5, 11, 11)
    r = render_points(np.array([[0, 0, -1.0]], np.float32), np.zeros((1, 3), np.uint8), Pose.identity(), cam)
    assert not r.mask.any()
    r = render_points(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), Pose.identity(), cam)
    assert not r.mask.any()
    with pytest.raises(InLocError):
        render_points(np.zeros((3, 2)), np.zeros((3, 3), np.uint8), Pose.identity(), cam)
    with pytest.raises(InLocError):
        render_points(np.zeros((3, 3)), np.zeros((3, 3), np.uint8), Pose.identity(), cam, splat=0)


def test_fill_holes_closes_pinholes():
    cam = Camera(10, 10, 5, 5, 11, 11)
    u, v = np.meshgrid(np.arange(11.0), np.arange(11.0))
    keep = ~((u == 5) & (v == 5))
    xyz = np.stack([(u - 5) / 10, (v - 5) / 10, np.ones_like(u)], -1)[keep].astype(np.float32)
    r = render_points(xyz, np.full((len(xyz), 3), 100, np.uint8), Pose.identity(), cam)
    assert not r.mask[5, 5]
    f = fill_holes(r)
    assert f.mask[5, 5] and abs(int(f.rgb[5, 5, 0]) - 100) <= 1 and abs(f.depth[5, 5] - 1) < 1e-5


def test_render_scale():
    cfg = PVConfig()
    inloc_q = Camera(3136, 3136, 2016, 1512, 4032, 3024)
    assert render_scale(inloc_q, cfg) == pytest.approx(1 / 8)
    assert render_scale(Camera(500, 500, 320, 240, 640, 480), cfg) == pytest.approx(504 / 640)
    assert render_scale(Camera(250, 250, 160, 120, 320, 240), cfg) == 1.0  # never upscale
    assert render_scale(inloc_q, get_config("paper").pv) == pytest.approx(1 / 8)
    assert render_scale(inloc_q, PVConfig(render_scale=0.25)) == 0.25
    with pytest.raises(InLocError):
        render_scale(inloc_q, PVConfig(render_scale=1.5))


# --------------------------------------------------------------------------------- PV score
def test_gt_pose_scores_higher_than_perturbed(room):
    xyz, rgb, cam, pose, img = room
    cfg = PVConfig()
    cands = [
        pose,
        perturb(pose, dt=(0.5, 0, 0)),
        perturb(pose, dt=(0, 0, 0.5)),
        perturb(pose, dt=(0, -0.5, 0)),
        perturb(pose, rotvec_deg=(0, 10, 0)),
        perturb(pose, rotvec_deg=(10, 0, 0)),
        perturb(pose, rotvec_deg=(0, 0, 10)),
        None,
    ]
    res = verify_candidates(img, cam, cands, [(xyz, rgb)] * len(cands), cfg)
    scores = [r.score for r in res]
    assert select_best(res) == 0
    assert all(scores[0] > 1.2 * s for s in scores[1:-1]), scores
    assert res[-1].score == 0 and res[-1].reason == "no pose"
    assert res[0].n_desc > 0.8 * res[0].error_map.size and res[0].ok
    assert res[0].error_map.shape == (len(res[0].ys), len(res[0].xs))
    # pv_score on one rendering agrees with verify_candidates (same code path)
    one = pv_score(img, render_points(xyz, rgb, pose, cam), cfg)
    assert one.score == pytest.approx(res[0].score, rel=1e-6)
    # scoring candidates on 2 threads gives exactly the same results
    par = verify_candidates(img, cam, cands, [(xyz, rgb)] * len(cands), cfg, threads=2)
    assert [r.score for r in par] == scores and [r.reason for r in par] == [r.reason for r in res]


def test_pose_facing_away_scores_zero(room):
    xyz, rgb, cam, pose, img = room
    away = look_at([-1.0, 2.0, 1.2], [-5.0, 2.0, 1.2])  # outside the room, looking away from it
    res = verify_candidates(img, cam, [away], lambda i: (xyz, rgb), PVConfig())
    assert res[0].score == 0 and res[0].mask_fraction == 0 and "empty mask" in res[0].reason
    assert select_best(res) is None
    r = pv_score(img, render_points(xyz, rgb, away, cam), PVConfig())
    assert r.score == 0


def test_verify_candidates_bad_input(room):
    xyz, rgb, cam, pose, img = room
    with pytest.raises(InLocError):
        verify_candidates(img[:100], cam, [pose], [(xyz, rgb)], PVConfig())
    with pytest.raises(InLocError):
        verify_candidates(img, cam, [pose, pose], [(xyz, rgb)], PVConfig())
    with pytest.raises(InLocError):
        pv_score(img[..., 0], render_points(xyz, rgb, pose, cam), PVConfig())


def test_min_mask_fraction(room):
    xyz, rgb, cam, pose, img = room
    res = verify_candidates(img, cam, [pose], [(xyz[::40], rgb[::40])], PVConfig(min_mask_fraction=0.5))
    assert res[0].score == 0 and "min_mask_fraction" in res[0].reason


# -------------------------------------------------------------------- synthetic tiny building
@pytest.fixture(scope="module")
def tiny(tiny_building):
    from inloc.datasets.inloc_layout import read_inloc_layout

    return read_inloc_layout(tiny_building)


def _scan_of(ds, q):
    """The scan of the query's floor whose cutouts' centre is nearest to the query."""
    cen = {}
    for d in ds.database:
        if d.floor == q.floor:
            cen.setdefault(d.scan, []).append(d.pose.center)
    return min(cen, key=lambda s: np.linalg.norm(np.mean(cen[s], 0) - q.pose.center))


def test_tiny_render_reproduces_cutout(tiny):
    for d in (tiny.database[4], tiny.database[40]):  # two cutouts of different scans
        xyz, rgb = tiny.scans[d.scan].load()
        r = render_points(xyz, rgb, d.pose, d.camera)
        err = np.abs(r.rgb.astype(int) - d.load_image().astype(int))[r.mask]
        # the scan keeps fewer points than the cutout has pixels: ~16 % of pixels are hit
        assert r.mask.mean() > 0.1
        assert np.median(err) <= 2 and np.mean(err) < 5  # JPEG of the cutout vs exact point colours


def test_tiny_gt_scores_higher_than_perturbed(tiny):
    cfg = PVConfig()
    for q in tiny.queries:
        pts = tiny.scans[_scan_of(tiny, q)].load()
        p = q.pose
        cands = [p] + [perturb(p, dt=v) for v in 0.5 * np.eye(3)] + [perturb(p, rotvec_deg=v) for v in 10 * np.eye(3)]
        res = verify_candidates(q.load_image(), q.camera, cands, lambda i: pts, cfg)
        s = [r.score for r in res]
        assert select_best(res) == 0 and s[0] > max(s[1:]), (q.name, s)


def test_tiny_pose_facing_away(tiny):
    q = tiny.queries[0]
    xyz, rgb = tiny.scans[_scan_of(tiny, q)].load()
    c = xyz.max(0) + 5.0
    away = look_at(c, c + np.array([10.0, 0, 0]))
    res = verify_candidates(q.load_image(), q.camera, [away, None], [(xyz, rgb), None], PVConfig())
    assert [r.score for r in res] == [0.0, 0.0] and res[0].mask_fraction == 0


# ------------------------------------------------------------------ DenseRootSIFT vs reference
def _reference_dense_sift(gray, bin_size, step, sigma, thr, contrast="l2"):
    """Slow, literal per-descriptor evaluation of the definition in inloc.features.dense_sift."""
    g = gray.astype(np.float64)
    if sigma:
        rad = (int(round(sigma * 8 + 1)) | 1) // 2  # OpenCV's kernel support for float images
        x = np.arange(-rad, rad + 1)
        k = np.exp(-(x**2) / (2 * sigma**2))
        k /= k.sum()
        pad = np.pad(g, rad, mode="edge")
        g = np.array(
            [[np.sum(pad[i : i + 2 * rad + 1, j + rad] * k) for j in range(g.shape[1])] for i in range(g.shape[0])]
        )  # vertical
        pad = np.pad(g, rad, mode="edge")
        g = np.array(
            [[np.sum(pad[i + rad, j : j + 2 * rad + 1] * k) for j in range(g.shape[1])] for i in range(g.shape[0])]
        )  # horizontal
    H, W = g.shape
    gx, gy = np.zeros_like(g), np.zeros_like(g)
    for y in range(H):
        for x in range(W):
            gx[y, x] = (g[y, min(x + 1, W - 1)] - g[y, max(x - 1, 0)]) / (2 if 0 < x < W - 1 else 1)
            gy[y, x] = (g[min(y + 1, H - 1), x] - g[max(y - 1, 0), x]) / (2 if 0 < y < H - 1 else 1)
    planes = np.zeros((8, H, W))
    for y in range(H):
        for x in range(W):
            a = np.arctan2(gy[y, x], gx[y, x]) % (2 * np.pi) * 8 / (2 * np.pi)
            b = int(np.floor(a))
            f = a - b
            m = np.hypot(gx[y, x], gy[y, x])
            planes[b % 8, y, x] += m * (1 - f)
            planes[(b + 1) % 8, y, x] += m * f
    win = np.exp(-((np.arange(4) - 1.5) ** 2) / (2 * 2.0**2))
    descs, norms = {}, {}
    for y0 in range(0, H - 3 * bin_size, step):
        for x0 in range(0, W - 3 * bin_size, step):
            d = np.zeros(128)
            for by in range(4):
                for bx in range(4):
                    cy, cx = y0 + by * bin_size, x0 + bx * bin_size
                    for o in range(8):
                        acc = 0.0
                        for py in range(max(0, cy - bin_size + 1), min(H, cy + bin_size)):
                            for px in range(max(0, cx - bin_size + 1), min(W, cx + bin_size)):
                                wt = (1 - abs(px - cx) / bin_size) * (1 - abs(py - cy) / bin_size)
                                acc += wt * planes[o, py, px]
                        d[(by * 4 + bx) * 8 + o] = acc * win[by] * win[bx]
            n = np.linalg.norm(d) if contrast == "l2" else d.sum() / (3 * bin_size + 1) ** 2
            if n < thr:
                d[:] = 0
            else:
                d = np.minimum(d / np.linalg.norm(d), 0.2)
                d /= np.linalg.norm(d)
                d = np.sqrt(d / d.sum())
            descs[(y0 + 1.5 * bin_size, x0 + 1.5 * bin_size)], norms[(y0 + 1.5 * bin_size, x0 + 1.5 * bin_size)] = d, n
    return descs, norms


@pytest.mark.parametrize(
    "shape,bin_size,step,contrast", [((38, 41), 8, 4, "l2"), ((23, 30), 4, 3, "l2"), ((38, 41), 8, 4, "mass")]
)
def test_dense_rootsift_matches_reference(shape, bin_size, step, contrast):
    yy, xx = np.mgrid[: shape[0], : shape[1]].astype(np.float32)
    img = 0.5 + 0.3 * np.sin(xx / 3.1 + yy / 5.3) * np.cos(yy / 2.3) + 0.2 * ((xx // 7 + yy // 5) % 2)
    img[:, :4] = 0.4  # a flat strip: low-contrast descriptors are zeroed below
    sigma = bin_size / 6
    # bin 8: thresholds between the contrasts of this image's descriptors (some are zeroed)
    thr = 0.005 if bin_size != 8 else (4.6 if contrast == "l2" else 0.065)
    ours = dense_sift(img.astype(np.float32), bin_size, step, sigma, thr, root=True, contrast=contrast)
    ref, ref_norm = _reference_dense_sift(img, bin_size, step, sigma, thr, contrast)
    assert ours.desc.shape[0] * ours.desc.shape[1] == len(ref) > 0
    for iy, cy in enumerate(ours.ys):
        for ix, cx in enumerate(ours.xs):
            np.testing.assert_allclose(ours.desc[iy, ix], ref[(cy, cx)], atol=2e-5)
            np.testing.assert_allclose(ours.norm[iy, ix], ref_norm[(cy, cx)], rtol=1e-4)
    if bin_size == 8:  # the contrast threshold is exercised both ways
        assert min(ref_norm.values()) < thr < max(ref_norm.values())


def test_orientation_planes_bit_identical_to_plain_scatter():
    """The vectorised orientation planes equal, bit for bit, the plain float32 recipe (remainder, floor,
    scatter of the two bilinear shares) that earlier versions computed: descriptors, and so every stored
    database, do not change with the faster code. Gradients pointing exactly along bins (and a flat image)
    are included."""
    from inloc.features.dense_sift import N_ORI, orientation_planes

    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[:61, :83].astype(np.float32)
    imgs = [
        rng.random((61, 83), dtype=np.float32),
        np.round(rng.random((61, 83)) * 3).astype(np.float32) / 3,
        (xx + yy) / 100,
        np.full((61, 83), 0.5, np.float32),
    ]
    for img in imgs:
        for sigma in (None, 8 / 6):
            ours = orientation_planes(img, sigma)
            g = img if sigma is None else cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
            gy, gx = np.gradient(g)
            t = (np.arctan2(gy, gx) % (2 * np.pi)) * (N_ORI / (2 * np.pi))
            f = np.floor(t)
            w1, b0 = (t - f).ravel(), f.astype(np.intp).ravel() % N_ORI
            ref = np.zeros((N_ORI, g.size), np.float32)
            mag, pix = np.hypot(gx, gy).ravel(), np.arange(g.size)
            ref[b0, pix] = mag * (1 - w1)
            ref[(b0 + 1) % N_ORI, pix] = mag * w1
            assert np.array_equal(ours.view(np.uint32), ref.reshape(ours.shape).view(np.uint32))


# --------------------------------------------------------------------------------- acceptance
_NAMES = iter(range(10**6))


def _ev(pose, n=100, ratio=0.5, pv=1.0, name=None, **kw):
    """A candidate from its own (unnamed: distinct) database image, no database pose."""
    return CandidateEvidence(pose, n, ratio, pv, 0.5, name or f"db{next(_NAMES)}", **kw)


def test_acceptance_rules():
    p = look_at([1, 1, 1], [3, 2, 1])
    near = perturb(p, dt=(0.1, 0, 0), rotvec_deg=(0, 2, 0))
    far = perturb(p, dt=(3, 0, 0))
    cfg = AcceptanceConfig(min_agreeing=2, min_inliers=15, strong_inlier_ratio=float("inf"))
    d = decide([_ev(far, pv=1.0, name="a"), _ev(p, pv=1.5, name="b"), _ev(near, pv=1.2, name="c")], cfg)
    assert d.accepted and d.best_index == 1 and d.evidence["n_agreeing"] == 2
    assert d.evidence["agreeing"] == ["b", "c"] and d.evidence["runner_up_pv_score"] == 1.0
    # the same coordinates on another floor are another place: no vote, and a rival for the PV margin
    other = CandidateEvidence(near, 100, 0.5, 1.3, 0.5, "c2", floor="F2")
    d = decide([CandidateEvidence(p, 100, 0.5, 1.5, 0.5, "b", floor="F1"), other], cfg)
    assert d.evidence["n_agreeing"] == 1 and d.evidence["runner_up_pv_score"] == 1.3 and not d.accepted
    # a lone winner among scattered poses is rejected unless its own evidence is strong
    lone = [_ev(p, pv=1.5), _ev(far, pv=1.0), _ev(perturb(p, dt=(0, 3, 0)), pv=0.9)]
    d = decide(lone, cfg)
    assert not d.accepted and d.best_index == 0 and "lone pose" in d.reason
    cfg_strong = AcceptanceConfig(min_agreeing=2, strong_pv_score=1.4, strong_inlier_ratio=float("inf"))
    assert decide(lone, cfg_strong).accepted
    # gates
    assert "inliers" in decide([_ev(p, n=5)], AcceptanceConfig(min_agreeing=1, min_pv_margin=1.0)).reason
    assert "ratio" in decide([_ev(p, ratio=0.1)], AcceptanceConfig(min_agreeing=1, min_inlier_ratio=0.2)).reason
    assert "DensePV" in decide([_ev(p, pv=0.5)], AcceptanceConfig(min_agreeing=1, min_pv_score=0.8)).reason
    assert "disagreeing" in decide(lone, AcceptanceConfig(min_agreeing=1, min_pv_margin=1.6)).reason
    # nothing to decide on
    d = decide([_ev(None), _ev(None)], AcceptanceConfig(min_agreeing=1, min_pv_margin=1.0))
    assert not d.accepted and d.best_index is None and d.reason
    # disabled (paper preset): always the best pose
    assert decide(lone, get_config("paper").acceptance).accepted
    # without PV scores (or with DensePV disabled) the best is the candidate with most inliers
    assert (
        decide(
            [_ev(p, n=20, pv=0), _ev(far, n=50, pv=0)], AcceptanceConfig(min_agreeing=1, min_pv_margin=1.0)
        ).best_index
        == 1
    )
    d = decide(
        [_ev(p, n=20, pv=2.0), _ev(far, n=50, pv=1.0)], AcceptanceConfig(min_agreeing=1, min_pv_score=5), use_pv=False
    )
    assert d.best_index == 1 and d.accepted


def test_acceptance_defaults_reject_scattered_wrong_poses():
    """Default rule: several agreeing views are accepted, a lone winner among scattered poses is not."""
    p = look_at([1, 1, 1], [3, 2, 1])
    cfg = get_config().acceptance
    agree = [_ev(p, pv=2.0), _ev(perturb(p, dt=(0.1, 0, 0)), pv=1.9), _ev(perturb(p, dt=(2, 0, 0)), pv=1.4)]
    assert decide(agree, cfg).accepted
    scattered = [
        _ev(p, pv=2.0, ratio=0.1),
        _ev(perturb(p, dt=(2, 0, 0)), pv=1.5, ratio=0.1),
        _ev(perturb(p, dt=(0, 2, 0)), pv=1.4, ratio=0.1),
    ]
    assert not decide(scattered, cfg).accepted
    # ... unless its own inlier ratio is strong (acceptance.strong_inlier_ratio)
    strong = [_ev(p, pv=2.0, ratio=0.5)] + scattered[1:]
    assert decide(strong, cfg).accepted
    close_rival = [_ev(p, pv=2.0), _ev(perturb(p, dt=(0.1, 0, 0)), pv=1.9), _ev(perturb(p, dt=(2, 0, 0)), pv=1.95)]
    assert "disagreeing" in decide(close_rival, cfg).reason


def test_near_duplicate_views_are_one_vote():
    """Agreeing (wrong) poses from near-identical database images are ONE piece of evidence; the same
    agreement from distinct views is several. "image" keeps the old count (every image votes)."""
    p = look_at([1, 1, 1], [3, 2, 1])
    db0 = look_at([4, 3, 1], [0, 0, 1])
    dups = [perturb(db0, dt=(0.03 * k, 0.01, 0), rotvec_deg=(0, 1.5 * k, 0)) for k in range(3)]  # consecutive frames
    cfg = AcceptanceConfig(
        min_agreeing=2, strong_inlier_ratio=float("inf"), distinct_views="pose", same_view_m=0.5, same_view_deg=30.0
    )
    poses = [p, perturb(p, dt=(0.05, 0, 0)), perturb(p, dt=(0, 0.05, 0))]
    ev = [_ev(q, ratio=0.05, pv=1.8 - 0.1 * k, db_pose=d) for k, (q, d) in enumerate(zip(poses, dups))]
    d = decide(ev, cfg)
    assert d.evidence["n_agreeing"] == 3 and d.evidence["n_agreeing_views"] == 1
    assert not d.accepted and "1 distinct view" in d.reason
    assert decide(ev, AcceptanceConfig(**{**cfg.__dict__, "distinct_views": "image"})).accepted
    # distinct views: 2 m apart, or at the same place but looking 90 deg away
    far = perturb(db0, dt=(2.0, 0, 0))
    turned = Pose(
        Rotation.from_euler("y", 90, degrees=True).as_matrix() @ db0.R,
        Rotation.from_euler("y", 90, degrees=True).as_matrix() @ db0.t,
    )
    assert np.allclose(turned.center, db0.center)
    for other in (far, turned):
        ev2 = [ev[0], _ev(poses[1], ratio=0.05, pv=1.7, db_pose=other)]
        d = decide(ev2, cfg)
        assert d.evidence["n_agreeing_views"] == 2 and d.accepted
    # views 0.4 m apart are one view, 0.8 m apart two: a chain of frames does not merge into one view
    chain = [perturb(db0, dt=(0.4 * k, 0, 0)) for k in range(3)]
    ev3 = [_ev(q, db_pose=c) for q, c in zip(poses, chain)]
    assert decide(ev3, cfg).evidence["n_agreeing_views"] == 2
    # another floor is never the same view; "scan": one vote per scan
    ev4 = [_ev(poses[0], db_pose=dups[0], floor="F1"), _ev(poses[1], db_pose=dups[1], floor="F2")]
    assert decide(ev4, cfg).evidence["n_agreeing"] == 1
    by_scan = AcceptanceConfig(**{**cfg.__dict__, "distinct_views": "scan"})
    ev5 = [_ev(poses[0], scan="s1", db_pose=far), _ev(poses[1], scan="s1", db_pose=db0), _ev(poses[2], scan="s2")]
    assert decide(ev5, by_scan).evidence["n_agreeing_views"] == 2
    with pytest.raises(InLocError, match="distinct_views"):  # a bad choice is stopped by the config check
        get_config().replace(**{"acceptance.distinct_views": "scans"})


def test_cutouts_of_one_scan_are_one_view():
    """ "scan_or_pose" (default): the cutouts of one panorama are one capture whatever their directions
    (30 or 90 deg apart); other scans count as views by the pose rule, so an RGB-D recording (one frame =
    one scan) still merges near-duplicate frames and keeps frames metres apart distinct."""
    p = look_at([1, 1, 1], [3, 2, 1])
    db0 = look_at([4, 3, 1], [0, 0, 1])
    yawed = [
        Pose(
            Rotation.from_euler("y", a, degrees=True).as_matrix() @ db0.R,
            Rotation.from_euler("y", a, degrees=True).as_matrix() @ db0.t,
        )
        for a in (0, 30.5, 90)
    ]
    poses = [p, perturb(p, dt=(0.05, 0, 0)), perturb(p, dt=(0, 0.05, 0))]
    ev = [_ev(q, ratio=0.05, pv=1.8 - 0.1 * k, db_pose=d, scan="F1/000") for k, (q, d) in enumerate(zip(poses, yawed))]
    cfg = AcceptanceConfig(min_agreeing=2, strong_inlier_ratio=float("inf"), strong_coverage=float("inf"))
    assert cfg.distinct_views == "scan_or_pose"
    d = decide(ev, cfg)
    assert d.evidence["n_agreeing"] == 3 and d.evidence["n_agreeing_views"] == 1 and not d.accepted
    by_pose = AcceptanceConfig(**{**cfg.__dict__, "distinct_views": "pose"})  # the rule before: 30.5 / 90 deg apart
    assert decide(ev, by_pose).evidence["n_agreeing_views"] == 3 and decide(ev, by_pose).accepted
    # another scan 2 m away is a second view; a near-duplicate frame of another scan is not
    far, dup = perturb(db0, dt=(2.0, 0, 0)), perturb(db0, dt=(0.05, 0, 0))
    ev2 = [ev[0], _ev(poses[1], ratio=0.05, pv=1.7, db_pose=far, scan="F1/001")]
    assert decide(ev2, cfg).evidence["n_agreeing_views"] == 2 and decide(ev2, cfg).accepted
    ev3 = [ev[0], _ev(poses[1], ratio=0.05, pv=1.7, db_pose=dup, scan="frame-000002")]
    assert decide(ev3, cfg).evidence["n_agreeing_views"] == 1 and not decide(ev3, cfg).accepted


def test_inlier_spread_on_hand_made_inliers():
    from inloc.verify.acceptance import inlier_spread

    w, h = 640, 480  # an 8 x 6 grid: 80 px cells
    pts = np.array([[10, 10], [70, 70], [85, 10], [639, 479], [320, 240], [np.nan, 5]], float)
    cov, hull = inlier_spread(pts, w, h, (8, 6))
    # cells (0,0) twice, (1,0), (7,5) (the last pixel), (4,3); the NaN row is ignored
    assert cov == pytest.approx(4 / 48)
    # hull (10,10) (85,10) (639,479) (70,70) ((320,240) is inside): shoelace area 22387.5 px^2
    assert hull == pytest.approx(22387.5 / (w * h))
    square = np.array([[100, 100], [300, 100], [300, 300], [100, 300], [200, 200]], float)
    cov, hull = inlier_spread(square, w, h, (8, 6))
    assert hull == pytest.approx(200 * 200 / (w * h))
    # every cell: coverage 1
    xs, ys = np.meshgrid(np.arange(40, 640, 80), np.arange(40, 480, 80))
    assert inlier_spread(np.stack([xs.ravel(), ys.ravel()], 1), w, h, (8, 6))[0] == 1.0
    assert inlier_spread(np.zeros((0, 2)), w, h, (8, 6)) == (0.0, 0.0)
    assert inlier_spread(np.array([[1.0, 1.0], [2.0, 2.0]]), w, h, (8, 6))[1] == 0.0


def test_coverage_gates():
    p = look_at([1, 1, 1], [3, 2, 1])
    lone = [_ev(p, pv=1.5, ratio=0.05, coverage=0.4), _ev(perturb(p, dt=(3, 0, 0)), pv=1.0)]
    assert "cover" in decide(lone, AcceptanceConfig(min_agreeing=1, min_coverage=0.5)).reason
    cfg = AcceptanceConfig(min_agreeing=2, strong_inlier_ratio=float("inf"), strong_coverage=float("inf"))
    assert "lone pose" in decide(lone, cfg).reason
    assert decide(
        lone, AcceptanceConfig(min_agreeing=2, strong_inlier_ratio=float("inf"), strong_coverage=0.4)
    ).accepted


# ----------------------------------------------------------------------------- point sources
def _scan(name: str, floor: str, n: int, offset: float) -> Scan:
    xyz = np.arange(3 * n, dtype=np.float32).reshape(n, 3) + offset
    return Scan(name, floor, ArrayPoints(xyz, np.full((n, 3), int(offset) % 256, np.uint8)))


def test_fuse_keeps_proportional_prefixes_of_shuffled_scans():
    scans = {"a": _scan("a", "F1", 3000, 0), "b": _scan("b", "F1", 1000, 1e5)}
    cache = ScanCache(scans, capacity=1)
    a, b = cache.get("a"), cache.get("b")
    assert len(cache._cache) == 1  # LRU bound
    assert sorted(map(tuple, a[0])) == sorted(map(tuple, scans["a"].load()[0]))  # a permutation
    assert not np.array_equal(a[0], scans["a"].load()[0])
    assert np.array_equal(ScanCache(scans, 4).get("a")[0], a[0])  # deterministic
    xyz, rgb = fuse([a, b], 2000)
    assert len(xyz) == 2000 and (xyz[:, 0] < 1e5).sum() == 1500  # 3:1 as the scans
    assert np.array_equal(xyz[:1500], a[0][:1500]) and len(rgb) == 2000
    assert len(fuse([a, b], 10**6)[0]) == 4000 and len(fuse([], 10)[0]) == 0


def test_candidate_points_nearby_scans_of_the_same_floor():
    cam = Camera.from_fov(32, 24, 60)
    mk = lambda n, scan, floor, x: DatabaseImage(n, None, cam, look_at([x, 0, 0], [x, 5, 0]), floor, scan, None)  # noqa: E731
    db = [mk("a0", "a", "F1", 0.0), mk("b0", "b", "F1", 1.0), mk("c0", "c", "F1", 4.0), mk("d0", "d", "F2", 0.5)]
    scans = {
        s: _scan(s, f, 100, 1000 * k) for k, (s, f) in enumerate([("a", "F1"), ("b", "F1"), ("c", "F1"), ("d", "F2")])
    }
    cfg = PVConfig(point_source="nearby", nearby_radius_m=1.5, max_points=10**6)
    pts = CandidatePoints(scans, db, cfg)
    xyz, _ = pts(db[0], db[0].pose)  # a + b (c is 4 m away, d another floor)
    assert len(xyz) == 200 and set(np.unique(xyz[:, 0] // 1000)) == {0, 1}
    assert len(CandidatePoints(scans, db, PVConfig(point_source="scan"))(db[0], db[0].pose)[0]) == 100
    with pytest.raises(InLocError, match="point_source"):  # a bad choice is stopped by the config check
        get_config().replace(**{"pv.point_source": "bogus"})


def test_frustum_culling_renders_the_same_image(room):
    """Culled points (``pv.cull_grid``) give the same rendering as every point, from poses looking every way
    (walls, floor, corners, outside the room), with and without the ``max_points`` subsample, and drop most
    points; NaN points are never rendered."""
    xyz, rgb, cam, _, _ = room
    xyz = xyz.copy()
    xyz[::997] = np.nan  # a few broken points
    rng = np.random.default_rng(3)
    db = [DatabaseImage("a0", None, cam, look_at([2, 2, 1], [3, 2, 1]), "F1", "a", None)]
    scans = {"a": Scan("a", "F1", ArrayPoints(xyz, rgb))}
    for max_points in (10**7, len(xyz) // 3):
        full = CandidatePoints(scans, db, PVConfig(point_source="scan", max_points=max_points, cull_grid=0))
        cull = CandidatePoints(scans, db, PVConfig(point_source="scan", max_points=max_points, cull_grid=12))
        kept = []
        for k in range(12):
            c = rng.uniform([-1, -1, -0.5], ROOM + [1, 1, 0.5]) if k % 4 == 3 else rng.uniform(0.2, ROOM - 0.2)
            pose = look_at(c, c + rng.normal(size=3))
            a, b = full(db[0], pose), cull(db[0], pose, cam)
            ra, rb = render_points(*a, pose, cam), render_points(*b, pose, cam)
            assert np.array_equal(ra.mask, rb.mask) and np.array_equal(ra.rgb, rb.rgb)
            assert np.allclose(ra.depth[ra.mask], rb.depth[ra.mask], rtol=1e-5)
            assert len(b[0]) <= len(a[0]) and np.isfinite(b[0]).all()
            kept.append(len(b[0]) / len(a[0]))
        assert np.median(kept) < 0.6  # a 60 deg camera sees part of the room


def test_culled_points_keep_their_stored_order_for_few_and_many_cells():
    """``culled`` returns the points of the visible cells among the first k in stored order, both when it
    sorts the few selected positions and when it marks many in a mask (``SORT_BELOW_FRACTION``)."""
    from inloc.verify import points as P

    rng = np.random.default_rng(5)
    xyz = rng.uniform(0, 4, (40_000, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, xyz.shape, dtype=np.uint8)
    cells = P.bin_points(xyz, 10)
    cell_of = np.empty(len(xyz), np.int64)
    for c in range(cells.n_cells + 1):
        cell_of[cells.order[cells.start[c] : cells.start[c + 1]]] = c
    shares = []
    for n_visible in (1, 3, 40, 300):
        visible = np.sort(rng.choice(cells.occupied, n_visible, replace=False))
        for k in (len(xyz), len(xyz) // 3):
            want = np.flatnonzero(np.isin(cell_of[:k], visible))
            for path in ("numpy", "numba"):  # both sorting branches, and the compiled pass (inloc.kernels)
                kernels.use(path)
                got = P.culled((xyz, rgb), cells, visible, k)
                assert np.array_equal(got[0], xyz[want]) and np.array_equal(got[1], rgb[want])
                assert got[0].flags.c_contiguous and got[1].flags.c_contiguous
        shares.append((cells.start[visible + 1] - cells.start[visible]).sum() / len(xyz))  # what culled tests
    assert min(shares) * P.SORT_BELOW_FRACTION < 1 < max(shares) * P.SORT_BELOW_FRACTION  # both branches ran
    assert max(shares) <= P.CULL_MAX_FRACTION  # not the whole-prefix shortcut


def test_culling_cells_round_trip_and_stored_cells_are_used(room):
    from inloc.verify.points import Cells, bin_points

    xyz, rgb, cam, _, _ = room
    c = bin_points(xyz, 8)
    d = Cells.from_arrays(c.arrays())
    assert all(np.array_equal(getattr(c, f), getattr(d, f)) for f in ("order", "start", "lo", "size", "occupied"))
    assert d.grid == 8
    scans = {"a": Scan("a", "F1", ArrayPoints(xyz, rgb))}
    calls = []
    # as in a store: the stored points and the cells the build computed from them
    cache = ScanCache(scans, 2, stored=lambda s: (xyz, rgb), stored_cells=lambda s: calls.append(s) or c.arrays())
    assert cache.get("a")[0] is xyz
    assert cache.cells("a", 8) is not c and np.array_equal(cache.cells("a", 8).order, c.order)
    assert calls == ["a"]  # read once, then cached
    assert cache.cells("a", 6).grid == 6  # another grid: binned here


def test_dense_sift_where_gives_the_same_descriptors():
    """``dense_sift(where=...)`` (DensePV computes only descriptors centred in the mask): the wanted ones are
    bit-identical to the full grid's, the others 0."""
    from inloc.features.dense_sift import descriptor_centres

    rng = np.random.default_rng(2)
    g = cv2.GaussianBlur(rng.random((97, 131)).astype(np.float32), (0, 0), 1.5)
    for contrast, thr in (("mass", 0.005), ("l2", 0.5)):
        full = dense_sift(g, 8, 4, 8 / 6, thr, root=True, contrast=contrast)
        xs, ys = descriptor_centres(g.shape, 8, 4)
        assert np.array_equal(xs, full.xs) and np.array_equal(ys, full.ys)
        where = rng.random((len(ys), len(xs))) < 0.4
        part = dense_sift(g, 8, 4, 8 / 6, thr, root=True, contrast=contrast, where=where)
        assert np.array_equal(part.desc[where], full.desc[where]) and np.array_equal(part.norm[where], full.norm[where])
        assert not part.desc[~where].any() and (full.desc[~where] != 0).any()
    with pytest.raises(InLocError, match="where"):
        dense_sift(g, 8, 4, 8 / 6, where=np.ones((3, 3), bool))
