"""inloc.kernels: the compiled loops give the numpy path's arrays bit for bit, and either path can be chosen."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from inloc import kernels
from inloc.features.dense_sift import dense_sift, orientation_planes
from inloc.geometry import Camera, Pose
from inloc.verify.render import render_points


@pytest.fixture
def paths():
    """Run a function on the numpy path, then on the compiled one; restore the default choice after."""

    def both(fn, *a):
        kernels.use("numpy")
        assert not kernels.enabled()
        old = fn(*a)
        kernels.use("numba")
        assert kernels.enabled()
        return old, fn(*a)

    yield both
    kernels.use("numba")


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()  # -0 vs +0 and NaN too


def test_orientation_planes_compiled_bit_identical(paths):
    rng = np.random.default_rng(0)
    smooth = rng.normal(size=(61, 83)).cumsum(0).cumsum(1).astype(np.float32)  # image-like gradients
    noisy = rng.normal(size=(40, 57)).astype(np.float32)
    noisy[rng.random(noisy.shape) < 0.3] = 0  # flat patches: zero gradients, atan2(0, 0), -0
    noisy[5, :] = -0.0
    for img in (smooth / np.abs(smooth).max(), noisy, (rng.random((33, 20)) * 255).round().astype(np.float32)):
        for sigma in (None, 2 / 3, 8 / 6, 4.0):
            old, new = paths(orientation_planes, img, sigma)
            assert _same(old, new)
            g = img if sigma is None else cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
            # two non-negative shares per pixel that sum to its gradient magnitude
            assert np.all(new >= 0) and np.all((new > 0).sum(0) <= 2)
            assert np.allclose(new.sum(0), np.hypot(*np.gradient(g)), rtol=1e-5, atol=1e-6)
    old, new = paths(dense_sift, smooth, 4, 2, 4 / 6, 0.005, True, "mass")  # the histograms' grid path...
    assert _same(old.desc, new.desc) and _same(old.norm, new.norm)
    where = rng.random(new.grid_shape) < 0.4  # ...and the masked one
    old, new = paths(lambda: dense_sift(smooth, 4, 2, 4 / 6, 0.005, True, "mass", where=where))
    assert _same(old.desc, new.desc) and _same(old.norm, new.norm) and not new.desc[~where].any()


def test_render_compiled_bit_identical(paths):
    """Points behind / beside the camera, non-finite ones, equal depths with different colours (the last in
    order wins), splat 1 to 3: the same colours, depths and mask."""
    rng = np.random.default_rng(1)
    cam = Camera.from_fov(64, 48, 60.0)
    n = 20_000
    xyz = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(-1, 6, n)]).astype(np.float32)
    xyz[:3000] = xyz[3000:6000]  # duplicates: equal depths, other colours
    xyz[10:20] = np.nan
    xyz[20:25, 2] = np.inf
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    poses = [Pose(np.eye(3), np.zeros(3)), Pose(np.eye(3), np.array([0.3, -0.2, 1.0]))]
    for pose in poses:
        for splat in (1, 2, 3):
            old, new = paths(render_points, xyz, rgb, pose, cam, splat)
            assert _same(old.rgb, new.rgb) and _same(old.depth, new.depth) and _same(old.mask, new.mask)
            assert 0.2 < new.mask.mean() <= 1.0
    behind = Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, -10.0]))  # every point behind the camera
    old, new = paths(render_points, xyz, rgb, behind, cam, 1)
    assert not new.mask.any() and _same(old.depth, new.depth)


def test_kernel_choice_is_checked():
    with pytest.raises(ValueError, match="numba"):
        kernels.use("cuda")


def test_masked_mutual_best_compiled_bit_identical(paths):
    """Many ties (values on a coarse lattice, -0 and +0 among them), invalid rows and columns, empty
    batches: the same pairs, in the same order, with the same values (the sign of a zero included)."""
    from inloc.matching.coarse_to_fine import masked_mutual_best

    rng = np.random.default_rng(2)
    for _ in range(150):
        b, na, nb = rng.integers(1, 5), rng.integers(1, 30), rng.integers(1, 30)
        S = rng.integers(-2, 3, (b, na, nb)).astype(np.float32) / 2
        S[rng.random(S.shape) < 0.1] = -0.0
        vq, vd = rng.random((b, na)) < 0.8, rng.random((b, nb)) < 0.8
        for mutual in (True, False):
            old, new = paths(lambda: masked_mutual_best(S.copy(), vq, vd, mutual))
            assert all(_same(x, y) for x, y in zip(old, new))
    S = rng.random((3, 144, 144), dtype=np.float32)
    old, new = paths(lambda: masked_mutual_best(S.copy(), np.ones((3, 144), bool), np.ones((3, 144), bool)))
    assert all(_same(x, y) for x, y in zip(old, new)) and len(new[0]) > 0


def test_without_numba_the_numpy_path_runs():
    """numba missing: ``enabled()`` is False and the stages run their numpy twins (no kernel is compiled)."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from inloc import kernels\n"
        "from inloc.features.dense_sift import dense_sift\n"
        "from inloc.matching.mutual import masked_mutual_best\n"
        "assert not kernels.enabled()\n"
        "d = dense_sift(np.random.default_rng(0).random((40, 50), dtype=np.float32), 4, 2)\n"
        "S = np.random.default_rng(1).random((2, 5, 6), dtype=np.float32)\n"
        "b, i, j, s = masked_mutual_best(S, np.ones((2, 5), bool), np.ones((2, 6), bool))\n"
        "assert d.desc.shape[-1] == 128 and len(b) > 0\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_kernels_sit_next_to_their_numpy_twins():
    """Each compiled kernel is a module-level function of the module holding its numpy twin, compiled with
    numba's njit(cache=True, nogil=True) on first use; its plain Python source stays available (py_func)."""
    from inloc.features import dense_sift
    from inloc.matching import mutual
    from inloc.verify import points, render

    for mod, name in (
        (dense_sift, "_shares_kernel"),
        (dense_sift, "_histograms_kernel"),
        (render, "_zbuffer_kernel"),
        (points, "_cells_kernel"),
        (mutual, "_mutual_kernel"),
    ):
        k = getattr(mod, name)
        assert k.py_func.__module__ == mod.__name__ and callable(k.py_func)
    S = np.random.default_rng(2).random((1, 4, 4), dtype=np.float32)
    ones = np.ones((1, 4), bool)
    compiled = mutual._mutual_kernel(S, ones, ones, True, np.float32(-5e8))
    plain = mutual._mutual_kernel.py_func(S, ones, ones, True, np.float32(-5e8))  # the same loop in Python
    assert all(_same(a, b) for a, b in zip(compiled, plain))
