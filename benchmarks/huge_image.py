"""Peak memory and time of reading a huge query photo (datasets/imageio.read_rgb), shrunk on load to
``image.max_side`` (JPEG reduced-scale decode + INTER_AREA) vs decoded at full size.

Each read runs in a fresh process (peak RSS = its own ``VmHWM``); the import baseline is printed too.
Usage: python benchmarks/huge_image.py --size 12000x9000 --max-side 1600
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

SRC = str(Path(__file__).resolve().parents[1] / "src")
# VmHWM, not ru_maxrss: Linux carries the parent's ru_maxrss over fork + exec
PEAK = "[int(l.split()[1]) // 1024 for l in open('/proc/self/status') if l.startswith('VmHWM')][0]"
READ = ("import sys, time; sys.path.insert(0, {src!r}); from inloc.datasets.imageio import read_rgb; "
        "t = time.perf_counter(); img = read_rgb({path!r}, {max_side}); "
        "print(img.shape[1], img.shape[0], round(time.perf_counter() - t, 2), " + PEAK + ")")
BASE = "import sys; sys.path.insert(0, {src!r}); import numpy, cv2, PIL.Image, inloc.datasets.imageio; print(" + PEAK + ")"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="12000x9000")
    ap.add_argument("--max-side", type=int, default=1600)
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "huge.jpg")
        rng = np.random.default_rng(0)
        img = cv2.resize(rng.integers(0, 255, (h // 16, w // 16), dtype=np.uint8), (w, h))  # textured, 1 channel
        cv2.imwrite(path, cv2.merge([img, img[::-1], img[:, ::-1]]))
        del img
        base = int(subprocess.check_output([sys.executable, "-c", BASE.format(src=SRC)], text=True))
        print(f"{w}x{h} JPEG; import baseline peak RSS {base} MB")
        for ms in (a.max_side, None):
            out = subprocess.check_output([sys.executable, "-c", READ.format(src=SRC, path=path, max_side=ms)],
                                          text=True).split()
            print(f"max_side={ms}: decoded {out[0]}x{out[1]} in {out[2]} s, peak RSS {out[3]} MB "
                  f"(+{int(out[3]) - base} MB)")


if __name__ == "__main__":
    main()
