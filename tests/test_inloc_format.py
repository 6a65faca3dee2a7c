"""The authors' InLoc file formats, written by these tests from the SPEC (../shared/reference/
inloc-parameters.md), never by our writer: cutout ``.jpg.mat`` (RGBcut / XYZcut), the ``P_after``
alignment text, scan ``.ptx.mat`` holding ONE cell array ``A`` in MATLAB v5 (scipy.io.savemat) and v7.3
(HDF5 written with h5py the way MATLAB lays it out), and a whole InLoc-layout folder that builds and
localizes a query end to end (DensePV on the v7.3 scan)."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import scipy.io

from inloc.datasets.inloc_layout import read_alignment, read_inloc_layout, read_scan_mat
from inloc.datasets.matfile import load_cell, load_mat, mat_version
from inloc.errors import InLocError


# ------------------------------------------------------------------------------ spec writers (tests only)
def write_v73(path: Path, variables: dict[str, object]) -> Path:
    """A MATLAB v7.3 MAT-file as MATLAB writes it: an HDF5 file behind a 512-byte text header (version
    0x0200, endian 'IM' at byte 124); each variable a top-level dataset with MATLAB_class, its dimensions
    reversed (MATLAB is column-major); a cell array = a dataset of object references (same reversed
    shape) to its elements under ``#refs#`` (``#refs#/a`` is MATLAB's canonical-empty placeholder)."""
    with h5py.File(path, "w", userblock_size=512) as f:
        refs = f.create_group("#refs#")
        ph = refs.create_dataset("a", data=np.array([0, 0], np.uint64))
        ph.attrs["MATLAB_class"] = np.bytes_("canonical empty")
        ph.attrs["MATLAB_empty"] = np.uint8(1)
        names = iter("bcdefghijklmnopqrstuvwxyz")

        def put(group, name, value):
            if isinstance(value, list):  # a 1 x n cell
                ds = group.create_dataset(name, (len(value), 1), dtype=h5py.ref_dtype)  # MATLAB 1 x n, reversed
                for k, el in enumerate(value):
                    ds[k, 0] = put(refs, next(names), el).ref
                ds.attrs["MATLAB_class"] = np.bytes_("cell")
                return ds
            a = np.asarray(value)
            cls = {np.float64: "double", np.float32: "single", np.uint8: "uint8"}[a.dtype.type]
            ds = group.create_dataset(name, data=a.T)  # reversed dimensions
            ds.attrs["MATLAB_class"] = np.bytes_(cls)
            return ds

        for name, value in variables.items():
            put(f, name, value)
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2018 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write(header.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM")
    return path


def scan_columns(xyz: np.ndarray, rgb: np.ndarray) -> list[np.ndarray]:
    """The seven N x 1 double columns of a PTX scan: X, Y, Z, intensity, R, G, B (0-255)."""
    n = len(xyz)
    cols = [xyz[:, 0], xyz[:, 1], xyz[:, 2], np.full(n, 0.5), rgb[:, 0], rgb[:, 1], rgb[:, 2]]
    return [np.asarray(c, np.float64).reshape(n, 1) for c in cols]


def write_v5_scan(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    A = np.empty((1, 7), dtype=object)
    for k, c in enumerate(scan_columns(xyz, rgb)):
        A[0, k] = c
    scipy.io.savemat(str(path), {"A": A})
    return path


def write_alignment(path: Path, P_after: np.ndarray, P_before: np.ndarray) -> Path:
    """The authors' transformation file: P_before on lines 2-5, P_after on lines 8-11 (1-based)."""
    fmt = lambda M: "".join(" ".join(f"{v:.10f}" for v in row) + "\n" for row in M)  # noqa: E731
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("P_before\n" + fmt(P_before) + "\nP_after\n" + fmt(P_after) + "\nGICP fitness 0.01\n")
    return path


def rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


P_AFTER = np.eye(4)
P_AFTER[:3, :3] = rot_z(90)
P_AFTER[:3, 3] = [10.0, -2.0, 0.5]
P_BEFORE = np.eye(4)  # differs from P_after: reading the wrong lines would show


# ------------------------------------------------------------------------------------------ unit checks
def test_v73_and_v5_cell_read_back(tmp_path):
    xyz = np.array([[1.0, 2.0, 3.0], [-1.5, 0.25, 2.0], [0.0, 0.0, 0.0], [4.0, np.nan, 1.0]])
    rgb = np.array([[255, 0, 10], [1, 2, 3], [9, 9, 9], [7, 7, 7]], np.uint8)
    for path in (
        write_v5_scan(tmp_path / "s5.ptx.mat", xyz, rgb),
        write_v73(tmp_path / "s73.ptx.mat", {"A": scan_columns(xyz, rgb)}),
    ):
        cols = load_cell(path, "A")
        assert len(cols) == 7 and all(c.shape == (4,) for c in cols)
        np.testing.assert_array_equal(cols[4], [255, 1, 9, 7])
        X, C = read_scan_mat(path)
        # the PTX no-return point (0, 0, 0) and the NaN point are dropped
        np.testing.assert_allclose(X, [[1, 2, 3], [-1.5, 0.25, 2.0]])
        np.testing.assert_array_equal(C, [[255, 0, 10], [1, 2, 3]])
        assert C.dtype == np.uint8
    assert mat_version(tmp_path / "s73.ptx.mat") == "v7.3" and mat_version(tmp_path / "s5.ptx.mat") == "v5"


def test_v73_numeric_arrays_are_transposed_back(tmp_path):
    img = np.arange(2 * 3 * 3, dtype=np.float64).reshape(2, 3, 3)  # H x W x 3 in MATLAB
    p = write_v73(tmp_path / "x.mat", {"XYZcut": img, "v": np.array([[1.0, 2.0, 3.0]])})
    m = load_mat(p)
    np.testing.assert_array_equal(m["XYZcut"], img)
    assert m["v"].shape == (1, 3)


def test_alignment_reads_p_after_not_p_before(tmp_path):
    P = read_alignment(write_alignment(tmp_path / "t.txt", P_AFTER, P_BEFORE))
    np.testing.assert_allclose(P, P_AFTER, atol=1e-9)


def test_scan_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.ptx.mat"
    bad.write_bytes(b"not a mat file at all" * 20)
    with pytest.raises(InLocError, match="bad.ptx.mat"):
        read_scan_mat(bad)
    novar = tmp_path / "novar.ptx.mat"
    scipy.io.savemat(str(novar), {"B": np.zeros((3, 1))})
    with pytest.raises(InLocError, match="cell array 'A'"):
        read_scan_mat(novar)
    short = write_v73(tmp_path / "short.ptx.mat", {"A": scan_columns(np.ones((2, 3)), np.ones((2, 3)))[:4]})
    with pytest.raises(InLocError, match="short.ptx.mat"):
        read_scan_mat(short)
    with pytest.raises(InLocError, match="file not found"):
        read_scan_mat(tmp_path / "absent.ptx.mat")


# ------------------------------------------------------------------------------- a hand-made layout
def _hand_layout(root: Path, scan_writer, scans_dir: str = "database/scans") -> dict:
    """One floor, one scan, two 4x3 cutouts (yaw 0 and 90, pitch 0), written from the spec."""
    floor, scene, scan = "DUC1", "DUC", "024"
    cdir = root / "database/cutouts" / floor / scan
    cdir.mkdir(parents=True)
    xyz = {}
    for yaw in (0, 90):
        name = f"{scene}_cutout_{scan}_{yaw}_0.jpg"
        rgb = np.full((3, 4, 3), 40 + yaw, np.uint8)
        cv2.imwrite(str(cdir / name), rgb)
        X = np.full((3, 4, 3), np.nan)
        X[1, 2] = [-2.0, 0.5, 0.25] if yaw == 0 else [0.5, -3.0, 0.0]
        xyz[yaw] = X
        scipy.io.savemat(str(cdir / (name + ".mat")), {"RGBcut": rgb, "XYZcut": X})
    write_alignment(
        root / "database/alignments" / floor / "transformations" / f"{scene}_trans_{scan}.txt", P_AFTER, P_BEFORE
    )
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 1.0]])
    sdir = root / scans_dir / floor
    sdir.mkdir(parents=True)
    scan_writer(sdir / f"{scene}_scan_{scan}.ptx.mat", pts, np.array([[10, 20, 30], [40, 50, 60]], np.uint8))
    return {"xyz": xyz, "pts": pts}


