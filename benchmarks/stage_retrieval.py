"""Retrieval benchmarks (issue 4): descriptor speed, search speed, recall@N on real and synthetic data.

  python benchmarks/stage_retrieval.py speed [--sizes 640x480,1600x1200] [--threads 2] [--frames DIR]
  python benchmarks/stage_retrieval.py search [--n-db 10000] [--n-q 100] [--dim 4096]
  python benchmarks/stage_retrieval.py rgbd /path/7scenes-redkitchen [--db 600:1000:2] [--q 300:450:5]
                                     [--variants default,no-whitening|all]
  python benchmarks/stage_retrieval.py inloc /path/to/InLoc-layout [--variants default,no-whitening|all]

NetVLAD timings use RANDOM weights (no weights can be downloaded here): the speed is that of the real
network, the descriptors are not; the channels_last ranking check therefore only shows whether it perturbs the
ranking of a VGG16-NetVLAD, not the recall of the trained model. Timings are medians of a few runs.
"""

from __future__ import annotations

import os
import time

import numpy as np

from common import Dataset, get_config, median_time, parser, read_frames


def _set_threads(n: int) -> None:
    import cv2
    import faiss
    import torch

    torch.set_num_threads(n)
    faiss.omp_set_num_threads(n)
    cv2.setNumThreads(n)


def _frames(frames_dir: str | None, n: int, size: tuple[int, int]) -> list[np.ndarray]:
    import cv2

    from inloc.datasets.imageio import read_rgb

    if frames_dir:
        files = sorted(f for f in os.listdir(frames_dir) if f.endswith(".color.jpg"))[::7][:n]
        imgs = [read_rgb(os.path.join(frames_dir, f)) for f in files]
    else:
        rng = np.random.default_rng(0)
        imgs = [cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3)).astype(np.uint8), (0, 0), 2) for _ in range(n)]
    return [cv2.resize(im, size, interpolation=cv2.INTER_LINEAR) if im.shape[1::-1] != size else im for im in imgs]


def cmd_speed(a) -> None:
    import torch

    from inloc.config import DenseVLADConfig
    from inloc.features.vgg16 import NetVLADModel, VGG16NetVLAD
    from inloc.retrieval.densevlad import DenseVLAD

    _set_threads(a.threads)
    sizes = [tuple(int(v) for v in s.split("x")) for s in a.sizes.split(",")]
    torch.manual_seed(0)
    net = VGG16NetVLAD()  # full size, random init (PyTorch default init), WPCA 32768 -> 4096
    mean, one = np.array([123.7, 116.8, 103.9], np.float32), np.ones(3, np.float32)
    variants = {
        "fp32": NetVLADModel(net, "matlab", mean, one, 1.0),
        "fp32+channels_last": NetVLADModel(VGG16NetVLAD(), "matlab", mean, one, 1.0, channels_last=True),
    }
    variants["fp32+channels_last"].net.load_state_dict(net.state_dict())
    print(f"threads={a.threads} (torch/faiss/cv2)")
    for w, h in sizes:
        img = _frames(a.frames, 1, (w, h))[0]
        for name, m in variants.items():
            m.forward_all(img)  # warm-up
            print(f"NetVLAD {name:20s} {w}x{h}: {median_time(lambda: m.forward_all(img), a.reps):7.2f} s/image")
    # channels_last ranking check on real frames (random weights, see the module docstring)
    imgs = _frames(a.frames, a.rank_images, (640, 480))
    G = {n: np.stack([m.describe(im) for im in imgs]) for n, m in variants.items()}
    ref = np.argsort(-(G["fp32"] @ G["fp32"].T), axis=1)[:, 1:11]
    for n in ("fp32+channels_last",):
        S = G[n] @ G[n].T
        rk = np.argsort(-S, axis=1)[:, 1:11]
        overlap = np.mean([len(set(r1) & set(r2)) / 10 for r1, r2 in zip(ref, rk)])
        top1 = np.mean(ref[:, 0] == rk[:, 0])
        cos = np.mean(np.sum(G[n] * G["fp32"], axis=1))
        print(
            f"{n:20s} vs fp32 on {len(imgs)} frames: top-10 overlap {overlap:.3f}, top-1 same {top1:.3f}, cos {cos:.5f}"
        )
    dv = DenseVLAD(DenseVLADConfig()).fit(imgs[:8])  # a vocabulary, so describe runs end to end
    for w, h in sizes:
        img = _frames(a.frames, 1, (w, h))[0]
        for nt in sorted({1, a.threads}):
            _set_threads(nt)
            print(
                f"DenseVLAD default {w}x{h} ({nt} thread{'s' if nt > 1 else ''}): "
                f"{median_time(lambda: dv.describe(img), a.reps):6.3f} s/image"
            )
    _set_threads(a.threads)


