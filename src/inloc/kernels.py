"""Compiled inner loops (numba) of a few per-pixel / per-point passes, bit for bit the numpy code they replace.

numpy runs these passes as a chain of whole-array operations, each a fresh temporary that is written and read
back (for DensePV's renderings: 1.3 M points, ~15 passes). One compiled loop does the same float32 operations
per element in one pass. Each kernel sits next to its numpy twin, decorated with :func:`jit`:

- ``inloc.features.dense_sift``: ``_shares_kernel``, the split of each pixel's gradient magnitude between its
  two nearest orientation planes (``orientation_planes``), and ``_histograms_kernel``, the 4 x 4 spatial bins
  sampled from the filtered planes into the descriptor layout (``dense_sift``);
- ``inloc.verify.render``: ``_zbuffer_kernel``, the point renderer's projection, nearest-point depth test and
  colour write, the last of equal-depth points winning (``render_points``);
- ``inloc.verify.points``: ``_cells_kernel``, DensePV's frustum culling, the points of the visible cells in
  their stored order (``culled``);
- ``inloc.matching.mutual``: ``_mutual_kernel``, the mutual nearest neighbours of the coarse level and of the
  fine windows, with the invalid cells' masking (``masked_mutual_best``).

Both paths give the same arrays (``tests/test_kernels.py`` compares them on random and real-like inputs): the
same IEEE float32 operations in the same order (no fast-math, so no fused multiply-adds or reassociation), and
the magnitude as ``float32(sqrt(double(x)^2 + double(y)^2))``, which is glibc's float hypot (the numpy path's
``np.hypot``). So choosing a path changes the speed, never a result. A kernel is compiled on its first call
(~1.5 s for the five), once per machine (``cache=True``: cached in ``__pycache__`` for later processes).
``INLOC_KERNELS=numpy`` (or :func:`use`) selects the numpy path, and it is used when numba is missing.
Where numba finds no writable cache directory (a read-only install and no writable home: numba raises "no
locator available"), the kernels are cached in a fresh temporary directory (``NUMBA_CACHE_DIR``), else
compiled without a cache: a read-only machine costs the compile, never a failed query.
"""

from __future__ import annotations

import functools
import os
import tempfile
import threading
from typing import Any, Callable

_lock = threading.Lock()
_choice: list[str] = [os.environ.get("INLOC_KERNELS", "numba")]
_numba: list[Any] = []  # [module or None] once numba's import was tried


def use(name: str) -> None:
    """Select the path: ``"numba"`` (compiled, the default when numba is installed) or ``"numpy"``."""
    if name not in ("numba", "numpy"):
        raise ValueError(f"kernels: 'numba' or 'numpy', got {name!r}")
    _choice[0] = name


def _numba_module():
    with _lock:
        if not _numba:
            try:
                import numba
            except ImportError:
                numba = None  # no numba: the numpy path, once decided
            _numba.append(numba)
        return _numba[0]


def enabled() -> bool:
    """True when the compiled kernels are used (selected and numba importable)."""
    return _choice[0] == "numba" and _numba_module() is not None


class _Kernel:
    """``numba.njit(cache=True, nogil=True)`` of a module-level function, applied on the first call: numba
    (~0.4 s to import) is loaded only by processes that run a kernel, and only when they do."""

    def __init__(self, fn: Callable) -> None:
        functools.update_wrapper(self, fn)
        self.py_func = fn
        self._compiled: Callable | None = None

    def __call__(self, *args):
        f = self._compiled
        if f is None:
            numba = _numba_module()
            with _lock:
                if self._compiled is None:
                    # cache=True: compiled once per machine into __pycache__; nogil: threads run it in parallel
                    self._compiled = _njit(numba, self.py_func)
                f = self._compiled
        return f(*args)


def _njit(numba, fn: Callable) -> Callable:
    """``njit(cache=True)``; with no writable cache location, cached in a temporary directory, else uncached."""
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError as e:  # "cannot cache function ...: no locator available"
        if "locator" not in str(e):
            raise
    if not numba.config.CACHE_DIR:
        try:
            d = tempfile.mkdtemp(prefix="inloc-numba-")
            os.environ["NUMBA_CACHE_DIR"] = d  # worker processes started from here find it too
            numba.config.CACHE_DIR = d
            return numba.njit(cache=True, nogil=True)(fn)
        except (OSError, RuntimeError):
            pass
    return numba.njit(cache=False, nogil=True)(fn)


def jit(fn: Callable) -> Callable:
    """Decorator of a kernel: compiled with numba on its first call (callers check :func:`enabled` first)."""
    return _Kernel(fn)