@pytest.mark.parametrize("fmt,scans_dir", [("v5", "database/scans"), ("v7.3", "database/scans"), ("v5", "scans")])
def test_layout_poses_points_by_hand(tmp_path, fmt, scans_dir):
    writer = write_v5_scan if fmt == "v5" else (lambda p, x, c: write_v73(p, {"A": scan_columns(x, c)}))
    made = _hand_layout(tmp_path, writer, scans_dir)
    ds = read_inloc_layout(tmp_path)
    assert [d.name for d in ds.database] == ["DUC1/024/DUC_cutout_024_0_0.jpg", "DUC1/024/DUC_cutout_024_90_0.jpg"]
    d0, d90 = ds.database
    # poses by hand: world(floor) -> scan is the inverse of P_after; scan -> camera is R0 (yaw 0) and
    # Ry(90) R0 = [[-1,0,0],[0,0,-1],[0,-1,0]] (yaw 90 looks along -y of the scan); camera at the scan centre
    R_P, t_P = P_AFTER[:3, :3], P_AFTER[:3, 3]
    for d, R_scan_cam in (
        (d0, np.array([[0, 1, 0], [0, 0, -1], [-1, 0, 0.0]])),
        (d90, np.array([[-1, 0, 0], [0, 0, -1], [0, -1, 0.0]])),
    ):
        np.testing.assert_allclose(d.pose.R, R_scan_cam @ R_P.T, atol=1e-9)
        np.testing.assert_allclose(d.pose.center, t_P, atol=1e-9)
        assert d.scan == "DUC1/024" and d.floor == "DUC1"
        assert (d.camera.width, d.camera.height) == (4, 3)
        assert abs(d.camera.fx - 2 / np.tan(np.deg2rad(30))) < 1e-9  # 60 deg FoV over 4 px
    # XYZcut: the one point moved scan -> floor by P_after (rot_z(90): (x, y) -> (-y, x)), by hand
    X0 = d0.load_xyz()
    np.testing.assert_allclose(X0[1, 2], [10 - 0.5, -2 - 2.0, 0.75], atol=1e-6)
    assert np.isnan(X0[0, 0]).all()
    np.testing.assert_allclose(d90.load_xyz()[1, 2], [10 + 3.0, -2 + 0.5, 0.5], atol=1e-6)
    # scan points: floor frame by hand
    xyz, rgb = ds.scans["DUC1/024"].load()
    np.testing.assert_allclose(xyz, [[10.0, -1.0, 0.5], [8.0, -2.0, 1.5]], atol=1e-6)
    np.testing.assert_array_equal(rgb, [[10, 20, 30], [40, 50, 60]])
    assert ds.missing_scans == {}


