"""The database on disk: everything ``build_database`` computes, written atomically and resumably.

Layout of a store folder::

  config.json         the configuration used to build (localization reuses its feature settings)
  source.json         where the dataset comes from (``inloc.datasets.source.SourceSpec``)
  names.json          database image names in index order, with floor and scan
  describer.h5        the global describer's learned state (DenseVLAD vocabulary + PCA), if any
  build.json          the layout: ``shard_size`` (images per feature shard), ``n_images``, ``source``
  features/shard_NNNNN.h5   per-image dense grids + raw global descriptors, ``shard_size`` images each
  points/<scan>.{xyz,rgb}.npy   each scan's coloured points for DensePV, shuffled (fixed seed) and capped at
                      ``pv.max_points``, uncompressed: memory-mapped at query time instead of decoding a
                      compressed .mat or re-registering an RGB-D frame per load
  points/<scan>.cells.npz   the scan's points binned for DensePV's frustum culling (``verify.points.Cells``,
                      ``pv.cull_grid``); optional: a store built before them bins a scan when first rendered
  weights.json        the CNN weights file the features were computed with (path, sha256), if a CNN is used
  global.h5           final global descriptors (after PCA-whitening)
  index.faiss         the retrieval index over them
  COMPLETE            written last: a store without it is an unfinished build (``build`` resumes it)

Every file is written to a temporary name and renamed, so a killed build never leaves a half-written
file that looks complete; a resumed build skips the shards that exist.

Reading: feature shards stay open while localizing (re-opening an HDF5 file per candidate costs more than
the read), one handle per thread (the PnP / DensePV stages read on threads, ``inloc.threads``); ``close()``
(or ``with Store(...) as s:``) closes them all. An image's grids and fine-cell XYZ are found through h5py
once, then read as read-only arrays over a map of the shard file (``_Layout``: no copy, no h5py call, so
threads do not queue on h5py's global lock); datasets that are not plain contiguous ones go through h5py.
``Store(root, mapped=False)`` (what ``inloc serve`` uses, issue 26): the same arrays and points are read with
checked reads (``os.pread`` / ``np.load``) instead of maps, so a file truncated or rewritten in place while
it is open gives an InLocError instead of killing the process with SIGBUS (a read past the end of a map).
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import re
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from .config import Config
from .datasets.imageio import atomic_path, write_text
from .datasets.source import SourceSpec
from .errors import InLocError
from .features.grids import _ARRAYS as GRID_ARRAYS
from .features.grids import DenseGrids, grids_from_arrays, read_grids, write_grids

# config keys of options since removed (their code only reproduced a measured-and-rejected alternative):
# dropped from a store's config.json, so that stores built before their removal stay readable


def file_sha256(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file, read in chunks (weights files are ~0.5-1 GB)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(chunk), b""):
                h.update(block)
    except OSError as e:
        raise InLocError(f"cannot read file to checksum it ({e})", Path(path)) from None
    return h.hexdigest()


@dataclass(frozen=True)
class _Layout:
    """Byte extents (offset, shape, dtype) of one image's datasets in its shard file, and its grid shapes.

    Reading through file maps instead of h5py: h5py serialises every call behind one global lock, so the
    threads of a query (coarse re-ranking reads ~100 grids, fine matching ~10-20 fine levels) queued on it;
    a mapped array is read without a call, and fine matching touches only its windows' cells."""

    path: Path
    extents: dict[str, tuple[int, tuple[int, ...], np.dtype]]
    shapes: dict[str, tuple[int, ...]]

    @staticmethod
    def of(file: h5py.File, key: str, path: Path) -> "_Layout | None":
        """The layout of group ``key`` of an open shard (h5py's low-level calls: ~0.4 ms, 2.5x less than
        through groups); None when a dataset is chunked, filtered, unallocated or not a plain number type."""
        fid, ext = file.id, {}
        names = [(n, f"{key}/grids/{n}") for n in GRID_ARRAYS] + [("fine_xyz", f"{key}/fine_xyz")]
        for name, where in names:
            try:
                dsid = h5py.h5d.open(fid, where.encode())
            except KeyError:
                if name == "fine_xyz":  # optional (older stores)
                    continue
                raise InLocError(f"database image {key}: dataset {where} missing (damaged store?)", path) from None
            plist, off, dtype = dsid.get_create_plist(), dsid.get_offset(), dsid.dtype
            shape = tuple(int(v) for v in dsid.shape)
            if plist.get_layout() != h5py.h5d.CONTIGUOUS or plist.get_nfilters() or (off is None and np.prod(shape)):
                return None
            if dtype.byteorder == ">" or dtype.kind not in "fiub":
                return None
            ext[name] = (int(off or 0), shape, dtype)
        gid = h5py.h5g.open(fid, f"{key}/grids".encode())
        shapes = {}
        for k in ("coarse_shape", "fine_shape", "image_size"):
            a = h5py.h5a.open(gid, k.encode())
            v = np.empty(a.shape, a.dtype)
            a.read(v)
            shapes[k] = tuple(int(x) for x in v)
        return _Layout(path, ext, shapes)


