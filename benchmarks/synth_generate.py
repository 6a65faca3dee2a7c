"""Time synthetic-building generation.

  python benchmarks/synth_generate.py --preset demo --out /tmp/demo          # full generation
  python benchmarks/synth_generate.py --preset large --scans 4 --queries 8   # a fraction, extrapolated

With --scans/--queries only that many scans (36 cutouts each, written through InLocWriter into a
scratch folder that is deleted) and queries are produced; the per-item medians are extrapolated to
the whole preset. Timings are wall-clock on whatever the machine has free (noisy when shared).
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from inloc.datasets.inloc_layout import InLocWriter
from inloc.datasets.panorama import cutout_camera, panorama_to_cutouts
from inloc.datasets.synthetic import build_building, generate, get_preset, make_query_specs, render_query, scan_pano
from inloc.datasets.synthetic.generate import encode_jpeg, pano_xyz, scan_cloud
from inloc.geometry import Pose


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="full generation into this folder (overwritten)")
    ap.add_argument("--scans", type=int, help="time only this many scans and extrapolate")
    ap.add_argument("--queries", type=int, default=8)
    a = ap.parse_args()
    cfg = get_preset(a.preset)
    if a.out and not a.scans:
        t, c = time.perf_counter(), time.process_time()
        generate(cfg, a.seed, a.out, overwrite=True, progress=False)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        n_db = sum(1 for _ in Path(a.out, "database/cutouts").rglob("*.jpg"))
        size = sum(p.stat().st_size for p in Path(a.out).rglob("*") if p.is_file()) / 2 ** 20
        print(f"{a.preset}: {n_db} cutouts + {cfg.n_queries} queries in {dt:.1f} s wall, {dc:.1f} s CPU "
              f"(all threads), {size:.0f} MiB")
        return
    t = time.perf_counter()
    b = build_building(cfg, a.seed)
    t_build = time.perf_counter() - t
    scans = [(f, s) for f in b.floors for s in f.scans]
    cam = cutout_camera(*cfg.cutout_size, cfg.cutout_fov_deg)
    scratch = Path(tempfile.mkdtemp())
    per_scan, per_render, cpu_scan = [], [], []
    try:
        with InLocWriter(scratch / "out") as w:
            for f, s in scans[:: max(1, len(scans) // a.scans)][: a.scans]:
                t0, c0 = time.perf_counter(), time.process_time()
                rgb, rng = scan_pano(b, f.name, s.scan_id)
                per_render.append(time.perf_counter() - t0)
                P = s.P_after
                xyz = pano_xyz(rng)
                w.add_scan(f.name, f.name, s.scan_id, P, *scan_cloud(rgb, xyz, cfg.cloud_stride))
                f2s = Pose(P[:3, :3], P[:3, 3]).inverse()
                for c in panorama_to_cutouts(rgb, xyz, cam):
                    w.add_cutout(f.name, f.name, s.scan_id, c.yaw, c.pitch, c.rgb, c.xyz, cam, c.pose_in_scan @ f2s)
                per_scan.append(time.perf_counter() - t0)
                cpu_scan.append(time.process_time() - c0)
        t0 = time.perf_counter()
        specs = make_query_specs(b.__class__(b.config.replace(n_queries=a.queries), b.seed, b.materials,
                                             b.mat_index, b.floors, b.query_furniture))
        t_place = (time.perf_counter() - t0) / a.queries
        per_q = []
        for s in specs:
            t0 = time.perf_counter()
            encode_jpeg(render_query(b, s).rgb, s.jpeg_quality)
            per_q.append(time.perf_counter() - t0)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    ms, mr, mq = statistics.median(per_scan), statistics.median(per_render), statistics.median(per_q)
    mc = statistics.median(cpu_scan)
    total = t_build + len(scans) * ms + cfg.n_queries * (mq + t_place)
    print(f"{a.preset}: {len(b.floors)} floors, {len(scans)} scans = {36 * len(scans)} cutouts, "
          f"{cfg.n_queries} queries; geometry {t_build:.1f} s")
    print(f"  per scan (median of {len(per_scan)}): {ms:.2f} s total, {mr:.2f} s panorama render "
          f"({cfg.pano_width}x{cfg.pano_width // 2}), rest = cutouts + .mat/.jpg writes (1 thread); "
          f"{mc:.2f} s CPU")
    print(f"  per query (median of {len(per_q)}): {mq:.2f} s render + {t_place:.2f} s placement")
    print(f"  extrapolated single-threaded total: {total / 60:.1f} min wall here; scans alone "
          f"{len(scans) * mc / 60:.1f} min of CPU")


if __name__ == "__main__":
    main()