def test_missing_scan_fails_the_build_naming_the_file(tmp_path):
    from inloc import build_database
    from inloc.config import get_config

    _hand_layout(tmp_path / "data", write_v5_scan)
    (tmp_path / "data/database/scans/DUC1/DUC_scan_024.ptx.mat").unlink()
    ds = read_inloc_layout(tmp_path / "data")
    assert "DUC1/024" in ds.missing_scans and ds.missing_scans["DUC1/024"].name == "DUC_scan_024.ptx.mat"
    with pytest.raises(InLocError, match="DUC_scan_024.ptx.mat"):
        build_database(tmp_path / "data", "default", tmp_path / "db", progress=False)
    assert not (tmp_path / "db" / "features").exists()  # failed before any feature was computed
    # an unreadable scan fails the build too, before any feature
    (tmp_path / "data/database/scans/DUC1/DUC_scan_024.ptx.mat").write_bytes(b"garbage" * 100)
    with pytest.raises(InLocError, match="DUC_scan_024.ptx.mat"):
        build_database(tmp_path / "data", "default", tmp_path / "db2", progress=False)
    assert not (tmp_path / "db2" / "features").exists()
    # allowed explicitly: a loud warning, the build proceeds
    from inloc.verify.points import check_scans

    with pytest.warns(UserWarning, match="WITHOUT their DensePV points"):
        assert check_scans(ds, get_config("default").replace(**{"pv.missing_scans": "skip"}).pv) == ["DUC1/024"]


# ----------------------------------------------------------------------------------- end to end
IPHONE7_HFOV = float(np.rad2deg(2 * np.arctan(2016 / 3136)))  # f = 4032 * 28/36 px over 4032 px