class Store:
    def __init__(self, root: str | Path, mapped: bool = True) -> None:
        self.root = Path(root)
        self.mapped = mapped  # False: checked reads, no file maps (see the module docstring)
        self._fds: dict[Path, int] = {}  # shard file -> descriptor (mapped = False)
        self._handles: dict[threading.Thread, dict[int, h5py.File]] = {}  # thread -> shard index -> open file
        self._lock = threading.Lock()
        self._layouts: dict[int, _Layout | None] = {}  # image index -> where its arrays are (see read_grids)
        self._maps: dict[Path, mmap.mmap] = {}  # shard file -> read-only map
        self._shard_size: int | None = None  # from build.json, read once (``shard_size``)

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # paths ------------------------------------------------------------------------------------
    config_path = property(lambda self: self.root / "config.json")
    source_path = property(lambda self: self.root / "source.json")
    names_path = property(lambda self: self.root / "names.json")
    describer_path = property(lambda self: self.root / "describer.h5")
    global_path = property(lambda self: self.root / "global.h5")
    index_path = property(lambda self: self.root / "index.faiss")
    complete_path = property(lambda self: self.root / "COMPLETE")
    weights_path = property(lambda self: self.root / "weights.json")
    build_path = property(lambda self: self.root / "build.json")

    # layout ------------------------------------------------------------------------------------
    def write_build_info(self, shard_size: int, n_images: int, source: bool) -> None:
        """The store's layout (``build.json``): readers find an image's shard from it (``shard_size``)."""
        self.write_json(
            self.build_path, {"shard_size": int(shard_size), "n_images": int(n_images), "source": bool(source)}
        )
        self._shard_size = None

    @property
    def shard_size(self) -> int:
        """Images per feature shard, as the build wrote it in ``build.json``."""
        if self._shard_size is None:
            self._shard_size = int(self.read_json(self.build_path)["shard_size"])
        return self._shard_size

    # CNN weights pinning ---------------------------------------------------------------------------
    def pin_weights(self, weights_file: str | Path) -> None:
        """Record the weights file's sha256 (a resumed build must use the same file: checked instead)."""
        if self.weights_path.is_file():
            self.check_weights(weights_file)
            return
        self.write_json(self.weights_path, {"path": str(weights_file), "sha256": file_sha256(weights_file)})

    def check_weights(self, weights_file: str | Path) -> None:
        """InLocError unless ``weights_file`` has the sha256 recorded at build time."""
        rec = self.read_json(self.weights_path) if self.weights_path.is_file() else None
        if rec is None:
            raise InLocError(
                "this database records no CNN weights (built without a CNN, or by an older "
                "version): rebuild it with the weights to localize with them",
                self.root,
            )
        got = file_sha256(weights_file)
        if got != rec["sha256"]:
            raise InLocError(
                f"CNN weights {weights_file} (sha256 {got[:12]}...) are not the ones this database "
                f"was built with ({rec['path']}, sha256 {rec['sha256'][:12]}...): features would not "
                "match; use those weights (retrieval.netvlad_weights) or rebuild",
                self.root,
            )

    def points_paths(self, scan: str) -> tuple[Path, Path]:
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", scan)[-60:] + "-" + hashlib.sha1(scan.encode()).hexdigest()[:10]
        return self.root / "points" / f"{safe}.xyz.npy", self.root / "points" / f"{safe}.rgb.npy"

    def cells_path(self, scan: str) -> Path:
        return self.points_paths(scan)[0].with_name(self.points_paths(scan)[0].name[: -len(".xyz.npy")] + ".cells.npz")

    def write_cells(self, scan: str, arrays: dict[str, np.ndarray]) -> None:
        """A scan's culling cells (``verify.points.Cells`` as arrays), next to its points."""
        with atomic_path(self.cells_path(scan)) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    def read_cells(self, scan: str) -> dict[str, np.ndarray] | None:
        """The stored culling cells of a scan, or None (a store built before them: computed when needed)."""
        path = self.cells_path(scan)
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise InLocError(f"cannot read stored culling cells ({e})", path) from None

    def has_points(self, scan: str) -> bool:
        return all(p.is_file() for p in self.points_paths(scan))

    def write_points(self, scan: str, xyz: np.ndarray, rgb: np.ndarray) -> None:
        """Store a scan's points (rgb last: a scan counts as stored once both files exist)."""
        for path, arr in zip(self.points_paths(scan), (np.asarray(xyz, np.float32), np.asarray(rgb, np.uint8))):
            with atomic_path(path) as tmp, open(tmp, "wb") as fh:
                np.save(fh, arr)

    def read_points(self, scan: str) -> tuple[np.ndarray, np.ndarray] | None:
        """The stored points of a scan, memory-mapped (read on demand), or None when not stored."""
        if not self.has_points(scan):
            return None
        try:
            return tuple(np.load(p, mmap_mode="r" if self.mapped else None) for p in self.points_paths(scan))
        except (OSError, ValueError) as e:
            raise InLocError(f"cannot read stored scan points ({e})", self.points_paths(scan)[0]) from None

    def shard_path(self, i: int) -> Path:
        return self.root / "features" / f"shard_{i:05d}.h5"

    @property
    def is_complete(self) -> bool:
        return self.complete_path.is_file()

    def require_complete(self) -> None:
        if not self.root.is_dir():
            raise InLocError("database folder not found (run `inloc build` first)", self.root)
        if not self.is_complete:
            raise InLocError("database build is unfinished (run `inloc build` again to resume it)", self.root)
        missing = self.missing_files()
        if missing:
            raise InLocError(
                f"database is damaged: {len(missing)} store file(s) missing (first: "
                f"{missing[0].relative_to(self.root)}); delete COMPLETE and run `inloc build` again "
                "with the same arguments to recompute them",
                self.root,
            )

    def missing_files(self) -> list[Path]:
        """Files a complete store must hold that are not there (e.g. a folder deleted half-way)."""
        need = [self.config_path, self.names_path, self.global_path, self.index_path, self.build_path]
        missing = [p for p in need if not p.is_file()]
        if self.build_path.is_file():
            b = self.read_json(self.build_path)
            if b.get("source", False) and not self.source_path.is_file():  # built from a re-openable source
                missing.append(self.source_path)
            n_shards = -(-int(b["n_images"]) // int(b["shard_size"]))
            missing += [self.shard_path(i) for i in range(n_shards) if not self.shard_path(i).is_file()]
        if (
            self.config_path.is_file()
            and self.read_config().retrieval.method == "densevlad"
            and not self.describer_path.is_file()
        ):
            missing.append(self.describer_path)
        return missing

    # small JSON files ------------------------------------------------------------------------
    def write_json(self, path: Path, obj: object) -> None:
        write_text(path, json.dumps(obj, indent=2) + "\n")

    def read_json(self, path: Path) -> object:
        if not path.is_file():
            raise InLocError("missing store file", path)
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InLocError(f"corrupt store file ({e})", path) from None

    def read_config(self) -> Config:
        """The build's config (options removed since then, holding the kept behaviour, are dropped:
        ``inloc.config.REMOVED``)."""
        d = self.read_json(self.config_path)
        try:
            return Config.from_dict(d)
        except InLocError as e:
            raise InLocError(str(e), self.config_path) from None

    def read_source(self) -> SourceSpec:
        d = self.read_json(self.source_path)
        if d.get("kind") == "rgbd" and "camera" not in d:
            d["camera"] = "7scenes"  # built before the calibration had to be named: it used the 7-Scenes one
        return SourceSpec(**d)

    def read_names(self) -> list[dict]:
        return list(self.read_json(self.names_path))

    def identity(self) -> dict:
        """What a run log records of this database (``inloc.runlog``): its folder and the sha256 of its
        config.json, build.json and names.json (a rebuilt or another database has another one)."""
        h = hashlib.sha256()
        for p in (self.config_path, self.build_path, self.names_path):
            try:
                data = p.read_bytes()
            except OSError as e:
                raise InLocError(f"cannot read store file ({e.strerror})", p) from None
            h.update(p.name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
        return {"path": str(self.root.resolve()), "sha256": h.hexdigest()}

    def check_shards(self) -> None:
        """Before a batch: every feature shard opens and holds its images (``build.json``'s ``n_images`` in
        shards of ``shard_size``); InLocError naming the first bad shard (truncated, unreadable, short)."""
        b = self.read_json(self.build_path)
        n, size = int(b["n_images"]), int(b["shard_size"])
        for i in range(-(-n // size)):
            path, want = self.shard_path(i), min(size, n - i * size)
            try:
                with h5py.File(path, "r") as f:
                    got = len(f.keys())
            except OSError as e:
                raise InLocError(
                    f"database is damaged: feature shard cannot be read ({e}); delete it and "
                    "COMPLETE and run `inloc build` again with the same arguments",
                    path,
                ) from None
            if got != want:
                raise InLocError(
                    f"database is damaged: feature shard holds {got} images, build.json says "
                    f"{want}; delete it and COMPLETE and run `inloc build` again",
                    path,
                )

    # feature shards ------------------------------------------------------------------------------
    def write_shard(self, i: int, records: list[tuple]) -> None:
        """records: (image name, dense grids, raw global descriptor[, fine-cell world points]) per image of
        the shard. The optional (Nf, 3) float32 points (NaN = no 3D) are the database XYZ at the fine cell
        centres: PnP reads them instead of decoding the whole XYZ map (or re-registering an RGB-D depth)."""
        path = self.shard_path(i)
        with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
            for j, (name, grids, raw, *rest) in enumerate(records):
                g = f.create_group(f"{j:06d}")
                g.attrs["name"] = name
                g.create_dataset("global_raw", data=np.asarray(raw, np.float32))
                if grids is not None:
                    write_grids(g.create_group("grids"), grids)
                if rest and rest[0] is not None:
                    g.create_dataset("fine_xyz", data=np.asarray(rest[0], np.float32))

    @contextmanager
    def _open(self, path: Path) -> Iterator[h5py.File]:
        try:
            f = h5py.File(path, "r")
        except OSError as e:
            raise InLocError(f"cannot read HDF5 file ({e})", path) from None
        try:
            yield f
        finally:
            f.close()

    def read_shard_globals(self, i: int) -> tuple[list[str], np.ndarray]:
        with self._open(self.shard_path(i)) as f:
            keys = sorted(f.keys())
            return [str(f[k].attrs["name"]) for k in keys], np.stack([f[k]["global_raw"][()] for k in keys])

    def _shard_handle(self, i: int) -> h5py.File:
        """This thread's open handle of shard ``i`` (handles of finished threads are closed here).

        Keyed by the Thread object, not its ident: idents are reused by the next pool's threads, and a
        handle looked up under a dead thread's ident could be closed by another thread's clean-up."""
        me = threading.current_thread()
        with self._lock:
            f = self._handles.get(me, {}).get(i)
        if f is not None:
            return f  # only this (living) thread's entry: nobody closes it meanwhile
        try:
            f = h5py.File(self.shard_path(i), "r")
        except OSError as e:
            raise InLocError(f"cannot read HDF5 file ({e})", self.shard_path(i)) from None
        with self._lock:
            for t in [t for t in self._handles if not t.is_alive()]:  # thread pools come and go per query
                for g in self._handles.pop(t).values():
                    g.close()
            self._handles.setdefault(me, {})[i] = f
        return f

    def _layout(self, index: int) -> "_Layout | None":
        """Where image ``index``'s arrays lie in its shard file (found once, through h5py), or None when one
        is not a plain contiguous dataset (chunked, filtered: read through h5py then)."""
        with self._lock:
            if index in self._layouts:
                return self._layouts[index]
        n = self.shard_size
        key = f"{index % n:06d}"
        f = self._shard_handle(index // n)
        if key not in f:
            raise InLocError(f"database image {index} is not in its feature shard (damaged store?)", f.filename)
        lay = _Layout.of(f, key, self.shard_path(index // n))
        with self._lock:
            self._layouts[index] = lay
        return lay

    def _view(self, lay: "_Layout", name: str) -> np.ndarray:
        """A read-only array over the mapped bytes of dataset ``name`` (no copy, no h5py call); with
        ``mapped = False`` a copy read with ``os.pread``, checked for length."""
        if not self.mapped:
            return self._read(lay, name)
        with self._lock:
            mm = self._maps.get(lay.path)
            if mm is None:
                with open(lay.path, "rb") as fh:
                    mm = self._maps[lay.path] = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        off, shape, dtype = lay.extents[name]
        n = int(np.prod(shape))
        return np.frombuffer(mm, dtype, n, off).reshape(shape) if n else np.zeros(shape, dtype)

    def _read(self, lay: "_Layout", name: str) -> np.ndarray:
        off, shape, dtype = lay.extents[name]
        n = int(np.prod(shape))
        if not n:
            return np.zeros(shape, dtype)
        with self._lock:
            fd = self._fds.get(lay.path)
            if fd is None:
                try:
                    fd = self._fds[lay.path] = os.open(lay.path, os.O_RDONLY)
                except OSError as e:
                    raise InLocError(f"cannot open store file ({e.strerror})", lay.path) from None
        want = n * np.dtype(dtype).itemsize
        try:
            buf = os.pread(fd, want, off)
        except OSError as e:
            raise InLocError(f"cannot read store file ({e.strerror})", lay.path) from None
        if len(buf) != want:
            raise InLocError(
                f"store file is shorter than its datasets ({off + len(buf)} < {off + want} bytes): "
                "truncated or rewritten while in use?",
                lay.path,
            )
        return np.frombuffer(buf, dtype, n).reshape(shape)

    def _item(self, index: int) -> h5py.Group:
        n = self.shard_size
        key = f"{index % n:06d}"
        f = self._shard_handle(index // n)
        if key not in f:
            raise InLocError(f"database image {index} is not in its feature shard (damaged store?)", f.filename)
        return f[key]

    def read_grids(self, index: int, *, coarse_only: bool = False, fine_float16: bool = False) -> DenseGrids:
        """Dense grids of the database image at ``index`` (index order = names.json); ``fine_float16``:
        see ``inloc.features.grids.read_grids``."""
        lay = self._layout(index)
        if lay is None:
            return read_grids(self._item(index)["grids"], coarse_only, fine_float16)
        names = GRID_ARRAYS[:3] if coarse_only else GRID_ARRAYS
        fine = lay.extents["fine"]
        return grids_from_arrays(
            {n: self._view(lay, n) for n in names}, lay.shapes, fine[1][1], fine[2], coarse_only, fine_float16
        )

    def fine_cells(self, index: int) -> int:
        """Number of fine grid cells of image ``index`` (from the dataset's shape: nothing is read)."""
        lay = self._layout(index)
        if lay is not None:
            return int(lay.extents["fine"][1][0])
        return int(self._item(index)["grids"]["fine"].shape[0])

    def read_fine_xyz(self, index: int) -> np.ndarray | None:
        """World points at the fine cell centres of image ``index``, or None (a store built without them)."""
        lay = self._layout(index)
        if lay is not None:
            return self._view(lay, "fine_xyz") if "fine_xyz" in lay.extents else None
        g = self._item(index)
        return g["fine_xyz"][()] if "fine_xyz" in g else None

    def close(self) -> None:
        """Close every open shard handle (of every thread); the store can still be read afterwards. File
        maps are dropped (unmapped once no array read from them is left)."""
        with self._lock:
            handles, self._handles = self._handles, {}
            self._maps, self._layouts = {}, {}
            fds, self._fds = self._fds, {}
        for fd in fds.values():
            os.close(fd)
        for per_thread in handles.values():
            for f in per_thread.values():
                f.close()

    def __getstate__(self) -> dict:  # picklable for dask: open handles stay behind
        return {"root": self.root, "mapped": self.mapped}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["root"], state.get("mapped", True))