def cmd_search(a) -> None:
    from inloc.retrieval.index import GlobalIndex, pack_signs

    _set_threads(a.threads)
    rng = np.random.default_rng(0)
    db = rng.normal(size=(a.n_db, a.dim)).astype(np.float32)
    q = rng.normal(size=(a.n_q, a.dim)).astype(np.float32)
    for binary in (False, True):
        idx = GlobalIndex(a.dim, binary)
        idx.add(pack_signs(db) if binary else db)
        qq = pack_signs(q) if binary else q
        t = median_time(lambda: idx.search(qq, 100), 5)
        allowed = rng.random(a.n_db) < 0.2
        tr = median_time(lambda: idx.search(qq, 100, allowed), 5)
        kind = "binary (Hamming)" if binary else "float (inner product)"
        print(
            f"search {kind:22s} {a.n_q} queries x {a.n_db} x {a.dim}-D, top-100: {t * 1000:7.1f} ms "
            f"({t / a.n_q * 1000:.2f} ms/query); restricted to 20 %: {tr * 1000:7.1f} ms"
        )


VARIANTS = {  # name: DenseVLADConfig overrides
    "default": {},
    "no-whitening": {"whiten": False},
    "max_side=480": {"max_side": 480},
    "step=6": {"step": 6},
    "bins=(4,6,8)": {"bin_sizes": (4, 6, 8)},
    "vocab=64": {"vocab_size": 64},
}


def _run_recall(ds, variants: list[str], threads: int, restrict: bool = False) -> None:
    from inloc.retrieval.evaluate import CovisibilityGT, retrieval_recall, shortlist_dataset

    _set_threads(threads)
    t = time.perf_counter()
    gt = CovisibilityGT(ds, get_config().retrieval.gt)
    print(
        f"ground truth: {len(ds.database)} database images, {len(ds.queries)} queries ({time.perf_counter() - t:.1f} s)"
    )
    for name in variants:
        cfg = get_config().replace(**{f"retrieval.densevlad.{k}": v for k, v in VARIANTS[name].items()})
        t = time.perf_counter()
        short = shortlist_dataset(ds, cfg, restrict_to_query_floor=restrict)
        secs = time.perf_counter() - t
        r = retrieval_recall(short, ds, gt=gt)
        n_img = len(ds.database) + len(ds.queries)
        print(
            f"DenseVLAD {name:14s} recall@"
            + " ".join(f"{N}:{v:.3f}" for N, v in r["recall"].items())
            + " | random@"
            + " ".join(f"{N}:{v:.3f}" for N, v in r["random"].items())
            + f" | {r['n_queries']} queries ({r['n_no_positive']} without positive) | "
            f"{secs:.0f} s total, {secs / n_img:.3f} s/image incl. fit"
        )


def _variants(spec: str | None) -> list[str]:
    names = list(VARIANTS) if spec == "all" else (spec.split(",") if spec else ["default"])
    bad = [n for n in names if n not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variants {bad}; choose from {list(VARIANTS)} or 'all'")
    return names


def cmd_rgbd(a) -> None:
    def rng_(s):
        b, e, st = (int(v) for v in s.split(":"))
        return range(b, e, st)

    db = read_frames(a.root, rng_(a.db))
    q = read_frames(a.root, rng_(a.q), as_queries=True)
    ds = Dataset("rgbd", db.database, q.queries, {}, q.query_floors)
    _run_recall(ds, _variants(a.variants), a.threads)


def cmd_inloc(a) -> None:
    from inloc.datasets.inloc_layout import read_inloc_layout

    ds = read_inloc_layout(a.root)
    _run_recall(ds, _variants(a.variants), a.threads, a.restrict_floor)


def main() -> None:
    p = parser(__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--sizes", default="640x480,1600x1200")
    s.add_argument("--frames", help="folder of *.color.jpg frames (default: synthetic noise images)")
    s.add_argument("--reps", type=int, default=3)
    s.add_argument("--rank-images", type=int, default=24)
    s.set_defaults(func=cmd_speed)
    s = sub.add_parser("search")
    s.add_argument("--n-db", type=int, default=10_000)
    s.add_argument("--n-q", type=int, default=100)
    s.add_argument("--dim", type=int, default=4096)
    s.set_defaults(func=cmd_search)
    s = sub.add_parser("rgbd")
    s.add_argument("root")
    s.add_argument("--db", default="600:1000:2")
    s.add_argument("--q", default="300:450:5")
    s.add_argument("--variants", help="comma-separated DenseVLADConfig variants (see VARIANTS) or 'all'")
    s.set_defaults(func=cmd_rgbd)
    s = sub.add_parser("inloc")
    s.add_argument("root")
    s.add_argument("--variants", help="as for rgbd")
    s.add_argument("--restrict-floor", action="store_true")
    s.set_defaults(func=cmd_inloc)
    for sp in sub.choices.values():
        sp.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    a.func(a)


if __name__ == "__main__":
    main()