@pytest.fixture(scope="module")
def authors_layout(tmp_path_factory) -> tuple[Path, object]:
    """The synthetic ``tiny`` building's query floor F1 written BY THIS TEST in the authors' formats:
    2 scans -> 24 cutouts (pitch 0) 320x240 jpg + ``.jpg.mat`` (RGBcut uint8, XYZcut double, scan frame),
    alignment text files, scans as v7.3 ``.ptx.mat`` cell A (doubles), one query ``query/iphone7/IMG_0731.JPG``
    with the iPhone 7 field of view (the reader's default intrinsics; no sidecar files at all)."""
    from inloc.datasets.panorama import cutout_camera, panorama_to_cutouts
    from inloc.datasets.synthetic import build_building, get_preset, make_query_specs, render_query, scan_pano
    from inloc.datasets.synthetic.generate import pano_xyz, scan_cloud

    root = tmp_path_factory.mktemp("authors") / "InLoc"
    cfg = get_preset("tiny").replace(pano_width=1024, query_fov_deg=IPHONE7_HFOV)
    b = build_building(cfg, 0)
    floor = b.floors[0]
    cam = cutout_camera(320, 240, 60.0)
    for s in floor.scans:
        rgb, rng = scan_pano(b, floor.name, s.scan_id)
        xyz = pano_xyz(rng)
        cdir = root / "database/cutouts" / floor.name / s.scan_id
        cdir.mkdir(parents=True)
        for c in panorama_to_cutouts(rgb, xyz, cam, pitches=(0,)):
            name = f"{floor.name}_cutout_{s.scan_id}_{c.yaw}_{c.pitch}.jpg"
            cv2.imwrite(str(cdir / name), cv2.cvtColor(c.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            scipy.io.savemat(str(cdir / (name + ".mat")), {"RGBcut": c.rgb, "XYZcut": c.xyz.astype(np.float64)})
        write_alignment(
            root / "database/alignments" / floor.name / "transformations" / f"{floor.name}_trans_{s.scan_id}.txt",
            s.P_after,
            np.eye(4),
        )
        (root / "database/scans" / floor.name).mkdir(parents=True, exist_ok=True)
        pts, col = scan_cloud(rgb, xyz, 1)
        write_v73(
            root / "database/scans" / floor.name / f"{floor.name}_scan_{s.scan_id}.ptx.mat",
            {"A": scan_columns(pts, col)},
        )
    spec = next(q for q in make_query_specs(b) if q.floor == floor.name)
    (root / "query/iphone7").mkdir(parents=True)
    cv2.imwrite(
        str(root / "query/iphone7/IMG_0731.JPG"),
        cv2.cvtColor(render_query(b, spec).rgb, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, 92],
    )
    return root, spec


def test_authors_layout_builds_and_localizes_with_densepv(authors_layout, tmp_path):
    from inloc import Localizer, build_database
    from inloc.config import get_config
    from inloc.datasets.results import read_results
    from inloc.geometry import pose_error

    root, spec = authors_layout
    ds = read_inloc_layout(root)
    assert len(ds.database) == 24 and sorted(ds.scans) == ["F1/000", "F1/001"] and not ds.missing_scans
    q = ds.queries[0]
    assert q.name == "IMG_0731.JPG"
    assert abs(q.camera.fx - spec.camera.fx) < 1e-6 * spec.camera.fx  # iPhone 7 intrinsics, scaled
    cfg = get_config("default").replace(**{"retrieval.top_k": 10, "homography.rerank_top": 5})
    store = build_database(root, cfg, tmp_path / "db", progress=False)
    assert len(list((store.root / "points").glob("*.xyz.npy"))) == 2  # both v7.3 scans stored for DensePV
    loc = Localizer(store.root)
    res = loc.localize_batch([q], tmp_path / "results.txt", progress=False)[0]
    assert res.status == "localized", res.reason
    dp, dr = pose_error(spec.pose, res.pose)
    assert dp < 0.25 and dr < 5.0, (dp, dr)
    best = next(c for c in res.candidates if c.db_name == res.db_name)
    assert best.pv_score > 0  # DensePV rendered the scan read from the v7.3 file
    assert list(read_results(tmp_path / "results.txt")) == ["IMG_0731.JPG"]


# --------------------------------------------------------------------------------- `paper` preset
class _SpyCNN:
    """Records the image size it is given; returns maps of the right strides."""

    def __init__(self):
        self.sizes = []

    def forward_all(self, rgb):
        h, w = rgb.shape[:2]
        self.sizes.append((w, h))
        rng = np.random.default_rng(0)
        return {
            "conv3": rng.normal(size=(4, h // 8, w // 8)).astype(np.float32),
            "conv5": rng.normal(size=(4, h // 16, w // 16)).astype(np.float32),
            "global": np.ones(8, np.float32) / np.sqrt(8),
        }


def test_paper_resizes_before_the_cnn_and_keeps_original_pixels():
    from inloc.build import describe_image
    from inloc.config import get_config

    cfg = get_config("paper")
    cnn = _SpyCNN()
    g, glob = describe_image(np.zeros((3024, 4032, 3), np.uint8), cfg, None, cnn, raw=True)
    assert cnn.sizes == [(1600, 1200)]  # image.max_side (authors: 1600 px long side), not 4032x3024
    assert g.image_size == (4032, 3024) and g.fine_shape == (150, 200)
    assert g.fine_xy[:, 0].max() > 4000 and g.coarse_xy[:, 1].max() > 2900  # cells in original pixels
    describe_image(np.zeros((1200, 1600, 3), np.uint8), cfg, None, cnn, raw=True)
    assert cnn.sizes[-1] == (1600, 1200)  # cutouts go through as they are


def test_paper_one_network_and_weights_checksum(authors_layout, tmp_path, monkeypatch):
    import hashlib
    import json

    import inloc.features.vgg16 as vgg16
    import inloc.retrieval.netvlad as rn
    from inloc import Localizer, build_database
    from inloc.config import get_config
    from inloc.features.vgg16 import random_weights

    root, _ = authors_layout
    w = random_weights("matlab", tmp_path / "Pitts30K_struct.mat", seed=0, width_div=16, clusters=8, whiten_dim=16)
    loads = []
    real = vgg16.load_netvlad

    def counting(*a, **k):
        loads.append(a)
        return real(*a, **k)

    monkeypatch.setattr(vgg16, "load_netvlad", counting)
    monkeypatch.setattr(rn, "load_netvlad", counting)
    cfg = get_config("paper").replace(
        **{"retrieval.netvlad_weights": str(w), "retrieval.top_k": 5, "homography.rerank_top": 2}
    )
    store = build_database(root, cfg, tmp_path / "db", progress=False)
    assert len(loads) == 1  # one network for dense features and the global describer
    rec = json.loads(store.weights_path.read_text())
    assert rec["sha256"] == hashlib.sha256(w.read_bytes()).hexdigest()
    loc = Localizer(store.root)
    assert len(loads) == 2 and loc.describer.model is loc.cnn
    q = read_inloc_layout(root).queries[0]
    res = loc.localize(q)
    assert len(res.shortlist) == 5 and "Error" not in (res.reason or "")  # went through the whole pipeline
    # other weights at the same path: refused, clearly
    random_weights("matlab", w, seed=1, width_div=16, clusters=8, whiten_dim=16)
    with pytest.raises(InLocError, match="not the ones this database was built with"):
        Localizer(store.root)
    # and a resumed build with other weights too
    with pytest.raises(InLocError, match="sha256"):
        build_database(root, cfg, tmp_path / "db", progress=False)


def test_our_writer_writes_the_authors_scan_format(tmp_path):
    """InLocWriter (used by `inloc synth` / export_dataset) writes database/scans/<FLOOR>/..ptx.mat with ONE
    1x7 cell A, as the authors read it (``XYZ = [A{1},A{2},A{3}]'``), checked with scipy directly."""
    from inloc.datasets.inloc_layout import InLocWriter

    xyz = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]], np.float32)
    rgb = np.array([[1, 2, 3], [200, 100, 50]], np.uint8)
    with InLocWriter(tmp_path / "L") as w:
        w.add_scan("F1", "F1", "007", P_AFTER, xyz, rgb)
    path = tmp_path / "L/database/scans/F1/F1_scan_007.ptx.mat"
    A = scipy.io.loadmat(str(path))["A"]
    assert A.shape == (1, 7) and set(scipy.io.loadmat(str(path))) >= {"A"}
    np.testing.assert_allclose(np.hstack([A[0, 0], A[0, 1], A[0, 2]]), xyz)
    np.testing.assert_array_equal(np.hstack([A[0, 4], A[0, 5], A[0, 6]]), rgb)
    assert not (tmp_path / "L/scans").exists()
