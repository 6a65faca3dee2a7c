"""Per-image build cost at InLoc's cutout size (1600x1200), for extrapolating to the real 9,972 cutouts.

    python benchmarks/scale_inloc.py --out /tmp/inloc_scale [--images 4] [--presets default,paper]

Renders ``--images`` cutouts of 1600x1200 (60 deg FoV) from one scan of the synthetic ``tiny`` building
(panorama ``--pano-width`` wide), writes them in the authors' layout (jpg + ``.jpg.mat`` RGBcut / XYZcut
as doubles, alignment text, scan ``.ptx.mat`` cell A) and builds a database per preset. ``paper`` uses
random VGG16-NetVLAD weights of the real size (pytorch-NetVlad layout, 64 x 512 VLAD + 4096 WPCA): the same
cost as the published weights, meaningless features. Prints, per preset: CPU seconds and wall seconds per
image (the build minus the one-off DenseVLAD vocabulary / whitening, which are measured separately), feature
store bytes per image, stored scan points, the process's peak RSS, and the extrapolation to 9,972 cutouts
and 277 scans. CPU seconds (user + sys of all threads) are the robust figure on a shared machine.

Query side: one 4032x3024 query (a cutout upsampled: timing only) is localized against the small database;
the stage times are printed with the per-candidate costs (matching + homography per shortlisted image, PnP +
DensePV per pose candidate), from which a top-100 -> 10 query at full scale is extrapolated for ``paper``
(whose fine matching runs on all 100); ``default`` matches coarse-only for 90 of them (see RESULTS.md).
"""

from __future__ import annotations

import resource
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from common import Localizer, build_database, dir_bytes, get_config, parser
from common import cpu_s as cpu
from inloc.datasets.inloc_layout import read_inloc_layout, write_scan_mat
from inloc.datasets.panorama import cutout_camera, panorama_to_cutouts
from inloc.datasets.synthetic import build_building, get_preset, scan_pano
from inloc.datasets.synthetic.generate import pano_xyz, scan_cloud

N_CUTOUTS, N_SCANS = 9972, 277


def write_layout(root: Path, n: int, pano_width: int) -> None:
    b = build_building(get_preset("tiny").replace(pano_width=pano_width), 0)
    f = b.floors[0]
    s = f.scans[0]
    rgb, rng = scan_pano(b, f.name, s.scan_id)
    xyz = pano_xyz(rng)
    cam = cutout_camera(1600, 1200, 60.0)
    yaws = tuple(range(0, 360, 360 // n))[:n]
    d = root / "database/cutouts" / f.name / s.scan_id
    d.mkdir(parents=True)
    for c in panorama_to_cutouts(rgb, xyz, cam, yaws=yaws, pitches=(0,)):
        name = f"{f.name}_cutout_{s.scan_id}_{c.yaw}_{c.pitch}.jpg"
        cv2.imwrite(str(d / name), cv2.cvtColor(c.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        scipy.io.savemat(str(d / (name + ".mat")), {"RGBcut": c.rgb, "XYZcut": c.xyz.astype(np.float64)})
    a = root / "database/alignments" / f.name / "transformations"
    a.mkdir(parents=True)
    M = "".join(" ".join(f"{v:.10f}" for v in row) + "\n" for row in s.P_after)
    (a / f"{f.name}_trans_{s.scan_id}.txt").write_text("P_before\n" + M + "\nP_after\n" + M)
    write_scan_mat(root / "database/scans" / f.name / f"{f.name}_scan_{s.scan_id}.ptx.mat", *scan_cloud(rgb, xyz, 1))
    q = root / "query/iphone7"
    q.mkdir(parents=True)
    first = sorted(d.glob("*.jpg"))[0]
    big = cv2.resize(cv2.imread(str(first)), (4032, 3024), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(q / "IMG_0731.JPG"), big, [cv2.IMWRITE_JPEG_QUALITY, 92])


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--out", required=True)
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--pano-width", type=int, default=2048)
    ap.add_argument("--presets", default="default,paper")
    a = ap.parse_args()
    out = Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    data = out / "InLoc"
    write_layout(data, a.images, a.pano_width)
    src_bytes = dir_bytes(data / "database/cutouts") / a.images
    print(
        f"{a.images} cutouts 1600x1200 in the authors' format: {src_bytes / 2**20:.1f} MiB per cutout on disk "
        f"(jpg + .jpg.mat with double XYZcut, uncompressed)"
    )
    for preset in a.presets.split(","):
        cfg = get_config(preset)
        if preset == "paper":
            from inloc.features.vgg16 import random_weights

            w = random_weights("pytorch", out / "random_netvlad.pth.tar", whiten_dim=4096)
            cfg = cfg.replace(**{"retrieval.netvlad_weights": str(w)})
        db = out / f"db_{preset}"
        # the one-off parts first (vocabulary, whitening: learned once on <= 120 images / 4096 descriptors)
        c0, t0 = cpu(), time.perf_counter()
        build_database(data, cfg, db, shard_size=1, progress=False, max_shards=0)
        c_once, t_once = cpu() - c0, time.perf_counter() - t0
        c0, t0 = cpu(), time.perf_counter()
        build_database(data, cfg, db, shard_size=1, progress=False)
        c_img, t_img = (cpu() - c0) / a.images, (time.perf_counter() - t0) / a.images
        feat = dir_bytes(db / "features") / a.images
        pts = dir_bytes(db / "points")
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB (Linux)
        print(
            f"[{preset}] per 1600x1200 cutout: {c_img:.2f} CPU s, {t_img:.2f} wall s (shared machine); "
            f"features {feat / 2**20:.1f} MiB; one-off (vocabulary etc.) {c_once:.1f} CPU s; "
            f"scan points stored {pts / 2**20:.1f} MiB for 1 scan; peak RSS so far {rss:.2f} GiB"
        )
        print(
            f"[{preset}] extrapolated to {N_CUTOUTS} cutouts: {c_img * N_CUTOUTS / 3600:.1f} CPU hours, "
            f"features {feat * N_CUTOUTS / 2**30:.0f} GiB; scan points at pv.max_points "
            f"({cfg.pv.max_points:,}, 15 B each) x {N_SCANS} scans = "
            f"{cfg.pv.max_points * 15 * N_SCANS / 2**30:.1f} GiB"
        )
        loc = Localizer(db)
        q = read_inloc_layout(data).queries[0]
        c0 = cpu()
        r = loc.localize(q)
        T, n = r.timings, max(1, len(r.shortlist))
        per_pair = (T.get("matching", 0) + T.get("homography", 0)) / n
        per_pose = (T.get("pnp", 0) + T.get("pv", 0)) / max(1, len(r.candidates))
        print(
            f"[{preset}] 4032x3024 query vs {n} images: {r.status}; {cpu() - c0:.1f} CPU s; stages (wall s) "
            + ", ".join(f"{k} {v:.2f}" for k, v in T.items())
            + f"; per shortlisted image {per_pair:.2f} s, per pose candidate {per_pose:.2f} s; "
            f"top-{cfg.retrieval.top_k} -> {cfg.homography.rerank_top} at this per-pair cost: "
            f"{T.get('load', 0) + T.get('features', 0) + cfg.retrieval.top_k * per_pair + cfg.homography.rerank_top * per_pose:.0f} s"
        )
        loc.store.close()


if __name__ == "__main__":
    main()
