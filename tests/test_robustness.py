"""Bad input never loses a batch: each bad query gets its 'failed' record with the reason, a build lists
every bad input at once, the results/log files follow a stated policy, and one log has one writer."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from inloc import Localizer, build_database, read_log
from inloc.cli import main
from inloc.datasets import rgbd_frames as rf
from inloc.datasets.imageio import image_size, read_rgb, write_rgb
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.datasets.model import Dataset, Query
from inloc.errors import InLocError
from inloc.geometry import pose_error
from inloc.runlog import RunLog

FAST = ["--set", "retrieval.top_k=8", "--set", "homography.rerank_top=3"]


@pytest.fixture(scope="module")
def bad_folder_run(tiny_building, tiny_db, tmp_path_factory):
    """`inloc localize` on a folder with one good query, its grayscale / 16-bit / RGBA copies, and a
    truncated, a non-image and an empty file; returns (folder, results path, exit code, reference query)."""
    q = read_inloc_layout(tiny_building).queries[0]
    d = tmp_path_factory.mktemp("bad_queries")
    rgb = read_rgb(q.image_path)
    shutil.copy(q.image_path, d / "a_good.jpg")
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    cv2.imwrite(str(d / "b_gray.png"), gray)
    cv2.imwrite(str(d / "c_16bit.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    cv2.imwrite(str(d / "d_rgba.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGRA))
    data = q.image_path.read_bytes()
    (d / "e_truncated.jpg").write_bytes(data[: len(data) // 2])
    (d / "f_notimage.jpg").write_bytes(b"<html>not an image</html>\n" * 20)
    (d / "g_empty.jpg").write_bytes(b"")
    c = q.camera
    out = d / "out" / "res.txt"
    rc = main(
        [
            "localize",
            str(tiny_db),
            "--queries",
            str(d),
            "--out",
            str(out),
            "--intrinsics",
            f"{c.fx},{c.fy},{c.cx},{c.cy}",
            *FAST,
        ]
    )
    return d, out, rc, q


def test_bad_queries_fail_alone_and_the_others_localize(bad_folder_run):
    d, out, rc, q = bad_folder_run
    assert rc == 1  # ran to the end; some queries failed
    log = {r.query: r for r in read_log(out.with_suffix(".log.jsonl"))}
    assert sorted(log) == sorted(p.name for p in d.iterdir() if p.is_file())
    assert "truncated" in log["e_truncated.jpg"].reason and "e_truncated.jpg" in log["e_truncated.jpg"].reason
    assert "not a readable image" in log["f_notimage.jpg"].reason
    assert "empty (0 bytes)" in log["g_empty.jpg"].reason
    for n in ("e_truncated.jpg", "f_notimage.jpg", "g_empty.jpg"):
        assert log[n].status == "failed"
    good = log["a_good.jpg"]
    assert good.status in ("localized", "rejected") and good.pose is not None
    for n in ("b_gray.png", "c_16bit.png", "d_rgba.png"):  # converted to 8-bit RGB, localized like the original
        r = log[n]
        assert r.status == good.status, (n, r.reason)
        dp, dr = pose_error(r.pose, good.pose)
        assert dp < 0.05 and dr < 1.0, n
    written = [line.split()[0] for line in out.read_text().splitlines()]
    assert set(written) == {n for n, r in log.items() if r.localized}


def test_existing_results_file_is_rewritten_and_the_log_resumed(bad_folder_run, tiny_db, capsys):
    d, out, rc, q = bad_folder_run
    log_path = out.with_suffix(".log.jsonl")
    before = log_path.read_text()
    sub = d / "subset"
    sub.mkdir(exist_ok=True)
    shutil.copy(d / "a_good.jpg", sub / "a_good.jpg")
    c = q.camera
    rc2 = main(
        [
            "localize",
            str(tiny_db),
            "--queries",
            str(sub),
            "--out",
            str(out),
            "--intrinsics",
            f"{c.fx},{c.fy},{c.cx},{c.cy}",
            *FAST,
        ]
    )
    assert rc2 == 0
    assert log_path.read_text() == before  # a_good.jpg was in the log: not run again, nothing appended
    good = {r.query: r for r in read_log(log_path)}["a_good.jpg"]
    assert [line.split()[0] for line in out.read_text().splitlines()] == (["a_good.jpg"] if good.localized else [])


def test_second_writer_of_a_log_stops_with_a_clear_error(bad_folder_run, tiny_db, capsys):
    d, out, rc, q = bad_folder_run
    log_path = out.with_suffix(".log.jsonl")
    before = log_path.read_text()
    with RunLog(log_path):  # the first run, still writing
        assert main(["localize", str(tiny_db), "--queries", str(d / "g_empty.jpg"), "--out", str(out), *FAST]) == 2
        assert "another run is writing this log" in capsys.readouterr().err
        with pytest.raises(InLocError, match="another run is writing this log"):
            Localizer(tiny_db).localize_batch([], out, progress=False)
    assert log_path.read_text() == before
    # once released, a second run (with the log's settings) goes ahead
    assert main(["localize", str(tiny_db), "--queries", str(d / "g_empty.jpg"), "--out", str(out), *FAST]) == 1


def test_a_record_cut_short_by_a_kill_is_dropped_on_resume(tmp_path):
    p = tmp_path / "x.log.jsonl"
    good = {"query": "a.jpg", "status": "failed", "reason": "r"}
    p.write_text(json.dumps(good) + "\n" + json.dumps(good).replace("a.jpg", "b.jpg")[:20])
    with RunLog(p) as log:
        assert list(log.done) == ["a.jpg"]
    assert p.read_text() == json.dumps(good) + "\n"
    p.write_text("not json\n" + json.dumps(good) + "\n")
    with pytest.raises(InLocError, match="line 1: not a localization record"):
        RunLog(p)


@pytest.mark.slow
def test_query_size_contradicting_its_intrinsics_fails_alone(tiny_building, tiny_db, tmp_path):
    qs = read_inloc_layout(tiny_building).queries[:2]
    wrong = dataclasses.replace(qs[0], camera=qs[0].camera.scaled(640, 480), pose=None)
    res = Localizer(tiny_db, "default").localize_batch(
        [wrong, Query(qs[1].name, qs[1].image_path, qs[1].camera)], tmp_path / "r.txt", progress=False
    )
    assert res[0].status == "failed" and "is 320x240 but its camera is 640x480" in res[0].reason
    assert res[1].status in ("localized", "rejected")


@pytest.mark.slow
def test_huge_query_is_shrunk_on_load_and_localizes_like_the_original(tiny_building, tiny_db, tiny_results):
    loc = Localizer(tiny_db)
    q = read_inloc_layout(tiny_building).queries[0]
    rgb = read_rgb(q.image_path)
    big_path = Path(loc.store.root).parent / "big_query.jpg"  # session tmp, not the store
    write_rgb(big_path, cv2.resize(rgb, (3200, 2400), interpolation=cv2.INTER_CUBIC))
    big = Query("big.jpg", big_path, q.camera.scaled(3200, 2400))
    img, cam = big.load(loc.config.image.max_side)
    assert img.shape == (1200, 1600, 3) and (cam.width, cam.height) == (1600, 1200)
    assert cam.fx == pytest.approx(q.camera.fx * 5)
    r = loc.localize(big)
    ref = tiny_results[0]
    assert r.status != "failed" and (r.camera.width, r.camera.height) == (1600, 1200)
    # as accurate as the original-size query (other pixels, so not the same digits)
    dp, dr = pose_error(r.pose, q.pose)
    dp_ref, dr_ref = pose_error(ref.pose, q.pose)
    assert dp < max(2 * dp_ref, 0.10) and dr < max(2 * dr_ref, 2.0), (dp, dr, dp_ref, dr_ref)


@pytest.mark.slow
def test_a_12000x9000_photo_is_decoded_at_reduced_scale(tmp_path):
    """Peak memory of reading it with max_side 1600 stays far below its 324 MB of full-size pixels."""
    path = tmp_path / "huge.jpg"
    gray = np.zeros((9000, 12000), np.uint8)
    gray[::50] = 255
    assert cv2.imwrite(str(path), gray)
    del gray
    # VmHWM: this process's own peak (ru_maxrss would carry over the parent's peak across fork + exec)
    peak = "[int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM')][0]"
    code = f"from inloc.datasets.imageio import read_rgb; img = read_rgb({str(path)!r}, 1600); print(img.shape, {peak})"
    base = f"import numpy, cv2, PIL.Image; import inloc.datasets.imageio; print({peak})"
    env = {"PYTHONPATH": str(Path(__file__).parents[1] / "src"), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    b = subprocess.run([sys.executable, "-c", base], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    shape, rss = r.stdout.rsplit(" ", 1)
    assert shape == "(1200, 1600, 3)"
    assert int(rss) - int(b.stdout) < 100_000  # KiB: < 100 MB over the import baseline (full decode: 324 MB)
    assert image_size(path) == (12000, 9000)


def test_intrinsics_file_with_nan_stops_before_any_query(tiny_db, tmp_path, capsys):
    k = tmp_path / "K.txt"
    k.write_text("500 0 160\n0 nan 120\n0 0 1\n")
    (tmp_path / "q").mkdir()
    write_rgb(tmp_path / "q" / "x.jpg", np.zeros((240, 320, 3), np.uint8))
    assert (
        main(
            [
                "localize",
                str(tiny_db),
                "--queries",
                str(tmp_path / "q"),
                "--out",
                str(tmp_path / "r.txt"),
                "--intrinsics",
                str(k),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "K.txt" in err and "NaN" in err
    assert not (tmp_path / "r.log.jsonl").exists()


def test_database_folder_damaged_half_way(tiny_db, tmp_path, capsys):
    db = _link_tree(tiny_db, tmp_path / "db")
    shards = sorted((db / "features").glob("shard_*.h5"))
    for p in shards[len(shards) // 2 :]:
        p.unlink()
    with pytest.raises(InLocError, match=r"database is damaged: \d+ store file\(s\) missing \(first: features/shard_"):
        Localizer(db)
    (db / "index.faiss").unlink()
    assert main(["localize", str(db), "--queries", str(tmp_path), "--out", str(tmp_path / "r.txt")]) == 2
    assert "missing (first: index.faiss)" in capsys.readouterr().err
    assert not (tmp_path / "r.log.jsonl").exists()


def _link_tree(src: Path, dst: Path) -> Path:
    """A copy made of hard links (the fixtures are large); unlink a file before changing its content."""
    shutil.copytree(src, dst, copy_function=os.link)
    return dst


def _frames(tmp_path: Path, n: int = 5) -> Path:
    rng = np.random.default_rng(3)
    d = tmp_path / "frames"
    d.mkdir(parents=True)
    cam = rf.SEVEN_SCENES_KINECT.depth_camera.scaled(80, 60)
    for i in range(n):
        write_rgb(d / f"frame-{i:06d}.color.png", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
        cv2.imwrite(str(d / f"frame-{i:06d}.depth.png"), np.full((60, 80), 1500, np.uint16))
        np.savetxt(d / f"frame-{i:06d}.pose.txt", np.eye(4))
    np.savetxt(tmp_path / "camera-intrinsics.txt", cam.K)
    return tmp_path


def test_rgbd_build_reports_every_bad_frame_at_once_or_skips_them(tmp_path):
    root = _frames(tmp_path)
    fd = root / "frames"
    T = np.eye(4)
    T[1, 3] = np.nan
    np.savetxt(fd / "frame-000001.pose.txt", T)
    (fd / "frame-000003.depth.png").unlink()
    (fd / "frame-000004.pose.txt").write_text("garbage\n")
    cam = rf.SEVEN_SCENES_KINECT.color_camera.scaled(80, 60)
    dcam = rf.SEVEN_SCENES_KINECT.depth_camera.scaled(80, 60)
    with pytest.raises(InLocError) as e:
        rf.read_rgbd_frames(root, None, cam, dcam)
    msg = str(e.value)
    assert "3 bad input(s)" in msg
    for name in ("frame-000001.pose.txt", "frame-000003.depth.png", "frame-000004.pose.txt"):
        assert name in msg
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        ds = rf.read_rgbd_frames(root, None, cam, dcam, skip_bad=True)
    assert [d.name for d in ds.database] == ["frame-000000.color.png", "frame-000002.color.png"]
    assert len([x for x in w if "skipped" in str(x.message)]) == 3
    q = rf.read_rgbd_frames(root, None, cam, dcam, as_queries=True)  # query poses are never needed
    assert len(q.queries) == 5 and q.queries[1].pose is None
    r = subprocess.run(
        [sys.executable, "-m", "inloc.cli", "build", str(root), "--out", str(tmp_path / "db"), "--camera", "7scenes"],
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(Path(__file__).parents[1] / "src"), "PATH": "/usr/bin:/bin"},
    )
    assert r.returncode == 2 and "3 bad input(s)" in r.stderr and "frame-000003.depth.png" in r.stderr


def test_inloc_layout_reports_every_bad_cutout_at_once(tiny_building, tmp_path):
    root = _link_tree(tiny_building, tmp_path / "layout")
    ds = read_inloc_layout(root)
    a, b, c = ds.database[0].image_path, ds.database[-1].image_path, ds.database[len(ds.database) // 2].image_path
    Path(str(a) + ".mat").unlink()  # 3D missing
    b.unlink()
    b.write_bytes(b"")  # empty image (found from its header: no camera entry)
    c.rename(c.with_name("badname.jpg"))  # out of pattern
    cams = root / "database" / "cameras.txt"
    keep = [line for line in cams.read_text().splitlines() if not line.startswith(ds.database[-1].name + " ")]
    cams.unlink()
    cams.write_text("".join(line + "\n" for line in keep))
    with pytest.raises(InLocError) as e:
        read_inloc_layout(root)
    msg = str(e.value)
    assert "3 bad input(s)" in msg and a.name + ".mat" in msg and b.name in msg and "badname.jpg" in msg
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ok = read_inloc_layout(root, skip_bad=True)
    assert len(ok.database) == len(ds.database) - 3


@pytest.mark.slow
def test_build_lists_every_unreadable_image_and_keeps_the_good_shards(tiny_building, tmp_path):
    from inloc.config import get_config

    full = read_inloc_layout(tiny_building)
    db = list(full.database[:24])
    for k in (2, 19):  # shards 0 and 2 of 8 images
        data = db[k].image_path.read_bytes()
        p = tmp_path / f"cut{k}.jpg"
        p.write_bytes(data[: len(data) // 3])
        db[k] = dataclasses.replace(db[k], image_path=p)
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 8})
    with pytest.raises(InLocError) as e:
        build_database(Dataset("sub", db, [], full.scans), cfg, tmp_path / "db", shard_size=8, progress=False)
    assert "cut2.jpg" in str(e.value) and "cut19.jpg" in str(e.value) and "truncated" in str(e.value)
    from inloc.store import Store

    s = Store(tmp_path / "db")
    assert s.shard_path(1).is_file() and not s.shard_path(0).is_file() and not s.is_complete


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_applied_alike_to_size_and_pixels(tmp_path, orientation):
    from PIL import Image, ImageOps

    from inloc.geometry import Camera

    rgb = np.random.default_rng(orientation).integers(0, 255, (30, 50, 3), dtype=np.uint8)
    im = Image.fromarray(rgb)
    exif = im.getexif()
    exif[0x0112] = orientation
    path = tmp_path / "o.png"  # lossless, so the pixels can be compared exactly
    im.save(path, exif=exif.tobytes())
    want = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB"))
    got = read_rgb(path)
    assert np.array_equal(got, want)
    assert image_size(path) == (got.shape[1], got.shape[0]) == ((30, 50) if orientation >= 5 else (50, 30))
    w, h = image_size(path)  # a query whose camera has the upright size loads and passes the size check
    img, cam = Query("o.png", path, Camera.from_fov(w, h, 60)).load(1600)
    assert np.array_equal(img, want) and (cam.width, cam.height) == (w, h)
    jpg = tmp_path / "o.jpg"  # the reduced-scale JPEG decoder path orients the same way
    im.resize((500, 300)).save(jpg, exif=exif.tobytes(), quality=95)
    small = read_rgb(jpg, 100)
    assert (small.shape[1], small.shape[0]) == imageio_fit(image_size(jpg), 100)


def imageio_fit(size, max_side):
    from inloc.datasets.imageio import fit_size

    return fit_size(*size, max_side)


def test_store_has_one_handle_per_thread_and_closes_them_all(tiny_building, tmp_path):
    import threading

    from inloc.config import get_config
    from inloc.store import Store

    full = read_inloc_layout(tiny_building)
    cfg = get_config().replace(**{"retrieval.densevlad.vocab_size": 8, "pv.enabled": False})
    build_database(
        Dataset("sub", full.database[:8], [], full.scans), cfg, tmp_path / "db", shard_size=4, progress=False
    )
    with Store(tmp_path / "db") as s:
        main_grids = s.read_grids(5)
        seen = {}
        both_alive = threading.Barrier(2)  # so the two threads have distinct ids

        def read():
            g = s.read_grids(5)
            seen[threading.get_ident()] = (s._shard_handle(1), g)
            both_alive.wait(timeout=30)

        threads = [threading.Thread(target=read) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        handles = [h for h, _ in seen.values()] + [s._shard_handle(1)]
        assert len({id(h) for h in handles}) == 3  # one HDF5 handle per thread
        for _, g in seen.values():
            assert np.array_equal(g.fine, main_grids.fine)
        open_now = [h for per in s._handles.values() for h in per.values()]
    assert open_now and not any(h.id.valid for h in open_now)  # leaving the block closed every one
    assert s._handles == {}
    assert np.array_equal(s.read_grids(5).fine, main_grids.fine)  # and it can still be read
    s.close()


def test_store_reads_mapped_arrays_equal_to_h5py_and_falls_back_for_chunked_datasets(tiny_db, tmp_path):
    """Grids and fine XYZ come from read-only maps of the shard files, bit for bit what h5py reads; a
    dataset that is not plain contiguous (chunked, compressed) is read through h5py."""
    import h5py

    from inloc.features.grids import read_grids, write_grids
    from inloc.store import Store, _Layout

    with Store(tiny_db) as s:
        assert s.shard_size == s.read_json(s.root / "build.json")["shard_size"]  # the Store reads its layout
        for i in (0, 3):
            item = s._item(i)
            slow = read_grids(item["grids"], fine_float16=True)
            fast = s.read_grids(i, fine_float16=True)
            assert s._layout(i) is not None
            for name in ("coarse", "coarse_xy", "coarse_valid", "fine", "fine_xy", "fine_valid"):
                a, b = getattr(slow, name), getattr(fast, name)
                assert a.dtype == b.dtype and np.array_equal(a, b), name
            assert fast.coarse_shape == slow.coarse_shape and fast.fine_shape == slow.fine_shape
            assert fast.image_size == slow.image_size
            assert not fast.fine.flags.writeable  # a view of the map: writing would raise
            assert np.array_equal(s.read_fine_xyz(i), item["fine_xyz"][()], equal_nan=True)
            assert s.fine_cells(i) == len(slow.fine)
            coarse = s.read_grids(i, coarse_only=True)
            assert np.array_equal(coarse.coarse, slow.coarse) and len(coarse.fine) == 0
        grids = s.read_grids(0)
    with h5py.File(tmp_path / "x.h5", "w") as f:
        item = f.create_group("000000")
        write_grids(item.create_group("grids"), grids)
        assert _Layout.of(f, "000000", tmp_path / "x.h5") is not None
        del item["grids"]["fine"]
        item["grids"].create_dataset("fine", data=grids.fine, chunks=True, compression="gzip")
        assert _Layout.of(f, "000000", tmp_path / "x.h5") is None  # -> Store.read_grids reads it through h5py
